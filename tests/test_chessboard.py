"""experiments.calibration.chessboard: chessboard views rendered here in numpy through a known
division camera (ray casting onto the board plane, independent of jaxcal's warps), then
calibrated by the module from the pictures alone."""

from __future__ import annotations

import io
import json
import tarfile

import cv2
import numpy as np
import pytest

from experiments.calibration import chessboard

HW = (480, 640)
TRUE = {"f_px": 520.0, "cx_px": 331.0, "cy_px": 236.0, "lam": -0.30}
SUPERSAMPLE = 3


def rotation(rx_deg: float, ry_deg: float) -> np.ndarray:
    rx, ry = np.radians([rx_deg, ry_deg])
    Rx = np.array([[1, 0, 0], [0, np.cos(rx), -np.sin(rx)], [0, np.sin(rx), np.cos(rx)]])
    Ry = np.array([[np.cos(ry), 0, np.sin(ry)], [0, 1, 0], [-np.sin(ry), 0, np.cos(ry)]])
    return Ry @ Rx


def render_view(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Grey ``HW`` image of the 9 x 6 inner-corner board (unit squares, corner ``(i, j)`` at
    board point ``(i, j, 0)``) at pose ``X_cam = R X_board + t`` through the division camera."""
    height, width = HW
    n = SUPERSAMPLE
    offsets = (np.arange(n) + 0.5) / n - 0.5
    ys = (np.arange(height)[:, None] + offsets[None, :]).ravel()
    xs = (np.arange(width)[:, None] + offsets[None, :]).ravel()
    x, y = np.meshgrid(xs, ys)
    s_d = np.stack([(x - TRUE["cx_px"]) / TRUE["f_px"], (y - TRUE["cy_px"]) / TRUE["f_px"]], -1)
    s_u = s_d / (1.0 + TRUE["lam"] * np.sum(s_d**2, axis=-1, keepdims=True))
    rays = np.concatenate([s_u, np.ones_like(s_u[..., :1])], axis=-1)
    normal = R[:, 2]
    depth = (normal @ t) / (rays @ normal)
    board = (rays * depth[..., None] - t) @ R  # R^T (X - t), row vectors
    u, v = board[..., 0], board[..., 1]
    squares = (u >= -1) & (u < 9) & (v >= -1) & (v < 6)
    black = squares & ((np.floor(u) + np.floor(v)) % 2 == 0)
    margin = (u >= -2.5) & (u < 10.5) & (v >= -2.5) & (v < 7.5)
    value = np.where(margin, 235.0, 120.0)
    value = np.where(black, 25.0, value)
    value = value.reshape(height, n, width, n).mean(axis=(1, 3))
    return np.clip(np.round(value), 0, 255).astype(np.uint8)


VIEWS = [  # (tilt about x, tilt about y, board origin in camera coordinates)
    (0, 0, (-4.5, -2.5, 13.0)),
    (25, 0, (-4.5, -2.5, 13.0)),
    (-20, 15, (-8.0, -5.0, 14.0)),
    (15, -25, (-1.5, -0.5, 14.0)),
    (-10, -20, (-8.5, 0.0, 15.0)),
    (20, 20, (-1.0, -5.5, 15.0)),
    (0, 30, (-5.0, -3.0, 12.0)),
]


@pytest.fixture(scope="module")
def sample_folder(tmp_path_factory):
    """The rendered views as OpenCV's sample names, the same views for both cameras."""
    folder = tmp_path_factory.mktemp("opencv_samples")
    for k, (rx, ry, t) in enumerate(VIEWS, start=1):
        image = render_view(rotation(rx, ry), np.asarray(t, np.float64))
        ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        for camera in chessboard.CAMERAS:
            (folder / f"{camera}{k:02d}.jpg").write_bytes(encoded.tobytes())
    return folder


def test_calibration_recovers_the_division_camera_from_the_pictures(sample_folder, tmp_path):
    out = tmp_path / "out"
    report = chessboard.write_folder(sample_folder, out)
    for camera in chessboard.CAMERAS:
        row = report[camera]
        assert len(row["views_with_board"]) == len(VIEWS)
        division = row["division"]
        # The principal point is the least constrained: seven views pin it to about a pixel.
        assert division["f"] * HW[1] == pytest.approx(TRUE["f_px"], rel=0.005)
        assert division["cx"] * HW[1] == pytest.approx(TRUE["cx_px"], abs=2.0)
        assert division["cy"] * HW[0] == pytest.approx(TRUE["cy_px"], abs=2.0)
        assert division["lam"] == pytest.approx(TRUE["lam"], abs=0.01)
        assert row["division_reprojection_rms_px"] < 0.15
    calibration = json.loads((out / "calibration.json").read_text())
    assert len(calibration["images"]) == 2 * len(VIEWS)
    entry = calibration["images"][0]
    assert (entry["width"], entry["height"]) == HW[::-1]
    assert entry["lam"] == report["left"]["division"]["lam"]
    np.testing.assert_allclose(np.asarray(entry["K"])[0, 0], entry["f"] * HW[1])
    # The photographs are copied, not re-encoded.
    assert (out / entry["path"]).read_bytes() == (sample_folder / entry["path"]).read_bytes()


def test_division_reprojection_is_the_pinhole_projection_when_lam_is_zero():
    R, t = rotation(10, -15), np.array([-4.0, -2.0, 12.0])
    rvec = cv2.Rodrigues(R)[0].ravel()
    params = np.concatenate([[500.0, 320.0, 240.0, 0.0], rvec, t])
    K = np.array([[500.0, 0, 320.0], [0, 500.0, 240.0], [0, 0, 1]])
    expected = cv2.projectPoints(chessboard.board_points(), rvec, t, K, None)[0].reshape(-1, 2)
    np.testing.assert_allclose(chessboard.division_reprojection(params, 1)[0], expected, atol=1e-9)


def test_images_are_read_from_a_source_tarball(sample_folder):
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w:gz") as archive:
        for path in sorted(sample_folder.iterdir()):
            archive.add(path, arcname=f"opencv-python-4.0/opencv/samples/data/{path.name}")
        archive.add(sample_folder / "left01.jpg", arcname="elsewhere/left99.jpg")  # not samples
    tarball = sample_folder.parent / "opencv-python-4.0.tar.gz"
    tarball.write_bytes(buffer.getvalue())
    from_tar = chessboard.read_sample_images(tarball)
    from_folder = chessboard.read_sample_images(sample_folder)
    assert from_tar == from_folder


def test_bad_sources_are_named(tmp_path, capsys):
    with pytest.raises(ValueError, match="no such folder"):
        chessboard.read_sample_images(tmp_path / "missing")
    with pytest.raises(ValueError, match="at least 6 needed"):
        chessboard.read_sample_images(tmp_path)
    junk = tmp_path / "junk.tar.gz"
    junk.write_bytes(b"not a tarball")
    assert chessboard.main(["--opencv", str(junk), "--out", str(tmp_path / "o")]) == 1
    assert "junk.tar.gz: not a readable tar archive" in capsys.readouterr().err
    with pytest.raises(ValueError, match="left01.jpg: not a decodable image"):
        chessboard.decode_grey("left01.jpg", b"\xff\xd8 truncated")
