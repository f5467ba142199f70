"""XLA compiler options for jaxcal's jitted programs (training step, validation, inference).

On CPU, XLA hands convolutions and reductions to YNNPACK by default. YNNPACK's reductions are
fast, but its weight-gradient convolution (the batch as the contraction) is not (4x slower than
Eigen's for a 3x3 64 -> 64 layer). Handing YNNPACK the reductions only
(``xla_cpu_experimental_ynn_fusion_type``) sends the convolutions back to Eigen and keeps the
fast BatchNorm statistics; turning YNNPACK off altogether is slower than the default, because
XLA's own reduction of the batch and spatial axes is far slower than YNNPACK's.

Other backends get no options. An XLA that does not know the option (it is experimental) gets
none either, so that jaxcal still runs, only slower.

Eigen's weight-gradient convolution wants its input channels-major, so XLA puts a transpose in
front of each one, and fuses into it the BatchNorm and ReLU that made the input, recomputed:
such a fused transpose runs 5x slower than a plain one. :func:`weight_gradient_input` keeps them
apart on CPU by passing each convolution's input through a one-trip loop when (and only when) it
is differentiated.

XLA's concurrency-optimized scheduler orders the thunks so that independent ones (a weight
gradient beside the next input gradient, the two heads) run side by side; it changes the order,
not the arithmetic. The measurements behind each option: docs/performance.md.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

YNN_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_REDUCE"}
CPU_OPTIONS = {
    **YNN_OPTIONS,
    "xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_CONCURRENCY_OPTIMIZED",
}


def _compiles_with(options: dict) -> bool:
    try:
        jax.jit(lambda x: x + 1, compiler_options=options).lower(np.float32(0)).compile()
    except Exception as error:  # an XLA without the option: "No such compile option"
        if "compile option" not in str(error):
            raise
        return False
    return True


@functools.cache
def compiler_options() -> dict | None:
    """The ``compiler_options`` for ``jax.jit`` on the default backend (``None``: XLA's own):
    on CPU :data:`CPU_OPTIONS`, or the YNNPACK option alone where XLA lacks the scheduler."""
    if jax.default_backend() != "cpu":
        return None
    for options in (CPU_OPTIONS, YNN_OPTIONS):
        if _compiles_with(options):
            return dict(options)
    return None


def jit(fun, **kwargs):
    """``jax.jit`` with jaxcal's :func:`compiler_options`."""
    return jax.jit(fun, compiler_options=compiler_options(), **kwargs)


def _through_one_trip_loop(x: jax.Array) -> jax.Array:
    """``x`` unchanged, out of a while loop whose trip count (1) XLA cannot see, so that no
    producer of ``x`` is fused into, or recomputed by, its consumers."""
    first = x.reshape(-1)[0]
    trips = (first == first).astype(jnp.int32)  # 1; 0 for a NaN, which passes through as well

    def body(carry):
        i, value = carry
        # A body that returned ``value`` as it is would let XLA delete the loop.
        return i + 1, value + jnp.zeros((), value.dtype) * i.astype(value.dtype)

    return lax.while_loop(lambda carry: carry[0] < trips, body, (jnp.int32(0), x))[1]


@jax.custom_vjp
def _materialized_when_differentiated(x: jax.Array) -> jax.Array:
    return x  # not differentiated (inference): nothing to keep apart


_materialized_when_differentiated.defvjp(
    lambda x: (_through_one_trip_loop(x), None), lambda _, cotangent: (cotangent,)
)


def weight_gradient_input(x: jax.Array) -> jax.Array:
    """A convolution's input ``x``, unchanged; on CPU and under differentiation materialized
    apart from whatever made it (see the module docstring)."""
    if jax.default_backend() != "cpu":
        return x
    return _materialized_when_differentiated(x)
