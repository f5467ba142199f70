"""Camera: pixel K, crop/resize/aspect conversions, OpenCV and COLMAP interchange."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.geometry.camera import Camera, aspect_crop_box

KITTI_HW = (375, 1242)
# KITTI Raw 2011_09_26, camera 00 before rectification (calib_cam_to_cam.txt).
KITTI_K00 = np.array([[984.2439, 0.0, 690.0], [0.0, 980.8141, 233.1966], [0.0, 0.0, 1.0]])
KITTI_D00 = np.array([-0.3728755, 0.2037299, 0.002219027, 0.001383707, -0.07233722])
KITTI_S00_HW = (512, 1392)


def _project(camera, points_3d, hw):
    """Pinhole projection then distortion, in pixels (independent numpy path)."""
    f_px, cx_px, cy_px = (float(v) for v in camera.pixel_params(hw))
    s_u = points_3d[:, :2] / points_3d[:, 2:]
    lam = float(camera.lam)
    r_u2 = np.sum(s_u**2, axis=1, keepdims=True)
    s_d = 2 * s_u / (1 + np.sqrt(1 - 4 * lam * r_u2))
    return s_d * f_px + (cx_px, cy_px)


def test_K_round_trip_and_layout():
    camera = Camera(0.58, 0.49, 0.46, -0.39)
    K = np.asarray(camera.K(KITTI_HW))
    np.testing.assert_allclose(
        K, [[0.58 * 1242, 0, 0.49 * 1242], [0, 0.58 * 1242, 0.46 * 375], [0, 0, 1]], rtol=1e-6
    )
    back = Camera.from_K(K, KITTI_HW, lam=-0.39)
    for name in ("f", "cx", "cy", "lam"):
        assert float(getattr(back, name)) == pytest.approx(float(getattr(camera, name)), rel=1e-6)


def test_batched_camera_K_and_vmap():
    cameras = Camera.broadcast(
        jnp.array([0.5, 1.0]), jnp.array([0.5, 0.45]), jnp.array([0.5, 0.55]), 0
    )
    K = cameras.K((100, 300))
    assert K.shape == (2, 3, 3)
    mapped = jax.vmap(lambda c: c.K((100, 300)))(cameras)
    np.testing.assert_allclose(mapped, K)
    jitted = jax.jit(lambda c: c.f * 2)(cameras)
    np.testing.assert_allclose(jitted, [1.0, 2.0])


def test_crop_moves_only_the_principal_point_and_uncrop_inverts(rng):
    camera = Camera(0.7, 0.52, 0.47, -0.3)
    points = np.c_[rng.uniform(-2, 2, (20, 2)), rng.uniform(4, 9, 20)]
    offset, crop_hw = (37, 11), (300, 900)
    cropped = camera.crop(KITTI_HW, offset, crop_hw)
    np.testing.assert_allclose(
        _project(cropped, points, crop_hw), _project(camera, points, KITTI_HW) - offset, atol=1e-3
    )
    restored = cropped.uncrop(KITTI_HW, offset, crop_hw)
    for name in ("f", "cx", "cy", "lam"):
        assert float(getattr(restored, name)) == pytest.approx(float(getattr(camera, name)))


def test_resize_follows_opencv_pixel_centres():
    # A Gaussian blob at a known sub-pixel position, downsampled 2x by cv2.INTER_AREA (a box filter
    # that preserves centroids): its centroid lands where the resized camera says.
    hw, out_hw = (120, 360), (60, 180)
    camera = Camera(0.8, 0.5123, 0.4871, 0.0)
    _, cx_px, cy_px = (float(v) for v in camera.pixel_params(hw))
    ys, xs = np.mgrid[0 : hw[0], 0 : hw[1]]
    blob = np.exp(-((xs - cx_px) ** 2 + (ys - cy_px) ** 2) / (2 * 3.0**2))
    small = cv2.resize(blob, (out_hw[1], out_hw[0]), interpolation=cv2.INTER_AREA)
    ys, xs = np.mgrid[0 : out_hw[0], 0 : out_hw[1]]
    centroid = (np.sum(xs * small) / small.sum(), np.sum(ys * small) / small.sum())
    resized = camera.resize(hw, out_hw)
    _, rcx, rcy = (float(v) for v in resized.pixel_params(out_hw))
    np.testing.assert_allclose(centroid, (rcx, rcy), atol=1e-3)
    assert float(resized.f) == pytest.approx(0.8)


@pytest.mark.parametrize(
    "hw", [(720, 1280), (375, 1242), (1080, 1920), (320, 960), (200, 1000), (481, 641)]
)
def test_network_conversion_round_trip(hw):
    camera = Camera(0.9, 0.51, 0.48, -0.25)
    net_hw = (320, 960)
    there = camera.to_network(hw, net_hw)
    back = there.from_network(hw, net_hw)
    for name in ("f", "cx", "cy", "lam"):
        assert float(getattr(back, name)) == pytest.approx(float(getattr(camera, name)), rel=1e-9)
    assert float(there.lam) == -0.25


def test_aspect_crop_of_a_wide_video_keeps_f_px_and_cx_px():
    # DESIGN.md: a 16:9 frame loses rows; f_px and cx_px are unchanged, cy_px moves by the offset.
    hw, net_hw = (720, 1280), (320, 960)
    (x0, y0), crop_hw = aspect_crop_box(hw, net_hw)
    assert (x0, crop_hw) == (0, (427, 1280)) and y0 == (720 - 427) // 2
    camera = Camera(0.6, 0.5, 0.5, -0.4)
    cropped = camera.crop(hw, (x0, y0), crop_hw)
    f_px, cx_px, cy_px = (float(v) for v in camera.pixel_params(hw))
    cf, ccx, ccy = (float(v) for v in cropped.pixel_params(crop_hw))
    assert (cf, ccx) == pytest.approx((f_px, cx_px))
    assert ccy == pytest.approx(cy_px - y0)


def test_to_opencv_agrees_with_cv2_undistort_points_within_reported_error():
    hw = KITTI_HW
    for camera in (Camera(0.58, 0.49, 0.46, -0.39), Camera(1.2, 0.52, 0.5, -0.8)):
        K, dist, worst_px = camera.to_opencv(hw)
        assert dist[2] == 0 and dist[3] == 0
        ys, xs = np.mgrid[0 : hw[0] : 25, 0 : hw[1] : 25]
        xy = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        ours = np.asarray(camera.undistort_pixels(jnp.asarray(xy, jnp.float32), hw), np.float64)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
        theirs = cv2.undistortPoints(xy[:, None], K, dist, P=K, criteria=criteria).reshape(-1, 2)
        gap = np.linalg.norm(ours - theirs, axis=1).max()
        assert gap <= worst_px + 0.01, (gap, worst_px)
        assert worst_px < 3.0


def test_from_opencv_recovers_a_division_camera():
    camera = Camera(0.7, 0.49, 0.47, -0.3)
    K, dist, worst_px = camera.to_opencv(KITTI_HW)
    assert worst_px < 2.0
    fitted = Camera.from_opencv(K, dist, KITTI_HW)
    assert float(fitted.lam) == pytest.approx(-0.3, rel=0.02)
    assert float(fitted.f) == pytest.approx(0.7)
    # An undistorted calibration is lam = 0 exactly (a relative lam error is then undefined).
    assert float(Camera.from_opencv(K, np.zeros(5), KITTI_HW).lam) == 0.0


def test_from_opencv_kitti_camera_is_barrel_near_the_paper_value():
    camera = Camera.from_opencv(KITTI_K00, KITTI_D00, KITTI_S00_HW)
    # The paper reports lam = -0.39 for the KITTI test camera; the 2011_09_26 camera 00 is the
    # same lens model on the same rig.
    assert -0.43 < float(camera.lam) < -0.36
    assert float(camera.f) == pytest.approx((984.2439 + 980.8141) / 2 / 1392)
    # Check the fit itself: one division parameter reproduces OpenCV's five-parameter undistortion
    # to within 6% of the corner displacement (130-160 px here), and exactly at the centre.
    xy = np.array([[50.0, 40.0], [1300.0, 470.0], [700.0, 250.0]])
    theirs = cv2.undistortPoints(xy[:, None], KITTI_K00, KITTI_D00, P=KITTI_K00).reshape(-1, 2)
    ours = np.asarray(camera.undistort_pixels(jnp.asarray(xy, jnp.float32), KITTI_S00_HW))
    gap = np.linalg.norm(ours - theirs, axis=1)
    displacement = np.linalg.norm(theirs - xy, axis=1)
    assert np.all(gap[:2] < 0.06 * displacement[:2]) and gap[2] < 0.01


def test_colmap_simple_division_matches_pycolmap(rng):
    pycolmap = pytest.importorskip("pycolmap")
    camera = Camera(0.58, 0.49, 0.46, -0.39)
    params = camera.colmap_params(KITTI_HW)
    reference = pycolmap.Camera(
        model="SIMPLE_DIVISION", width=KITTI_HW[1], height=KITTI_HW[0], params=params
    )
    points = np.c_[rng.uniform(-0.8, 0.8, (30, 1)), rng.uniform(-0.25, 0.25, (30, 1)), np.ones(30)]
    theirs = np.asarray(reference.img_from_cam(points)) - 0.5  # COLMAP: top-left centre at 0.5
    np.testing.assert_allclose(_project(camera, points, KITTI_HW), theirs, atol=1e-6)
    line = camera.colmap_camera_line(KITTI_HW).split()
    assert line[:4] == ["1", "SIMPLE_DIVISION", "1242", "375"]
    back = Camera.from_colmap([float(v) for v in line[4:]], KITTI_HW)
    assert float(back.cy) == pytest.approx(0.46)


def test_validate_rejects_non_finite_and_non_positive():
    with pytest.raises(ValueError, match="lam must be finite"):
        Camera(0.5, 0.5, 0.5, float("nan")).validate()
    with pytest.raises(ValueError, match="f must be positive"):
        Camera(-0.5, 0.5, 0.5, 0.0).validate()
    Camera(0.5, 0.5, 0.5, 0.0).validate()
