"""The camera: focal length, principal point and division-model distortion, normalized.

Conventions (DESIGN.md): ``f = f_px / W``, ``cx = cx_px / W``, ``cy = cy_px / H``, square pixels,
``lam`` on the normalized plane ``s = ((x - cx_px) / f_px, (y - cy_px) / f_px)``. Pixel centres
are at integers with ``(0, 0)`` the centre of the top-left pixel (OpenCV). Image sizes are
``hw = (height, width)`` everywhere, as array shapes are.

``Camera`` is a pytree: its fields may be scalars or batched arrays of one shape, it passes
through ``jit`` and ``vmap``, and its pure methods work on batches. The conversions to and from
OpenCV calibrations are host-side numpy (they fit models by least squares).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.geometry import PARAMETER_NAMES
from jaxcal.geometry.distortion import distort, undistort


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """Normalized intrinsics and one-parameter division distortion (fields may be batched)."""

    f: jnp.ndarray
    cx: jnp.ndarray
    cy: jnp.ndarray
    lam: jnp.ndarray

    @classmethod
    def broadcast(cls, f, cx, cy, lam) -> Camera:
        """A camera whose four fields are float32 arrays of one common shape (so it vmaps)."""
        fields = jnp.broadcast_arrays(*(jnp.asarray(v, jnp.float32) for v in (f, cx, cy, lam)))
        return cls(*fields)

    # ---- pixels <-> normalized -------------------------------------------------------------

    def pixel_params(self, hw: tuple[int, int]):
        """``(f_px, cx_px, cy_px)`` for an image of size ``hw = (H, W)``."""
        height, width = hw
        return self.f * width, self.cx * width, self.cy * height

    def K(self, hw: tuple[int, int]) -> jnp.ndarray:
        """Pixel intrinsic matrix ``(..., 3, 3)`` for an image of size ``hw``."""
        f_px, cx_px, cy_px = (jnp.asarray(v, jnp.float32) for v in self.pixel_params(hw))
        zero, one = jnp.zeros_like(f_px), jnp.ones_like(f_px)
        rows = [
            jnp.stack([f_px, zero, cx_px], -1),
            jnp.stack([zero, f_px, cy_px], -1),
            jnp.stack([zero, zero, one], -1),
        ]
        return jnp.stack(rows, -2)

    @classmethod
    def from_K(cls, K, hw: tuple[int, int], lam=0.0) -> Camera:
        """Camera from a pixel ``K (..., 3, 3)``; a non-square ``K`` gets ``f = (fx + fy) / 2``."""
        K = jnp.asarray(K, jnp.float32)
        height, width = hw
        f_px = 0.5 * (K[..., 0, 0] + K[..., 1, 1])
        lam = jnp.broadcast_to(jnp.asarray(lam, jnp.float32), f_px.shape)
        return cls(f_px / width, K[..., 0, 2] / width, K[..., 1, 2] / height, lam)

    def pixel_to_normalized(self, xy: jnp.ndarray, hw: tuple[int, int]) -> jnp.ndarray:
        """Pixel coordinates ``(..., 2)`` -> normalized distorted plane ``(..., 2)``."""
        f_px, cx_px, cy_px = self.pixel_params(hw)
        centre = jnp.stack([jnp.asarray(cx_px), jnp.asarray(cy_px)], -1)
        return (xy - centre) / jnp.asarray(f_px)[..., None]

    def normalized_to_pixel(self, s: jnp.ndarray, hw: tuple[int, int]) -> jnp.ndarray:
        """Normalized plane ``(..., 2)`` -> pixel coordinates ``(..., 2)``."""
        f_px, cx_px, cy_px = self.pixel_params(hw)
        centre = jnp.stack([jnp.asarray(cx_px), jnp.asarray(cy_px)], -1)
        return s * jnp.asarray(f_px)[..., None] + centre

    def undistort_pixels(self, xy: jnp.ndarray, hw: tuple[int, int]) -> jnp.ndarray:
        """Distorted pixels -> the pixels a pinhole camera with the same ``K`` would see."""
        s_u = undistort(self.pixel_to_normalized(xy, hw), self.lam)
        return self.normalized_to_pixel(s_u, hw)

    def distort_pixels(self, xy: jnp.ndarray, hw: tuple[int, int]):
        """Pinhole pixels -> distorted pixels, and the closed form's ``valid`` mask."""
        s_d, valid = distort(self.pixel_to_normalized(xy, hw), self.lam)
        return self.normalized_to_pixel(s_d, hw), valid

    # ---- image transforms (crop, resize, crop to aspect) and their inverses ---------------

    def crop(self, hw: tuple[int, int], offset_xy: tuple[float, float], crop_hw) -> Camera:
        """The camera of the window ``crop_hw`` whose top-left pixel is ``offset_xy`` in the image.

        ``f_px`` and ``lam`` are unchanged; the principal point moves by the offset."""
        f_px, cx_px, cy_px = self.pixel_params(hw)
        crop_h, crop_w = crop_hw
        return Camera(
            f_px / crop_w,
            (cx_px - offset_xy[0]) / crop_w,
            (cy_px - offset_xy[1]) / crop_h,
            self.lam,
        )

    def uncrop(self, hw: tuple[int, int], offset_xy: tuple[float, float], crop_hw) -> Camera:
        """Inverse of :meth:`crop`: ``self`` describes the window, the result the full image."""
        f_px, cx_px, cy_px = self.pixel_params(crop_hw)
        height, width = hw
        return Camera(
            f_px / width,
            (cx_px + offset_xy[0]) / width,
            (cy_px + offset_xy[1]) / height,
            self.lam,
        )

    def resize(self, hw: tuple[int, int], out_hw: tuple[int, int]) -> Camera:
        """The camera of the image resized from ``hw`` to ``out_hw``.

        Pixel centres map as ``x' = (x + 0.5) s - 0.5`` (OpenCV's ``resize``). Square pixels are
        kept: ``f`` follows the horizontal scale; ``cy`` follows the vertical one, so a resize that
        changes the aspect by a fraction of a pixel stays consistent with the resized image."""
        f_px, cx_px, cy_px = self.pixel_params(hw)
        (height, width), (out_h, out_w) = hw, out_hw
        sx, sy = out_w / width, out_h / height
        return Camera(
            f_px * sx / out_w,
            ((cx_px + 0.5) * sx - 0.5) / out_w,
            ((cy_px + 0.5) * sy - 0.5) / out_h,
            self.lam,
        )

    def to_network(self, hw: tuple[int, int], net_hw: tuple[int, int]) -> Camera:
        """The camera the network sees: centre-cropped to ``net_hw``'s aspect, then resized."""
        offset, crop_hw = aspect_crop_box(hw, net_hw)
        return self.crop(hw, offset, crop_hw).resize(crop_hw, net_hw)

    def from_network(self, hw: tuple[int, int], net_hw: tuple[int, int]) -> Camera:
        """Inverse of :meth:`to_network`: a prediction at ``net_hw`` -> the original image."""
        offset, crop_hw = aspect_crop_box(hw, net_hw)
        return self.resize(net_hw, crop_hw).uncrop(hw, offset, crop_hw)

    # ---- checks and export ------------------------------------------------------------------

    def validate(self, name: str = "camera") -> Camera:
        """Raise ``ValueError`` on non-finite fields or a non-positive focal length (host-side)."""
        for field in PARAMETER_NAMES:
            value = np.asarray(getattr(self, field))
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name}: {field} must be finite, got {value}")
        if np.any(np.asarray(self.f) <= 0):
            raise ValueError(f"{name}: f must be positive, got {np.asarray(self.f)}")
        return self

    def colmap_params(self, hw: tuple[int, int]) -> list[float]:
        """COLMAP ``SIMPLE_DIVISION`` parameters ``[f, cx, cy, k]`` in COLMAP's pixels.

        COLMAP puts the top-left pixel's centre at ``(0.5, 0.5)``, so the principal point moves by
        half a pixel; ``f`` and ``k = lam`` are identical (the same model, the same plane)."""
        f_px, cx_px, cy_px = (float(v) for v in self.pixel_params(hw))
        return [f_px, cx_px + 0.5, cy_px + 0.5, float(self.lam)]

    def colmap_camera_line(self, hw: tuple[int, int], camera_id: int = 1) -> str:
        """One ``cameras.txt`` line: ``CAMERA_ID SIMPLE_DIVISION WIDTH HEIGHT f cx cy k``."""
        params = " ".join(f"{p:.10g}" for p in self.colmap_params(hw))
        return f"{camera_id} SIMPLE_DIVISION {hw[1]} {hw[0]} {params}"

    @classmethod
    def from_colmap(cls, params, hw: tuple[int, int]) -> Camera:
        """Inverse of :meth:`colmap_params`."""
        f_px, cx, cy, k = (float(p) for p in params)
        height, width = hw
        return cls(f_px / width, (cx - 0.5) / width, (cy - 0.5) / height, k)

    @classmethod
    def from_opencv(cls, K, dist, hw: tuple[int, int], *, grid: int = 60) -> Camera:
        """Fit the division model to an OpenCV calibration ``(K, dist)`` (as for KITTI Raw).

        Distorted pixels on a ``grid x grid`` lattice over the image are undistorted by
        ``cv2.undistortPoints``; ``lam`` solves ``lam (s_u r_d^2) = s_d - s_u`` in least squares.
        ``f`` is the mean of ``fx`` and ``fy`` (square pixels)."""
        import cv2

        K = np.asarray(K, np.float64).reshape(3, 3)
        dist = np.asarray(dist, np.float64).ravel()
        xy = _pixel_lattice(hw, grid)
        undistorted = cv2.undistortPoints(xy[:, None, :], K, dist, P=K).reshape(-1, 2)
        f_px = 0.5 * (K[0, 0] + K[1, 1])
        centre = K[:2, 2]
        s_d = (xy - centre) / f_px
        s_u = (undistorted - centre) / f_px
        design = (s_u * np.sum(s_d**2, axis=1, keepdims=True)).ravel()
        # No distortion is lam = 0 exactly, not the round-off of undistortPoints' iteration.
        lam = float(design @ (s_d - s_u).ravel() / (design @ design)) if np.any(dist) else 0.0
        height, width = hw
        return cls(f_px / width, centre[0] / width, centre[1] / height, lam)

    def to_opencv(self, hw: tuple[int, int], *, grid: int = 60):
        """Fit OpenCV's ``(k1, k2, p1 = 0, p2 = 0, k3)`` to this (unbatched) camera.

        ``x_d = x_u (1 + k1 r^2 + k2 r^4 + k3 r^6)`` is fitted over the distorted pixels of the
        image. Returns ``(K (3, 3), dist (5,), max_error_px)`` where ``max_error_px`` is the
        worst disagreement in pixels with the exact division model over those pixels, in both
        directions: projecting (polynomial vs. closed form, in the distorted image) and
        undistorting (OpenCV's inversion of the polynomial vs. the direct formula)."""
        hw = tuple(int(v) for v in hw)
        f_px, cx_px, cy_px = (float(v) for v in self.pixel_params(hw))
        lam = float(self.lam)
        s_d = (_pixel_lattice(hw, grid) - (cx_px, cy_px)) / f_px
        r_d2 = np.sum(s_d**2, axis=1)
        keep = 1.0 + lam * r_d2 > 1e-3  # beyond a barrel pole there is nothing to fit
        s_d, r_d2 = s_d[keep], r_d2[keep]
        s_u = s_d / (1.0 + lam * r_d2)[:, None]
        r_d, r_u = np.sqrt(r_d2), np.linalg.norm(s_u, axis=1)
        coefficients, error = _fit_radial_polynomial(r_d, r_u, lam)
        error_px = f_px * error
        K = np.array([[f_px, 0.0, cx_px], [0.0, f_px, cy_px], [0.0, 0.0, 1.0]])
        k1, k2, k3 = coefficients
        return K, np.array([k1, k2, 0.0, 0.0, k3]), float(error_px)


