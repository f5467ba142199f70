"""Image files, and the intrinsics that follow an image through crop and resize.

Pixel convention (DESIGN.md, :mod:`jaxcal.geometry.camera`): pixel centres at integers, ``(0, 0)``
the centre of the top-left pixel. Cropping at ``(x0, y0)`` moves the principal point by the offset;
resizing by ``s`` maps ``x' = (x + 0.5) s - 0.5`` (what ``cv2.resize`` does), so
``f' = f s`` and ``c' = (c + 0.5) s - 0.5``. ``K`` keeps ``fx`` and ``fy`` apart: a resize that
changes the aspect by a fraction of a pixel stays exact in ``K`` (``jaxcal.geometry.camera.Camera``
averages them into one ``f`` when it reads ``K``).

Every source brings its images to one size ``hw`` the same way: centre-crop to ``hw``'s aspect
(:func:`jaxcal.geometry.camera.aspect_crop_box`), then resize.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from jaxcal import validation
from jaxcal.geometry.camera import Camera, aspect_crop_box

ON_ERROR_CHOICES = ("raise", "skip")


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Decode an image file to ``uint8 (H, W, 3)`` RGB; ``ValueError`` naming the file if it fails.

    Grey images are expanded to three channels, 16-bit ones reduced to 8 bits (OpenCV's
    ``IMREAD_COLOR``). A JPEG or PNG cut short is an error, though OpenCV would decode it with
    grey rows (:func:`jaxcal.validation.truncation_error`)."""
    path = Path(path)
    try:
        data = np.fromfile(path, np.uint8)
    except FileNotFoundError:
        raise ValueError(f"{path}: image file not found") from None
    except OSError as error:
        raise ValueError(f"{path}: cannot read image file ({error.strerror})") from None
    truncated = validation.truncation_error(data)
    if truncated:
        raise ValueError(f"{path}: {truncated}")
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise ValueError(f"{path}: not a decodable image (empty, truncated or corrupt)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write ``uint8 (H, W, 3)`` RGB as PNG, atomically (a reader never sees half a file)."""
    path = Path(path)
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(np.asarray(image, np.uint8), cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"{path}: PNG encoding failed for an image of shape {image.shape}")
    write_bytes_atomic(path, encoded.tobytes())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename
    (:func:`jaxcal.validation.write_bytes_atomic`)."""
    validation.write_bytes_atomic(path, data)


# ---- intrinsics through crop and resize ----------------------------------------------------


def crop_K(K: np.ndarray, offset_xy: tuple[float, float]) -> np.ndarray:
    """``K (3, 3)`` of the window whose top-left pixel is ``offset_xy`` in the image."""
    K = np.array(K, np.float64)
    K[0, 2] -= offset_xy[0]
    K[1, 2] -= offset_xy[1]
    return K


def resize_K(K: np.ndarray, hw: tuple[int, int], out_hw: tuple[int, int]) -> np.ndarray:
    """``K (3, 3)`` of the image resized from ``hw`` to ``out_hw`` (pixel-centre convention)."""
    K = np.array(K, np.float64)
    scale_x, scale_y = out_hw[1] / hw[1], out_hw[0] / hw[0]
    K[0, 0] *= scale_x
    K[0, 1] *= scale_x
    K[1, 1] *= scale_y
    K[0, 2] = (K[0, 2] + 0.5) * scale_x - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * scale_y - 0.5
    return K


def pinhole_K(f_px: float, cx_px: float, cy_px: float) -> np.ndarray:
    """``K (3, 3)`` float64 with square pixels."""
    return np.array([[f_px, 0.0, cx_px], [0.0, f_px, cy_px], [0.0, 0.0, 1.0]])


def normalized_K(f: float, cx: float, cy: float, hw: tuple[int, int]) -> np.ndarray:
    """``K (3, 3)`` of normalized intrinsics: ``f_px = f W``, ``cx_px = cx W``, ``cy_px = cy H``."""
    height, width = hw
    return pinhole_K(f * width, cx * width, cy * height)


def division_from_opencv(K, dist, hw: tuple[int, int]) -> tuple[np.ndarray, float]:
    """An OpenCV calibration ``(K, dist)`` of images of ``hw`` as the division model:
    ``(pinhole K (3, 3), lam)``, fitted by :meth:`jaxcal.geometry.camera.Camera.from_opencv`."""
    camera = Camera.from_opencv(K, dist, hw)
    return pinhole_K(*(float(v) for v in camera.pixel_params(hw))), float(camera.lam)


def fit_K(K: np.ndarray, hw: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """``K`` after :func:`fit_to_size` brings an image of ``hw`` to ``size``."""
    offset, crop_hw = aspect_crop_box(hw, size)
    return resize_K(crop_K(K, offset), crop_hw, size)


def fit_to_size(image: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """Centre-crop ``image (H, W, 3)`` to ``size``'s aspect and resize it to ``size``.

    Returns ``(image uint8 (h, w, 3), K float32 (3, 3))`` with ``K`` following exactly.
    Shrinking uses area averaging (no aliasing), enlarging bilinear interpolation."""
    hw = image.shape[:2]
    size = (int(size[0]), int(size[1]))
    if tuple(hw) == size:
        return image, np.asarray(K, np.float32)
    (x0, y0), (crop_h, crop_w) = aspect_crop_box(hw, size)
    window = image[y0 : y0 + crop_h, x0 : x0 + crop_w]
    if (crop_h, crop_w) != size:
        shrinking = crop_h * crop_w > size[0] * size[1]
        method = cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR
        window = cv2.resize(window, (size[1], size[0]), interpolation=method)
    return np.ascontiguousarray(window), fit_K(K, hw, size).astype(np.float32)


# ---- bad records: raise, or skip and count --------------------------------------------------


def check_on_error(on_error: str) -> str:
    if on_error not in ON_ERROR_CHOICES:
        raise ValueError(f"on_error must be one of {ON_ERROR_CHOICES}, got {on_error!r}")
    return on_error


def read_record(read: Callable[[int], dict], key: int, count: int, *, on_error: str, skipped):
    """``read(key)``; a record that fails with ``ValueError`` raises (``on_error="raise"``) or,
    with ``"skip"``, is replaced by the next readable record, with a warning and its file added
    to ``skipped`` (a set; counts are per process, so each loader worker keeps its own)."""
    for attempt in range(count):
        candidate = (key + attempt) % count
        try:
            return read(candidate)
        except ValueError as error:
            if on_error == "raise":
                raise
            skipped.add(str(error))
            warnings.warn(
                f"skipping record {candidate}: {error} ({len(skipped)} unreadable so far)",
                stacklevel=3,
            )
    raise ValueError(f"none of the {count} records could be read")


class FileRecords:
    """``__getitem__`` for sources whose records are files: ``self._read(key)`` under the
    source's ``on_error`` policy (:func:`read_record`), unreadable files collected in
    ``self.skipped``."""

    on_error: str
    skipped: set

    def __getitem__(self, key: int) -> dict:
        return read_record(
            self._read, int(key), len(self), on_error=self.on_error, skipped=self.skipped
        )


# ---- calibration file helpers ---------------------------------------------------------------


def line_of(text: str, key: str, start: int = 0) -> int | None:
    """The 1-based line on which ``key`` is first written as a key (``key:`` or ``"key":``) at
    or after character ``start``."""
    pattern = re.compile(rf'(^|[{{,\s])"?{re.escape(key)}"?\s*:', re.MULTILINE)
    match = pattern.search(text, start)
    return None if match is None else text.count("\n", 0, match.end()) + 1


def key_error(path, text: str, key: str, problem: str, start: int = 0) -> ValueError:
    """A ``ValueError`` ``"FILE:LINE: key 'KEY': PROBLEM"`` (no line when the key is absent);
    the key is looked for from character ``start`` on (the entry it belongs to)."""
    line = line_of(text, key, start)
    where = f"{path}:{line}" if line is not None else f"{path}"
    return ValueError(f"{where}: key {key!r}: {problem}")
