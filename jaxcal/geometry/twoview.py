"""Two-view geometry with unknown radial distortion: the 9-point solver, RANSAC, relative pose.

Conventions (DESIGN.md): points are ``(N, 2)`` arrays on the normalized *distorted* plane,
``s_d = ((x - cx_px) / f_px, (y - cy_px) / f_px)``, with ``f`` and ``c`` known; both views share
one division-model ``lam``. The undistorted ray of ``s_d`` is the lifted point

    q = (x_d, y_d, 1 + lam |s_d|^2)          (s_u = s_d / (1 + lam |s_d|^2),
    jaxcal.geometry.distortion)

(the paper's Eq. 3, its epipolar constraint, prints ``x_d^2, y_d^2`` in the first two slots: a
typo). A point ``X1`` in camera 1 is ``X2 = R X1 + t`` in camera 2, ``E = [t]_x R`` and
``q2^T E q1 = 0``. Pure forward motion is ``R = I``, ``t`` along the optical axis: then
``q2^T E q1 = x1 y2 - y1 x2`` does not involve ``lam`` at all, which is the degeneracy of the
paper's Section III.

Distances are on the normalized distorted plane; multiply by ``f_px`` for pixels.

Everything here is host-side numpy/scipy in float64: no part of it runs under ``jit``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import scipy.linalg
import scipy.optimize
from scipy.spatial.transform import Rotation

MINIMAL_SAMPLE = 9
# Eigenvalues whose imaginary part is below this (relative) are treated as real roots that the
# eigensolver split into a complex pair; the polish and the residual check below decide.
_IMAG_TOLERANCE = 1e-6
# A root is kept when the smallest singular value of D(lam) is this small relative to the largest.
_ROOT_TOLERANCE = 1e-9


# ---- the division model on the normalized plane, float64 ------------------------------------


def _points(x, name: str, min_rows: int = 1) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 2 or x.shape[0] < min_rows:
        raise ValueError(f"{name}: expected (N >= {min_rows}, 2) points, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name}: points must be finite")
    return x


def _pair(x1, x2, min_rows: int) -> tuple[np.ndarray, np.ndarray]:
    x1, x2 = _points(x1, "x1", min_rows), _points(x2, "x2", min_rows)
    if x1.shape != x2.shape:
        raise ValueError(f"x1 and x2 must match, got shapes {x1.shape} and {x2.shape}")
    return x1, x2


def undistortion_factor(s_d: np.ndarray, lam) -> np.ndarray:
    """The paper's ``f(s_d; lam) = 1 / (1 + lam |s_d|^2)``, ``(N,)``: ``s_u = f s_d``."""
    return 1.0 / (1.0 + lam * np.sum(np.square(s_d), axis=-1))


def lift(s_d: np.ndarray, lam) -> np.ndarray:
    """Distorted points ``(..., 2)`` -> undistorted rays ``(..., 3)``, ``(x, y, 1 + lam r^2)``.

    ``lam`` broadcasts against ``s_d.shape[:-1]`` (``(k, 1)`` against ``(N, 2)`` points lifts
    them with ``k`` distortions at once: ``(k, N, 3)``)."""
    s_d = np.asarray(s_d, dtype=np.float64)
    third = 1.0 + np.asarray(lam, dtype=np.float64) * np.sum(np.square(s_d), axis=-1)
    planar = np.broadcast_to(s_d, third.shape + (2,))
    return np.concatenate([planar, third[..., None]], axis=-1)


def undistort_points(s_d: np.ndarray, lam) -> np.ndarray:
    """``s_u = s_d / (1 + lam |s_d|^2)`` in float64, ``(N, 2)``."""
    return s_d * undistortion_factor(s_d, lam)[..., None]


def distort_points(s_u: np.ndarray, lam) -> tuple[np.ndarray, np.ndarray]:
    """Closed-form distortion ``s_d = 2 s_u / (1 + sqrt(1 - 4 lam |s_u|^2))`` in float64.

    Returns ``(s_d (N, 2), valid (N,))``; ``valid`` is ``False`` where the discriminant is
    negative (no real distorted point), and there ``s_d`` is ``2 s_u``."""
    discriminant = 1.0 - 4.0 * lam * np.sum(np.square(s_u), axis=-1)
    valid = discriminant >= 0.0
    root = np.sqrt(np.where(valid, discriminant, 0.0))
    return 2.0 * s_u / (1.0 + root)[..., None], valid


