"""Calibration files: the jaxcal JSON (write, read, validate), OpenCV and ORB-SLAM YAML, COLMAP.

Conventions (DESIGN.md): ``f, cx, cy`` normalized (``f = f_px / W``, ``cx = cx_px / W``,
``cy = cy_px / H``), ``lam`` on the normalized plane, pixel centres at integers. The division
model is exactly COLMAP's ``SIMPLE_DIVISION``, so that export is exact; OpenCV and ORB-SLAM have
no division model and get a fitted ``(k1, k2, p1 = 0, p2 = 0, k3)`` whose worst pixel error over
the image is returned beside the file (and written into it as a comment).

The jaxcal JSON document::

    {"version": 1, "checkpoint": "...", "method": "network", "mirror_averaged": true,
     "images": [{"path": ..., "width": W, "height": H, "f": ..., "cx": ..., "cy": ...,
                 "lam": ..., "K": [[...], [...], [...]]}, ...],
     "aggregate": {"method": "median", "n": 100, "f": ..., "cx": ..., "cy": ..., "lam": ...,
                   "K": ..., "width": W, "height": H, "spread": {...}, "alternative": {...},
                   "distortion": {...}},
     "skipped": [{"path": ..., "error": ...}]}

``mirror_averaged`` (network estimates only), ``aggregate`` and ``skipped`` are optional, and so
are an image's ``fusion`` (``--method fused``: the network's and the plumb lines' ``lam``, the
number of straight curves and the lines' weight, the network's ``f`` and the trusted vanishing
points' or ``null``) and the aggregate's ``distortion``
(a sequence with ``--method fused`` or ``--sequence-lines``: the plumb-line fit its ``lam``,
``cx`` and ``cy`` come from, and the network's values they replace) or, where that fit could not
read the frames, ``lines_failed`` (why); ``f``, ``lam`` and ``K`` may be ``null`` where the
method cannot estimate them (plumb lines give no focal length).
:data:`CALIBRATION_SCHEMA` is the JSON Schema of the document; :func:`validate_document` checks
it (a small built-in validator of the keywords the schema uses,
so no extra dependency) plus the consistency of ``K`` with ``f, cx, cy``.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jaxcal.validation import write_text_atomic

if TYPE_CHECKING:  # jax loads only when a camera is built: `--help` stays fast
    from jaxcal.geometry.camera import Camera

SCHEMA_VERSION = 1
EXPORT_FORMATS = ("opencv", "orbslam2", "orbslam3", "colmap")
_FORMAT_BY_SUFFIX = {".yaml": "opencv", ".yml": "opencv", ".txt": "colmap"}

# ---- the JSON schema ---------------------------------------------------------------------------

_NUMBER = {"type": "number"}
_NUMBER_OR_NULL = {"type": ["number", "null"]}
_SIZE = {"type": "integer", "minimum": 1}
_MATRIX3 = {
    "type": "array",
    "minItems": 3,
    "maxItems": 3,
    "items": {"type": "array", "minItems": 3, "maxItems": 3, "items": _NUMBER},
}
_INTRINSICS = {
    "f": {"type": ["number", "null"], "exclusiveMinimum": 0},
    "cx": _NUMBER,
    "cy": _NUMBER,
    "lam": _NUMBER_OR_NULL,
    "K": {"anyOf": [_MATRIX3, {"type": "null"}]},
}
# Per-parameter standard deviations of an estimate where known (a network with spread heads,
# jaxcal.calibration.inference.Predictor.estimate), in the normalized convention; null where
# unknown.
_STD = {
    "type": "object",
    "properties": {
        name: {"type": ["number", "null"], "minimum": 0} for name in ("f", "cx", "cy", "lam")
    },
}
_IMAGE = {
    "type": "object",
    "required": ["path", "width", "height", "f", "cx", "cy", "lam", "K"],
    "properties": {
        "path": {"type": "string"},
        "width": _SIZE,
        "height": _SIZE,
        **_INTRINSICS,
        # --method fused: the readings f and lam were fused from, and the lines' weight.
        "fusion": {
            "type": "object",
            "required": ["network_lam", "lines_lam", "n_curves", "weight"],
            "properties": {
                "network_f": _NUMBER,
                "vanishing_f": _NUMBER_OR_NULL,
                "network_lam": _NUMBER,
                "lines_lam": _NUMBER_OR_NULL,
                "n_curves": {"type": "integer", "minimum": 0},
                "weight": {"type": "number", "minimum": 0, "maximum": 1},
            },
        },
        "std": _STD,
        # Half-widths of the central 90 % intervals (a network with spread heads).
        "interval90": _STD,
        # Where the evidence disagrees or is thin (jaxcal.calibration.fusion.evidence_warnings).
        "warnings": {"type": "array", "items": {"type": "string"}},
    },
}
_ESTIMATE = {
    "type": "object",
    "required": ["method", "f", "cx", "cy", "lam", "K"],
    "properties": {"method": {"type": "string"}, **_INTRINSICS},
}
_AGGREGATE = {
    "type": "object",
    "required": ["method", "n", "f", "cx", "cy", "lam", "K"],
    "properties": {
        "method": {"type": "string"},
        "n": _SIZE,
        "width": _SIZE,
        "height": _SIZE,
        **_INTRINSICS,
        "spread": {"type": "object"},
        "std": _STD,
        # Half-widths of the central 90 % intervals (a network with spread heads).
        "interval90": _STD,
        # The per-frame median weighs frames by their own spreads (a network with spread heads).
        "weighted_by": {"type": "string"},
        "alternative": _ESTIMATE,
        # The default pooled plumb-line fit could not read the frames: why (the aggregate is
        # then the per-frame one).
        "lines_failed": {"type": "string"},
        # --sequence-lines: lam and the principal point come from a plumb-line fit, recorded
        # here with the network's own values they replace.
        "distortion": {
            "type": "object",
            "required": ["method", "k_diag", "n_frames", "n_curves", "residual_px", "network"],
            "properties": {
                "method": {"type": "string"},
                "k_diag": _NUMBER,
                "n_frames": _SIZE,
                "n_curves": {"type": "integer", "minimum": 0},
                "residual_px": _NUMBER,
                "network": {
                    "type": "object",
                    "required": ["cx", "cy", "lam"],
                    "properties": {"cx": _NUMBER, "cy": _NUMBER, "lam": _NUMBER_OR_NULL},
                },
            },
        },
    },
}
CALIBRATION_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "jaxcal calibration",
    "type": "object",
    "required": ["version", "checkpoint", "images"],
    "properties": {
        "version": {"const": SCHEMA_VERSION},
        "checkpoint": {"type": ["string", "null"]},
        "method": {"type": "string"},
        "mirror_averaged": {"type": "boolean"},
        "images": {"type": "array", "items": _IMAGE},
        "aggregate": _AGGREGATE,
        "skipped": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["path", "error"],
                "properties": {"path": {"type": "string"}, "error": {"type": "string"}},
            },
        },
    },
}


def _is_type(value, name: str) -> bool:
    if name == "null":
        return value is None
    if name == "boolean":
        return isinstance(value, bool)
    if name == "integer":
        return isinstance(value, int) and not isinstance(value, bool)
    if name == "number":
        # Stricter than JSON Schema: NaN and infinities are not calibrations.
        return (
            isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        )
    if name == "string":
        return isinstance(value, str)
    if name == "array":
        return isinstance(value, list)
    if name == "object":
        return isinstance(value, dict)
    raise ValueError(f"unknown schema type {name!r}")


def schema_errors(instance, schema: dict, where: str = "$") -> list[str]:
    """Violations of ``schema`` by ``instance``, each ``"<json path>: <what>"``.

    Supports the keywords :data:`CALIBRATION_SCHEMA` uses: ``type`` (a name or a list),
    ``const``, ``anyOf``, ``required``, ``properties``, ``items``, ``minItems``, ``maxItems``,
    ``minimum``, ``exclusiveMinimum``. Numbers must be finite."""
    if "anyOf" in schema:
        if all(schema_errors(instance, option, where) for option in schema["anyOf"]):
            return [f"{where}: matches none of the allowed forms"]
        return []
    if "const" in schema and instance != schema["const"]:
        return [f"{where}: must be {schema['const']!r}, got {instance!r}"]
    if "type" in schema:
        names = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
        if not any(_is_type(instance, name) for name in names):
            return [f"{where}: must be {' or '.join(names)}, got {instance!r}"]
    errors = []
    if isinstance(instance, dict):
        required = schema.get("required", ())
        errors += [f"{where}: missing key {key!r}" for key in required if key not in instance]
        for key, sub_schema in schema.get("properties", {}).items():
            if key in instance:
                errors += schema_errors(instance[key], sub_schema, f"{where}.{key}")
    if isinstance(instance, list):
        if len(instance) < schema.get("minItems", 0):
            errors.append(f"{where}: needs at least {schema['minItems']} items")
        if len(instance) > schema.get("maxItems", math.inf):
            errors.append(f"{where}: allows at most {schema['maxItems']} items")
        if "items" in schema:
            for i, item in enumerate(instance):
                errors += schema_errors(item, schema["items"], f"{where}[{i}]")
    if _is_type(instance, "number"):
        if "minimum" in schema and instance < schema["minimum"]:
            errors.append(f"{where}: must be >= {schema['minimum']}, got {instance}")
        if "exclusiveMinimum" in schema and instance <= schema["exclusiveMinimum"]:
            errors.append(f"{where}: must be > {schema['exclusiveMinimum']}, got {instance}")
    return errors


def _check_intrinsics_match_K(entry: dict, where: str) -> list[str]:
    """``K`` must be the pixel matrix of ``f, cx, cy`` at ``width x height`` (where known)."""
    if entry.get("K") is None or entry.get("f") is None or "width" not in entry:
        return []
    expected = pixel_K((entry["height"], entry["width"]), entry["f"], entry["cx"], entry["cy"])
    if not np.allclose(entry["K"], expected, rtol=1e-6, atol=1e-6):
        return [f"{where}.K: does not match f, cx, cy at {entry['width']}x{entry['height']}"]
    return []


def validate_document(document, *, source: str = "calibration") -> dict:
    """Raise ``ValueError`` (naming ``source`` and the first offending key) unless ``document``
    follows :data:`CALIBRATION_SCHEMA` with each ``K`` consistent with its ``f, cx, cy``."""
    errors = schema_errors(document, CALIBRATION_SCHEMA)
    if not errors:
        for i, image in enumerate(document["images"]):
            errors += _check_intrinsics_match_K(image, f"$.images[{i}]")
        if "aggregate" in document:
            errors += _check_intrinsics_match_K(document["aggregate"], "$.aggregate")
    if errors:
        more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
        raise ValueError(f"{source}: {errors[0]}{more}")
    return document


# ---- records ---------------------------------------------------------------------------------


def pixel_K(hw: tuple[int, int], f, cx, cy) -> list[list[float]] | None:
    """The pixel intrinsic matrix as nested lists (``None`` when ``f`` is unknown)."""
    if f is None:
        return None
    from jaxcal.geometry.camera import Camera

    f_px, cx_px, cy_px = Camera(float(f), float(cx), float(cy), 0.0).pixel_params(hw)
    return [[f_px, 0.0, cx_px], [0.0, f_px, cy_px], [0.0, 0.0, 1.0]]


def _float_or_none(value) -> float | None:
    return None if value is None else float(value)


def calibration_record(hw: tuple[int, int], *, f, cx, cy, lam, **extra) -> dict:
    """One estimate in the normalized convention, with its size and pixel ``K``.

    ``f`` or ``lam`` may be ``None`` (unknown); ``extra`` keys are appended as they are."""
    height, width = (int(v) for v in hw)
    record = {
        "width": width,
        "height": height,
        "f": _float_or_none(f),
        "cx": float(cx),
        "cy": float(cy),
        "lam": _float_or_none(lam),
        "K": pixel_K(hw, f, cx, cy),
    }
    record.update(extra)
    return record


def camera_record(hw: tuple[int, int], camera: Camera, **extra) -> dict:
    """:func:`calibration_record` of an unbatched :class:`Camera`."""
    f, cx, cy, lam = (float(np.asarray(v)) for v in (camera.f, camera.cx, camera.cy, camera.lam))
    return calibration_record(hw, f=f, cx=cx, cy=cy, lam=lam, **extra)


def camera_from_record(record: dict, *, source: str = "calibration") -> tuple[Camera, tuple]:
    """``(Camera, hw)`` of an image or aggregate record; ``ValueError`` if ``f`` or ``lam`` is
    unknown there."""
    for key in ("f", "lam"):
        if record.get(key) is None:
            raise ValueError(f"{source}: {key} is unknown (null), so there is no full camera")
    from jaxcal.geometry.camera import Camera

    camera = Camera(*(float(record[key]) for key in ("f", "cx", "cy", "lam")))
    return camera, (int(record["height"]), int(record["width"]))


def calibration_document(
    images: list[dict],
    *,
    checkpoint: str | None,
    method: str = "network",
    mirror_averaged: bool | None = None,
    aggregate: dict | None = None,
    skipped: list[dict] | None = None,
) -> dict:
    """The JSON document of a run (validated). ``mirror_averaged`` (for ``method="network"``):
    whether each estimate is the mean of the network on the image and on its mirror."""
    document = {"version": SCHEMA_VERSION, "checkpoint": checkpoint, "method": method}
    if mirror_averaged is not None:
        document["mirror_averaged"] = bool(mirror_averaged)
    document["images"] = list(images)
    if aggregate is not None:
        document["aggregate"] = aggregate
    if skipped:
        document["skipped"] = list(skipped)
    return validate_document(document)


def dumps_document(document: dict) -> str:
    """The document as JSON text (validated first; NaN can never be written)."""
    validate_document(document)
    return json.dumps(document, indent=2, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, document: dict) -> None:
    """Write a calibration document to ``path`` (validated first; atomically)."""
    write_text_atomic(path, dumps_document(document))


def read_json(path: str | os.PathLike) -> dict:
    """Read and validate a calibration document; a clear ``ValueError`` naming ``path``."""
    try:
        document = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"{path}: cannot read ({error})") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not JSON ({error})") from None
    return validate_document(document, source=str(path))


# ---- OpenCV, ORB-SLAM, COLMAP ------------------------------------------------------------------


def _yaml_number(value) -> str:
    return repr(float(value))


def _opencv_matrix(name: str, matrix: np.ndarray) -> str:
    matrix = np.atleast_2d(np.asarray(matrix, np.float64))
    data = ", ".join(_yaml_number(v) for v in matrix.ravel())
    rows, cols = matrix.shape
    return (
        f"{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n"
        f"   data: [ {data} ]\n"
    )


def _fit_comment(camera: Camera, max_error_px: float) -> str:
    return (
        f"# jaxcal: division model lam = {float(camera.lam):.6g} fitted as OpenCV "
        f"(k1, k2, p1 = 0, p2 = 0, k3); worst error {max_error_px:.3g} px over the image\n"
    )


def write_opencv_yaml(path, camera: Camera, hw: tuple[int, int], *, grid: int = 60) -> float:
    """OpenCV FileStorage YAML (``camera_matrix``, ``distortion_coefficients``, size) of the
    fitted polynomial approximation; returns its worst pixel error over the image."""
    K, dist, max_error_px = camera.to_opencv(hw, grid=grid)
    text = (
        "%YAML:1.0\n---\n"
        + _fit_comment(camera, max_error_px)
        + f"image_width: {int(hw[1])}\nimage_height: {int(hw[0])}\n"
        + _opencv_matrix("camera_matrix", K)
        + _opencv_matrix("distortion_coefficients", dist[None, :])
        + f"division_lambda: {_yaml_number(camera.lam)}\n"
        + f"fit_max_error_px: {_yaml_number(max_error_px)}\n"
    )
    write_text_atomic(path, text)
    return max_error_px


# The ORB extractor and viewer settings of ORB-SLAM's monocular KITTI examples: without them the
# file does not run.
_ORB_SETTINGS = """
# ORB extractor
ORBextractor.nFeatures: 2000
ORBextractor.scaleFactor: 1.2
ORBextractor.nLevels: 8
ORBextractor.iniThFAST: 20
ORBextractor.minThFAST: 7

