"""The paper's accuracy measure (Sec. IV-D): per-image relative errors and their distribution.

``|p - p_true| / |p_true|`` for ``p`` in ``lam, f, cx, cy``. An estimate a method could not give
(the hand-crafted estimator finds too few curves, or no orthogonal vanishing points for ``f`` and
hence ``lam``) is an infinite error: it counts in the CDF's denominator and never under its
curve. Synthetic labels with ``lam`` near 0 make its relative error large whatever the estimate,
so the absolute error ``|lam - lam_true|`` is reported beside it (where ``lam_true`` is 0, a
photograph without distortion, the relative error is undefined: ``NaN``, left out of the
percentiles and counted apart), and so is the relative error
of ``lam / f**2`` (``lam_image``), the distortion the pixels show in width-normalized image units:
it says whether a method sees the bending, apart from whether it knows ``f``.
"""

from __future__ import annotations

import numpy as np

from jaxcal.geometry.camera import PARAMETER_NAMES
from jaxcal.nn.models import lam_image

# The order of the paper's Fig. 7 panels, then the absolute lam error and the lam / f**2 error.
REPORTED = ("lam", "f", "cx", "cy", "lam_abs", "lam_image")
PERCENTILES = (50, 90)
# Bands of the true f for the signed f error: a network pulls its estimates towards the middle of
# what it was trained on, so wide cameras (low f) read long and narrow ones short.
FOCAL_BANDS = (0.0, 0.6, 0.7, 0.9, 1.2, 1.5, np.inf)


def errors(predictions: np.ndarray, labels: np.ndarray) -> dict[str, np.ndarray]:
    """Per-image errors ``{name: (N,)}`` of ``predictions (N, 4)`` (``NaN`` = not estimated)
    against ``labels (N, 4)``, both ``(f, cx, cy, lam)``."""
    predictions = np.asarray(predictions, np.float64)
    labels = np.asarray(labels, np.float64)
    if predictions.shape != labels.shape or predictions.shape[-1] != len(PARAMETER_NAMES):
        raise ValueError(
            f"predictions {predictions.shape} and labels {labels.shape} must be (N, 4)"
        )
    difference = np.abs(predictions - labels)
    with np.errstate(divide="ignore", invalid="ignore"):
        relative = difference / np.abs(labels)
    out = {}
    for i, name in enumerate(PARAMETER_NAMES):
        relative_i = np.where(np.isnan(predictions[:, i]), np.inf, relative[:, i])
        out[name] = np.where(labels[:, i] == 0, np.nan, relative_i)  # undefined: no true value
    out["lam_abs"] = np.where(np.isnan(predictions[:, 3]), np.inf, difference[:, 3])
    with np.errstate(divide="ignore", invalid="ignore"):
        predicted_image = lam_image(predictions[:, 3], predictions[:, 0])
        true_image = lam_image(labels[:, 3], labels[:, 0])
        relative_image = np.abs(predicted_image - true_image) / np.abs(true_image)
    relative_image = np.where(np.isnan(predicted_image), np.inf, relative_image)
    out["lam_image"] = np.where(true_image == 0, np.nan, relative_image)
    return out


def summarize(per_image: dict[str, np.ndarray]) -> dict[str, dict]:
    """Median and 90th percentile (``None`` where they fall on failures) and the failure count
    of each reported error."""
    summary = {}
    for name in REPORTED:
        values = np.asarray(per_image[name], np.float64)
        undefined = np.isnan(values)
        values = values[~undefined]
        row = {}
        for q in PERCENTILES:
            # 'lower' keeps an order statistic, so a percentile inside the failures is infinite.
            value = float(np.percentile(values, q, method="lower")) if len(values) else np.inf
            row[f"p{q}"] = value if np.isfinite(value) else None
        row["failures"] = int(np.sum(~np.isfinite(values)))
        row["n"] = int(len(values))
        row["undefined"] = int(undefined.sum())
        summary[name] = row
    return summary


def focal_bias_by_band(predictions: np.ndarray, labels: np.ndarray, edges=FOCAL_BANDS) -> list:
    """Per band ``[low, high)`` of the true ``f`` holding images: ``{"low", "high" (``None``: open),
    "n", "median"}``, the median signed relative error ``(f - f_true) / f_true`` of the estimated
    ones (``None`` where the band has none)."""
    f, f_true = np.asarray(predictions, np.float64)[:, 0], np.asarray(labels, np.float64)[:, 0]
    bands = []
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = (f_true >= low) & (f_true < high)
        if not inside.any():
            continue
        signed = (f[inside] - f_true[inside]) / f_true[inside]
        signed = signed[np.isfinite(signed)]
        median = float(np.median(signed)) if len(signed) else None
        high = float(high) if np.isfinite(high) else None  # None: no upper end
        bands.append({"low": float(low), "high": high, "n": int(inside.sum()), "median": median})
    return bands


def cdf(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sorted finite errors, fraction of all images at or below each)``: the empirical CDF,
    whose top is the fraction of images with an estimate."""
    values = np.asarray(values, np.float64)
    values = values[~np.isnan(values)]  # undefined errors are not images of this curve
    finite = np.sort(values[np.isfinite(values)])
    return finite, np.arange(1, len(finite) + 1) / max(len(values), 1)
