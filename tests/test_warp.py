"""Image warps: exact identity, OpenCV agreement, round trips, gradients, compilation, bad input."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.geometry.camera import Camera
from jaxcal.geometry.warp import (
    bilinear_sample,
    distort_image,
    distortion_map,
    undistort_image,
)

HW = (30, 44)

# Compiled once per shape: eager dispatch compiles every primitive separately, which is slow.
distort_jit = jax.jit(distort_image, static_argnums=3)
undistort_jit = jax.jit(undistort_image)


def smooth_image(hw, channels=3, seed=0):
    """A band-limited float image in [0, 1] (sums of low-frequency sinusoids)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0 : hw[0], 0 : hw[1]].astype(np.float64)
    image = np.zeros((*hw, channels))
    for c in range(channels):
        for _ in range(3):
            kx, ky, phase = rng.uniform(0.05, 0.3), rng.uniform(0.05, 0.3), rng.uniform(0, 6)
            image[..., c] += np.sin(kx * x + ky * y + phase)
    image -= image.min()
    return (image / image.max()).astype(np.float32)


def checkerboard(hw, square, blur=1.5):
    y, x = np.mgrid[0 : hw[0], 0 : hw[1]]
    board = (((x // square) + (y // square)) % 2).astype(np.float32)
    board = cv2.GaussianBlur(board, (0, 0), blur)
    return np.repeat(board[..., None], 3, axis=-1)


def numpy_distortion_map(K_src, camera, out_hw):
    """Independent float64 reference: output pixel -> s_d -> s_u = s_d / (1 + lam r^2) -> pixel."""
    h, w = out_hw
    f, cx, cy, lam = (float(getattr(camera, k)) for k in ("f", "cx", "cy", "lam"))
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    s_x, s_y = (x - cx * w) / (f * w), (y - cy * h) / (f * w)
    scale = 1.0 / (1.0 + lam * (s_x**2 + s_y**2))
    K = np.asarray(K_src, np.float64)
    return K[0, 2] + K[0, 0] * s_x * scale, K[1, 2] + K[1, 1] * s_y * scale


CAMERA = Camera(f=0.8, cx=0.48, cy=0.53, lam=-0.35)


def test_lam_zero_identity_is_exact_for_images_and_points():
    # float32 fields: K is then computed exactly as inside the compiled warp.
    camera = Camera(*(jnp.float32(v) for v in (0.93, 0.47, 0.52, 0.0)))
    K = camera.K(HW)
    source_x, source_y, valid = distortion_map(K, camera, HW)
    y, x = np.mgrid[0 : HW[0], 0 : HW[1]]
    np.testing.assert_array_equal(np.asarray(source_x), x)
    np.testing.assert_array_equal(np.asarray(source_y), y)
    assert bool(np.all(valid))
    image = smooth_image(HW)
    for warp in (lambda im: distort_jit(im, K, camera, HW), lambda im: undistort_image(im, camera)):
        out, valid = warp(image)
        np.testing.assert_array_equal(np.asarray(out), image)
        assert bool(np.all(valid))
    image_u8 = (image * 255).round().astype(np.uint8)
    out, _ = distort_jit(image_u8, K, camera, HW)
    expected = np.asarray(jnp.asarray(image_u8).astype(jnp.float32) / 255)
    np.testing.assert_array_equal(np.asarray(out), expected)
    np.testing.assert_allclose(expected, image_u8 / 255.0, rtol=1e-7)


def test_bilinear_sample_matches_numpy_formula():
    rng = np.random.default_rng(1)
    image = rng.random((7, 9, 2), dtype=np.float32)
    xy = rng.uniform(-1.5, 9.5, (200, 2)).astype(np.float32)
    xy[:4] = [[0, 0], [8, 6], [8, 0], [3.25, 6]]  # corners and the last row are inside
    xy[4:7] = [[np.nan, 3], [np.inf, 2], [2, -np.inf]]  # non-finite: invalid, read 0
    values, valid = bilinear_sample(image, xy)
    assert np.all(np.isfinite(np.asarray(values)))
    inside = (xy[:, 0] >= 0) & (xy[:, 0] <= 8) & (xy[:, 1] >= 0) & (xy[:, 1] <= 6)
    np.testing.assert_array_equal(np.asarray(valid), inside)
    xy = np.where(inside[:, None], xy, 0)
    x0 = np.clip(np.floor(xy[:, 0]), 0, 7).astype(int)
    y0 = np.clip(np.floor(xy[:, 1]), 0, 5).astype(int)
    wx, wy = (xy[:, 0] - x0)[:, None], (xy[:, 1] - y0)[:, None]
    expected = (
        image[y0, x0] * (1 - wx) * (1 - wy)
        + image[y0, x0 + 1] * wx * (1 - wy)
        + image[y0 + 1, x0] * (1 - wx) * wy
        + image[y0 + 1, x0 + 1] * wx * wy
    )
    expected[~inside] = 0
    np.testing.assert_allclose(np.asarray(values), expected, atol=1e-6)


def test_distort_image_agrees_with_cv2_remap_of_a_numpy_map():
    src_hw, out_hw = (60, 90), (40, 96)
    K_src = np.array([[50.0, 0, 44.0], [0, 50.0, 31.0], [0, 0, 1]], np.float32)
    camera = Camera(f=0.55, cx=0.49, cy=0.52, lam=-0.3)
    image = smooth_image(src_hw, seed=3)
    image_u8 = (image * 255).round().astype(np.uint8)
    map_x, map_y = numpy_distortion_map(K_src, camera, out_hw)
    source_x, source_y, _ = distortion_map(K_src, camera, out_hw)
    np.testing.assert_allclose(np.asarray(source_x), map_x, atol=2e-3)
    np.testing.assert_allclose(np.asarray(source_y), map_y, atol=2e-3)
    reference = cv2.remap(
        image_u8.astype(np.float32) / 255,
        map_x.astype(np.float32),
        map_y.astype(np.float32),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
    )
    out, valid = distort_jit(image_u8, K_src, camera, out_hw)
    interior = (map_x >= 1) & (map_x <= src_hw[1] - 2) & (map_y >= 1) & (map_y <= src_hw[0] - 2)
    assert interior.mean() > 0.5
    assert bool(np.all(np.asarray(valid)[interior]))
    difference = np.abs(np.asarray(out) - reference)[interior]
    assert difference.mean() <= 0.5 / 255, difference.mean() * 255
    outside = (map_x < 0) | (map_x > src_hw[1] - 1) | (map_y < 0) | (map_y > src_hw[0] - 1)
    assert not np.any(np.asarray(valid)[outside])
    assert np.all(np.asarray(out)[outside] == 0)


def test_checkerboard_distort_then_undistort_psnr():
    hw = (96, 288)
    camera = Camera(f=0.7, cx=0.5, cy=0.5, lam=-0.4)
    K = camera.K(hw)
    board = checkerboard(hw, square=12)
    distorted, valid_d = distort_jit(board, K, camera, hw)
    restored, valid_u = undistort_jit(distorted, camera)
    # Pixels whose source is valid in the distorted image, eroded by 2 px against border blur.
    usable = cv2.erode(np.asarray(valid_u & valid_d).astype(np.uint8), np.ones((5, 5)))
    usable = usable.astype(bool)
    assert usable.mean() > 0.3
    error = (np.asarray(restored) - board)[usable]
    psnr = 10 * np.log10(1.0 / np.mean(error**2))
    assert psnr >= 35.0, psnr


def image_loss(params, image, K, out_hw, target):
    camera = Camera(*params)
    out, _ = distort_image(image, K, camera, out_hw)
    return jnp.mean((out - target) ** 2)


def test_gradient_wrt_camera_matches_finite_differences():
    src_hw, out_hw = (40, 60), (24, 40)
    K = np.array([[45.0, 0, 30.0], [0, 45.0, 20.0], [0, 0, 1]], np.float32)
    image = jnp.asarray(smooth_image(src_hw, seed=4))
    target = jnp.asarray(smooth_image(out_hw, seed=5))
    params = jnp.array([0.9, 0.5, 0.5, -0.3], jnp.float32)
    grad = np.asarray(
        jax.jit(jax.grad(image_loss), static_argnums=3)(params, image, K, out_hw, target)
    )
    assert np.all(np.isfinite(grad))
    loss = jax.jit(image_loss, static_argnums=3)
    for i, step in enumerate((2e-3, 2e-3, 2e-3, 4e-3)):
        delta = jnp.zeros(4).at[i].set(step)
        numeric = (
            loss(params + delta, image, K, out_hw, target)
            - loss(params - delta, image, K, out_hw, target)
        ) / (2 * step)
        np.testing.assert_allclose(grad[i], float(numeric), rtol=0.05, atol=2e-4)


def test_gradient_wrt_image_is_the_transpose_of_the_warp():
    src_hw, out_hw = (20, 30), (16, 24)
    K = np.array([[25.0, 0, 15.0], [0, 25.0, 10.0], [0, 0, 1]], np.float32)
    camera = Camera(0.8, 0.5, 0.5, -0.5)
    rng = np.random.default_rng(6)
    image, weights = rng.random((*src_hw, 3), np.float32), rng.random((*out_hw, 3), np.float32)
    direction = rng.random((*src_hw, 3), np.float32)

    def loss(im):
        return jnp.sum(distort_image(im, K, camera, out_hw)[0] * weights)

    grad = jax.jit(jax.grad(loss))(jnp.asarray(image))
    # The warp is linear in the image: the directional derivative is exact.
    expected = jax.jit(loss)(jnp.asarray(direction))
    np.testing.assert_allclose(float(jnp.sum(grad * direction)), float(expected), rtol=1e-4)


def test_eager_equals_jit_and_vmap_equals_loop():
    src_hw, out_hw = (20, 30), (12, 36)
    K = np.array([[25.0, 0, 15.0], [0, 25.0, 10.0], [0, 0, 1]], np.float32)
    images = np.stack([smooth_image(src_hw, seed=s) for s in range(3)])
    cameras = Camera(
        jnp.array([0.6, 0.8, 1.1]),
        jnp.array([0.45, 0.5, 0.55]),
        jnp.array([0.5, 0.47, 0.53]),
        jnp.array([-0.8, -0.2, 0.1]),
    )
    batched, batched_valid = jax.jit(jax.vmap(lambda im, c: distort_image(im, K, c, out_hw)))(
        images, cameras
    )
    jitted = distort_jit
    for i in range(3):
        camera = jax.tree.map(lambda v, i=i: v[i], cameras)
        eager, eager_valid = distort_image(images[i], K, camera, out_hw)
        compiled, compiled_valid = jitted(images[i], K, camera, out_hw)
        np.testing.assert_allclose(np.asarray(compiled), np.asarray(eager), atol=1e-6)
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(eager), atol=1e-6)
        np.testing.assert_array_equal(np.asarray(batched_valid[i]), np.asarray(eager_valid))
        np.testing.assert_array_equal(np.asarray(compiled_valid), np.asarray(eager_valid))
    undistorted = jax.jit(jax.vmap(undistort_image))(images, cameras)[0]
    for i in range(3):
        camera = jax.tree.map(lambda v, i=i: v[i], cameras)
        np.testing.assert_allclose(
            np.asarray(undistorted[i]),
            np.asarray(undistort_jit(images[i], camera)[0]),
            atol=1e-6,
        )


def test_no_recompilation_for_new_values_of_the_same_shapes():
    traces = []

    def warp(image, K, f, lam):
        traces.append(1)
        return distort_image(image, K, Camera(f, 0.5, 0.5, lam), (10, 20))[0]

    jitted = jax.jit(warp)
    rng = np.random.default_rng(7)
    K = np.array([[20.0, 0, 10.0], [0, 20.0, 8.0], [0, 0, 1]], np.float32)
    for i in range(4):
        image = rng.random((16, 20, 3), np.float32)
        jitted(image, K * (1 + 0.01 * i), jnp.float32(0.9 + 0.1 * i), jnp.float32(-0.1 * i))
    assert len(traces) == 1


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: distort_image(np.zeros((4, 5)), np.eye(3), CAMERA, (4, 4)), "shape"),
        (lambda: distort_image(np.zeros((4, 5, 3), np.int32), np.eye(3), CAMERA, (4, 4)), "dtype"),
        (lambda: distort_image(np.zeros((4, 5, 3)), np.eye(2), CAMERA, (4, 4)), "K_src"),
        (
            lambda: distort_image(np.zeros((4, 5, 3)), np.full((3, 3), np.nan), CAMERA, (4, 4)),
            "finite",
        ),
        (lambda: distort_image(np.zeros((4, 5, 3)), np.eye(3), CAMERA, (4,)), "size"),
        (
            lambda: distort_image(
                np.zeros((4, 5, 3)), np.eye(3), Camera(0.8, 0.5, 0.5, np.nan), (4, 4)
            ),
            "lam must be finite",
        ),
        (lambda: undistort_image(np.zeros((4, 5, 3)), Camera(-1.0, 0.5, 0.5, 0.0)), "positive"),
        (lambda: undistort_image(np.zeros((4, 5, 3)), (0.8, 0.5, 0.5, 0.0)), "jaxcal.Camera"),
        (
            lambda: undistort_image(np.zeros((4, 5, 3)), Camera(np.ones(2), 0.5, 0.5, 0.0)),
            "scalar",
        ),
        (lambda: bilinear_sample(np.zeros((4, 5, 3)), np.zeros((3, 3))), "xy"),
    ],
)
def test_bad_input_raises_a_clear_value_error(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_pincushion_beyond_the_valid_radius_is_invalid_never_nan():
    hw = (20, 40)
    camera = Camera(f=0.3, cx=0.5, cy=0.5, lam=2.0)
    image = smooth_image(hw)
    out, valid = undistort_jit(image, camera)
    out, valid = np.asarray(out), np.asarray(valid)
    f_px = 0.3 * hw[1]
    y, x = np.mgrid[0 : hw[0], 0 : hw[1]]
    r_u = np.hypot(x - 0.5 * hw[1], y - 0.5 * hw[0]) / f_px
    beyond = r_u > 1 / (2 * np.sqrt(2.0)) + 1e-4
    assert beyond.any() and (~beyond).any()
    assert not np.any(valid[beyond])
    assert np.all(np.isfinite(out)) and np.all(out[beyond] == 0)

    def loss(params):
        return jnp.sum(undistort_image(image, Camera(*params))[0])

    grad = jax.jit(jax.grad(loss))(jnp.array([0.3, 0.5, 0.5, 2.0]))
    assert np.all(np.isfinite(np.asarray(grad)))