# ---- Fitzgibbon's 9-point problem ----------------------------------------------------------


def epipolar_design(x1: np.ndarray, x2: np.ndarray):
    """Rows ``(d1, d2, d3)``, each ``(N, 9)``, with ``q2^T F q1 = (d1 + lam d2 + lam^2 d3) . f``.

    ``f`` is ``F`` flattened row-major, ``x1`` and ``x2`` ``(N, 2)`` distorted points."""
    x, y = x1[:, 0], x1[:, 1]
    xp, yp = x2[:, 0], x2[:, 1]
    r2, rp2 = x * x + y * y, xp * xp + yp * yp
    zero, one = np.zeros_like(x), np.ones_like(x)
    d1 = np.stack([xp * x, xp * y, xp, yp * x, yp * y, yp, x, y, one], axis=1)
    d2 = np.stack([zero, zero, xp * r2, zero, zero, yp * r2, x * rp2, y * rp2, r2 + rp2], axis=1)
    d3 = np.zeros_like(d1)
    d3[:, 8] = r2 * rp2
    return d1, d2, d3


def design_matrix(x1: np.ndarray, x2: np.ndarray, lam: float) -> np.ndarray:
    """``D(lam) = D1 + lam D2 + lam^2 D3``, ``(N, 9)``: its null vector is ``vec(F)``."""
    d1, d2, d3 = epipolar_design(x1, x2)
    return d1 + lam * d2 + lam * lam * d3


def pencil_spectrum(x1, x2, lams) -> np.ndarray:
    """Singular values of ``D(lam)`` over ``lams``, ``(L, 9)`` descending, each row divided by
    its largest: the system determines ``E`` for that ``lam`` iff the last entry is 0.

    Under general motion the last one vanishes only at the roots (the true ``lam`` among them);
    under pure forward motion it vanishes for every ``lam``."""
    x1, x2 = _pair(x1, x2, MINIMAL_SAMPLE)
    d1, d2, d3 = epipolar_design(x1, x2)
    rows = []
    for lam in np.asarray(lams, dtype=np.float64).ravel():
        singular = np.linalg.svd(d1 + lam * d2 + lam * lam * d3, compute_uv=False)
        rows.append(singular / singular[0])
    return np.array(rows)


def pencil_determinant(x1, x2, lams) -> np.ndarray:
    """``|det D(lam)|`` of 9 matches over ``lams``, ``(L,)``, divided by the product of the row
    norms (Hadamard's bound), so 1 is an orthogonal system and 0 a singular one."""
    x1, x2 = _pair(x1, x2, MINIMAL_SAMPLE)
    if x1.shape[0] != MINIMAL_SAMPLE:
        raise ValueError(f"pencil_determinant needs exactly 9 matches, got {x1.shape[0]}")
    d1, d2, d3 = epipolar_design(x1, x2)
    values = []
    for lam in np.asarray(lams, dtype=np.float64).ravel():
        D = d1 + lam * d2 + lam * lam * d3
        values.append(abs(np.linalg.det(D)) / np.prod(np.linalg.norm(D, axis=1)))
    return np.array(values)


def nearest_essential(F: np.ndarray) -> np.ndarray:
    """The essential matrix nearest ``F`` (Frobenius), singular values ``(1, 1, 0) / sqrt 2``."""
    U, _, Vt = np.linalg.svd(F)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Vt / np.sqrt(2.0)


def _polish_root(d1, d2, d3, lam: float, steps: int = 3):
    """Newton on the pencil's smallest singular triplet: ``lam -= w^T D v / w^T D' v``.

    The eigensolver's roots carry rounding from the 18x18 linearization; two steps bring them to
    the accuracy of the 9x9 system itself. Returns ``(lam, null vector (9,), relative sigma)``."""
    best = None
    for _ in range(steps + 1):
        U, S, Vt = np.linalg.svd(d1 + lam * d2 + lam * lam * d3)
        relative = S[-1] / S[0]
        if best is None or relative < best[2]:
            best = (lam, Vt[-1], relative)
        slope = U[:, -1] @ (d2 + 2.0 * lam * d3) @ Vt[-1]
        if relative == 0.0 or slope == 0.0:
            break
        lam = lam - S[-1] / slope
    return best


