"""The network's distortion and one view's plumb lines, fused per image.

The network reads ``lam`` from the whole picture; the plumb lines
(:func:`jaxcal.calibration.lines.estimate_lambda`, with the network's principal point as the
distortion centre and its ``f`` as the unit) read it from the bending of the view's straight
edges. Their errors differ in kind: the network's is about the same on every street view (its
spread on the synthetic validation views, :data:`NETWORK_LOG_SPREAD`, is a fifth of ``lam``
either way) and larger on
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
their failure mode (a few bent curves that the fit straightens the wrong way), not a lens.

The focal length is the network's unless the view's straight lines fix it better: two orthogonal
vanishing points ``v1, v2`` about the principal point give ``f_px^2 = -v1 . v2``
(:func:`trusted_vanishing_focal` says when to believe them). A street view looks along one of its
scene's axes, so one point lies near the centre and the others near infinity, where the
construction is ill-conditioned and the network (trained on streets) reads ``f`` to a few per
cent; a view that faces a wall, a board or a facade at a slant shows two points well off the
centre and short of infinity, and there the network, which has not learnt such scenes, reads
``f`` worst. Where such a pair is found, its ``f`` replaces the network's and the network's
``lam`` is carried to it (the network reads the distortion in image units, ``lam / f^2``). The
principal point stays the network's.
"""

from __future__ import annotations

import math

import numpy as np

# Defaults for a model file that carries no measurement of its own (``network_log_spread`` and
# ``lines_log_spread`` in its metadata, written by ``python -m experiments.calibration.fusion
# --write``): a width-16 network's median |log(lam / lam_true)| (mirror-averaged) on the
# validation views, and the lines' on the same views as (mean n_curves of a bin, spread), made
# non-increasing in n_curves (experiments.calibration.fusion.spread_table).
NETWORK_LOG_SPREAD = 0.281
LINES_LOG_SPREAD = (
    (7.6, 1.992),
    (15.5, 0.391),
    (21.0, 0.315),
    (25.6, 0.283),
    (30.4, 0.283),
    (39.0, 0.283),
)


# Where orthogonal vanishing points are believed (trusted_vanishing_focal): each point's direction
# between these angles from the optical axis. An angular error d of a point at angle t moves its
# distance from the centre by d / (sin t cos t) relatively: 2.1 d at 55 degrees, 11.5 d at 85, 29
# d at 88; the lower bound keeps out the point a street view looks along (near the centre) and
# pairs with it. Set on the chessboard photographs and the synthetic validation streets, where
# no pair within them was found on 1500 street views (experiments/calibration/README.md,
# "The focal length from vanishing points").
VANISHING_ANGLES_DEG = (55.0, 85.0)
# An estimate's f is called unreliable when its 90 % interval is wider than this, relative.
RELIABLE_F_INTERVAL = 0.25
# ... and the weaker point's lines at least this long, in image half-diagonals.
VANISHING_MIN_SUPPORT = 2.0


def measured_spreads(measurements: dict) -> dict:
    """``{"network", "lines"}``: a model file's measured fusion spreads (its metadata's
    ``network_log_spread`` and ``lines_log_spread``), the defaults above where it carries none."""
    lines = measurements.get("lines_log_spread", LINES_LOG_SPREAD)
    return {
        "network": float(measurements.get("network_log_spread", NETWORK_LOG_SPREAD)),
        "lines": tuple((float(n), float(spread)) for n, spread in lines),
    }


def network_log_spread(
    lam: float, lam_scale: float | None, default: float = NETWORK_LOG_SPREAD
) -> float:
    """The network's expected ``|log(lam / lam_true)|`` for one image: from its own calibrated
    scale of ``lam`` (a network with spread heads, ``Predictor.estimate``; the median absolute
    error is ``lam_scale ln 2``, :mod:`jaxcal.calibration.uncertainty`, relative to ``|lam|`` to
    first order), held within ``[0.02, 3]``; ``default`` (the model file's measured spread,
    ``Predictor.fusion_spreads``) without one."""
    if lam_scale is None or not (math.isfinite(lam_scale) and lam_scale > 0) or lam == 0:
        return default
    return float(min(3.0, max(0.02, lam_scale * math.log(2.0) / abs(lam))))


def trusted_vanishing_focal(
    pairs, *, angles_deg=VANISHING_ANGLES_DEG, min_support: float = VANISHING_MIN_SUPPORT
) -> dict | None:
    """The best-supported pair of :func:`jaxcal.calibration.lines.estimate_lambda`'s
    ``vanishing_pairs`` whose two points both lie within ``angles_deg`` of the optical axis and
    have lines of ``min_support`` half-diagonals behind them; ``None`` if none does."""
    low, high = angles_deg
    trusted = [
        pair
        for pair in pairs
        if low <= min(pair["angles_deg"]) and max(pair["angles_deg"]) <= high
        and pair["support"] >= min_support
    ]  # fmt: skip
    return max(trusted, key=lambda pair: pair["support"]) if trusted else None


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
    """The network's camera ``(f, cx, cy, lam)`` of ``image`` with the view's straight lines:
    ``f`` from a trusted pair of orthogonal vanishing points where there is one
    (:func:`trusted_vanishing_focal`, about ``(cx, cy)``), and ``lam`` fused with the plumb
    lines (centred on ``(cx, cy)``, in units of that ``f``).

    Returns a JSON-able dict: ``f`` and ``lam`` (fused), ``network_f``, ``network_lam``,
    ``vanishing_f`` (``None`` where no pair is trusted), ``lines_lam`` (``None`` where the view
    has too few curves), ``n_curves``, ``weight`` (the lines' in ``lam``; 0 where not fused)."""
    from jaxcal.calibration.lines import estimate_lambda, lam_from_k_diag

    if not (math.isfinite(f) and f > 0):
        raise ValueError(f"f must be a positive finite focal length, got {f}")
    height, width = image.shape[:2]
    try:
        lines = estimate_lambda(image, centre=(cx * width, cy * height), f=f, vanishing_points=True)
    except ValueError:  # too few curves: nothing to fuse
        lines = {"lam": None, "n_curves": 0, "vanishing_pairs": []}
    pair = trusted_vanishing_focal(lines["vanishing_pairs"])
    fused_f, network_lam, lines_lam = float(f), float(lam), lines["lam"]
    if pair is not None:
        fused_f = pair["f"]
        network_lam *= (fused_f / f) ** 2  # the same distortion in image units
        lines_lam = lam_from_k_diag(lines["k_diag"], fused_f, (height, width))
    fused, weight = fuse_lam(
        network_lam, lines_lam, lines["n_curves"], network_spread=network_spread, table=table
    )
    return {
        "f": fused_f,
        "lam": fused,
        "network_f": float(f),
        "network_lam": float(lam),
        "vanishing_f": None if pair is None else pair["f"],
        "lines_lam": lines_lam,
        "n_curves": int(lines["n_curves"]),
        "weight": weight,
    }


