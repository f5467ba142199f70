"""Step (1): the calibration each row of the table gives COLMAP.

- ``deepsup``, ``multitask``: jaxcal's network on each of the first ``calib_frames`` frames, the
  per-parameter median (:func:`jaxcal.calibration.inference.aggregate_records`, the paper's
  procedure); fixed.
- ``deepsup_refined``: DeepSup's calibration as the starting point of COLMAP's self-calibration
  (the mapper refines ``f`` and ``k`` from it, as in ``colmap_selfcal``): what a good initial
  guess is worth to bundle adjustment. Not the paper's two-step approach, which fixes the camera.
- ``deepsup_remapped``: DeepSup's camera as the start of a full self-calibration (``f``, the
  principal point and ``k``), then the whole sequence mapped again from scratch with the camera
  that refinement converged to, fixed
  (:func:`experiments.slam.colmap.remap_with_refined_camera`): calibration by the network and
  bundle adjustment, then the paper's fixed-camera mapping with that calibration.
- ``deepsup_remapped_fk``: the same two passes, but the first refines ``f`` and ``k`` only, as
  ``deepsup_refined`` does: the principal point stays the network's.
- ``deepsup_lines``: DeepSup's focal length (the median, as ``deepsup``) with the distortion and
  its centre (the principal point) from one plumb-line fit to the curves of the same frames
  pooled (:func:`jaxcal.calibration.lines.estimate_lambda_frames`); fixed. The network is the only
  source of ``f``; the curves of a hundred frames pin ``k`` and the centre better than it does.
- ``deepsup_lines_remapped_fk``: that camera through ``deepsup_remapped_fk``'s two passes
  (COLMAP refines ``f`` and ``k``, the principal point stays the plumb lines'; then mapped again
  with the result fixed).
- ``handcrafted``: the plumb-line estimator with orthogonal vanishing points ('HandCrafted+OVP',
  the paper's baseline) on the same frames: the median distortion ``k_diag`` and the median focal
  length over the frames whose vanishing points gave one; the focal length falls back to the
  default guess when no frame does; principal point and distortion centre at the image centre;
  fixed.
- ``ground_truth``: the true camera; fixed.
- ``ground_truth_remapped_fk``: the true camera as the start of the (f, k) refinement, then
  mapped again with the result fixed: a reference, not a method. It says what the two passes
  cost when the principal point is right, i.e. how much of the (f, k) rows' error is theirs.
- ``colmap_selfcal``: COLMAP's self-calibration from its default guess: ``SIMPLE_DIVISION`` with
  ``f = 1.2 max(W, H)`` (COLMAP's ``default_focal_length_factor``), ``k = 0``, the principal point
  at the image centre; the mapper refines ``f`` and ``k``.
- ``colmap_selfcal_remapped``: ``colmap_selfcal``, then mapped again with its converged camera
  fixed, as ``deepsup_remapped`` (the same two passes without the network's starting point).
- ``colmap_selfcal_remapped_fk``: ``colmap_selfcal``'s refinement (``f`` and ``k``; the
  principal point at the image centre), then mapped again with it fixed: the peer of
  ``deepsup_remapped_fk``.
- ``uncalibrated``: no calibration at all: ``SIMPLE_PINHOLE`` with the same default guess, fixed.
"""

from __future__ import annotations

import dataclasses
import functools
import time

import numpy as np

from experiments.calibration.networks import Network, predict_parameters
from experiments.slam.colmap import CameraSpec
from jaxcal.geometry.camera import Camera