def radial_essential_9pt(x1, x2) -> tuple[np.ndarray, np.ndarray]:
    """Every real ``(E, lam)`` with ``q2^T E q1 = 0`` for 9 matches (Fitzgibbon 2001, one ``lam``).

    ``(D1 + lam D2 + lam^2 D3) vec(E) = 0`` is a quadratic eigenvalue problem; it is linearized
    as the 18x18 pencil ``[[0, I], [-D1, -D2]] z = lam [[I, 0], [0, D3]] z`` and solved by QZ,
    so the singular ``D3`` (rank 1) only adds infinite eigenvalues. ``det D(lam)`` has degree 6:
    at most 6 finite roots. Each real root is polished by Newton steps on the 9x9 system and
    kept if ``D(lam)`` is singular to ``1e-9`` relative; ``E`` is its null vector projected onto
    the essential matrices.

    Args:
      x1, x2: ``(9, 2)`` matching distorted normalized points in views 1 and 2.

    Returns:
      ``(Es (k, 3, 3), lams (k,))``, ``0 <= k <= 6``, sorted by ``lam``. Under pure forward
      motion ``D(lam)`` is singular for *every* ``lam``: the pencil is singular and the ``lams``
      returned are arbitrary (see :func:`pencil_spectrum`).
    """
    x1, x2 = _pair(x1, x2, MINIMAL_SAMPLE)
    if x1.shape[0] != MINIMAL_SAMPLE:
        raise ValueError(f"radial_essential_9pt needs exactly 9 matches, got {x1.shape[0]}")
    d1, d2, d3 = epipolar_design(x1, x2)
    identity, zero = np.eye(9), np.zeros((9, 9))
    a = np.block([[zero, identity], [-d1, -d2]])
    b = np.block([[identity, zero], [zero, d3]])
    alpha, beta = scipy.linalg.eig(a, b, right=False, homogeneous_eigvals=True)
    finite = np.abs(beta) > 1e-12 * np.abs(alpha)
    roots = alpha[finite] / beta[finite]
    real = np.abs(roots.imag) <= _IMAG_TOLERANCE * np.maximum(1.0, np.abs(roots.real))
    lams, Es = [], []
    for root in np.sort(roots[real].real):
        lam, null_vector, relative = _polish_root(d1, d2, d3, float(root))
        if relative > _ROOT_TOLERANCE or any(abs(lam - kept) < 1e-10 for kept in lams):
            continue
        lams.append(lam)
        Es.append(nearest_essential(null_vector.reshape(3, 3)))
    if not lams:
        return np.zeros((0, 3, 3)), np.zeros((0,))
    order = np.argsort(lams)
    return np.array(Es)[order], np.array(lams)[order]


# ---- distortion-aware error ----------------------------------------------------------------


def signed_sampson(E: np.ndarray, lam, x1, x2) -> np.ndarray:
    """:func:`sampson_distance` with the sign of the epipolar residual: smooth in ``E`` and
    ``lam`` (what least squares differentiates). Same shapes."""
    batched = np.ndim(E) == 3
    Es = np.asarray(E, dtype=np.float64).reshape(-1, 3, 3)
    lams = np.broadcast_to(np.asarray(lam, dtype=np.float64).ravel(), (Es.shape[0],))
    q1 = lift(x1, lams[:, None])  # (k, N, 3)
    q2 = lift(x2, lams[:, None])
    line2 = np.einsum("kij,knj->kni", Es, q1)  # E q1: the epipolar curve's coefficients in view 2
    line1 = np.einsum("kji,knj->kni", Es, q2)  # E^T q2
    residual = np.sum(q2 * line2, axis=-1)
    slope_lam = 2.0 * lams[:, None]
    gradient_sq = (
        np.square(line1[..., 0] + slope_lam * x1[:, 0] * line1[..., 2])
        + np.square(line1[..., 1] + slope_lam * x1[:, 1] * line1[..., 2])
        + np.square(line2[..., 0] + slope_lam * x2[:, 0] * line2[..., 2])
        + np.square(line2[..., 1] + slope_lam * x2[:, 1] * line2[..., 2])
    )
    distance = residual / np.sqrt(np.maximum(gradient_sq, 1e-300))
    return distance if batched else distance[0]


