"""The hand-crafted baseline: plumb-line estimation of the division-model distortion.

Straight lines in the scene image as curves under radial distortion; the distortion is the one
that makes them straight again (Brown's plumb-line principle; the paper's 'HandCrafted' class,
e.g. Santana-Cedres et al. 2017). The estimator:

1. detects edges (``cv2.Canny`` after a light blur) on a working copy at most ``max_side`` pixels
   across;
2. links edge pixels into curves (``cv2.findContours`` traces each chain; every pixel is kept
   once), and splits them at corners (turning more than ``corner_angle`` degrees over a few
   pixels), keeping curves of at least ``min_length`` of the image diagonal;
3. undistorts every curve point with the division model *in units of the half-diagonal* ``R``
   about the centre ``c``: ``q = (x - c) / R``, ``q_u = q / (1 + k |q|^2)``, fits a line to each
   curve (total least squares: the small eigenvalue of its covariance) and measures its mean
   squared residual in the original image's pixels;
4. minimizes the robust (Cauchy, 1 px scale) sum of those residuals over ``k``: a grid over the
   whole admissible range then a bounded 1-D refinement; curves that stay far from straight at
   the optimum (not images of straight lines: trees, wheels, text) are dropped and the search is
   repeated; optionally the centre is refined with ``k`` (Nelder-Mead).

**Units: why ``k`` and not ``lam``.** jaxcal's ``lam`` lives on the normalized plane, i.e. it is
measured in units of the focal length: ``lam = k (f_px / R)^2``. Curvature alone fixes ``k`` (the
distortion in image units) but says nothing about ``f`` (a pinhole camera of any focal length
images straight lines as straight lines). The estimator therefore always reports ``k_diag = k``,
and converts it to ``lam`` only when a focal length is supplied (``f=``, normalized by the width
as everywhere in jaxcal), reporting ``lam = None`` otherwise. The undistorted *image* needs only
``k`` (``f s_u = (x - c) / (1 + k |q|^2)``), so :func:`camera_for_undistortion` builds a
:class:`~jaxcal.Camera` that undistorts correctly for any focal length it is given.

With ``vanishing_points=True`` (the 'HandCrafted+OVP' variant), the undistorted curves' lines
vote for vanishing points; two orthogonal vanishing points ``v1, v2`` give
``f_px^2 = -(v1 - c) . (v2 - c)`` (square pixels, principal point at the distortion centre), and
then ``f`` and ``lam`` are reported.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import optimize

from jaxcal.geometry.camera import Camera

# A pole at 1 + k |q|^2 = 0: keep the search this far inside the admissible range.
_POLE_MARGIN = 0.02
# Residual scale of the first search's Cauchy cost, in pixels, before the edge noise is known.
_INITIAL_SCALE_PX = 1.0
# Later rounds: the Cauchy scale and the inlier limit, in multiples of the edge noise (the median
# curve's rms residual), and the smallest noise level assumed, in pixels.
_SCALE_PER_NOISE = 2.0
_INLIER_PER_NOISE = 3.0
_MIN_NOISE_PX = 0.1
_MIN_SIDE = 16
# Curves per block of the pairwise collinearity tests (_merge_collinear): memory ~ 40 B x block x
# curves.
_MERGE_BLOCK = 512
# A sequence's plumb lines are pooled into one fit only from this many straight curves on
# (fewer left the principal point further off than the network's median on rendered drives:
# experiments/slam/README.md, "How many frames the plumb lines need").
MIN_POOLED_CURVES = 300


def _grayscale(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 3 and image.shape[-1] == 1:
        image = image[..., 0]
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[-1] not in (3, 4)):
        raise ValueError(f"image must be (H, W), (H, W, 3) or (H, W, 4), got shape {image.shape}")
    if min(image.shape[:2]) < _MIN_SIDE:
        raise ValueError(
            f"image of {image.shape[1]}x{image.shape[0]} pixels is too small for plumb lines "
            f"(at least {_MIN_SIDE} pixels a side)"
        )
    if image.dtype != np.uint8:
        if not np.issubdtype(image.dtype, np.floating) or not np.all(np.isfinite(image)):
            raise ValueError(f"image must be uint8 or finite float in [0, 1], got {image.dtype}")
        image = np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY)
    return image


def _working_image(gray: np.ndarray, max_side: int) -> tuple[np.ndarray, float]:
    """The image resized (area filter) so its longer side is at most ``max_side``; the scale."""
    scale = min(1.0, max_side / max(gray.shape))
    if scale == 1.0:
        return gray, 1.0
    out_hw = (max(1, round(gray.shape[0] * scale)), max(1, round(gray.shape[1] * scale)))
    resized = cv2.resize(gray, out_hw[::-1], interpolation=cv2.INTER_AREA)
    return resized, out_hw[1] / gray.shape[1]


def _turning_angles(points: np.ndarray, window: int) -> np.ndarray:
    """Angle (degrees) between the chords ``p[i - w] -> p[i]`` and ``p[i] -> p[i + w]``; zero
    within ``w`` of the ends."""
    angles = np.zeros(len(points))
    if len(points) <= 2 * window:
        return angles
    before = points[window:-window] - points[: -2 * window]
    after = points[2 * window :] - points[window:-window]
    cross = before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0]
    dot = np.sum(before * after, axis=1)
    angles[window:-window] = np.degrees(np.abs(np.arctan2(cross, dot)))
    return angles


def _split_runs(keep: np.ndarray) -> list[slice]:
    """Maximal runs of ``True`` in a boolean vector, as slices."""
    edges = np.diff(np.concatenate([[0], keep.astype(np.int8), [0]]))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    return [slice(a, b) for a, b in zip(starts, stops, strict=True)]


def _content_box(gray: np.ndarray, *, dark: float = 32.0, flat: float = 6.0):
    """``(left, top, right, bottom)``: how many rows or columns of uniform dark bars (a capture
    card's frame, letterboxing) each side of the image has, at most a quarter of it."""

    def leading(lines: np.ndarray) -> int:
        bar = (lines.mean(axis=1) < dark) & (lines.std(axis=1) < flat)
        limit = len(lines) // 4
        return limit if bar[:limit].all() else int(np.argmin(bar[:limit]))

    values = gray.astype(np.float32)
    return leading(values.T), leading(values), leading(values.T[::-1]), leading(values[::-1])


def detect_curves(
    gray: np.ndarray,
    *,
    min_length: float = 0.04,
    corner_angle: float = 15.0,
    corner_window: int = 5,
    canny: tuple[float, float] = (40.0, 120.0),
    border: int = 3,
) -> list[np.ndarray]:
    """Edge curves of a grayscale uint8 image: a list of ``(n, 2)`` float pixel ``(x, y)``.

    Each edge pixel belongs to at most one curve; curves are split at corners, and those shorter
    than ``min_length`` times the image diagonal are dropped. Where dark bars run along a side
    (a capture card's frame, letterboxing), edge pixels within ``border`` pixels of their inner
    edge are left out: that edge is straight in the image whatever the lens, and its long lines
    would pull the fit to no distortion. A side without bars keeps its edge pixels (they belong
    to the scene, and the image's rim is where the distortion shows most)."""
    blurred = cv2.GaussianBlur(gray, (0, 0), 1.0)
    edges = cv2.Canny(blurred, canny[0], canny[1], L2gradient=True)
    left, top, right, bottom = (bars + border if bars else 0 for bars in _content_box(gray))
    height, width = gray.shape
    frame = np.ones(gray.shape, bool)
    frame[top : height - bottom, left : width - right] = False
    edges[frame] = 0
    subpixel = _subpixel_offsets(blurred.astype(np.float32))
    contours, _ = cv2.findContours(edges, cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    min_points = max(8, int(min_length * math.hypot(*gray.shape)))
    claimed = np.zeros(gray.shape, bool)
    curves = []
    for contour in contours:
        points = contour.reshape(-1, 2)
        if len(points) < min_points:
            continue
        # A traced open chain comes back along itself, and closed chains are traced from both
        # sides: keep each pixel for the first time it is seen, in any contour.
        fresh = ~claimed[points[:, 1], points[:, 0]]
        first = np.zeros(len(points), bool)
        _, first_index = np.unique(points[:, 1] * gray.shape[1] + points[:, 0], return_index=True)
        first[first_index] = True
        claimed[points[:, 1], points[:, 0]] = True
        keep = fresh & first
        # Consecutive contour points are 8-neighbours, so every run is a connected chain.
        for run in _split_runs(keep):
            chain = points[run]
            smooth = _turning_angles(chain.astype(np.float64), corner_window) < corner_angle
            for part in _split_runs(smooth):
                if part.stop - part.start >= min_points:
                    pixels = chain[part]
                    curves.append(pixels + subpixel[pixels[:, 1], pixels[:, 0]])
    return curves


def _subpixel_offsets(blurred: np.ndarray) -> np.ndarray:
    """``(H, W, 2)`` offsets moving each pixel to the peak of the gradient magnitude along the
    gradient direction (a parabola through the magnitudes one pixel either side), at most half a
    pixel: edge pixels at integers would carry a third of a pixel of quantization noise."""
    gx = cv2.Sobel(blurred, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(blurred, cv2.CV_32F, 0, 1, ksize=3)
    magnitude = np.hypot(gx, gy)
    norm = np.maximum(magnitude, 1e-6)
    nx, ny = gx / norm, gy / norm
    height, width = blurred.shape
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))

    def magnitude_at(sign):
        return cv2.remap(
            magnitude,
            xs + sign * nx,
            ys + sign * ny,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )

    ahead, behind = magnitude_at(1.0), magnitude_at(-1.0)
    curvature = ahead - 2.0 * magnitude + behind
    peaked = curvature < -1e-6
    shift = np.where(peaked, 0.5 * (behind - ahead) / np.where(peaked, curvature, -1.0), 0.0)
    shift = np.clip(shift, -0.5, 0.5)
    return np.stack([shift * nx, shift * ny], axis=-1).astype(np.float64)


class _CurveSet:
    """Curve points flattened for vectorized line fits: ``q (N, 2)`` in half-diagonal units."""

    def __init__(self, curves: list[np.ndarray], centre: np.ndarray, radius: float):
        self.curves = curves
        self.radius = radius
        self.points = np.concatenate(curves)
        sizes = np.array([len(c) for c in curves])
        if len(sizes) == 0 or sizes.min() < 1:
            raise ValueError("every curve needs a point")
        self.ids = np.repeat(np.arange(len(curves)), sizes)
        self.counts = sizes.astype(np.float64)
        # Each curve's points are contiguous: per-curve sums are sums over these segments
        # (np.add.reduceat, several times faster than np.bincount with weights).
        self.starts = np.r_[0, np.cumsum(sizes[:-1])].astype(np.intp)
        self.set_centre(centre)

    def per_curve_sum(self, values: np.ndarray) -> np.ndarray:
        """``(n,)`` sums of ``values (N,)`` over each curve's points."""
        return np.add.reduceat(values, self.starts)

    def set_centre(self, centre) -> None:
        self.centre = np.asarray(centre, np.float64)
        # The points' coordinates as two contiguous arrays: the cost is evaluated hundreds of
        # times per fit, and numpy's elementwise work on (N, 2) columns and its sums over an axis
        # of length 2 are several times slower.
        self.qx = (self.points[:, 0] - self.centre[0]) / self.radius
        self.qy = (self.points[:, 1] - self.centre[1]) / self.radius
        self.q2 = self.qx**2 + self.qy**2

    def _line_fits(self, ux: np.ndarray, uy: np.ndarray, weights: np.ndarray | None = None):
        """Per-curve weighted total-least-squares lines through the points ``(ux, uy)`` (each
        ``(N,)``; ``weights`` ``None``: all ones).

        Returns ``(normal (n, 2), residual (n,))``: the unit normal of each curve's line and
        ``sum_i w_i d_i^2``, the smallest eigenvalue of its weighted scatter matrix."""

        def total(values):
            return self.per_curve_sum(values if weights is None else weights * values)

        weight_sum = (
            self.counts if weights is None else np.maximum(self.per_curve_sum(weights), 1e-300)
        )
        mx, my = total(ux) / weight_sum, total(uy) / weight_sum
        dx, dy = ux - mx[self.ids], uy - my[self.ids]
        sxx, syy, sxy = total(dx * dx), total(dy * dy), total(dx * dy)
        half_trace = 0.5 * (sxx + syy)
        root = np.sqrt(np.maximum(0.25 * (sxx - syy) ** 2 + sxy**2, 0.0))
        small = np.maximum(half_trace - root, 0.0)
        # The normal is the eigenvector of the small eigenvalue: (sxy, small - sxx), or the
        # other form where that one vanishes (an axis-aligned line).
        normal = np.stack([sxy, small - sxx], axis=1)
        other = np.stack([small - syy, sxy], axis=1)
        use_other = np.sum(other**2, 1) > np.sum(normal**2, 1)
        normal[use_other] = other[use_other]
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-300)
        return normal, small

    def _undistorted(self, k: float):
        denominator = 1.0 + k * self.q2
        return self.qx / denominator, self.qy / denominator, denominator

    def undistorted_lines(self, k: float):
        """Each curve's line once undistorted with ``k`` (half-diagonal units about the centre):
        ``(normal, direction, centroid, length)``, of shapes ``(n, 2), (n, 2), (n, 2), (n,)``."""
        ux, uy, _ = self._undistorted(k)
        normal, _ = self._line_fits(ux, uy)
        direction = np.stack([-normal[:, 1], normal[:, 0]], axis=1)
        centroid = (
            np.stack([self.per_curve_sum(ux), self.per_curve_sum(uy)], 1) / self.counts[:, None]
        )
        along = (ux - centroid[self.ids, 0]) * direction[self.ids, 0] + (
            uy - centroid[self.ids, 1]
        ) * direction[self.ids, 1]
        length = np.maximum.reduceat(along, self.starts) - np.minimum.reduceat(along, self.starts)
        return normal, direction, centroid, length

    def k_lower_bound(self) -> float:
        """Most negative admissible ``k``: every point keeps ``1 + k |q|^2 >= margin``."""
        return -(1.0 - _POLE_MARGIN) / max(float(self.q2.max()), 1e-12)

    def residuals_px2(self, k: float) -> np.ndarray:
        """Per-curve mean squared distance, in pixels of the *distorted* image, of the curve's
        points to the image of the straight line that fits them once undistorted.

        Distances measured on the undistorted plane would be biased: for barrel distortion the
        undistortion stretches radially more than tangentially, so it magnifies the edge noise
        across a tangential line more than its length, and the cost would favour too little
        correction. Each point's distance is therefore divided by the gradient of the signed
        distance with respect to the distorted point, ``|J^T n|`` (a Sampson correction), and
        the lines are refitted with those weights."""
        ux, uy, denominator = self._undistorted(k)
        normal, _ = self._line_fits(ux, uy)
        nx, ny = normal[self.ids, 0], normal[self.ids, 1]
        # J = I / D - 2 k q q^T / D^2 is the undistortion's Jacobian at q; J^T n, per point:
        along_q = 2.0 * k * (self.qx * nx + self.qy * ny) / denominator**2
        gx, gy = nx / denominator - along_q * self.qx, ny / denominator - along_q * self.qy
        weights = 1.0 / np.maximum(gx**2 + gy**2, 1e-12)
        _, residual = self._line_fits(ux, uy, weights)
        return residual / self.counts * self.radius**2

    def cost(self, k: float, weights: np.ndarray, scale_px: float) -> float:
        """Robust total: ``sum_i w_i n_i s^2 log(1 + e_i / s^2)`` with ``e_i`` in pixels^2."""
        scale2 = scale_px**2
        robust = scale2 * np.log1p(self.residuals_px2(k) / scale2)
        return float(np.sum(weights * self.counts * robust))


