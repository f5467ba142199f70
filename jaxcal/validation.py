"""Checks of what a user hands jaxcal, made before any work, and writes that never leave half a
file.

Pixel arrays (the one place their convention is stated for the library; DESIGN.md agrees):
``(H, W, 3)`` or ``(B, H, W, 3)``, channels in **RGB** order, either ``uint8`` (0-255) or
floating point in ``[0, 1]``. ``uint16`` (16-bit PNG/TIFF) is scaled to ``[0, 1]`` by
``1 / 65535``; a grey image, ``(H, W)`` or ``(..., 1)``, is repeated to three channels. OpenCV's
``cv2.imread`` returns BGR: convert with ``cv2.cvtColor(image, cv2.COLOR_BGR2RGB)`` or read
with :func:`jaxcal.data.images.read_image`. Image files are read the same way: 16-bit files
reduced to 8 bits, grey files expanded to RGB.

Writes go to a temporary file beside the target and are renamed over it once complete, so a
killed process or a full disk leaves the old file or none, never part of a new one.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

# Float pixels this far outside [0, 1] are a wrong range (0-255 floats), not rounding.
RANGE_TOLERANCE = 1e-3


# ---- sizes ---------------------------------------------------------------------------------


def check_size(size, name: str = "size") -> tuple[int, int]:
    """``size`` as ``(height, width)`` positive ints, or a ``ValueError``."""
    try:
        height, width = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (height, width), got {size!r}") from None
    if height < 1 or width < 1:
        raise ValueError(f"{name} must be positive, got {size!r}")
    return height, width


# ---- pixel arrays ----------------------------------------------------------------------------


def as_rgb_batch(images, name: str = "images"):
    """``images`` as a ``(B, H, W, 3)`` array of ``uint8`` or ``float32`` in ``[0, 1]`` (module
    docstring for what is accepted); ``ValueError`` naming ``name`` otherwise. Concrete arrays
    have their value range checked; traced ones (under ``jit``) only their shape and dtype."""
    if not hasattr(images, "dtype"):
        images = np.asarray(images)
    if images.ndim == 2:
        images = images[..., None]
    if images.ndim == 3:
        images = images[None]
    if images.ndim != 4 or images.shape[-1] not in (1, 3) or images.shape[0] < 1:
        raise ValueError(
            f"{name}: expected RGB (B, H, W, 3) or (H, W, 3) (grey: (H, W) or (..., 1)), "
            f"got shape {tuple(images.shape)}"
        )
    dtype = np.dtype(images.dtype)
    if dtype == np.uint16:
        images = images.astype(np.float32) / 65535.0
    elif dtype != np.uint8 and not np.issubdtype(dtype, np.floating):
        raise ValueError(
            f"{name}: dtype must be uint8, uint16 or float in [0, 1], got {images.dtype}"
        )
    if np.issubdtype(np.dtype(images.dtype), np.floating):
        images = images.astype(np.float32)
        check_unit_range(images, name)
    if images.shape[-1] == 1:
        images = images.repeat(3, axis=-1)
    return images


def unit_to_uint8(images) -> np.ndarray:
    """Float pixels in ``[0, 1]`` as ``uint8`` (rounded to nearest, clipped to 0-255)."""
    return np.clip(np.rint(np.asarray(images) * 255.0), 0, 255).astype(np.uint8)


def check_unit_range(images, name: str = "images") -> None:
    """``ValueError`` unless the concrete float ``images`` are finite and in ``[0, 1]``."""
    import jax

    if isinstance(images, jax.core.Tracer):
        return
    values = np.asarray(images)
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name}: images contain NaN or infinity")
    low, high = float(values.min()), float(values.max())
    if low < -RANGE_TOLERANCE or high > 1.0 + RANGE_TOLERANCE:
        hint = "; divide 0-255 values by 255, or pass uint8" if high > 1.5 else ""
        raise ValueError(
            f"{name}: float pixel values must be in [0, 1], got {low:.4g} to {high:.4g}{hint}"
        )


# ---- image files ---------------------------------------------------------------------------


def truncation_error(data: bytes | np.ndarray) -> str | None:
    """Why an encoded JPEG or PNG is incomplete, or ``None`` (other formats: ``None``).

    Decoders fill a truncated JPEG's missing rows with grey and report success; the file's own
    structure says it is cut: a JPEG's last scan must be followed by its end marker, a PNG must
    end with its ``IEND`` chunk."""
    data = bytes(data)
    if data[:3] == b"\xff\xd8\xff":
        last_scan = data.rfind(b"\xff\xda")
        if last_scan < 0 or data.find(b"\xff\xd9", last_scan) < 0:
            return "truncated JPEG (no end-of-image marker after its last scan)"
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        if data.rfind(b"IEND") < 0:
            return "truncated PNG (no IEND chunk)"
    return None


# ---- outputs ------------------------------------------------------------------------------


def check_output_file(path, what: str) -> str | None:
    """Make sure ``path`` can be written before the work: not a folder, its folder a writable
    folder (created if missing). Returns a line saying which folder was created, or ``None``;
    ``ValueError`` naming ``what`` and the path otherwise."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{what} {path}: is a folder, expected a file name")
    created = _ensure_folder(path.parent, what, path)
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{what} {path}: file is not writable")
    return created


def check_output_dir(path, what: str) -> str | None:
    """As :func:`check_output_file` for a folder ``path`` (created if missing)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{what} {path}: exists and is not a folder")
    return _ensure_folder(path, what, path)


def _ensure_folder(folder: Path, what: str, target: Path) -> str | None:
    existing = folder
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ValueError(f"{what} {target}: {existing} is not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {target}: folder {existing} is not writable")
    if existing == folder:
        return None
    folder.mkdir(parents=True, exist_ok=True)
    return f"created folder {folder} for {what}"


def write_bytes_atomic(path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder, flushed to disk,
    and a rename: ``path`` holds its old content or all of ``data``. An ``OSError`` (a full
    disk) removes the temporary file and is raised as a ``ValueError`` naming ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temporary, path)
    except OSError as error:
        Path(temporary).unlink(missing_ok=True)
        reason = error.strerror or str(error)
        raise ValueError(f"{path}: cannot write ({reason}); nothing was written") from None
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_text_atomic(path, text: str) -> None:
    """:func:`write_bytes_atomic` of ``text`` in UTF-8."""
    write_bytes_atomic(path, text.encode("utf-8"))