def sampson_distance(E: np.ndarray, lam, x1, x2) -> np.ndarray:
    """First-order geometric distance of each match to ``q2^T E q1 = 0`` on the distorted plane.

    The epipolar constraint ``c(s_d1, s_d2) = lift(s_d2)^T E lift(s_d1)`` is differentiated with
    respect to the four *distorted* coordinates (``d lift / dx = (1, 0, 2 lam x)``), so the
    distance is measured where the image noise is, not on the undistorted plane where the
    periphery of a barrel image is stretched: ``|c| / |grad c|``.

    Args:
      E: ``(3, 3)`` or ``(k, 3, 3)``; lam: scalar or ``(k,)``; x1, x2: ``(N, 2)``.

    Returns:
      ``(N,)``, or ``(k, N)`` for batched models, in normalized units (times ``f_px``: pixels).
    """
    return np.abs(signed_sampson(E, lam, x1, x2))


# ---- relative pose ---------------------------------------------------------------------------


def skew(v: np.ndarray) -> np.ndarray:
    """``[v]_x (..., 3, 3)`` of ``v (..., 3)``, with ``[v]_x w = v x w``."""
    v = np.asarray(v, dtype=np.float64)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    rows = [np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)]
    return np.stack(rows, -2)


def essential_from_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``E = [t]_x R``, scaled to unit Frobenius norm."""
    E = skew(np.asarray(t, dtype=np.float64)) @ R
    return E / np.linalg.norm(E)


def pose_candidates(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The four ``(R, t)`` with ``[t]_x R ∝ E``: ``Rs (4, 3, 3)``, unit ``ts (4, 3)``."""
    U, _, Vt = np.linalg.svd(E)
    U = U * np.sign(np.linalg.det(U))
    Vt = Vt * np.sign(np.linalg.det(Vt))
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rotations = [U @ W @ Vt, U @ W.T @ Vt]
    t = U[:, 2]
    Rs = np.array([rotations[0], rotations[0], rotations[1], rotations[1]])
    return Rs, np.array([t, -t, t, -t])


def triangulate_depths(R, t, u1, u2) -> tuple[np.ndarray, np.ndarray]:
    """Depths ``(z1, z2)``, ``(N,)`` each, of the closest points of the rays ``z1 u1`` (view 1)
    and ``z2 u2`` (view 2) with ``X2 = R X1 + t``; ``u`` are ``(N, 3)`` rays with third
    component 1 (undistorted points), so ``z`` is the depth along the optical axis.

    Rays that are parallel (points at infinity, or on the epipole) get depth 0 in both views."""
    a = u1 @ R.T  # R u1, the view-1 ray in view-2 coordinates
    b = u2
    aa, bb, ab = np.sum(a * a, 1), np.sum(b * b, 1), np.sum(a * b, 1)
    at, bt = a @ t, b @ t
    determinant = aa * bb - ab * ab
    ok = determinant > 1e-12 * aa * bb
    safe = np.where(ok, determinant, 1.0)
    # Least squares for z1 a - z2 b = -t through its 2x2 normal equations.
    z1 = np.where(ok, (-at * bb + ab * bt) / safe, 0.0)
    z2 = np.where(ok, (aa * bt - ab * at) / safe, 0.0)
    return z1, z2


def relative_pose(E: np.ndarray, lam: float, x1, x2):
    """``(R, t, in_front)`` from ``E``: of the four decompositions, the one that puts most
    triangulated matches in front of both cameras (cheirality), triangulating the *undistorted*
    points ``s_d / (1 + lam r_d^2)``.

    Args:
      E: ``(3, 3)``; lam: the distortion that goes with it; x1, x2: ``(N, 2)`` distorted points
        (inliers).

    Returns:
      ``R (3, 3)``, unit ``t (3,)`` with ``X2 = R X1 + t``, ``in_front (N,)`` bool.
    """
    x1, x2 = _pair(x1, x2, 0)
    u1 = np.concatenate([undistort_points(x1, lam), np.ones((len(x1), 1))], axis=1)
    u2 = np.concatenate([undistort_points(x2, lam), np.ones((len(x2), 1))], axis=1)
    best = None
    for R, t in zip(*pose_candidates(E), strict=True):
        z1, z2 = triangulate_depths(R, t, u1, u2)
        in_front = (z1 > 0) & (z2 > 0)
        if best is None or in_front.sum() > best[2].sum():
            best = (R, t, in_front)
    return best


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    """Angle of ``R_est R_true^T`` in degrees."""
    cosine = 0.5 * (np.trace(R_est @ R_true.T) - 1.0)
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def translation_error_deg(t_est: np.ndarray, t_true: np.ndarray) -> float:
    """Angle between the translation directions in degrees (the scale of two views is unknown)."""
    cosine = t_est @ t_true / (np.linalg.norm(t_est) * np.linalg.norm(t_true))
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