def _fit_radial_polynomial(r_d, r_u, lam, lawson_iterations: int = 50):
    """Fit ``r_d / r_u = 1 + k1 r_u^2 + k2 r_u^4 + k3 r_u^6`` to the division model's samples.

    Three candidates: plain least squares on the ratio; least squares weighted to the
    undistortion error (ratio error times ``r_u`` over the slope ``dr_d/dr_u``); and Lawson's
    iteratively reweighted version of the latter, which tends to the minimax fit. Returns the
    candidate with the smallest worst error, with that error (normalized units)."""
    design = np.stack([r_u**2, r_u**4, r_u**6], axis=1)
    target = lam * r_d**2  # r_d / r_u - 1, exactly, for the division model
    slope = (1.0 + lam * r_d**2) ** 2 / (1.0 - lam * r_d**2)
    weight = r_u / slope

    def solve(row_weight):
        coefficients, *_ = np.linalg.lstsq(design * row_weight[:, None], target * row_weight)
        return coefficients

    def worst_error(coefficients):
        projection = r_u * np.abs(design @ coefficients - target)
        undistortion = np.abs(_invert_radial_polynomial(r_d, coefficients, r_u) - r_u)
        return float(np.max(np.maximum(projection, undistortion)))

    candidates = [solve(np.ones_like(r_u)), solve(weight)]
    lawson = np.full_like(r_u, 1.0 / r_u.size)
    for _ in range(lawson_iterations):
        coefficients = solve(weight * np.sqrt(lawson))
        lawson = lawson * np.abs(design @ coefficients - target) * weight
        lawson = lawson / max(lawson.sum(), 1e-300)
    candidates.append(coefficients)
    errors = [worst_error(c) for c in candidates]
    best = int(np.argmin(errors))
    return candidates[best], errors[best]


