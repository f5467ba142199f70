"""Synthetic training data: sample cameras from a key and warp calibrated images to them.

A batch of calibrated pinhole images (``K_src`` known, no distortion) becomes a batch of images
seen by random cameras ``(f, cx, cy, lam)`` in the paper's ranges, with the cameras as labels in
the normalized convention of the *output* image (DESIGN.md). Distortion, crop and resize are one
pull warp (:func:`jaxcal.geometry.warp.distortion_map`).

Feasibility: no output pixel may sample outside its source. ``cx``, ``cy`` and ``lam`` are drawn
uniformly; the smallest feasible ``f`` for them is computed in closed form
(:func:`min_feasible_focal`) and ``f`` is drawn uniformly from the feasible part of its range.
When even the largest ``f`` is infeasible, ``lam`` is shrunk towards 0 to the strongest barrel
distortion that fits at that ``f`` (:func:`min_feasible_lam`). ``draw="f_first"`` orders it the
other way: ``f`` uniform first, then ``lam`` on its feasible part, which keeps wide cameras as
common as narrow ones. docs/synthesis.md derives the rule and measures how far the resulting
labels are from uniform; ``python -m jaxcal.synthesis.synth`` reproduces those figures.

Everything under :func:`synthesize` is pure ``jnp`` (``out_hw``, ``ranges`` and ``variants`` are
static): it runs inside ``jit`` on CPU and GPU and is reproducible from the key.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.geometry.camera import Camera, mirrored_cx
from jaxcal.geometry.warp import (
    _is_concrete,
    check_hw,
    check_image,
    check_intrinsics,
    check_positive_int,
    distortion_map,
    sample_image_stack,
)

# Source samples are kept this many pixels inside the last pixel centre: it absorbs the float32
# rounding of the sampling map (about 1e-4 px) so that a camera at the feasibility boundary still
# reads only valid pixels.
SOURCE_MARGIN_PX = 0.01

KITTI_HW = (375, 1242)


def kitti_intrinsics() -> np.ndarray:
    """KITTI's rectified colour camera at 1242x375 (f = 721.5, c = (609.6, 172.9))."""
    return np.array([[721.5, 0.0, 609.6], [0.0, 721.5, 172.9], [0.0, 0.0, 1.0]], np.float32)


def centred_intrinsics(hw, f_over_w: float) -> np.ndarray:
    """A pinhole ``K`` for size ``hw`` with ``f = f_over_w * W`` and the principal point at the
    image centre (pixel centres at integers: ``((W - 1) / 2, (H - 1) / 2)``)."""
    height, width = hw
    f_px = f_over_w * width
    return np.array(
        [[f_px, 0.0, (width - 1) / 2], [0.0, f_px, (height - 1) / 2], [0.0, 0.0, 1.0]], np.float32
    )


@dataclasses.dataclass(frozen=True)
class SynthesisRanges:
    """Closed intervals ``(low, high)`` the labels are drawn from (the paper's by default).

    ``f`` is normalized by the output width, ``cx`` by the width, ``cy`` by the height, ``lam``
    lives on the normalized plane. The principal point must lie inside the image."""

    f: tuple[float, float] = (0.6, 1.8)
    cx: tuple[float, float] = (0.45, 0.55)
    cy: tuple[float, float] = (0.45, 0.55)
    lam: tuple[float, float] = (-1.0, 0.0)

    def __post_init__(self):
        for name in ("f", "cx", "cy", "lam"):
            interval = getattr(self, name)
            try:
                low, high = (float(v) for v in interval)
            except (TypeError, ValueError):
                raise ValueError(
                    f"SynthesisRanges.{name} must be (low, high), got {interval!r}"
                ) from None
            if not (math.isfinite(low) and math.isfinite(high) and low <= high):
                raise ValueError(f"SynthesisRanges.{name} must be finite with low <= high")
            object.__setattr__(self, name, (low, high))
        if self.f[0] <= 0:
            raise ValueError(f"SynthesisRanges.f must be positive, got {self.f}")
        for name in ("cx", "cy"):
            low, high = getattr(self, name)
            if not 0.0 < low <= high < 1.0:
                raise ValueError(
                    f"SynthesisRanges.{name} must lie inside (0, 1), got {(low, high)}"
                )


