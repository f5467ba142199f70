"""experiments.calibration.places and the kapture camera models, on a fake kapture source
distribution made here (no download)."""

import io
import json
import tarfile

import cv2
import numpy as np
import pytest

from experiments.calibration import kapture, places
from jaxcal.data.folder import FolderSource
from jaxcal.geometry.camera import Camera

HW = (48, 64)
# One camera line per place, each in another of kapture's models.
SENSORS = {
    "aachen_db": "sensor0, , camera, SIMPLE_RADIAL, 64, 48, 40.0, 32.0, 24.0, -0.08\n",
    "aachen_query": "sensor0, , camera, SIMPLE_RADIAL, 64, 48, 58.0, 32.0, 24.0, 0.04\n",
    "berlin": "v2 phone 4.28mm f/2.4, v2 phone, camera, RADIAL, 64, 48, 61, 32, 24, 0.02, -0.001\n"
    "GPS_v2, , gnss, EPSG:4326\n",
    "maupertuis": "cam_00001, , camera, SIMPLE_PINHOLE, 64, 48, 61.6, 31.5, 23.5\n",
    "maupertuis_openmvg": "0, , camera, RADIAL, 64, 48, 66.8, 33.1, 24.1, -0.15, 0.2\n",
}
RECORDS = {
    "aachen_db": ["db/1045.jpg", "db/1135.jpg"],
    "aachen_query": ["query/day/nexus4/IMG_1.jpg"],
    "berlin": ["01.jpg"],
    "maupertuis": ["00.jpg", "01.jpg"],
    "maupertuis_openmvg": ["ChateauMaupertuisTest/MaupertuisTest_01.jpg"],
}


def jpeg(seed: int, hw=HW) -> bytes:
    image = np.random.default_rng(seed).integers(0, 256, (*hw, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", image)[1].tobytes()


def sample_files(hw=HW) -> dict[str, bytes]:
    """``{path under samples/: bytes}`` of the five samples, with a sensor line per record."""
    files, seed = {}, 0
    for place, sensors_dir, images_dir in places.PLACES:
        sensor = SENSORS[place].split(",")[0]
        records = "".join(f"{i}, {sensor}, {path}\n" for i, path in enumerate(RECORDS[place]))
        files[f"{sensors_dir}/sensors.txt"] = f"# kapture format: 1.1\n{SENSORS[place]}".encode()
        files[f"{sensors_dir}/records_camera.txt"] = f"# header\n{records}".encode()
        for path in RECORDS[place]:
            files[f"{images_dir}/{path}"] = jpeg(seed, hw)
            seed += 1
    return files


def write_tar(path, files: dict[str, bytes]):
    members = {"kapture-0.0/README.md": b"kapture\n",
               "kapture-0.0/samples/utbm/x.txt": b"not read\n",
               **{f"kapture-0.0/samples/{k}": v for k, v in files.items()}}  # fmt: skip
    with tarfile.open(path, "w:gz") as archive:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
    return path


def test_archive_becomes_one_calibrated_folder(tmp_path):
    files = sample_files()
    out = tmp_path / "out"
    report = places.write_folder(write_tar(tmp_path / "kapture-0.0.tar.gz", files), out)

    entries = {e["path"]: e for e in json.loads((out / "calibration.json").read_text())["images"]}
    assert sorted(entries) == sorted(
        ["aachen_db_1045.jpg", "aachen_db_1135.jpg", "aachen_query_IMG_1.jpg", "berlin_01.jpg",
         "maupertuis_00.jpg", "maupertuis_01.jpg", "maupertuis_openmvg_MaupertuisTest_01.jpg"]
    )  # fmt: skip
    K = lambda f, cx, cy: np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])  # noqa: E731
    expected = {  # COLMAP's radial terms written out as OpenCV's k1, k2 by hand
        "aachen_db_1045.jpg": Camera.from_opencv(K(40, 32, 24), [-0.08, 0, 0, 0], HW),
        "aachen_query_IMG_1.jpg": Camera.from_opencv(K(58, 32, 24), [0.04, 0, 0, 0], HW),
        "berlin_01.jpg": Camera.from_opencv(K(61, 32, 24), [0.02, -0.001, 0, 0], HW),
        "maupertuis_01.jpg": Camera(61.6 / 64, 31.5 / 64, 23.5 / 48, 0.0),
        "maupertuis_openmvg_MaupertuisTest_01.jpg": Camera.from_opencv(
            K(66.8, 33.1, 24.1), [-0.15, 0.2, 0, 0], HW
        ),
    }
    for name, camera in expected.items():
        for key in ("f", "cx", "cy", "lam"):
            assert entries[name][key] == pytest.approx(float(getattr(camera, key)), abs=1e-9)
    assert (
        entries["aachen_db_1045.jpg"]["lam"]
        < -0.02
        < 0.01
        < entries["aachen_query_IMG_1.jpg"]["lam"]
    )
    # The JPEGs are the archive's bytes.
    assert (out / "berlin_01.jpg").read_bytes() == files[
        "berlin/kapture/sensors/records_data/01.jpg"
    ]
    cameras = report["cameras"]
    assert cameras["aachen_db/sensor0"]["images"] == ["aachen_db_1045.jpg", "aachen_db_1135.jpg"]
    assert cameras["berlin/v2 phone 4.28mm f/2.4"]["model"] == "RADIAL"
    assert cameras["maupertuis/cam_00001"]["division_disagreement_max_px"] == pytest.approx(0.0)
    assert json.loads((out / "places.json").read_text()) == report

    source = FolderSource(out, size=HW)  # the project's reader takes the folder as it is
    assert len(source) == 7 and source.distorted

    # A folder holding samples/ gives the same folder.
    tree = tmp_path / "tree"
    for name, data in files.items():
        (tree / "samples" / name).parent.mkdir(parents=True, exist_ok=True)
        (tree / "samples" / name).write_bytes(data)
    assert places.write_folder(tree, tmp_path / "b")["cameras"] == cameras


