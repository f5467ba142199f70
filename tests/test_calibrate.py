"""``python -m jaxcal.calibrate`` end to end on temporary files, with a tiny random network."""

import json

import cv2
import jax
import numpy as np
import pytest
from test_inference import write_tiny_checkpoint
from test_lines import _supersampled_line_image, line_image, manhattan_image

from jaxcal.calibration import calibrate, export, inputs, lines, undistortion
from jaxcal.calibration.lines import lam_from_k_diag
from jaxcal.geometry.camera import Camera
from jaxcal.geometry.warp import distort_image

HW = (120, 360)


@pytest.fixture(autouse=True)
def no_compilation_cache(monkeypatch):
    monkeypatch.setenv("JAXCAL_COMPILATION_CACHE", "")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return str(write_tiny_checkpoint(tmp_path_factory.mktemp("model") / "tiny.safetensors"))


def _smooth_image(hw, seed, cell=10):
    """Smooth colour structure: resampled twice it stays close to itself."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (hw[0] // cell, hw[1] // cell, 3)).astype(np.float32)
    return np.clip(cv2.resize(coarse, hw[::-1], interpolation=cv2.INTER_CUBIC), 0, 255).astype(
        np.uint8
    )


def _write_png(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return path


def _write_video(path, frames, fps=10.0):
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (width, height))
    assert writer.isOpened()
    for frame in frames:
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()
    return path


def _run(capsys, *argv):
    code = calibrate.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _interior_difference(original, redistorted, valid, margin=0.15):
    """Mean absolute difference (0-255) over valid pixels away from the border."""
    height, width = valid.shape
    y0, x0 = int(margin * height), int(margin * width)
    window = (slice(y0, height - y0), slice(x0, width - x0))
    inside = valid[window]
    assert inside.mean() > 0.95
    difference = np.abs(redistorted[window] * 255.0 - original[window].astype(np.float64))
    return difference[inside].mean()


def _redistort(undistorted_png, record, original_record):
    """Re-distort an undistorted output with the camera the run estimated."""
    pinhole = cv2.cvtColor(cv2.imread(str(undistorted_png)), cv2.COLOR_BGR2RGB)
    camera, hw = export.camera_from_record(original_record)
    image, valid = distort_image(pinhole, np.asarray(record["K"], np.float32), camera, hw)
    return np.asarray(image), np.asarray(valid)


# ---- end to end ---------------------------------------------------------------------------


def test_images_to_json_yaml_and_undistortion_round_trip(tmp_path, capsys, checkpoint):
    folder = tmp_path / "photos"
    originals = [_smooth_image(HW, 1), _smooth_image(HW, 2)]
    _write_png(folder / "b" / "second.png", originals[1])
    _write_png(folder / "a.png", originals[0])
    out_json, out_yaml, out_dir = tmp_path / "out.json", tmp_path / "cam.yaml", tmp_path / "und"
    code, out, err = _run(
        capsys, folder, "--checkpoint", checkpoint, "--json", out_json, "--sequence",
        "--export", out_yaml, "--undistort", out_dir, "--quiet",
    )  # fmt: skip
    assert code == 0, err
    document = export.read_json(out_json)  # validates against the schema
    assert [r["path"] for r in document["images"]] == [
        str(folder / "a.png"),
        str(folder / "b" / "second.png"),
    ]
    assert document["checkpoint"] == checkpoint and document["method"] == "fused"
    aggregate = document["aggregate"]
    assert aggregate["n"] == 2 and aggregate["alternative"]["method"] == "huber"
    expected_f = np.median([r["f"] for r in document["images"]])
    assert aggregate["f"] == pytest.approx(expected_f)
    # OpenCV reads the exported calibration of the aggregate back.
    storage = cv2.FileStorage(str(out_yaml), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(storage.getNode("camera_matrix").mat(), aggregate["K"], rtol=1e-9)
    assert storage.getNode("image_width").real() == HW[1]
    storage.release()
    assert "worst error" in out
    # Undistorted with the aggregate, same K, lam = 0; re-distorting gives the input back.
    undistorted = export.read_json(out_dir / "calibration.json")
    assert [r["path"] for r in undistorted["images"]] == ["a.png", "second.png"]
    for record, original in zip(undistorted["images"], originals, strict=True):
        assert record["lam"] == 0.0
        np.testing.assert_allclose(record["K"], aggregate["K"], rtol=1e-6)
        image, valid = _redistort(out_dir / record["path"], record, aggregate)
        assert _interior_difference(original, image, valid) < 2.0


def test_estimates_are_mirror_averaged_unless_no_mirror(tmp_path, capsys, checkpoint):
    from jaxcal.calibration.inference import load_predictor

    image = _smooth_image(HW, 3)
    _write_png(tmp_path / "a.png", image)
    for flags, mirror in (((), True), (("--no-mirror",), False)):
        out_json = tmp_path / f"mirror-{mirror}.json"
        code, _, err = _run(
            capsys, tmp_path / "a.png", "--checkpoint", checkpoint, "--json", out_json, "--quiet",
            "--method", "network", *flags,
        )  # fmt: skip
        assert code == 0, err
        document = export.read_json(out_json)
        assert document["mirror_averaged"] is mirror
        record = document["images"][0]
        expected = load_predictor(checkpoint, mirror=mirror)(image)
        for name in ("f", "cx", "cy", "lam"):
            assert record[name] == pytest.approx(float(getattr(expected, name)[0]), rel=1e-5)
    plain = export.read_json(tmp_path / "mirror-False.json")["images"][0]
    averaged = export.read_json(tmp_path / "mirror-True.json")["images"][0]
    assert plain["f"] != averaged["f"]


def test_video_is_a_sequence_with_colmap_export_and_alpha(tmp_path, capsys, checkpoint):
    # Smoother than the PNG test's images: MJPG's blocks and chroma subsampling add detail that
    # two resamplings blur away.
    frames = [_smooth_image(HW, seed, cell=20) for seed in range(7)]
    video = _write_video(tmp_path / "drive.avi", frames)
    cameras_txt, out_dir = tmp_path / "cameras.txt", tmp_path / "und"
    code, out, err = _run(
        capsys, video, "--checkpoint", checkpoint, "--every", 2, "--max-frames", 3,
        "--json", "-", "--export", cameras_txt, "--undistort", out_dir, "--alpha", 1,
    )  # fmt: skip
    assert code == 0, err
    document = export.validate_document(json.loads(out))
    names = [r["path"] for r in document["images"]]
    assert names == [f"{video}#frame={i}" for i in (0, 2, 4)]
    aggregate = document["aggregate"]  # automatic for a video
    assert aggregate["n"] == 3 and aggregate["method"] == "median"
    # COLMAP: SIMPLE_DIVISION with COLMAP's half-pixel principal point.
    (line,) = [x for x in cameras_txt.read_text().splitlines() if not x.startswith("#")]
    camera_id, model, width, height, *params = line.split()
    assert (camera_id, model, int(width), int(height)) == ("1", "SIMPLE_DIVISION", 360, 120)
    K = np.asarray(aggregate["K"])
    expected = [K[0, 0], K[0, 2] + 0.5, K[1, 2] + 0.5, aggregate["lam"]]
    np.testing.assert_allclose([float(p) for p in params], expected, rtol=1e-8)
    # alpha = 1 keeps every source pixel: a wider view (smaller f) than the same-K undistortion
    # of barrel distortion; re-distorting with the new K still gives the frame back.
    undistorted = export.read_json(out_dir / "calibration.json")
    assert len(undistorted["images"]) == 3
    record = undistorted["images"][0]
    assert record["path"] == "drive_000000.png" and record["source"] == names[0]
    assert aggregate["lam"] < 0 and record["f"] < aggregate["f"]
    frame = cv2.VideoCapture(str(video)).read()[1]
    image, valid = _redistort(out_dir / record["path"], record, aggregate)
    assert _interior_difference(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB), image, valid) < 3.0


def test_lines_method_end_to_end(tmp_path, capsys):
    f, lam = 0.9, -0.35
    path = _write_png(
        tmp_path / "lines.png", np.repeat(line_image((480, 640), f, lam)[..., None], 3, 2)
    )
    code, out, err = _run(capsys, path, "--method", "lines", "--json", "-", "--quiet")
    assert code == 0, err
    document = json.loads(out)
    assert "mirror_averaged" not in document  # a network's option, not the plumb lines'
    (record,) = document["images"]
    assert record["f"] is None and record["lam"] is None and record["K"] is None
    assert record["k_diag"] < 0
    code, out, err = _run(capsys, path, "--method", "lines", "--focal", f, "--json", "-")
    assert code == 0, err
    (record,) = export.validate_document(json.loads(out))["images"]
    assert abs(record["lam"] - lam) < 0.1 * abs(lam)
    assert record["K"][0][0] == pytest.approx(f * 640)
    code, _, err = _run(capsys, path, "--method", "lines", "--export", tmp_path / "c.yaml")
    assert code == 1 and "--focal" in err


def test_sequence_lines_take_distortion_and_centre_from_pooled_plumb_lines(
    tmp_path, capsys, checkpoint
):
    hw, f, lam, centre = (188, 621), 0.6, -0.39, (0.47 * 621, 0.54 * 188)
    for seed in range(5):  # about 380 curves: enough for the default to pool them
        gray = _supersampled_line_image(hw, f, lam, seed=seed, centre=centre)
        _write_png(tmp_path / "frames" / f"{seed}.png", np.repeat(gray[..., None], 3, 2))
    common = (tmp_path / "frames", "--checkpoint", checkpoint, "--sequence", "--json", "-")
    code, out, err = _run(capsys, *common, "--quiet", "--no-sequence-lines")
    assert code == 0, err
    network = json.loads(out)["aggregate"]
    assert "distortion" not in network and "lines_failed" not in network
    code, out, err = _run(capsys, *common)  # the fused method pools the lines by default
    assert code == 0, err
    aggregate = export.validate_document(json.loads(out))["aggregate"]
    # Asked for, with the network alone: the same fit (it depends on the frames and on f, which
    # the per-frame fusion leaves alone).
    code, out, err = _run(capsys, *common, "--method", "network", "--sequence-lines")
    assert code == 0, err
    asked = json.loads(out)["aggregate"]
    assert {k: asked[k] for k in ("f", "cx", "cy", "lam")} == {
        k: aggregate[k] for k in ("f", "cx", "cy", "lam")
    }
    fit = aggregate["distortion"]
    assert fit["method"] == "lines-frames" and fit["n_frames"] == 5
    assert fit["n_curves"] >= lines.MIN_POOLED_CURVES
    assert fit["network"] == {k: network[k] for k in ("cx", "cy", "lam")}
    # The focal length stays the (tiny, untrained) network's; lam is the lines' k in its units.
    assert aggregate["f"] == network["f"]
    assert aggregate["lam"] == pytest.approx(
        lam_from_k_diag(fit["k_diag"], network["f"], hw), rel=1e-12
    )
    assert lam_from_k_diag(fit["k_diag"], f, hw) == pytest.approx(lam, rel=0.03)
    assert aggregate["cx"] * 621 == pytest.approx(centre[0], abs=2.5)
    assert aggregate["cy"] * 188 == pytest.approx(centre[1], abs=2.5)
    K = np.asarray(aggregate["K"])
    assert (K[0, 2], K[1, 2]) == pytest.approx((aggregate["cx"] * 621, aggregate["cy"] * 188))


def test_fused_method_fuses_each_image_lam_with_its_plumb_lines(tmp_path, capsys, checkpoint):
    from jaxcal.calibration.fusion import fuse_lam

    gray = line_image(HW, 0.8, -0.3, seed=2)
    image = _write_png(tmp_path / "lines.png", np.repeat(gray[..., None], 3, 2))
    flat = _write_png(tmp_path / "flat.png", np.full((*HW, 3), 90, np.uint8))
    common = (image, flat, "--checkpoint", checkpoint, "--json", "-", "--quiet")
    code, out, err = _run(capsys, *common, "--method", "network")
    assert code == 0, err
    network = json.loads(out)["images"]
    code, out, err = _run(capsys, *common)  # fused: the default
    assert code == 0, err
    document = export.validate_document(json.loads(out))
    assert document["method"] == "fused"
    fused_lines, fused_flat = document["images"]
    for fused, alone in zip(document["images"], network, strict=True):
        assert {k: fused[k] for k in ("f", "cx", "cy", "K")} == {
            k: alone[k] for k in ("f", "cx", "cy", "K")
        }
        assert fused["fusion"]["network_lam"] == pytest.approx(alone["lam"], rel=1e-6)
    record = fused_lines["fusion"]
    assert record["n_curves"] > 0 and record["lines_lam"] < 0
    expected = fuse_lam(record["network_lam"], record["lines_lam"], record["n_curves"])
    assert (fused_lines["lam"], record["weight"]) == pytest.approx(expected)
    # No curves on a flat image: the network's lam, unweighted.
    assert fused_flat["fusion"]["lines_lam"] is None and fused_flat["fusion"]["weight"] == 0
    assert fused_flat["lam"] == pytest.approx(network[1]["lam"], rel=1e-6)
    for fused, alone in zip(document["images"], network, strict=True):
        assert fused["fusion"]["vanishing_f"] is None
        assert fused["fusion"]["network_f"] == pytest.approx(alone["f"], rel=1e-6)


def test_fused_method_takes_f_from_trusted_vanishing_points(tmp_path, capsys, checkpoint):
    hw, f = (480, 640), 0.8  # two scene axes seen 62 and 76 degrees off the optical axis
    gray = manhattan_image(hw, f, -0.3)
    image = _write_png(tmp_path / "box.png", np.repeat(gray[..., None], 3, 2))
    code, out, err = _run(capsys, image, "--checkpoint", checkpoint, "--json", "-", "--quiet")
    assert code == 0, err
    (record,) = export.validate_document(json.loads(out))["images"]
    assert record["fusion"]["vanishing_f"] == pytest.approx(f, rel=0.05)
    assert record["f"] == pytest.approx(record["fusion"]["vanishing_f"])
    assert record["fusion"]["network_f"] != pytest.approx(record["f"], rel=0.05)
    K = np.asarray(record["K"])
    assert K[0, 0] == pytest.approx(record["f"] * hw[1]) and K[1, 1] == K[0, 0]
    assert K[0, 2] == pytest.approx(record["cx"] * hw[1])


def test_sequence_without_straight_curves_keeps_the_per_frame_aggregate(
    tmp_path, capsys, checkpoint
):
    for seed in range(2):
        _write_png(tmp_path / "frames" / f"{seed}.png", np.full((*HW, 3), 90 + seed, np.uint8))
    common = (tmp_path / "frames", "--checkpoint", checkpoint, "--sequence", "--json", "-")
    code, out, err = _run(capsys, *common, "--quiet")
    assert code == 0, err
    document = export.validate_document(json.loads(out))
    aggregate = document["aggregate"]
    assert "too few straight structures" in aggregate["lines_failed"]
    assert "distortion" not in aggregate
    assert aggregate["lam"] == pytest.approx(np.median([r["lam"] for r in document["images"]]))
    code, _, err = _run(capsys, *common, "--sequence-lines")
    _one_line_error(code, err, "too few straight structures")
    # A handful of curves (blob edges on smooth frames) is below the default's threshold; asked
    # for, the fit is used all the same.
    for seed in range(2):
        _write_png(tmp_path / "smooth" / f"{seed}.png", _smooth_image(HW, seed + 1))
    common = (tmp_path / "smooth", "--checkpoint", checkpoint, "--sequence", "--json", "-")
    code, out, err = _run(capsys, *common, "--quiet")
    assert code == 0, err
    aggregate = export.validate_document(json.loads(out))["aggregate"]
    n_curves = int(aggregate["lines_failed"].split()[0])
    assert 0 < n_curves < lines.MIN_POOLED_CURVES and "distortion" not in aggregate
    code, out, err = _run(capsys, *common, "--quiet", "--sequence-lines")
    assert code == 0, err
    assert json.loads(out)["aggregate"]["distortion"]["n_curves"] == n_curves


def test_sequence_lines_needs_a_sequence_and_the_network(tmp_path, capsys, checkpoint):
    image = _write_png(tmp_path / "a.png", np.repeat(line_image(HW, 0.8, -0.3)[..., None], 3, 2))
    code, _, err = _run(capsys, image, "--checkpoint", checkpoint, "--sequence-lines")
    _one_line_error(code, err, "--sequence-lines needs a sequence")
    with pytest.raises(SystemExit) as exit_info:
        calibrate.main([str(image), "--method", "lines", "--sequence-lines"])
    assert exit_info.value.code == 2


# ---- bad input ----------------------------------------------------------------------------


def _one_line_error(code, err, fragment):
    assert code == 1
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0] and fragment in lines[0], err


def test_unreadable_file_fails_or_is_skipped_and_counted(tmp_path, capsys, checkpoint):
    folder = tmp_path / "photos"
    (folder / "0_broken.png").parent.mkdir(parents=True)
    (folder / "0_broken.png").write_bytes(b"\x89PNG not really")
    _write_png(folder / "1_good.png", _smooth_image(HW, 3))
    code, _, err = _run(capsys, folder, "--checkpoint", checkpoint)
    _one_line_error(code, err, "0_broken.png: not a decodable image")
    code, out, err = _run(
        capsys, folder, "--checkpoint", checkpoint, "--skip-errors", "--json", "-"
    )
    assert code == 0, err
    document = export.validate_document(json.loads(out))
    assert [r["path"] for r in document["images"]] == [str(folder / "1_good.png")]
    assert document["skipped"] == [
        {"path": str(folder / "0_broken.png"), "error": f"{folder / '0_broken.png'}: not a "
         "decodable image (empty, truncated or corrupt)"}
    ]  # fmt: skip
    assert "skipped 1" in err


@pytest.mark.parametrize("case", ["empty folder", "missing", "no match", "bad video", "1x1"])
def test_bad_inputs_give_one_line_errors(tmp_path, capsys, checkpoint, case):
    if case == "empty folder":
        (tmp_path / "empty" / "sub").mkdir(parents=True)
        (tmp_path / "empty" / "notes.txt").write_text("no images here")
        argument, fragment = tmp_path / "empty", "folder holds no images"
    elif case == "missing":
        argument, fragment = tmp_path / "nothing.png", "no such file or folder"
    elif case == "no match":
        argument, fragment = tmp_path / "*.jpg", "no file matches"
    elif case == "bad video":
        argument = tmp_path / "broken.mp4"
        argument.write_bytes(b"\x00" * 1000)
        fragment = "broken.mp4: cannot open as a video"
    else:
        argument = _write_png(tmp_path / "dot.png", np.zeros((1, 1, 3), np.uint8))
        fragment = "1x1 pixels is too small"
    code, _, err = _run(capsys, argument, "--checkpoint", checkpoint)
    _one_line_error(code, err, fragment)


def test_missing_checkpoint_and_bad_arguments(tmp_path, capsys):
    image = _write_png(tmp_path / "a.png", _smooth_image(HW, 4))
    code, _, err = _run(capsys, image, "--checkpoint", tmp_path / "none")
    _one_line_error(code, err, "does not exist")
    code, _, err = _run(capsys, image, "--export", tmp_path / "calib.cfg")
    _one_line_error(code, err, "cannot tell the export format")
    with pytest.raises(SystemExit) as exit_info:
        calibrate.main([str(image), "--alpha", "2", "--undistort", str(tmp_path)])
    assert exit_info.value.code == 2


# ---- pieces -------------------------------------------------------------------------------


def test_inputs_expand_recursively_sorted_with_globs(tmp_path):
    for name in ["b/2.jpg", "a.png", "b/1.PNG", "c/notes.txt"]:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "clip.mp4").write_bytes(b"")
    sources = inputs.expand_inputs([str(tmp_path), str(tmp_path / "*.mp4")])
    names = [(s.path.relative_to(tmp_path).as_posix(), s.kind) for s in sources]
    assert names == [("a.png", "image"), ("b/1.PNG", "image"), ("b/2.jpg", "image"),
                     ("clip.mp4", "video")]  # fmt: skip


@pytest.mark.parametrize("alpha", [0.0, 1.0])
def test_alpha_zero_keeps_only_valid_pixels_and_one_keeps_every_source_pixel(alpha):
    hw = (90, 160)
    camera = Camera(0.7, 0.52, 0.48, -0.4)
    new_camera = undistortion.undistorted_camera(camera, hw, alpha)
    image = np.full((*hw, 3), 255, np.uint8)
    _, valid = jax.jit(undistortion.undistort_to)(image, camera, new_camera)
    valid = np.asarray(valid)
    if alpha == 0.0:
        assert valid.all()
    else:
        assert not valid.all()
        # Every pixel of the distorted image lands inside the new view.
        ys, xs = np.mgrid[0 : hw[0], 0 : hw[1]]
        pixels = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float32)
        rays = camera.pixel_to_normalized(camera.undistort_pixels(pixels, hw), hw)
        landed = np.asarray(new_camera.normalized_to_pixel(rays, hw))
        assert landed.min() >= -0.5 - 1e-3
        assert (landed[:, 0].max() <= hw[1] - 0.5 + 1e-3) and (
            landed[:, 1].max() <= hw[0] - 0.5 + 1e-3
        )


def test_focal_edge_note_names_the_sequence_or_counts_the_images():
    trained = (0.5, 1.8)
    records = [{"f": 0.51}, {"f": 0.505}, {"f": 1.0}, {"f": None}]
    note = calibrate.focal_edge_note(records, None, trained)
    assert note.startswith("note: 2 of 4 image(s) read f at the wide end")
    assert "(f 0.50 to 1.80)" in note and "upper bound" in note
    sequence = calibrate.focal_edge_note(records, {"f": 1.75}, trained)
    assert sequence.startswith("note: the sequence's f 1.750 is at the narrow end")
    assert "lower bound" in sequence
    assert calibrate.focal_edge_note(records, {"f": 1.0}, trained) is None
    assert calibrate.focal_edge_note([{"f": 1.0}], None, trained) is None


def test_a_reading_at_the_end_of_the_trained_cameras_is_noted(tmp_path, capsys, checkpoint):
    image = _write_png(tmp_path / "view.png", _smooth_image(HW, seed=3))
    code, out, err = _run(capsys, image, "--checkpoint", checkpoint, "--json", "-", "--quiet")
    assert code == 0
    (record,) = export.validate_document(json.loads(out))["images"]
    f = record["f"]
    ranges = [["f", [f / 3.0, f * 3.0]], ["cx", [0.45, 0.55]], ["cy", [0.45, 0.55]]]
    inside = write_tiny_checkpoint(
        tmp_path / "inside.safetensors", synthesis_ranges=[*ranges, ["lam", [-1.0, 0.0]]]
    )
    code, _, err = _run(capsys, image, "--checkpoint", inside, "--quiet")
    assert code == 0 and "note:" not in err
    # The same network, told its training cameras were no wider than what it reads here.
    ranges[0] = ["f", [f / 1.02, f * 3.0]]
    edge = write_tiny_checkpoint(
        tmp_path / "edge.safetensors", synthesis_ranges=[*ranges, ["lam", [-1.0, 0.0]]]
    )
    code, _, err = _run(capsys, image, "--checkpoint", edge, "--quiet")
    assert code == 0
    assert "note: 1 of 1 image(s) read f at the wide end of the cameras" in err


def test_an_ensemble_file_calibrates_as_the_average_of_its_members(tmp_path, capsys, checkpoint):
    from jaxcal.nn.checkpoints import export_ensemble

    other = write_tiny_checkpoint(tmp_path / "other.safetensors", seed=5)
    ensemble = export_ensemble([checkpoint, other], tmp_path / "pair.safetensors", dtype="float32")
    image = _write_png(tmp_path / "a.png", _smooth_image(HW, 1))
    readings = {}
    for name, model in (("one", checkpoint), ("two", other), ("pair", ensemble)):
        argv = (image, "--checkpoint", model, "--method", "network", "--json", "-", "--quiet")
        code, out, err = _run(capsys, *argv)
        assert code == 0, err
        document = export.validate_document(json.loads(out))
        readings[name] = document["images"][0]
    assert document["checkpoint"] == str(ensemble)
    assert readings["pair"]["f"] == pytest.approx(
        (readings["one"]["f"] * readings["two"]["f"]) ** 0.5, rel=1e-5
    )
    for key in ("cx", "cy", "lam"):
        mean = 0.5 * (readings["one"][key] + readings["two"][key])
        assert readings["pair"][key] == pytest.approx(mean, rel=1e-5, abs=1e-7)


def test_a_video_sends_only_its_aggregated_frames_through_the_network(tmp_path, capsys, checkpoint):
    frames = [_smooth_image(HW, seed) for seed in range(6)]
    video = _write_video(tmp_path / "drive.avi", frames)
    common = [video, "--checkpoint", checkpoint, "--method", "network", "--sequence-frames", "3"]
    code, out, err = _run(capsys, *common, "--json", "-")
    assert code == 0, err
    assert len(json.loads(out)["images"]) == 3
    code, out, err = _run(capsys, *common, "--json", "-", "--all-frames")
    assert code == 0, err
    assert len(json.loads(out)["images"]) == 6
    code, out, err = _run(capsys, *common)
    assert "(each the per-frame median of 3 frames)" in out
    code, out, err = _run(capsys, *common, "--quiet")
    assert code == 0 and out.startswith("f=") and len(out.strip().splitlines()) == 1, out
    code, out, err = _run(capsys, *common, "--undistort", tmp_path / "und")
    assert "wrote 6 undistorted images" in out
