"""A folder of the user's own calibrated images, with a calibration file.

Calibration files (found in the folder as ``calibration.json``, ``calibration.yaml`` /
``.yml``, ``camera.json`` or ``camera.yaml`` / ``.yml``, or named explicitly):

- **OpenCV YAML** (``cv2.FileStorage``): ``camera_matrix`` (3x3 ``!!opencv-matrix``),
  ``distortion_coefficients`` (``k1 k2 p1 p2 [k3]``, optional) and ``image_width`` /
  ``image_height`` (the size ``camera_matrix`` is for; optional, default: each image's own). A
  non-zero distortion is converted to the division model
  (:meth:`jaxcal.geometry.camera.Camera.from_opencv`) and elements carry ``"lam"``.
- **jaxcal JSON** (the schema ``python -m jaxcal.calibrate --json`` writes, DESIGN.md):
  ``{"version": 1, "images": [{"path", "width", "height", "f", "cx", "cy", "lam", "K"}, ...],
  "aggregate": {"f", "cx", "cy", "lam", "K"}}``. An image listed in ``images`` (by its path
  relative to the calibration file, or its file name) uses its own entry; the others use
  ``aggregate``. An entry's pixel ``K`` is for its ``width`` x ``height`` (default: the image's
  own size); without ``K``, the normalized ``f, cx, cy`` are applied to the image's size.
  ``lam`` (default 0) is carried as ``"lam"`` (by every element) when any image has one.

Errors in a calibration file name the file, the line and the key.

Splits: if the folder has ``train/``, ``val/`` or ``test/`` subfolders, a split reads its own
(sharing the calibration file of the top folder unless it has one); otherwise ``"all"`` and
``"test"`` read every image, and ``"train"`` / ``"val"`` divide them by a stable hash of the
file name (``val_fraction`` of them, at least one, go to ``"val"``), so that adding images never
moves old ones between splits.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jaxcal.data.formats import IMAGE_SUFFIXES, is_image_file, known
from jaxcal.data.images import (
    FileRecords,
    check_on_error,
    division_from_opencv,
    fit_to_size,
    key_error,
    normalized_K,
    read_image,
    resize_K,
)
from jaxcal.validation import check_size

CALIBRATION_NAMES = (
    "calibration.json",
    "calibration.yaml",
    "calibration.yml",
    "camera.json",
    "camera.yaml",
    "camera.yml",
)
SPLITS = ("all", "train", "val", "test")


@dataclasses.dataclass(frozen=True)
class Calibration:
    """One camera: pixel ``K`` for images of ``hw`` (``None``: any size), or normalized
    ``(f, cx, cy)`` when ``K`` is ``None``; ``lam`` the division-model distortion."""

    K: np.ndarray | None
    hw: tuple[int, int] | None
    normalized: tuple[float, float, float] | None
    lam: float = 0.0

    def K_for(self, image_hw: tuple[int, int]) -> np.ndarray:
        """The pixel ``K (3, 3)`` of an image of ``image_hw``."""
        if self.K is None:
            f, cx, cy = self.normalized
            height, width = image_hw
            return np.array(
                [[f * width, 0.0, cx * width], [0.0, f * width, cy * height], [0, 0, 1]]
            )
        if self.hw is None or tuple(self.hw) == tuple(image_hw):
            return np.array(self.K, np.float64)
        return resize_K(self.K, self.hw, image_hw)


# ---- OpenCV YAML ----------------------------------------------------------------------------


def read_opencv_matrices(path) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    """``(K (3, 3), dist (n,), hw or None)`` from an OpenCV FileStorage calibration
    (``camera_matrix``, ``distortion_coefficients``, optional ``image_width``/``image_height``);
    a ``ValueError`` ``"FILE[:LINE]: key 'KEY': PROBLEM"`` for anything unreadable."""
    import cv2

    path = Path(path)
    text = path.read_text(errors="replace")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except Exception as error:  # OpenCV reports "FILE(LINE): reason" for a parse error
        # The cv2.error may arrive as the cause of a SystemError raised by the constructor.
        message = " ".join(str(e) for e in (error, error.__cause__) if e is not None)
        raise _yaml_parse_error(path, text, message) from None

    def matrix(key):
        try:
            return storage.getNode(key).mat()
        except cv2.error as error:  # e.g. rows x cols disagreeing with the data
            reason = str(error).strip().splitlines()[-1]
            raise key_error(path, text, key, f"not a readable matrix: {reason}") from None

    try:
        K = matrix("camera_matrix")
        if K is None or K.shape != (3, 3):
            problem = "missing" if K is None else f"expected a 3x3 matrix, got {K.shape}"
            raise key_error(path, text, "camera_matrix", problem)
        dist = matrix("distortion_coefficients")
        dist = np.zeros(5) if dist is None else dist.astype(np.float64).ravel()
        if dist.size not in (4, 5, 8, 12, 14):
            problem = f"expected 4, 5, 8, 12 or 14 coefficients, got {dist.size}"
            raise key_error(path, text, "distortion_coefficients", problem)
        width, height = (storage.getNode(k) for k in ("image_width", "image_height"))
        hw = None
        if not width.empty() and not height.empty():
            hw = (int(height.real()), int(width.real()))
            if min(hw) < 1:
                raise key_error(path, text, "image_width", f"image size must be positive: {hw}")
    finally:
        storage.release()
    K = K.astype(np.float64)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise key_error(path, text, "camera_matrix", "focal lengths must be positive and finite")
    return K, dist, hw


def read_opencv_yaml(path: Path, image_hw: Callable[[], tuple[int, int]]) -> Calibration:
    """An OpenCV calibration (:func:`read_opencv_matrices`) as the division model.

    ``image_hw()`` gives the image size to fit the division model over when the file has none."""
    K, dist, hw = read_opencv_matrices(path)
    if not np.any(dist):
        return Calibration(K, hw, None, 0.0)
    fit_hw = hw or image_hw()
    K_division, lam = division_from_opencv(K, dist, fit_hw)
    return Calibration(K_division, fit_hw, None, lam)


def _yaml_parse_error(path: Path, text: str, message: str) -> ValueError:
    match = re.search(r"\((\d+)\):\s*([^'\n]+)", message)
    if match is None:
        return ValueError(f"{path}: not a readable OpenCV YAML file: {message.strip()}")
    line = int(match.group(1))
    # The top-level key (no indentation) being parsed at that line.
    keys = [re.match(r"([A-Za-z_]\w*)\s*:", row) for row in text.splitlines()[:line]]
    key = next((m.group(1) for m in reversed(keys) if m), None)
    where = f"key {key!r}: " if key else ""
    return ValueError(f"{path}:{line}: {where}{match.group(2).strip()}")


# ---- jaxcal JSON ----------------------------------------------------------------------------


def read_jaxcal_json(path: Path) -> tuple[dict[str, Calibration], Calibration | None]:
    """``({image path or name: calibration}, aggregate or None)`` of a jaxcal JSON file."""
    text = path.read_text(errors="replace")
    try:
        document = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}:{error.lineno}: not valid JSON: {error.msg}") from None
    if not isinstance(document, dict):
        raise ValueError(f"{path}:1: expected a JSON object with 'images' and/or 'aggregate'")
    entries = document.get("images", [])
    if not isinstance(entries, list):
        raise key_error(path, text, "images", "expected a list of image entries")
    per_image = {}
    for entry in entries:
        if not isinstance(entry, dict) or not isinstance(entry.get("path"), str):
            raise key_error(path, text, "images", "every entry needs a 'path' string")
        per_image[entry["path"]] = _json_camera(path, text, entry, anchor=entry["path"])
    aggregate = document.get("aggregate")
    if aggregate is not None:
        if not isinstance(aggregate, dict):
            raise key_error(path, text, "aggregate", "expected an object")
        aggregate = _json_camera(path, text, aggregate, anchor=None)
    if not per_image and aggregate is None:
        raise ValueError(f"{path}: neither 'images' nor 'aggregate' calibrates any image")
    return per_image, aggregate


def _json_camera(path: Path, text: str, entry: dict, anchor: str | None) -> Calibration:
    # Errors point at the key inside this entry: search from where the entry's path is written.
    start = max(text.find(json.dumps(anchor)) if anchor else text.find('"aggregate"'), 0)

    def fail(key, problem):
        return key_error(path, text, key, problem, start)

    def number(key, default=None):
        value = entry.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not np.isfinite(value):
            raise fail(key, f"expected a finite number, got {value!r}")
        return float(value)

    lam = number("lam", 0.0)
    hw = None
    if "width" in entry or "height" in entry:
        hw = (int(number("height")), int(number("width")))
        if min(hw) < 1:
            raise fail("width", f"image size must be positive, got {hw}")
    if entry.get("K") is not None:
        try:
            K = np.array(entry["K"], np.float64)
        except (TypeError, ValueError):
            raise fail("K", "expected a 3x3 list of numbers") from None
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise fail("K", f"expected a 3x3 matrix with positive focal lengths, got {entry['K']}")
        return Calibration(K, hw, None, lam)
    if "f" in entry and entry["f"] is None:
        raise fail("f", "unknown (null): this calibration has no focal length to train or test on")
    f, cx, cy = (number(key) for key in ("f", "cx", "cy"))
    if f <= 0:
        raise fail("f", f"must be positive, got {f}")
    if hw is None:
        return Calibration(None, None, (f, cx, cy), lam)
    return Calibration(normalized_K(f, cx, cy, hw), hw, None, lam)


# ---- the source -----------------------------------------------------------------------------


def find_calibration(*folders: Path) -> Path:
    """The first calibration file (:data:`CALIBRATION_NAMES`) in ``folders``, in order."""
    for folder in folders:
        for name in CALIBRATION_NAMES:
            if (folder / name).is_file():
                return folder / name
    raise ValueError(
        f"{folders[0]}: no calibration file ({', '.join(CALIBRATION_NAMES)}); pass calibration=PATH"
    )


def list_images(folder: Path, recursive: bool) -> list[Path]:
    pattern = "**/*" if recursive else "*"
    return sorted(p for p in folder.glob(pattern) if is_image_file(p))


def _stable_fraction(name: str) -> float:
    digest = hashlib.sha256(name.encode()).digest()
    return int.from_bytes(digest[:8], "big") / 2**64


def select_split(images: list[Path], root: Path, split: str, val_fraction: float) -> list[Path]:
    """The images of ``split`` when the folder has no split subfolders (module docstring)."""
    if split in ("all", "test"):
        return images
    keys = [_stable_fraction(p.relative_to(root).as_posix()) for p in images]
    in_val = [key < val_fraction for key in keys]
    if not any(in_val) and len(images) > 1:
        in_val[int(np.argmin(keys))] = True
    return [p for p, v in zip(images, in_val, strict=True) if v == (split == "val")]


class FolderSource(FileRecords):
    """A folder's images as ``{"image": uint8 (h, w, 3), "K": float32 (3, 3)}`` (+ ``"lam"``).

    Images are brought to ``size`` (centre-crop to its aspect, resize; ``K`` follows exactly).
    ``on_error="skip"`` replaces an unreadable image by the next one, with a warning."""

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        split: str = "all",
        size=(375, 1242),
        calibration: str | os.PathLike | None = None,
        recursive: bool = False,
        val_fraction: float = 0.1,
        on_error: str = "raise",
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"{self.root}: image folder not found")
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        self.split = split
        self.size = check_size(size)
        self.on_error = check_on_error(on_error)
        folder = self.root / split if (self.root / split).is_dir() else self.root
        images = list_images(folder, recursive)
        if folder == self.root:
            images = select_split(images, self.root, split, val_fraction)
        if not images:
            raise ValueError(f"{folder}: no images ({known(IMAGE_SUFFIXES)}) for split {split!r}")
        if calibration is not None:
            calibration_path = Path(calibration)
        else:
            calibration_path = find_calibration(folder, self.root)
        if not calibration_path.is_file():
            raise ValueError(f"{calibration_path}: calibration file not found")
        self.calibration_path = calibration_path
        self.paths = tuple(str(p) for p in images)
        self.calibrations = self._assign(calibration_path, images)
        # Every element has the same keys, so that batches stack: "lam" for all or for none.
        self.distorted = any(c.lam != 0.0 for c in self.calibrations)
        self.skipped: set[str] = set()

    def _assign(self, calibration_path: Path, images: list[Path]) -> tuple[Calibration, ...]:
        if calibration_path.suffix.lower() == ".json":
            per_image, aggregate = read_jaxcal_json(calibration_path)
            base = calibration_path.parent
            assigned = []
            for image in images:
                try:
                    relative = image.relative_to(base).as_posix()
                except ValueError:
                    relative = None
                camera = per_image.get(relative) or per_image.get(image.name) or aggregate
                if camera is None:
                    raise ValueError(
                        f"{calibration_path}: no entry for image {image.name!r} and no 'aggregate'"
                    )
                assigned.append(camera)
            return tuple(assigned)
        camera = read_opencv_yaml(calibration_path, lambda: read_image(images[0]).shape[:2])
        return (camera,) * len(images)

    def __len__(self) -> int:
        return len(self.paths)

    def _read(self, key: int) -> dict:
        image = read_image(self.paths[key])
        calibration = self.calibrations[key]
        image, K = fit_to_size(image, calibration.K_for(image.shape[:2]), self.size)
        element = {"image": image, "K": K}
        if self.distorted:
            element["lam"] = np.float32(calibration.lam)
        return element

    def __repr__(self) -> str:
        return (
            f"FolderSource(root={str(self.root)!r}, split={self.split!r}, size={self.size}, "
            f"calibration={self.calibration_path.name!r}, images={len(self)})"
        )
