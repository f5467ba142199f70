"""jaxcal's XLA compiler options: they take effect, and they change no result."""

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxcal.nn import compilation


def conv(x, w):
    return lax.conv_general_dilated(
        x, w, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )


def conv_bn_loss(x, w):
    """A convolution, BatchNorm statistics over the batch axes and a ReLU: the ops the options
    move between libraries."""
    y = conv(x, w)
    mean = jnp.mean(y, axis=(0, 1, 2))
    var = jnp.mean(jnp.square(y - mean), axis=(0, 1, 2))
    return jnp.sum(jax.nn.relu((y - mean) * lax.rsqrt(var + 1e-5)) ** 2)


def test_options_give_the_default_gradients():
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((4, 12, 20, 8)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((3, 3, 8, 16)) * 0.2, jnp.float32)
    grad = jax.grad(conv_bn_loss, argnums=(0, 1))
    ours = compilation.jit(grad)(x, w)
    default = jax.jit(grad)(x, w)
    for a, b in zip(ours, default, strict=True):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=2e-4 * float(jnp.abs(b).max()))


def test_cpu_convolutions_leave_ynnpack():
    """On CPU the options are on (the pinned jax knows them) and no convolution is handed to
    YNNPACK, whose weight gradient is the slow case."""
    assert jax.default_backend() == "cpu"
    assert compilation.compiler_options() == compilation.CPU_OPTIONS

    def conv_gradients(x, w, dy):  # convolutions only: nothing else YNNPACK could take
        return jax.vjp(conv, x, w)[1](dy)

    x, w = jnp.zeros((4, 16, 16, 32)), jnp.zeros((3, 3, 32, 32))  # big enough for YNNPACK
    args = (x, w, x)
    ours = compilation.jit(conv_gradients).lower(*args).compile().as_text()
    default = jax.jit(conv_gradients).lower(*args).compile().as_text()
    assert "convolution" in ours and "__ynn_fusion" not in ours
    assert "__ynn_fusion" in default


def test_fusion_barrier_only_under_differentiation_and_changes_nothing():
    """The convolutions' inputs pass a one-trip loop when differentiated (the gradients are
    those without it, NaNs included) and nothing at all in inference."""
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.standard_normal((4, 12, 20, 8)), jnp.float32)
    w = jnp.asarray(rng.standard_normal((3, 3, 8, 16)) * 0.2, jnp.float32)

    def loss(x, w, barrier):
        inputs = compilation.weight_gradient_input(x) if barrier else x
        return conv_bn_loss(inputs, w)

    with_barrier = jax.jit(jax.grad(lambda x, w: loss(x, w, True), argnums=(0, 1)))
    plain = jax.jit(jax.grad(lambda x, w: loss(x, w, False), argnums=(0, 1)))
    for a, b in zip(with_barrier(x, w), plain(x, w), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5 * float(jnp.abs(b).max()))
    assert "while" in with_barrier.lower(x, w).compile().as_text()
    forward = jax.jit(lambda x, w: loss(x, w, True)).lower(x, w).compile().as_text()
    assert "while" not in forward
    nan = x.at[0, 0, 0, 0].set(jnp.nan)  # the loop's trip count reads that element
    gradient = jax.grad(lambda x: jnp.sum(compilation.weight_gradient_input(x) * 2))(nan)
    np.testing.assert_array_equal(gradient, 2 * np.ones(x.shape))
    value, _ = jax.vjp(compilation.weight_gradient_input, nan)
    np.testing.assert_array_equal(value, nan)


def test_an_xla_without_the_scheduler_keeps_the_ynnpack_option(monkeypatch):
    """The scheduler and the YNNPACK option are tried together, then the YNNPACK one alone: an
    XLA that lacks the newer option must not lose the older one."""

    def compiles_with(options):
        return "xla_cpu_scheduler_type" not in options

    monkeypatch.setattr(compilation, "_compiles_with", compiles_with)
    compilation.compiler_options.cache_clear()
    try:
        assert compilation.compiler_options() == compilation.YNN_OPTIONS
        monkeypatch.setattr(compilation, "_compiles_with", lambda options: False)
        compilation.compiler_options.cache_clear()
        assert compilation.compiler_options() is None
    finally:
        monkeypatch.undo()
        compilation.compiler_options.cache_clear()
    assert compilation.compiler_options() == compilation.CPU_OPTIONS
    assert compilation.CPU_OPTIONS["xla_cpu_scheduler_type"].endswith("CONCURRENCY_OPTIMIZED")
