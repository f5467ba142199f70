"""``jaxcal.calibration.video``: a video's camera refined by pycolmap where its motion allows it.

The drives are the SLAM tests' numpy stand-in renderer (textured boxes along a street, ray cast
exactly for a pinhole ``K``) warped into a distorted camera: one with a 60 degree turn, one
straight along the optical axis. Each test starts from a single-frame estimate 20 % long in
``f`` (the network on the experiments' drive) with ``lam`` 10 % short.
"""

import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from test_inference import write_tiny_checkpoint  # noqa: E402
from test_slam_experiment import render_stand_in  # noqa: E402

from experiments.slam import sequence  # noqa: E402
from jaxcal.calibration import calibrate  # noqa: E402
from jaxcal.calibration.video import calibrate_video, motion  # noqa: E402
from jaxcal.calibration.video.calibration import (  # noqa: E402
    MIN_REGISTERED_FRACTION,
    VideoCalibration,
    check_frames,
    refinement_holds,
)
from jaxcal.geometry.camera import Camera  # noqa: E402

pytest.importorskip("pycolmap")

HW = (96, 320)
TRUTH = Camera(0.58, 0.49, 0.46, -0.39)
INITIAL = Camera(0.58 * 1.2, 0.49, 0.46, -0.35)
N_FRAMES = 40


def _drive(motion_name: str) -> np.ndarray:
    seq = sequence.rendered_sequence(
        3, N_FRAMES, hw=HW, lam=-0.39, motion=motion_name, renderer=render_stand_in, camera=TRUTH
    )
    return seq.frames


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return str(write_tiny_checkpoint(tmp_path_factory.mktemp("model") / "tiny.safetensors"))


@pytest.fixture(scope="module")
def turning():
    return _drive("drive")


@pytest.fixture(scope="module")
def forward():
    return _drive("forward")


def _stages():
    seen = []

    def progress(description, total):
        seen.append(description)
        return lambda n=1: None

    return progress, seen


def test_a_drive_with_a_turn_converges_near_the_truth(turning):
    progress, stages = _stages()
    result = calibrate_video(turning, initial=INITIAL, progress=progress)
    assert result.method == "bundle_adjusted" and not result.warnings
    assert result.degeneracy["verdict"] == "observable"
    # SIFT's floating point differs between CPUs, so the mapper's registrations may too.
    assert result.frames_used == N_FRAMES and result.registered_frames >= 0.9 * N_FRAMES
    # From 20 % long to within 2 %; lam / f^2, what the pixels show, within 5 %.
    assert abs(float(result.camera.f) / float(TRUTH.f) - 1) < 0.02
    image_lam = float(result.camera.lam) / float(result.camera.f) ** 2
    assert image_lam == pytest.approx(float(TRUTH.lam) / float(TRUTH.f) ** 2, rel=0.05)
    # The principal point is the single-frame estimate's (not refined by default).
    assert float(result.camera.cx) == pytest.approx(float(INITIAL.cx))
    assert 0 < result.std["f"] < 0.01 and 0 < result.std["lam"] < 0.01
    assert result.std["cx"] is None and result.std["cy"] is None
    assert 0 < result.reprojection_error_px < 1.0
    assert stages == ["writing frames", "features and matches", "bundle adjustment"]
    again = VideoCalibration.from_json(result.to_json())
    assert again.to_dict() == result.to_dict()


def test_forward_motion_is_degenerate_and_keeps_the_single_frame_camera(forward):
    result = calibrate_video(forward, initial=INITIAL)
    assert result.degeneracy["verdict"] == "degenerate"
    assert result.degeneracy["unobservable"] == ["f", "lam"]
    assert result.method == "single_frame"
    assert result.camera == result.initial == INITIAL  # exactly, not a drifting estimate
    (warning,) = result.warnings
    assert "\n" not in warning and "cannot fix f and lam" in warning
    assert "single-frame estimate" in warning
    # Forward motion registers fewer frames on some CPUs (31 or 40 of 40 seen), never the
    # camera: the count only has to pass the product's own bar.
    assert result.registered_frames >= MIN_REGISTERED_FRACTION * N_FRAMES
    assert result.reprojection_error_px < 1.0


def test_a_static_camera_falls_back_to_the_networks_estimate_with_a_warning(turning, checkpoint):
    frames = np.repeat(turning[:1], 12, axis=0)
    result = calibrate_video(frames, checkpoint=checkpoint)
    assert result.provenance["initial"]["n"] == 12
    assert result.method == "single_frame" and result.camera == result.initial
    (warning,) = result.warnings
    assert "could not be reconstructed" in warning


def test_window_motion_tells_a_turn_from_forward_motion():
    def poses(yaw_deg):
        out = []
        for i, yaw in enumerate(np.radians(yaw_deg)):
            pose = np.eye(4)
            pose[:3, :3] = [
                [math.cos(yaw), 0, math.sin(yaw)],
                [0, 1, 0],
                [-math.sin(yaw), 0, math.cos(yaw)],
            ]
            pose[:3, 3] = [0, 0, float(i)]
            out.append(pose)
        return np.array(out)

    frames = np.arange(60)
    straight = motion.verdict(motion.window_motion(frames, poses(np.zeros(60))))
    assert straight["verdict"] == "degenerate" and straight["max_rotation_deg"] < 1e-6
    turn = motion.verdict(motion.window_motion(frames, poses(np.linspace(0, 90, 60))))
    assert turn["verdict"] == "observable"
    assert turn["max_rotation_deg"] == pytest.approx(90 / 59 * 10, rel=1e-6)
    assert motion.off_axis_deg(np.eye(4), np.eye(4)) == 0.0


