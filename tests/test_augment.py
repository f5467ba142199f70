"""Photometric augmentation: identity when disabled, ranges, determinism, geometry kept (edges,
radial vignetting), the JPEG-like codec against OpenCV's, jit == eager, vmap == per image."""

import dataclasses
import inspect
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.synthesis import augment as aug
from jaxcal.synthesis.augment import AugmentConfig, augment, augment_image

SHAPE = (4, 16, 24, 3)  # one small batch shape everywhere: compiled once per config
PROBABILITIES = [f.name for f in dataclasses.fields(AugmentConfig) if f.name.startswith("p_")]
# Every transform on every image, each at the largest strength the config accepts but with
# small blur kernels (few distinct slices: eager mode compiles one kernel per slice offset).
STRONG = AugmentConfig(
    **{name: 1.0 for name in PROBABILITIES},
    brightness=1.0,
    contrast=1.0,
    saturation=1.0,
    hue=0.5,
    gamma=2.0,
    white_balance=1.0,
    colour_cast=0.5,
    read_noise=0.5,
    shot_noise=0.5,
    chroma_noise=0.5,
    blur_sigma=(0.0, 1.0),
    motion_blur=2.0,
    vignette=0.95,
    sharpen=aug.MAX_SHARPEN,
    jpeg_quality=(1, 100),
)
augment_jit = jax.jit(augment, static_argnames="config")
augment_image_jit = jax.jit(augment_image, static_argnames="config")
# The helpers, compiled once per static argument (eager mode compiles every primitive).
gaussian_blur = jax.jit(aug.gaussian_blur, static_argnames="radius")
motion_blur = jax.jit(aug.motion_blur, static_argnames="radius")
unsharp_mask = jax.jit(aug.unsharp_mask, static_argnames="radius")
motion_blur_kernel = jax.jit(aug.motion_blur_kernel, static_argnames="radius")
vignette_gain = jax.jit(aug.vignette_gain, static_argnums=0)
hash_normal = jax.jit(aug.hash_normal, static_argnums=1)
sensor_noise = jax.jit(aug.sensor_noise)
chroma_noise = jax.jit(aug.chroma_noise)
colour_transform = jax.jit(aug.colour_transform)
gamma_curve = jax.jit(aug.gamma_curve)
hue_rotation_matrix = jax.jit(aug.hue_rotation_matrix)
saturation_matrix = jax.jit(aug.saturation_matrix)


