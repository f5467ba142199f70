"""``experiments.calibration``: errors and their summary by hand, the synthetic test set against an
independent warp, KITTI's ground truth from its calibration file, and a small run end to end."""

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

# The experiments are a top-level package beside jaxcal, not installed with it: `python -m pytest`
# finds them from the repository root, the `pytest` script needs the root on the path.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from test_inference import write_tiny_checkpoint
from test_kitti import write_date, write_drive
from test_lines import line_image

from experiments.calibration import data, metrics, networks
from experiments.calibration import run as calibration
from jaxcal.data import kitti
from jaxcal.geometry.camera import Camera

SOURCE_HW = (94, 310)
SOURCE_F = 0.3  # wide enough for the paper's ranges at the output size below
OUT_HW = (64, 192)  # the tiny network's input


class LineSource:
    """Calibrated pinhole images of straight lines (``lam = 0``), ``{"image", "K"}`` records."""

    def __init__(self, n):
        height, width = SOURCE_HW
        f_px = SOURCE_F * width
        self.K = np.array([[f_px, 0, (width - 1) / 2], [0, f_px, (height - 1) / 2], [0, 0, 1]])
        gray = [line_image(SOURCE_HW, SOURCE_F, 0.0, seed=i) for i in range(n)]
        self.images = [np.repeat(g[..., None], 3, axis=-1) for g in gray]

    def __len__(self):
        return len(self.images)

    def __getitem__(self, index):
        return {"image": self.images[index], "K": self.K.astype(np.float32)}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return str(write_tiny_checkpoint(tmp_path_factory.mktemp("model") / "tiny.safetensors"))


@pytest.fixture
def kitti_root(tmp_path):
    """The unrectified test drive (two 1392x512 frames) with the published calibration."""
    root = tmp_path / "kitti"
    date = write_date(root, "2011_10_03")
    write_drive(date, "2011_10_03_drive_0027", layout="extract", hw=(512, 1392), n_frames=2)
    return root


# ---- errors ---------------------------------------------------------------------------------