def _merge_collinear(
    curves: _CurveSet,
    k: float,
    *,
    angle: float = 2.0,
    offset_px: float = 1.0,
    max_gap: float = 0.25,
    max_residual_ratio: float = 2.0,
) -> list[np.ndarray]:
    """Join curves that lie on one straight line once undistorted with ``k``.

    Crossings, occlusions and corners cut the image of one scene line into pieces; their
    curvature is only measurable on the whole (the sagitta grows with the length squared).
    Pieces are joined when their undistorted lines agree in direction within ``angle`` degrees,
    each centroid lies within ``offset_px`` of the other's line (scaled by the local
    magnification of the undistortion), and the gap between them along the line is at most
    ``max_gap`` of the half-diagonal. A joined group falls back to its pieces unless its rms
    residual is within ``max_residual_ratio`` of the typical (median) curve's: the edge noise
    level, which a true line keeps over any length and a parallel neighbour does not."""
    n = len(curves.curves)
    normal, direction, centroid, length = curves.undistorted_lines(k)
    half_length = 0.5 * length
    magnification = 1.0 / (1.0 + k * np.sum(centroid**2, axis=1))
    tolerance = offset_px / curves.radius * np.maximum(magnification, 1.0)

    cos_angle = math.cos(math.radians(angle))
    pairs = []
    # Rows of the pairwise tests a block at a time: a video's thousands of curves would need
    # gigabytes as whole n x n arrays.
    for first in range(0, n, _MERGE_BLOCK):
        rows = slice(first, min(first + _MERGE_BLOCK, n))
        bx = centroid[None, :, 0] - centroid[rows, 0, None]  # (rows, n): centroid j - centroid i
        by = centroid[None, :, 1] - centroid[rows, 1, None]
        parallel = np.abs(direction[rows] @ direction.T) >= cos_angle
        offset = np.abs(normal[rows, 0, None] * bx + normal[rows, 1, None] * by)
        offset_back = np.abs(normal[None, :, 0] * bx + normal[None, :, 1] * by)
        along = np.abs(direction[rows, 0, None] * bx + direction[rows, 1, None] * by)
        gap = along - half_length[rows, None] - half_length[None, :]
        close = (offset <= tolerance[rows, None]) & (offset_back <= tolerance[None, :])
        join = parallel & close & (gap <= max_gap)
        i, j = np.nonzero(join)
        i += first
        later = j > i  # each pair once, tested from its first curve (as np.triu would)
        pairs.append((i[later], j[later]))

    group = np.arange(n)

    def root(i):
        while group[i] != i:
            group[i] = group[group[i]]
            i = group[i]
        return i

    for block_i, block_j in pairs:
        for i, j in zip(block_i, block_j, strict=True):
            group[root(i)] = root(j)
    roots = np.array([root(i) for i in range(n)])
    merged = [
        np.concatenate([curves.curves[i] for i in np.flatnonzero(roots == r)])
        for r in np.unique(roots)
    ]
    members = [np.flatnonzero(roots == r) for r in np.unique(roots)]
    fits = _CurveSet(merged, curves.centre, curves.radius).residuals_px2(k)
    limit = max_residual_ratio**2 * np.median(curves.residuals_px2(k))
    result = []
    for pieces, curve, residual in zip(members, merged, fits, strict=True):
        if len(pieces) == 1 or residual <= limit:
            result.append(curve)
        else:
            result.extend(curves.curves[i] for i in pieces)
    return result