# Viewer
Viewer.KeyFrameSize: 0.1
Viewer.KeyFrameLineWidth: 1
Viewer.GraphLineWidth: 1
Viewer.PointSize: 2
Viewer.CameraSize: 0.15
Viewer.CameraLineWidth: 2
Viewer.ViewpointX: 0
Viewer.ViewpointY: -10
Viewer.ViewpointZ: -0.1
Viewer.ViewpointF: 2000
"""


def write_orbslam_yaml(
    path,
    camera: Camera,
    hw: tuple[int, int],
    *,
    version: int = 2,
    fps: float = 30.0,
    rgb: bool = True,
    grid: int = 60,
) -> float:
    """ORB-SLAM2 (``version=2``: ``Camera.fx ...``) or ORB-SLAM3 (``version=3``: ``File.version
    "1.0"``, ``Camera1.fx ...``) monocular settings with the fitted polynomial approximation;
    returns its worst pixel error over the image."""
    if version not in (2, 3):
        raise ValueError(f"ORB-SLAM version must be 2 or 3, got {version}")
    K, dist, max_error_px = camera.to_opencv(hw, grid=grid)
    prefix = "Camera." if version == 2 else "Camera1."
    values = dict(zip(("fx", "fy", "cx", "cy"), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]), strict=True))
    values.update(zip(("k1", "k2", "p1", "p2", "k3"), dist, strict=True))
    lines = ["%YAML:1.0", ""]
    if version == 3:
        lines += ['File.version: "1.0"', 'Camera.type: "PinHole"']
    lines.append(_fit_comment(camera, max_error_px).rstrip("\n"))
    lines += [f"{prefix}{name}: {_yaml_number(value)}" for name, value in values.items()]
    # ORB-SLAM3 reads the size, frame rate and colour order as integers.
    fps_text = str(round(fps)) if version == 3 else _yaml_number(fps)
    lines += [
        f"Camera.width: {int(hw[1])}",
        f"Camera.height: {int(hw[0])}",
        f"Camera.fps: {fps_text}",
        f"Camera.RGB: {int(rgb)}",
    ]
    write_text_atomic(path, "\n".join(lines) + "\n" + _ORB_SETTINGS)
    return max_error_px


def colmap_cameras_text(cameras: list[tuple[Camera, tuple[int, int]]]) -> str:
    """COLMAP ``cameras.txt``: one ``SIMPLE_DIVISION`` line per ``(camera, hw)``, ids from 1."""
    header = (
        "# Camera list with one line of data per camera:\n"
        "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
        f"# Number of cameras: {len(cameras)}\n"
    )
    lines = [camera.colmap_camera_line(hw, i + 1) for i, (camera, hw) in enumerate(cameras)]
    return header + "\n".join(lines) + "\n"


def export_format(path, fmt: str | None = None) -> str:
    """The export format: ``fmt`` if given, else from the suffix (``.yaml``/``.yml``: OpenCV,
    ``.txt``: COLMAP)."""
    if fmt is None:
        fmt = _FORMAT_BY_SUFFIX.get(Path(path).suffix.lower())
        if fmt is None:
            raise ValueError(f"{path}: cannot tell the export format; pass one of {EXPORT_FORMATS}")
    if fmt not in EXPORT_FORMATS:
        raise ValueError(f"unknown export format {fmt!r}; expected one of {EXPORT_FORMATS}")
    return fmt


def export_calibration(
    path,
    cameras: list[tuple[Camera, tuple[int, int]]],
    *,
    fmt: str | None = None,
    fps: float = 30.0,
) -> float:
    """Write ``cameras`` (``(Camera, hw)`` pairs) to ``path`` in ``fmt``; returns the worst pixel
    error of the format's model against the division model (0 for COLMAP, which is exact).

    OpenCV and ORB-SLAM files hold one camera; COLMAP holds any number."""
    fmt = export_format(path, fmt)
    if not cameras:
        raise ValueError(f"{path}: no camera to export")
    if fmt == "colmap":
        write_text_atomic(path, colmap_cameras_text(cameras))
        return 0.0
    if len(cameras) != 1:
        raise ValueError(
            f"{path}: the {fmt} format holds one camera, got {len(cameras)} "
            "(aggregate them with --sequence, or export to COLMAP)"
        )
    camera, hw = cameras[0]
    if fmt == "opencv":
        return write_opencv_yaml(path, camera, hw)
    return write_orbslam_yaml(path, camera, hw, version=int(fmt[-1]), fps=fps)
