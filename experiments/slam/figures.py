"""Top-view trajectories: ground truth and each method's median run, Sim(3)-aligned.

World axes of both sequences: ``y`` points down (gravity), so the top view is the ``x``-``z``
plane.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLOURS = {
    "deepsup": "tab:blue",
    "multitask": "tab:cyan",
    "deepsup_refined": "tab:olive",
    "deepsup_remapped": "tab:gray",
    "deepsup_remapped_fk": "tab:brown",
    "deepsup_lines": "navy",
    "deepsup_lines_remapped_fk": "teal",
    "handcrafted": "tab:orange",
    "ground_truth": "tab:green",
    "ground_truth_remapped_fk": "lime",
    "colmap_selfcal": "tab:red",
    "colmap_selfcal_remapped": "tab:pink",
    "colmap_selfcal_remapped_fk": "gold",
    "uncalibrated": "tab:purple",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _median_run(row: dict) -> dict | None:
    index = row["summary"]["median_run"]
    return None if index is None else row["runs"][index]


def _title(row: dict) -> str:
    summary = row["summary"]
    if not row["method"]["available"]:
        return f"{row['method']['label']}: unavailable"
    ate = summary["ate_rmse_median"]
    value = "X" if ate is None else f"ATE {ate:.2f} m"
    return f"{row['method']['label']}: {value} ({summary['succeeded']}/{summary['runs']} runs)"


def _ground_truth(axis, centres: np.ndarray) -> None:
    axis.plot(centres[:, 0], centres[:, 2], color="black", lw=2.0, label="ground truth")
    axis.plot(centres[0, 0], centres[0, 2], "o", color="black", ms=4)


def _estimate(axis, row: dict, key: str) -> bool:
    run = _median_run(row)
    if run is None or run["aligned"] is None:
        return False
    aligned = np.asarray(run["aligned"])
    axis.plot(
        aligned[:, 0],
        aligned[:, 2],
        color=COLOURS.get(key, "tab:gray"),
        lw=1.2,
        label=row["method"]["label"],
    )
    return True


def trajectories(results: dict, path: Path) -> str:
    """One panel per method: the median run over the ground truth."""
    plt = _plt()
    centres = np.asarray(results["ground_truth_poses"])[:, :3, 3]
    rows = results["methods"]
    columns = 3
    lines = -(-len(rows) // columns)
    figure, axes = plt.subplots(lines, columns, figsize=(4.2 * columns, 4.0 * lines), squeeze=False)
    for axis in axes.ravel()[len(rows) :]:
        axis.set_visible(False)
    for axis, (key, row) in zip(axes.ravel(), rows.items(), strict=False):
        _ground_truth(axis, centres)
        if not _estimate(axis, row, key):
            axis.text(
                0.5,
                0.5,
                "X",
                transform=axis.transAxes,
                ha="center",
                va="center",
                fontsize=40,
                color="tab:red",
                alpha=0.6,
            )
        axis.set_title(_title(row), fontsize=9)
        axis.set_aspect("equal", adjustable="datalim")
        axis.set_xlabel("x (m)")
        axis.set_ylabel("z (m)")
        axis.grid(alpha=0.3)
    figure.suptitle(f"{results['sequence']['name']}: top view, Sim(3)-aligned median runs")
    figure.tight_layout()
    return _save(figure, path)


def overlay(results: dict, path: Path) -> str:
    """Every method's median run in one top view."""
    plt = _plt()
    centres = np.asarray(results["ground_truth_poses"])[:, :3, 3]
    figure, axis = plt.subplots(figsize=(7.0, 6.0))
    _ground_truth(axis, centres)
    for key, row in results["methods"].items():
        _estimate(axis, row, key)
    axis.set_aspect("equal", adjustable="datalim")
    axis.set_xlabel("x (m)")
    axis.set_ylabel("z (m)")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    axis.set_title(f"{results['sequence']['name']}: all methods (median runs)")
    figure.tight_layout()
    return _save(figure, path)


def _save(figure, path: Path) -> str:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path.name