def test_relative_errors_and_percentiles_by_hand():
    labels = np.array([[1.0, 0.5, 0.5, -0.4]] * 4)
    predictions = np.array(
        [
            [1.1, 0.5, 0.55, -0.2],  # f 10 %, cy 10 %, lam 50 % (0.2 absolute)
            [0.8, 0.45, 0.5, -0.4],  # f 20 %, cx 10 %
            [np.nan, 0.5, 0.5, np.nan],  # no f, no lam: infinitely wrong
            [1.0, 0.6, 0.5, -0.5],  # cx 20 %, lam 25 %
        ]
    )
    per_image = metrics.errors(predictions, labels)
    np.testing.assert_allclose(per_image["f"], [0.1, 0.2, math.inf, 0.0], atol=1e-12)
    np.testing.assert_allclose(per_image["cx"], [0.0, 0.1, 0.0, 0.2], atol=1e-12)
    np.testing.assert_allclose(per_image["lam"], [0.5, 0.0, math.inf, 0.25], atol=1e-12)
    np.testing.assert_allclose(per_image["lam_abs"], [0.2, 0.0, math.inf, 0.1], atol=1e-12)
    # lam / f^2: -0.2 / 1.21 against -0.4; -0.4 / 0.64 against -0.4; -0.5 against -0.4
    expected = [abs(-0.2 / 1.21 + 0.4) / 0.4, abs(-0.4 / 0.64 + 0.4) / 0.4, math.inf, 0.25]
    np.testing.assert_allclose(per_image["lam_image"], expected, atol=1e-12)
    summary = metrics.summarize(per_image)
    # 'lower' order statistics of 4 values: the median is the 2nd smallest, p90 the 3rd.
    assert summary["f"] == {
        "p50": pytest.approx(0.1),
        "p90": pytest.approx(0.2),
        "failures": 1,
        "n": 4,
        "undefined": 0,
    }
    assert summary["lam"]["p50"] == pytest.approx(0.25) and summary["lam"]["p90"] == pytest.approx(
        0.5
    )
    assert summary["cx"]["failures"] == 0 and summary["cx"]["p90"] == pytest.approx(0.1)
    values, fraction = metrics.cdf(per_image["f"])
    np.testing.assert_allclose(values, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(fraction, [0.25, 0.5, 0.75])  # tops out at the estimated share
    # Most images without an estimate: the median itself is a failure.
    summary = metrics.summarize({**per_image, "f": np.array([0.1, math.inf, math.inf, math.inf])})
    assert summary["f"]["p50"] is None and summary["f"]["failures"] == 3


def test_relative_error_without_a_true_value_is_left_out():
    # A photograph without distortion: lam_true = 0, its relative error undefined, not a failure.
    labels = np.array([[1.0, 0.5, 0.5, 0.0], [1.0, 0.5, 0.5, -0.4], [1.0, 0.5, 0.5, -0.4]])
    predictions = np.array([[1.0, 0.5, 0.5, -0.2], [1.0, 0.5, 0.5, -0.2], [1.0, 0.5, 0.5, -0.3]])
    per_image = metrics.errors(predictions, labels)
    assert np.isnan(per_image["lam"][0]) and np.isnan(per_image["lam_image"][0])
    np.testing.assert_allclose(per_image["lam_abs"], [0.2, 0.2, 0.1], atol=1e-12)
    summary = metrics.summarize(per_image)
    assert summary["lam"]["n"] == 2 and summary["lam"]["undefined"] == 1
    assert summary["lam"]["failures"] == 0 and summary["lam"]["p50"] == pytest.approx(0.25)
    values, fraction = metrics.cdf(per_image["lam"])
    np.testing.assert_allclose(values, [0.25, 0.5])
    np.testing.assert_allclose(fraction, [0.5, 1.0])


def test_errors_refuse_mismatched_shapes():
    with pytest.raises(ValueError, match="must be"):
        metrics.errors(np.zeros((3, 4)), np.zeros((2, 4)))


# ---- test sets --------------------------------------------------------------------------------


def _redistort_reference(source_image, K_src, label, out_hw):
    """The synthetic image re-made with numpy and ``cv2.remap``: output pixel -> ``s_d`` ->
    ``s_u = s_d / (1 + lam |s_d|^2)`` -> source pixel."""
    f, cx, cy, lam = label
    height, width = out_hw
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    s_d = np.stack([(xs - cx * width) / (f * width), (ys - cy * height) / (f * width)], -1)
    s_u = s_d / (1.0 + lam * np.sum(s_d**2, -1))[..., None]
    source = K_src[:2, 2] + K_src[0, 0] * s_u
    maps = source.astype(np.float32)
    return cv2.remap(source_image.astype(np.float32), maps[..., 0], maps[..., 1], cv2.INTER_LINEAR)


def test_synthetic_labels_describe_their_images():
    source = LineSource(5)  # 5 sources in batches of 4: the last batch is padded, then trimmed
    test_set = data.synthetic_test_set(
        n_scenes=5,
        views_per_scene=1,
        variants=2,
        out_hw=OUT_HW,
        source_hw=SOURCE_HW,
        source=source,
        batch_sources=4,
    )
    assert test_set.images.shape == (10, *OUT_HW, 3) and test_set.images.dtype == np.uint8
    labels = test_set.labels
    assert labels.shape == (10, 4)
    assert np.all((labels[:, 0] >= 0.6) & (labels[:, 0] <= 1.8))
    assert np.all((labels[:, 3] >= -1.0) & (labels[:, 3] <= 0.0))
    assert len(np.unique(labels[:, 3])) == 10  # every image has its own camera
    for index in (0, 3, 8, 9):  # variants of the first, second and the padded last source
        reference = _redistort_reference(source.images[index // 2], source.K, labels[index], OUT_HW)
        error = np.abs(test_set.images[index].astype(np.float64) - reference)
        assert np.mean(error) < 1.0, index  # quantization and float32 maps only
        other = _redistort_reference(source.images[index // 2], source.K, labels[index ^ 1], OUT_HW)
        assert np.mean(np.abs(test_set.images[index].astype(np.float64) - other)) > 3.0


def test_street_views_at_the_source_focal(tmp_path):
    """``source_focal`` renders the test views with that lens: the synthetic images are warps of
    the street view rendered with ``centred_intrinsics(source_hw, source_focal)``."""
    from jaxcal.data.streets import StreetsSource
    from jaxcal.synthesis.synth import centred_intrinsics

    K = centred_intrinsics(SOURCE_HW, SOURCE_F)
    test_set = data.synthetic_test_set(
        n_scenes=1,
        views_per_scene=1,
        variants=2,
        out_hw=OUT_HW,
        source_hw=SOURCE_HW,
        source_focal=SOURCE_F,
        cache_dir=str(tmp_path),
    )
    view = StreetsSource(  # the set's own cached view, not a second render
        "test", size=SOURCE_HW, n_scenes=1, views_per_scene=1, K=K, cache_dir=tmp_path
    )[0]
    np.testing.assert_allclose(view["K"], K, rtol=1e-6)
    assert test_set.info["source_focal"] == SOURCE_F
    for index in range(2):
        reference = _redistort_reference(view["image"], K, test_set.labels[index], OUT_HW)
        assert np.mean(np.abs(test_set.images[index] - reference)) < 1.0


def test_hand_held_views_are_warps_of_the_hand_held_street_view(tmp_path):
    """``viewpoint="handheld"`` renders the test views from a hand-held camera: the images are
    warps of ``StreetsSource(render_options={"viewpoint": "handheld"})``'s view, cached apart
    from the driving views."""
    from jaxcal.data.streets import StreetsSource
    from jaxcal.synthesis.synth import centred_intrinsics

    K = centred_intrinsics(SOURCE_HW, SOURCE_F)
    options = dict(n_scenes=1, views_per_scene=1, variants=2, out_hw=OUT_HW, source_hw=SOURCE_HW)
    test_set = data.synthetic_test_set(
        **options, source_focal=SOURCE_F, viewpoint="handheld", cache_dir=str(tmp_path)
    )
    source = dict(size=SOURCE_HW, n_scenes=1, views_per_scene=1, K=K, cache_dir=tmp_path)
    handheld_source = StreetsSource("test", render_options={"viewpoint": "handheld"}, **source)
    handheld = handheld_source[0]  # the set's own cached view, not a second render
    assert handheld_source.pool_dir() != StreetsSource("test", **source).pool_dir()
    assert test_set.info["viewpoint"] == "handheld"
    for index in range(2):
        reference = _redistort_reference(handheld["image"], K, test_set.labels[index], OUT_HW)
        assert np.mean(np.abs(test_set.images[index] - reference)) < 1.0


def test_area_averaged_views_keep_the_cameras_and_labels(tmp_path):
    """``source_render_scale`` changes the renderer's sampling only: the same cameras and labels
    as the plain set, images warped from ``StreetsSource(..., render_scale=2)``'s view."""
    from jaxcal.data.streets import StreetsSource

    options = dict(n_scenes=1, views_per_scene=1, variants=2, out_hw=OUT_HW, source_hw=SOURCE_HW)
    plain = data.synthetic_test_set(**options, cache_dir=str(tmp_path))
    sharp = data.synthetic_test_set(**options, source_render_scale=2, cache_dir=str(tmp_path))
    np.testing.assert_array_equal(sharp.labels, plain.labels)
    assert sharp.info["source_render_scale"] == 2 and plain.info["source_render_scale"] == 1
    view = StreetsSource(  # the set's own cached view, not a second render
        "test", size=SOURCE_HW, n_scenes=1, views_per_scene=1, render_scale=2, cache_dir=tmp_path
    )[0]
    for index in range(2):
        reference = _redistort_reference(view["image"], view["K"], sharp.labels[index], OUT_HW)
        assert np.mean(np.abs(sharp.images[index] - reference)) < 1.0
    assert np.mean(np.abs(sharp.images.astype(float) - plain.images)) > 1.0  # another rendering


def test_kitti_ground_truth_is_the_division_model_of_the_calibration_file(kitti_root):
    test_set = data.kitti_test_set(kitti_root, every=1)
    calib = kitti.read_calib_file(kitti_root / "2011_10_03" / "calib_cam_to_cam.txt")
    K_cv = kitti.calib_matrix(calib, "K_02", (3, 3))
    D_cv = kitti.calib_matrix(calib, "D_02", (5,))
    truth = Camera.from_opencv(K_cv, D_cv, (512, 1392))
    expected = [float(getattr(truth, n)) for n in ("f", "cx", "cy", "lam")]
    assert len(test_set.images) == 2 and test_set.images[0].shape == (512, 1392, 3)
    np.testing.assert_allclose(test_set.labels, [expected, expected], rtol=1e-6)
    assert -0.6 < expected[3] < -0.2  # KITTI's barrel lens
    with pytest.raises(ValueError, match="no 2011_10_03_drive_0027_extract"):
        data.kitti_test_set(kitti_root / "2011_10_03" / "2011_10_03_drive_0027_extract")


# ---- networks -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def loaded(tmp_path_factory, checkpoint):
    missing = tmp_path_factory.mktemp("none") / "missing.safetensors"
    return networks.load_networks([checkpoint, str(missing)])


def test_missing_and_unreadable_checkpoints_are_unavailable_rows(loaded, checkpoint):
    assert loaded["deepsup"].predictor is not None
    assert loaded["deepsup"].describe()["available"] is True
    multitask = loaded["multitask"].describe()
    assert multitask["available"] is False and "missing.safetensors" in multitask["reason"]
    with pytest.raises(ValueError, match="two DeepSup checkpoints"):
        networks.load_networks([checkpoint, checkpoint])


def test_mirror_flag_loads_mirror_averaging_networks(checkpoint):
    config = calibration.config_from_args(calibration.parse_args(["--mirror"]))
    assert config.mirror is True
    assert calibration.config_from_args(calibration.parse_args([])).mirror is False
    mirrored = networks.load_networks([checkpoint], mirror=True)["deepsup"]
    assert mirrored.predictor.mirror and mirrored.describe()["mirror"] is True


def test_split_flag_draws_the_synthetic_set_from_that_splits_scenes(monkeypatch):
    assert calibration.config_from_args(calibration.parse_args([])).split == "test"
    config = calibration.config_from_args(calibration.parse_args(["--split", "train"]))
    assert config.split == "train"
    requested = []

    def make_source(spec, **options):  # the streets source's stand-in: records what is asked
        requested.append(options)
        return LineSource(1)

    monkeypatch.setattr("jaxcal.data.make_source", make_source)
    test_set = data.synthetic_test_set(
        n_scenes=1, views_per_scene=1, variants=1, out_hw=OUT_HW, source_hw=SOURCE_HW,
        split="train",
    )  # fmt: skip
    assert [options["split"] for options in requested] == ["train"]
    assert test_set.info["split"] == "train" and len(test_set.labels) == 1


def test_predictions_pad_the_last_batch_and_keep_the_order(loaded):
    predictor = loaded["deepsup"].predictor
    images = np.stack([cv2.resize(i, OUT_HW[::-1]) for i in LineSource(3).images])
    # Batches of 2 either way round: [a, b] [c, c] and [c, b] [a, a] (one compiled shape).
    forward = networks.predict_parameters(predictor, images, batch=2)
    backward = networks.predict_parameters(predictor, images[::-1], batch=2)
    assert forward.shape == (3, 4) and len(np.unique(forward[:, 3])) == 3
    np.testing.assert_allclose(forward, backward[::-1], rtol=1e-4, atol=1e-5)


# ---- end to end -----------------------------------------------------------------------------


def test_fused_method_reuses_deepsups_predictions_instead_of_running_it_again(loaded):
    from experiments.calibration import methods

    images = np.stack([cv2.resize(i, OUT_HW[::-1]) for i in LineSource(2).images])
    deepsup = methods.predict("deepsup", loaded, images, batch=2)
    alone = methods.predict("deepsup_fused", loaded, images, batch=2)
    reused = methods.predict("deepsup_fused", loaded, images, batch=2, earlier={"deepsup": deepsup})
    np.testing.assert_allclose(reused["predictions"], alone["predictions"], rtol=1e-5)
    np.testing.assert_array_equal(reused["predictions"][:, :3], deepsup["predictions"][:, :3])
    # With DeepSup's result given, the network is not asked again: an unloaded one still fuses
    # the given rows (and leaves them as they were).
    given = dict(deepsup, predictions=deepsup["predictions"] * [2.0, 1.0, 1.0, 1.0])
    unloaded = {"deepsup": networks.Network("deepsup", None, None, "not loaded")}
    fused = methods.predict("deepsup_fused", unloaded, images, earlier={"deepsup": given})
    assert fused["available"]
    np.testing.assert_array_equal(fused["predictions"][:, 0], 2.0 * deepsup["predictions"][:, 0])
    assert not methods.predict("deepsup_fused", unloaded, images)["available"]


def test_video_medians_share_one_network_pass(loaded):
    from experiments.slam import methods as slam_methods

    frames = np.stack([cv2.resize(i, OUT_HW[::-1]) for i in LineSource(3).images])
    network = loaded["deepsup"]
    predicted = slam_methods.network_predictions(network, frames, 2)
    assert predicted[0].shape == (2, 4)
    for fuse in (False, True):
        again = slam_methods.network_method(network, frames, 2, fuse=fuse)
        shared = slam_methods.network_method(network, frames, 2, fuse=fuse, predicted=predicted)
        for name in ("f", "cx", "cy", "lam"):
            assert shared.calibration[name] == pytest.approx(again.calibration[name], rel=1e-5)
    with pytest.raises(ValueError, match="3 rows for 2 frames"):
        rows = np.concatenate([predicted[0], predicted[0][:1]])
        slam_methods.network_method(network, frames, 2, predicted=(rows, 0.0))


def test_run_end_to_end_on_synthetic_and_kitti(tmp_path, checkpoint, kitti_root):
    config = calibration.CalibrationConfig(
        variants=2,
        out_hw=OUT_HW,
        source_hw=SOURCE_HW,
        checkpoints=(checkpoint,),
        kitti=str(kitti_root),
        kitti_every=1,
        batch=2,
    )
    out = tmp_path / "out"
    results = calibration.run(config, out, ["--quick"], synthetic_source=LineSource(3))
    written = json.loads((out / "results.json").read_text())  # strict JSON: no NaN, no inf
    assert written["test_sets"].keys() == {"synthetic", "kitti"}
    assert sorted(results["figures"]) == ["cdf_kitti.png", "cdf_synthetic.png"]
    for name in results["figures"]:
        assert cv2.imread(str(out / name)) is not None
    synthetic = written["test_sets"]["synthetic"]
    assert synthetic["images"] == 6
    deepsup = synthetic["methods"]["deepsup"]
    assert deepsup["available"] and len(deepsup["errors"]["lam"]) == 6
    assert all(v is not None for v in deepsup["errors"]["f"])  # a network always answers
    assert deepsup["summary"]["f"]["failures"] == 0
    assert synthetic["methods"]["multitask"]["available"] is False
    handcrafted = written["test_sets"]["kitti"]["methods"]["handcrafted"]
    # The fake KITTI frames are smooth gradients: no curves, every estimate a failure.
    assert (
        handcrafted["summary"]["lam"]["failures"] == 2
        and handcrafted["summary"]["lam"]["p50"] is None
    )
    table = (out / "table.md").read_text()
    assert table.count("| DeepSup |") == 4 and "unavailable" in table and "fail / fail" in table
    assert table.count("| Signed f error, median |") == 2
    bands = deepsup["f_bias_by_band"]
    assert sum(b["n"] for b in bands) == 6 and all(b["median"] is not None for b in bands)


def test_focal_bias_is_the_signed_median_per_band():
    labels = np.array([[0.55, 0.5, 0.5, -0.2], [0.58, 0.5, 0.5, -0.3], [1.0, 0.5, 0.5, -0.1],
                       [1.6, 0.5, 0.5, 0.0], [2.0, 0.5, 0.5, 0.0]])  # fmt: skip
    predictions = labels.copy()
    predictions[:, 0] = [0.66, 0.58 * 1.1, 0.9, 1.6, np.nan]  # +20 %, +10 %, -10 %, 0, missing
    bands = metrics.focal_bias_by_band(predictions, labels)
    assert [(b["low"], b["high"], b["n"]) for b in bands] == [
        (0.0, 0.6, 2), (0.9, 1.2, 1), (1.5, None, 2)
    ]  # fmt: skip
    medians = [b["median"] for b in bands]
    np.testing.assert_allclose(medians, [0.15, -0.1, 0.0], atol=1e-12)


def test_command_line_errors_are_one_line(tmp_path, capsys):
    code = calibration.main(["--no-synthetic", "--out", str(tmp_path)])
    assert code == 1
    assert capsys.readouterr().err.strip().startswith("error: nothing to evaluate")
    code = calibration.main(["--source-focal", "0", "--out", str(tmp_path)])
    assert code == 1
    assert capsys.readouterr().err.strip() == "error: source_focal must be positive, got 0.0"
    code = calibration.main(["--source-render-scale", "0", "--out", str(tmp_path)])
    assert code == 1
    expected = "error: source_render_scale must be an integer >= 1, got 0"
    assert capsys.readouterr().err.strip() == expected


def test_sharpness_errors_measure_a_known_bias():
    from experiments.calibration import sharpness

    class Constant:
        """A 'network' that answers f = 1.2 for every image."""

        def __call__(self, images):
            n = len(images)
            return Camera(np.full(n, 1.2), np.full(n, 0.5), np.full(n, 0.5), np.zeros(n))

    f = np.array([0.7, 0.8, 1.0, 1.3, 1.6, 1.8])
    labels = np.stack([f, np.full(6, 0.5), np.full(6, 0.5), np.full(6, -0.3)], 1)
    images = np.zeros((6, 32, 96, 3), np.uint8)
    row = sharpness.focal_errors(Constant(), data.TestSet("t", images, labels, {}))
    assert row["images"] == 6
    assert row["bias"] == pytest.approx(np.median((1.2 - f) / f))
    assert row["median_relative_error"] == pytest.approx(np.median(np.abs(1.2 - f) / f))
    assert row["bias_by_f"]["0.6-0.9"] == pytest.approx(np.median([0.5 / 0.7, 0.4 / 0.8]))
    assert row["bias_by_f"]["1.5-1.8"] == pytest.approx(np.median([-0.4 / 1.6, -0.6 / 1.8]))
    table = sharpness.markdown({"rows": {"constant": row}})
    assert table.count("\n") == 3 and "| constant |" in table


def test_photographs_are_blurred_by_network_pixels_scaled_to_their_resolution(rng):
    import cv2

    from experiments.calibration import sharpness

    images = rng.integers(0, 256, (2, 40, 384, 3), dtype=np.uint8)  # 2 photo px a network px
    photos = data.TestSet("p", images, np.zeros((2, 4)), {})
    assert sharpness.blurred_photos(photos, 0.0) is photos
    blurred = sharpness.blurred_photos(photos, 0.7)
    np.testing.assert_array_equal(blurred.images[1], cv2.GaussianBlur(images[1], (0, 0), 1.4))
    assert blurred.labels is photos.labels


def test_supersampled_test_set_is_the_box_filtered_larger_one():
    rng = np.random.default_rng(0)
    records = [
        {"image": rng.integers(0, 256, (80, 208, 3), dtype=np.uint8), "K": K}
        for K in [np.array([[72.8, 0, 103.5], [0, 72.8, 39.5], [0, 0, 1]], np.float32)] * 4
    ]
    options = dict(n_scenes=0, views_per_scene=0, variants=2, source_hw=(80, 208), source=records)
    small = data.synthetic_test_set(out_hw=(32, 96), supersample=2, **options)
    large = data.synthetic_test_set(out_hw=(64, 192), **options)
    assert small.images.shape == (8, 32, 96, 3) and small.info["supersample"] == 2
    np.testing.assert_allclose(small.labels[:, 0], large.labels[:, 0], rtol=1e-5)  # f
    block = large.images.astype(np.float64).reshape(8, 32, 2, 96, 2, 3).mean((2, 4))
    assert np.abs(small.images - block).max() <= 1.0  # each rounded to uint8 once


def test_focal_range_draws_the_test_cameras_there(tmp_path, capsys):
    source = LineSource(4)  # f_px / W = 0.3: f down to 0.5 is feasible for mild distortion
    options = dict(n_scenes=4, views_per_scene=1, variants=4, out_hw=OUT_HW, source=source,
                   source_hw=SOURCE_HW)  # fmt: skip
    wide = data.synthetic_test_set(focal_range=(0.5, 0.7), **options)
    f = wide.labels[:, 0]
    assert np.all((f >= 0.5) & (f <= 0.7)) and wide.info["focal_range"] == [0.5, 0.7]
    index = int(np.argmin(f))  # the widest camera still projects the source as its image shows
    image, label = source.images[index // 4], wide.labels[index]
    reference = _redistort_reference(image, source.K, label, OUT_HW)
    assert np.mean(np.abs(wide.images[index].astype(np.float64) - reference)) < 1.0
    code = calibration.main(["--focal-range", "0.8", "0.5", "--out", str(tmp_path)])
    assert code == 1
    assert capsys.readouterr().err.strip().startswith("error: focal_range must be 0 < low < high")


# ---- real photographs -------------------------------------------------------------------------


def test_middlebury_folder_is_the_photographs_through_their_labelled_cameras(tmp_path):
    pytest.importorskip("skimage")
    from experiments.calibration import middlebury

    out = tmp_path / "photos"
    middlebury.write_folder(out, lams=(-0.5,))
    test_set = data.photos_test_set(out)
    assert test_set.images.shape == (4, 500, 741, 3) and test_set.info["hw"] == [500, 741]
    by_name = dict(zip(test_set.info["files"], test_set.labels, strict=True))
    np.testing.assert_allclose(by_name["motorcycle_left.png"], [994.978 / 741, 311.193 / 741,
                               254.877 / 500, 0.0], rtol=1e-6)  # fmt: skip
    assert by_name["motorcycle_right.png"][1] == pytest.approx(342.279 / 741, rel=1e-6)
    # The distorted view, re-made in numpy and OpenCV from its label: pixel -> normalized ->
    # undistorted (division model) -> the photograph's pixel, sampled bilinearly.
    f, cx, cy, lam = by_name["motorcycle_left_lam-0.5.png"]
    assert lam == pytest.approx(-0.5) and f > 994.978 / 741
    source = middlebury.photo("motorcycle_left.png").astype(np.float32)
    y, x = np.mgrid[0:500, 0:741].astype(np.float64)
    s_x, s_y = (x - cx * 741) / (f * 741), (y - cy * 500) / (f * 741)
    scale = 1.0 / (1.0 + lam * (s_x**2 + s_y**2))
    map_x = (994.978 * s_x * scale + 311.193).astype(np.float32)
    map_y = (994.978 * s_y * scale + 254.877).astype(np.float32)
    assert map_x.min() >= 0 and map_x.max() <= 740 and map_y.min() >= 0 and map_y.max() <= 499
    expected = cv2.remap(source, map_x, map_y, cv2.INTER_LINEAR)
    view = test_set.images[test_set.info["files"].index("motorcycle_left_lam-0.5.png")]
    assert np.abs(view.astype(np.float32) - expected).mean() < 0.6  # uint8 rounding
    # The widest such view: the corners reach the photograph's border.
    assert min(map_x.min(), map_y.min(), 740 - map_x.max(), 499 - map_y.max()) < 0.5
    with pytest.raises(ValueError, match="lam values must be in"):
        middlebury.write_folder(tmp_path / "bad", lams=(0.5,))


def test_compute_and_publish_writes_results_or_one_error_line(tmp_path, capsys):
    from experiments.calibration.report import compute_and_publish

    def table(results):
        return f"| n |\n| {results['n']} |\n"

    out = tmp_path / "ok"
    assert compute_and_publish(out, "python -m x", ["--quick"], lambda: {"n": 3}, table) == 0
    written = json.loads((out / "results.json").read_text())
    assert written == {"command": "python -m x --quick", "n": 3}
    assert (out / "table.md").read_text() == "| n |\n| 3 |\n"

    def failing():
        raise ValueError("frames.avi: no frames")

    failed = tmp_path / "failed"
    assert compute_and_publish(failed, "python -m x", [], failing, table) == 1
    assert capsys.readouterr().err == "error: frames.avi: no frames\n"
    assert not failed.exists()