# ---- feasibility in closed form ------------------------------------------------------------
#
# For an output pixel at pixel offset (a, b) from the principal point (output focal F pixels),
# the source direction is s_u = (a, b) / (F (1 + lam (a^2 + b^2) / F^2)). For lam <= 0 the factor
# 1 / (1 + lam r^2) grows with r, so |s_u,x| grows with |a| and with |b|: on each side the extreme
# is the corner farther from the principal point. The condition a F / (F^2 + lam R^2) <= L (L the
# source's extent on that side in normalized units, R the corner's radius in pixels) is the
# quadratic L F^2 - a F + lam L R^2 >= 0, whose larger root bounds F from below. For lam > 0 the
# factor shrinks with b, so the extreme is on the principal row or column (b = 0) and the
# condition is that the edge's distorted radius a / F stays below distort(L), or always holds when
# distort(L) has no root.


def _side_geometry(K_src, src_hw, cx, cy, out_hw):
    """Per side (left, right, top, bottom), stacked on a trailing axis of 4: the output pixel
    distance from the principal point to that edge, the squared distance to that side's farther
    corner, and the source's extent beyond its principal point in normalized units."""
    height, width = out_hw
    src_height, src_width = src_hw
    K_src = jnp.asarray(K_src, jnp.float32)
    cx_px, cy_px = jnp.asarray(cx) * width, jnp.asarray(cy) * height
    left, right = cx_px, (width - 1) - cx_px
    top, bottom = cy_px, (height - 1) - cy_px
    half_w, half_h = jnp.maximum(left, right), jnp.maximum(top, bottom)
    edge = jnp.stack([left, right, top, bottom], -1)
    across = jnp.stack([half_h, half_h, half_w, half_w], -1)
    fx, fy = K_src[..., 0, 0], K_src[..., 1, 1]
    src_cx, src_cy = K_src[..., 0, 2], K_src[..., 1, 2]
    margin = SOURCE_MARGIN_PX
    extent = jnp.stack(
        [
            (src_cx - margin) / fx,
            (src_width - 1 - margin - src_cx) / fx,
            (src_cy - margin) / fy,
            (src_height - 1 - margin - src_cy) / fy,
        ],
        -1,
    )
    return jnp.maximum(edge, 0.0), edge**2 + across**2, extent


def min_feasible_focal(K_src, src_hw, cx, cy, lam, *, out_hw):
    """Smallest normalized ``f`` for which no output pixel samples outside the source.

    Args:
      K_src: ``(..., 3, 3)`` source intrinsics in pixels; ``src_hw`` the source size.
      cx, cy, lam: output camera parameters (normalized), broadcasting with ``K_src[..., 0, 0]``.
      out_hw: output size ``(h, w)``.

    Returns:
      ``f_min (...)``: every ``f >= f_min`` is feasible (the sampled region shrinks as ``f``
      grows); ``inf`` where the source's principal point is outside it.
    """
    edge, corner_sq, extent = _side_geometry(K_src, src_hw, cx, cy, out_hw)
    lam = jnp.asarray(lam, jnp.float32)[..., None]
    has_room = extent > 0
    extent = jnp.where(has_room, extent, 1.0)
    barrel = (edge + jnp.sqrt(edge**2 - 4.0 * jnp.minimum(lam, 0.0) * extent**2 * corner_sq)) / (
        2.0 * extent
    )
    # For lam > 0: F >= edge / distort(extent), and no constraint when distort(extent) has no
    # real root (the whole ray fan fits inside the source's extent).
    discriminant = 1.0 - 4.0 * jnp.maximum(lam, 0.0) * extent**2
    fits = discriminant >= 0.0
    radius = 2.0 * extent / (1.0 + jnp.sqrt(jnp.where(fits, discriminant, 1.0)))
    pincushion = jnp.where(fits, edge / radius, 0.0)
    focal_px = jnp.where(lam <= 0.0, barrel, pincushion)
    focal_px = jnp.where(has_room, focal_px, jnp.inf)
    return jnp.max(focal_px, axis=-1) / out_hw[1]


