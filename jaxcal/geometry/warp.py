"""Differentiable image warps for the division model: a gather-based bilinear sampler and the
pull warps that add or remove distortion.

Conventions (DESIGN.md): images are ``(H, W, C)``; ``uint8`` images are read as ``value / 255``
and every result is ``float32`` in ``[0, 1]`` for such input. Pixel centres are at integers,
``(0, 0)`` is the centre of the top-left pixel (OpenCV), coordinates are ``(x, y)`` and sizes
``hw = (height, width)``.

Sampling is bilinear between the four pixel centres around a point. A point is *valid* iff all
four are inside the image, i.e. ``0 <= x <= W - 1`` and ``0 <= y <= H - 1``; an invalid point
reads ``0`` (there is no border extrapolation). Warps are pull (backward) maps: every output
pixel computes the source point it comes from, so distortion, crop and resize are one warp.

The sampler reads the 2x2 neighbourhood of every point with four gathers of ``C`` contiguous
values straight from the (possibly ``uint8``) image, at one flat index per point computed in the
same fusion as the sampling map: no index array and no float copy of the image is materialized
(docs/performance.md lists what was measured to get there).
Everything is pure ``jnp``: ``jit``, ``vmap`` and ``grad`` (with respect to the image, the
coordinates and the camera parameters) work; the public functions check concrete input on the
host and raise ``ValueError`` for bad input before tracing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.geometry.camera import PARAMETER_NAMES, Camera
from jaxcal.geometry.distortion import MIN_DENOMINATOR, MIN_DISCRIMINANT

# uint8 -> [0, 1]. XLA itself turns ``x / 255`` into ``x * (1 / 255)``; writing the product keeps
# this module bit-identical to ``image.astype(jnp.float32) / 255`` computed by JAX.
UINT8_TO_UNIT = np.float32(1.0 / 255.0)


# ---- host-side input checks ----------------------------------------------------------------


def _is_concrete(value) -> bool:
    return not isinstance(value, jax.core.Tracer)


def check_image(image, name: str, *, rank: int = 3):
    """``image`` as an array of ``rank`` dimensions and dtype ``uint8`` or floating, at least
    2x2 pixels; raises ``ValueError`` naming ``name`` otherwise."""
    if not hasattr(image, "dtype"):
        image = np.asarray(image)
    if image.ndim != rank:
        layout = "(H, W, C)" if rank == 3 else "(B, H, W, C)"
        raise ValueError(f"{name}: image must be {layout}, got shape {tuple(image.shape)}")
    if image.dtype != jnp.uint8 and not jnp.issubdtype(image.dtype, jnp.floating):
        raise ValueError(f"{name}: image dtype must be uint8 or floating, got {image.dtype}")
    if image.shape[-3] < 2 or image.shape[-2] < 2:
        raise ValueError(f"{name}: image must be at least 2x2 pixels, got {tuple(image.shape)}")
    return image


def check_hw(hw, name: str) -> tuple[int, int]:
    """``hw`` as a ``(height, width)`` tuple of ints >= 2 (a static shape)."""
    try:
        height, width = (int(v) for v in hw)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: size must be (height, width), got {hw!r}") from None
    if height < 2 or width < 2 or (height, width) != tuple(hw):
        raise ValueError(f"{name}: size must be two integers >= 2, got {hw!r}")
    return height, width


def check_positive_int(value, name: str) -> int:
    """``value`` if it is an ``int`` >= 1 (not a ``bool``, not a float); ``ValueError`` naming
    ``name`` otherwise."""
    if not isinstance(value, int) or isinstance(value, bool) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def check_intrinsics(K, name: str, *, batched: bool = False):
    """``K`` as a float32 array ``(3, 3)`` (or ``(B, 3, 3)`` with ``batched``), finite with
    positive focal lengths when concrete (captured by a jitted function included: the
    conversion runs eagerly, so the array stays concrete and checkable)."""
    if _is_concrete(K):
        with jax.ensure_compile_time_eval():
            K = jnp.asarray(K, jnp.float32)
    else:
        K = jnp.asarray(K, jnp.float32)
    if K.shape[-2:] != (3, 3) or K.ndim not in ((2, 3) if batched else (2,)):
        expected = "(3, 3) or (B, 3, 3)" if batched else "(3, 3)"
        raise ValueError(f"{name}: K_src must be {expected}, got shape {tuple(K.shape)}")
    if _is_concrete(K):
        values = np.asarray(K)
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{name}: K_src must be finite, got {values.tolist()}")
        if np.any(values[..., 0, 0] <= 0) or np.any(values[..., 1, 1] <= 0):
            raise ValueError(f"{name}: K_src focal lengths must be positive")
    return K


def check_camera(camera, name: str) -> Camera:
    """A ``Camera`` with scalar fields (vmap for batches), finite with ``f > 0`` when concrete."""
    if not isinstance(camera, Camera):
        raise ValueError(f"{name}: camera must be a jaxcal.Camera, got {type(camera).__name__}")
    # The fields are checked, not converted: Python floats stay Python floats so that the map
    # computes f * W exactly as ``camera.K`` does (the lam = 0 identity is bit-exact).
    fields = {k: getattr(camera, k) for k in PARAMETER_NAMES}
    for field, value in fields.items():
        if np.ndim(value) != 0:
            raise ValueError(
                f"{name}: camera.{field} must be a scalar (vmap over a batch), got shape "
                f"{tuple(np.shape(value))}"
            )
    if all(_is_concrete(v) for v in fields.values()):
        camera.validate(name)
    return camera


# ---- the sampler -------------------------------------------------------------------------


def sample_image_stack(images, image_index, x, y):
    """Bilinear samples from a stack of images, each point reading the image it names.

    Args:
      images: ``(B, H, W, C)`` ``uint8`` (read as ``value / 255``) or floating.
      image_index: integer array broadcasting against ``x``: which image each point reads.
      x, y: pixel coordinates, arrays of one shape ``S``.

    Returns:
      ``(values (*S, C) float32, valid S bool)``; invalid points (outside ``[0, W-1] x [0, H-1]``)
      read ``0``. Coordinates must not be NaN (a NaN point reads NaN; :func:`bilinear_sample`
      sanitizes them, the warps' maps are finite by construction). Gradients flow to floating
      images and to ``x``, ``y``.
    """
    images = jnp.asarray(images)
    _, height, width, channels = images.shape
    valid = (x >= 0) & (x <= width - 1) & (y >= 0) & (y <= height - 1)
    # Clamping (not selecting) keeps the loop free of selects and makes infinite or huge
    # coordinates harmless; the last row and column reuse the 2x2 window before them.
    x = jnp.clip(x, 0.0, width - 1.0)
    y = jnp.clip(y, 0.0, height - 1.0)
    x0 = jnp.minimum(jnp.floor(x), width - 2.0)
    y0 = jnp.minimum(jnp.floor(y), height - 2.0)
    wx = (x - x0)[..., None]
    wy = (y - y0)[..., None]
    # One flat index per point into the (B * H * W, C) pixel list: no stacked index array, and
    # each gather reads C contiguous bytes of the uint8 image (no float copy of it).
    top_left = (jnp.asarray(image_index, jnp.int32) * height + y0.astype(jnp.int32)) * width + (
        x0.astype(jnp.int32)
    )
    pixels = images.reshape(-1, channels)

    def read(index):
        return pixels.at[index].get(mode="promise_in_bounds").astype(jnp.float32)

    # Weighted (not incremental) form: an integer coordinate returns its pixel exactly.
    top = read(top_left) * (1.0 - wx) + read(top_left + 1) * wx
    bottom = read(top_left + width) * (1.0 - wx) + read(top_left + width + 1) * wx
    # Masking by a product, not a select: XLA's CPU loop then has no branch per pixel (about 1.5x
    # faster); the masked values are finite because the coordinates were clamped above.
    scale = valid.astype(jnp.float32)
    if images.dtype == jnp.uint8:
        scale = scale * UINT8_TO_UNIT
    return (top * (1.0 - wy) + bottom * wy) * scale[..., None], valid


def bilinear_sample(image, xy):
    """Bilinear samples of one image at pixel coordinates.

    Args:
      image: ``(H, W, C)`` ``uint8`` (read as ``value / 255``) or floating.
      xy: ``(..., 2)`` pixel coordinates ``(x, y)``.

    Returns:
      ``(values (..., C) float32, valid (...))``, see :func:`sample_image_stack`; non-finite
      coordinates are invalid and read ``0``.
    """
    image = check_image(image, "bilinear_sample")
    xy = jnp.asarray(xy, jnp.float32)
    if xy.ndim < 1 or xy.shape[-1] != 2:
        raise ValueError(f"bilinear_sample: xy must be (..., 2), got shape {tuple(xy.shape)}")
    # NaN coordinates become an invalid point (-1) before the sampler sees them.
    x, y = (jnp.where(jnp.isnan(v), -1.0, v) for v in (xy[..., 0], xy[..., 1]))
    return sample_image_stack(image[None], 0, x, y)


# ---- the sampling maps (pure, broadcast over batched cameras) -----------------------------


def _output_grid(out_hw, camera: Camera):
    """Output pixel centres ``x (1, w)``, ``y (h, 1)``, their normalized coordinates
    ``(s_x (*S, 1, w), s_y (*S, h, 1))`` for cameras of batch shape ``S``, and the pixel
    parameters ``(f_px, cx_px, cy_px)`` shaped ``(*S, 1, 1)``.

    Kept separable (a row and a column, broadcast on use): the maps below are written per
    component rather than through the ``(..., 2)`` point functions of
    ``jaxcal.geometry.distortion``, whose
    stack and ``|s|^2`` reduction XLA would materialize as full-size arrays."""
    height, width = out_hw
    f_px, cx_px, cy_px = (
        jnp.asarray(v, jnp.float32)[..., None, None] for v in camera.pixel_params(out_hw)
    )
    x = jnp.arange(width, dtype=jnp.float32)[None, :]
    y = jnp.arange(height, dtype=jnp.float32)[:, None]
    return x, y, ((x - cx_px) / f_px, (y - cy_px) / f_px), (f_px, cx_px, cy_px)


def _lam(camera: Camera):
    return jnp.asarray(camera.lam, jnp.float32)[..., None, None]


def distortion_map(K_src, camera: Camera, out_hw):
    """Source pixel of every output pixel of ``distort_image``.

    Output pixel -> distorted normalized ``s_d`` (``camera`` at ``out_hw``) ->
    ``s_u = s_d / (1 + lam |s_d|^2)`` -> source pixel ``c_src + f_src s_u`` (with ``K_src``'s
    ``fx``, ``fy``, ``cx``, ``cy``).

    Args:
      K_src: ``(*S, 3, 3)`` pinhole intrinsics of the source, in source pixels.
      camera: fields of batch shape ``S`` (scalars for one image).
      out_hw: static ``(h, w)``.

    Returns:
      ``(x, y, valid)``, each ``(*S, h, w)``: source pixel coordinates, and ``False`` where the
      output pixel's ray is at or behind the image plane (``1 + lam |s_d|^2 <= 1e-6``, the same
      pole as :func:`jaxcal.geometry.distortion.undistort_with_valid`).
    """
    x, y, (s_x, s_y), (f_px, cx_px, cy_px) = _output_grid(out_hw, camera)
    denominator = 1.0 + _lam(camera) * (s_x * s_x + s_y * s_y)
    valid = denominator > MIN_DENOMINATOR
    scale = 1.0 / jnp.where(valid, denominator, 1.0)
    fx, fy = K_src[..., 0, 0, None, None], K_src[..., 1, 1, None, None]
    cx_src, cy_src = K_src[..., 0, 2, None, None], K_src[..., 1, 2, None, None]
    # Written as an offset from the output pixel, c_src + f_src s_u = x + (c_src - c) +
    # (f_src - f) s_u + f (scale - 1) s_d, so that lam = 0 with K_src == camera.K(out_hw) maps
    # every pixel to itself exactly: each term is a product with an exact 0 (also under FMA).
    source_x = x + (cx_src - cx_px) + (fx - f_px) * (s_x * scale) + f_px * (scale - 1.0) * s_x
    source_y = y + (cy_src - cy_px) + (fy - f_px) * (s_y * scale) + f_px * (scale - 1.0) * s_y
    return source_x, source_y, valid


def undistortion_map(camera: Camera, hw):
    """Source pixel of every output pixel of ``undistort_image``: output (pinhole, the camera's
    ``K``) -> ``s_u`` -> ``s_d = 2 s_u / (1 + sqrt(1 - 4 lam |s_u|^2))`` -> pixel.

    Returns ``(x, y, valid)``, each ``(*S, h, w)``; ``valid`` is ``False`` where pincushion
    ``lam > 0`` has no real root (there the point is placed on the boundary circle, ``2 s_u``,
    finite, as :func:`jaxcal.geometry.distortion.distort` does)."""
    x, y, (s_x, s_y), (f_px, _, _) = _output_grid(hw, camera)
    discriminant = 1.0 - 4.0 * _lam(camera) * (s_x * s_x + s_y * s_y)
    valid = discriminant >= 0.0
    # Double where: the clamped sqrt keeps the gradient finite at and beyond the valid radius.
    root = jnp.where(
        valid, jnp.sqrt(jnp.where(valid, jnp.maximum(discriminant, MIN_DISCRIMINANT), 1.0)), 0.0
    )
    # s_d - s_u = s_u (2 / (1 + root) - 1) = s_u (1 - root) / (1 + root): exactly 0 at lam = 0.
    stretch = f_px * (1.0 - root) / (1.0 + root)
    return x + stretch * s_x, y + stretch * s_y, valid


# ---- public warps ------------------------------------------------------------------------


def _outside_where_not(valid, x):
    """Move the points of an invalid map outside the image, so that the sampler's own mask
    covers both (one mask, no second select over the output)."""
    return jnp.where(valid, x, -1.0)


def distort_image(image, K_src, camera: Camera, out_hw):
    """Render what ``camera`` (distortion, intrinsics, size ``out_hw``) sees, from a pinhole image.

    Distortion, crop and resize are one pull warp (see :func:`distortion_map`); a ``camera``
    whose field of view exceeds the source's leaves invalid pixels.

    Args:
      image: ``(H, W, C)`` pinhole source, ``uint8`` or float in ``[0, 1]``.
      K_src: ``(3, 3)`` the source's intrinsics in pixels.
      camera: ``Camera`` with scalar fields, in the output's normalized convention.
      out_hw: static output size ``(h, w)``.

    Returns:
      ``(image (h, w, C) float32, valid (h, w) bool)``; invalid pixels are ``0``.
    """
    image = check_image(image, "distort_image")
    K_src = check_intrinsics(K_src, "distort_image")
    camera = check_camera(camera, "distort_image")
    out_hw = check_hw(out_hw, "distort_image")
    source_x, source_y, ray_valid = distortion_map(K_src, camera, out_hw)
    return sample_image_stack(image[None], 0, _outside_where_not(ray_valid, source_x), source_y)


def undistort_image(image, camera: Camera):
    """Remove ``camera``'s distortion: the pinhole image with the same ``K`` and size.

    Args:
      image: ``(H, W, C)`` distorted image, ``uint8`` or float in ``[0, 1]``.
      camera: ``Camera`` with scalar fields, in this image's normalized convention.

    Returns:
      ``(image (H, W, C) float32, valid (H, W) bool)``: ``valid`` is ``False`` (and the pixel
      ``0``) where the source point falls outside the image or, for pincushion ``lam > 0``,
      beyond the valid radius ``|s_u| > 1 / (2 sqrt(lam))`` where the closed form has no root.
    """
    image = check_image(image, "undistort_image")
    camera = check_camera(camera, "undistort_image")
    source_x, source_y, root_valid = undistortion_map(camera, image.shape[:2])
    return sample_image_stack(image[None], 0, _outside_where_not(root_valid, source_x), source_y)
