"""The plumb-line baseline on synthetic images with straight lines distorted by a known camera.

The images are made here with numpy and ``cv2.remap``, independently of ``jaxcal.geometry.warp``:
lines and rectangles drawn (antialiased) on a pinhole canvas, then pulled through the division model
of the test camera (output pixel -> ``s_d`` -> ``s_u = s_d / (1 + lam |s_d|^2)`` -> canvas)."""

import math

import cv2
import numpy as np
import pytest

from jaxcal.calibration import lines


def _pull_through_division_model(hw, f, lam, centre, draw):
    """The distorted ``hw`` image of a pinhole canvas painted by ``draw(canvas, centre, f_px)``
    with the same focal length; the canvas is as large as the undistorted field of view."""
    height, width = hw
    f_px = f * width
    centre = np.asarray(centre, np.float64)
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    s_d = np.stack([(xs - centre[0]) / f_px, (ys - centre[1]) / f_px], -1)
    s_u = s_d / (1.0 + lam * np.sum(s_d**2, -1))[..., None]
    reach = np.abs(s_u).reshape(-1, 2).max(0) * f_px
    canvas_hw = (int(2 * reach[1]) + 8, int(2 * reach[0]) + 8)
    canvas_centre = np.array([(canvas_hw[1] - 1) / 2, (canvas_hw[0] - 1) / 2])
    canvas = np.full(canvas_hw, 110, np.uint8)
    draw(canvas, canvas_centre, f_px)
    source = (canvas_centre + f_px * s_u).astype(np.float32)
    return cv2.remap(canvas, source[..., 0], source[..., 1], cv2.INTER_LINEAR)


def _random_lines(seed, density_hw):
    """A painter of rectangles (facades, windows) and long lines in every direction."""

    def draw(canvas, centre, f_px):
        rng = np.random.default_rng(seed)
        height, width = canvas.shape
        area = height * width / (density_hw[0] * density_hw[1])
        for _ in range(int(30 * area)):
            x0, y0 = rng.uniform(0, width), rng.uniform(0, height)
            size = rng.uniform(0.05, 0.25, 2) * density_hw[::-1]
            corner = (int(x0 + size[0]), int(y0 + size[1]))
            cv2.rectangle(canvas, (int(x0), int(y0)), corner, int(rng.integers(0, 255)), -1)
        for _ in range(int(40 * width / density_hw[1])):
            middle = rng.uniform(0, 1, 2) * (width, height)
            angle = rng.uniform(0, math.pi)
            half = 0.5 * rng.uniform(0.3, 1.0) * max(density_hw)
            step = half * np.array([math.cos(angle), math.sin(angle)])
            ends = [tuple(np.round(middle + sign * step).astype(int)) for sign in (-1, 1)]
            cv2.line(canvas, *ends, int(rng.integers(0, 255)), 3, cv2.LINE_AA)

    return draw


def line_image(hw, f, lam, *, seed=0, centre=None):
    centre = ((hw[1] - 1) / 2, (hw[0] - 1) / 2) if centre is None else centre
    return _pull_through_division_model(hw, f, lam, centre, _random_lines(seed, hw))


def _rotation(yaw, pitch, roll):
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    r_roll = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return r_roll @ r_pitch @ r_yaw


def manhattan_image(hw, f, lam, *, seed=0, n=150, angles=(0.5, -0.25, 0.05)):
    """Segments along three orthogonal scene axes seen by a camera turned by ``angles`` (yaw,
    pitch, roll in radians; by default three finite vanishing points)."""

    def draw(canvas, centre, f_px):
        rng = np.random.default_rng(seed)
        rotation = _rotation(*angles)
        for i in range(n):
            start = rng.uniform([-8, -4, 3], [8, 4, 20])
            step = np.zeros(3)
            step[i % 3] = rng.uniform(2, 6)
            a, b = rotation @ start, rotation @ (start + step)
            if min(a[2], b[2]) < 0.5:
                continue
            ends = [tuple(np.round(centre + f_px * p[:2] / p[2]).astype(int)) for p in (a, b)]
            cv2.line(canvas, *ends, int(rng.integers(0, 255)), 3, cv2.LINE_AA)

    centre = ((hw[1] - 1) / 2, (hw[0] - 1) / 2)
    return _pull_through_division_model(hw, f, lam, centre, draw)