def _colmap_project(model: str, params: list[float], rays: np.ndarray) -> np.ndarray:
    """COLMAP's projection of normalized rays ``(N, 2)``, written out from its camera models."""
    x, y = rays[:, 0], rays[:, 1]
    r2 = x * x + y * y
    if model == "SIMPLE_RADIAL":
        f, cx, cy, k = params
        fx = fy = f
        x_d, y_d = x * (1 + k * r2), y * (1 + k * r2)
    elif model == "RADIAL":
        f, cx, cy, k1, k2 = params
        fx = fy = f
        radial = 1 + k1 * r2 + k2 * r2 * r2
        x_d, y_d = x * radial, y * radial
    else:  # FULL_OPENCV: the rational model with tangential terms
        fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6 = params
        radial = (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) / (1 + k4 * r2 + k5 * r2**2 + k6 * r2**3)
        x_d = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        y_d = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([fx * x_d + cx, fy * y_d + cy], axis=1)


@pytest.mark.parametrize(
    "model, params",
    [
        ("SIMPLE_RADIAL", [500.0, 320.0, 240.0, -0.08]),
        ("RADIAL", [480.0, 322.0, 238.0, -0.12, 0.03]),
        (
            "FULL_OPENCV",
            [510.0, 505.0, 318.0, 241.0, -0.2, 0.05, 1e-3, -2e-3, 0.01, 0.02, 0.003, 0.001],
        ),  # fmt: skip
    ],
)
def test_models_project_as_colmap_does(model, params):
    """Each model read as an OpenCV (K, dist) projects rays where COLMAP's formula puts them."""
    line = f"c, , camera, {model}, 640, 480, " + ", ".join(map(str, params))
    camera = kapture.parse_cameras(line)["c"]
    rays = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 2))
    projected, _ = cv2.projectPoints(np.c_[rays, np.ones(50)], np.zeros(3), np.zeros(3),
                                     camera["K"], camera["dist"])  # fmt: skip
    np.testing.assert_allclose(projected.reshape(-1, 2), _colmap_project(model, params, rays),
                               atol=1e-9)  # fmt: skip
    assert camera["hw"] == (480, 640)


def test_bad_sources_name_the_file(tmp_path):
    files = sample_files()
    missing = {k: v for k, v in files.items() if not k.startswith("berlin/")}
    with pytest.raises(ValueError, match=r"no samples/berlin/kapture/sensors/sensors.txt"):
        places.write_folder(write_tar(tmp_path / "a.tar.gz", missing), tmp_path / "out")
    no_image = {k: v for k, v in files.items() if not k.endswith("db/1135.jpg")}
    with pytest.raises(ValueError, match=r"images_upright/db/1135.jpg: missing \(listed in"):
        places.write_folder(write_tar(tmp_path / "b.tar.gz", no_image), tmp_path / "out")
    truncated = dict(files, **{"berlin/kapture/sensors/records_data/01.jpg": b"\xff\xd8\xff"})
    with pytest.raises(ValueError, match=r"records_data/01.jpg: not a decodable image"):
        places.write_folder(write_tar(tmp_path / "c.tar.gz", truncated), tmp_path / "out")
    resized = dict(files, **{"maupertuis/kapture/sensors/records_data/00.jpg": jpeg(0, (40, 64))})
    with pytest.raises(ValueError, match=r"00.jpg: 64 x 40 pixels, but sensor 'cam_00001' is"):
        places.write_folder(write_tar(tmp_path / "d.tar.gz", resized), tmp_path / "out")
    records = "berlin/kapture/sensors/records_camera.txt"
    unknown = dict(files, **{records: b"0, nobody, 01.jpg\n"})
    with pytest.raises(ValueError, match=r"records_camera.txt: 01.jpg: sensor 'nobody' has no"):
        places.write_folder(write_tar(tmp_path / "e.tar.gz", unknown), tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match=r"sensors.txt:1: camera parameters must be finite"):
        kapture.parse_cameras("c, , camera, SIMPLE_PINHOLE, 64, 48, nan, 32, 24\n")


