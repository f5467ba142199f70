"""Calibration files: the JSON schema and its validator, OpenCV and ORB-SLAM YAML read back by
OpenCV, COLMAP cameras.txt read back by pycolmap."""

import copy
import json

import cv2
import numpy as np
import pytest

from jaxcal.calibration import export
from jaxcal.data.folder import read_opencv_matrices
from jaxcal.geometry.camera import Camera

HW = (375, 1242)
CAMERA = Camera(0.58, 0.49, 0.46, -0.39)


def _document():
    image = {"path": "a.png", **export.camera_record(HW, CAMERA)}
    lines = {
        "path": "b.png",
        **export.calibration_record(HW, f=None, cx=0.5, cy=0.5, lam=None, k_diag=-0.1),
    }
    aggregate = {"method": "median", "n": 2, **export.camera_record(HW, CAMERA)}
    return export.calibration_document(
        [image, lines],
        checkpoint="model.safetensors",
        aggregate=aggregate,
        skipped=[{"path": "c.png", "error": "c.png: cannot read as an image"}],
    )


# ---- JSON ----------------------------------------------------------------------------------


def test_record_K_is_the_pixel_matrix():
    record = export.camera_record(HW, CAMERA)
    np.testing.assert_allclose(record["K"], np.asarray(CAMERA.K(HW)), rtol=1e-6)
    assert (record["width"], record["height"]) == (1242, 375)
    assert export.calibration_record(HW, f=None, cx=0.5, cy=0.5, lam=None)["K"] is None


def test_json_round_trip(tmp_path):
    document = _document()
    path = tmp_path / "calibration.json"
    export.write_json(path, document)
    assert export.read_json(path) == document
    camera, hw = export.camera_from_record(document["images"][0])
    assert hw == HW and camera.lam == pytest.approx(-0.39)
    with pytest.raises(ValueError, match="f is unknown"):
        export.camera_from_record(document["images"][1])


def _broken(edit):
    document = copy.deepcopy(_document())
    edit(document)
    return document


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("images"), r"\$: missing key 'images'"),
        (lambda d: d.update(version=2), r"\$\.version: must be 1"),
        (lambda d: d["images"][0].update(f=-0.5), r"\$\.images\[0\]\.f: must be > 0"),
        (lambda d: d["images"][0].update(cx=float("nan")), r"images\[0\]\.cx: must be number"),
        (lambda d: d["images"][0].update(width=True), r"images\[0\]\.width: must be integer"),
        (lambda d: d["images"][0]["K"].pop(), r"images\[0\]\.K: matches none"),
        (lambda d: d["images"][0]["K"][0].__setitem__(2, 700.0), r"images\[0\]\.K: does not"),
        (lambda d: d["aggregate"].pop("n"), r"aggregate: missing key 'n'"),
        (lambda d: d["skipped"][0].pop("error"), r"skipped\[0\]: missing key 'error'"),
        (lambda d: d.update(mirror_averaged=1), r"\$\.mirror_averaged: must be boolean"),
    ],
)
def test_validator_names_the_offending_key(edit, message):
    with pytest.raises(ValueError, match=message):
        export.validate_document(_broken(edit))


def test_read_json_errors_name_the_file(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not JSON"):
        export.read_json(path)
    path.write_text(json.dumps({"version": 1}))
    with pytest.raises(ValueError, match="bad.json: .*missing key 'checkpoint'"):
        export.read_json(path)


def test_schema_agrees_with_jsonschema_where_installed():
    jsonschema = pytest.importorskip("jsonschema")
    jsonschema.validate(_document(), export.CALIBRATION_SCHEMA)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(_broken(lambda d: d.pop("images")), export.CALIBRATION_SCHEMA)


# ---- OpenCV and ORB-SLAM -----------------------------------------------------------------


def _lattice(hw, n=25):
    xs, ys = np.meshgrid(np.linspace(0, hw[1] - 1, n), np.linspace(0, hw[0] - 1, n))
    return np.stack([xs.ravel(), ys.ravel()], 1)


def _assert_polynomial_within_reported_error(K, dist, max_error):
    """The exported polynomial, applied by OpenCV itself, maps each pixel's undistorted ray back
    onto the pixel within the reported worst error."""
    distorted = _lattice(HW)
    undistorted = np.asarray(CAMERA.undistort_pixels(distorted.astype(np.float32), HW))
    f_px, cx_px, cy_px = CAMERA.pixel_params(HW)
    rays = np.concatenate([(undistorted - (cx_px, cy_px)) / f_px, np.ones((len(distorted), 1))], 1)
    projected, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    error = np.linalg.norm(projected.reshape(-1, 2) - distorted, axis=1)
    assert error.max() <= max_error + 1e-3
    assert max_error < 3.0  # a usable fit for this strong (KITTI-like) distortion


def test_opencv_yaml_reads_back_with_filestorage(tmp_path):
    path = tmp_path / "camera.yaml"
    max_error = export.write_opencv_yaml(path, CAMERA, HW)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    K = storage.getNode("camera_matrix").mat()
    dist = storage.getNode("distortion_coefficients").mat().ravel()
    assert (storage.getNode("image_width").real(), storage.getNode("image_height").real()) == (
        1242,
        375,
    )
    assert storage.getNode("division_lambda").real() == pytest.approx(-0.39)
    assert storage.getNode("fit_max_error_px").real() == pytest.approx(max_error)
    storage.release()
    np.testing.assert_allclose(K, np.asarray(CAMERA.K(HW)), rtol=1e-6)
    assert dist.shape == (5,) and dist[2] == dist[3] == 0.0
    _assert_polynomial_within_reported_error(K, dist, max_error)
    K_read, dist_read, hw = read_opencv_matrices(path)
    assert hw == HW
    np.testing.assert_array_equal(K_read, K)
    np.testing.assert_array_equal(dist_read, dist)


def test_read_opencv_yaml_names_a_missing_key(tmp_path):
    path = tmp_path / "partial.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 10\nimage_height: 10\n")
    with pytest.raises(ValueError, match="partial.yaml: key 'camera_matrix': missing"):
        read_opencv_matrices(path)


