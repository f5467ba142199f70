"""The networks: ResNet-34 layout, output convention, position-keeping heads, BatchNorm modes."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from jaxcal.nn import models

# torchvision's resnet34 has 21,797,672 parameters; its fc layer (512 x 1000 + 1000) is not ours.
TORCHVISION_RESNET34_WITHOUT_FC = 21_797_672 - 513_000
TINY = dict(width=4, head_features=8)
SHALLOW = dict(TINY, stage_sizes=(1, 1, 1, 1))  # the training machinery, compiled fast


def _count(tree) -> int:
    return sum(int(np.prod(leaf.shape)) for leaf in jax.tree.leaves(tree))


def _forward(model, images, train=False):
    graphdef, state = nnx.split(model)
    return jax.jit(lambda s, x: nnx.merge(graphdef, s)(x, train=train))(state, images)


def test_backbone_matches_torchvision_resnet34_parameter_count():
    backbone = nnx.eval_shape(lambda: models.ResNet34(rngs=nnx.Rngs(0)))
    assert _count(nnx.state(backbone, nnx.Param)) == TORCHVISION_RESNET34_WITHOUT_FC
    stats = nnx.state(backbone, nnx.BatchStat)
    # 36 BatchNorms (stem, 2 per block x 16, 3 projections), a mean and a variance each.
    assert len(jax.tree.leaves(stats)) == 2 * 36


@pytest.mark.parametrize("name", ["deepsup", "multitask"])
def test_zero_last_layer_predicts_the_range_centres(name):
    # The real ResNet-34 depth for one of the two: its forward pass at a tiny width.
    model = models.create_model(name, **(TINY if name == "deepsup" else SHALLOW), rngs=nnx.Rngs(0))
    for head in (m for _, m in nnx.iter_graph(model) if isinstance(m, models.RegressionHead)):
        head.out.kernel[...] = jnp.zeros_like(head.out.kernel[...])
    images = jax.random.uniform(jax.random.key(1), (2, 32, 96, 3))
    out = _forward(model, images)
    assert sorted(out) == ["cx", "cy", "f", "lam"]
    for key, (low, high) in models.PAPER_RANGES.items():
        assert out[key].shape == (2,) and out[key].dtype == jnp.float32
        np.testing.assert_allclose(out[key], 0.5 * (low + high), atol=1e-6)


def test_outputs_scale_with_the_ranges():
    ranges = {"f": (1.0, 3.0), "cx": (0.4, 0.6), "cy": (0.3, 0.7), "lam": (-0.5, 0.5)}
    images = jax.random.uniform(jax.random.key(1), (2, 32, 96, 3))
    paper = _forward(models.create_model("multitask", **TINY, rngs=nnx.Rngs(0)), images)
    other = _forward(
        models.create_model("multitask", **TINY, ranges=ranges, rngs=nnx.Rngs(0)), images
    )
    for key, (low, high) in ranges.items():
        p_low, p_high = models.PAPER_RANGES[key]
        offset = (paper[key] - 0.5 * (p_low + p_high)) / (p_high - p_low)
        np.testing.assert_allclose(
            other[key], 0.5 * (low + high) + offset * (high - low), atol=1e-5
        )


def test_coordinate_channels_are_cell_centres():
    coords = np.asarray(models.coordinate_channels((2, 4)))
    np.testing.assert_allclose(coords[0, :, 0], [-0.75, -0.25, 0.25, 0.75])
    np.testing.assert_allclose(coords[:, 0, 1], [-0.5, 0.5])


def _hot_cell_batch(key, n, hw=(4, 12), channels=4):
    """Feature maps that are zero but for one cell; the labels encode that cell's position."""
    key_i, key_j = jax.random.split(key)
    i = jax.random.randint(key_i, (n,), 0, hw[0])
    j = jax.random.randint(key_j, (n,), 0, hw[1])
    x = jnp.zeros((n, *hw, channels)).at[jnp.arange(n), i, j, 0].set(1.0)
    return x, {"cx": 0.45 + 0.1 * (j + 0.5) / hw[1], "cy": 0.45 + 0.1 * (i + 0.5) / hw[0]}