def min_feasible_lam(K_src, src_hw, cx, cy, f, *, out_hw):
    """Most negative (strongest barrel) ``lam <= 0`` that is feasible at normalized focal ``f``.

    Per side the condition ``L F^2 - a F + lam L R^2 >= 0`` gives ``lam >= F (a - L F) / (L R^2)``.
    Returns ``lam_min (...)``, clipped to ``<= 0`` (``0`` also where even ``lam = 0`` does not fit,
    which :func:`check_source_covers` rejects on the host)."""
    edge, corner_sq, extent = _side_geometry(K_src, src_hw, cx, cy, out_hw)
    focal_px = jnp.asarray(f, jnp.float32)[..., None] * out_hw[1]
    extent = jnp.where(extent > 0, extent, jnp.inf)
    bound = focal_px * (edge - extent * focal_px) / (extent * jnp.maximum(corner_sq, 1e-12))
    return jnp.minimum(jnp.max(bound, axis=-1), 0.0)


def check_source_covers(K_src, src_hw, out_hw, ranges: SynthesisRanges, name: str = "synthesize"):
    """Raise ``ValueError`` unless every principal point in ``ranges`` is feasible without
    distortion at the largest ``f`` (host-side, for concrete ``K_src``): the sampling rule then
    always finds a feasible camera.

    Evaluated eagerly even inside a ``jit`` trace (``jax.ensure_compile_time_eval``), so that a
    concrete ``K_src`` captured by a jitted or vmapped function is checked like one passed
    eagerly; a traced ``K_src`` (an argument of the jitted function) cannot be checked on the
    host and :func:`synthesize` skips the check for it."""
    K_src = np.asarray(K_src, np.float32).reshape(-1, 3, 3)
    corners = [(cx, cy) for cx in ranges.cx for cy in ranges.cy]
    cx, cy = (np.array([c[i] for c in corners], np.float32)[:, None] for i in (0, 1))
    with jax.ensure_compile_time_eval():
        f_min = np.asarray(min_feasible_focal(K_src[None], src_hw, cx, cy, 0.0, out_hw=out_hw))
    if np.any(f_min > ranges.f[1]):
        raise ValueError(
            f"{name}: the source field of view (K_src, size {tuple(src_hw)}) is too narrow for "
            f"out_hw={tuple(out_hw)} with f <= {ranges.f[1]}: it needs f >= {f_min.max():.4g}"
        )


# ---- sampling ---------------------------------------------------------------------------


# How sample_cameras orders its draws (docs/synthesis.md, "Which parameter is drawn first").
CAMERA_DRAWS = ("lam_first", "f_first")


def sample_cameras(
    key,
    n: int,
    K_src,
    src_hw,
    *,
    out_hw=(320, 960),
    ranges=SynthesisRanges(),
    draw: str = "lam_first",
):
    """Draw ``n`` feasible cameras for sources of size ``src_hw`` with intrinsics ``K_src``.

    ``cx`` and ``cy`` are uniform in their ranges. ``draw="lam_first"`` (the default): ``lam``
    is uniform, shrunk to :func:`min_feasible_lam` at ``f_high`` where it does not fit at all,
    then ``f`` is uniform on ``[max(f_low, f_min(lam)), f_high]``: ``lam`` stays uniform, and
    ``f`` is thin where strong distortion does not fit (low ``f``). ``draw="f_first"``: ``f``
    is uniform on ``[max(f_low, f_min(0)), f_high]``, then ``lam`` is uniform on
    ``[max(lam_low, lam_min(f)), lam_high]``: ``f`` stays uniform, and the strongest ``lam`` is
    thin instead (barrel ranges only, ``lam_high <= 0``).

    Args:
      key: a typed PRNG key (``jax.random.key``).
      n: number of cameras (static).
      K_src: ``(n, 3, 3)`` or ``(3, 3)`` source intrinsics in pixels.
      src_hw, out_hw: static source and output sizes ``(h, w)``.
      ranges: :class:`SynthesisRanges`.
      draw: static, one of :data:`CAMERA_DRAWS`.

    Returns:
      ``Camera`` with fields ``(n,)`` float32, normalized for the output image.
    """
    check_camera_draw(draw, ranges)
    K_src = jnp.broadcast_to(jnp.asarray(K_src, jnp.float32), (n, 3, 3))
    key_cx, key_cy, key_lam, key_f = jax.random.split(key, 4)

    def uniform(k, interval):
        return jax.random.uniform(k, (n,), jnp.float32, interval[0], interval[1])

    def between(k, low, high):  # per-camera bounds
        return low + jax.random.uniform(k, (n,), jnp.float32) * (high - low)

    cx, cy = uniform(key_cx, ranges.cx), uniform(key_cy, ranges.cy)
    (f_low, f_high), lam_high = ranges.f, ranges.lam[1]
    if draw == "f_first":
        f_floor = min_feasible_focal(K_src, src_hw, cx, cy, lam_high, out_hw=out_hw)
        f = between(key_f, jnp.clip(f_floor, f_low, f_high), f_high)
        lam_floor = min_feasible_lam(K_src, src_hw, cx, cy, f, out_hw=out_hw)
        lam = between(key_lam, jnp.clip(lam_floor, *ranges.lam), lam_high)
        return Camera(f, cx, cy, lam)
    lam = uniform(key_lam, ranges.lam)
    lam = jnp.where(
        lam < 0,
        jnp.maximum(lam, min_feasible_lam(K_src, src_hw, cx, cy, f_high, out_hw=out_hw)),
        lam,
    )
    f_min = jnp.clip(min_feasible_focal(K_src, src_hw, cx, cy, lam, out_hw=out_hw), f_low, f_high)
    f = between(key_f, f_min, f_high)
    return Camera(f, cx, cy, lam)


