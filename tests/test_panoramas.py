"""jaxcal.data.panoramas: the sphere-to-camera warp against an independent numpy projection."""

import math

import jax
import numpy as np
import pytest
from scipy.optimize import brentq

from jaxcal import Camera
from jaxcal.data import panoramas


def numpy_rotation(yaw, pitch, roll):
    """Camera-to-world rotation from first principles: the camera's axes in world coordinates
    after turning right by yaw, up by pitch and clockwise by roll."""

    def about(axis, angle):
        axis = np.asarray(axis, float)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k

    # Rodrigues' formula: about +y turns z towards +x (right), about +x turns z towards -y (up),
    # about +z turns x towards +y.
    return about([0, 1, 0], yaw) @ about([1, 0, 0], pitch) @ about([0, 0, 1], roll)


def numpy_source_pixel(x, y, camera, hw, rotation, panorama_hw):
    """The panorama pixel an output pixel reads: the undistorted radius found by inverting the
    closed-form distortion numerically (not the direct formula the warp uses)."""
    height, width = hw
    f_px, cx_px, cy_px = camera.f * width, camera.cx * width, camera.cy * height
    s_d = np.array([(x - cx_px) / f_px, (y - cy_px) / f_px])
    r_d = np.hypot(*s_d)

    def distorted_radius(r_u):
        return 2 * r_u / (1 + math.sqrt(1 - 4 * camera.lam * r_u**2))

    r_u = brentq(lambda r: distorted_radius(r) - r_d, 0.0, 20.0) if r_d else 0.0
    ray = np.array([*(s_d * (r_u / r_d if r_d else 1.0)), 1.0])
    world = rotation @ ray
    lon = math.atan2(world[0], world[2])
    lat = math.asin(-world[1] / np.linalg.norm(world))
    return (
        (lon / (2 * math.pi) + 0.5) * panorama_hw[1] - 0.5,
        (0.5 - lat / math.pi) * panorama_hw[0] - 0.5,
    )


def smooth_panorama(hw):
    """A panorama whose colour is a smooth function of the pixel position (wrapping in x):
    bilinear sampling reads it almost exactly at any point."""
    height, width = hw
    y, x = np.mgrid[0:height, 0:width].astype(np.float64)
    phase = 2 * math.pi * (x + 0.5) / width
    return np.stack(
        [0.5 + 0.4 * np.sin(phase), 0.5 + 0.4 * np.cos(phase), (y + 0.5) / height], axis=-1
    ).astype(np.float32)


def smooth_value(x, y, hw):
    height, width = hw
    phase = 2 * math.pi * (x + 0.5) / width
    return np.array([0.5 + 0.4 * math.sin(phase), 0.5 + 0.4 * math.cos(phase), (y + 0.5) / height])


@pytest.mark.parametrize("angles", [(0.0, 0.0, 0.0), (2.5, 0.3, -0.15), (-1.2, -0.4, 0.2)])
def test_rotation_matches_first_principles(angles):
    np.testing.assert_allclose(
        np.asarray(panoramas.rotation_matrix(*angles)), numpy_rotation(*angles), atol=1e-6
    )


def test_rotation_directions():
    # Turning right by 90 degrees looks along +x; pitching up by 90 degrees looks along -y.
    forward = np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(
        np.asarray(panoramas.rotation_matrix(math.pi / 2, 0, 0)) @ forward, [1, 0, 0], atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(panoramas.rotation_matrix(0, math.pi / 2, 0)) @ forward, [0, -1, 0], atol=1e-6
    )


@pytest.mark.parametrize(
    "camera, angles",
    [
        (Camera(0.9, 0.5, 0.5, 0.0), (0.0, 0.0, 0.0)),
        (Camera(0.7, 0.47, 0.54, -0.6), (2.9, 0.35, -0.12)),
        (Camera(1.4, 0.53, 0.46, -0.95), (-3.0, -0.3, 0.17)),
    ],
)
def test_view_reads_the_numpy_projection(camera, angles):
    hw, panorama_hw = (24, 72), (90, 180)
    panorama = smooth_panorama(panorama_hw)
    rotation = np.asarray(panoramas.rotation_matrix(*angles))
    view = np.asarray(panoramas.panorama_view(panorama, rotation, camera, hw))
    rng = np.random.default_rng(0)
    for x, y in zip(rng.integers(0, hw[1], 40), rng.integers(0, hw[0], 40), strict=True):
        px, py = numpy_source_pixel(x, y, camera, hw, numpy_rotation(*angles), panorama_hw)
        np.testing.assert_allclose(view[y, x], smooth_value(px, py, panorama_hw), atol=2e-3)


