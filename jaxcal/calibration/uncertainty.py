"""The error law behind a network's spread heads: intervals and standard deviations from scales.

A spread head gives each parameter a scale ``s``, multiplied by a temperature measured on
validation sets so that the median absolute error is ``s ln 2``. The absolute error follows a
Weibull law of shape ``k`` (also measured on validation sets, per parameter):
``P(|e| > x) = exp(-(x / beta) ** k)`` with ``beta = s ln 2 / (ln 2) ** (1 / k)``, so that the
median stays ``s ln 2`` whatever ``k``. ``k = 1`` is the Laplace law the heads are trained with;
``k > 1`` is a lighter tail (``k = 2``: a Rayleigh law), ``k < 1`` a heavier one. Two numbers per
parameter thus place both the 50 % and the 90 % interval.
"""

from __future__ import annotations

import math

import numpy as np

LN2 = math.log(2.0)
# Shapes outside this range are not a tail the validation sets can measure.
SHAPE_RANGE = (0.5, 4.0)


def half_width(scale, p: float, shape: float = 1.0):
    """Half-width of the central ``p`` interval of an error of ``scale`` and ``shape``
    (``scale ln(1 / (1 - p))`` for the Laplace law, ``shape = 1``)."""
    return scale * LN2 * (math.log(1.0 / (1.0 - p)) / LN2) ** (1.0 / shape)


def standard_deviation(scale, shape: float = 1.0):
    """Standard deviation of a symmetric error of ``scale`` and ``shape`` (``sqrt(2) scale``
    for the Laplace law)."""
    return scale * LN2 ** (1.0 - 1.0 / shape) * math.sqrt(math.gamma(1.0 + 2.0 / shape))


def scale_from_std(std, shape: float = 1.0):
    """The scale whose :func:`standard_deviation` is ``std``."""
    return std / standard_deviation(1.0, shape)


def fit_temperature(errors: np.ndarray, scales: np.ndarray) -> float:
    """The factor on ``scales`` that puts the median of ``|errors| / scales`` at ``ln 2``."""
    return float(np.median(np.abs(errors) / scales) / LN2)


def fit_shape(errors: np.ndarray, scales: np.ndarray) -> float:
    """The shape whose 90 % interval covers 90 % of ``errors`` for scales already calibrated
    by :func:`fit_temperature`: from the ratio of the 90th to the 50th percentile of
    ``|errors| / scales``, held within :data:`SHAPE_RANGE`."""
    q50, q90 = np.quantile(np.abs(errors) / scales, [0.5, 0.9])
    if not (q50 > 0 and q90 > q50):
        return 1.0
    shape = math.log(math.log(10.0) / LN2) / math.log(q90 / q50)
    return float(min(SHAPE_RANGE[1], max(SHAPE_RANGE[0], shape)))
