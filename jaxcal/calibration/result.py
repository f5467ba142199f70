"""``Calibration``: one camera estimate, as every part of the calibration path hands it on.

A calibration holds the camera in jaxcal's normalized convention (``f = f_px / W``, ``cx =
cx_px / W``, ``cy = cy_px / H``, ``lam`` on the normalized plane; DESIGN.md) for an image size
``hw = (H, W)``; ``f`` and ``lam`` are ``None`` where the method cannot tell them (the plumb
lines without a focal length). Beside it: the ``method`` that gave it, each parameter's standard
deviation where known (``std``), ``warnings`` (one line each), ``provenance`` (the model file and
the jaxcal version) and the method's own ``evidence`` (the fusion's readings and weight, the
plumb lines' counts, a sequence's spreads), kept as the method reports them.

Its JSON form is the record of one image or aggregate in the calibration document
(:mod:`jaxcal.calibration.export`'s schema): :meth:`Calibration.to_record` and
:meth:`Calibration.from_record` are inverse to each other.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping

import numpy as np

from jaxcal.geometry.camera import PARAMETER_NAMES, Camera

# Record keys that are the calibration's own fields, not the method's evidence.
_OWN_KEYS = frozenset(
    {"path", "width", "height", "f", "cx", "cy", "lam", "K", "std", "warnings", "method",
     "provenance"}
)  # fmt: skip


def _float_or_none(value) -> float | None:
    return None if value is None else float(np.asarray(value))


@dataclasses.dataclass(frozen=True)
class Calibration:
    """One camera estimate (see the module docstring); immutable, plain Python values."""

    f: float | None
    cx: float
    cy: float
    lam: float | None
    hw: tuple[int, int]
    method: str
    std: Mapping[str, float | None] | None = None
    warnings: tuple[str, ...] = ()
    source: str | None = None  # the image's path or name, "VIDEO#frame=N" for a video frame
    provenance: Mapping = dataclasses.field(default_factory=dict)
    evidence: Mapping = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        height, width = (int(v) for v in self.hw)
        if height < 1 or width < 1:
            raise ValueError(f"a calibration's image size must be positive, got {self.hw}")
        for name in PARAMETER_NAMES:
            value = getattr(self, name)
            if value is None and name in ("f", "lam"):
                continue
            if value is None or not np.isfinite(float(value)):
                raise ValueError(f"a calibration's {name} must be a finite number, got {value!r}")
        object.__setattr__(self, "hw", (height, width))
        object.__setattr__(self, "warnings", tuple(self.warnings))

    @classmethod
    def of_camera(cls, camera: Camera, hw, method: str, **fields) -> Calibration:
        """The calibration of an unbatched :class:`Camera`."""
        values = (float(np.asarray(getattr(camera, n))) for n in PARAMETER_NAMES)
        return cls(*values, hw=hw, method=method, **fields)

    @property
    def complete(self) -> bool:
        """Whether ``f`` and ``lam`` are both known (a full camera)."""
        return self.f is not None and self.lam is not None

    @property
    def camera(self) -> Camera:
        """The :class:`Camera`; ``ValueError`` where ``f`` or ``lam`` is unknown."""
        for name in ("f", "lam"):
            if getattr(self, name) is None:
                raise ValueError(
                    f"{self.source or 'calibration'}: {name} is unknown (null), so there is no "
                    "full camera"
                )
        return Camera(self.f, self.cx, self.cy, self.lam)

    @property
    def K(self) -> np.ndarray | None:
        """The ``(3, 3)`` pixel intrinsics (``None`` where ``f`` is unknown)."""
        if self.f is None:
            return None
        return np.asarray(Camera(self.f, self.cx, self.cy, 0.0).K(self.hw), np.float64)

    def to_record(self) -> dict:
        """The JSON record of the calibration document (one image, or the aggregate)."""
        from jaxcal.calibration.export import calibration_record

        record = {} if self.source is None else {"path": self.source}
        record |= calibration_record(
            self.hw, f=self.f, cx=self.cx, cy=self.cy, lam=self.lam, **dict(self.evidence)
        )
        if self.std is not None:
            record["std"] = {n: _float_or_none(self.std.get(n)) for n in PARAMETER_NAMES}
        if self.warnings:
            record["warnings"] = list(self.warnings)
        return record

    @classmethod
    def from_record(cls, record: Mapping, *, method: str, provenance=None) -> Calibration:
        """The calibration of a document's record; ``method`` and ``provenance`` are the
        document's (a record does not repeat them)."""
        std = record.get("std")
        return cls(
            f=_float_or_none(record.get("f")),
            cx=float(record["cx"]),
            cy=float(record["cy"]),
            lam=_float_or_none(record.get("lam")),
            hw=(int(record["height"]), int(record["width"])),
            method=method,
            std=None if std is None else {n: _float_or_none(std.get(n)) for n in PARAMETER_NAMES},
            warnings=tuple(record.get("warnings", ())),
            source=record.get("path"),
            provenance=dict(provenance or {}),
            evidence={k: v for k, v in record.items() if k not in _OWN_KEYS},
        )

    def to_json(self) -> str:
        """The record with the method and provenance, as JSON text."""
        document = {"method": self.method, "provenance": dict(self.provenance)}
        return json.dumps(document | self.to_record(), allow_nan=False)

    @classmethod
    def from_json(cls, text: str) -> Calibration:
        record = json.loads(text)
        return cls.from_record(record, method=record["method"], provenance=record["provenance"])

    def export(self, path, fmt: str | None = None, *, fps: float = 30.0) -> float:
        """Write the camera to ``path`` as OpenCV YAML, ORB-SLAM2/3 YAML or COLMAP
        (:func:`jaxcal.calibration.export.export_calibration`); the format's worst pixel error
        against the division model."""
        from jaxcal.calibration.export import export_calibration

        return export_calibration(path, [(self.camera, self.hw)], fmt=fmt, fps=fps)
