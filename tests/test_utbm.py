"""experiments.calibration.utbm on a fake kapture sample made here (no download)."""

import io
import json
import tarfile

import cv2
import numpy as np
import pytest

from experiments.calibration import kapture, utbm
from jaxcal.data.folder import FolderSource
from jaxcal.geometry.camera import Camera

HW = (48, 64)
SAMPLE = "kapture-0.0/samples/utbm/2018-07-13-15-17-20_1_first10_bb2_kapture/sensors"
SENSORS = """# kapture format: 1.1
# sensor_id, name, sensor_type, [sensor_params]+
bb2_left, bb2_left, camera, OPENCV, 64, 48, 52.0, 52.5, 31.0, 24.5, -0.2, 0.05, 0.0, 0.0
bb2_right, bb2_right, camera, PINHOLE, 64, 48, 50.0, 50.0, 32.5, 23.0
imu0, imu, accelerometer
"""
RECORDS = """# kapture format: 1.1
# timestamp, device_id, image_path
1, bb2_left, bb2_left/frame_000000001.jpg
1, bb2_right, bb2_right/frame_000000001.jpg
2, bb2_left, bb2_left/frame_000000002.jpg
"""


def jpeg(seed: int, hw=HW) -> bytes:
    """A colour JPEG whose channels differ (red ramp, green noise, blue constant)."""
    rng = np.random.default_rng(seed)
    image = np.zeros((*hw, 3), np.uint8)
    image[..., 2] = np.linspace(0, 255, hw[1], dtype=np.uint8)[None, :]  # red, in B, G, R
    image[..., 1] = rng.integers(0, 256, hw, dtype=np.uint8)
    image[..., 0] = 40
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def sample_files(sensors=SENSORS, records=RECORDS, hw=HW) -> dict[str, bytes]:
    files = {"sensors.txt": sensors.encode(), "records_camera.txt": records.encode()}
    for seed, line in enumerate(records.splitlines()):
        if line and not line.startswith("#"):
            files[f"records_data/{line.split(',')[2].strip()}"] = jpeg(seed, hw)
    return files


def write_tar(path, files: dict[str, bytes], prefix=SAMPLE):
    with tarfile.open(path, "w:gz") as archive:
        for name, data in {"kapture-0.0/README.md": b"kapture\n", **{
                f"{prefix}/{k}": v for k, v in files.items()}}.items():  # fmt: skip
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
    return path


def write_dir(root, files: dict[str, bytes], prefix=SAMPLE):
    for name, data in files.items():
        path = root / prefix / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    return root


def test_archive_becomes_a_calibrated_folder(tmp_path):
    files = sample_files()
    source = write_tar(tmp_path / "kapture-0.0.tar.gz", files)
    out = tmp_path / "out"
    report = utbm.write_folder(source, out)

    calibration = json.loads((out / "calibration.json").read_text())
    names = [entry["path"] for entry in calibration["images"]]
    assert names == ["bb2_left_frame_000000001.png", "bb2_right_frame_000000001.png",
                     "bb2_left_frame_000000002.png"]  # fmt: skip
    K_left = np.array([[52.0, 0, 31.0], [0, 52.5, 24.5], [0, 0, 1]])
    expected = {
        "bb2_left": Camera.from_opencv(K_left, [-0.2, 0.05, 0, 0], HW),
        "bb2_right": Camera(50.0 / 64, 32.5 / 64, 23.0 / 48, 0.0),
    }
    for entry in calibration["images"]:
        camera = expected[entry["path"].rsplit("_frame", 1)[0]]
        assert (entry["height"], entry["width"]) == HW
        for key in ("f", "cx", "cy", "lam"):
            assert entry[key] == pytest.approx(float(getattr(camera, key)), abs=1e-9)
    assert expected["bb2_left"].lam < -0.1
    assert report["bb2_left"]["images"] == [names[0], names[2]]
    assert report["bb2_right"]["division_disagreement_max_px"] == pytest.approx(0.0, abs=1e-9)
    assert 0.0 < report["bb2_left"]["division_disagreement_rms_px"] < 0.5
    assert json.loads((out / "utbm.json").read_text())["bb2_left"]["model"] == "OPENCV"

    # Red and blue are exchanged back: the JPEG's red ramp is the PNG's blue.
    png = cv2.imread(str(out / names[0]))
    data = files["records_data/bb2_left/frame_000000001.jpg"]
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(png, decoded[..., ::-1])
    assert png[..., 0].mean() > 100 and png[..., 2].mean() < 60

    source = FolderSource(out, size=HW)  # the project's reader takes the folder as it is
    assert len(source) == 3 and source.distorted


def test_folder_source_matches_archive(tmp_path):
    files = sample_files()
    from_tar = utbm.write_folder(write_tar(tmp_path / "k.tar.gz", files), tmp_path / "a")
    from_dir = utbm.write_folder(write_dir(tmp_path / "tree", files), tmp_path / "b")
    assert {k: v for k, v in from_tar.items() if k != "source"} == {
        k: v for k, v in from_dir.items() if k != "source"
    }
    for name in from_tar["bb2_left"]["images"]:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()