@pytest.fixture(scope="module")
def images():
    """Smooth colour gradients with noise and a hard edge, float32 in [0, 1]."""
    rng = np.random.default_rng(0)
    yy, xx = np.meshgrid(*(np.linspace(0, 1, n) for n in SHAPE[1:3]), indexing="ij")
    base = np.stack([xx, yy, 1 - xx * yy], -1)
    batch = np.clip(base + 0.2 * rng.random(SHAPE), 0, 1)
    batch[:, :, : SHAPE[2] // 3] *= 0.2
    return jnp.asarray(batch, jnp.float32)


def planes_of(image):
    return jnp.moveaxis(jnp.asarray(image, jnp.float32), -1, 0)


def image_of(planes):
    return np.moveaxis(np.asarray(planes), 0, -1)


# ---- the contract -------------------------------------------------------------------------


def test_disabled_config_is_exactly_the_identity(images):
    none = AugmentConfig.none()
    assert not none.enabled and AugmentConfig().enabled
    key = jax.random.key(3)
    assert np.array_equal(np.asarray(augment(key, images, config=none)), np.asarray(images))
    assert np.array_equal(np.asarray(augment_jit(key, images, config=none)), np.asarray(images))
    pixels = np.random.default_rng(1).integers(0, 256, SHAPE, dtype=np.uint8)
    as_float = augment(key, pixels, config=none)
    assert as_float.dtype == jnp.float32
    assert np.array_equal(np.asarray(as_float), pixels.astype(np.float32) * np.float32(1 / 255))


def test_strong_config_stays_in_unit_range_and_finite(images):
    extremes = images.at[0].set(0.0).at[1].set(1.0)
    out = np.asarray(augment_jit(jax.random.key(0), extremes, config=STRONG))
    assert out.shape == SHAPE and out.dtype == np.float32
    assert np.all(np.isfinite(out)) and out.min() >= 0.0 and out.max() <= 1.0
    # JPEG (p = 1) is last: every value is a multiple of 1/255.
    np.testing.assert_allclose(out * 255, np.round(out * 255), atol=1e-3)


def test_deterministic_from_the_key_and_different_keys_differ(images):
    first = np.asarray(augment_jit(jax.random.key(7), images, config=STRONG))
    again = np.asarray(augment_jit(jax.random.key(7), images, config=STRONG))
    other = np.asarray(augment_jit(jax.random.key(8), images, config=STRONG))
    assert np.array_equal(first, again)
    assert np.all(np.isfinite(first)) and 0.0 <= first.min() and first.max() <= 1.0
    assert np.abs(first - other).max() > 0.05
    # Images of one batch draw independently: the same input image comes out differently.
    same = augment_jit(jax.random.key(7), jnp.broadcast_to(images[:1], SHAPE), config=STRONG)
    assert np.abs(np.asarray(same[0] - same[1])).max() > 0.05


def test_jit_equals_eager(images):
    key = jax.random.key(11)
    eager = np.asarray(augment(key, images, config=STRONG))
    compiled = np.asarray(augment_jit(key, images, config=STRONG))
    # Fusion may change a float32 rounding, which the 8-bit roundings can turn into one level.
    assert np.abs(eager - compiled).max() <= 1 / 255 + 1e-6
    assert np.mean(eager != compiled) < 1e-3


def test_batch_is_the_per_image_function_of_split_keys(images):
    key = jax.random.key(5)
    batch = np.asarray(augment_jit(key, images))
    keys = jax.random.split(key, SHAPE[0])
    for index in range(SHAPE[0]):
        alone = np.asarray(augment_image_jit(keys[index], images[index], config=AugmentConfig()))
        assert np.abs(alone - batch[index]).max() <= 1 / 255 + 1e-6
        assert np.mean(alone != batch[index]) < 1e-3
    # Changing the other images does not change image 0.
    others = images.at[1:].set(1.0 - images[1:])
    assert np.array_equal(np.asarray(augment_jit(key, others))[0], batch[0])


def test_each_transform_changes_the_image_and_only_what_it_should(images):
    """Each transform alone (probability 1, strongest): it acts, keeps the range, and the
    per-pixel ones (everything but blurs and JPEG) keep a constant image constant."""
    flat = jnp.full(SHAPE, 0.4, jnp.float32)
    spatial = {"p_blur", "p_motion_blur", "p_vignette", "p_jpeg", "p_noise", "p_chroma_noise"}
    for name in PROBABILITIES:
        config = dataclasses.replace(STRONG, **{p: 0.0 for p in PROBABILITIES if p != name})
        out = np.asarray(augment(jax.random.key(2), images, config=config))
        assert np.abs(out - np.asarray(images)).max() > 1e-3, name
        assert np.all(np.isfinite(out)) and out.min() >= 0 and out.max() <= 1, name
        if name not in spatial:
            constant = np.asarray(augment(jax.random.key(2), flat, config=config))
            assert np.ptp(constant, axis=(1, 2)).max() < 1e-6, name


def test_each_transform_applies_with_its_probability():
    config = dataclasses.replace(AugmentConfig.none(), p_brightness=0.3)
    flat = jnp.full((200, 2, 2, 3), 0.5, jnp.float32)
    out = np.asarray(jax.jit(lambda k: augment(k, flat, config=config))(jax.random.key(0)))
    changed = np.abs(out - 0.5).max(axis=(1, 2, 3)) > 0
    assert 0.2 < changed.mean() < 0.4  # binomial(200, 0.3): 3.1 sigma either side
    unchanged = out[~changed]
    assert np.array_equal(unchanged, np.full_like(unchanged, 0.5))  # not drawn: bit for bit


def test_api_key_first_options_keyword_only():
    for function in (augment, augment_image):
        parameters = list(inspect.signature(function).parameters.values())
        assert (
            parameters[0].name == "key"
            and parameters[1].kind is parameters[1].POSITIONAL_OR_KEYWORD
        )
        assert all(p.kind is p.KEYWORD_ONLY for p in parameters[2:])


def test_bad_input_raises_a_clear_error(images):
    key = jax.random.key(0)
    with pytest.raises(ValueError, match=r"augment: image must be \(B, H, W, C\)"):
        augment(key, images[0])
    with pytest.raises(ValueError, match="3 channels"):
        augment(key, images[..., :2])
    with pytest.raises(ValueError, match="dtype"):
        augment(key, np.zeros(SHAPE, np.int32))
    with pytest.raises(ValueError, match="centres"):
        augment(key, images, centres=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="config must be AugmentConfig"):
        augment(key, images, config={"p_blur": 1.0})
    for bad in (
        {"p_blur": 1.5},
        {"brightness": -0.1},
        {"hue": 0.7},
        {"blur_sigma": (1.0, 0.5)},
        {"blur_sigma": (0.5, 9.0)},
        {"jpeg_quality": (0, 50)},
        {"jpeg_quality": (30.5, 90)},
        {"motion_blur": 9.0},
        {"p_sharpen": -0.1},
        {"sharpen": 5.0},
        {"sharpen_sigma": 0.0},
    ):
        field = next(iter(bad))
        with pytest.raises(ValueError, match=f"AugmentConfig.{field}"):
            AugmentConfig(**bad)


def test_config_round_trips_through_json():
    config = dataclasses.replace(AugmentConfig(), p_jpeg=0.25, jpeg_quality=(50, 90))
    text = json.dumps(config.to_json_dict())
    restored = AugmentConfig.from_dict(json.loads(text))
    assert restored == config and hash(restored) == hash(config)  # static under jit
    assert isinstance(restored.blur_sigma, tuple) and isinstance(restored.jpeg_quality, tuple)
    with pytest.raises(ValueError, match="unknown keys"):
        AugmentConfig.from_dict({"p_fog": 0.5})


# ---- optics keep the geometry ---------------------------------------------------------------


def edge_centroid(row):
    """Sub-pixel position of a rising edge: the centroid of the row's differences (the
    difference between columns k and k + 1 sits at k + 0.5), signed, so that a sharpened edge's
    overshoot lobes weigh against its step as a symmetric kernel keeps them."""
    gradient = np.diff(np.asarray(row, np.float64))
    return float(np.sum((np.arange(gradient.size) + 0.5) * gradient) / np.sum(gradient))


def step_edge(hw=(9, 48), position=20.3):
    """A vertical edge at ``position`` (box-filtered: pixel k covers [k - 1/2, k + 1/2])."""
    columns = np.clip(np.arange(hw[1]) - position + 0.5, 0.0, 1.0)
    return np.broadcast_to(0.1 + 0.8 * columns, hw).astype(np.float32)


def test_gaussian_blur_matches_opencv_and_keeps_edges():
    radius = int(np.ceil(3 * aug.MAX_BLUR_SIGMA_PX))  # one compile serves every sigma
    size = 2 * radius + 1
    image = np.random.default_rng(2).random((20, 48, 3)).astype(np.float32)
    edge = np.repeat(step_edge(hw=(20, 48))[..., None], 3, -1)
    before = edge_centroid(edge[4, :, 0])
    assert abs(before - 20.3) < 1e-6
    for sigma in (0.3, 0.7, 1.0, 2.5, 3.0):
        ours = image_of(gaussian_blur(planes_of(image), sigma, radius=radius))
        reference = cv2.GaussianBlur(image, (size, size), sigma, borderType=cv2.BORDER_REPLICATE)
        np.testing.assert_allclose(ours, reference, atol=2e-6)
        blurred = image_of(gaussian_blur(planes_of(edge), sigma, radius=radius))
        assert abs(edge_centroid(blurred[4, :, 0]) - before) < 0.05, sigma
        assert np.abs(np.diff(blurred, axis=0)).max() < 1e-6  # the edge stays vertical


def test_unsharp_mask_matches_opencv_and_keeps_edges():
    radius = 3
    size = 2 * radius + 1
    image = np.random.default_rng(3).random((20, 48, 3)).astype(np.float32)
    edge = np.repeat(step_edge(hw=(20, 48))[..., None], 3, -1)
    for amount, sigma in ((0.0, 1.0), (0.7, 1.0), (1.5, 0.8), (4.0, 1.0)):
        ours = image_of(unsharp_mask(planes_of(image), amount, sigma, radius=radius))
        blurred = cv2.GaussianBlur(image, (size, size), sigma, borderType=cv2.BORDER_REPLICATE)
        reference = cv2.addWeighted(image, 1.0 + amount, blurred, -amount, 0.0)
        np.testing.assert_allclose(ours, reference, atol=1e-5)
        sharpened = image_of(unsharp_mask(planes_of(edge), amount, sigma, radius=radius))
        assert abs(edge_centroid(sharpened[4, :, 0]) - 20.3) < 0.05, amount
        if amount > 0:  # sharper: the edge's transition is steeper than before
            assert np.abs(np.diff(sharpened[4, :, 0])).max() > np.abs(np.diff(edge[4, :, 0])).max()


def test_default_config_draws_what_it_drew_before_sharpening_existed():
    """Stored training configs must draw the same augmentations after transforms are added
    (resumed runs continue exactly): the default config's output on a fixed batch and key,
    recorded with the module as it was before ``p_sharpen``. The outputs are multiples of 1/255
    (quantization, JPEG), so a changed draw moves the sum by far more than the tolerance."""
    rng = np.random.default_rng(0)
    batch = jnp.asarray(rng.random(SHAPE).astype(np.float32))
    out = np.asarray(augment_jit(jax.random.key(7), batch), np.float64)
    assert abs(out.sum() - 1932.4016) < 0.1
    np.testing.assert_allclose(out[0, 3, 5], [77 / 255, 88 / 255, 86 / 255], atol=1e-6)


def test_motion_blur_kernel_is_point_symmetric_and_keeps_edges():
    for length, angle in ((0.0, 0.3), (2.0, 0.0), (2.0, 1.1), (4.0, 2.5), (3.0, np.pi / 4)):
        radius = aug.motion_blur_radius(length)
        kernel = np.asarray(motion_blur_kernel(length, angle, radius=radius))
        np.testing.assert_allclose(kernel.sum(), 1.0, rtol=1e-6)
        np.testing.assert_allclose(kernel, kernel[::-1, ::-1], atol=1e-7)
        if length >= 2:  # the line's end taps fit inside the kernel
            assert kernel[[0, -1]].max() > 0 or kernel[:, [0, -1]].max() > 0
        edge = jnp.asarray(step_edge(hw=(15, 48)))[None]
        blurred = np.asarray(motion_blur(edge, length, angle, radius=radius))[0]
        assert abs(edge_centroid(blurred[7]) - 20.3) < 0.05, (length, angle)
    assert np.array_equal(np.asarray(motion_blur_kernel(0.0, 0.7, radius=1))[1], [0, 1, 0])


def test_blur_inside_augment_does_not_move_an_edge():
    config = dataclasses.replace(
        AugmentConfig.none(), p_blur=1.0, p_motion_blur=1.0, p_sharpen=1.0, sharpen=1.0
    )
    edge = np.repeat(step_edge(hw=(16, 48))[None, ..., None], 3, -1)
    batch = jnp.asarray(np.broadcast_to(edge, (8, 16, 48, 3)))
    out = np.asarray(jax.jit(lambda k: augment(k, batch, config=config))(jax.random.key(4)))
    for image in out:
        assert abs(edge_centroid(image[8, :, 1]) - 20.3) < 0.05


def test_vignetting_is_radially_symmetric_about_its_centre():
    hw, centre = (31, 41), (20.0, 14.0)
    gain = np.asarray(vignette_gain(hw, 0.6, jnp.asarray(centre)))
    cx, cy = 20, 14
    window = gain[cy - 10 : cy + 11, cx - 10 : cx + 11]  # 21x21 pixels centred on the centre
    for mirrored in (window[::-1, ::-1], window[::-1], window[:, ::-1], window.T):
        assert np.array_equal(window, mirrored)  # mirrors and the quarter turn: same radii
    # The formula, the requested corner gain, and a monotone fall-off from 1 at the centre.
    yy, xx = np.mgrid[: hw[0], : hw[1]]
    radius_sq = (xx - centre[0]) ** 2 + (yy - centre[1]) ** 2
    corner_sq = radius_sq.max()
    falloff = 0.6**-0.5 - 1
    np.testing.assert_allclose(gain, (1 + falloff * radius_sq / corner_sq) ** -2, rtol=1e-5)
    assert gain[cy, cx] == 1.0 and np.isclose(gain.min(), 0.6, rtol=1e-5)
    order = np.argsort(radius_sq.ravel(), kind="stable")
    assert np.all(np.diff(gain.ravel()[order]) <= 1e-7)


def test_vignetting_in_augment_uses_the_given_centres():
    config = dataclasses.replace(AugmentConfig.none(), p_vignette=1.0, vignette=0.5)
    flat = jnp.full((2, 21, 31, 3), 0.5, jnp.float32)
    centres = jnp.array([[5.0, 7.0], [25.0, 3.0]])
    out = np.asarray(augment_jit(jax.random.key(0), flat, config=config, centres=centres))
    for image, (x, y) in zip(out, np.asarray(centres).astype(int), strict=True):
        assert np.unravel_index(np.argmax(image[..., 0]), image.shape[:2]) == (y, x)
        assert image[y, x, 0] == 0.5 and np.all(image <= 0.5)


# ---- colour and sensor ----------------------------------------------------------------------


def test_colour_matrices():
    luma = aug.LUMA.astype(np.float32)
    assert np.array_equal(np.asarray(hue_rotation_matrix(0.0)), np.eye(3, dtype=np.float32))
    for turns in (0.05, -0.2, 0.37):
        hue = np.asarray(hue_rotation_matrix(turns))
        np.testing.assert_allclose(luma @ hue, luma, atol=1e-6)  # luma kept
        np.testing.assert_allclose(hue @ np.ones(3), np.ones(3), atol=1e-6)  # grey stays grey
        composed = np.asarray(hue_rotation_matrix(turns + 0.1))
        np.testing.assert_allclose(np.asarray(hue_rotation_matrix(0.1)) @ hue, composed, atol=1e-5)
    np.testing.assert_allclose(hue_rotation_matrix(1.0), np.eye(3), atol=1e-5)
    rgb = np.array([0.9, 0.2, 0.4], np.float32)
    grey = np.asarray(saturation_matrix(0.0)) @ rgb
    np.testing.assert_allclose(grey, np.full(3, luma @ rgb), atol=1e-6)
    planes = planes_of(np.random.default_rng(0).random((5, 6, 3)))
    neutral = colour_transform(
        planes, gains=jnp.ones(3), saturation=1.0, hue=0.0, brightness=1.0, contrast=1.0
    )
    assert np.array_equal(np.asarray(neutral), np.asarray(planes))
    # Contrast 0 leaves the mean luma everywhere.
    flat = colour_transform(
        planes, gains=jnp.ones(3), saturation=1.0, hue=0.0, brightness=1.0, contrast=0.0
    )
    mean_luma = luma @ np.asarray(planes).mean(axis=(1, 2))
    np.testing.assert_allclose(np.asarray(flat), mean_luma, atol=1e-6)
    np.testing.assert_allclose(
        gamma_curve(planes, 1.7), np.asarray(planes) ** 1.7, rtol=1e-5, atol=1e-7
    )


def test_noise_has_the_stated_statistics():
    normal = np.asarray(hash_normal(jax.random.key(0), (3, 128, 128))).ravel()
    assert abs(normal.mean()) < 0.01 and abs(normal.std() - 1) < 0.01
    assert abs(np.mean(normal**4) - 2.7) < 0.1  # Irwin-Hall n = 4 (a Gaussian: 3)
    assert abs(np.corrcoef(normal[:-1], normal[1:])[0, 1]) < 0.02
    other = np.asarray(hash_normal(jax.random.key(1), (3, 128, 128))).ravel()
    assert abs(np.corrcoef(normal, other)[0, 1]) < 0.02
    flat = jnp.full((3, 96, 96), 0.25, jnp.float32)
    noisy = np.asarray(sensor_noise(jax.random.key(2), flat, read_sigma=0.02, shot_sigma=0.04))
    expected = np.sqrt(0.02**2 + 0.04**2 * 0.25)
    assert abs(noisy.std() / expected - 1) < 0.03 and abs(noisy.mean() - 0.25) < 1e-3
    chroma = np.asarray(chroma_noise(jax.random.key(3), flat, sigma=0.02))
    np.testing.assert_allclose(aug.LUMA @ chroma.reshape(3, -1), 0.25, atol=1e-5)  # luma kept
    assert chroma.std() > 0.01
    assert np.array_equal(chroma[:, 0::2, 0::2], chroma[:, 1::2, 1::2])  # 2x2 blotches


# ---- compression against OpenCV's libjpeg ---------------------------------------------------


def libjpeg_table(base, quality):
    """jcparam.c's jpeg_set_quality in plain integers."""
    scale = 5000 // quality if quality < 50 else 200 - 2 * quality
    return np.clip((base.astype(np.int64) * scale + 50) // 100, 1, 255)


def test_quantization_tables_follow_libjpeg():
    tables = jax.jit(jax.vmap(aug.jpeg_quantization_tables))(jnp.arange(1, 101))
    for quality in range(1, 101):
        for ours, base in zip(tables, (aug.JPEG_LUMA_TABLE, aug.JPEG_CHROMA_TABLE), strict=True):
            assert np.array_equal(np.asarray(ours[quality - 1]), libjpeg_table(base, quality))
    assert np.array_equal(np.asarray(tables[0][49]), aug.JPEG_LUMA_TABLE)
    assert np.all(np.asarray(tables[0][99]) == 1)


def photo_like(hw=(100, 312)):
    """The drawn street with fine texture: flat areas, edges and detail, sizes not a multiple
    of 16 (padding)."""
    from jaxcal.demo import street_image

    image, _ = street_image(hw, supersample=1)
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.normal(0, 18, (*hw, 3)).astype(np.float32), (0, 0), 1.2)
    return np.clip(image + texture, 0, 255).astype(np.uint8)


def opencv_jpeg(image, quality, sampling):
    ok, data = cv2.imencode(
        ".jpg",
        cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, quality, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling],
    )
    assert ok
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def psnr(a, b):
    error = np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)
    return 10 * np.log10(255.0**2 / error)


