"""Winograd's F(2x2, 3x3) convolution: against a direct numpy convolution, its gradients, and
which of the model's convolutions take it."""

import unittest.mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from jaxcal.nn import models, winograd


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


def _numpy_gradients(x: np.ndarray, kernel: np.ndarray, cotangent: np.ndarray):
    """The gradients of ``sum(conv(x, kernel) * cotangent)``, tap by tap: each tap's output
    is the shifted input times its kernel slice."""
    n, h, w, _ = x.shape
    padded = np.pad(x.astype(np.float64), ((0, 0), (1, 1), (1, 1), (0, 0)))
    d_padded = np.zeros_like(padded)
    d_kernel = np.zeros(kernel.shape)
    for i in range(3):
        for j in range(3):
            window = padded[:, i : i + h, j : j + w]
            d_kernel[i, j] = np.einsum("nhwc,nhwk->ck", window, cotangent)
            d_padded[:, i : i + h, j : j + w] += cotangent @ kernel[i, j].T.astype(np.float64)
    return d_padded[:, 1:-1, 1:-1], d_kernel


@pytest.mark.parametrize("shape", [(2, 6, 10, 4), (1, 5, 7, 3), (2, 1, 3, 2)])
def test_a_differentiated_convolution_has_the_direct_gradients(shape):
    """The input's gradient through Winograd's algorithm, the kernel's through XLA's."""
    rng = np.random.default_rng(sum(shape))
    x = rng.normal(size=shape).astype(np.float32)
    kernel = rng.normal(size=(3, 3, shape[-1], 5)).astype(np.float32)
    cotangent = rng.normal(size=(*shape[:3], 5)).astype(np.float32)
    grads = jax.jit(jax.grad(lambda x, k: jnp.sum(winograd.conv3x3(x, k) * cotangent), (0, 1)))
    ours = grads(x, kernel)
    for got, expected in zip(ours, _numpy_gradients(x, kernel, cotangent), strict=True):
        scale = np.abs(expected).max()
        np.testing.assert_allclose(np.asarray(got), expected, rtol=1e-5, atol=1e-5 * scale)
    xla = jax.grad(lambda k: jnp.sum(winograd.xla_conv3x3(x, k) * cotangent))(kernel)
    np.testing.assert_array_equal(np.asarray(ours[1]), np.asarray(xla))


def _shape_of(blocks: int, channels: int) -> tuple[int, int, int, int]:
    """An NHWC shape of ``blocks`` whole output blocks, one row of them."""
    return (1, winograd.BLOCK, winograd.BLOCK * blocks, channels)


def test_applies_to_float32_convolutions_of_64_to_256_channels_on_large_images():
    many = _shape_of(winograd.MIN_BLOCKS, 64)
    assert winograd.applies(64, 256, jnp.float32, many)
    assert winograd.applies(256, 130, jnp.float32, many)
    assert not winograd.applies(32, 64, jnp.float32, many)
    assert not winograd.applies(256, 512, jnp.float32, many)
    assert winograd.applies(256, 512, jnp.float32, many, prepared=True)
    assert not winograd.applies(128, 128, jnp.bfloat16, many)
    assert not winograd.applies(128, 128, jnp.float32, _shape_of(winograd.MIN_BLOCKS - 1, 64))
    few = _shape_of(winograd.MIN_PREPARED_BLOCKS, 64)
    assert winograd.applies(512, 512, jnp.float32, few, prepared=True)
    assert not winograd.applies(512, 512, jnp.float32, few[:2] + (few[2] - 4, 64), prepared=True)
    # 4x4 blocks, a partial block at a ragged edge counting whole; a 2x6 image fills 12 of 32.
    assert winograd.BLOCK == 4
    assert winograd.output_blocks((2, 5, 8, 3)) == 2 * 2 * 2
    assert winograd.tile_fill((1, 2, 6, 3)) == 12 / 32 and winograd.tile_fill(many) == 1.0
    ragged = (64, 2, 6, 128)  # 128 blocks, but most of their outputs cut away
    assert winograd.output_blocks(ragged) >= winograd.MIN_BLOCKS
    assert not winograd.applies(128, 128, jnp.float32, ragged, prepared=True)


