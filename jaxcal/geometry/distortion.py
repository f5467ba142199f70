"""One-parameter division-model radial distortion on the normalized image plane.

Conventions (see DESIGN.md): points are ``(..., 2)`` arrays ``s = ((x - cx_px) / f_px,
(y - cy_px) / f_px)``; ``lam`` broadcasts against the leading dimensions of the points; ``lam < 0``
is barrel distortion.

- undistortion (direct):     ``s_u = s_d / (1 + lam |s_d|^2)``
- distortion (closed form):  ``s_d = 2 s_u / (1 + sqrt(1 - 4 lam |s_u|^2))``

The closed form is the stable root of ``lam r_u r_d^2 - r_d + r_u = 0``: it never divides by
``lam``, so it is exact at ``lam = 0`` and keeps full float32 precision for small ``lam``.

Every function here is pure ``jnp`` on any batch shape; gradients are finite everywhere (the
square root and the division are guarded with the double-``where`` pattern), including at
``lam = 0`` and outside the valid domain, where the returned values are finite but flagged by
``valid``.
"""

from __future__ import annotations

import jax.numpy as jnp

# Below this the direct undistortion's denominator is treated as a pole: for lam < 0 the ray of a
# distorted point at r_d^2 >= 1/|lam| lies at or behind the image plane.
MIN_DENOMINATOR = 1e-6
# The square root's derivative is infinite at 0; clamping keeps gradients finite at the boundary.
MIN_DISCRIMINANT = 1e-12


def _squared_radius(s: jnp.ndarray) -> jnp.ndarray:
    return jnp.sum(s * s, axis=-1)


def undistortion_denominator(s_d: jnp.ndarray, lam) -> jnp.ndarray:
    """``1 + lam |s_d|^2`` with shape ``s_d.shape[:-1]``: the distorted point's ray is in front
    of the camera iff it is positive."""
    s_d = jnp.asarray(s_d)
    return 1.0 + jnp.asarray(lam, dtype=s_d.dtype) * _squared_radius(s_d)


def undistort_with_valid(s_d: jnp.ndarray, lam) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Distorted -> undistorted normalized points, and where that is defined.

    Args:
      s_d: ``(..., 2)`` distorted normalized points.
      lam: distortion parameter, a scalar or an array broadcasting against ``s_d.shape[:-1]``.

    Returns:
      ``(s_u, valid)``: ``s_u`` is ``(..., 2)``; ``valid`` is ``False`` where
      ``1 + lam |s_d|^2 <= 1e-6`` (a pole for barrel distortion), where ``s_u`` is finite but
      meaningless.
    """
    s_d = jnp.asarray(s_d)
    denominator = undistortion_denominator(s_d, lam)
    valid = denominator > MIN_DENOMINATOR
    safe = jnp.where(valid, denominator, 1.0)
    return s_d / safe[..., None], valid


def undistort(s_d: jnp.ndarray, lam) -> jnp.ndarray:
    """Distorted -> undistorted normalized points, ``s_u = s_d / (1 + lam |s_d|^2)``.

    Shapes as in :func:`undistort_with_valid`, whose mask this drops.
    """
    return undistort_with_valid(s_d, lam)[0]


def distort(s_u: jnp.ndarray, lam) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Undistorted -> distorted normalized points by the closed-form stable root.

    Args:
      s_u: ``(..., 2)`` undistorted normalized points.
      lam: scalar or array broadcasting against ``s_u.shape[:-1]``.

    Returns:
      ``(s_d, valid)``. ``valid`` is ``1 - 4 lam |s_u|^2 >= 0`` (always true for ``lam <= 0``);
      where it is false (pincushion beyond its valid radius) ``s_d`` is the finite point on the
      boundary circle in the same direction, ``2 s_u``.
    """
    s_u = jnp.asarray(s_u)
    lam_b = jnp.asarray(lam, dtype=s_u.dtype)
    discriminant = 1.0 - 4.0 * lam_b * _squared_radius(s_u)
    valid = discriminant >= 0.0
    safe = jnp.where(valid, jnp.maximum(discriminant, MIN_DISCRIMINANT), 1.0)
    root = jnp.where(valid, jnp.sqrt(safe), 0.0)
    return 2.0 * s_u / (1.0 + root)[..., None], valid


def max_valid_undistorted_radius(lam) -> jnp.ndarray:
    """Largest ``|s_u|`` with a real distorted image: ``1 / (2 sqrt(lam))`` for ``lam > 0``,
    infinity for ``lam <= 0``."""
    lam = jnp.asarray(lam, dtype=jnp.float32)
    positive = lam > 0
    safe = jnp.where(positive, lam, 1.0)
    return jnp.where(positive, 0.5 / jnp.sqrt(safe), jnp.inf)