def blockiness(image):
    """Mean luma jump across 8x8 block borders over the mean jump inside blocks (1 for an
    image without a block structure)."""
    luma = np.asarray(image, np.float64) @ aug.LUMA
    jumps = [np.abs(np.diff(luma, axis=axis)) for axis in (0, 1)]
    border = [jump.take(np.arange(7, jump.shape[axis], 8), axis) for axis, jump in enumerate(jumps)]
    inner = [
        jump.take(
            np.setdiff1d(np.arange(jump.shape[axis]), np.arange(7, jump.shape[axis], 8)), axis
        )
        for axis, jump in enumerate(jumps)
    ]
    return sum(b.mean() for b in border) / sum(i.mean() for i in inner)


@pytest.mark.parametrize("subsampling", [True, False])
def test_jpeg_like_step_matches_opencv(subsampling):
    image = photo_like()
    sampling = (
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420
        if subsampling
        else cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444
    )
    compress = jax.jit(lambda p, q: aug.jpeg_compress(p, q, chroma_subsampling=subsampling))
    planes = planes_of(image) / 255.0
    for quality in (30, 60, 90):
        ours = np.round(image_of(compress(planes, quality)) * 255)
        theirs = opencv_jpeg(image, quality, sampling)
        assert psnr(ours, theirs) >= 38, quality
        # Both lose the same amount against the original...
        assert abs(psnr(ours, image) - psnr(theirs, image)) < 0.5, quality
        # ...with the same block structure.
        assert abs(blockiness(ours) / blockiness(theirs) - 1) < 0.03, quality
    assert blockiness(opencv_jpeg(image, 30, sampling)) > 1.2 * blockiness(image)
