"""Winograd's F(2x2, 3x3) convolution: against a direct numpy convolution, its gradients, and
which of the model's convolutions take it."""

import unittest.mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxcal import models, winograd


def _direct_numpy(x: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Zero-padded 3x3 cross-correlation (PyTorch's ``padding=1``), summed tap by tap."""
    n, h, w, _ = x.shape
    padded = np.pad(x.astype(np.float64), ((0, 0), (1, 1), (1, 1), (0, 0)))
    out = np.zeros((n, h, w, kernel.shape[-1]))
    for i in range(3):
        for j in range(3):
            out += padded[:, i : i + h, j : j + w] @ kernel[i, j].astype(np.float64)
    return out


@pytest.mark.parametrize("shape", [(2, 5, 7, 3), (1, 1, 1, 2), (1, 4, 6, 8), (3, 2, 9, 1)])
def test_winograd_equals_the_direct_convolution(shape):
    rng = np.random.default_rng(sum(shape))
    x = rng.normal(size=shape).astype(np.float32)
    kernel = rng.normal(size=(3, 3, shape[-1], 4)).astype(np.float32)
    got = np.asarray(jax.jit(winograd.winograd_conv3x3)(x, kernel))
    expected = _direct_numpy(x, kernel)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())


def test_a_kernel_of_the_wrong_shape_is_refused():
    with pytest.raises(ValueError, match=r"kernel must be \(3, 3, 3, K\)"):
        winograd.winograd_conv3x3(jnp.zeros((1, 4, 4, 3)), jnp.zeros((3, 3, 2, 4)))


def test_a_differentiated_convolution_is_xla_s_own():
    """Training is unchanged: the gradients are those of lax's convolution, to every bit."""
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 6, 10, 4)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(3, 3, 4, 5)), jnp.float32)
    probe = jnp.asarray(rng.normal(size=(2, 6, 10, 5)), jnp.float32)

    def loss(conv):
        return jax.jit(jax.grad(lambda x, k: jnp.sum(conv(x, k) * probe) ** 2, (0, 1)))

    ours, xla = loss(winograd.conv3x3)(x, kernel), loss(winograd._direct)(x, kernel)
    for a, b in zip(ours, xla, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_applies_to_float32_convolutions_of_128_to_256_channels_on_large_images():
    many = winograd.MIN_BLOCKS
    assert winograd.applies(128, 256, jnp.float32, many)
    assert winograd.applies(256, 130, jnp.float32, many)
    assert not winograd.applies(64, 128, jnp.float32, many)
    assert not winograd.applies(256, 512, jnp.float32, many)
    assert not winograd.applies(128, 128, jnp.bfloat16, many)
    assert not winograd.applies(128, 128, jnp.float32, many - 1)
    # 2x2 blocks, a partial block at an odd edge counting whole.
    assert winograd.output_blocks((2, 5, 8, 3)) == 2 * 3 * 4


def _convolutions_in(fun, *args) -> int:
    return jax.jit(fun).lower(*args).as_text().count("stablehlo.convolution")


def test_the_model_s_convolutions_take_it_where_it_applies():
    x = jax.random.normal(jax.random.key(0), (1, 32, 32, 128))  # 256 output blocks

    def conv(features, strides=1, kernel=3):
        return models._conv(128, features, kernel, strides=strides, dtype=None, rngs=nnx.Rngs(0))

    eligible = conv(128)
    # Evaluated: no convolution left in the program, and the same values as nnx.Conv's.
    assert _convolutions_in(eligible, x) == 0
    np.testing.assert_allclose(
        np.asarray(eligible(x)), np.asarray(nnx.Conv.__call__(eligible, x)), rtol=1e-5, atol=1e-5
    )
    # Differentiated: XLA's convolution, forward and backward.
    assert _convolutions_in(jax.grad(lambda x: jnp.sum(eligible(x) ** 2)), x) >= 2
    for other in (conv(64), conv(128, strides=2), conv(128, kernel=1)):
        assert _convolutions_in(other, x) == 1
    assert _convolutions_in(eligible, x[:, :30]) == 1  # 240 blocks: too few


def test_the_network_predicts_the_same_through_either_convolution(monkeypatch):
    # Width 32: stages of 32, 64, 128 and 256 channels; one block each keeps the compile short.
    # At this small input its deep layers have few blocks: take Winograd's for any number.
    monkeypatch.setattr(winograd, "MIN_BLOCKS", 1)
    model = models.create_model("deepsup", width=32, stage_sizes=(1, 1, 1, 1), rngs=nnx.Rngs(0))
    images = jax.random.uniform(jax.random.key(1), (2, 32, 96, 3))
    ours = jax.jit(lambda im: model(im, train=False))(images)
    with unittest.mock.patch.object(winograd, "applies", lambda *args, **kwargs: False):
        xla = jax.jit(lambda im: model(im, train=False))(images)
    for name in models.PARAMETER_NAMES:
        np.testing.assert_allclose(np.asarray(ours[name]), np.asarray(xla[name]), atol=1e-5)


def test_a_kernel_transformed_beforehand_gives_the_same_convolution():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(2, 5, 7, 6)).astype(np.float32)
    kernel = rng.normal(size=(3, 3, 6, 4)).astype(np.float32)
    transformed = winograd.transformed_kernel(kernel)
    got = np.asarray(jax.jit(winograd.conv3x3_prepared)(x, kernel, transformed))
    expected = _direct_numpy(x, kernel)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5 * np.abs(expected).max())
    with pytest.raises(ValueError, match=r"transformed kernel must be \(16, 6, 4\)"):
        winograd.winograd_conv3x3(x, kernel, transformed[:, :5])
    # Differentiated: lax's gradients of the kernel, nothing for its transform.
    probe = rng.normal(size=(2, 5, 7, 4)).astype(np.float32)
    grads = jax.grad(lambda *a: jnp.sum(winograd.conv3x3_prepared(*a) * probe), (0, 1, 2))
    xla = jax.grad(lambda x, k: jnp.sum(winograd._direct(x, k) * probe), (0, 1))(x, kernel)
    ours = grads(x, kernel, transformed)
    for a, b in zip(ours[:2], xla, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.any(np.asarray(ours[2]))


def test_a_prepared_network_predicts_the_same_and_keeps_its_parameters(monkeypatch):
    """prepare_for_inference transforms the eligible kernels once (layers of 128-512 channels
    here), the prepared network runs them through Winograd's algorithm and predicts what the
    plain one does, and its parameters are untouched."""
    monkeypatch.setattr(winograd, "MIN_PREPARED_BLOCKS", 1)  # a small input: every block counts
    model = models.create_model("deepsup", width=64, stage_sizes=(1, 1, 1, 1), rngs=nnx.Rngs(0))
    images = jax.random.uniform(jax.random.key(1), (2, 64, 128, 3))
    before = nnx.state(model, nnx.Param)

    def predictor():  # a new function each time: jit caches its traces by the function
        return lambda im: model(im, train=False)

    plain = jax.jit(predictor())(images)
    plain_convolutions = _convolutions_in(predictor(), images)
    models.prepare_for_inference(model)
    prepared = [
        module
        for _, module in nnx.iter_modules(model)
        if getattr(module, "transformed_kernel", None) is not None
    ]
    low, high = winograd.PREPARED_FEATURES
    assert prepared and all(
        low <= m.in_features <= high and low <= m.out_features <= high for m in prepared
    )
    for module in prepared:
        np.testing.assert_allclose(
            np.asarray(module.transformed_kernel[...]),
            np.einsum("ai,ijck,bj->abck", winograd._G, module.kernel[...], winograd._G).reshape(
                16, module.in_features, module.out_features
            ),
            rtol=1e-5,
            atol=1e-6,
        )
    ours = jax.jit(predictor())(images)
    # Every prepared kernel's convolution left the program; those of 128-256 channels that the
    # plain network already ran through Winograd's algorithm (none at so few blocks) among them.
    assert _convolutions_in(predictor(), images) == plain_convolutions - len(prepared)
    for name in models.PARAMETER_NAMES:
        np.testing.assert_allclose(np.asarray(ours[name]), np.asarray(plain[name]), atol=1e-5)
    jax.tree.map(np.testing.assert_array_equal, nnx.state(model, nnx.Param), before)
