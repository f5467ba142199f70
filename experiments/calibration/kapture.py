"""kapture's text files (NAVER LABS' dataset format): the cameras of a ``sensors.txt``, the
images of a ``records_camera.txt``, and the division model fitted to each camera.

kapture writes cameras in COLMAP's models. Each is read as an OpenCV calibration
``(K, dist)`` (COLMAP's radial terms are OpenCV's ``k1``, ``k2``), so one fit,
:meth:`jaxcal.Camera.from_opencv`, turns any of them into the division model.
"""

from __future__ import annotations

import numpy as np

# kapture (COLMAP) camera models read here: their count of parameters after ``width, height``.
MODELS = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
          "FULL_OPENCV": 12}  # fmt: skip


def data_rows(text: str) -> list[tuple[int, list[str]]]:
    """``(line number, comma-separated fields)`` of a kapture text file, comments skipped."""
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        if line.strip() and not line.lstrip().startswith("#"):
            rows.append((number, [field.strip() for field in line.split(",")]))
    return rows


def opencv_intrinsics(model: str, params: list[float]) -> tuple[float, float, float, float, list]:
    """``(fx, fy, cx, cy, OpenCV dist)`` of a camera of ``model`` with its ``params``."""
    if model.startswith("SIMPLE_") or model == "RADIAL":  # one focal length
        f, cx, cy, *radial = params
        return f, f, cx, cy, radial + [0.0] * (4 - len(radial))  # k1 [k2], p1 = p2 = 0
    fx, fy, cx, cy, *dist = params
    return fx, fy, cx, cy, dist + [0.0] * (4 - len(dist))  # OPENCV, FULL_OPENCV: OpenCV's order


def parse_cameras(text: str, name: str = "sensors.txt") -> dict[str, dict]:
    """``{sensor id: {"model", "hw", "K", "dist"}}`` of the cameras of a kapture
    ``sensors.txt`` (``id, name, camera, MODEL, width, height, params...``)."""
    cameras = {}
    for number, fields in data_rows(text):
        if len(fields) < 3 or fields[2] != "camera":
            continue
        model = fields[3] if len(fields) > 3 else ""
        if model not in MODELS:
            raise ValueError(
                f"{name}:{number}: camera model {model!r} is not one of {list(MODELS)}"
            )
        try:
            values = [float(v) for v in fields[4:]]
        except ValueError:
            raise ValueError(f"{name}:{number}: camera parameters must be numbers") from None
        if len(values) != 2 + MODELS[model]:
            raise ValueError(
                f"{name}:{number}: {model} needs width, height and {MODELS[model]} parameters, "
                f"got {len(values)} values"
            )
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name}:{number}: camera parameters must be finite")
        width, height, *params = values
        fx, fy, cx, cy, dist = opencv_intrinsics(model, params)
        if min(width, height, fx, fy) <= 0:
            raise ValueError(f"{name}:{number}: size and focal lengths must be positive")
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        cameras[fields[0]] = {"model": model, "hw": (int(height), int(width)), "K": K,
                              "dist": np.array(dist)}  # fmt: skip
    if not cameras:
        raise ValueError(f"{name}: no camera")
    return cameras


def parse_records(text: str, name: str = "records_camera.txt") -> list[tuple[str, str]]:
    """``[(sensor id, image path), ...]`` of a ``records_camera.txt``."""
    records = []
    for number, fields in data_rows(text):
        if len(fields) != 3:
            raise ValueError(f"{name}:{number}: expected 'timestamp, device_id, image_path'")
        records.append((fields[1], fields[2]))
    if not records:
        raise ValueError(f"{name}: no images")
    return records


def recorded_image(
    files: dict[str, bytes],
    key: str,
    calibrations: dict,
    sensor: str,
    image_path: str,
    *,
    records: str = "records_camera.txt",
    name: str | None = None,
) -> np.ndarray:
    """The image ``files[key]`` that ``records`` lists as ``image_path`` of ``sensor``, as
    OpenCV decodes it (``(H, W, 3)``, the file's B, G, R order), checked against that sensor's
    calibration in ``calibrations`` (:func:`parse_cameras`). Errors name the file as ``name``
    (default ``key``)."""
    from experiments.calibration.chessboard import decode_image

    name = key if name is None else name
    if sensor not in calibrations:
        raise ValueError(f"{records}: {image_path}: sensor {sensor!r} has no camera")
    if key not in files:
        raise ValueError(f"{name}: missing (listed in {records})")
    image = decode_image(name, files[key], grey=False)
    height, width = calibrations[sensor]["hw"]
    if image.shape[:2] != (height, width):
        raise ValueError(
            f"{name}: {image.shape[1]} x {image.shape[0]} pixels, but sensor {sensor!r} is "
            f"calibrated for {width} x {height}"
        )
    return image


def division_fit(calibration: dict):
    """The division camera fitted to an OpenCV calibration (:meth:`Camera.from_opencv`)."""
    from jaxcal.geometry.camera import Camera

    return Camera.from_opencv(calibration["K"], calibration["dist"], calibration["hw"])


def pixel_lattice(hw: tuple[int, int], step: float = 16.0) -> np.ndarray:
    """``(N, 2)`` pixel coordinates every ``step`` pixels over the image, corners included."""
    height, width = hw
    xs = np.linspace(0.0, width - 1.0, max(2, round((width - 1) / step) + 1))
    ys = np.linspace(0.0, height - 1.0, max(2, round((height - 1) / step) + 1))
    return np.stack(np.meshgrid(xs, ys), axis=-1).reshape(-1, 2)


def division_disagreement(calibration: dict, camera) -> tuple[float, float]:
    """``(RMS, worst)`` distance in pixels, over the image, between each pixel and where the
    division ``camera`` images the ray that the OpenCV ``calibration`` assigns to it."""
    import cv2

    from jaxcal.geometry.twoview import distort_points

    hw = calibration["hw"]
    xy = pixel_lattice(hw)
    rays = cv2.undistortPoints(xy[:, None], calibration["K"], calibration["dist"]).reshape(-1, 2)
    f_px, cx_px, cy_px = (float(v) for v in camera.pixel_params(hw))
    s_d, valid = distort_points(rays, float(camera.lam))
    if not np.all(valid):
        return float("inf"), float("inf")
    error = np.linalg.norm(s_d * f_px + (cx_px, cy_px) - xy, axis=1)
    return float(np.sqrt(np.mean(error**2))), float(np.max(error))


def camera_report(calibration: dict, camera, images: list[str]) -> dict:
    """One camera's calibration as recorded, its division fit and their disagreement."""
    rms, worst = division_disagreement(calibration, camera)
    return {
        "images": images,
        "model": calibration["model"],
        "hw": list(calibration["hw"]),
        "K": calibration["K"].tolist(),
        "dist_opencv": calibration["dist"].tolist(),
        "division": {n: float(getattr(camera, n)) for n in ("f", "cx", "cy", "lam")},
        "division_disagreement_rms_px": rms,
        "division_disagreement_max_px": worst,
    }