def test_a_refinement_is_kept_only_where_it_fixed_the_camera():
    start = Camera(0.908, 0.466, 0.532, -0.246)
    good = Camera(0.88, 0.466, 0.532, -0.24)
    assert refinement_holds(good, start, f_std=0.002)
    assert refinement_holds(Camera(0.55, 0.5, 0.5, -0.3), Camera(0.68, 0.5, 0.5, -0.3), 0.001)
    # A rendered drive's bundle adjustment collapsed to f 0.244, lam 0, and gave no covariance.
    collapsed = Camera(0.244, 0.466, 0.532, -0.007)
    assert not refinement_holds(collapsed, start, f_std=None)
    assert not refinement_holds(collapsed, start, f_std=0.001)  # moved 3.7x: another minimum
    assert not refinement_holds(good, start, f_std=None)  # no covariance: nothing is fixed
    assert not refinement_holds(good, start, f_std=0.1)  # 11 % std: not fixed
    assert not refinement_holds(Camera(0.88, 0.5, 0.5, -2.5), start, f_std=0.002)


# ---- bad inputs ----------------------------------------------------------------------------------


def _write_video(path, frames):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, HW[::-1])
    for frame in frames:
        writer.write(np.ascontiguousarray(frame[..., ::-1]))
    writer.release()
    return path


def _one_line_error(source, fragment):
    with pytest.raises(ValueError) as error:
        calibrate_video(source, initial=INITIAL)
    assert "\n" not in str(error.value) and fragment in str(error.value)
    return str(error.value)


def test_bad_inputs_are_one_line_errors_naming_the_file(tmp_path, turning):
    one = _write_video(tmp_path / "one.avi", turning[:1])
    assert str(one) in _one_line_error(one, "1 frame(s)")
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    assert str(empty) in _one_line_error(empty, "cannot open")
    corrupt = tmp_path / "corrupt.mp4"
    corrupt.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    assert str(corrupt) in _one_line_error(corrupt, str(corrupt))
    frames = [*turning[:10], cv2.resize(turning[10], (160, 48))]
    names = [f"f{i}.png" for i in range(11)]
    with pytest.raises(ValueError, match=r"^f10\.png: 160x48 pixels, the first frame 320x96"):
        check_frames(frames, names)
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    from PIL import Image

    for i, frame in enumerate(turning[:12]):
        exif = Image.Exif()
        exif[0x010F], exif[0x0110] = "Acme", "DashCam 2" if i == 7 else "DashCam 1"
        Image.fromarray(frame).save(mixed / f"{i:02d}.jpg", exif=exif)
    message = _one_line_error(mixed, "another camera")
    assert message.startswith(str(mixed / "07.jpg"))


# ---- the command line ----------------------------------------------------------------------------


def test_calibrate_refine_prints_writes_and_exports_the_refinement(
    tmp_path, capsys, monkeypatch, turning, checkpoint
):
    monkeypatch.setenv("JAXCAL_COMPILATION_CACHE", "")
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(turning):
        cv2.imwrite(str(folder / f"{i:03d}.png"), frame[..., ::-1])
    json_path, export = tmp_path / "out.json", tmp_path / "camera.txt"
    # The network sees the first 20 frames; the bundle adjustment must see all 40.
    argv = [str(folder), "--sequence", "--refine", "--checkpoint", checkpoint, "--method",
            "network", "--sequence-frames", "20", "--json", str(json_path), "--export",
            str(export)]  # fmt: skip
    code = calibrate.main(argv)
    out, err = capsys.readouterr()
    assert code == 0, err
    aggregate = json.loads(json_path.read_text())["aggregate"]
    refinement = aggregate["refinement"]
    assert refinement["frames_used"] == N_FRAMES
    assert {aggregate[n] for n in ("f", "cx", "cy", "lam")} == set(refinement["camera"].values())
    assert "video calibration" in out and "frames registered" in out
    assert f"motion: {refinement['degeneracy']['verdict']}" in out
    comments = [line for line in export.read_text().splitlines() if line.startswith("# jaxcal")]
    assert comments and refinement["method"] in comments[0]
    for warning in refinement["warnings"]:
        assert f"warning: {warning}" in err


def test_calibrate_refine_on_a_one_frame_video_is_a_one_line_error(
    tmp_path, capsys, turning, checkpoint
):
    video = _write_video(tmp_path / "one.avi", turning[:1])
    code = calibrate.main([str(video), "--refine", "--checkpoint", checkpoint])
    _, err = capsys.readouterr()
    assert code == 1
    (line,) = err.strip().splitlines()
    assert str(video) in line and "at least 10" in line


def test_calibrate_on_frames_of_different_sizes_names_the_file(
    tmp_path, capsys, turning, checkpoint
):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(turning[:3]):
        cv2.imwrite(str(folder / f"{i}.png"), frame[..., ::-1])
    cv2.imwrite(str(folder / "3.png"), cv2.resize(turning[3], (160, 48))[..., ::-1])
    code = calibrate.main([str(folder), "--sequence", "--refine", "--checkpoint", checkpoint])
    _, err = capsys.readouterr()
    assert code == 1
    (line,) = err.strip().splitlines()
    assert str(folder / "3.png") in line and "160x48" in line