def _relative_error(estimate, truth):
    return abs(estimate - truth) / abs(truth)


@pytest.mark.parametrize(
    ("hw", "f", "lam", "seed"),
    [((375, 1242), 0.58, -0.39, 0), ((320, 960), 1.0, -0.6, 1), ((480, 640), 0.7, -0.9, 2)],
)
def test_recovers_lambda_within_ten_percent(hw, f, lam, seed):
    result = lines.estimate_lambda(line_image(hw, f, lam, seed=seed), f=f)
    assert _relative_error(result["lam"], lam) < 0.10
    assert result["f"] is None and result["f_for_lam"] == f
    assert result["n_curves"] >= 20 and result["residual_px"] < 0.5
    assert result["cx"] == pytest.approx((hw[1] - 1) / 2 / hw[1])


def test_without_a_focal_length_lambda_is_unknown_but_k_diag_is_not():
    hw, f, lam = (480, 640), 0.9, -0.35
    result = lines.estimate_lambda(line_image(hw, f, lam, seed=3))
    assert result["lam"] is None and result["f"] is None and result["f_for_lam"] is None
    # k_diag is the distortion per half-diagonal: lam (R / f_px)^2 with R = 400 px here.
    assert _relative_error(result["k_diag"], lam * (400.0 / (f * 640)) ** 2) < 0.10
    assert _relative_error(lines.lam_from_k_diag(result["k_diag"], f, hw), lam) < 0.10


def test_undistorted_image_is_straight():
    from jaxcal.geometry.warp import undistort_image

    hw, f, lam = (480, 640), 0.9, -0.35
    image = line_image(hw, f, lam, seed=4)
    result = lines.estimate_lambda(image)
    camera = lines.camera_for_undistortion(result, hw)
    # Any focal length gives the same undistorted image: compare two.
    other = lines.camera_for_undistortion(result, hw, f=2.0)
    assert other.lam != camera.lam
    colour = np.repeat(image[..., None], 3, axis=2)
    straight, valid = undistort_image(colour, camera)
    straight_too, _ = undistort_image(colour, other)
    np.testing.assert_allclose(np.asarray(straight), np.asarray(straight_too), atol=2e-3)
    crop = np.asarray(straight)[60:-60, 80:-80]  # valid interior
    assert np.asarray(valid)[60:-60, 80:-80].all()
    again = lines.estimate_lambda(np.round(crop * 255).astype(np.uint8))
    assert abs(again["k_diag"]) < 0.1 * abs(result["k_diag"])


def test_two_pieces_of_one_line_that_merge_into_one_curve():
    """One straight edge whose contrast fades out in the middle: two curves, merged into one
    line in the outlier rounds. The estimate keeps the curves its weights belong to (it once
    indexed the merged set with the unmerged set's weights)."""
    ys, xs = np.mgrid[0:240, 0:720].astype(np.float64)
    contrast = np.clip((np.abs(xs - 360) - 20) / 80, 0, 1)
    image = np.round(120 + 80 * contrast * np.where(ys < 80 + 0.15 * xs, 1, -1)).astype(np.uint8)
    result = lines.estimate_lambda(image)
    assert result["n_candidates"] == 2 and result["n_curves"] == 2
    assert abs(result["k_diag"]) < 0.02  # the edge is straight
    assert result["residual_px"] < 0.5


