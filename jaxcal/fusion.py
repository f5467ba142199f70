"""The network's distortion and one view's plumb lines, fused per image.

The network reads ``lam`` from the whole picture; the plumb lines (:func:`jaxcal.baselines.
lines.estimate_lambda`, with the network's principal point as the distortion centre and its
``f`` as the unit) read it from the bending of the view's straight edges. Their errors differ in
kind: the network's is about the same on every street view (its spread on the synthetic
validation views, :data:`NETWORK_LOG_SPREAD`, is a fifth of ``lam`` either way) and larger on
scenes it has not learnt; the lines' falls with the number of curves that stayed straight under
the fit (``n_curves``): on the validation views it is ten times the network's below a dozen
curves, then falls to about the network's from twenty on. So the two are weighted by their
inverse variances in ``log |lam|``, the lines' spread interpolated in ``n_curves`` from the table
:data:`LINES_LOG_SPREAD` measured on the same validation views (``python -m
experiments.calibration.fusion``; the numbers and the held-out test are in
experiments/calibration/README.md, "Network and plumb lines fused"). Where both spreads are
alike the fused value is their geometric mean, and errors that are not shared shrink.

Both must see barrel distortion (``lam < 0``) for the fusion to be taken: the network is trained
on ``lam`` in ``[-1, 0]``, and a pincushion or straight reading of the lines on such a view is
their failure mode (a few bent curves that the fit straightens the wrong way), not a lens. The
focal length and the principal point stay the network's.
"""

from __future__ import annotations

import math

import numpy as np

# Median |log(lam / lam_true)| of the shipped network (mirror-averaged) on the validation views.
NETWORK_LOG_SPREAD = 0.281
# The lines' median |log(lam / lam_true)| on the same views: (mean n_curves of a bin, spread),
# made non-increasing in n_curves (experiments.calibration.fusion.spread_table).
LINES_LOG_SPREAD = (
    (7.6, 1.992),
    (15.5, 0.391),
    (21.0, 0.315),
    (25.6, 0.283),
    (30.4, 0.283),
    (39.0, 0.283),
)


def lines_log_spread(n_curves: int, table=LINES_LOG_SPREAD) -> float:
    """The plumb lines' expected ``|log(lam / lam_true)|`` from ``n_curves`` straight curves,
    interpolated linearly in ``table`` and held at its ends."""
    counts, spreads = np.asarray(table, np.float64).T
    return float(np.interp(float(n_curves), counts, spreads))


def lines_weight(
    n_curves: int,
    *,
    network_spread: float = NETWORK_LOG_SPREAD,
    table=LINES_LOG_SPREAD,
) -> float:
    """The inverse-variance weight of the lines in ``log |lam|`` (the network's is one minus it)."""
    lines_spread = lines_log_spread(n_curves, table)
    return network_spread**2 / (network_spread**2 + lines_spread**2)


def fuse_lam(
    network_lam: float,
    lines_lam: float | None,
    n_curves: int,
    *,
    network_spread: float = NETWORK_LOG_SPREAD,
    table=LINES_LOG_SPREAD,
) -> tuple[float, float]:
    """``(lam, weight of the lines)``: the weighted geometric mean of the two ``lam`` (both in
    units of the same ``f``); the network's alone (weight 0) unless both are barrel (``< 0``)."""
    for name, value in (("network_lam", network_lam), ("lines_lam", lines_lam)):
        if value is not None and not math.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    if lines_lam is None or lines_lam >= 0 or network_lam >= 0:
        return float(network_lam), 0.0
    weight = lines_weight(n_curves, network_spread=network_spread, table=table)
    log_lam = weight * math.log(-lines_lam) + (1.0 - weight) * math.log(-network_lam)
    return -math.exp(log_lam), weight


def fuse_with_lines(
    image,
    f: float,
    cx: float,
    cy: float,
    lam: float,
    *,
    network_spread: float = NETWORK_LOG_SPREAD,
    table=LINES_LOG_SPREAD,
) -> dict:
    """The network's camera ``(f, cx, cy, lam)`` of ``image`` with ``lam`` fused with the view's
    plumb lines (centred on ``(cx, cy)``, in units of ``f``).

    Returns a JSON-able dict: ``lam`` (fused), ``network_lam``, ``lines_lam`` (``None`` where
    the view has too few curves), ``n_curves``, ``weight`` (the lines'; 0 where not fused)."""
    from jaxcal.baselines.lines import estimate_lambda

    height, width = image.shape[:2]
    try:
        lines = estimate_lambda(image, centre=(cx * width, cy * height), f=f)
    except ValueError:  # too few curves: nothing to fuse
        lines = {"lam": None, "n_curves": 0}
    fused, weight = fuse_lam(
        float(lam), lines["lam"], lines["n_curves"], network_spread=network_spread, table=table
    )
    return {
        "lam": fused,
        "network_lam": float(lam),
        "lines_lam": lines["lam"],
        "n_curves": int(lines["n_curves"]),
        "weight": weight,
    }
