"""Photometric domain randomization of training images: colour, sensor, optics, compression.

The synthetic images (:func:`jaxcal.synthesize`) are clean renderings; real photographs went
through a lens, a sensor, an image processor and a JPEG encoder. :func:`augment` draws, per
image and per transform, whether the transform applies (its own probability) and how strongly,
and applies them in the order a camera does:

1. optics: isotropic Gaussian blur (separable), a small symmetric motion-blur kernel, vignetting;
2. colour: white-balance gains, saturation, hue rotation, brightness, contrast (one 3x3 matrix and
   an offset per image), gamma, a slight additive colour cast;
3. sensor: Gaussian read noise plus signal-dependent shot noise, blotchy chroma noise,
   quantization to 8 bits;
4. processing: unsharp masking, as a camera's image processor sharpens (off by default);
5. compression: JPEG-like 8x8 block DCT on YCbCr (4:2:0 chroma), quantized with the standard
   tables scaled by a random quality, decoded.

**Geometry stays true.** The labels are the camera of the image, so no transform may move image
content. The blur and sharpening kernels are symmetric about their centre (the centroid of an
edge's gradient does not move); vignetting is a smooth radial gain (it scales intensities, it moves
nothing); the JPEG grid is the image's own pixel grid. Chromatic aberration is left out on
purpose: lateral aberration is a per-channel radial magnification, i.e. a distortion cue of its
own that would disagree with the ``lam`` label. Motion blur is a centred line kernel of at most
``MAX_MOTION_BLUR_PX`` pixels (default 2): a real dash-cam's exposure smear is one-sided and
shifts edges by half its length, which this deliberately does not imitate.

Conventions: images ``(B, H, W, 3)`` float in ``[0, 1]`` (``uint8`` is read as ``value / 255``),
every pixel valid (what :func:`jaxcal.synthesize` returns); the output is ``float32`` in
``[0, 1]``. Everything is pure ``jnp``, vmapped over the batch in :func:`augment`, jit-able with
the config static, and a pure function of the key. Transforms with probability 0 are not even
traced, and :meth:`AugmentConfig.none` is exactly the identity.

docs/augment.md shows examples (``python -m jaxcal.demo --augment-sheet FILE``) and the checks
against OpenCV's JPEG codec.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.geometry.warp import UINT8_TO_UNIT, check_image

# The strongest blurs a config may ask for; kernel sizes follow statically from the config (a
# Gaussian is truncated at 3 sigma).
MAX_BLUR_SIGMA_PX = 3.0
MAX_MOTION_BLUR_PX = 4.0
MAX_SHARPEN = 4.0

# ITU-R BT.601 luma weights: JPEG's (JFIF) YCbCr and the grey of the saturation blend.
LUMA = np.array([0.299, 0.587, 0.114], np.float64)
_RGB_TO_YCBCR = np.array(
    [[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5], [0.5, -0.418688, -0.081312]], np.float64
)
_YCBCR_TO_RGB = np.array(
    [[1.0, 0.0, 1.402], [1.0, -0.344136, -0.714136], [1.0, 1.772, 0.0]], np.float64
)
# YIQ: hue is the angle in the (I, Q) plane, Y the luma above.
_RGB_TO_YIQ = np.array(
    [[0.299, 0.587, 0.114], [0.595716, -0.274453, -0.321263], [0.211456, -0.522591, 0.311135]],
    np.float64,
)


def _hue_parts() -> tuple[np.ndarray, np.ndarray]:
    """The RGB images of the (I, Q) rotation generator ``J`` and of ``J^2`` (YIQ conjugated)."""
    generator = np.array([[0, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)
    from_yiq = np.linalg.inv(_RGB_TO_YIQ)
    return from_yiq @ generator @ _RGB_TO_YIQ, from_yiq @ generator @ generator @ _RGB_TO_YIQ


_HUE_PARTS = _hue_parts()

# ITU-T T.81 Annex K tables (what libjpeg scales by quality).
JPEG_LUMA_TABLE = np.array(
    [
        [16, 11, 10, 16, 24, 40, 51, 61],
        [12, 12, 14, 19, 26, 58, 60, 55],
        [14, 13, 16, 24, 40, 57, 69, 56],
        [14, 17, 22, 29, 51, 87, 80, 62],
        [18, 22, 37, 56, 68, 109, 103, 77],
        [24, 35, 55, 64, 81, 104, 113, 92],
        [49, 64, 78, 87, 103, 121, 120, 101],
        [72, 92, 95, 98, 112, 100, 103, 99],
    ],
    np.int32,
)
JPEG_CHROMA_TABLE = np.array(
    [
        [17, 18, 24, 47, 99, 99, 99, 99],
        [18, 21, 26, 66, 99, 99, 99, 99],
        [24, 26, 56, 99, 99, 99, 99, 99],
        [47, 66, 99, 99, 99, 99, 99, 99],
        [99, 99, 99, 99, 99, 99, 99, 99],
        [99, 99, 99, 99, 99, 99, 99, 99],
        [99, 99, 99, 99, 99, 99, 99, 99],
        [99, 99, 99, 99, 99, 99, 99, 99],
    ],
    np.int32,
)


def _dct_matrix(n: int = 8) -> np.ndarray:
    """Orthonormal DCT-II ``D``: ``coefficients = D @ block @ D.T``, inverse ``D.T @ c @ D``."""
    k, i = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    matrix = np.cos(np.pi * (2 * i + 1) * k / (2 * n)) * np.sqrt(2.0 / n)
    matrix[0] /= np.sqrt(2.0)
    return matrix


_DCT8 = _dct_matrix(8).astype(np.float32)


# ---- the configuration ----------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    """Per transform: ``p_<name>``, the probability that it applies to an image, and its strength.

    Strengths (each image draws its own value uniformly in the stated range):

    - ``brightness`` s: gain in ``[1 - s, 1 + s]``; ``contrast`` s: blend with the mean luma,
      factor in ``[1 - s, 1 + s]``; ``saturation`` s: blend with the grey image, factor in
      ``[1 - s, 1 + s]`` (torchvision's ``ColorJitter`` conventions);
    - ``hue`` s: rotation of the chroma plane (YIQ) by ``[-s, s]`` turns, luma unchanged;
    - ``gamma`` s: exponent ``exp(u)``, ``u`` in ``[-s, s]``;
    - ``white_balance`` s: red and blue gains ``exp(u)`` relative to green, ``u`` in ``[-s, s]``;
    - ``colour_cast`` s: a per-channel offset in ``[-s, s]``;
    - ``read_noise`` s: Gaussian sigma in ``[0, s]``; ``shot_noise`` s: signal-dependent sigma
      ``k sqrt(value)`` with ``k`` in ``[0, s]`` (both under ``p_noise``);
    - ``chroma_noise`` s: sigma in ``[0, s]`` of Cb/Cr noise drawn at half resolution (blotches
      of 2x2 pixels, as demosaicing leaves them);
    - ``p_quantize``: round to multiples of 1/255 (a JPEG-compressed image is rounded anyway);
    - ``blur_sigma`` (low, high): Gaussian sigma in pixels, at most ``MAX_BLUR_SIGMA_PX``;
    - ``motion_blur`` s: length in pixels of a centred line kernel at a random angle, in
      ``[0, s]``, at most ``MAX_MOTION_BLUR_PX``;
    - ``vignette`` s: the gain at the farthest corner in ``[1 - s, 1]`` (a ``cos^4``-like
      ``1 / (1 + a rho^2)^2`` falloff);
    - ``sharpen`` s: unsharp-mask amount in ``[0, s]`` (``image + amount (image - blurred)``,
      at most ``MAX_SHARPEN``) with a Gaussian of ``sharpen_sigma`` pixels. A rendering shrunk
      little to the network's input is softer than one shrunk much, which ties sharpness to
      ``f`` in synthetic data; photographs come sharpened by the camera to varying degrees.
    - ``jpeg_quality`` (low, high): integer libjpeg quality; ``jpeg_chroma_subsampling`` 4:2:0
      (OpenCV's and most cameras' default) or 4:4:4.

    The defaults are the recommended training strengths for network inputs of 128x384 to
    320x960 (docs/augment.md says why); :meth:`none` disables everything.
    """

    p_brightness: float = 0.8
    brightness: float = 0.3
    p_contrast: float = 0.8
    contrast: float = 0.3
    p_saturation: float = 0.8
    saturation: float = 0.4
    p_hue: float = 0.3
    hue: float = 0.03
    p_gamma: float = 0.5
    gamma: float = 0.25
    p_white_balance: float = 0.5
    white_balance: float = 0.15
    p_colour_cast: float = 0.3
    colour_cast: float = 0.03
    p_noise: float = 0.7
    read_noise: float = 0.02
    shot_noise: float = 0.04
    p_chroma_noise: float = 0.3
    chroma_noise: float = 0.015
    p_quantize: float = 0.5
    p_blur: float = 0.5
    blur_sigma: tuple[float, float] = (0.3, 0.8)
    p_motion_blur: float = 0.1
    motion_blur: float = 2.0
    p_vignette: float = 0.4
    vignette: float = 0.3
    # Off unless asked for: configs stored before it existed must draw what they drew.
    p_sharpen: float = 0.0
    sharpen: float = 1.5
    sharpen_sigma: float = 1.0
    p_jpeg: float = 0.5
    jpeg_quality: tuple[int, int] = (40, 95)
    jpeg_chroma_subsampling: bool = True

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name.startswith("p_") and not (
                isinstance(value, int | float) and 0.0 <= value <= 1.0
            ):
                raise ValueError(f"AugmentConfig.{field.name} must be in [0, 1], got {value!r}")
        limits = {
            "brightness": 1.0,
            "contrast": 1.0,
            "saturation": 1.0,
            "hue": 0.5,
            "gamma": 2.0,
            "white_balance": 1.0,
            "colour_cast": 0.5,
            "read_noise": 0.5,
            "shot_noise": 0.5,
            "chroma_noise": 0.5,
            "motion_blur": MAX_MOTION_BLUR_PX,
            "vignette": 0.95,
            "sharpen": MAX_SHARPEN,
        }
        for name, limit in limits.items():
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 <= value <= limit):
                raise ValueError(f"AugmentConfig.{name} must be in [0, {limit}], got {value!r}")
        low, high = _interval(self, "blur_sigma", float)
        if not 0.0 <= low <= high <= MAX_BLUR_SIGMA_PX:
            raise ValueError(
                f"AugmentConfig.blur_sigma must satisfy 0 <= low <= high <= {MAX_BLUR_SIGMA_PX}, "
                f"got {self.blur_sigma!r}"
            )
        if not (
            isinstance(self.sharpen_sigma, int | float)
            and 0.0 < self.sharpen_sigma <= MAX_BLUR_SIGMA_PX
        ):
            raise ValueError(
                f"AugmentConfig.sharpen_sigma must be in (0, {MAX_BLUR_SIGMA_PX}], "
                f"got {self.sharpen_sigma!r}"
            )
        low, high = _interval(self, "jpeg_quality", int)
        if not 1 <= low <= high <= 100:
            raise ValueError(
                f"AugmentConfig.jpeg_quality must be integers 1 <= low <= high <= 100, "
                f"got {self.jpeg_quality!r}"
            )
        if not isinstance(self.jpeg_chroma_subsampling, bool):
            raise ValueError("AugmentConfig.jpeg_chroma_subsampling must be a bool")

    @classmethod
    def none(cls) -> AugmentConfig:
        """Every probability 0: :func:`augment` returns its input unchanged."""
        return cls(**{f.name: 0.0 for f in dataclasses.fields(cls) if f.name.startswith("p_")})

    @property
    def enabled(self) -> bool:
        return any(
            getattr(self, f.name) > 0 for f in dataclasses.fields(self) if f.name.startswith("p_")
        )

    def to_json_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> AugmentConfig:
        """Inverse of :meth:`to_json_dict` (lists become tuples); unknown keys raise."""
        unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"AugmentConfig: unknown keys {unknown}")
        return cls(**values)


def _interval(config, name: str, kind) -> tuple:
    """``config.name`` as a ``(low, high)`` tuple of ``kind`` (stored back: JSON gives lists)."""
    value = getattr(config, name)
    try:
        low, high = value
        if kind is int and not all(float(v).is_integer() for v in value):
            raise TypeError
        low, high = kind(low), kind(high)
    except (TypeError, ValueError):
        raise ValueError(f"AugmentConfig.{name} must be (low, high), got {value!r}") from None
    if not (math.isfinite(low) and math.isfinite(high)):
        raise ValueError(f"AugmentConfig.{name} must be finite, got {value!r}")
    object.__setattr__(config, name, (low, high))
    return low, high


# ---- optics ---------------------------------------------------------------------------------
#
# Every operation below works on channel planes ``(C, H, W)``: rows are contiguous, so the
# shifted sums vectorize along the width (1.7x faster on CPU than on ``(H, W, C)``, where the
# innermost axis has 3 elements). :func:`augment_image` transposes once in and once out.


def _shifted_sum(planes, weights, axis: int):
    """``sum_k weights[k] * planes shifted by k - R`` along ``axis`` (edge pixels replicated):
    a 1-D correlation with a ``2R + 1`` kernel, same size as ``planes``."""
    radius = (weights.shape[0] - 1) // 2
    size = planes.shape[axis]
    pad = [(0, 0)] * planes.ndim
    pad[axis] = (radius, radius)
    padded = jnp.pad(planes, pad, mode="edge")
    taps = [jax.lax.slice_in_dim(padded, k, k + size, axis=axis) for k in range(2 * radius + 1)]
    return sum(weights[k] * tap for k, tap in enumerate(taps))


def gaussian_kernel(sigma, radius: int):
    """Sampled, normalized Gaussian taps ``(2 radius + 1,)`` (OpenCV's ``getGaussianKernel``);
    ``sigma -> 0`` gives the unit impulse."""
    offsets = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    sigma = jnp.maximum(jnp.asarray(sigma, jnp.float32), 1e-3)
    weights = jnp.exp(-0.5 * (offsets / sigma) ** 2)
    return weights / jnp.sum(weights)


def gaussian_blur(planes, sigma, *, radius: int):
    """Isotropic Gaussian blur of ``planes (C, H, W)`` by ``sigma`` pixels (traced): separable,
    truncated at ``radius`` (static), borders replicated. The kernel is symmetric, so the
    centroid of an edge's gradient does not move."""
    weights = gaussian_kernel(sigma, radius)
    return _shifted_sum(_shifted_sum(planes, weights, 1), weights, 2)


def unsharp_mask(planes, amount, sigma, *, radius: int):
    """``planes + amount (planes - gaussian_blur(planes, sigma))`` (traced ``amount`` and
    ``sigma``, static ``radius``): high frequencies boosted by ``1 + amount``, a constant image
    unchanged, nothing moved (the kernel is symmetric). Not clipped."""
    return planes + amount * (planes - gaussian_blur(planes, sigma, radius=radius))


def motion_blur_radius(max_length: float) -> int:
    """The kernel radius that holds a centred line of ``max_length`` pixels (its end taps get
    weight ``max_length / 2 + 1/2 - |offset| > 0``)."""
    return max(1, math.ceil(0.5 * max_length + 0.5) - 1)


def motion_blur_kernel(length, angle, *, radius: int):
    """A centred, antialiased line kernel ``(2 radius + 1, 2 radius + 1)`` (rows y, columns x):
    ``length`` pixels along ``angle`` (radians from +x), one pixel wide. Point-symmetric, so
    its centroid is the centre tap; ``length = 0`` is the unit impulse."""
    offsets = jnp.arange(-radius, radius + 1, dtype=jnp.float32)
    dy, dx = jnp.meshgrid(offsets, offsets, indexing="ij")
    along = dx * jnp.cos(angle) + dy * jnp.sin(angle)
    across = -dx * jnp.sin(angle) + dy * jnp.cos(angle)
    coverage = jnp.clip(0.5 * length + 0.5 - jnp.abs(along), 0.0, 1.0)
    weights = jnp.maximum(1.0 - jnp.abs(across), 0.0) * coverage
    return weights / jnp.sum(weights)


def motion_blur(planes, length, angle, *, radius: int):
    """``planes (C, H, W)`` correlated with :func:`motion_blur_kernel` (borders replicated)."""
    kernel = motion_blur_kernel(length, angle, radius=radius)
    height, width = planes.shape[1:]
    padded = jnp.pad(planes, ((0, 0), (radius, radius), (radius, radius)), mode="edge")
    size = 2 * radius + 1
    return sum(
        kernel[i, j] * padded[:, i : i + height, j : j + width]
        for i in range(size)
        for j in range(size)
    )


def vignette_gain(hw, corner_gain, centre=None):
    """Radial gain ``(H, W)``: ``1 / (1 + a rho^2)^2`` with ``rho`` the distance from ``centre``
    (pixel ``(x, y)``, default the image centre) over the distance to the farthest corner, and
    ``a`` such that the gain there is ``corner_gain``. A function of the radius only."""
    height, width = hw
    if centre is None:
        centre = jnp.array([(width - 1) / 2, (height - 1) / 2], jnp.float32)
    centre = jnp.asarray(centre, jnp.float32)
    dx = jnp.arange(width, dtype=jnp.float32) - centre[0]
    dy = jnp.arange(height, dtype=jnp.float32) - centre[1]
    radius_sq = dy[:, None] ** 2 + dx[None, :] ** 2
    corner_sq = jnp.maximum(
        jnp.maximum(centre[0], width - 1 - centre[0]) ** 2
        + jnp.maximum(centre[1], height - 1 - centre[1]) ** 2,
        1.0,
    )
    falloff = jax.lax.rsqrt(jnp.asarray(corner_gain, jnp.float32)) - 1.0
    return 1.0 / (1.0 + falloff * radius_sq / corner_sq) ** 2


# ---- colour ---------------------------------------------------------------------------------


def apply_matrix(matrix, planes):
    """``matrix (M, C)`` times every pixel of ``planes (C, H, W)`` -> ``(M, H, W)``, written as
    broadcast products: XLA's CPU dot for a contraction over 3 channels is ~25x slower."""
    columns = jnp.asarray(matrix)[:, :, None, None]
    return sum(columns[:, j] * planes[j] for j in range(planes.shape[0]))


def hue_rotation_matrix(turns):
    """RGB ``(3, 3)`` rotating the (I, Q) chroma plane of YIQ by ``turns`` (luma kept). Written
    as ``I + sin A + (1 - cos) B`` so that 0 turns is exactly the identity."""
    sin_part, cos_part = (jnp.asarray(part, jnp.float32) for part in _HUE_PARTS)
    angle = 2.0 * jnp.pi * jnp.asarray(turns, jnp.float32)
    identity = jnp.eye(3, dtype=jnp.float32)
    return identity + jnp.sin(angle) * sin_part + (1.0 - jnp.cos(angle)) * cos_part


def saturation_matrix(factor):
    """RGB ``(3, 3)`` blending each pixel with its luma grey: ``factor`` 0 is grey, 1 identity."""
    grey = jnp.ones((3, 1), jnp.float32) * jnp.asarray(LUMA, jnp.float32)[None, :]
    factor = jnp.asarray(factor, jnp.float32)
    return factor * jnp.eye(3, dtype=jnp.float32) + (1.0 - factor) * grey


def colour_transform(planes, *, gains, saturation, hue, brightness, contrast):
    """White balance, saturation, hue, brightness, then contrast about the mean luma, as one
    affine map per pixel (exactly the identity for neutral values); clipped to ``[0, 1]``.

    ``planes (3, H, W)`` RGB; ``gains (3,)``, the others scalars (see :class:`AugmentConfig`)."""
    matrix = brightness * hue_rotation_matrix(hue) @ saturation_matrix(saturation) @ jnp.diag(gains)
    # Contrast blends with the mean luma of the transformed image, which is linear in the mean.
    mean_luma = jnp.asarray(LUMA, jnp.float32) @ (matrix @ jnp.mean(planes, axis=(1, 2)))
    out = contrast * apply_matrix(matrix, planes) + (1.0 - contrast) * mean_luma
    return jnp.clip(out, 0.0, 1.0)


def gamma_curve(planes, exponent):
    """``planes ** exponent`` on ``[0, 1]``, as ``exp(exponent log x)``: XLA's CPU ``pow`` is
    ~5x slower than its vectorized ``exp`` and ``log``. Zero maps to (numerically) zero."""
    log = jnp.log(jnp.maximum(planes, np.float32(1e-30)))
    return jnp.clip(jnp.exp(exponent * log), 0.0, 1.0)


# ---- sensor ---------------------------------------------------------------------------------

# The sum of 4 uniform bytes has mean 4 * 255 / 2 and variance 4 * (256^2 - 1) / 12.
_BYTE_SUM_MEAN = 510.0
_BYTE_SUM_INV_STD = float(1.0 / np.sqrt(4 * (256**2 - 1) / 12))


def _mix32(x):
    """Chris Wellons' ``lowbias32`` integer hash: a bijection of uint32 with full avalanche."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def hash_normal(key, shape):
    """Approximately standard normal noise ``shape`` float32, a pure function of ``key``.

    Two words from ``jax.random`` key a counter-based hash of the element index; the sum of its
    four bytes (Irwin-Hall, n = 4) is standardized: mean 0, variance 1, kurtosis 2.7, tails cut
    at 3.46 sigma. On CPU this is ~8x cheaper than ``jax.random.normal`` (threefry spends 20
    rounds per word), and sensor noise needs a sample per pixel and channel."""
    seed = jax.random.bits(key, (2,), jnp.uint32)
    counter = jnp.arange(math.prod(shape), dtype=jnp.uint32).reshape(shape)
    bits = _mix32(_mix32(counter ^ seed[0]) + seed[1])
    total = sum(((bits >> shift) & 0xFF).astype(jnp.float32) for shift in (0, 8, 16, 24))
    return (total - _BYTE_SUM_MEAN) * _BYTE_SUM_INV_STD


def sensor_noise(key, planes, *, read_sigma, shot_sigma):
    """Gaussian noise of variance ``read_sigma^2 + shot_sigma^2 * value`` per pixel and channel
    (read + Poisson-like shot noise), clipped to ``[0, 1]``."""
    sigma = jnp.sqrt(read_sigma**2 + shot_sigma**2 * jnp.clip(planes, 0.0, 1.0))
    return jnp.clip(planes + sigma * hash_normal(key, planes.shape), 0.0, 1.0)


def chroma_noise(key, planes, *, sigma):
    """Cb/Cr noise of ``sigma`` drawn on 2x2 blocks (luma untouched) added to RGB ``planes
    (3, H, W)``, clipped to ``[0, 1]``."""
    height, width = planes.shape[1:]
    half = hash_normal(key, (2, (height + 1) // 2, (width + 1) // 2))
    noise = jnp.repeat(jnp.repeat(half, 2, axis=1), 2, axis=2)[:, :height, :width] * sigma
    chroma_to_rgb = jnp.asarray(_YCBCR_TO_RGB[:, 1:], jnp.float32)  # (3, 2)
    return jnp.clip(planes + apply_matrix(chroma_to_rgb, noise), 0.0, 1.0)


def quantize_8bit(planes):
    """Round to the nearest multiple of 1/255 (what writing a uint8 image does)."""
    return jnp.round(jnp.clip(planes, 0.0, 1.0) * 255.0) * UINT8_TO_UNIT


# ---- compression ----------------------------------------------------------------------------


def jpeg_quantization_tables(quality):
    """libjpeg's ``jpeg_set_quality`` tables for an integer ``quality`` in ``[1, 100]``
    (traced; integer arithmetic as libjpeg's): ``(luma (8, 8), chroma (8, 8))`` int32 in
    ``[1, 255]``."""
    quality = jnp.clip(jnp.asarray(quality, jnp.int32), 1, 100)
    scale = jnp.where(quality < 50, 5000 // quality, 200 - 2 * quality)

    def scaled(table):
        return jnp.clip((jnp.asarray(table) * scale + 50) // 100, 1, 255)

    return scaled(JPEG_LUMA_TABLE), scaled(JPEG_CHROMA_TABLE)


def _block_dct_roundtrip(planes, table):
    """Quantize the 8x8 block DCT of ``planes (..., 8 m, 8 n)`` (level-shifted samples) with
    ``table (8, 8)`` and invert it."""
    *lead, rows, cols = planes.shape
    blocks = planes.reshape(*lead, rows // 8, 8, cols // 8, 8)
    dct = jnp.asarray(_DCT8)
    coefficients = jnp.einsum("ui,...yixj,vj->...yuxv", dct, blocks, dct)
    step = table.astype(jnp.float32)[:, None, :]
    quantized = jnp.round(coefficients / step) * step
    return jnp.einsum("ui,...yuxv,vj->...yixj", dct, quantized, dct).reshape(planes.shape)


def _upsample2(planes, axis: int):
    """libjpeg's "fancy" 2x upsampling along ``axis``: each output sample is 3/4 of the nearer
    and 1/4 of the farther input sample (a triangle filter), edges replicated."""
    size = planes.shape[axis]
    pad = [(1, 1) if a == axis else (0, 0) for a in range(planes.ndim)]
    padded = jnp.pad(planes, pad, mode="edge")
    previous = jax.lax.slice_in_dim(padded, 0, size, axis=axis)
    following = jax.lax.slice_in_dim(padded, 2, size + 2, axis=axis)
    even = 0.75 * planes + 0.25 * previous
    odd = 0.75 * planes + 0.25 * following
    shape = list(planes.shape)
    shape[axis] *= 2
    return jnp.stack([even, odd], axis=axis + 1).reshape(shape)


def jpeg_compress(planes, quality, *, chroma_subsampling: bool = True):
    """Encode and decode RGB ``planes (3, H, W)`` in ``[0, 1]`` like baseline JPEG at ``quality``.

    The image is rounded to 8 bits, converted to JFIF YCbCr, chroma averaged over 2x2 pixels
    (4:2:0, with ``chroma_subsampling``), padded to whole blocks by edge replication (as
    libjpeg does), each 8x8 block DCT-transformed, divided by the quality-scaled standard table,
    rounded and multiplied back, inverse transformed, chroma upsampled with libjpeg's triangle
    filter, converted back to RGB and rounded to 8 bits. ``quality`` (integer) may be traced.

    Returns ``(3, H, W)`` float32 in ``[0, 1]``, multiples of 1/255.
    """
    height, width = planes.shape[1:]
    block = 16 if chroma_subsampling else 8
    pixels = jnp.round(jnp.clip(planes, 0.0, 1.0) * 255.0)
    ycbcr = apply_matrix(jnp.asarray(_RGB_TO_YCBCR, jnp.float32), pixels)
    pad = ((0, 0), (0, -height % block), (0, -width % block))
    ycbcr = jnp.pad(ycbcr, pad, mode="edge")
    luma_table, chroma_table = jpeg_quantization_tables(quality)
    luma = _block_dct_roundtrip(ycbcr[:1] - 128.0, luma_table) + 128.0  # level shift
    chroma = ycbcr[1:]  # centred on 0 already
    if chroma_subsampling:
        _, rows, cols = chroma.shape
        chroma = chroma.reshape(2, rows // 2, 2, cols // 2, 2).mean(axis=(2, 4))
    chroma = _block_dct_roundtrip(chroma, chroma_table)
    if chroma_subsampling:
        chroma = _upsample2(_upsample2(chroma, 1), 2)
    decoded = jnp.concatenate([luma, chroma])[:, :height, :width]
    rgb = apply_matrix(jnp.asarray(_YCBCR_TO_RGB, jnp.float32), decoded)
    return jnp.clip(jnp.round(rgb), 0.0, 255.0) * UINT8_TO_UNIT


# ---- one image, then the batch ---------------------------------------------------------------

# Every scalar an image draws is one slot of a single uniform vector (one threefry call per
# image, not one per draw); slots are fixed, so disabling a transform leaves the others' draws
# unchanged. The first slot of each transform decides whether it applies.
_SLOT_COUNTS = {
    "blur": 2,  # apply, sigma
    "motion_blur": 3,  # apply, length, angle
    "vignette": 2,  # apply, corner gain
    "white_balance": 3,  # apply, red gain, blue gain
    "saturation": 2,
    "hue": 2,
    "brightness": 2,
    "contrast": 2,
    "gamma": 2,
    "colour_cast": 4,  # apply, red, green, blue offsets
    "noise": 3,  # apply, read sigma, shot sigma
    "chroma_noise": 2,
    "quantize": 1,
    "jpeg": 2,  # apply, quality
}
# Transforms added after networks were trained with this module draw from a stream of their own
# (the key folded with 1), so that a stored config draws the same values it always did.
_ADDED_SLOT_COUNTS = {
    "sharpen": 2,  # apply, amount
}


def _slot_table(counts: dict) -> tuple[dict, int]:
    slots, start = {}, 0
    for name, count in counts.items():
        slots[name] = slice(start, start + count)
        start += count
    return slots, start


_SLOTS, _NUM_SLOTS = _slot_table({**_SLOT_COUNTS, **_ADDED_SLOT_COUNTS})
_NUM_FIRST_SLOTS = sum(_SLOT_COUNTS.values())


class _Draws:
    """One image's uniforms in ``[0, 1)``: ``applies(name, p)`` and ``values(name, low, high)``."""

    def __init__(self, key):
        first = jax.random.uniform(key, (_NUM_FIRST_SLOTS,), jnp.float32)
        added = jax.random.uniform(
            jax.random.fold_in(key, 1), (_NUM_SLOTS - _NUM_FIRST_SLOTS,), jnp.float32
        )
        self._uniform = jnp.concatenate([first, added])

    def applies(self, name: str, probability: float):
        return self._uniform[_SLOTS[name].start] < probability

    def values(self, name: str, low, high):
        """The transform's strengths ``(count - 1,)`` uniform in ``[low, high)``."""
        slot = _SLOTS[name]
        return low + (high - low) * self._uniform[slot.start + 1 : slot.stop]

    def value(self, name: str, low, high):
        return self.values(name, low, high)[0]

    def choose(self, name: str, probability: float, transformed, image):
        """``transformed`` where the transform applies to this image, else ``image`` exactly."""
        return jnp.where(self.applies(name, probability), transformed, image)

    def maybe(self, name: str, probability: float, low, high, neutral):
        """The drawn strength(s) where the transform applies, else ``neutral`` exactly."""
        return jnp.where(self.applies(name, probability), self.values(name, low, high), neutral)


def _optics(draws: _Draws, planes, config: AugmentConfig, centre):
    if config.p_blur > 0:
        radius = max(1, math.ceil(3.0 * config.blur_sigma[1]))
        sigma = draws.value("blur", *config.blur_sigma)
        # Clipped: the normalized taps sum to 1 only up to rounding.
        blurred = jnp.clip(gaussian_blur(planes, sigma, radius=radius), 0.0, 1.0)
        planes = draws.choose("blur", config.p_blur, blurred, planes)
    if config.p_motion_blur > 0:
        length, angle = draws.values("motion_blur", 0.0, 1.0) * jnp.array(
            [config.motion_blur, np.pi], jnp.float32
        )
        radius = motion_blur_radius(config.motion_blur)
        blurred = jnp.clip(motion_blur(planes, length, angle, radius=radius), 0.0, 1.0)
        planes = draws.choose("motion_blur", config.p_motion_blur, blurred, planes)
    if config.p_vignette > 0:
        corner_gain = 1.0 - draws.value("vignette", 0.0, config.vignette)
        vignetted = planes * vignette_gain(planes.shape[1:], corner_gain, centre)
        planes = draws.choose("vignette", config.p_vignette, vignetted, planes)
    return planes


def _colour(draws: _Draws, planes, config: AugmentConfig):
    linear = ("white_balance", "saturation", "hue", "brightness", "contrast")
    if any(getattr(config, f"p_{name}") > 0 for name in linear):

        def around_one(name):
            strength = getattr(config, name)
            return draws.maybe(name, getattr(config, f"p_{name}"), 1 - strength, 1 + strength, 1)[0]

        strength = config.white_balance
        red, blue = draws.maybe("white_balance", config.p_white_balance, -strength, strength, 0)
        planes = colour_transform(
            planes,
            gains=jnp.exp(jnp.stack([red, jnp.zeros_like(red), blue])),
            saturation=around_one("saturation"),
            hue=draws.maybe("hue", config.p_hue, -config.hue, config.hue, 0.0)[0],
            brightness=around_one("brightness"),
            contrast=around_one("contrast"),
        )
    if config.p_gamma > 0:
        exponent = jnp.exp(draws.value("gamma", -config.gamma, config.gamma))
        gamma = gamma_curve(planes, exponent)
        planes = draws.choose("gamma", config.p_gamma, gamma, planes)
    if config.p_colour_cast > 0:
        offsets = draws.values("colour_cast", -config.colour_cast, config.colour_cast)
        cast = jnp.clip(planes + offsets[:, None, None], 0.0, 1.0)
        planes = draws.choose("colour_cast", config.p_colour_cast, cast, planes)
    return planes


def _sensor(draws: _Draws, noise_keys, planes, config: AugmentConfig):
    if config.p_noise > 0:
        read_sigma, shot_sigma = draws.values("noise", 0.0, 1.0) * jnp.array(
            [config.read_noise, config.shot_noise], jnp.float32
        )
        noisy = sensor_noise(noise_keys[0], planes, read_sigma=read_sigma, shot_sigma=shot_sigma)
        planes = draws.choose("noise", config.p_noise, noisy, planes)
    if config.p_chroma_noise > 0:
        sigma = draws.value("chroma_noise", 0.0, config.chroma_noise)
        noisy = chroma_noise(noise_keys[1], planes, sigma=sigma)
        planes = draws.choose("chroma_noise", config.p_chroma_noise, noisy, planes)
    if config.p_quantize > 0:
        planes = draws.choose("quantize", config.p_quantize, quantize_8bit(planes), planes)
    return planes


def _processing(draws: _Draws, planes, config: AugmentConfig):
    if config.p_sharpen > 0:
        amount = draws.value("sharpen", 0.0, config.sharpen)
        radius = max(1, math.ceil(3.0 * config.sharpen_sigma))
        sharpened = unsharp_mask(planes, amount, config.sharpen_sigma, radius=radius)
        planes = draws.choose("sharpen", config.p_sharpen, jnp.clip(sharpened, 0.0, 1.0), planes)
    return planes


def _compression(draws: _Draws, planes, config: AugmentConfig):
    if config.p_jpeg > 0:
        low, high = config.jpeg_quality
        # Integer quality uniform on {low, ..., high}.
        quality = jnp.minimum(jnp.floor(draws.value("jpeg", low, high + 1)), high)
        compressed = jpeg_compress(
            planes, quality.astype(jnp.int32), chroma_subsampling=config.jpeg_chroma_subsampling
        )
        planes = draws.choose("jpeg", config.p_jpeg, compressed, planes)
    return planes


def augment_image(key, image, *, config: AugmentConfig = AugmentConfig(), centre=None):
    """:func:`augment` for one image ``(H, W, 3)`` float32 in ``[0, 1]``; ``centre`` the
    vignetting centre ``(x, y)`` in pixels (default the image centre)."""
    if not config.enabled:
        return image
    draws_key, *noise_keys = jax.random.split(key, 3)
    draws = _Draws(draws_key)
    planes = jnp.moveaxis(image, -1, 0)
    planes = _optics(draws, planes, config, centre)
    planes = _colour(draws, planes, config)
    planes = _sensor(draws, noise_keys, planes, config)
    planes = _processing(draws, planes, config)
    planes = _compression(draws, planes, config)
    return jnp.moveaxis(planes, 0, -1)


def augment(key, images, *, config: AugmentConfig = AugmentConfig(), centres=None):
    """Photometric domain randomization of a batch, each image with its own draws.

    Args:
      key: a typed PRNG key (``jax.random.key``); the result is a pure function of it, the
        images and the config. Image ``b`` uses ``jax.random.split(key, B)[b]``.
      images: ``(B, H, W, 3)`` float in ``[0, 1]`` or ``uint8``.
      config: :class:`AugmentConfig` (static); :meth:`AugmentConfig.none` is the identity.
      centres: optional ``(B, 2)`` vignetting centres ``(x, y)`` in pixels; default the image
        centres. Real lenses vignette about the principal point ``(cx W, cy H)``, but passing
        it would hand the network a brightness cue to the label that real images, whose
        vignetting the camera mostly corrects, do not reliably have.

    Returns:
      ``(B, H, W, 3)`` float32 in ``[0, 1]``, the same geometry (no pixel moves).
    """
    images = check_image(images, "augment", rank=4)
    if images.shape[-1] != 3:
        raise ValueError(f"augment: images must have 3 channels, got shape {tuple(images.shape)}")
    if not isinstance(config, AugmentConfig):
        raise ValueError(f"augment: config must be AugmentConfig, got {type(config).__name__}")
    images = jnp.asarray(images)
    if images.dtype == jnp.uint8:
        images = images.astype(jnp.float32) * UINT8_TO_UNIT
    images = images.astype(jnp.float32)
    if not config.enabled:
        return images
    batch = images.shape[0]
    keys = jax.random.split(key, batch)
    if centres is None:
        return jax.vmap(lambda k, im: augment_image(k, im, config=config))(keys, images)
    centres = jnp.asarray(centres, jnp.float32)
    if centres.shape != (batch, 2):
        raise ValueError(f"augment: centres must be ({batch}, 2), got {tuple(centres.shape)}")
    return jax.vmap(lambda k, im, c: augment_image(k, im, config=config, centre=c))(
        keys, images, centres
    )


# ---- examples (docs/augment.md) --------------------------------------------------------------


def showcase(planes) -> dict:
    """Each transform alone at the top of its default range, on RGB ``planes (3, H, W)``, in
    order: ``{label: planes}`` (a reference for the eye, see docs/augment.md)."""
    config = AugmentConfig()
    key = jax.random.key(0)
    identity = {"gains": jnp.ones(3), "saturation": 1.0, "hue": 0.0, "brightness": 1.0}
    colour = functools.partial(colour_transform, planes, **{"contrast": 1.0, **identity})
    high = config.blur_sigma[1]
    return {
        "synthesized": planes,
        f"blur sigma {high:g}": gaussian_blur(planes, high, radius=math.ceil(3 * high)),
        f"motion {config.motion_blur:g} px": motion_blur(
            planes, config.motion_blur, 0.5, radius=motion_blur_radius(config.motion_blur)
        ),
        f"vignette {1 - config.vignette:g}": planes
        * vignette_gain(planes.shape[1:], 1 - config.vignette),
        "white balance": colour(gains=jnp.exp(jnp.array([config.white_balance, 0, 0]))),
        f"saturation {1 - config.saturation:g}": colour(saturation=1 - config.saturation),
        f"hue {config.hue:+g} turn": colour(hue=config.hue),
        f"brightness {1 + config.brightness:g}": colour(brightness=1 + config.brightness),
        f"contrast {1 - config.contrast:g}": colour(contrast=1 - config.contrast),
        f"gamma {math.exp(config.gamma):.2f}": gamma_curve(planes, math.exp(config.gamma)),
        "colour cast": jnp.clip(
            planes + jnp.array([0.0, -0.5, 1.0])[:, None, None] * config.colour_cast, 0, 1
        ),
        "read + shot noise": sensor_noise(
            key, planes, read_sigma=config.read_noise, shot_sigma=config.shot_noise
        ),
        "chroma noise": chroma_noise(key, planes, sigma=config.chroma_noise),
        f"JPEG q{config.jpeg_quality[0]}": jpeg_compress(planes, config.jpeg_quality[0]),
    }
