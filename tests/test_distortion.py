"""The division model on points: numpy references, round trips, identity, gradients, validity."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.geometry.distortion import (
    distort,
    max_valid_undistorted_radius,
    undistort,
    undistort_with_valid,
)


def _numpy_distort(s_u, lam):
    """Independent reference: solve lam r_u r_d^2 - r_d + r_u = 0 per point with np.roots."""
    s_u = np.asarray(s_u, np.float64)
    out = np.empty_like(s_u)
    for i, point in enumerate(s_u):
        r_u = np.linalg.norm(point)
        if r_u == 0 or lam == 0:
            out[i] = point
            continue
        roots = np.roots([lam * r_u, -1.0, r_u])
        real = roots[np.abs(roots.imag) < 1e-12].real
        r_d = real[np.argmin(np.abs(real - r_u))]  # the root that tends to r_u as lam -> 0
        out[i] = point * r_d / r_u
    return out


def _points(rng, n=200, scale=1.2):
    return rng.uniform(-scale, scale, size=(n, 2)).astype(np.float32)


@pytest.mark.parametrize("lam", [-1.0, -0.39, -0.05, 0.2])
def test_undistort_matches_numpy_formula(rng, lam):
    s_d = _points(rng, scale=0.6)
    expected = s_d / (1.0 + lam * np.sum(s_d.astype(np.float64) ** 2, axis=1, keepdims=True))
    np.testing.assert_allclose(undistort(s_d, lam), expected, rtol=2e-6, atol=1e-7)


@pytest.mark.parametrize("lam", [-1.0, -0.39, -1e-4, 0.15])
def test_distort_matches_polynomial_root(rng, lam):
    s_u = _points(rng, scale=0.8)
    s_d, valid = distort(s_u, lam)
    assert bool(np.all(valid))  # 1 - 4 lam r^2 >= 0 here: lam <= 0, or r^2 <= 1.28 < 1/(4 lam)
    np.testing.assert_allclose(s_d, _numpy_distort(s_u, lam), rtol=2e-6, atol=1e-7)


@pytest.mark.parametrize("lam", [-1.0, -0.5, -1e-3, 0.0, 0.15])
def test_round_trip_float32_relative_1e6(rng, lam):
    # Inside the valid domain of both directions: pincushion below its radius, barrel before its
    # pole at r_d^2 = 1/|lam|.
    s_u = _points(rng, n=2000, scale=0.8)
    s_d, valid = distort(s_u, lam)
    back, back_valid = undistort_with_valid(s_d, lam)
    assert bool(np.all(valid & back_valid))
    error = np.linalg.norm(np.asarray(back) - s_u, axis=1) / np.maximum(
        np.linalg.norm(s_u, axis=1), 1e-3
    )
    assert error.max() <= 1e-6


def test_lam_zero_is_exact_identity(rng):
    points = _points(rng, scale=3.0)
    s_d, valid = distort(points, 0.0)
    assert bool(np.all(valid))
    np.testing.assert_array_equal(np.asarray(s_d), points)
    np.testing.assert_array_equal(np.asarray(undistort(points, 0.0)), points)


def test_batched_lam_broadcasts_over_leading_dims(rng):
    s_u = _points(rng, n=12).reshape(3, 4, 2)
    lams = jnp.array([-0.9, -0.2, 0.0])
    batched, _ = distort(s_u, lams[:, None])
    for i, lam in enumerate(np.asarray(lams)):
        np.testing.assert_allclose(batched[i], distort(s_u[i], lam)[0], rtol=1e-6)


def test_pincushion_beyond_valid_radius_is_flagged_and_finite():
    lam = 0.5
    radius = float(max_valid_undistorted_radius(lam))
    assert radius == pytest.approx(1.0 / (2.0 * np.sqrt(lam)))
    s_u = jnp.array([[0.5 * radius, 0.0], [radius * 0.999, 0.0], [radius * 1.5, 0.0]])
    s_d, valid = distort(s_u, lam)
    np.testing.assert_array_equal(np.asarray(valid), [True, True, False])
    assert bool(jnp.all(jnp.isfinite(s_d)))


def test_barrel_pole_is_flagged_and_finite():
    lam = -0.5
    s_d = jnp.array([[0.5, 0.0], [np.sqrt(2.0), 0.0], [2.0, 0.0]])  # the pole is at r_d = sqrt 2
    s_u, valid = undistort_with_valid(s_d, lam)
    np.testing.assert_array_equal(np.asarray(valid), [True, False, False])
    assert bool(jnp.all(jnp.isfinite(s_u)))


def _distorted_radius_sum(lam, s_u):
    s_d, _ = distort(s_u, lam)
    return jnp.sum(s_d)


@pytest.mark.parametrize("lam", [0.0, -0.4, 0.5])
def test_gradients_finite_everywhere_and_match_finite_differences(lam):
    # Points inside and (for lam = 0.5, whose valid radius is 0.707) outside the valid domain.
    s_u = jnp.array([[0.1, 0.2], [0.5, -0.4], [1.5, 0.3]], jnp.float32)
    grad_lam, grad_points = jax.grad(_distorted_radius_sum, argnums=(0, 1))(jnp.float32(lam), s_u)
    assert bool(jnp.isfinite(grad_lam)) and bool(jnp.all(jnp.isfinite(grad_points)))
    inside = s_u[:2] if lam > 0 else s_u
    analytic = jax.grad(_distorted_radius_sum)(jnp.float32(lam), inside)
    eps = 1e-3
    numeric = (
        _distorted_radius_sum(lam + eps, inside) - _distorted_radius_sum(lam - eps, inside)
    ) / (2 * eps)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-2, atol=1e-4)


def test_undistort_gradient_finite_at_pole():
    s_d = jnp.array([[np.sqrt(2.0), 0.0]], jnp.float32)
    grad = jax.grad(lambda lam: jnp.sum(undistort(s_d, lam)))(jnp.float32(-0.5))
    assert bool(jnp.isfinite(grad))


def test_jit_equals_eager(rng):
    s_u = _points(rng)
    eager = distort(s_u, -0.3)[0]
    compiled = jax.jit(distort)(s_u, -0.3)[0]
    np.testing.assert_allclose(compiled, eager, rtol=1e-6, atol=1e-7)