def test_merging_in_blocks_joins_the_same_curves_as_all_pairs_at_once(monkeypatch):
    """The pairwise collinearity tests run a block of curves at a time; blocks of 7 (pairs
    across block boundaries everywhere) give the merge of one block holding every curve."""
    image = line_image((240, 720), 0.8, -0.4, seed=3)
    found = lines.detect_curves(image)
    curves = lines._CurveSet(found, np.array([359.5, 119.5]), 0.5 * math.hypot(240, 720))
    # The per-curve segment sums are np.bincount's.
    values = np.random.default_rng(0).normal(size=len(curves.points))
    np.testing.assert_allclose(
        curves.per_curve_sum(values), np.bincount(curves.ids, values), rtol=1e-12, atol=1e-12
    )
    merged = {}
    for block in (7, len(found)):
        monkeypatch.setattr(lines, "_MERGE_BLOCK", block)
        merged[block] = lines._merge_collinear(curves, -0.15)
    assert len(merged[7]) < len(found)  # some pieces were joined
    assert len(merged[7]) == len(merged[len(found)])
    for a, b in zip(merged[7], merged[len(found)], strict=True):
        np.testing.assert_array_equal(a, b)


def test_refines_an_off_centre_distortion_centre():
    hw, f, lam = (480, 640), 0.8, -0.5
    centre = (0.53 * 640, 0.46 * 480)
    image = line_image(hw, f, lam, seed=5, centre=centre)
    fixed = lines.estimate_lambda(image, f=f)
    refined = lines.estimate_lambda(image, f=f, refine_centre=True)
    assert refined["cx"] == pytest.approx(0.53, abs=0.01)
    assert refined["cy"] == pytest.approx(0.46, abs=0.01)
    assert _relative_error(refined["lam"], lam) < 0.10
    assert refined["residual_px"] < fixed["residual_px"]


def test_orthogonal_vanishing_points_give_the_focal_length():
    hw, f, lam = (480, 640), 0.8, -0.3
    result = lines.estimate_lambda(manhattan_image(hw, f, lam), vanishing_points=True)
    assert result["method"] == "lines+ovp"
    assert _relative_error(result["f"], f) < 0.10
    assert _relative_error(result["lam"], lam) < 0.10


def test_vanishing_pairs_report_each_points_angle_from_the_axis():
    hw, f, lam = (480, 640), 0.8, -0.3
    result = lines.estimate_lambda(manhattan_image(hw, f, lam), vanishing_points=True)
    rotation = _rotation(0.5, -0.25, 0.05)
    # A scene axis e_i points along the camera's rotation @ e_i: its angle from the optical axis.
    truth = sorted(math.degrees(math.acos(abs(rotation[2, i]))) for i in range(3))
    best = max(result["vanishing_pairs"], key=lambda pair: pair["support"])
    assert best["f"] == result["f"]
    axis_pairs = [(truth[0], truth[1]), (truth[0], truth[2]), (truth[1], truth[2])]
    for pair in result["vanishing_pairs"]:
        if _relative_error(pair["f"], f) < 0.05:  # a true orthogonal pair: two of the three axes
            found = sorted(pair["angles_deg"])
            assert any(np.allclose(found, axes, atol=3.0) for axes in axis_pairs)
            assert pair["support"] > 0


def test_robust_to_curved_clutter_noise_and_jpeg():
    hw, f, lam = (480, 640), 0.9, -0.35
    image = line_image(hw, f, lam, seed=6)
    rng = np.random.default_rng(0)
    for _ in range(25):  # circles: curves no distortion straightens
        centre = (int(rng.uniform(0, hw[1])), int(rng.uniform(0, hw[0])))
        cv2.circle(image, centre, int(rng.uniform(10, 120)), int(rng.integers(0, 255)), 2)
    noisy = np.clip(image + rng.normal(0, 4, image.shape), 0, 255).astype(np.uint8)
    _, jpeg = cv2.imencode(".jpg", noisy, [cv2.IMWRITE_JPEG_QUALITY, 80])
    result = lines.estimate_lambda(cv2.imdecode(jpeg, cv2.IMREAD_GRAYSCALE), f=f)
    assert _relative_error(result["lam"], lam) < 0.10
    assert result["n_curves"] < result["n_candidates"]  # some curves were rejected


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((1, 1, 3), np.uint8), "too small"),
        (np.zeros((64, 64, 2), np.uint8), "must be"),
        (np.full((100, 100, 3), 128, np.uint8), "too few"),
        (np.full((64, 64), np.nan, np.float32), "finite"),
    ],
)
def test_bad_images_raise_clear_errors(image, message):
    with pytest.raises(ValueError, match=message):
        lines.estimate_lambda(image)