def _convolutions_in(fun, *args) -> int:
    return jax.jit(fun).lower(*args).as_text().count("stablehlo.convolution")


def test_the_model_s_convolutions_take_it_where_it_applies():
    x = jax.random.normal(jax.random.key(0), (1, 16, 48, 128))  # 4 x 12 = 48 output blocks
    assert winograd.output_blocks(x.shape) == winograd.MIN_BLOCKS

    def conv(features, strides=1, kernel=3):
        return models._conv(128, features, kernel, strides=strides, dtype=None, rngs=nnx.Rngs(0))

    eligible = conv(128)
    # Evaluated: no convolution left in the program, and the same values as nnx.Conv's (F(4x4,
    # 3x3) rounds to about 4e-5 of the output's scale over 128 channels).
    assert _convolutions_in(eligible, x) == 0
    expected = np.asarray(nnx.Conv.__call__(eligible, x))
    np.testing.assert_allclose(
        np.asarray(eligible(x)), expected, rtol=0, atol=1e-4 * np.abs(expected).max()
    )
    # Differentiated: the input's gradient through Winograd's algorithm too, the kernel's
    # gradient XLA's convolution.
    assert _convolutions_in(jax.grad(lambda x: jnp.sum(eligible(x) ** 2)), x) == 0
    graphdef, params = nnx.split(eligible)
    kernel_gradient = jax.grad(lambda p, x: jnp.sum(nnx.merge(graphdef, p)(x) ** 2))
    assert _convolutions_in(kernel_gradient, params, x) == 1
    for other in (conv(512), conv(128, strides=2), conv(128, kernel=1)):
        assert _convolutions_in(other, x) == 1
    assert _convolutions_in(eligible, x[:, :12]) == 1  # 36 blocks: too few


def test_the_network_predicts_the_same_through_either_convolution(monkeypatch):
    # Width 32: stages of 32, 64, 128 and 256 channels; one block each keeps the compile short.
    # At this small input its deep layers have few blocks: take Winograd's for any number.
    monkeypatch.setattr(winograd, "MIN_BLOCKS", 1)
    monkeypatch.setattr(winograd, "MIN_TILE_FILL", 0.0)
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
    with pytest.raises(ValueError, match=r"transformed kernel must be \(36, 6, 4\)"):
        winograd.winograd_conv3x3(x, kernel, transformed[:, :5])
    # Differentiated: conv3x3's gradients, from the kernel; nothing for its transform.
    probe = rng.normal(size=(2, 5, 7, 4)).astype(np.float32)
    grads = jax.grad(lambda *a: jnp.sum(winograd.conv3x3_prepared(*a) * probe), (0, 1, 2))
    plain = jax.grad(lambda x, k: jnp.sum(winograd.conv3x3(x, k) * probe), (0, 1))(x, kernel)
    ours = grads(x, kernel, transformed)
    for a, b in zip(ours[:2], plain, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.any(np.asarray(ours[2]))


def test_a_prepared_network_predicts_the_same_and_keeps_its_parameters(monkeypatch):
    """prepare_for_inference transforms the eligible kernels once (layers of 64-512 channels
    here), the prepared network runs them through Winograd's algorithm and predicts what the
    plain one does, and its parameters are untouched."""
    monkeypatch.setattr(winograd, "MIN_PREPARED_BLOCKS", 1)  # a small input: every block counts
    monkeypatch.setattr(winograd, "MIN_TILE_FILL", 0.0)
    monkeypatch.setattr(winograd, "MIN_BLOCKS", 10**9)  # the plain network: XLA's throughout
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
                winograd.POINTS, module.in_features, module.out_features
            ),
            rtol=1e-5,
            atol=1e-6,
        )
    ours = jax.jit(predictor())(images)
    # Every prepared kernel's convolution left the program.
    assert _convolutions_in(predictor(), images) == plain_convolutions - len(prepared)
    for name in models.PARAMETER_NAMES:
        np.testing.assert_allclose(np.asarray(ours[name]), np.asarray(plain[name]), atol=1e-5)
    jax.tree.map(np.testing.assert_array_equal, nnx.state(model, nnx.Param), before)