def test_centre_pixel_reads_the_heading():
    # An odd-sized pinhole view looking at heading yaw reads the panorama's column for it.
    hw, panorama_hw = (9, 27), (64, 128)
    panorama = np.zeros((*panorama_hw, 3), np.uint8)
    column = int(round((1.0 / (2 * math.pi) + 0.5) * panorama_hw[1] - 0.5))
    panorama[:, column] = 255
    yaw = (column + 0.5) / panorama_hw[1] * 2 * math.pi - math.pi
    camera = Camera(1.0, 0.5 - 0.5 / hw[1], 0.5 - 0.5 / hw[0], 0.0)
    view = np.asarray(
        panoramas.panorama_view(panorama, panoramas.rotation_matrix(yaw, 0, 0), camera, hw)
    )
    assert view[hw[0] // 2, hw[1] // 2, 0] == pytest.approx(1.0, abs=1e-5)
    assert view[hw[0] // 2, 0, 0] == pytest.approx(0.0, abs=1e-5)


def test_view_wraps_across_the_meridian():
    # Looking backwards (yaw = pi) straddles the panorama's left and right edges: no seam.
    hw, panorama_hw = (16, 48), (90, 180)
    panorama = smooth_panorama(panorama_hw)
    camera = Camera(0.8, 0.5, 0.5, -0.3)
    view = np.asarray(
        panoramas.panorama_view(panorama, panoramas.rotation_matrix(math.pi, 0, 0), camera, hw)
    )
    steps = np.abs(np.diff(view, axis=1)).max()
    assert steps < 0.05


def test_jit_vmap_and_supersample():
    hw, panorama_hw = (8, 24), (64, 128)
    panorama = smooth_panorama(panorama_hw)
    cameras = Camera(
        np.array([0.8, 1.2]), np.array([0.5, 0.48]), np.array([0.5, 0.52]), np.array([0.0, -0.5])
    )
    rotations = panoramas.rotation_matrix(
        np.array([0.0, 1.0]), np.array([0.1, -0.2]), np.array([0.0, 0.1])
    )
    batched = jax.jit(jax.vmap(lambda r, c: panoramas.panorama_view(panorama, r, c, hw)))
    views = np.asarray(batched(rotations, cameras))
    for i in range(2):
        one = panoramas.panorama_view(
            panorama, rotations[i], jax.tree.map(lambda v, i=i: v[i], cameras), hw
        )
        np.testing.assert_allclose(views[i], np.asarray(one), atol=1e-6)
    # Supersampling averages a finer grid of the same view: close to the plain warp here.
    fine = np.asarray(
        panoramas.panorama_view(
            panorama, rotations[0], jax.tree.map(lambda v: v[0], cameras), hw, supersample=3
        )
    )
    np.testing.assert_allclose(fine, views[0], atol=0.02)


def test_source_records(tmp_path):
    import cv2

    folder = tmp_path / "train"
    folder.mkdir()
    panorama = (smooth_panorama((256, 512)) * 255).astype(np.uint8)
    cv2.imwrite(str(folder / "a.png"), panorama[..., ::-1])
    source = panoramas.PanoramaSource(tmp_path, "train", size=(40, 104), views_per_panorama=3)
    assert len(source) == 3
    first, again = source[1], source[1]
    assert first["image"].shape == (40, 104, 3) and first["image"].dtype == np.uint8
    np.testing.assert_array_equal(first["image"], again["image"])
    np.testing.assert_allclose(first["K"], [[36.4, 0, 51.5], [0, 36.4, 19.5], [0, 0, 1]], rtol=1e-6)
    assert source.orientation(0) != source.orientation(1)
    with pytest.raises(IndexError):
        source[3]
    # Two panoramas of one scene share its views.
    cv2.imwrite(str(folder / "c.png"), panorama[..., ::-1])
    shared = panoramas.PanoramaSource(
        tmp_path,
        "train",
        size=(40, 104),
        views_per_panorama=4,
        scene_of={"a.png": "home", "c.png": "home"},
    )
    assert len(shared) == 4 and shared.scenes == 1
    assert [shared.starts[i] for i in range(3)] == [0, 2, 4]
    (folder / "c.png").unlink()
    cv2.imwrite(str(folder / "b.png"), np.zeros((100, 150, 3), np.uint8))
    with pytest.raises(ValueError, match="2:1"):
        panoramas.PanoramaSource(tmp_path, "train", size=(40, 104), views_per_panorama=1)[1]