# ---- where the evidence disagrees ---------------------------------------------------------

# From this many straight curves the lines read lam about as well as the network
# (LINES_LOG_SPREAD): a reading of theirs against the network's is then a real disagreement.
AGREEING_CURVES = 20
# Below this many curves the lines' spread is ten times the network's: they cannot check it.
CHECKING_CURVES = 12
# A |lam| from here on bends the image's corners by many pixels: a correction worth checking.
STRONG_LAM = 0.5


def spread_warnings(record: dict, limit: float = RELIABLE_F_INTERVAL) -> list[str]:
    """One-line warnings where a record's own uncertainty (``interval90``, a network with spread
    heads) says its ``f`` is unreliable: a 90 % interval wider than ``limit`` of ``f``."""
    half, f = (record.get("interval90") or {}).get("f"), record.get("f")
    if half is None or f is None:
        return []
    relative = half / f
    if relative <= limit:
        return []
    return [
        f"f {f:.3f} is uncertain: its 90 % interval is +-{100 * relative:.0f} % (the network's "
        "own spread); a view with straight lines at a slant, a video (--sequence) or a known "
        "focal length will fix it better"
    ]


def fused_std(
    record: dict,
    fusion: dict,
    network_spread: float,
    lam_shape: float = 1.0,
    table=LINES_LOG_SPREAD,
) -> tuple[dict, dict] | None:
    """The fused record's ``(std, interval90)`` from the network's (``record``): ``f`` unknown
    where vanishing points replaced it; ``lam`` from the inverse-variance mix of the network's
    and the lines' log spreads, back in ``lam``'s units with the network's shape of ``lam``
    (:mod:`jaxcal.calibration.uncertainty`)."""
    from jaxcal.calibration.uncertainty import LN2, half_width, standard_deviation

    std, interval = record.get("std"), record.get("interval90")
    if std is None or interval is None:
        return None
    std, interval = dict(std), dict(interval)
    if fusion["vanishing_f"] is not None:
        std["f"] = interval["f"] = None
    lam = fusion["lam"]
    if fusion["weight"] > 0 and lam:
        lines = lines_log_spread(fusion["n_curves"], table)
        log_spread = network_spread * lines / math.hypot(network_spread, lines)
        scale = log_spread * abs(lam) / LN2
        std["lam"] = float(standard_deviation(scale, lam_shape))
        interval["lam"] = float(half_width(scale, 0.9, lam_shape))
    return std, interval


def evidence_warnings(record: dict, lam_range: tuple[float, float] = (-1.0, 0.0)) -> list[str]:
    """One-line warnings where a fused ``record`` (``calibrate``'s, with its ``fusion``) rests on
    evidence that disagrees or is thin; ``[]`` where it does not.

    The policy they explain (:func:`fuse_lam`): ``lam`` is the inverse-variance mix of the
    network and the plumb lines where both read barrel distortion; otherwise the network's,
    since the lines' failure mode is a few bent curves straightened the wrong way. The warnings
    say when that choice was made against strong lines, when ``lam`` lies outside the network's
    trained ``lam_range``, and when a strong correction has too few curves to check it."""
    fusion = record.get("fusion") or {}
    lam, n_curves = record.get("lam"), int(fusion.get("n_curves", 0))
    lines_lam, network_lam = fusion.get("lines_lam"), fusion.get("network_lam")
    warnings = []
    if (
        lines_lam is not None
        and network_lam is not None
        and n_curves >= AGREEING_CURVES
        and (lines_lam >= 0) != (network_lam >= 0)
    ):
        warnings.append(
            f"the plumb lines ({n_curves} straight curves) read lam {lines_lam:+.3f}, the "
            f"network {network_lam:+.3f}: the network's kept (the lines are fused only where "
            "both read barrel distortion)"
        )
    if lam is not None and not lam_range[0] <= lam <= lam_range[1]:
        warnings.append(
            f"lam {lam:+.3f} is outside the network's trained range [{lam_range[0]:g}, "
            f"{lam_range[1]:g}]"
        )
    if lam is not None and abs(lam) >= STRONG_LAM and n_curves < CHECKING_CURVES:
        warnings.append(
            f"lam {lam:+.3f} is a strong correction with only {n_curves} straight curves to "
            "check it: it rests on the network alone"
        )
    return warnings + spread_warnings(record)