# ---- RANSAC ----------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class RansacOptions:
    """RANSAC around :func:`radial_essential_9pt`.

    ``threshold`` is the distortion-aware Sampson distance (:func:`sampson_distance`) on the
    normalized distorted plane: ``2e-3`` is 1.4 px at ``f_px = 700``. Minimal solutions with
    ``lam`` outside ``lam_range`` are discarded, as the paper keeps ``[-1, 0]``. Models are
    scored by MSAC (truncated squared distance). ``refine`` optimizes each new best model over
    ``(R, t, lam)`` (``lam`` bounded to ``lam_range``; LO-RANSAC)."""

    threshold: float = 2e-3
    lam_range: tuple[float, float] = (-1.0, 0.0)
    confidence: float = 0.999
    max_iterations: int = 1000
    min_iterations: int = 30
    refine: bool = True


@dataclasses.dataclass(frozen=True)
class TwoViewEstimate:
    """The result of :func:`ransac_radial_essential`.

    ``E (3, 3)``, ``lam``, ``R (3, 3)`` and unit ``t (3,)`` with ``X2 = R X1 + t``,
    ``inliers (N,)`` bool, ``errors (N,)`` Sampson distances (normalized units),
    ``minimal_lam`` the best minimal sample's ``lam`` before refinement, ``iterations`` run."""

    E: np.ndarray
    lam: float
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    errors: np.ndarray
    minimal_lam: float
    iterations: int


def _iterations_needed(inlier_ratio: float, confidence: float) -> float:
    all_inliers = inlier_ratio**MINIMAL_SAMPLE
    if all_inliers >= 1.0:
        return 0.0
    if all_inliers <= 0.0:
        return np.inf
    return np.log(1.0 - confidence) / np.log1p(-all_inliers)


def _msac_cost(errors: np.ndarray, threshold: float) -> np.ndarray:
    return np.sum(np.minimum(np.square(errors), threshold * threshold), axis=-1)


def _tangent_basis(t: np.ndarray) -> np.ndarray:
    """``(3, 2)``: two unit vectors orthogonal to ``t`` (the translation's local chart)."""
    return np.linalg.svd(t[None, :])[2][1:].T


def refine_radial_pose(
    R, t, lam, x1, x2, *, scale: float, lam_range=(-1.0, 0.0), loss: str = "arctan"
):
    """Least squares on the distortion-aware Sampson distances over ``(R, t, lam)``.

    ``R`` moves by a rotation vector, unit ``t`` in its tangent plane, ``lam`` within
    ``lam_range``. ``loss`` and ``scale`` are scipy's ``least_squares`` ``loss`` and
    ``f_scale``: the default ``"arctan"`` is quadratic below ``scale`` and bounded above it (a
    smooth MSAC), so the matches may include outliers; ``"linear"`` is plain least squares for
    inliers. Returns ``(R, t, lam)``."""
    basis = _tangent_basis(t)

    def poses(ps):
        """``(k, 6)`` parameter vectors -> rotations ``(k, 3, 3)``, unit translations ``(k, 3)``."""
        directions = t + ps[:, 3:5] @ basis.T
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        return Rotation.from_rotvec(ps[:, :3]).as_matrix() @ R, directions

    def models(ps):
        rotations, directions = poses(ps)
        return skew(directions) @ rotations, ps[:, 5]

    def residuals(p):
        return signed_sampson(*models(p[None]), x1, x2)[0]

    def jacobian(p):
        # Forward differences, every parameter in one batched evaluation.
        steps = 1e-7 * np.maximum(1.0, np.abs(p))
        # A step that would cross the lam bound goes the other way.
        steps[5] = steps[5] if p[5] + steps[5] <= lam_range[1] else -steps[5]
        perturbed = p + np.diag(steps)
        values = signed_sampson(*models(np.vstack([p[None], perturbed])), x1, x2)
        return ((values[1:] - values[0]) / steps[:, None]).T

    low, high = lam_range
    # trf needs a strictly feasible start: a lam on (or outside) a bound is nudged inside.
    span = 1e-9 * max(1.0, high - low)
    start = np.array([0.0, 0.0, 0.0, 0.0, 0.0, np.clip(lam, low + span, high - span)])
    fit = scipy.optimize.least_squares(
        residuals,
        start,
        bounds=(np.array([-np.inf] * 5 + [low]), np.array([np.inf] * 5 + [high])),
        jac=jacobian,
        loss=loss,
        f_scale=scale,
        max_nfev=200,
    )
    rotations, directions = poses(fit.x[None])
    return rotations[0], directions[0], float(fit.x[5])