@pytest.mark.parametrize("version", [2, 3])
def test_orbslam_settings_read_back_with_filestorage(tmp_path, version):
    path = tmp_path / "orbslam.yaml"
    max_error = export.write_orbslam_yaml(path, CAMERA, HW, version=version, fps=10.0)
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    prefix = "Camera." if version == 2 else "Camera1."
    values = {k: storage.getNode(prefix + k).real() for k in ("fx", "fy", "cx", "cy")}
    dist = np.array([storage.getNode(prefix + k).real() for k in ("k1", "k2", "p1", "p2", "k3")])
    size = (storage.getNode("Camera.width").real(), storage.getNode("Camera.height").real())
    fps_node = storage.getNode("Camera.fps")
    fps, fps_is_int = fps_node.real(), fps_node.isInt()
    n_features = storage.getNode("ORBextractor.nFeatures").real()
    file_version = storage.getNode("File.version").string()
    storage.release()
    f_px, cx_px, cy_px = (float(v) for v in CAMERA.pixel_params(HW))
    assert values == pytest.approx({"fx": f_px, "fy": f_px, "cx": cx_px, "cy": cy_px})
    assert size == (1242, 375) and fps == 10.0 and n_features == 2000
    assert file_version == ("1.0" if version == 3 else "")
    assert fps_is_int == (version == 3)  # ORB-SLAM3 reads it as an int
    K = np.asarray(CAMERA.K(HW), np.float64)
    _assert_polynomial_within_reported_error(K, dist, max_error)


# ---- COLMAP ---------------------------------------------------------------------------------


def test_colmap_cameras_txt_reads_back_with_pycolmap(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    other = Camera(1.2, 0.5, 0.52, -0.1)
    cameras = [(CAMERA, HW), (other, (480, 640))]
    assert export.export_calibration(tmp_path / "cameras.txt", cameras) == 0.0
    (tmp_path / "images.txt").write_text("")
    (tmp_path / "points3D.txt").write_text("")
    reconstruction = pycolmap.Reconstruction(str(tmp_path))
    for camera_id, (camera, hw) in enumerate(cameras, start=1):
        colmap = reconstruction.cameras[camera_id]
        assert "SIMPLE_DIVISION" in str(colmap.model)
        assert (colmap.height, colmap.width) == hw
        np.testing.assert_allclose(colmap.params, camera.colmap_params(hw), rtol=1e-9)
        # The same ray for the same pixel: COLMAP's pixel centres are at +0.5.
        pixels = _lattice(hw, 7)
        ours = np.asarray(camera.undistort_pixels(pixels.astype(np.float32), hw), np.float64)
        f_px, cx_px, cy_px = (float(v) for v in camera.pixel_params(hw))
        ours = (ours - (cx_px, cy_px)) / f_px
        np.testing.assert_allclose(colmap.cam_from_img(pixels + 0.5), ours, atol=1e-5)


def test_export_format_by_suffix_and_clear_errors(tmp_path):
    assert export.export_format("a.yaml") == "opencv"
    assert export.export_format("a.YML") == "opencv"
    assert export.export_format("cameras.txt") == "colmap"
    assert export.export_format("a.yaml", "orbslam3") == "orbslam3"
    with pytest.raises(ValueError, match="cannot tell the export format"):
        export.export_format("a.cfg")
    with pytest.raises(ValueError, match="unknown export format"):
        export.export_format("a.yaml", "kalibr")
    with pytest.raises(ValueError, match="holds one camera, got 2"):
        export.export_calibration(tmp_path / "a.yaml", [(CAMERA, HW), (CAMERA, HW)])