def _invert_radial_polynomial(r_d, coefficients, r_start, iterations: int = 30):
    """Solve ``r (1 + k1 r^2 + k2 r^4 + k3 r^6) = r_d`` for ``r`` by Newton's method."""
    k1, k2, k3 = coefficients
    r = r_start.copy()
    for _ in range(iterations):
        r2 = r * r
        value = r * (1 + k1 * r2 + k2 * r2**2 + k3 * r2**3) - r_d
        slope = 1 + 3 * k1 * r2 + 5 * k2 * r2**2 + 7 * k3 * r2**3
        r = r - value / np.where(np.abs(slope) > 1e-9, slope, 1e-9)
    return r


def mirrored_cx(cx, width: int):
    """``cx`` (``cx_px / width``) of the image mirrored left-right: ``cx_px -> width - 1 -
    cx_px`` (pixel centres at integers). ``f``, ``cy`` and ``lam`` do not change under the
    mirror: the division model is radial and the pixels square."""
    return (width - 1) / width - cx


def aspect_crop_box(hw: tuple[int, int], target_hw: tuple[int, int]):
    """The centred window of ``hw`` with ``target_hw``'s aspect ratio.

    Returns ``((x0, y0), (crop_h, crop_w))`` in integer pixels: the longer side is cropped,
    symmetrically (the odd pixel goes to the bottom or right)."""
    height, width = (int(v) for v in hw)
    target_h, target_w = target_hw
    if width * target_h > height * target_w:
        crop_h, crop_w = height, max(1, round(height * target_w / target_h))
    else:
        crop_h, crop_w = max(1, round(width * target_h / target_w)), width
    return ((width - crop_w) // 2, (height - crop_h) // 2), (crop_h, crop_w)


def _pixel_lattice(hw: tuple[int, int], grid: int) -> np.ndarray:
    """``(n, 2)`` pixel coordinates on a lattice spanning the image, corners included: ``grid``
    columns and as many rows as keep the spacing about square."""
    height, width = hw
    xs = np.linspace(0.0, width - 1.0, grid)
    ys = np.linspace(0.0, height - 1.0, max(2, math.ceil(grid * height / max(width, 1))))
    grid_x, grid_y = np.meshgrid(xs, ys)
    return np.stack([grid_x.ravel(), grid_y.ravel()], axis=1)