def _supersampled_line_image(hw, f, lam, *, seed, centre):
    """:func:`line_image` rendered at twice the size and area-averaged down: the plain one's
    bilinear pull aliases the edges, which biases a centre fit by a few pixels."""
    big_hw = (2 * hw[0], 2 * hw[1])
    big = line_image(big_hw, f, lam, seed=seed, centre=(2 * centre[0] + 0.5, 2 * centre[1] + 0.5))
    return cv2.resize(big, hw[::-1], interpolation=cv2.INTER_AREA)


def test_frames_of_one_camera_pooled_pin_the_centre_and_lambda():
    hw, f, lam = (188, 621), 0.58, -0.39
    centre = (0.47 * 621, 0.54 * 188)  # 18 and 8 pixels from the image centre
    frames = [_supersampled_line_image(hw, f, lam, seed=seed, centre=centre) for seed in range(6)]
    pooled = lines.estimate_lambda_frames(frames, f=f)
    assert pooled["method"] == "lines-frames"
    assert (pooled["n_frames"], pooled["frames_with_curves"]) == (6, 6)
    assert pooled["cx"] * 621 == pytest.approx(centre[0], abs=2.5)
    assert pooled["cy"] * 188 == pytest.approx(centre[1], abs=2.5)
    assert _relative_error(pooled["lam"], lam) < 0.03
    # Without the centre refined, the fit keeps the image centre and k absorbs the offset.
    fixed = lines.estimate_lambda_frames(frames, f=f, refine_centre=False)
    assert (fixed["cx"], fixed["cy"]) == pytest.approx((310 / 621, 93.5 / 188))
    assert fixed["residual_px"] > pooled["residual_px"]


def test_one_frame_pooled_is_the_single_image_fit():
    image = line_image((188, 621), 0.7, -0.3, seed=3, centre=(300.0, 97.0))
    single = lines.estimate_lambda(image, f=0.7, refine_centre=True)
    pooled = lines.estimate_lambda_frames([image], f=0.7)
    for key in ("k_diag", "lam", "cx", "cy", "n_curves", "residual_px"):
        assert pooled[key] == pytest.approx(single[key], rel=1e-9)


def test_pooled_frames_reject_mixed_sizes_and_empty_input():
    a = line_image((188, 621), 0.7, -0.3, seed=1)
    b = line_image((200, 621), 0.7, -0.3, seed=2)
    with pytest.raises(ValueError, match="frame 1 is 621x200 pixels, the first 621x188"):
        lines.estimate_lambda_frames([a, b])
    with pytest.raises(ValueError, match="no frames"):
        lines.estimate_lambda_frames([])
    with pytest.raises(ValueError, match="too few straight structures"):
        lines.estimate_lambda_frames([np.full((188, 621), 90, np.uint8)] * 3)


def test_dark_bars_along_the_sides_are_not_taken_for_lines():
    # A capture card's frame (OpenCV's calibration samples have one): five dark rows at the top,
    # a black pixel on the other sides. Their inner edges are long straight lines in the image,
    # which would pull the fit to no distortion.
    hw, f, lam = (480, 640), 0.9, -0.35
    image = line_image(hw, f, lam, seed=2)
    image[:5] = np.array([1, 7, 5, 6, 2], np.uint8)[:, None]
    image[-1], image[:, 0], image[:, -1] = 1, 1, 1
    assert lines._content_box(image) == (1, 5, 1, 1)
    assert _relative_error(lines.estimate_lambda(image, f=f)["lam"], lam) < 0.10
    curves = lines.detect_curves(image)
    points = np.concatenate(curves)
    assert points[:, 1].min() >= 5 + 3 - 0.5 and points[:, 0].max() <= 640 - 1 - 1 - 3 + 0.5
