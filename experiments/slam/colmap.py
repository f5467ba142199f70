"""Step (2): pycolmap on the whole sequence, with the calibration of one method.

What depends on the calibration and what does not:

- SIFT features and their raw (unverified) sequential matches depend on the frames only: they are
  computed once per sequence in a shared database (:func:`build_database`).
- Geometric verification uses the camera (a calibrated camera is verified with an essential
  matrix on its undistorted rays, an uncalibrated one with a fundamental matrix): each method
  gets a copy of the shared database with its camera written in, verified again
  (:func:`verify_for_method`).
- Incremental mapping (:func:`map_sequence`) with that camera: fixed (``ba_refine_focal_length``,
  ``ba_refine_extra_params``, ``ba_refine_principal_point`` and the absolute-pose refinements all
  off), or refined from the default guess for COLMAP's own self-calibration (focal length and
  ``k``; the principal point stays fixed, COLMAP's default), or, for a ``remap`` row, refined
  (``f`` and ``k``, or ``f``, ``c`` and ``k``) and then mapped again with the result fixed.
  Runs differ by the mapper's random seed (initial-pair and registration RANSAC); a seed's ATE
  still varies between invocations, by up to 0.14 m in the ground-truth row of a 400-frame
  drive (experiments/slam/README.md).

Cameras are COLMAP ``SIMPLE_DIVISION`` (``f, cx, cy, k``: jaxcal's model and units, see
:meth:`jaxcal.Camera.colmap_params`) or ``SIMPLE_PINHOLE`` for the uncalibrated row; one camera is
shared by every frame (``CameraMode.SINGLE``). Jobs run in worker processes: the functions here
take and return plain, picklable values and import nothing from JAX.
"""

from __future__ import annotations

from pathlib import Path

# The pycolmap steps are the product's (jaxcal.calibration.video.colmap); the experiment adds its
# two-pass
# rows and the worker entry point.
from jaxcal.calibration.video.colmap import (  # noqa: F401
    CAMERA_MODELS,
    CameraSpec,
    ColmapOptions,
    build_database,
    camera_to_world,
    frame_index,
    frame_names,
    load_pycolmap,
    map_sequence,
    mapper_options,
    verify_for_method,
    write_frames,
)


def remap_with_refined_camera(job: dict, first: dict) -> dict:
    """The second pass of a ``remap`` row: verification and incremental mapping from scratch
    with the camera the refining pass (``first``) converged to, fixed — as a fixed row would be
    mapped. Self-calibration bakes the early, wrong camera into the first frames' poses before
    it converges; mapping again with its final camera keeps the calibration and not the drift.

    Returns the second pass's result with ``first_pass`` (its camera, models and timings) and
    ``seconds``/``cpu_seconds`` over both passes; the first pass alone where it found no camera."""
    first_pass = {
        "camera_params": first["camera_params"],
        "models": first["models"],
        "registered": len(first["frames"]),
        "seconds": first["seconds"],
    }
    if first["camera_params"] is None:
        return first | {"first_pass": first_pass}
    spec = CameraSpec(job["spec"].model, tuple(first["camera_params"]))  # fixed
    db_path = Path(job["db_path"]).with_name(f"{job['method']}_{job['run']}_fixed.db")
    out_dir = Path(job["out_dir"]).with_name(Path(job["out_dir"]).name + "_fixed")
    verification = verify_for_method(
        Path(job["shared_db"]), db_path, job["hw"], spec, job["options"]
    )
    second = map_sequence(
        db_path, Path(job["image_dir"]), out_dir, spec, job["seed"], job["options"]
    )
    return second | {
        "first_pass": first_pass,
        "verification": verification,
        "seconds": first["seconds"] + verification["seconds"] + second["seconds"],
        "cpu_seconds": first["cpu_seconds"] + verification["cpu_seconds"] + second["cpu_seconds"],
    }


def mapping_job(job: dict) -> dict:
    """:func:`map_sequence` on a dict of arguments (a worker process's entry point), and the
    second, fixed pass of a ``remap`` row."""
    result = map_sequence(
        Path(job["db_path"]),
        Path(job["image_dir"]),
        Path(job["out_dir"]),
        job["spec"],
        job["seed"],
        job["options"],
    )
    if job["spec"].remap:
        result = remap_with_refined_camera(job, result)
    return {"method": job["method"], "run": job["run"]} | result