DEFAULT_FOCAL_FACTOR = 1.2
METHODS = (
    "deepsup",
    "multitask",
    "deepsup_refined",
    "deepsup_remapped",
    "deepsup_remapped_fk",
    "deepsup_lines",
    "deepsup_lines_remapped_fk",
    "handcrafted",
    "ground_truth",
    "ground_truth_remapped_fk",
    "colmap_selfcal",
    "colmap_selfcal_remapped",
    "colmap_selfcal_remapped_fk",
    "uncalibrated",
)
NETWORK_METHODS = (
    "deepsup",
    "multitask",
    "deepsup_refined",
    "deepsup_remapped",
    "deepsup_remapped_fk",
    "deepsup_lines",
    "deepsup_lines_remapped_fk",
)
# The rows a network row must be ahead of (the target; the remapped self-calibration is
# the like-for-like peer of the remapped network row).
PEER_METHODS = (
    "colmap_selfcal",
    "colmap_selfcal_remapped",
    "colmap_selfcal_remapped_fk",
    "uncalibrated",
)
LABELS = {
    "deepsup": "jaxcal DeepSup",
    "multitask": "jaxcal MultiTask",
    "deepsup_refined": "jaxcal DeepSup, refined by COLMAP",
    "deepsup_remapped": "jaxcal DeepSup, refined by COLMAP (f, c, k), then fixed",
    "deepsup_remapped_fk": "jaxcal DeepSup, refined by COLMAP (f, k), then fixed",
    "deepsup_lines": "jaxcal DeepSup f, plumb-line k and c",
    "deepsup_lines_remapped_fk": "jaxcal DeepSup f, plumb-line k and c, refined by COLMAP (f, k), "
    "then fixed",
    "handcrafted": "HandCrafted+OVP",
    "ground_truth": "Ground truth",
    "ground_truth_remapped_fk": "Ground truth, refined by COLMAP (f, k), then fixed",
    "colmap_selfcal": "COLMAP self-calibration",
    "colmap_selfcal_remapped": "COLMAP self-calibration (f, c, k), then fixed",
    "colmap_selfcal_remapped_fk": "COLMAP self-calibration (f, k), then fixed",
    "uncalibrated": "No calibration",
}


@dataclasses.dataclass(frozen=True)
class Method:
    """One row: the camera handed to COLMAP (``spec``; ``None`` when unavailable), the
    calibration in jaxcal's normalized convention, and how it was obtained."""

    key: str
    spec: CameraSpec | None
    calibration: dict | None
    note: str
    seconds: float = 0.0

    @property
    def label(self) -> str:
        return LABELS[self.key]

    def describe(self) -> dict:
        return {
            "label": self.label,
            "available": self.spec is not None,
            "calibration": self.calibration,
            "colmap_camera": None
            if self.spec is None
            else {"model": self.spec.model, "params": list(self.spec.params)},
            "refined_by_colmap": bool(self.spec and self.spec.refine),
            "remapped_fixed": bool(self.spec and self.spec.remap),
            "principal_point_refined": bool(self.spec and self.spec.refine_principal_point),
            "note": self.note,
            "calibration_seconds": self.seconds,
        }


def default_guess(hw: tuple[int, int]) -> Camera:
    """COLMAP's guess for an unknown camera: ``f = 1.2 max(W, H)``, centred, no distortion."""
    height, width = hw
    f_px = DEFAULT_FOCAL_FACTOR * max(height, width)
    return Camera(f_px / width, (width - 1) / 2 / width, (height - 1) / 2 / height, 0.0)


def _fields(camera: Camera) -> dict:
    return {name: float(getattr(camera, name)) for name in ("f", "cx", "cy", "lam")}


def division_spec(camera: Camera, hw, *, refine: bool = False) -> CameraSpec:
    return CameraSpec("SIMPLE_DIVISION", tuple(camera.colmap_params(hw)), refine=refine)


def network_predictions(network: Network, frames: np.ndarray, calib_frames: int):
    """The network's ``(f, cx, cy, lam)`` rows for the first ``calib_frames`` frames and the
    seconds they took (``None`` without a network)."""
    if network.predictor is None:
        return None
    started = time.perf_counter()
    rows = predict_parameters(network.predictor, frames[:calib_frames])
    return rows, time.perf_counter() - started