def check_camera_draw(draw: str, ranges: SynthesisRanges) -> None:
    if draw not in CAMERA_DRAWS:
        raise ValueError(f"camera draw must be one of {CAMERA_DRAWS}, got {draw!r}")
    if draw == "f_first" and ranges.lam[1] > 0:
        raise ValueError(f"draw='f_first' needs barrel ranges (lam <= 0), got lam={ranges.lam}")


def random_mirror(key, images, cx, p: float):
    """Mirror each image of ``images (N, h, w, C)`` left-right with probability ``p``; its label
    ``cx (N,)`` (``cx_px / w``) follows (:func:`jaxcal.geometry.camera.mirrored_cx`); ``f``, ``cy``
    and ``lam`` do not change. A mirrored street is another plausible street (traffic on the other
    side): twice the scenes for nothing."""
    flip = jax.random.bernoulli(key, p, (images.shape[0],))
    images = jnp.where(flip[:, None, None, None], images[:, :, ::-1], images)
    return images, jnp.where(flip, mirrored_cx(cx, images.shape[2]), cx)


def box_downsample(images, factor: int):
    """``(B, H, W, C)`` -> ``(B, H / factor, W / factor, C)``, each pixel the mean of its
    ``factor x factor`` block: the area filter (``cv2.INTER_AREA``) for an integer factor.

    A sum of strided slices: XLA's CPU reduction over a reshaped block axis is several times
    slower."""
    if factor == 1:
        return images
    blocks = [images[:, i::factor, j::factor] for i in range(factor) for j in range(factor)]
    return sum(blocks) / factor**2