def test_head_reads_absolute_position():
    # Only where the hot cell is tells the label: a translation-invariant pooling cannot beat
    # predicting the centre (mean error 0.25 range widths). The head must get well below.
    head = models.RegressionHead(
        4, ("cx", "cy"), features=16, hidden=16, num_convs=1, rngs=nnx.Rngs(0)
    )
    graphdef, params, stats = nnx.split(head, nnx.Param, nnx.BatchStat)
    params, stats = nnx.to_pure_dict(params), nnx.to_pure_dict(stats)
    tx = optax.adam(1e-2)
    opt_state = tx.init(params)

    @jax.jit
    def step(params, stats, opt_state, key):
        x, y = _hot_cell_batch(key, 32)

        def loss(params):
            model = nnx.merge(graphdef, params, stats)
            out = model(x, use_running_average=False)
            value = sum(jnp.mean(jnp.abs(out[k] - y[k])) / 0.1 for k in y)
            return value, nnx.to_pure_dict(nnx.state(model, nnx.BatchStat))

        grads, stats = jax.grad(loss, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, opt_state

    for i in range(250):
        params, stats, opt_state = step(params, stats, opt_state, jax.random.key(i))
    x, y = _hot_cell_batch(jax.random.key(10**6), 256)
    out = nnx.merge(graphdef, params, stats)(x, use_running_average=True)
    for k in y:
        assert float(jnp.mean(jnp.abs(out[k] - y[k]))) / 0.1 < 0.06


def test_deepsup_principal_point_comes_from_layer3():
    images = jax.random.uniform(jax.random.key(1), (2, 32, 96, 3))
    for name, layer4_feeds_cx in (("deepsup", False), ("multitask", True)):
        model = models.create_model(name, **SHALLOW, rngs=nnx.Rngs(0))
        graphdef, params, rest = nnx.split(model, nnx.Param, ...)

        def cx_sum(params, graphdef=graphdef, rest=rest):
            return jnp.sum(nnx.merge(graphdef, params, rest)(images, train=False)["cx"])

        grads = jax.jit(jax.grad(cx_sum))(params)
        layer4 = grads["backbone"]["layer4"]
        layer3 = grads["backbone"]["layer3"]
        assert any(bool(jnp.any(g != 0)) for g in jax.tree.leaves(layer3))
        assert any(bool(jnp.any(g != 0)) for g in jax.tree.leaves(layer4)) == layer4_feeds_cx


def test_train_flag_drives_batch_norm():
    model = models.create_model("deepsup", **SHALLOW, rngs=nnx.Rngs(0))
    images = jax.random.uniform(jax.random.key(1), (4, 32, 96, 3))
    graphdef, params, stats = nnx.split(model, nnx.Param, nnx.BatchStat)

    @functools.partial(jax.jit, static_argnums=3)
    def run(params, stats, images, train):
        m = nnx.merge(graphdef, params, stats)
        out = m(images, train=train)
        return out, nnx.state(m, nnx.BatchStat)

    before = nnx.to_pure_dict(stats)
    eval_out, eval_stats = run(params, stats, images, False)
    train_out, train_stats = run(params, stats, images, True)
    unchanged = jax.tree.map(np.array_equal, before, nnx.to_pure_dict(eval_stats))
    assert all(jax.tree.leaves(unchanged))
    # momentum 0.9: the stem's running mean moves a tenth of the way from 0 to the batch mean.
    conv = nnx.merge(graphdef, params, stats).backbone.conv1
    normalized = (images - jnp.asarray(models.IMAGENET_MEAN)) / jnp.asarray(models.IMAGENET_STD)
    batch_mean = jnp.mean(conv(normalized), axis=(0, 1, 2))
    mean = nnx.to_pure_dict(train_stats)["backbone"]["bn1"]["mean"]
    np.testing.assert_allclose(mean, 0.1 * batch_mean, rtol=1e-4, atol=1e-6)
    assert not np.allclose(eval_out["f"], train_out["f"])


def test_bfloat16_compute_stays_close_to_float32():
    images = jax.random.uniform(jax.random.key(1), (2, 32, 96, 3))
    config = dict(width=8, head_features=8, stage_sizes=(1, 1, 1, 1))
    f32 = _forward(models.create_model("deepsup", **config, rngs=nnx.Rngs(0)), images)
    bf16 = _forward(
        models.create_model("deepsup", **config, compute_dtype="bfloat16", rngs=nnx.Rngs(0)),
        images,
    )
    for key, (low, high) in models.PAPER_RANGES.items():
        assert bf16[key].dtype == jnp.float32
        assert float(jnp.max(jnp.abs(bf16[key] - f32[key]))) / (high - low) < 0.05


def test_unknown_model_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown model 'resnet'"):
        models.create_model("resnet", rngs=nnx.Rngs(0))


@pytest.mark.parametrize("shape", [(2, 16, 48, 3), (1, 7, 9, 2)])
def test_max_pool_matches_reduce_window_values_and_gradients(shape):
    x = jnp.asarray(np.random.default_rng(0).normal(size=shape).astype(np.float32))

    def reference(x):
        return nnx.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))

    np.testing.assert_array_equal(models.max_pool_3x3_stride_2(x), reference(x))
    weights = jnp.asarray(np.random.default_rng(1).normal(size=reference(x).shape), jnp.float32)
    grads = [
        jax.grad(lambda x, f=f: jnp.sum(f(x) * weights))(x)
        for f in (models.max_pool_3x3_stride_2, reference)
    ]
    # Continuous inputs have no ties: the gradients agree exactly.
    np.testing.assert_allclose(grads[0], grads[1], atol=1e-6)


@pytest.mark.parametrize("name", ["deepsup", "multitask"])
def test_lam_image_target_returns_lam_from_the_networks_own_f(name):
    model = models.create_model(name, **SHALLOW, distortion_target="lam_image", rngs=nnx.Rngs(0))
    images = jax.random.uniform(jax.random.key(2), (3, 32, 96, 3))
    out = _forward(model, images)
    assert sorted(out) == ["cx", "cy", "f", "lam", "lam_image"]
    np.testing.assert_allclose(out["lam"], out["lam_image"] * out["f"] ** 2, rtol=1e-6)
    # lam_image is the coefficient in width-normalized pixels: u = s * f moves as s does.
    s = np.array([0.3, -0.2])
    f, lam = 1.4, -0.6
    u = s * f
    np.testing.assert_allclose(
        u / (1 + models.lam_image(lam, f) * u @ u), f * s / (1 + lam * s @ s), rtol=1e-12
    )
    with pytest.raises(ValueError, match="distortion_target"):
        models.create_model(name, **SHALLOW, distortion_target="k1", rngs=nnx.Rngs(0))