def network_method(
    network: Network,
    frames: np.ndarray,
    calib_frames: int,
    *,
    fuse: bool = False,
    predicted: tuple[np.ndarray, float] | None = None,
) -> Method:
    """The network's per-parameter median over the first ``calib_frames`` frames; ``fuse``:
    each frame's ``lam`` fused with its plumb lines first (``jaxcal.calibration.calibrate``'s
    default). ``predicted``: :func:`network_predictions` of the same frames, reused rather than run
    again (its seconds count in the row's)."""
    from experiments.calibration.methods import fused_parameters
    from jaxcal.calibration.export import camera_record
    from jaxcal.calibration.inference import aggregate_records

    if network.predictor is None:
        return Method(network.model, None, None, network.reason)
    started = time.perf_counter()
    rows, predict_seconds = predicted or network_predictions(network, frames, calib_frames)
    hw = frames.shape[1:3]
    used = frames[:calib_frames]
    if len(rows) != len(used):
        raise ValueError(f"predicted has {len(rows)} rows for {len(used)} frames")
    if fuse:
        rows, _ = fused_parameters(used, rows)
    records = [camera_record(hw, Camera(*row)) for row in rows]
    aggregate = aggregate_records(records, first=len(records), method="median")
    camera = Camera(*(aggregate[n] for n in ("f", "cx", "cy", "lam")))
    note = f"median over the first {len(used)} frames of {network.checkpoint}"
    if fuse:
        note += ", each frame's lam fused with its plumb lines"
    calibration = _fields(camera) | {"spread": aggregate["spread"]}
    seconds = predict_seconds + time.perf_counter() - started
    return Method(network.model, division_spec(camera, hw), calibration, note, seconds)


def refined_method(
    method: Method, key: str, *, remap: bool = False, principal_point: bool = False
) -> Method:
    """``method``'s camera as the starting point of COLMAP's refinement of ``f`` and ``k`` (and
    of the principal point with ``principal_point``); with ``remap``, the sequence is then
    mapped again with the refined camera fixed."""
    if method.spec is None:
        return dataclasses.replace(method, key=key)
    spec = dataclasses.replace(
        method.spec, refine=True, remap=remap, refine_principal_point=principal_point
    )
    note = method.note if method.spec.refine else f"{method.note}; COLMAP refines f and k from it"
    if principal_point:
        note += "; the principal point refined too"
    if remap:
        note += "; then mapped again with the result fixed"
    return dataclasses.replace(method, key=key, spec=spec, note=note)


def network_lines_method(network_row: Method, frames: np.ndarray, calib_frames: int) -> Method:
    """``network_row``'s focal length with ``k`` and the distortion centre of one plumb-line
    fit to the curves of the first ``calib_frames`` frames."""
    from jaxcal.calibration.lines import estimate_lambda_frames

    if network_row.spec is None:
        return dataclasses.replace(network_row, key="deepsup_lines")
    started = time.perf_counter()
    hw = frames.shape[1:3]
    used = frames[:calib_frames]
    f = network_row.calibration["f"]
    try:
        fit = estimate_lambda_frames(used, f=f)
    except ValueError as error:
        return Method("deepsup_lines", None, None, f"plumb lines: {error}")
    camera = Camera(f, fit["cx"], fit["cy"], fit["lam"])
    note = (
        f"f: {network_row.note}; k and the centre: one plumb-line fit to the {fit['n_curves']} "
        f"straight curves of those {fit['n_frames']} frames"
    )
    calibration = _fields(camera) | {"k_diag": fit["k_diag"], "residual_px": fit["residual_px"]}
    seconds = network_row.seconds + time.perf_counter() - started
    return Method("deepsup_lines", division_spec(camera, hw), calibration, note, seconds)