def synthesize(
    key,
    images,
    K_src,
    out_hw=(320, 960),
    *,
    ranges=SynthesisRanges(),
    variants: int = 1,
    supersample: int = 1,
    draw: str = "lam_first",
):
    """Warp a batch of calibrated images to random feasible cameras (the training data).

    Args:
      key: a typed PRNG key; the result is a pure function of it and the inputs.
      images: ``(B, H, W, 3)`` pinhole sources, ``uint8`` or float in ``[0, 1]``.
      K_src: ``(B, 3, 3)`` or ``(3, 3)`` their intrinsics in pixels. Captured or passed, under
        ``jit`` and ``vmap`` alike; a concrete one is checked to cover the ranges
        (:func:`check_source_covers`), a traced one is not (a source too narrow then reads
        outside itself at the widest cameras).
      out_hw: static output size ``(h, w)``.
      ranges: :class:`SynthesisRanges` (static).
      variants: static number of cameras per source (the paper draws 10).
      supersample: static integer: warp at this multiple of ``out_hw`` and reduce with
        :func:`box_downsample`. ``1`` samples each output pixel once (bilinear, the paper's
        warp): where the camera is wider than the source's pixels allow, the output aliases,
        and how much depends on ``f``: a cue to ``f`` that antialiased inputs (a photograph
        area-resized to the network's size, :mod:`jaxcal.calibration.inference`) do not have.
      draw: static: which of ``lam`` and ``f`` is drawn uniformly first (:func:`sample_cameras`).

    Returns:
      ``(images (B * variants, h, w, 3) float32 in [0, 1], cameras)``: output ``b * variants +
      v`` is variant ``v`` of source ``b``; ``cameras`` has fields ``(B * variants,)``, normalized
      for the output image. Every output pixel samples inside its source.
    """
    images = check_image(images, "synthesize", rank=4)
    K_src = check_intrinsics(K_src, "synthesize", batched=True)
    out_hw = check_hw(out_hw, "synthesize")
    if not isinstance(ranges, SynthesisRanges):
        raise ValueError(f"synthesize: ranges must be SynthesisRanges, got {type(ranges).__name__}")
    check_positive_int(variants, "synthesize: variants")
    check_positive_int(supersample, "synthesize: supersample")
    warp_hw = (out_hw[0] * supersample, out_hw[1] * supersample)
    batch, src_h, src_w = images.shape[:3]
    if K_src.ndim == 3 and K_src.shape[0] != batch:
        raise ValueError(f"synthesize: K_src has {K_src.shape[0]} matrices for {batch} images")
    if _is_concrete(K_src):
        check_source_covers(K_src, (src_h, src_w), warp_hw, ranges)
    source = jnp.arange(batch * variants, dtype=jnp.int32) // variants
    K_each = jnp.broadcast_to(K_src, (batch, 3, 3))[source]
    cameras = sample_cameras(
        key, batch * variants, K_each, (src_h, src_w), out_hw=warp_hw, ranges=ranges, draw=draw
    )
    source_x, source_y, _ = distortion_map(K_each, cameras, warp_hw)
    warped, _ = sample_image_stack(images, source[:, None, None], source_x, source_y)
    if supersample > 1:
        # The block mean moves pixel centres ((x + 0.5) / s - 0.5): the labels follow.
        warped, cameras = box_downsample(warped, supersample), cameras.resize(warp_hw, out_hw)
    return warped, cameras


# ---- how far the labels are from uniform (docs/synthesis.md) ------------------------------


def required_source_extent(out_hw=(320, 960), ranges=SynthesisRanges()) -> dict:
    """The source field of view that makes the whole box of ``ranges`` feasible.

    The hardest camera is ``f = f_low`` with the strongest barrel ``lam = min(lam_low, 0)`` and
    the principal point at a corner of its range. Returns, per side, the normalized extent
    ``tan(angle)`` the source must cover beyond its principal point (``inf`` if a corner's ray
    reaches the pole ``1 + lam r^2 <= 0``), and the full horizontal / vertical angles in degrees
    for a source whose principal point is at its centre."""
    height, width = out_hw
    focal_px = ranges.f[0] * width
    lam = min(ranges.lam[0], 0.0)
    need = {"left": 0.0, "right": 0.0, "top": 0.0, "bottom": 0.0}
    for cx in ranges.cx:
        for cy in ranges.cy:
            sides = {
                "left": (cx * width, max(cy * height, height - 1 - cy * height)),
                "right": (width - 1 - cx * width, max(cy * height, height - 1 - cy * height)),
                "top": (cy * height, max(cx * width, width - 1 - cx * width)),
                "bottom": (height - 1 - cy * height, max(cx * width, width - 1 - cx * width)),
            }
            for side, (edge, across) in sides.items():
                denominator = focal_px**2 + lam * (edge**2 + across**2)
                extent = math.inf if denominator <= 0 else edge * focal_px / denominator
                need[side] = max(need[side], extent)
    half_x = max(need["left"], need["right"])
    half_y = max(need["top"], need["bottom"])
    return {
        "extent": need,
        "horizontal_fov_deg": 2.0 * math.degrees(math.atan(half_x)),
        "vertical_fov_deg": 2.0 * math.degrees(math.atan(half_y)),
    }


