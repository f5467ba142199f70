"""jaxcal: single-image camera self-calibration in JAX/Flax.

Public API (DESIGN.md). Names resolve lazily so that ``import jaxcal`` stays cheap and each
submodule loads only when used. Importing changes nothing in the process; a program that runs
XLA on the CPU may call :func:`jaxcal.allocator.tune` first (the command lines do).
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "Camera": "jaxcal.geometry.camera",
    "aspect_crop_box": "jaxcal.geometry.camera",
    "distort": "jaxcal.geometry.distortion",
    "undistort": "jaxcal.geometry.distortion",
    "undistort_with_valid": "jaxcal.geometry.distortion",
    "bilinear_sample": "jaxcal.geometry.warp",
    "distort_image": "jaxcal.geometry.warp",
    "undistort_image": "jaxcal.geometry.warp",
    "SynthesisRanges": "jaxcal.synthesis.synth",
    "sample_cameras": "jaxcal.synthesis.synth",
    "synthesize": "jaxcal.synthesis.synth",
    "load_predictor": "jaxcal.calibration.inference",
    "Calibration": "jaxcal.calibration.result",
    "calibrate_images": "jaxcal.calibration.pipeline",
    "fuse_with_lines": "jaxcal.calibration.fusion",
    "calibrate_video": "jaxcal.calibration.video.calibration",
    "VideoCalibration": "jaxcal.calibration.video.calibration",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'jaxcal' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
