"""Synthetic cameras: feasibility (closed form against brute force), labels, keys, the warp."""

import dataclasses
import json
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.geometry.camera import Camera
from jaxcal.geometry.distortion import distort
from jaxcal.geometry.warp import distortion_map
from jaxcal.synthesis.synth import (
    KITTI_HW,
    SynthesisRanges,
    kitti_intrinsics,
    min_feasible_focal,
    min_feasible_lam,
    random_mirror,
    reachable_fraction,
    required_source_extent,
    sample_cameras,
    synthesize,
)

# A KITTI-like source at a fifth of the size: same field of view, tiny arrays.
SRC_HW, OUT_HW = (75, 248), (32, 96)
K_SMALL = np.array([[144.3, 0, 121.7], [0, 144.3, 34.4], [0, 0, 1]], np.float32)

synthesize_jit = jax.jit(
    synthesize, static_argnames=("out_hw", "ranges", "variants", "supersample")
)
distortion_map_jit = jax.jit(distortion_map, static_argnums=2)
_sample_jit = jax.jit(
    sample_cameras, static_argnums=(1, 3), static_argnames=("out_hw", "ranges", "draw")
)


def sample(key, n, K, src_hw, **options):
    return _sample_jit(key, n, K, src_hw, **options)


def source_pixels(cameras, K, out_hw):
    x, y, valid = distortion_map_jit(jnp.asarray(K), cameras, out_hw)
    return np.asarray(x), np.asarray(y), np.asarray(valid)


def inside_source(x, y, src_hw):
    return (x >= 0) & (x <= src_hw[1] - 1) & (y >= 0) & (y <= src_hw[0] - 1)


def test_sampled_cameras_read_only_inside_the_source():
    cameras = sample(jax.random.key(0), 400, K_SMALL, SRC_HW, out_hw=OUT_HW)
    x, y, valid = source_pixels(cameras, K_SMALL, OUT_HW)
    assert valid.all()
    assert inside_source(x, y, SRC_HW).all()