def reachable_fraction(K_src, src_hw, *, out_hw=(320, 960), ranges=SynthesisRanges(), samples=0):
    """Fraction of the box ``f x cx x cy x lam`` whose cameras are feasible for this source.

    Feasible ``f`` form the interval ``[f_min, f_high]``, so the fraction is the mean over
    ``(cx, cy, lam)`` of its relative length; the mean is taken on a 9x9x201 lattice (midpoint
    rule), or over ``samples`` uniform draws when ``samples > 0``. Also returns the fraction of
    ``lam`` values for which some ``f`` fits (``lam_reachable``)."""
    if samples > 0:
        keys = jax.random.split(jax.random.key(0), 3)
        cx, cy, lam = (
            np.asarray(jax.random.uniform(k, (samples,), jnp.float32, *interval))
            for k, interval in zip(keys, (ranges.cx, ranges.cy, ranges.lam), strict=True)
        )
    else:
        cx, cy, lam = (
            np.linspace(*interval, count, dtype=np.float32)
            for interval, count in ((ranges.cx, 9), (ranges.cy, 9), (ranges.lam, 201))
        )
        cx, cy, lam = (v.ravel() for v in np.meshgrid(cx, cy, lam, indexing="ij"))
    f_min = np.asarray(min_feasible_focal(K_src, src_hw, cx, cy, lam, out_hw=out_hw))
    f_low, f_high = ranges.f
    span = max(f_high - f_low, 1e-12)
    length = np.clip(f_high - np.maximum(f_min, f_low), 0.0, None) / span
    if f_high == f_low:
        length = (f_min <= f_high).astype(np.float64)
    return {"box": float(length.mean()), "lam_reachable": float((f_min <= f_high).mean())}


def label_statistics(
    key,
    K_src,
    src_hw,
    *,
    out_hw=(320, 960),
    ranges=SynthesisRanges(),
    n=200_000,
    bins=12,
    draw="lam_first",
) -> dict:
    """Quantiles and histograms of ``n`` sampled labels against the uniform distribution.

    For each parameter: quantiles at 5, 25, 50, 75, 95 % (uniform would give
    ``low + q (high - low)``), the histogram over ``bins`` equal bins as fractions, and the
    Kolmogorov-Smirnov distance to the uniform distribution on the range; ``draw`` as in
    :func:`sample_cameras`."""
    cameras = sample_cameras(key, n, K_src, src_hw, out_hw=out_hw, ranges=ranges, draw=draw)
    report = {}
    for name in ("f", "cx", "cy", "lam"):
        values = np.sort(np.asarray(getattr(cameras, name), np.float64))
        low, high = getattr(ranges, name)
        width = max(high - low, 1e-12)
        uniform_cdf = np.clip((values - low) / width, 0.0, 1.0)
        empirical = np.arange(1, n + 1) / n
        ks = float(np.max(np.maximum(empirical - uniform_cdf, uniform_cdf - (empirical - 1 / n))))
        histogram, _ = np.histogram(values, bins=bins, range=(low, high))
        report[name] = {
            "quantiles": {str(q): float(np.quantile(values, q / 100)) for q in (5, 25, 50, 75, 95)},
            "histogram": (histogram / n).round(4).tolist(),
            "ks_to_uniform": ks,
            "min": float(values[0]),
            "max": float(values[-1]),
        }
    return report