def _search_k(
    curves: _CurveSet, weights: np.ndarray, scale_px: float, *, k_max: float, grid: int
) -> float:
    """Grid search over ``[k_min, k_max]`` then a bounded refinement around the best cell."""
    k_min = curves.k_lower_bound()
    ks = np.linspace(k_min, k_max, grid)
    costs = np.array([curves.cost(k, weights, scale_px) for k in ks])
    best = int(np.argmin(costs))
    low, high = ks[max(best - 1, 0)], ks[min(best + 1, grid - 1)]
    result = optimize.minimize_scalar(
        lambda k: curves.cost(k, weights, scale_px),
        bounds=(low, high),
        method="bounded",
        options={"xatol": 1e-6},
    )
    return float(result.x) if result.fun <= costs[best] else float(ks[best])


def _refine_centre(curves: _CurveSet, weights, scale_px: float, k: float, hw, *, k_max: float):
    """Joint Nelder-Mead refinement of ``(k, c)``; the centre stays within 20 % of the image."""
    start_centre = curves.centre.copy()
    height, width = hw
    reach = 0.2 * np.array([width, height])

    def cost(params):
        k_value, dx, dy = params
        if abs(dx) > reach[0] or abs(dy) > reach[1]:
            return np.inf
        curves.set_centre(start_centre + (dx, dy))
        if not curves.k_lower_bound() <= k_value <= k_max:
            return np.inf
        return curves.cost(k_value, weights, scale_px)

    result = optimize.minimize(
        cost,
        np.array([k, 0.0, 0.0]),
        method="Nelder-Mead",
        options={"xatol": 1e-5, "fatol": 1e-9, "maxiter": 600},
    )
    k_value, dx, dy = result.x
    curves.set_centre(start_centre + (dx, dy))
    return float(k_value)