def test_disagreement_measures_the_misfit():
    """A division camera against an OpenCV calibration of it: the fit's own disagreement is
    small; the same calibration against a wrong lam is off by many pixels."""
    truth = Camera(0.8, 0.5, 0.5, -0.3)
    hw = (240, 320)
    K, dist, fit_error = truth.to_opencv(hw)
    calibration = {"hw": hw, "K": K, "dist": dist, "model": "OPENCV"}
    rms, worst = kapture.division_disagreement(calibration, kapture.division_fit(calibration))
    assert worst < 3 * fit_error + 0.05 and rms <= worst
    _, wrong = kapture.division_disagreement(calibration, Camera(0.8, 0.5, 0.5, -0.1))
    assert wrong > 5.0


def test_parse_errors_name_file_and_line():
    with pytest.raises(ValueError, match=r"sensors.txt:3: camera model 'FISHEYE'"):
        kapture.parse_cameras("#\n#\nc, c, camera, FISHEYE, 64, 48, 1, 1, 1, 1\n")
    with pytest.raises(ValueError, match=r"sensors.txt:1: OPENCV needs width, height and 8"):
        kapture.parse_cameras("c, c, camera, OPENCV, 64, 48, 50, 50, 32, 24\n")
    with pytest.raises(ValueError, match=r"sensors.txt:1: camera parameters must be numbers"):
        kapture.parse_cameras("c, c, camera, PINHOLE, 64, 48, fifty, 50, 32, 24\n")
    with pytest.raises(ValueError, match=r"sensors.txt:1: size and focal lengths must be positive"):
        kapture.parse_cameras("c, c, camera, PINHOLE, 64, 48, -5, 50, 32, 24\n")
    with pytest.raises(ValueError, match=r"sensors.txt: no camera"):
        kapture.parse_cameras("# only a comment\nimu, imu, accelerometer\n")
    with pytest.raises(ValueError, match=r"records_camera.txt:2: expected 'timestamp, device_id"):
        kapture.parse_records("# header\n1, bb2_left\n")
    with pytest.raises(ValueError, match=r"records_camera.txt: no images"):
        kapture.parse_records("# header\n")


def test_bad_sources_name_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"missing.tar.gz: no such folder or archive"):
        utbm.write_folder(tmp_path / "missing.tar.gz", tmp_path / "out")
    not_tar = tmp_path / "not.tar.gz"
    not_tar.write_bytes(b"not a tar archive at all")
    with pytest.raises(ValueError, match=r"not.tar.gz: not a readable tar archive"):
        utbm.write_folder(not_tar, tmp_path / "out")
    other = write_tar(tmp_path / "other.tar.gz", sample_files(), prefix="kapture-0.0/samples/x")
    with pytest.raises(ValueError, match=r"other.tar.gz: no ..._bb2_kapture/sensors/sensors.txt"):
        utbm.write_folder(other, tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty: no ..._bb2_kapture/sensors/sensors.txt"):
        utbm.write_folder(tmp_path / "empty", tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_bad_images_name_the_file(tmp_path):
    files = sample_files()
    del files["records_data/bb2_left/frame_000000002.jpg"]
    with pytest.raises(ValueError, match=r"records_data/bb2_left/frame_000000002.jpg: missing"):
        utbm.write_folder(write_tar(tmp_path / "a.tar.gz", files), tmp_path / "out")
    files = sample_files()
    files["records_data/bb2_right/frame_000000001.jpg"] = b"\xff\xd8 truncated"
    with pytest.raises(ValueError, match=r"bb2_right/frame_000000001.jpg: not a decodable image"):
        utbm.write_folder(write_tar(tmp_path / "b.tar.gz", files), tmp_path / "out")
    files = sample_files(hw=(40, 64))
    with pytest.raises(ValueError, match=r"frame_000000001.jpg: 64 x 40 pixels, but sensor "):
        utbm.write_folder(write_tar(tmp_path / "c.tar.gz", files), tmp_path / "out")
    files = sample_files(records="1, bb2_centre, bb2_centre/frame_1.jpg\n")
    with pytest.raises(ValueError, match=r"sensor 'bb2_centre' has no camera"):
        utbm.write_folder(write_tar(tmp_path / "d.tar.gz", files), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_main_reports_errors_in_one_line(tmp_path, capsys):
    assert utbm.main(["--source", str(tmp_path / "none"), "--out", str(tmp_path / "out")]) == 1
    assert (
        capsys.readouterr().err.strip() == f"error: {tmp_path / 'none'}: no such folder or archive"
    )
    source = write_tar(tmp_path / "k.tar.gz", sample_files())
    assert utbm.main(["--source", str(source), "--out", str(tmp_path / "out")]) == 0
    assert "wrote 3 calibrated images" in capsys.readouterr().out
