"""jaxcal.synthesis.resolution: every network input blurred to one sharpness, in training and
inference."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.calibration import inference
from jaxcal.geometry.camera import Camera
from jaxcal.geometry.warp import distortion_map, sample_image_stack
from jaxcal.synthesis import resolution
from jaxcal.synthesis.synth import box_downsample, centred_intrinsics
from jaxcal.training import train
from jaxcal.training.configs import TrainConfig

NET_HW = (64, 192)


def edge_spread(row: np.ndarray) -> float:
    """The standard deviation of a step edge's gradient along ``row``: its blur in pixels."""
    gradient = np.abs(np.diff(row.astype(np.float64)))
    weights = gradient / gradient.sum()
    x = np.arange(gradient.size)
    mean = np.sum(weights * x)
    return float(np.sqrt(np.sum(weights * (x - mean) ** 2)))


def area_edge(hw, x_edge: float) -> np.ndarray:
    """``(H, W, 3)`` float32: dark left of the vertical line ``x = x_edge``, each pixel the
    exact fraction of its area on the bright side (an ideal antialiased render)."""
    x = np.arange(hw[1] * 8) / 8.0 - 0.5 + 1 / 16
    row = (x > x_edge).astype(np.float32).reshape(hw[1], 8).mean(1)
    return np.repeat(np.tile(row, (hw[0], 1))[..., None], 3, -1)


def synthesized_edge(f: float, source_hw=(400, 1040), source_focal=0.35, supersample=3):
    """The edge source warped to a pinhole camera of focal length ``f`` at the network's size
    (as jaxcal.synthesis.synth.synthesize does for a drawn camera): ``(1, h, w, 3)`` and the source
    K."""
    K = centred_intrinsics(source_hw, source_focal)
    source = area_edge(source_hw, source_hw[1] / 2 - 0.5 + 0.3)
    warp_hw = (NET_HW[0] * supersample, NET_HW[1] * supersample)
    camera = Camera.broadcast(jnp.array([f]), 0.5, 0.5, 0.0)
    x, y, _ = distortion_map(jnp.asarray(K)[None], camera, warp_hw)
    warped, _ = sample_image_stack(jnp.asarray(source)[None], jnp.zeros((1, 1, 1), jnp.int32), x, y)
    return box_downsample(warped, supersample), K


def central_spread(image) -> float:
    row = np.asarray(image)[0, NET_HW[0] // 2, :, 0]
    return edge_spread(row[NET_HW[1] // 2 - 30 : NET_HW[1] // 2 + 30])


@pytest.mark.parametrize("target", [1.0, 1.5])
def test_training_and_inference_inputs_reach_one_sharpness_whatever_the_focal_length(target):
    # Synthetic images of narrow cameras magnify their source and come out softer than wide
    # ones; a photograph area-resized to the network is sharper than any. Blurred to the
    # target, each by what it lacks, all must show the same edge spread.
    config = TrainConfig(image_hw=NET_HW, input_blur=target)
    before, after = [], []
    for f in (0.5, 1.1, 1.8, 2.2):
        image, K = synthesized_edge(f)
        before.append(central_spread(image))
        matched = train.matched_sharpness(image, jnp.array([f]), jnp.asarray(K)[None], config)
        after.append(central_spread(matched))
    photo = area_edge((247, 741), 370.3)[None]
    before.append(central_spread(inference.network_input(jnp.asarray(photo), NET_HW)))
    matched_photo = inference.network_input(jnp.asarray(photo), NET_HW, input_blur=target)
    after.append(central_spread(matched_photo))
    assert max(before) / min(before) > 1.8  # the cue: 0.36 (photo) to 0.77 (f = 2.2)
    np.testing.assert_allclose(after, target, rtol=0.08)


def test_matching_sigma_adds_in_quadrature_and_never_sharpens():
    magnification = jnp.array([0.1, 0.5, 1.0, 4.0])
    added = resolution.matching_sigma(1.0, magnification)
    own = resolution.own_blur(magnification)
    np.testing.assert_allclose(np.asarray(added[:3] ** 2 + own[:3] ** 2), 1.0, rtol=1e-6)
    assert float(own[3]) > 1.0 and float(added[3]) == 0.0  # already softer than the target


def test_blur_to_is_opencvs_gaussian_blur_by_the_missing_sigma(rng):
    images = rng.random((2, 24, 40, 3)).astype(np.float32)
    magnification = np.array([0.2, 0.9], np.float32)
    blurred = np.asarray(resolution.blur_to(jnp.asarray(images), jnp.asarray(magnification), 1.2))
    radius = resolution.blur_radius(1.2)
    for image, m, result in zip(images, magnification, blurred, strict=True):
        sigma = float(resolution.matching_sigma(1.2, m))
        expected = cv2.GaussianBlur(
            image, (2 * radius + 1,) * 2, sigma, borderType=cv2.BORDER_REPLICATE
        )
        np.testing.assert_allclose(result, expected, atol=1e-5)
    assert resolution.blur_to(images, magnification, 0.0) is images  # off: untouched


@pytest.mark.parametrize("target", [-0.5, 3.5])
def test_an_input_blur_out_of_range_is_refused(target):
    with pytest.raises(ValueError, match="input_blur must be in"):
        TrainConfig(input_blur=target).validate()
    if target > 0:
        with pytest.raises(ValueError, match="input blur must be in"):
            resolution.blur_to(jnp.zeros((1, 8, 8, 3)), 1.0, target)