def test_min_feasible_focal_is_tight_against_a_brute_force_pixel_check():
    rng = np.random.default_rng(0)
    n = 64
    cx, cy = rng.uniform(0.45, 0.55, n), rng.uniform(0.45, 0.55, n)
    lam = np.concatenate([rng.uniform(-1.0, 0.0, n // 2), rng.uniform(0.0, 1.5, n // 2)])
    f_min = np.asarray(min_feasible_focal(K_SMALL, SRC_HW, cx, cy, lam, out_hw=OUT_HW))
    for scale, expect_inside in ((1.0, True), (0.995, False)):
        cameras = Camera(jnp.asarray(f_min * scale, jnp.float32), cx, cy, lam)
        x, y, valid = source_pixels(cameras, K_SMALL, OUT_HW)
        fits = (valid & inside_source(x, y, SRC_HW)).reshape(n, -1).all(axis=1)
        np.testing.assert_array_equal(fits, np.full(n, expect_inside))


def test_labels_stay_in_range_and_lam_stays_uniform_for_kitti():
    ranges = SynthesisRanges()
    cameras = sample(jax.random.key(1), 20_000, kitti_intrinsics(), KITTI_HW)
    for name in ("f", "cx", "cy", "lam"):
        values = np.asarray(getattr(cameras, name))
        low, high = getattr(ranges, name)
        assert values.min() >= low and values.max() <= high, name
    # KITTI fits lam = -1 at f = 1.8, so lam is never shrunk: its quartiles are uniform's.
    quartiles = np.quantile(np.asarray(cameras.lam), [0.25, 0.5, 0.75])
    np.testing.assert_allclose(quartiles, [-0.75, -0.5, -0.25], atol=0.02)
    # f is pushed up where barrel distortion is strong (the feasible f interval shrinks).
    f, lam = np.asarray(cameras.f), np.asarray(cameras.lam)
    assert np.median(f[lam < -0.8]) > np.median(f[lam > -0.2]) + 0.1
    assert f[lam < -0.8].min() > f[lam > -0.2].min() + 0.1


def test_lam_is_shrunk_when_no_focal_in_range_fits():
    ranges = SynthesisRanges(f=(0.6, 0.9))
    cameras = sample(jax.random.key(2), 500, K_SMALL, SRC_HW, out_hw=OUT_HW, ranges=ranges)
    lam = np.asarray(cameras.lam)
    assert lam.min() > -1.0 + 0.05  # the strongest barrel values do not fit at f <= 0.9
    x, y, valid = source_pixels(cameras, K_SMALL, OUT_HW)
    assert valid.all() and inside_source(x, y, SRC_HW).all()
    shrunk = np.asarray(cameras.f) == np.float32(0.9)
    assert shrunk.any()


def test_f_first_draw_keeps_f_uniform_and_every_pixel_inside():
    # A wide source (f_px / W = 0.3): f = 0.5 fits without distortion at every principal point.
    K_wide = np.array([[74.4, 0, 123.5], [0, 74.4, 37.0], [0, 0, 1]], np.float32)
    ranges = SynthesisRanges(f=(0.5, 1.8))
    both = {d: sample(jax.random.key(3), 20_000, K_wide, SRC_HW, out_hw=OUT_HW, ranges=ranges,
                      draw=d) for d in ("lam_first", "f_first")}  # fmt: skip
    f = np.asarray(both["f_first"].f)
    np.testing.assert_allclose(np.quantile(f, [0.1, 0.25, 0.5]), [0.63, 0.825, 1.15], atol=0.02)
    assert np.quantile(np.asarray(both["lam_first"].f), 0.1) > 0.63 + 0.03  # thin at low f
    x, y, valid = source_pixels(both["f_first"], K_wide, OUT_HW)
    assert valid.all() and inside_source(x, y, SRC_HW).all()
    # lam fills exactly its feasible interval at each f: the strongest only at large f.
    lam = np.asarray(both["f_first"].lam)
    assert lam.min() >= -1.0 and lam.max() <= 0.0 and lam.min() < -0.98
    cameras = both["f_first"]
    floor = np.asarray(min_feasible_lam(K_wide, SRC_HW, cameras.cx, cameras.cy, cameras.f,
                                        out_hw=OUT_HW))  # fmt: skip
    assert np.all(lam >= np.maximum(floor, -1.0) - 1e-6)
    low = f < 0.6
    assert np.median(lam[low] / np.maximum(floor[low], -1.0)) == pytest.approx(0.5, abs=0.03)


def test_pincushion_ranges_are_feasible_too():
    ranges = SynthesisRanges(lam=(-0.5, 1.0))
    cameras = sample(jax.random.key(3), 300, K_SMALL, SRC_HW, out_hw=OUT_HW, ranges=ranges)
    x, y, valid = source_pixels(cameras, K_SMALL, OUT_HW)
    assert (np.asarray(cameras.lam) > 0.5).any()
    assert valid.all() and inside_source(x, y, SRC_HW).all()


def test_synthesize_every_pixel_is_valid_and_variants_follow_their_source():
    # Constant-colour sources: any pixel read outside (0) or from the wrong source shows up.
    colours = np.array([[255, 0, 0], [0, 255, 0], [40, 80, 200]], np.uint8)
    images = np.broadcast_to(colours[:, None, None, :], (3, *SRC_HW, 3)).copy()
    out, cameras = synthesize_jit(jax.random.key(4), images, K_SMALL, OUT_HW, variants=4)
    assert out.shape == (12, *OUT_HW, 3) and out.dtype == jnp.float32
    assert cameras.f.shape == (12,)
    expected = np.repeat(colours.astype(np.float32) / 255, 4, axis=0)[:, None, None, :]
    np.testing.assert_allclose(np.asarray(out), np.broadcast_to(expected, out.shape), atol=1e-6)


def test_synthesize_is_reproducible_from_the_key_and_keys_differ():
    rng = np.random.default_rng(5)
    images = rng.integers(0, 256, (2, *SRC_HW, 3), dtype=np.uint8)
    first = synthesize_jit(jax.random.key(7), images, K_SMALL, OUT_HW)
    again = synthesize_jit(jax.random.key(7), images, K_SMALL, OUT_HW)
    other = synthesize_jit(jax.random.key(8), images, K_SMALL, OUT_HW)
    np.testing.assert_array_equal(np.asarray(first[0]), np.asarray(again[0]))
    np.testing.assert_array_equal(np.asarray(first[1].lam), np.asarray(again[1].lam))
    assert not np.allclose(np.asarray(first[1].f), np.asarray(other[1].f))
    assert np.abs(np.asarray(first[0]) - np.asarray(other[0])).mean() > 0.01


@pytest.mark.parametrize("supersample", [1, 3])
def test_labels_agree_with_where_a_source_point_lands(supersample):
    # A bright dot at a known source pixel must appear where the label camera projects it
    # (supersampled: after the block mean moved the pixel centres).
    point = np.array([131.0, 39.0])
    y, x = np.mgrid[0 : SRC_HW[0], 0 : SRC_HW[1]]
    dot = np.exp(-((x - point[0]) ** 2 + (y - point[1]) ** 2) / (2 * 1.5**2))
    images = np.repeat(dot[None, ..., None], 3, axis=-1).astype(np.float32)
    out, cameras = synthesize_jit(
        jax.random.key(9), images, K_SMALL, OUT_HW, variants=6, supersample=supersample
    )
    s_u = (point - K_SMALL[:2, 2]) / K_SMALL[0, 0]
    checked = 0
    for i in range(6):
        camera = jax.tree.map(lambda v, i=i: float(v[i]), cameras)
        s_d, _ = distort(jnp.asarray(s_u, jnp.float32), camera.lam)
        expected = np.asarray(camera.normalized_to_pixel(s_d, OUT_HW))
        inside = (expected >= 4).all() and (expected <= np.array(OUT_HW[::-1]) - 5).all()
        if not inside:
            continue  # the dot is (partly) outside this camera's field of view
        checked += 1
        weights = np.asarray(out[i, ..., 0])
        weights = np.where(weights > 0.2 * weights.max(), weights, 0.0)
        oy, ox = np.mgrid[0 : OUT_HW[0], 0 : OUT_HW[1]]
        centroid = np.array([(ox * weights).sum(), (oy * weights).sum()]) / weights.sum()
        np.testing.assert_allclose(centroid, expected, atol=0.5)
    assert checked >= 5


def _dot_source(point):
    y, x = np.mgrid[0 : SRC_HW[0], 0 : SRC_HW[1]]
    dot = np.exp(-((x - point[0]) ** 2 + (y - point[1]) ** 2) / (2 * 1.5**2))
    return np.repeat(dot[None, ..., None], 3, axis=-1).astype(np.float32)


def test_a_mirrored_image_is_the_mirrored_scene_through_its_mirrored_label():
    # The source dot's ray, mirrored (x -> -x on the normalized plane), must land where the
    # mirrored image shows the dot, through the label random_mirror gives it.
    point = np.array([131.0, 39.0])
    out, cameras = synthesize_jit(
        jax.random.key(9), _dot_source(point), K_SMALL, OUT_HW, variants=6
    )
    mirrored, cx = random_mirror(jax.random.key(0), out, cameras.cx, 1.0)
    np.testing.assert_array_equal(mirrored, np.asarray(out)[:, :, ::-1])
    s_u = (point - K_SMALL[:2, 2]) / K_SMALL[0, 0] * np.array([-1.0, 1.0])
    checked = 0
    for i in range(6):
        camera = Camera(
            float(cameras.f[i]), float(cx[i]), float(cameras.cy[i]), float(cameras.lam[i])
        )
        s_d, _ = distort(jnp.asarray(s_u, jnp.float32), camera.lam)
        expected = np.asarray(camera.normalized_to_pixel(s_d, OUT_HW))
        if not ((expected >= 4).all() and (expected <= np.array(OUT_HW[::-1]) - 5).all()):
            continue
        checked += 1
        weights = np.asarray(mirrored[i, ..., 0])
        weights = np.where(weights > 0.2 * weights.max(), weights, 0.0)
        oy, ox = np.mgrid[0 : OUT_HW[0], 0 : OUT_HW[1]]
        centroid = np.array([(ox * weights).sum(), (oy * weights).sum()]) / weights.sum()
        np.testing.assert_allclose(centroid, expected, atol=0.5)  # 1 - cx would be 1 px off
    assert checked >= 4


def test_random_mirror_flips_a_fraction_and_leaves_the_rest():
    images = jax.random.uniform(jax.random.key(1), (64, 4, 8, 3))
    cx = jax.random.uniform(jax.random.key(2), (64,), minval=0.45, maxval=0.55)
    same, same_cx = random_mirror(jax.random.key(3), images, cx, 0.0)
    np.testing.assert_array_equal(same, images)
    np.testing.assert_array_equal(same_cx, cx)
    out, out_cx = random_mirror(jax.random.key(3), images, cx, 0.5)
    flipped = np.asarray(out_cx != cx)
    assert 16 < flipped.sum() < 48
    np.testing.assert_array_equal(np.asarray(out)[flipped], np.asarray(images)[flipped][:, :, ::-1])
    np.testing.assert_array_equal(np.asarray(out)[~flipped], np.asarray(images)[~flipped])
    np.testing.assert_allclose(np.asarray(out_cx)[flipped], 7 / 8 - np.asarray(cx)[flipped])


def test_supersampled_synthesis_is_the_area_resize_of_the_larger_warp():
    rng = np.random.default_rng(11)
    images = rng.integers(0, 256, (2, *SRC_HW, 3), dtype=np.uint8)
    key, factor = jax.random.key(3), 2
    large_hw = (OUT_HW[0] * factor, OUT_HW[1] * factor)
    large, large_cameras = synthesize_jit(key, images, K_SMALL, large_hw, variants=2)
    small, cameras = synthesize_jit(key, images, K_SMALL, OUT_HW, variants=2, supersample=factor)
    assert small.shape == (4, *OUT_HW, 3)
    for warped, reduced in zip(np.asarray(large), np.asarray(small), strict=True):
        area = cv2.resize(warped, OUT_HW[::-1], interpolation=cv2.INTER_AREA)
        np.testing.assert_allclose(reduced, area, atol=1e-5)
    resized = large_cameras.resize(large_hw, OUT_HW)
    for name in ("f", "cx", "cy", "lam"):
        np.testing.assert_allclose(getattr(cameras, name), getattr(resized, name), rtol=1e-6)
    # The same normalized focal lengths, principal points a fraction of a pixel apart.
    np.testing.assert_allclose(cameras.f, large_cameras.f, rtol=1e-6)
    np.testing.assert_allclose(cameras.cx, large_cameras.cx, atol=1.0 / OUT_HW[1])


def test_supersampling_removes_the_aliasing_of_a_wide_camera():
    # Fine stripes (period 2.5 source pixels) seen by a camera that shrinks them below the
    # output's Nyquist limit: point sampling turns them into false low-frequency bands, the
    # area filter averages them to their mean.
    x = np.arange(SRC_HW[1])
    stripes = (0.5 + 0.5 * np.sin(2 * np.pi * x / 2.5)).astype(np.float32)
    images = np.broadcast_to(stripes[None, None, :, None], (1, *SRC_HW, 3)).copy()
    wide = SynthesisRanges(f=(0.8, 0.8), lam=(0.0, 0.0))
    point, _ = synthesize_jit(jax.random.key(0), images, K_SMALL, OUT_HW, ranges=wide)
    area, _ = synthesize_jit(jax.random.key(0), images, K_SMALL, OUT_HW, ranges=wide, supersample=4)
    assert np.asarray(point).std() > 0.2
    assert np.asarray(area).std() < 0.5 * np.asarray(point).std()


def test_required_source_extent_makes_the_whole_box_reachable():
    ranges, out_hw = SynthesisRanges(), (320, 960)
    need = required_source_extent(out_hw, ranges)
    # The hardest corner at f = 0.6, lam = -1 is close to the pole: a very wide source.
    assert 160 < need["horizontal_fov_deg"] < 180
    # A pinhole source covering exactly that extent (plus a pixel) reaches the whole box ...
    extent = need["extent"]
    f_src = 100.0
    cx_src, cy_src = extent["left"] * f_src + 1, extent["top"] * f_src + 1
    size = (
        math.ceil(cy_src + extent["bottom"] * f_src + 2),
        math.ceil(cx_src + extent["right"] * f_src + 2),
    )
    K_wide = np.array([[f_src, 0, cx_src], [0, f_src, cy_src], [0, 0, 1]], np.float32)
    assert reachable_fraction(K_wide, size, out_hw=out_hw, ranges=ranges)["box"] > 1 - 1e-6
    # ... and KITTI reaches only part of it, with every lam reachable at some f.
    kitti = reachable_fraction(kitti_intrinsics(), KITTI_HW, out_hw=out_hw, ranges=ranges)
    assert 0.6 < kitti["box"] < 0.9 and kitti["lam_reachable"] == 1.0
    sampled = reachable_fraction(
        kitti_intrinsics(), KITTI_HW, out_hw=out_hw, ranges=ranges, samples=20_000
    )
    assert abs(sampled["box"] - kitti["box"]) < 0.01
    # Without distortion the required extent is plain pinhole geometry.
    flat = required_source_extent(out_hw, dataclasses.replace(ranges, lam=(0.0, 0.0)))
    assert flat["extent"]["right"] == pytest.approx((959 - 0.45 * 960) / (0.6 * 960))


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: synthesize(jax.random.key(0), np.zeros((2, 8, 8), np.uint8), np.eye(3)), "shape"),
        (
            lambda: synthesize(
                jax.random.key(0), np.zeros((1, 8, 8, 3), np.uint8), np.eye(3), (4, 4), variants=0
            ),
            "variants",
        ),
        (
            lambda: synthesize(
                jax.random.key(0), np.zeros((2, 8, 8, 3), np.uint8), np.stack([np.eye(3)] * 3)
            ),
            "3 matrices for 2 images",
        ),
        # A telephoto source cannot fill even the narrowest output camera.
        (
            lambda: synthesize(
                jax.random.key(0),
                np.zeros((1, *SRC_HW, 3), np.uint8),
                np.diag([2000.0, 2000.0, 1.0]) + np.array([[0, 0, 124], [0, 0, 37], [0, 0, 0]]),
                OUT_HW,
            ),
            "too narrow",
        ),
        (
            lambda: synthesize(
                jax.random.key(0),
                np.zeros((1, 8, 8, 3), np.uint8),
                np.eye(3),
                (4, 4),
                supersample=0,
            ),
            "supersample must be an integer >= 1, got 0",
        ),
        (lambda: SynthesisRanges(f=(1.0, 0.5)), "low <= high"),
        (
            lambda: sample_cameras(jax.random.key(0), 2, K_SMALL, SRC_HW, draw="focal"),
            "camera draw must be one of",
        ),
        (
            lambda: sample_cameras(
                jax.random.key(0),
                2,
                K_SMALL,
                SRC_HW,
                draw="f_first",
                ranges=SynthesisRanges(lam=(-0.5, 0.5)),
            ),  # fmt: skip
            "needs barrel ranges",
        ),
        (lambda: SynthesisRanges(cx=(0.0, 0.5)), "inside"),
        (lambda: SynthesisRanges(lam=(float("nan"), 0.0)), "finite"),
    ],
)
def test_bad_input_raises_a_clear_value_error(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_demo_writes_the_sheet_and_the_cameras(tmp_path, capsys):
    from jaxcal import demo

    assert demo.main(["--out", str(tmp_path), "--variants", "3", "--seed", "1"]) == 0
    summary = json.loads((tmp_path / "cameras.json").read_text())
    assert len(summary["cameras"]) == 3
    sheet = cv2.imread(str(tmp_path / "synthesis.png"))
    assert sheet is not None and sheet.shape[1] == 960
    ranges = SynthesisRanges()
    for camera in summary["cameras"]:
        assert ranges.f[0] <= camera["f"] <= ranges.f[1]
        assert camera["K"][0][0] == pytest.approx(camera["f"] * 960, rel=1e-4)
    assert "lam" in capsys.readouterr().out


def test_drawn_street_image_is_calibrated_by_its_K():
    from jaxcal.demo import street_image

    image, K = street_image()
    assert image.shape == (*KITTI_HW, 3) and image.dtype == np.uint8
    # The right edge line lies on the ground (y = 1.6 m) at x = 3.7 m: its pinhole image is the
    # straight line u - cx = (3.7 / 1.6) (v - cy). Find it row by row as the white run.
    f, cx, cy = float(K[0, 0]), float(K[0, 2]), float(K[1, 2])
    for v in range(int(cy) + 40, KITTI_HW[0], 25):
        expected = cx + 3.7 / 1.6 * (v - cy)
        if expected > KITTI_HW[1] - 5:
            break
        row = image[v, :, :].astype(int)
        columns = np.arange(KITTI_HW[1])
        white = np.flatnonzero((row.min(axis=1) > 200) & (np.abs(columns - expected) < 15))
        assert white.size, v
        assert abs(white.mean() - expected) < 1.5, (v, white.mean(), expected)
    assert f == pytest.approx(721.5)


def test_cli_reports_which_label_each_draw_keeps_uniform(capsys):
    from jaxcal.synthesis import synth

    source = ["--source", "400", "1040", "0.35", "--out-hw", "64", "192", "--n", "20000"]
    ks = {}
    for draw in ("lam_first", "f_first"):
        synth.main([*source, "--focal-range", "0.5", "1.8", "--draw", draw])
        labels = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["labels"]
        ks[draw] = {name: labels[name]["ks_to_uniform"] for name in ("f", "lam")}
    assert ks["lam_first"]["lam"] < 0.02 < 0.05 < ks["lam_first"]["f"]
    assert ks["f_first"]["f"] < 0.02 < 0.04 < ks["f_first"]["lam"]
    with pytest.raises(SystemExit):
        synth.main(["--draw", "f_first", "--focal-range", "0.5"])


# synthesize however a user writes it: arguments captured (numpy or jax arrays) or passed, under
# jit, vmap and both; every form gives the eager result.
def _synth_forms():
    def call(k, images, K):
        return synthesize(k, images, K, OUT_HW)

    return {
        "eager": lambda k, im, K: call(k, im, K),
        "jit captured numpy": lambda k, im, K: jax.jit(lambda k: call(k, im, K))(k),
        "jit captured jax": lambda k, im, K: _jit_captured_jax(call, k, im, K),
        "jit passed": lambda k, im, K: jax.jit(call)(k, im, K),
        "vmap captured": lambda k, im, K: _first(jax.vmap(lambda k: call(k, im, K))(_two(k))),
        "jit vmap captured": lambda k, im, K: _first(
            jax.jit(jax.vmap(lambda k: call(k, im, K)))(_two(k))
        ),
        "jit vmap passed": lambda k, im, K: _first(
            jax.jit(jax.vmap(call, in_axes=(0, None, None)))(_two(k), im, K)
        ),
    }


def _jit_captured_jax(call, key, images, K):
    images, K = jnp.asarray(images), jnp.asarray(K)  # device arrays, concrete
    return jax.jit(lambda k: call(k, images, K))(key)


def _two(key):
    return jnp.stack([key, key])


def _first(result):
    return jax.tree.map(lambda a: a[0], result)


@pytest.mark.parametrize("form", list(_synth_forms()))
def test_synthesize_jits_and_vmaps_with_captured_or_passed_arguments(form):
    images = np.random.default_rng(0).random((2, *SRC_HW, 3)).astype(np.float32)
    key = jax.random.key(3)
    expected_images, expected = synthesize(key, images, K_SMALL, OUT_HW)
    got_images, got = _synth_forms()[form](key, images, K_SMALL)
    np.testing.assert_allclose(np.asarray(got_images), np.asarray(expected_images), atol=1e-4)
    np.testing.assert_allclose(np.asarray(got.f), np.asarray(expected.f), rtol=1e-5)


def test_a_narrow_source_captured_under_jit_is_still_refused():
    images = np.zeros((1, *SRC_HW, 3), np.float32)
    narrow = jnp.asarray(K_SMALL * np.array([[4, 1, 1], [1, 4, 1], [1, 1, 1]], np.float32))
    with pytest.raises(ValueError, match="too narrow"):
        jax.jit(lambda k: synthesize(k, images, narrow, OUT_HW))(jax.random.key(0))
