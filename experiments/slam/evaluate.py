"""Step (3): absolute trajectory error with evo, and the summary over runs.

ATE is evo's APE on the translation part after a Sim(3) Umeyama alignment of the estimated
camera centres to the ground truth (``evo_ape ... -as``: a monocular reconstruction has no
scale), over the frames registered in the run's largest model, in the ground truth's unit
(metres).

A run *fails* ('X', as in the paper's Table I) when its largest model registers fewer than
``min_registered`` of the frames: the reconstruction broke (the SLAM analogue of losing
track). A row's ATE is the median over its runs with a failed run counting as infinitely bad,
so the row is 'X' when at least half of its runs failed.
"""

from __future__ import annotations

import math

import numpy as np

MIN_REGISTERED = 0.9
MIN_FRAMES_FOR_ATE = 3


def ate(reference_poses: np.ndarray, frames, estimated_poses) -> dict:
    """ATE RMSE of the estimated poses of ``frames`` against ``reference_poses[frames]``.

    Args:
      reference_poses: ``(N, 4, 4)`` ground-truth camera-to-world poses of every frame.
      frames: indices of the estimated frames.
      estimated_poses: ``(n, 4, 4)`` their estimated camera-to-world poses.

    Returns:
      ``rmse``, ``mean``, ``median``, ``max`` (metres), ``scale`` (of the Sim(3) alignment) and
      ``aligned`` ``(n, 3)`` the aligned estimated centres."""
    from evo.core import metrics
    from evo.core.trajectory import PoseTrajectory3D
    from evo.main_ape import ape

    frames = np.asarray(frames, np.int64)
    estimated = np.asarray(estimated_poses, np.float64)
    if len(frames) < MIN_FRAMES_FOR_ATE or len(frames) != len(estimated):
        raise ValueError(
            f"ATE needs at least {MIN_FRAMES_FOR_ATE} matching poses, got {len(frames)}"
        )
    stamps = frames.astype(np.float64)
    reference = PoseTrajectory3D(poses_se3=list(reference_poses[frames]), timestamps=stamps)
    estimate = PoseTrajectory3D(poses_se3=list(estimated), timestamps=stamps)
    result = ape(
        reference,
        estimate,
        metrics.PoseRelation.translation_part,
        align=True,
        correct_scale=True,
    )
    sim3 = result.np_arrays["alignment_transformation_sim3"]
    return {
        "rmse": float(result.stats["rmse"]),
        "mean": float(result.stats["mean"]),
        "median": float(result.stats["median"]),
        "max": float(result.stats["max"]),
        "scale": float(np.cbrt(np.linalg.det(sim3[:3, :3]))),
        "aligned": estimate.positions_xyz.copy(),
    }


def evaluate_run(run: dict, reference_poses: np.ndarray, *, min_registered: float) -> dict:
    """A mapping run (:func:`experiments.slam.colmap.map_sequence`) scored: ``registered``,
    ``failed`` (and why), ``ate`` (without the aligned centres) and ``aligned`` centres."""
    n_frames = len(reference_poses)
    registered = len(run["frames"])
    scored = {
        "seed": run["seed"],
        "registered": registered,
        "frames": run["frames"],
        "models": run["models"],
        "camera_params": run["camera_params"],
        "seconds": run["seconds"],
        "cpu_seconds": run["cpu_seconds"],
        "first_pass": run.get("first_pass"),
    }
    if registered < max(MIN_FRAMES_FOR_ATE, math.ceil(min_registered * n_frames)):
        why = "no model" if not registered else f"{registered} of {n_frames} frames registered"
        # What the broken run did get, for the figures: its largest model, aligned alone.
        partial = _partial_ate(reference_poses, run)
        aligned = None if partial is None else partial.pop("aligned").tolist()
        return scored | {"failed": why, "ate": None, "partial_ate": partial, "aligned": aligned}
    error = ate(reference_poses, run["frames"], run["poses"])
    aligned = error.pop("aligned")
    return scored | {"failed": None, "ate": error, "aligned": aligned.tolist()}


def _partial_ate(reference_poses: np.ndarray, run: dict) -> dict | None:
    """ATE of a failed run's largest model, or ``None`` where it cannot be aligned (too few
    frames, or all of them on a straight line)."""
    from evo.core.geometry import GeometryException

    if len(run["frames"]) < MIN_FRAMES_FOR_ATE:
        return None
    try:
        return ate(reference_poses, run["frames"], run["poses"])
    except GeometryException:
        return None


def summarize(runs: list[dict]) -> dict:
    """A row over its scored runs: the median ATE with failures as infinitely bad (``None`` =
    'X'), the runs that succeeded, the median registered frames, the median run's index."""
    values = [math.inf if r["failed"] else r["ate"]["rmse"] for r in runs]
    median = float(np.median(values)) if values else math.inf  # numpy keeps infinity in order
    order = sorted(range(len(runs)), key=lambda i: values[i])
    median_run = order[(len(order) - 1) // 2] if order else None
    succeeded = [r for r in runs if not r["failed"]]
    return {
        "ate_rmse_median": median if math.isfinite(median) else None,
        "runs": len(runs),
        "succeeded": len(succeeded),
        "registered_median": float(np.median([r["registered"] for r in runs])) if runs else 0.0,
        "ate_rmse_runs": [None if not math.isfinite(v) else v for v in values],
        "median_run": median_run,
    }