def _undistorted_lines(curves: _CurveSet, k: float, kept: np.ndarray):
    """Homogeneous lines ``(n, 3)`` (unit normals, half-diagonal units about the centre) of the
    kept curves once undistorted, their unit directions ``(n, 2)``, centroids and lengths."""
    normal, direction, centroid, length = curves.undistorted_lines(k)
    lines = np.concatenate([normal, -np.sum(normal * centroid, 1, keepdims=True)], axis=1)
    return lines[kept], direction[kept], centroid[kept], length[kept]


def _vanishing_point_support(points, direction, centroid, length, max_angle):
    """Which lines point at each homogeneous point of ``points (P, 3)`` within ``max_angle``
    degrees, and each point's support (their total length): ``(inliers (P, n), support (P,))``."""
    toward = points[:, None, :2] - points[:, None, 2:3] * centroid[None]
    sine = np.abs(direction[:, 0] * toward[..., 1] - direction[:, 1] * toward[..., 0])
    sine /= np.maximum(np.linalg.norm(toward, axis=-1), 1e-12)
    inliers = sine <= math.sin(math.radians(max_angle))
    return inliers, (inliers * length).sum(axis=1)


def _dominant_vanishing_points(
    lines, direction, centroid, length, *, count=3, candidates=40, max_angle=1.5
):
    """Up to ``count`` vanishing points, greedily: the intersection of two of the longest lines
    that most line length points at, refined by least squares on its lines, whose lines are then
    removed. Returns a list of ``(point (3,), support)``."""
    remaining = np.ones(len(lines), bool)
    found = []
    for _ in range(count):
        index = np.flatnonzero(remaining)
        if len(index) < 2:
            break
        longest = index[np.argsort(-length[index])[:candidates]]
        first, second = np.triu_indices(len(longest), 1)
        points = np.cross(lines[longest[first]], lines[longest[second]])
        points = points[np.linalg.norm(points, axis=1) >= 1e-12]
        if len(points) == 0:
            break
        inliers, support = _vanishing_point_support(
            points, direction[index], centroid[index], length[index], max_angle
        )
        support = np.where(inliers.sum(axis=1) >= 3, support, 0.0)
        if support.max() <= 0.0:
            break
        best = int(np.argmax(support))  # the first of equals, as a loop would take
        best_support = float(support[best])
        members = index[inliers[best]]
        weighted = lines[members] * np.sqrt(length[members])[:, None]
        point = np.linalg.svd(weighted)[2][-1]
        found.append((point, best_support))
        remaining[members] = False
    return found