def _local_optimization(E, lam, x1, x2, options: RansacOptions):
    """LO-RANSAC step: pose by cheirality on the minimal model's inliers, a robust refinement on
    all matches (their inlier set is biased towards the minimal model's error; the bounded loss
    lets the fit move to the right basin), then plain least squares on the new inliers.

    Each stage is kept only if it lowers the MSAC cost over all matches.
    Returns ``(cost, E, lam, R, t)``."""
    inliers = sampson_distance(E, lam, x1, x2) < options.threshold
    R, t, _ = relative_pose(E, lam, x1[inliers], x2[inliers])

    def scored(R, t, lam):
        E = essential_from_pose(R, t)
        return _msac_cost(sampson_distance(E, lam, x1, x2), options.threshold), E, lam, R, t

    best = scored(R, t, float(lam))
    if not options.refine:
        return best
    stages = (("arctan", slice(None)), ("linear", None))
    for loss, subset in stages:
        _, _, lam, R, t = best
        if subset is None:
            subset = sampson_distance(best[1], lam, x1, x2) < options.threshold
            if subset.sum() <= MINIMAL_SAMPLE:
                break
        refined = scored(
            *refine_radial_pose(
                R,
                t,
                lam,
                x1[subset],
                x2[subset],
                scale=options.threshold,
                lam_range=options.lam_range,
                loss=loss,
            )
        )
        if refined[0] < best[0]:
            best = refined
    return best


def ransac_radial_essential(
    seed, x1, x2, *, options: RansacOptions = RansacOptions()
) -> TwoViewEstimate | None:
    """Robust ``(E, lam, R, t)`` from ``N >= 9`` distorted matches.

    Minimal samples go through :func:`radial_essential_9pt`; solutions with ``lam`` outside
    ``options.lam_range`` are dropped; the rest are scored by MSAC on :func:`sampson_distance`.
    With ``options.refine``, each new best minimal model is locally optimized (LO-RANSAC, with
    :func:`refine_radial_pose`), so the winner is an optimized model and the adaptive stopping
    sees its inlier ratio rather than a noisy minimal model's.

    Args:
      seed: an int or a ``numpy.random.Generator`` for the minimal samples.
      x1, x2: ``(N, 2)`` matching points on the normalized distorted planes (known ``f``, ``c``).
      options: :class:`RansacOptions`.

    Returns:
      A :class:`TwoViewEstimate`, or ``None`` when no minimal sample gave a real ``lam`` inside
      ``options.lam_range``.
    """
    x1, x2 = _pair(x1, x2, MINIMAL_SAMPLE)
    low, high = options.lam_range
    if not low <= high:
        raise ValueError(f"lam_range must be (low, high) with low <= high, got {options.lam_range}")
    if options.threshold <= 0:
        raise ValueError(f"threshold must be positive, got {options.threshold}")
    rng = np.random.default_rng(seed)
    n = len(x1)
    # As in PoseLib, a minimal model is locally optimized when it beats the best *minimal* model
    # so far: a noisy minimal model in the right basin rarely beats an optimized one directly.
    best_minimal_cost, best, minimal_lam = np.inf, None, np.nan
    iterations, needed = 0, options.max_iterations
    while iterations < max(needed, options.min_iterations) and iterations < options.max_iterations:
        iterations += 1
        sample = rng.choice(n, MINIMAL_SAMPLE, replace=False)
        Es, lams = radial_essential_9pt(x1[sample], x2[sample])
        keep = (lams >= low) & (lams <= high)
        if not keep.any():
            continue
        Es, lams = Es[keep], lams[keep]
        costs = _msac_cost(sampson_distance(Es, lams, x1, x2), options.threshold)
        k = int(np.argmin(costs))
        if costs[k] >= best_minimal_cost:
            continue
        best_minimal_cost = costs[k]
        candidate = _local_optimization(Es[k], lams[k], x1, x2, options)
        if best is None or candidate[0] < best[0]:
            best, minimal_lam = candidate, float(lams[k])
            ratio = np.mean(sampson_distance(best[1], best[2], x1, x2) < options.threshold)
            needed = min(options.max_iterations, _iterations_needed(ratio, options.confidence))
    if best is None:
        return None
    _, E, lam, _, _ = best
    errors = sampson_distance(E, lam, x1, x2)
    # The cost is blind to E's sign and to the twisted pair, and a poor minimal model may have
    # chosen wrongly before refinement: cheirality decides again on the final inliers.
    inliers = errors < options.threshold
    R, t, _ = relative_pose(E, lam, x1[inliers], x2[inliers])
    E = essential_from_pose(R, t)
    return TwoViewEstimate(
        E=E,
        lam=lam,
        R=R,
        t=t,
        inliers=inliers,
        errors=errors,
        minimal_lam=minimal_lam,
        iterations=iterations,
    )


