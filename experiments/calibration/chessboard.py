"""``python -m experiments.calibration.chessboard --opencv SRC --out DIR``: real photographs
through a real lens, calibrated here from their chessboard, as a calibrated folder that
``python -m experiments.calibration --photos DIR`` evaluates.

The photographs are OpenCV's stereo-calibration samples (``samples/data/left01.jpg`` ...
``right14.jpg``, no ``*10``: 13 views of a 9 x 6 inner-corner chessboard from each camera of a
640 x 480 stereo rig, an office around the board). OpenCV's source tree holds them, and so does
the source distribution of ``opencv-python`` on PyPI: ``SRC`` is either a folder holding the
JPEGs (e.g. ``opencv/samples/data``) or such a ``.tar.gz``, read without unpacking it all.

Each camera is calibrated from its own 13 views: corners by ``cv2.findChessboardCorners`` and
``cv2.cornerSubPix``, then ``cv2.calibrateCamera`` with square pixels
(``CALIB_FIX_ASPECT_RATIO``) and no tangential terms (``CALIB_ZERO_TANGENT_DIST``: the division
model has none), radial ``k1, k2, k3``. The division model is fitted to that calibration
(:meth:`jaxcal.Camera.from_opencv`), and the fit's worst and RMS disagreement with OpenCV's
undistortion over the image is reported in pixels, beside the calibration's reprojection error.
Unlike the Middlebury pair (:mod:`experiments.calibration.middlebury`), these photographs carry
their lens's own barrel distortion (``k1`` about -0.27, a 74-degree view): no synthetic warp.

Writes the JPEGs as they are, ``calibration.json`` (the jaxcal JSON schema, one entry per
image) and ``chessboard.json`` (each camera's OpenCV calibration, the division fit and its
residuals).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tarfile
from pathlib import Path

import numpy as np

from experiments.calibration.middlebury import calibration_entry, write_calibration

BOARD = (9, 6)  # inner corners per row and column
CAMERAS = ("left", "right")
FILE_PATTERN = re.compile(r"(?:^|/)(left|right)(\d\d)\.jpg$")
# At least this many views with a found board per camera: fewer constrain k2 and k3 poorly.
MIN_VIEWS = 6
CALIBRATION_FLAGS = ("CALIB_FIX_ASPECT_RATIO", "CALIB_ZERO_TANGENT_DIST")


def read_source_files(source: Path, wanted, *, recursive: bool) -> list[tuple[str, bytes]]:
    """``[(path, bytes), ...]`` of the files of a folder (its own files, or every file below it
    when ``recursive``; paths in POSIX form) or of a ``.tar.gz`` (member names), read without
    unpacking the rest, whose path ``wanted(path, in_archive)`` accepts."""
    if source.is_dir():
        paths = source.rglob("*") if recursive else source.iterdir()
        return [
            (path.as_posix(), path.read_bytes())
            for path in sorted(paths)
            if path.is_file() and wanted(path.as_posix(), False)
        ]
    if not source.is_file():
        raise ValueError(f"{source}: no such folder or archive")
    try:
        with tarfile.open(source, "r:*") as archive:
            return [
                (member.name, archive.extractfile(member).read())
                for member in archive
                if member.isfile() and wanted(member.name, True)
            ]
    except (tarfile.TarError, OSError, EOFError) as error:
        raise ValueError(f"{source}: not a readable tar archive ({error})") from None


def read_sample_images(source: Path) -> dict[str, list[tuple[str, bytes]]]:
    """``{"left": [(file name, JPEG bytes), ...], "right": [...]}`` in file order, from a folder
    or a ``.tar.gz`` holding ``leftNN.jpg`` / ``rightNN.jpg``."""

    def wanted(path: str, in_archive: bool) -> bool:
        return bool(FILE_PATTERN.search(path)) and (not in_archive or "samples/data/" in path)

    found: dict[str, list[tuple[str, bytes]]] = {camera: [] for camera in CAMERAS}
    for path, data in read_source_files(source, wanted, recursive=False):
        found[FILE_PATTERN.search(path).group(1)].append((Path(path).name, data))
    for camera in CAMERAS:
        found[camera].sort()
        if len(found[camera]) < MIN_VIEWS:
            raise ValueError(
                f"{source}: {len(found[camera])} {camera}NN.jpg images, at least {MIN_VIEWS} needed"
            )
    return found


def decode_image(name: str, data: bytes, *, grey: bool) -> np.ndarray:
    """The image as OpenCV decodes it: ``(H, W)`` grey, or ``(H, W, 3)`` in the file's B, G, R
    order; a clear error for anything it cannot decode."""
    import cv2

    flags = cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ValueError(f"{name}: not a decodable image (empty, truncated or corrupt)")
    return image


def decode_grey(name: str, data: bytes) -> np.ndarray:
    return decode_image(name, data, grey=True)


def board_corners(grey: np.ndarray) -> np.ndarray | None:
    """The chessboard's inner corners ``(N, 1, 2)`` float32 to a tenth of a pixel, or ``None``."""
    import cv2

    found, corners = cv2.findChessboardCorners(grey, BOARD)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    return cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), criteria)