def _pattern(s_x, s_y):
    """A smooth scene on the undistorted image plane (normalized coordinates), in [0, 255]."""
    return 127.5 + 60 * np.sin(9 * s_x + 2 * s_y) + 60 * np.cos(7 * s_y - 3 * s_x)


def _view(hw, f, cx, cy, lam):
    """``_pattern`` through the division camera ``(f, cx, cy, lam)`` (normalized), exactly."""
    y, x = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
    s_x, s_y = (x - cx * hw[1]) / (f * hw[1]), (y - cy * hw[0]) / (f * hw[1])
    scale = 1.0 / (1.0 + lam * (s_x**2 + s_y**2))
    return _pattern(s_x * scale, s_y * scale)


@pytest.mark.parametrize("source_lam", [-0.12, 0.05, 0.0])
def test_distorted_view_of_a_distorted_photograph(source_lam):
    """A photograph with its own mild distortion, re-seen through lam = -0.5, equals the scene
    seen through that camera directly: the source distortion is undone in the same warp."""
    from experiments.calibration.middlebury import distorted

    hw, f, cx, cy = (120, 160), 0.9, 0.52, 0.48
    photo = np.round(_view(hw, f, cx, cy, source_lam)).astype(np.uint8)[..., None].repeat(3, -1)
    K = np.array([[f * 160, 0, cx * 160], [0, f * 160, cy * 120], [0, 0, 1]])
    view, camera = distorted(photo, K, -0.5, source_lam)
    assert float(camera.lam) == pytest.approx(-0.5)
    assert (float(camera.cx), float(camera.cy)) == pytest.approx((cx, cy))
    expected = _view(hw, float(camera.f), cx, cy, -0.5)
    inner = (slice(10, -10), slice(10, -10))
    assert np.abs(view[..., 0].astype(np.float64) - expected)[inner].mean() < 0.6  # rounding
    # Without undoing the source's distortion the view is measurably wrong.
    if source_lam:
        naive, _ = distorted(photo, K, -0.5)
        assert (
            np.abs(naive[..., 0] - expected)[inner].mean()
            > 2 * np.abs(view[..., 0] - expected)[inner].mean()
        )


def test_distorted_folder_and_breakdown(tmp_path):
    out = tmp_path / "distorted"
    places.write_folder(write_tar(tmp_path / "k.tar.gz", sample_files()), out, lams=(-0.3, -0.7))
    entries = json.loads((out / "calibration.json").read_text())["images"]
    assert len(entries) == 2 * 7
    assert {e["path"] for e in entries} >= {"berlin_01_lam-0.3.png", "berlin_01_lam-0.7.png"}
    assert sorted({round(e["lam"], 6) for e in entries}) == [-0.7, -0.3]
    assert len(FolderSource(out, size=HW)) == 14
    with pytest.raises(ValueError, match=r"lam values must be in \[-1, 0\)"):
        places.write_folder(tmp_path / "k.tar.gz", tmp_path / "bad", lams=(0.2,))

    # The per-place medians of a results document, against values worked out by hand.
    labels = [[1.0, 0.5, 0.5, -0.1]] * 3 + [[0.5, 0.5, 0.5, 0.0]]
    predictions = [[1.1, 0.5, 0.5, -0.2], [0.8, 0.5, 0.5, -0.1], [0.95, 0.5, 0.5, 0.0],
                   [0.6, 0.5, 0.5, -0.3]]  # fmt: skip
    results = {"test_sets": {"photos": {
        "files": ["aachen_db_1.jpg", "aachen_query_2.jpg", "aachen_query_3.jpg", "berlin_4.jpg"],
        "labels": labels, "methods": {"deepsup": {"predictions": predictions}}}}}  # fmt: skip
    rows = places.breakdown(results)["deepsup"]
    assert rows["aachen_db"] == pytest.approx({"images": 1, "f_signed": 0.1, "f": 0.1,
                                               "lam_abs": 0.1})  # fmt: skip
    assert rows["aachen_query"] == pytest.approx(
        {"images": 2, "f_signed": -0.125, "f": 0.125, "lam_abs": 0.05}
    )
    assert rows["berlin"] == pytest.approx({"images": 1, "f_signed": 0.2, "f": 0.2,
                                            "lam_abs": 0.3})  # fmt: skip
    with pytest.raises(ValueError, match=r"elsewhere.jpg: not a file of a place"):
        places.place_of("elsewhere.jpg")