# ---- the forward-motion degeneracy (the paper's Eqs. 1 and 2) --------------------------------


def forward_motion_observations(depth1, s_d1, *, lam1, lam2=None, step: float = 1.0):
    """Where points seen at ``s_d1`` with depth ``depth1`` land after a forward step.

    The camera moves by ``step`` along its optical axis, ``X2 = X1 - (0, 0, step)``, without
    rotating: ``X1 = depth1 (s_u1, 1)``, ``s_u2 = depth1 / (depth1 - step) s_u1``, then
    distortion with ``lam2`` (default ``lam1``).

    Returns ``(s_d2 (N, 2), valid (N,))``: valid where the point is in front of camera 2 and
    the distortion has a real root."""
    lam2 = lam1 if lam2 is None else lam2
    depth1 = np.asarray(depth1, dtype=np.float64)
    s_u1 = undistort_points(np.asarray(s_d1, dtype=np.float64), lam1)
    depth2 = depth1 - step
    in_front = depth2 > 0
    scale = depth1 / np.where(in_front, depth2, 1.0)
    s_d2, real = distort_points(s_u1 * scale[:, None], lam2)
    return s_d2, in_front & real


def forward_fake_depth(depth1, s_d1, s_d2, *, lam1, fake_lam1, lam2=None, fake_lam2=None):
    """The paper's Eq. 2: the depths that make a fake distortion explain forward-motion matches.

    ``Z1' = alpha Z1 / ((alpha - 1) Z1 + 1)``,
    ``alpha = f(s_d2; fake2) f(s_d1; lam1) / (f(s_d1; fake1) f(s_d2; lam2))``, with
    ``f(s; lam) = 1 / (1 + lam |s|^2)`` and depths in units of the forward step. The fake scene
    ``Z1' (f(s_d1; fake1) s_d1, 1)`` seen through the fake distortion reprojects onto exactly the
    observed ``s_d2`` (:func:`forward_motion_observations` with ``fake_lam1, fake_lam2``).

    Args:
      depth1: ``(N,)`` true depths in view 1; s_d1, s_d2: ``(N, 2)`` observed distorted points.
      lam1, lam2: the true distortions of the two views (``lam2`` defaults to ``lam1``);
      fake_lam1, fake_lam2: any other pair (``fake_lam2`` defaults to ``fake_lam1``).

    Returns:
      ``(N,)`` fake depths ``Z1'``.
    """
    lam2 = lam1 if lam2 is None else lam2
    fake_lam2 = fake_lam1 if fake_lam2 is None else fake_lam2
    alpha = (
        undistortion_factor(s_d2, fake_lam2)
        * undistortion_factor(s_d1, lam1)
        / (undistortion_factor(s_d1, fake_lam1) * undistortion_factor(s_d2, lam2))
    )
    depth1 = np.asarray(depth1, dtype=np.float64)
    return alpha * depth1 / ((alpha - 1.0) * depth1 + 1.0)