def board_points(square: float = 1.0) -> np.ndarray:
    """The inner corners on the board plane ``(N, 3)`` float32, in OpenCV's corner order."""
    columns, rows = BOARD
    grid = np.mgrid[0:columns, 0:rows].T.reshape(-1, 2)
    return np.concatenate([grid, np.zeros((len(grid), 1))], axis=1).astype(np.float32) * square


def calibrate_views(images: list[np.ndarray]) -> dict:
    """OpenCV's calibration of one camera from its grey views: ``K``, ``dist`` (5), the RMS
    reprojection error in pixels, the views that had a board, their corners and board poses."""
    import cv2

    hw = images[0].shape[:2]
    if any(image.shape[:2] != hw for image in images):
        raise ValueError("the views of one camera differ in size")
    corners = [board_corners(image) for image in images]
    used = [i for i, c in enumerate(corners) if c is not None]
    if len(used) < MIN_VIEWS:
        raise ValueError(f"the board was found in {len(used)} views, at least {MIN_VIEWS} needed")
    flags = 0
    for name in CALIBRATION_FLAGS:
        flags |= getattr(cv2, name)
    K0 = np.array([[1.0, 0, hw[1] / 2], [0, 1.0, hw[0] / 2], [0, 0, 1]])  # fx : fy fixed at 1
    corners = [corners[i].reshape(-1, 2).astype(np.float64) for i in used]
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        [board_points()] * len(used), [c[:, None].astype(np.float32) for c in corners],
        hw[::-1], K0, None, flags=flags,
    )  # fmt: skip
    poses = np.concatenate([np.ravel(rvecs), np.ravel(tvecs)])
    return {"K": K, "dist": dist.ravel(), "rms_px": float(rms), "views": used, "hw": hw,
            "corners": corners, "poses": poses}  # fmt: skip


def division_reprojection(params: np.ndarray, n_views: int) -> np.ndarray:
    """The board's corners ``(n_views, N, 2)`` in pixels through a division camera:
    ``params = (f_px, cx_px, cy_px, lam, rvecs (n_views x 3), tvecs (n_views x 3))``."""
    import cv2

    from jaxcal.geometry.twoview import distort_points

    f_px, cx_px, cy_px, lam = params[:4]
    rvecs = params[4 : 4 + 3 * n_views].reshape(n_views, 3)
    tvecs = params[4 + 3 * n_views :].reshape(n_views, 3)
    K = np.array([[f_px, 0, cx_px], [0, f_px, cy_px], [0, 0, 1]])
    board = board_points()
    points = np.stack(
        [cv2.projectPoints(board, r, t, K, None)[0].reshape(-1, 2) for r, t in
         zip(rvecs, tvecs, strict=True)]
    )  # fmt: skip
    s_d, _ = distort_points((points - [cx_px, cy_px]) / f_px, lam)
    return s_d * f_px + [cx_px, cy_px]


