"""The spread heads' error law (jaxcal.calibration.uncertainty) against samples drawn from it."""

import math

import numpy as np
import pytest

from jaxcal.calibration import uncertainty


def _signed_weibull(rng, scale, shape, n):
    # |e| ~ Weibull(shape) with the median scale ln 2, a random sign.
    beta = scale * uncertainty.LN2 / uncertainty.LN2 ** (1.0 / shape)
    return beta * rng.weibull(shape, n) * rng.choice([-1.0, 1.0], n)


@pytest.mark.parametrize("shape", [0.7, 1.0, 2.0, 3.0])
def test_intervals_and_std_match_samples_of_the_law(shape):
    rng = np.random.default_rng(0)
    errors = _signed_weibull(rng, 0.1, shape, 200_000)
    assert np.median(np.abs(errors)) == pytest.approx(0.1 * math.log(2), rel=0.01)
    for p in (0.5, 0.68, 0.9, 0.95):
        inside = np.mean(np.abs(errors) <= uncertainty.half_width(0.1, p, shape))
        assert inside == pytest.approx(p, abs=0.005)
    assert uncertainty.standard_deviation(0.1, shape) == pytest.approx(np.std(errors), rel=0.02)
    assert uncertainty.scale_from_std(uncertainty.standard_deviation(0.1, shape), shape) == (
        pytest.approx(0.1)
    )
    fitted = uncertainty.fit_shape(errors, np.full_like(errors, 0.1))
    assert fitted == pytest.approx(shape, rel=0.03)


def test_the_laplace_law_is_shape_one():
    assert uncertainty.half_width(1.0, 0.9) == pytest.approx(math.log(10))
    assert uncertainty.standard_deviation(1.0) == pytest.approx(math.sqrt(2))
    rng = np.random.default_rng(1)
    errors = rng.laplace(0.0, 0.2, 100_000)
    assert uncertainty.fit_temperature(errors, np.full_like(errors, 0.1)) == pytest.approx(
        2.0, rel=0.02
    )


def test_fit_shape_stays_in_range_for_degenerate_errors():
    scales = np.ones(100)
    assert uncertainty.fit_shape(np.zeros(100), scales) == 1.0
    assert uncertainty.fit_shape(np.ones(100), scales) == 1.0  # no tail at all
    two_values = np.r_[np.full(50, 0.69), np.full(50, 100.0)]
    assert uncertainty.SHAPE_RANGE[0] <= uncertainty.fit_shape(two_values, scales) <= 4.0
