"""A video's camera: the single-frame estimate refined by pycolmap's bundle adjustment where
the video's motion lets it (:func:`calibrate_video`). Names resolve lazily: the command line
imports :mod:`jaxcal.calibration.video.cli` without loading JAX or pycolmap."""

from __future__ import annotations

import importlib

_EXPORTS = {
    "VideoCalibration": "jaxcal.calibration.video.calibration",
    "calibrate_video": "jaxcal.calibration.video.calibration",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'jaxcal.calibration.video' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