def division_calibration(opencv: dict) -> tuple:
    """``(Camera, reprojection RMS px)``: the division model calibrated on the board's corners
    themselves (camera and board poses by least squares), started from OpenCV's calibration
    with ``lam`` fitted to its distortion (:meth:`jaxcal.Camera.from_opencv`)."""
    from scipy.optimize import least_squares

    from jaxcal.geometry.camera import Camera

    hw, observed = opencv["hw"], np.stack(opencv["corners"])
    start = Camera.from_opencv(opencv["K"], opencv["dist"], hw)
    f_px, cx_px, cy_px = start.f * hw[1], start.cx * hw[1], start.cy * hw[0]
    x0 = np.concatenate([[f_px, cx_px, cy_px, start.lam], opencv["poses"]])
    n_views = len(observed)

    def residuals(params):
        return (division_reprojection(params, n_views) - observed).ravel()

    solution = least_squares(residuals, x0, x_scale="jac", method="lm")
    f_px, cx_px, cy_px, lam = solution.x[:4]
    rms = float(np.sqrt(np.mean(solution.fun.reshape(-1, 2) ** 2) * 2))
    camera = Camera(f_px / hw[1], cx_px / hw[1], cy_px / hw[0], float(lam))
    return camera, rms


def write_folder(source: Path, out: Path) -> dict:
    """The photographs of ``source`` in ``out`` with ``calibration.json`` and
    ``chessboard.json``; returns the latter."""
    samples = read_sample_images(source)
    out.mkdir(parents=True, exist_ok=True)
    entries, report = [], {"board_inner_corners": list(BOARD), "flags": list(CALIBRATION_FLAGS)}
    for camera_name in CAMERAS:
        names = [name for name, _ in samples[camera_name]]
        images = [decode_grey(name, data) for name, data in samples[camera_name]]
        opencv = calibrate_views(images)
        camera, division_rms = division_calibration(opencv)
        report[camera_name] = {
            "images": names,
            "views_with_board": [names[i] for i in opencv["views"]],
            "K": opencv["K"].tolist(),
            "dist": opencv["dist"].tolist(),
            "reprojection_rms_px": opencv["rms_px"],
            "division": {n: float(getattr(camera, n)) for n in ("f", "cx", "cy", "lam")},
            "division_reprojection_rms_px": division_rms,
        }
        for name, data in samples[camera_name]:
            (out / name).write_bytes(data)
            entries.append(calibration_entry(name, opencv["hw"], camera))
    write_calibration(out, entries)
    (out / "chessboard.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.calibration.chessboard",
        description="Calibrate OpenCV's stereo chessboard samples and write them as a calibrated "
        "folder for python -m experiments.calibration --photos DIR.",
    )
    parser.add_argument(
        "--opencv", type=Path, required=True,
        help="a folder with leftNN.jpg/rightNN.jpg (OpenCV's samples/data) or the "
        "opencv-python source .tar.gz from PyPI",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, required=True, help="folder to write")
    args = parser.parse_args(argv)
    try:
        report = write_folder(args.opencv, args.out)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for name in CAMERAS:
        row = report[name]
        division = ", ".join(f"{k} {v:.4f}" for k, v in row["division"].items())
        print(
            f"{name}: {len(row['views_with_board'])}/{len(row['images'])} views; division model "
            f"{division}, reprojection {row['division_reprojection_rms_px']:.3f} px RMS (OpenCV's "
            f"k1 k2 k3: {row['reprojection_rms_px']:.3f})"
        )
    print(f"wrote {sum(len(report[n]['images']) for n in CAMERAS)} calibrated images to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
