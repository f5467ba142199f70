"""XLA compiler options for jaxcal's jitted programs (training step, validation, inference).

On CPU, XLA hands convolutions and reductions to YNNPACK by default. YNNPACK's reductions are
fast, but its weight-gradient convolution (the batch as the contraction) is not: for a 3x3
64 -> 64 convolution on a 16x32x96 batch it takes 56 ms where Eigen takes 14 ms (2 cores).
Handing YNNPACK the reductions only (``xla_cpu_experimental_ynn_fusion_type``) sends the
convolutions back to Eigen and keeps the fast BatchNorm statistics; turning YNNPACK off
altogether is slower than the default, because XLA's own reduction of the batch and spatial
axes runs 40x slower than YNNPACK's. Measured with ``benchmarks/bench_train.py`` (variants
``jaxcal-xla-default`` and ``jaxcal-ynn-off``): see its docstring.

Other backends get no options. An XLA that does not know the option (it is experimental) gets
none either, so that jaxcal still runs, only slower.
"""

from __future__ import annotations

import functools

import jax
import numpy as np

CPU_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_REDUCE"}


@functools.cache
def compiler_options() -> dict | None:
    """The ``compiler_options`` for ``jax.jit`` on the default backend (``None``: XLA's own)."""
    if jax.default_backend() != "cpu":
        return None
    try:
        jax.jit(lambda x: x + 1, compiler_options=CPU_OPTIONS).lower(np.float32(0)).compile()
    except Exception as error:  # an XLA without the option: "No such compile option"
        if "compile option" not in str(error):
            raise
        return None
    return dict(CPU_OPTIONS)


def jit(fun, **kwargs):
    """``jax.jit`` with jaxcal's :func:`compiler_options`."""
    return jax.jit(fun, compiler_options=compiler_options(), **kwargs)
