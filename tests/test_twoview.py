"""Two-view radial geometry: the 9-point solver, the Sampson error, RANSAC, pose, Eq. 2.

Scenes are built here with their own numpy division model (independent of jaxcal.geometry.twoview)
for a KITTI-like camera: 1242x375 pixels, f = 721.5 px, so 0.5 px of noise is 0.5 px of a real
image.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxcal.geometry import twoview

HW = (375, 1242)
F_PX = 721.5
CENTRE = np.array([609.6, 172.9])
LAM = -0.39


def _undistort(s_d, lam):
    return s_d / (1.0 + lam * np.sum(s_d**2, axis=1, keepdims=True))


def _distort(s_u, lam):
    # The smaller root of lam r_u r_d^2 - r_d + r_u = 0, by the quadratic formula.
    r_u = np.linalg.norm(s_u, axis=1, keepdims=True)
    if lam == 0:
        return s_u.copy()
    discriminant = 1.0 - 4.0 * lam * r_u**2
    root = np.sqrt(np.where(discriminant >= 0, discriminant, np.nan))  # NaN: no real image
    r_d = (1.0 - root) / (2.0 * lam * np.maximum(r_u, 1e-300))
    return s_u * np.where(r_u > 0, r_d / np.maximum(r_u, 1e-300), 1.0)


def _inside(px):
    return (px[:, 0] >= 0) & (px[:, 0] <= HW[1] - 1) & (px[:, 1] >= 0) & (px[:, 1] <= HW[0] - 1)


def make_scene(seed, R, t, n, *, lam=LAM, noise_px=0.0, outliers=0.0, depth=(4.0, 40.0)):
    """``n`` matches ``(x1, x2)`` (normalized, distorted), view-1 depths and the inlier mask."""
    rng = np.random.default_rng(seed)
    x1, x2, z1 = [], [], []
    while sum(map(len, x1)) < n:
        px1 = rng.uniform((0, 0), (HW[1] - 1, HW[0] - 1), size=(n, 2))
        s_d1 = (px1 - CENTRE) / F_PX
        z = rng.uniform(*depth, size=n)
        X1 = np.c_[_undistort(s_d1, lam), np.ones(n)] * z[:, None]
        X2 = X1 @ R.T + t
        s_d2 = _distort(X2[:, :2] / X2[:, 2:], lam)
        ok = (X2[:, 2] > 0.5) & _inside(s_d2 * F_PX + CENTRE)
        x1.append(s_d1[ok]), x2.append(s_d2[ok]), z1.append(z[ok])
    x1, x2, z1 = (np.concatenate(v)[:n] for v in (x1, x2, z1))
    x1 = x1 + rng.normal(0.0, noise_px / F_PX, x1.shape)
    x2 = x2 + rng.normal(0.0, noise_px / F_PX, x2.shape)
    inlier = np.ones(n, bool)
    bad = rng.choice(n, int(outliers * n), replace=False)
    inlier[bad] = False
    x2[bad] = (rng.uniform((0, 0), (HW[1] - 1, HW[0] - 1), size=(len(bad), 2)) - CENTRE) / F_PX
    return x1, x2, z1, inlier


GENERAL_R = Rotation.from_rotvec([0.03, -0.08, 0.02]).as_matrix()
GENERAL_T = np.array([-0.8, 0.15, -0.6])
FORWARD_T = np.array([0.0, 0.0, -1.0])
LATERAL_T = np.array([-1.0, 0.0, 0.0])


def _same_up_to_scale(A, B):
    A, B = A / np.linalg.norm(A), B / np.linalg.norm(B)
    return min(np.abs(A - B).max(), np.abs(A + B).max())


def _true_E(R, t):
    t = np.asarray(t, np.float64)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return tx @ R


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_9pt_recovers_E_and_lam_exactly(seed):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(scale=0.1, size=3)).as_matrix()
    t = rng.normal(size=3)
    lam = rng.uniform(-0.9, -0.1)
    x1, x2, _, _ = make_scene(seed, R, t, 9, lam=lam, depth=(3.0, 30.0))
    Es, lams = twoview.radial_essential_9pt(x1, x2)
    assert Es.shape == (len(lams), 3, 3) and 1 <= len(lams) <= 6
    k = int(np.argmin(np.abs(lams - lam)))
    assert abs(lams[k] - lam) < 1e-8
    assert _same_up_to_scale(Es[k], _true_E(R, t)) < 1e-8


def test_9pt_finds_lam_zero_for_a_pinhole_camera():
    # lam = 0 makes D1 itself singular: a solver inverting D1 would lose this root.
    x1, x2, _, _ = make_scene(5, GENERAL_R, GENERAL_T, 9, lam=0.0)
    Es, lams = twoview.radial_essential_9pt(x1, x2)
    k = int(np.argmin(np.abs(lams)))
    assert abs(lams[k]) < 1e-8
    assert _same_up_to_scale(Es[k], _true_E(GENERAL_R, GENERAL_T)) < 1e-8


def test_9pt_rejects_bad_input():
    with pytest.raises(ValueError, match="N >= 9"):
        twoview.radial_essential_9pt(np.zeros((8, 2)), np.zeros((8, 2)))
    with pytest.raises(ValueError, match="exactly 9"):
        twoview.radial_essential_9pt(np.zeros((10, 2)), np.zeros((10, 2)))
    with pytest.raises(ValueError, match="x2"):
        twoview.radial_essential_9pt(np.zeros((9, 2)), np.full((9, 2), np.nan))
    with pytest.raises(ValueError, match="match"):
        twoview.ransac_radial_essential(0, np.zeros((12, 2)), np.zeros((10, 2)))


def test_forward_motion_pencil_is_singular_for_every_lam():
    lams = np.linspace(-1.5, 0.5, 21)
    x1, x2, _, _ = make_scene(3, np.eye(3), FORWARD_T, 50)
    forward = twoview.pencil_spectrum(x1, x2, lams)[:, -1]
    assert forward.max() < 1e-12
    # The same scene seen under general motion: D(lam) is singular only at its roots.
    x1, x2, _, _ = make_scene(3, GENERAL_R, GENERAL_T, 50)
    general = twoview.pencil_spectrum(x1, x2, lams)[:, -1]
    far = np.abs(lams - LAM) > 0.2
    assert general[far].min() > 1e-6
    assert twoview.pencil_spectrum(x1, x2, [LAM])[0, -1] < 1e-12


def _numeric_sampson(E, lam, a, b, h=1e-7):
    """|c| / |grad c| with the gradient by central differences over (x1, y1, x2, y2)."""

    def c(p):
        q1 = np.array([p[0], p[1], 1 + lam * (p[0] ** 2 + p[1] ** 2)])
        q2 = np.array([p[2], p[3], 1 + lam * (p[2] ** 2 + p[3] ** 2)])
        return q2 @ E @ q1

    p = np.r_[a, b]
    grad = np.array([(c(p + h * e) - c(p - h * e)) / (2 * h) for e in np.eye(4)])
    return abs(c(p)) / np.linalg.norm(grad)


def test_sampson_distance_is_the_distorted_plane_first_order_distance():
    x1, x2, _, _ = make_scene(4, GENERAL_R, GENERAL_T, 20)
    E = _true_E(GENERAL_R, GENERAL_T)
    assert twoview.sampson_distance(E, LAM, x1, x2).max() < 1e-12
    rng = np.random.default_rng(4)
    x2_noisy = x2 + rng.normal(0, 2.0 / F_PX, x2.shape)
    got = twoview.sampson_distance(E, LAM, x1, x2_noisy)
    want = [_numeric_sampson(E, LAM, a, b) for a, b in zip(x1, x2_noisy, strict=True)]
    np.testing.assert_allclose(got, want, rtol=1e-6)
    # Batched models agree with one at a time, and E's scale does not matter.
    batched = twoview.sampson_distance(np.stack([E, 2 * E]), np.array([LAM, -0.1]), x1, x2_noisy)
    np.testing.assert_allclose(batched[0], got, rtol=1e-12)
    np.testing.assert_allclose(batched[1], twoview.sampson_distance(E, -0.1, x1, x2_noisy))


def test_ransac_recovers_lam_with_outliers_and_noise():
    x1, x2, _, inlier = make_scene(
        7, GENERAL_R, GENERAL_T, 400, noise_px=0.5, outliers=0.3, depth=(3.0, 25.0)
    )
    options = twoview.RansacOptions(threshold=1.5 / F_PX)
    estimate = twoview.ransac_radial_essential(0, x1, x2, options=options)
    assert abs(estimate.lam - LAM) / abs(LAM) < 0.02
    assert twoview.rotation_error_deg(estimate.R, GENERAL_R) < 0.3
    assert twoview.translation_error_deg(estimate.t, GENERAL_T) < 2.0
    # Inliers found are true matches, and nearly all true matches are found.
    assert np.mean(inlier[estimate.inliers]) > 0.97
    assert np.mean(estimate.inliers[inlier]) > 0.95
    assert -1.0 <= estimate.minimal_lam <= 0.0


def test_ransac_keeps_lam_in_range():
    # Pincushion data with the paper's range [-1, 0]: every estimate stays inside the range.
    x1, x2, _, _ = make_scene(8, GENERAL_R, GENERAL_T, 100, lam=0.3, noise_px=0.5)
    estimate = twoview.ransac_radial_essential(0, x1, x2)
    if estimate is not None:
        assert -1.0 <= estimate.lam <= 0.0 and -1.0 <= estimate.minimal_lam <= 0.0
    narrow = twoview.RansacOptions(lam_range=(-0.5, -0.3))
    x1, x2, _, _ = make_scene(8, GENERAL_R, GENERAL_T, 100, noise_px=0.5)
    estimate = twoview.ransac_radial_essential(0, x1, x2, options=narrow)
    assert -0.5 <= estimate.lam <= -0.3


def _lam_spread(t, trials=8):
    options = twoview.RansacOptions(max_iterations=200)
    lams = []
    for trial in range(trials):
        x1, x2, _, _ = make_scene(100 + trial, np.eye(3), t, 100, noise_px=0.5)
        lams.append(twoview.ransac_radial_essential(trial, x1, x2, options=options).lam)
    return np.std(lams)


def test_forward_motion_spreads_lam_ten_times_more_than_lateral():
    forward, lateral = _lam_spread(FORWARD_T), _lam_spread(LATERAL_T)
    print(f"lam spread: forward {forward:.4f}, lateral {lateral:.4f}")
    assert forward >= 10 * lateral
    assert forward > 0.1  # spread over the range [-1, 0], not just noisy


def test_relative_pose_and_cheirality():
    x1, x2, z1, _ = make_scene(9, GENERAL_R, GENERAL_T, 60)
    R, t, in_front = twoview.relative_pose(_true_E(GENERAL_R, GENERAL_T), LAM, x1, x2)
    assert in_front.all()
    np.testing.assert_allclose(R, GENERAL_R, atol=1e-10)
    np.testing.assert_allclose(t, GENERAL_T / np.linalg.norm(GENERAL_T), atol=1e-10)
    # The other three decompositions put points behind a camera.
    Rs, ts = twoview.pose_candidates(_true_E(GENERAL_R, GENERAL_T))
    for R_other, t_other in zip(Rs, ts, strict=True):
        if np.allclose(R_other, R) and np.allclose(t_other, t):
            continue
        z_a, z_b = twoview.triangulate_depths(
            R_other,
            t_other,
            np.c_[_undistort(x1, LAM), np.ones(60)],
            np.c_[_undistort(x2, LAM), np.ones(60)],
        )
        assert np.mean((z_a > 0) & (z_b > 0)) < 0.5
    # Triangulated depths are the true depths in units of |t|.
    u1, u2 = (np.c_[_undistort(x, LAM), np.ones(len(x))] for x in (x1, x2))
    depth1, _ = twoview.triangulate_depths(R, t, u1, u2)
    np.testing.assert_allclose(depth1 * np.linalg.norm(GENERAL_T), z1, rtol=1e-8)


@pytest.mark.parametrize("fake_lam", [-1.0, -0.6, 0.0, 0.2])
def test_fake_depth_reproduces_forward_observations(fake_lam):
    x1, x2, z1, _ = make_scene(10, np.eye(3), FORWARD_T, 200, depth=(3.0, 60.0))
    fake = twoview.forward_fake_depth(z1, x1, x2, lam1=LAM, fake_lam1=fake_lam)
    # The fake scene, projected here with this file's own model after a unit forward step.
    X1 = np.c_[_undistort(x1, fake_lam), np.ones(len(x1))] * fake[:, None]
    X2 = X1 + FORWARD_T
    assert np.all(X2[:, 2] > 0)
    reprojected = _distort(X2[:, :2] / X2[:, 2:], fake_lam)
    assert np.abs(reprojected - x2).max() * F_PX < 1e-9
    if fake_lam != LAM:
        assert np.median(np.abs(fake / z1 - 1.0)) > 1e-3  # a different scene explains the same
    # The module's own forward projection agrees.
    s_d2, valid = twoview.forward_motion_observations(fake, x1, lam1=fake_lam)
    assert valid.all() and np.abs(s_d2 - x2).max() < 1e-12


def test_fake_depth_with_the_true_distortion_is_the_true_depth():
    x1, x2, z1, _ = make_scene(11, np.eye(3), FORWARD_T, 50)
    np.testing.assert_allclose(
        twoview.forward_fake_depth(z1, x1, x2, lam1=LAM, fake_lam1=LAM), z1, rtol=1e-12
    )