def handcrafted_method(frames: np.ndarray, calib_frames: int) -> Method:
    from jaxcal.calibration.lines import estimate_lambda, lam_from_k_diag

    started = time.perf_counter()
    hw = frames.shape[1:3]
    used = frames[:calib_frames]
    k_diags, focals, failures = [], [], 0
    for frame in used:
        try:
            result = estimate_lambda(frame, vanishing_points=True)
        except ValueError:
            failures += 1
            continue
        k_diags.append(result["k_diag"])
        if result["f"] is not None:
            focals.append(result["f"])
    seconds = time.perf_counter() - started
    if not k_diags:
        return Method(
            "handcrafted", None, None, f"no curves in any of the first {len(used)} frames"
        )
    guess = default_guess(hw)
    f = float(np.median(focals)) if focals else float(guess.f)
    camera = Camera(f, guess.cx, guess.cy, lam_from_k_diag(float(np.median(k_diags)), f, hw))
    focal_note = (
        f"f: median over the {len(focals)} frames with two orthogonal vanishing points"
        if focals
        else f"f: the default guess {DEFAULT_FOCAL_FACTOR} max(W, H) (no vanishing points found)"
    )
    note = (
        f"plumb lines on {len(k_diags)} of the first {len(used)} frames ({failures} without "
        f"enough curves); {focal_note}; centre at the image centre"
    )
    calibration = _fields(camera) | {
        "frames_with_focal": len(focals),
        "frames_with_distortion": len(k_diags),
    }
    return Method("handcrafted", division_spec(camera, hw), calibration, note, seconds)


def ground_truth_method(camera: Camera, hw) -> Method:
    return Method("ground_truth", division_spec(camera, hw), _fields(camera), "the true camera")


def colmap_selfcal_method(hw) -> Method:
    guess = default_guess(hw)
    note = (
        f"COLMAP refines f and k from f = {DEFAULT_FOCAL_FACTOR} max(W, H), k = 0 (principal "
        "point fixed at the centre); the table reports what it converged to"
    )
    return Method("colmap_selfcal", division_spec(guess, hw, refine=True), _fields(guess), note)


def uncalibrated_method(hw) -> Method:
    guess = default_guess(hw)
    params = tuple(guess.colmap_params(hw)[:3])
    note = f"pinhole with f = {DEFAULT_FOCAL_FACTOR} max(W, H), centred, no distortion (fixed)"
    calibration = _fields(guess) | {"lam": None}
    return Method("uncalibrated", CameraSpec("SIMPLE_PINHOLE", params), calibration, note)


def build_methods(
    sequence, networks: dict[str, Network], calib_frames: int, methods=METHODS
) -> list[Method]:
    """The rows ``methods`` (in that order) for ``sequence`` (:class:`experiments.slam.sequence.
    Sequence`)."""
    hw = sequence.hw
    deepsup = functools.cache(
        lambda: network_method(networks["deepsup"], sequence.frames, calib_frames)
    )
    deepsup_lines = functools.cache(
        lambda: network_lines_method(deepsup(), sequence.frames, calib_frames)
    )
    builders = {
        "deepsup": deepsup,
        "deepsup_lines": deepsup_lines,
        "deepsup_lines_remapped_fk": lambda: refined_method(
            deepsup_lines(), "deepsup_lines_remapped_fk", remap=True
        ),
        "deepsup_refined": lambda: refined_method(deepsup(), "deepsup_refined"),
        "deepsup_remapped": lambda: refined_method(
            deepsup(), "deepsup_remapped", remap=True, principal_point=True
        ),
        "deepsup_remapped_fk": lambda: refined_method(deepsup(), "deepsup_remapped_fk", remap=True),
        "multitask": lambda: network_method(networks["multitask"], sequence.frames, calib_frames),
        "handcrafted": lambda: handcrafted_method(sequence.frames, calib_frames),
        "ground_truth": lambda: ground_truth_method(sequence.camera, hw),
        "ground_truth_remapped_fk": lambda: refined_method(
            ground_truth_method(sequence.camera, hw), "ground_truth_remapped_fk", remap=True
        ),
        "colmap_selfcal": lambda: colmap_selfcal_method(hw),
        "colmap_selfcal_remapped": lambda: refined_method(
            colmap_selfcal_method(hw), "colmap_selfcal_remapped", remap=True, principal_point=True
        ),
        "colmap_selfcal_remapped_fk": lambda: refined_method(
            colmap_selfcal_method(hw), "colmap_selfcal_remapped_fk", remap=True
        ),
        "uncalibrated": lambda: uncalibrated_method(hw),
    }
    unknown = [m for m in methods if m not in builders]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; expected some of {list(METHODS)}")
    return [builders[m]() for m in methods]