def _vanishing_point_pairs(curves: _CurveSet, k: float, kept: np.ndarray, hw) -> list[dict]:
    """Every pair of dominant vanishing points that is orthogonal for some real focal length.

    For finite vanishing points ``v1, v2`` about the principal point (taken as the distortion
    centre), orthogonal scene directions satisfy ``v1 . v2 + f_px^2 = 0``; pairs with
    ``v1 . v2 >= 0`` are not orthogonal for any. Each pair: ``f`` (``f_px / W``), ``angles_deg``
    (each point's direction from the optical axis at that ``f``: 90 is at infinity), and
    ``support`` (the length of the weaker point's lines, in image half-diagonals)."""
    points = _dominant_vanishing_points(*_undistorted_lines(curves, k, kept))
    pairs = []
    for i, (p, support_p) in enumerate(points):
        for q, support_q in points[i + 1 :]:
            if min(abs(p[2]), abs(q[2])) < 1e-9:
                continue
            a, b = p[:2] / p[2], q[:2] / q[2]
            dot = float(np.dot(a, b))
            if dot >= 0:
                continue
            f_unit = math.sqrt(-dot)  # in half-diagonals, as the points are
            angles = [math.degrees(math.atan(np.linalg.norm(v) / f_unit)) for v in (a, b)]
            pairs.append(
                {
                    "f": f_unit * curves.radius / hw[1],
                    "angles_deg": angles,
                    "support": float(min(support_p, support_q)),
                }
            )
    return pairs


