"""CDFs of the relative errors (the paper's Fig. 7): one panel per parameter, one curve per
method."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.calibration import metrics

COLOURS = {
    "deepsup": "tab:blue",
    "multitask": "tab:cyan",
    "handcrafted": "tab:orange",
    "deepsup_fused": "tab:purple",
    "constant": "tab:gray",
}
PANELS = (("lam", r"\lambda"), ("f", "f"), ("cx", "c_x"), ("cy", "c_y"))
# Relative errors are plotted up to this much: beyond, a method is simply wrong.
X_LIMITS = {"lam": 1.0, "f": 0.5, "cx": 0.1, "cy": 0.1}


def cdfs(test_set_result: dict, title: str, path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(PANELS), figsize=(4.0 * len(PANELS), 3.4))
    for axis, (name, symbol) in zip(axes, PANELS, strict=True):
        for key, row in test_set_result["methods"].items():
            if not row["available"]:
                continue
            values, fraction = metrics.cdf(np.asarray(row["errors"][name], np.float64))
            # A step from 0: the curve starts at the origin and ends at the estimated fraction.
            x = np.concatenate([[0.0], values])
            y = np.concatenate([[0.0], fraction])
            axis.step(x, y, where="post", color=COLOURS.get(key), label=row["label"])
        axis.set_xlim(0.0, X_LIMITS[name])
        axis.set_ylim(0.0, 1.0)
        axis.set_xlabel(f"relative error of ${symbol}$")
        axis.set_ylabel("fraction of images")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="lower right")
    figure.suptitle(title)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path.name