def _save_figure(path, K_src, src_hw, *, out_hw, ranges, key, draw="lam_first"):
    """Histograms of sampled f and lam and the feasible region of (f, lam) at the centre."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cameras = sample_cameras(key, 200_000, K_src, src_hw, out_hw=out_hw, ranges=ranges, draw=draw)
    figure, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for axis, name in zip(axes[:2], ("f", "lam"), strict=True):
        axis.hist(
            np.asarray(getattr(cameras, name)),
            bins=48,
            range=getattr(ranges, name),
            density=True,
            color="tab:blue",
        )
        low, high = getattr(ranges, name)
        axis.axhline(1 / (high - low), color="k", lw=1, ls="--", label="uniform")
        axis.set_title(f"sampled {name}")
        axis.legend()
    lam = np.linspace(*ranges.lam, 200, dtype=np.float32)
    for cx, cy, style in ((0.5, 0.5, "-"), (ranges.cx[0], ranges.cy[1], "--")):
        f_min = np.asarray(min_feasible_focal(K_src, src_hw, cx, cy, lam, out_hw=out_hw))
        axes[2].plot(lam, np.clip(f_min, *ranges.f), style, label=f"f_min at c=({cx}, {cy})")
    axes[2].set_xlabel("lam")
    axes[2].set_ylabel("f")
    axes[2].set_ylim(*ranges.f)
    axes[2].set_title("feasible: f above the curve")
    axes[2].legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=80)


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog="python -m jaxcal.synthesis.synth",
        description="How far the sampled labels are from uniform (default: a KITTI source).",
    )
    parser.add_argument("--n", type=int, default=200_000, help="labels to sample")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--figure", help="write the histograms to this PNG (needs matplotlib)")
    parser.add_argument(
        "--source", type=float, nargs=3, metavar=("H", "W", "F_OVER_W"),
        help="a centred pinhole source of this size and f_px / W instead of KITTI's camera",
    )  # fmt: skip
    parser.add_argument("--out-hw", type=int, nargs=2, default=(320, 960), metavar=("H", "W"))
    parser.add_argument("--focal-range", type=float, nargs=2, metavar=("LOW", "HIGH"))
    parser.add_argument("--draw", choices=CAMERA_DRAWS, default="lam_first")
    args = parser.parse_args(argv)
    if args.n < 1:
        parser.error("--n must be >= 1")
    try:
        ranges = (
            SynthesisRanges() if args.focal_range is None else SynthesisRanges(f=args.focal_range)
        )
        check_camera_draw(args.draw, ranges)
    except ValueError as error:
        parser.error(str(error))
    out_hw = tuple(args.out_hw)
    if args.source is None:
        K_src, src_hw = kitti_intrinsics(), KITTI_HW
    else:
        src_hw = (int(args.source[0]), int(args.source[1]))
        K_src = centred_intrinsics(src_hw, args.source[2])
    key = jax.random.key(args.seed)
    stats = label_statistics(
        key, K_src, src_hw, out_hw=out_hw, ranges=ranges, n=args.n, draw=args.draw
    )
    reach = reachable_fraction(K_src, src_hw, out_hw=out_hw, ranges=ranges)
    need = required_source_extent(out_hw, ranges)
    print(
        f"source {src_hw[1]}x{src_hw[0]} f={K_src[0, 0]:.1f} c=({K_src[0, 2]:.1f}, "
        f"{K_src[1, 2]:.1f}) -> output {out_hw[1]}x{out_hw[0]}, f in {ranges.f}, {args.draw}"
    )
    print(f"{'label':>5} {'q05':>8} {'q25':>8} {'q50':>8} {'q75':>8} {'q95':>8} {'KS':>6}")
    for name, entry in stats.items():
        q = entry["quantiles"]
        print(
            f"{name:>5} " + " ".join(f"{q[k]:8.4f}" for k in q) + f" {entry['ks_to_uniform']:6.3f}"
        )
    print(f"feasible fraction of the (f, cx, cy, lam) box: {reach['box']:.3f}")
    print(f"lam values with some feasible f: {reach['lam_reachable']:.3f}")
    print(
        f"full ranges need a source extent tan = {need['extent']} "
        f"(horizontal {need['horizontal_fov_deg']:.1f} deg, vertical "
        f"{need['vertical_fov_deg']:.1f} deg)"
    )
    print("wider pinhole sources of the same size (principal point at the centre):")
    print(f"{'f_src / W':>10} {'hfov deg':>9} {'vfov deg':>9} {'box':>6} {'lam reachable':>14}")
    for f_over_w in (0.58, 0.45, 0.35, 0.25, 0.15):
        wide = centred_intrinsics(src_hw, f_over_w)
        fraction = reachable_fraction(wide, src_hw, out_hw=out_hw, ranges=ranges)
        hfov = 2 * math.degrees(math.atan(0.5 / f_over_w))
        vfov = 2 * math.degrees(math.atan(0.5 * src_hw[0] / (f_over_w * src_hw[1])))
        print(
            f"{f_over_w:10.2f} {hfov:9.1f} {vfov:9.1f} {fraction['box']:6.3f} "
            f"{fraction['lam_reachable']:14.3f}"
        )
    if args.figure:
        _save_figure(
            args.figure, K_src, src_hw, out_hw=out_hw, ranges=ranges, key=key, draw=args.draw
        )
        print(f"wrote {args.figure}")
    print(json.dumps({"labels": stats, "reachable": reach, "required_source": need}))


if __name__ == "__main__":
    main()