def _focal_from_vanishing_points(pairs: list[dict]) -> float | None:
    """``f`` of the best-supported orthogonal pair, ``None`` if there is none."""
    return max(pairs, key=lambda pair: pair["support"])["f"] if pairs else None


def lam_from_k_diag(k_diag: float, f: float, hw: tuple[int, int]) -> float:
    """jaxcal's ``lam`` from the distortion in half-diagonal units and ``f = f_px / W``."""
    height, width = hw
    half_diagonal = 0.5 * math.hypot(width, height)
    return float(k_diag) * (float(f) * width / half_diagonal) ** 2


def camera_for_undistortion(result: dict, hw: tuple[int, int], f: float | None = None) -> Camera:
    """A :class:`Camera` that undistorts the image as ``result`` says.

    ``f`` defaults to the result's own (or the one its ``lam`` was computed with); without any,
    ``f = 1`` is used: the undistorted image depends on ``k_diag`` and the centre only."""
    f = f or result.get("f") or result.get("f_for_lam") or 1.0
    return Camera(f, result["cx"], result["cy"], lam_from_k_diag(result["k_diag"], f, hw))


def _image_curves(image, max_side: int, min_length: float):
    """``(curves in working pixels, the image's hw, the working copy's hw, its scale)``."""
    gray = _grayscale(image)
    working, scale = _working_image(gray, max_side)
    return detect_curves(working, min_length=min_length), gray.shape, working.shape, scale


def _fit_distortion(
    curves_px: list[np.ndarray],
    centre: tuple[float, float] | None,
    hw: tuple[int, int],
    working_hw: tuple[int, int],
    scale: float,
    *,
    refine_centre: bool,
    k_max: float,
    grid: int,
    iterations: int,
):
    """Plumb-line fit of ``k`` (and the centre) to curves in working pixels: the grid search,
    then rounds of merging collinear pieces and dropping curves that stay bent. ``centre`` is in
    the image's pixels (``None``: its centre), ``scale`` the working copy's size over the
    image's. Returns ``(curves, weights, k)``; ``curves.centre`` is the (refined) centre, in
    working pixels."""
    # Pixel centres map as x' = (x + 0.5) s - 0.5 between the image and its working copy.
    centre_px = np.array([(hw[1] - 1) / 2, (hw[0] - 1) / 2]) if centre is None else centre
    centre_work = (np.asarray(centre_px, np.float64) + 0.5) * scale - 0.5
    radius_work = 0.5 * math.hypot(*working_hw)
    curves = _CurveSet(curves_px, centre_work, radius_work)
    weights = np.ones(len(curves_px))
    scale_px = _INITIAL_SCALE_PX * scale
    k = _search_k(curves, weights, scale_px, k_max=k_max, grid=grid)
    for _ in range(max(1, iterations)):
        merged = _CurveSet(_merge_collinear(curves, k), centre_work, radius_work)
        residuals = merged.residuals_px2(k)
        noise_px = max(float(np.sqrt(np.median(residuals))), _MIN_NOISE_PX)
        inliers = residuals <= (_INLIER_PER_NOISE * noise_px) ** 2
        if inliers.sum() < 2:  # keep the curves the weights belong to
            break
        curves, weights = merged, inliers.astype(np.float64)
        scale_px = _SCALE_PER_NOISE * noise_px
        k = _search_k(curves, weights, scale_px, k_max=k_max, grid=grid)
    if refine_centre:
        k = _refine_centre(curves, weights, scale_px, k, working_hw, k_max=k_max)
    return curves, weights, k


def _distortion_result(curves, weights, k, hw, scale, method: str, n_candidates: int) -> dict:
    centre_px = (curves.centre + 0.5) / scale - 0.5
    kept = weights > 0
    residual = curves.residuals_px2(k)[kept]
    return {
        "method": method,
        "k_diag": k,
        "lam": None,
        "f": None,
        "f_for_lam": None,
        "cx": float(centre_px[0] / hw[1]),
        "cy": float(centre_px[1] / hw[0]),
        "n_curves": int(kept.sum()),
        "n_candidates": n_candidates,
        "n_points": int(curves.counts[kept].sum()),
        "residual_px": float(np.sqrt(np.average(residual, weights=curves.counts[kept])) / scale),
    }


def _with_lam(result: dict, f: float | None, hw) -> dict:
    if f is not None:
        result["f_for_lam"] = float(f)
        result["lam"] = lam_from_k_diag(result["k_diag"], f, hw)
    return result


def estimate_lambda(
    image: np.ndarray,
    *,
    centre: tuple[float, float] | None = None,
    f: float | None = None,
    refine_centre: bool = False,
    vanishing_points: bool = False,
    max_side: int = 2048,
    min_length: float = 0.04,
    k_max: float = 1.0,
    grid: int = 61,
    iterations: int = 2,
) -> dict:
    """Plumb-line estimate of the division-model distortion of one image.

    Args:
      image: ``(H, W, 3)`` RGB or ``(H, W)`` gray, uint8 (or float in [0, 1]).
      centre: distortion centre in pixels ``(cx_px, cy_px)``; ``None`` is the image centre.
      f: focal length ``f_px / W`` to express the result as jaxcal's ``lam``; ``None`` leaves
        ``lam`` unknown unless the vanishing points give ``f``.
      refine_centre: also estimate the centre (weakly constrained by lines; off by default).
      vanishing_points: estimate ``f`` from two orthogonal vanishing points ('lines+ovp').
      max_side: curves are extracted on a copy at most this many pixels across.
      min_length: shortest curve kept, as a fraction of the image diagonal.
      k_max: largest (pincushion) ``k`` searched; the barrel side goes to the pole.
      grid, iterations: grid size of the 1-D search; search-and-drop-outliers rounds.

    Returns:
      A JSON-able dict: ``k_diag`` (distortion in half-diagonal units), ``lam`` (jaxcal's, or
      ``None``), ``f`` (``None`` unless from vanishing points), ``f_for_lam`` (the ``f`` used for
      ``lam``), ``cx``, ``cy`` (normalized), ``n_curves`` (curves kept as lines),
      ``n_candidates``, ``n_points``, ``residual_px`` (rms line residual of the kept curves),
      ``method``; with ``vanishing_points``, ``vanishing_pairs`` too: every orthogonal pair of
      dominant vanishing points as ``{"f", "angles_deg", "support"}`` (``f`` is the
      best-supported pair's; :func:`jaxcal.calibration.fusion.trusted_vanishing_focal` says which
      pairs fix ``f`` well).

    Raises:
      ValueError: a malformed or tiny image, or too few curves to judge straightness.
    """
    curves_px, hw, working_hw, scale = _image_curves(image, max_side, min_length)
    if len(curves_px) < 2:
        raise ValueError(
            f"found {len(curves_px)} edge curves: too few straight structures for plumb lines"
        )
    curves, weights, k = _fit_distortion(
        curves_px, centre, hw, working_hw, scale, refine_centre=refine_centre, k_max=k_max,
        grid=grid, iterations=iterations,
    )  # fmt: skip
    method = "lines+ovp" if vanishing_points else "lines"
    result = _distortion_result(curves, weights, k, hw, scale, method, len(curves_px))
    if vanishing_points:
        result["vanishing_pairs"] = _vanishing_point_pairs(curves, k, weights > 0, working_hw)
        result["f"] = _focal_from_vanishing_points(result["vanishing_pairs"])
    return _with_lam(result, f if f is not None else result["f"], hw)


def estimate_lambda_frames(
    frames,
    *,
    centre: tuple[float, float] | None = None,
    f: float | None = None,
    refine_centre: bool = True,
    max_side: int = 2048,
    min_length: float = 0.04,
    k_max: float = 1.0,
    grid: int = 61,
    iterations: int = 2,
) -> dict:
    """One plumb-line fit of ``k`` and the distortion centre to the curves of many frames of
    one camera (a video).

    A single view has few long lines and they constrain the centre weakly (off by default in
    :func:`estimate_lambda`); pooled over a video's frames, the curves fix both: on rendered
    drives ``k`` lands within a few percent and the centre within a few pixels, where the
    network's per-frame estimates, even as a median over the same frames, are off by around a
    tenth in ``k`` and ten pixels in ``cx`` (experiments/slam/README.md).

    Args:
      frames: an iterable of images of one size (as :func:`estimate_lambda` takes them).
      refine_centre: estimate the centre with ``k`` (on by default here); ``False`` keeps
        ``centre``.
      Others: as :func:`estimate_lambda`.

    Returns:
      :func:`estimate_lambda`'s dict (``method`` ``"lines-frames"``) with ``n_frames``, the
      frames read, and ``frames_with_curves``.

    Raises:
      ValueError: no frames, frames of different sizes, or too few curves over all of them.
    """
    curves_px, hw, n_frames, with_curves = [], None, 0, 0
    for index, frame in enumerate(frames):
        found, frame_hw, working_hw, scale = _image_curves(frame, max_side, min_length)
        if hw is not None and frame_hw != hw:
            raise ValueError(
                f"frame {index} is {frame_hw[1]}x{frame_hw[0]} pixels, the first "
                f"{hw[1]}x{hw[0]}: plumb lines pool frames of one camera"
            )
        hw = frame_hw
        curves_px.extend(found)
        n_frames += 1
        with_curves += bool(found)
    if n_frames == 0:
        raise ValueError("no frames to estimate the distortion from")
    if len(curves_px) < 2:
        raise ValueError(
            f"found {len(curves_px)} edge curves in {n_frames} frames: too few straight "
            "structures for plumb lines"
        )
    curves, weights, k = _fit_distortion(
        curves_px, centre, hw, working_hw, scale, refine_centre=refine_centre, k_max=k_max,
        grid=grid, iterations=iterations,
    )  # fmt: skip
    result = _distortion_result(curves, weights, k, hw, scale, "lines-frames", len(curves_px))
    result |= {"n_frames": n_frames, "frames_with_curves": with_curves}
    return _with_lam(result, f, hw)
