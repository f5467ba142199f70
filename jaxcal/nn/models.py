"""The calibration networks: a Flax NNX ResNet-34 backbone with DeepSup and MultiTask heads.

Both networks take a batch of images ``(B, H, W, 3)`` float32 in ``[0, 1]`` (any size divisible
by 32; the presets keep the paper's 1:3 aspect) and return a dict ``{"cx", "cy", "f", "lam"}``
of ``(B,)`` float32 arrays in the normalized convention of the *network input* (DESIGN.md:
``f = f_px / W``, ``cx = cx_px / W``, ``cy = cy_px / H``, ``lam`` on the normalized plane).
ImageNet mean/std normalization happens inside the model.

Backbone (the paper's, after He et al. 2016): torchvision's ResNet-34 — a 7x7/2 stem, a 3x3/2
max pool, four stages of BasicBlocks ``[3, 4, 6, 3]`` with ``(1, 2, 4, 8) * width`` channels —
without the final average pool. Attribute names mirror torchvision's state-dict keys
(``conv1``, ``bn1``, ``layer1[0].conv1``, ``layer2[0].downsample_conv``...) so that
:mod:`jaxcal.nn.torch_convert` is a rename and a transpose. Padding is explicit and symmetric, as in
PyTorch (``"SAME"`` would pad stride-2 layers asymmetrically and break the weight conversion).
``width`` is 64 for ResNet-34 proper; smaller widths keep the depth and layout for fast tests and
CPU training.

Heads (the paper's Sec. IV-A): a few 3x3 conv + BatchNorm + ReLU layers, then 1x1 convolutions
without bias, all Glorot-initialized. **How the map becomes four numbers, and why it keeps absolute
position**: a global average pool is translation invariant, so it cannot say *where* in the frame
the principal point is — and a shifted principal point is exactly a shifted crop of the same
scene. Each head therefore appends two coordinate channels (the cell centre's ``x`` and ``y``,
scaled to ``[-1, 1]`` across the input) to its input and again before its 1x1 layers, and its last
1x1 layer emits, for every output, a value map and an attention-logit map; the output is the
softmax-attention-weighted mean of the value map over the spatial grid. The value map can be
affine in the coordinates (a soft arg-max: "the distortion centre is where the attention
peaks"), and the attention can select where the evidence is (straight lines near the centre, the
vanishing region). Unlike flatten + dense over a fixed grid, the head works at any input size, so
the smoke, cpu and paper presets share one architecture and a test at 32x96 checks the real code.

Outputs are offsets from the training ranges' centres in units of the ranges' widths:
``f = centre_f + width_f * v_f``, so a freshly initialized network (``v`` near 0) predicts the
middle of each range and the training loss (:func:`jaxcal.training.train`) measures errors as
fractions of each range.

DeepSup (the paper's network): branch 1 regresses ``(cx, cy)`` from ``layer3`` (stride 16),
branch 2 regresses ``(f, lam)`` from ``layer4`` (stride 32). The paper orders the parameters
"principal point first" because a known centre is a prerequisite for judging radial distortion;
supervising it at an intermediate stage forces the shared early layers to encode it, and the
later stage builds on those features. ``layer3`` rather than ``layer2``: its receptive field
already spans a large part of the image (the centre is a global property — the point about which
the distortion is symmetric), while its stride-16 grid (20 x 60 cells at 320 x 960) is twice as
fine as ``layer4``'s, which matters for a quantity whose whole range is +-5 % of the width.
MultiTask (the paper's baseline): one head on ``layer4`` predicting all four.

**What the distortion output regresses** (``distortion_target``). The pixels show distortion in
image units: a point at ``u = (x - cx_px) / W`` moves by the factor ``1 / (1 + (lam / f**2)
|u|**2)``, so the same ``lam`` bends a narrow view (large ``f``) far less than a wide one.
``"lam"`` (the paper's) regresses ``lam`` itself, which asks one head to multiply what it sees
by ``f**2`` — a product it must learn from L1 alone. ``"lam_image"`` regresses the visible
``lam_image = lam / f**2`` (:func:`lam_image`, range :data:`LAM_IMAGE_RANGE`) and returns
``lam = lam_image * f**2`` from the network's own ``f``; the training loss then supervises both
``lam_image`` and ``lam``. Either way the output dict has ``cx, cy, f, lam`` (plus
``lam_image`` for the second).

**Spreads** (``spread=True``): each head also emits, per parameter it serves (``lam`` for
``lam_image``), a log-scale map and its own attention, pooled the same way, and returns
``spread_NAME = width * SPREAD_AT_ZERO * exp(v)``: the scale ``b`` of a Laplace distribution of
the error, in the parameter's units (its median absolute error is ``b ln 2``). The training
(:func:`jaxcal.training.train.spread_losses`) fits it by the Laplace negative log-likelihood of the
value's error, the value itself keeping the paper's L1.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxcal.nn import compilation, winograd

PARAMETER_NAMES = ("cx", "cy", "f", "lam")
# The paper's training ranges (DESIGN.md); the offsets the heads predict are relative to these.
PAPER_RANGES = {"f": (0.6, 1.8), "cx": (0.45, 0.55), "cy": (0.45, 0.55), "lam": (-1.0, 0.0)}
# torchvision's ImageNet statistics: the backbone may be initialized from its weights.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
RESNET34_STAGES = (3, 4, 6, 3)
DISTORTION_TARGETS = ("lam", "lam_image")
# A spread head's output at a zero log-offset, in units of its parameter's range width: about a
# trained network's typical error, so that a fresh head starts near the scale it must learn.
SPREAD_AT_ZERO = 0.05
# Normalization range of lam / f**2 (the model docstring): the paper's box spans [-2.8, 0], but
# feasibility keeps 95 % of the synthetic cameras above -0.72 (KITTI-like sources) or -1.17 (the
# cpu preset's 110-degree sources).
LAM_IMAGE_RANGE = (-1.0, 0.0)


def lam_image(lam, f):
    """The division coefficient on the plane normalized by the image width: ``lam / f**2``."""
    return lam / f**2


def variance_scaling(scale: float, mode: str, distribution: str):
    """``jax.nn.initializers.variance_scaling`` (``(kh, kw, in, out)`` kernels) that draws on the
    host with numpy when its key is concrete.

    XLA compiles each of a network's ~200 random initializers as kernels of their own: building
    ResNet-34 took 15-60 s on a 2-core CPU, eagerly or under ``jit``, for a few milliseconds of
    numpy work. The numpy draw is seeded by the key's bits, so it is as reproducible. Under a
    transformation (``jit``, ``nnx.eval_shape``) the key is abstract and jax's own initializer,
    with the same distribution, runs instead."""
    traced = nnx.initializers.variance_scaling(scale, mode, distribution)

    def init(key, shape, dtype=jnp.float32):
        if isinstance(key, jax.core.Tracer):
            return traced(key, shape, dtype)
        receptive = math.prod(shape[:-2])
        fans = {"fan_in": shape[-2] * receptive, "fan_out": shape[-1] * receptive}
        fans["fan_avg"] = 0.5 * (fans["fan_in"] + fans["fan_out"])
        std = math.sqrt(scale / fans[mode])
        generator = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
        if distribution == "normal":
            values = generator.normal(0.0, std, shape)
        elif distribution == "uniform":
            values = generator.uniform(-math.sqrt(3.0) * std, math.sqrt(3.0) * std, shape)
        else:
            raise ValueError(f"unsupported distribution {distribution!r}")
        return jnp.asarray(values, dtype)

    return init


# Glorot (Xavier) uniform for the new layers, as the paper says.
_glorot = variance_scaling(1.0, "fan_avg", "uniform")
# He-normal (fan_out), as torchvision initializes ResNet convolutions.
_he_fan_out = variance_scaling(2.0, "fan_out", "normal")


class Conv(nnx.Conv):
    """``nnx.Conv`` whose input goes through :func:`jaxcal.nn.compilation.weight_gradient_input`
    (on CPU, XLA would otherwise recompute the input's BatchNorm and ReLU inside a slow
    transpose for the weight gradient). A padded 3x3 stride-1 convolution of 64-256 channels
    in float32 on CPU, on a large enough image, runs Winograd's algorithm
    (:mod:`jaxcal.nn.winograd`; differentiated, for the input's gradient too, the kernel's
    gradient being XLA's); after :func:`prepare_for_inference`, with its kernel transformed
    once, from 64 to 512 channels (:data:`jaxcal.nn.winograd.PREPARED_FEATURES`)."""

    def __call__(self, inputs: jax.Array) -> jax.Array:
        inputs = compilation.weight_gradient_input(inputs)
        transformed = getattr(self, "transformed_kernel", None)
        if transformed is not None and self._winograd(inputs, prepared=True):
            return winograd.conv3x3_prepared(inputs, self.kernel[...], transformed[...])
        if self._winograd(inputs):
            return winograd.conv3x3(inputs, self.kernel[...])
        return super().__call__(inputs)

    def winograd_shaped(self) -> bool:
        """A padded 3x3 stride-1 convolution without bias or mask (what Winograd's F(4x4, 3x3)
        computes)."""
        return (
            self.kernel_size == (3, 3)
            and tuple(np.broadcast_to(self.strides, 2)) == (1, 1)
            and self.padding == ((1, 1), (1, 1))
            and self.input_dilation in (1, None, (1, 1))
            and self.kernel_dilation in (1, None, (1, 1))
            and self.feature_group_count == 1
            and not self.use_bias
            and self.mask is None
        )

    def _winograd(self, inputs: jax.Array, prepared: bool = False) -> bool:
        dtypes = {inputs.dtype, self.kernel[...].dtype, jnp.dtype(self.dtype or inputs.dtype)}
        return (
            self.winograd_shaped()
            and len(dtypes) == 1
            and winograd.applies(
                self.in_features, self.out_features, inputs.dtype, inputs.shape, prepared=prepared
            )
        )


class TransformedKernel(nnx.Variable):
    """A convolution kernel's Winograd transform (``jaxcal.nn.winograd.transformed_kernel``), made
    once for inference by :func:`prepare_for_inference`; not a parameter, never trained."""


def prepare_for_inference(model: nnx.Module) -> nnx.Module:
    """Transform, once, the kernels of ``model``'s convolutions that Winograd's algorithm may
    evaluate (:data:`jaxcal.nn.winograd.PREPARED_FEATURES`), so that no call remakes them; returns
    ``model``, changed in place. Call it on final weights (an inference network: the
    ``Predictor`` does at load): evaluated, a convolution uses the kernel transformed here, even
    if ``kernel`` changed since; differentiated, it uses ``kernel`` alone."""
    for _, module in nnx.iter_modules(model):
        if (
            isinstance(module, Conv)
            and module.winograd_shaped()
            and winograd.features_in_range(module.in_features, module.out_features, prepared=True)
        ):
            kernel = module.kernel[...]
            module.transformed_kernel = TransformedKernel(winograd.transformed_kernel(kernel))
    return model


def _conv(in_features, out_features, kernel, *, strides=1, init=_he_fan_out, dtype, rngs):
    """A bias-free convolution with PyTorch's symmetric padding ``kernel // 2``."""
    pad = kernel // 2
    return Conv(
        in_features,
        out_features,
        (kernel, kernel),
        strides=strides,
        padding=((pad, pad), (pad, pad)),
        use_bias=False,
        kernel_init=init,
        dtype=dtype,
        rngs=rngs,
    )


def _batch_norm(features, *, zero_scale=False, dtype, rngs):
    """BatchNorm with PyTorch's defaults: momentum 0.9 (torch's 0.1), epsilon 1e-5."""
    scale_init = nnx.initializers.zeros_init() if zero_scale else nnx.initializers.ones_init()
    return nnx.BatchNorm(
        features, momentum=0.9, epsilon=1e-5, scale_init=scale_init, dtype=dtype, rngs=rngs
    )


class BasicBlock(nnx.Module):
    """ResNet's two-conv residual block; a 1x1 projection where the shape changes."""

    def __init__(self, in_features: int, features: int, *, strides: int = 1, dtype=None, rngs):
        self.conv1 = _conv(in_features, features, 3, strides=strides, dtype=dtype, rngs=rngs)
        self.bn1 = _batch_norm(features, dtype=dtype, rngs=rngs)
        self.conv2 = _conv(features, features, 3, dtype=dtype, rngs=rngs)
        # Zero-initialized last scale: each block starts as the identity, which makes training
        # from scratch (no ImageNet weights at hand) markedly more stable (Goyal et al. 2017).
        self.bn2 = _batch_norm(features, zero_scale=True, dtype=dtype, rngs=rngs)
        if strides != 1 or in_features != features:
            self.downsample_conv = _conv(
                in_features, features, 1, strides=strides, dtype=dtype, rngs=rngs
            )
            self.downsample_bn = _batch_norm(features, dtype=dtype, rngs=rngs)
        else:
            self.downsample_conv = self.downsample_bn = None

    def __call__(self, x, use_running_average=None):
        residual = x
        y = nnx.relu(self.bn1(self.conv1(x), use_running_average))
        y = self.bn2(self.conv2(y), use_running_average)
        if self.downsample_conv is not None:
            residual = self.downsample_bn(self.downsample_conv(x), use_running_average)
        return nnx.relu(y + residual)


def max_pool_3x3_stride_2(x: jax.Array) -> jax.Array:
    """PyTorch's ``MaxPool2d(3, stride=2, padding=1)`` on ``(B, H, W, C)``: the maximum of the
    nine strided shifts of the ``-inf``-padded map.

    The same values as ``nnx.max_pool``'s ``reduce_window``, but its gradient is nine cheap
    selects instead of XLA's select-and-scatter, which took ~4x longer on a CPU (0.5 s of a
    ResNet-34 step at 16x128x384). Ties split the gradient evenly where ``reduce_window`` picks
    one; after a ReLU the ties are zeros, whose gradient the ReLU drops anyway."""
    height, width = x.shape[1:3]
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    out_h, out_w = (height + 1) // 2, (width + 1) // 2
    pooled = None
    for dy in range(3):
        for dx in range(3):
            window = padded[:, dy : dy + 2 * out_h - 1 : 2, dx : dx + 2 * out_w - 1 : 2]
            pooled = window if pooled is None else jnp.maximum(pooled, window)
    return pooled


class ResNet(nnx.Module):
    """ResNet backbone without the average pool; returns every stage's feature map."""

    def __init__(
        self,
        *,
        stage_sizes: Sequence[int] = RESNET34_STAGES,
        width: int = 64,
        dtype=None,
        rngs: nnx.Rngs,
    ):
        self.stage_features = tuple(width * 2**i for i in range(len(stage_sizes)))
        self.conv1 = _conv(3, width, 7, strides=2, dtype=dtype, rngs=rngs)
        self.bn1 = _batch_norm(width, dtype=dtype, rngs=rngs)
        in_features = width
        stages = []
        for i, (size, features) in enumerate(zip(stage_sizes, self.stage_features, strict=True)):
            blocks = []
            for j in range(size):
                strides = 2 if i > 0 and j == 0 else 1
                blocks.append(
                    BasicBlock(in_features, features, strides=strides, dtype=dtype, rngs=rngs)
                )
                in_features = features
            stages.append(nnx.List(blocks))
        self.layer1, self.layer2, self.layer3, self.layer4 = stages
        self.dtype = dtype

    def __call__(self, images, use_running_average=None) -> dict[str, jax.Array]:
        """``images (B, H, W, 3)`` float32 in [0, 1] -> ``{"layer1": (B, H/4, W/4, C1), ...,
        "layer4": (B, H/32, W/32, C4)}``."""
        mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
        std = jnp.asarray(IMAGENET_STD, jnp.float32)
        x = (images.astype(jnp.float32) - mean) / std
        if self.dtype is not None:
            x = x.astype(self.dtype)
        x = nnx.relu(self.bn1(self.conv1(x), use_running_average))
        x = max_pool_3x3_stride_2(x)
        features = {}
        for name in ("layer1", "layer2", "layer3", "layer4"):
            for block in getattr(self, name):
                x = block(x, use_running_average)
            features[name] = x
        return features


ResNet34 = functools.partial(ResNet, stage_sizes=RESNET34_STAGES)


def coordinate_channels(hw: tuple[int, int], dtype=jnp.float32) -> jax.Array:
    """``(H, W, 2)`` cell-centre coordinates ``(x, y)`` in ``[-1, 1]`` across the map: cell
    ``j`` of ``W`` sits at ``2 (j + 0.5) / W - 1``, which is where its receptive field's centre
    falls in the input image in the same units, whatever the stride."""
    height, width = hw
    x = 2.0 * (jnp.arange(width, dtype=jnp.float32) + 0.5) / width - 1.0
    y = 2.0 * (jnp.arange(height, dtype=jnp.float32) + 0.5) / height - 1.0
    grid = jnp.stack(jnp.meshgrid(x, y, indexing="xy"), axis=-1)
    return grid.astype(dtype)


def _with_coordinates(x: jax.Array) -> jax.Array:
    coords = coordinate_channels(x.shape[1:3], x.dtype)
    return jnp.concatenate([x, jnp.broadcast_to(coords, (*x.shape[:3], 2))], axis=-1)


class RegressionHead(nnx.Module):
    """Feature map -> named scalars, by attention-weighted pooling that keeps position.

    3x3 conv + BN + ReLU (``num_convs`` times) on features and coordinates, then 1x1 convs
    without bias: ``features + 2 -> hidden`` (ReLU) and ``hidden + 2 -> 2 * len(names)``
    (a value and an attention logit per output). See the module docstring for why."""

    def __init__(
        self,
        in_features: int,
        names: Sequence[str],
        *,
        features: int = 256,
        hidden: int = 128,
        num_convs: int = 2,
        ranges: dict | None = None,
        spread_names: Sequence[str] = (),
        dtype=None,
        rngs: nnx.Rngs,
    ):
        ranges = PAPER_RANGES if ranges is None else ranges
        self.names = tuple(names)
        self.spread_names = tuple(spread_names)
        self.spread_widths = tuple(float(ranges[n][1] - ranges[n][0]) for n in self.spread_names)
        self.centres = tuple(0.5 * (ranges[n][0] + ranges[n][1]) for n in self.names)
        self.widths = tuple(float(ranges[n][1] - ranges[n][0]) for n in self.names)
        convs, norms = [], []
        for i in range(num_convs):
            convs.append(
                _conv(
                    (in_features if i == 0 else features) + 2,
                    features,
                    3,
                    init=_glorot,
                    dtype=dtype,
                    rngs=rngs,
                )
            )
            norms.append(_batch_norm(features, dtype=dtype, rngs=rngs))
        self.convs, self.norms = nnx.List(convs), nnx.List(norms)
        self.hidden = _conv(features + 2, hidden, 1, init=_glorot, dtype=dtype, rngs=rngs)
        self.out = _conv(hidden + 2, 2 * len(self.names), 1, init=_glorot, dtype=dtype, rngs=rngs)
        if self.spread_names:
            self.spread = _conv(
                hidden + 2, 2 * len(self.spread_names), 1, init=_glorot, dtype=dtype, rngs=rngs
            )

    def __call__(self, x, use_running_average=None) -> dict[str, jax.Array]:
        """``x (B, h, w, C)`` -> ``{name: (B,) float32}`` in the normalized convention."""
        for conv, norm in zip(self.convs, self.norms, strict=True):
            x = nnx.relu(norm(conv(_with_coordinates(x)), use_running_average))
        hidden = _with_coordinates(nnx.relu(self.hidden(_with_coordinates(x))))
        offsets = _attention_pool(self.out(hidden))
        outputs = {
            name: centre + width * offsets[:, i]
            for i, (name, centre, width) in enumerate(
                zip(self.names, self.centres, self.widths, strict=True)
            )
        }
        if self.spread_names:
            log_spreads = _attention_pool(self.spread(hidden))
            for i, (name, width) in enumerate(
                zip(self.spread_names, self.spread_widths, strict=True)
            ):
                outputs[f"spread_{name}"] = width * SPREAD_AT_ZERO * jnp.exp(log_spreads[:, i])
        return outputs


def _attention_pool(x: jax.Array) -> jax.Array:
    """``(B, h, w, 2 n)`` value and attention-logit maps -> ``(B, n)`` attention-weighted means
    of the values over the grid."""
    x = x.astype(jnp.float32)
    n = x.shape[-1] // 2
    values = x[..., :n].reshape(x.shape[0], -1, n)
    attention = jax.nn.softmax(x[..., n:].reshape(x.shape[0], -1, n), axis=1)
    return jnp.sum(attention * values, axis=1)


def _eval_flag(train: bool | None):
    """``model(images, train)`` -> the BatchNorm flag; ``None`` keeps the module's own mode
    (``model.train()`` / ``model.eval()``)."""
    return None if train is None else not train


class _CalibrationNetwork(nnx.Module):
    """A ResNet backbone and regression heads; subclasses say which head reads which stage."""

    def __init__(
        self,
        *,
        width: int = 64,
        stage_sizes: Sequence[int] = RESNET34_STAGES,
        head_features: int | None = None,
        ranges: dict | None = None,
        distortion_target: str = "lam",
        spread: bool = False,
        dtype=None,
        rngs: nnx.Rngs,
    ):
        if distortion_target not in DISTORTION_TARGETS:
            raise ValueError(
                f"distortion_target must be one of {DISTORTION_TARGETS}, got {distortion_target!r}"
            )
        self.distortion_name = distortion_target
        self.predicts_spread = bool(spread)
        ranges = {**PAPER_RANGES, **(ranges or {}), "lam_image": LAM_IMAGE_RANGE}
        self.backbone = ResNet(stage_sizes=stage_sizes, width=width, dtype=dtype, rngs=rngs)
        features = self.backbone.stage_features[2] if head_features is None else head_features
        make_head = functools.partial(
            RegressionHead,
            features=features,
            hidden=max(features // 2, 8),
            ranges=ranges,
            dtype=dtype,
            rngs=rngs,
        )
        self._build_heads(make_head, *self.backbone.stage_features[2:])

    def _build_heads(self, make_head, layer3_features: int, layer4_features: int):
        raise NotImplementedError

    def _spread_names(self, names: Sequence[str]) -> tuple[str, ...]:
        """The parameters a head gives spreads for: its own, ``lam`` for ``lam_image``."""
        if not self.predicts_spread:
            return ()
        return tuple("lam" if n == "lam_image" else n for n in names)

    def _with_lam(self, outputs: dict) -> dict:
        """``lam`` from ``lam_image`` and ``f`` when the network regresses ``lam_image``."""
        if self.distortion_name == "lam_image":
            outputs["lam"] = outputs["lam_image"] * outputs["f"] ** 2
        return outputs


class DeepSup(_CalibrationNetwork):
    """The paper's network: ``(cx, cy)`` supervised at ``layer3``, ``(f, lam)`` at ``layer4``."""

    def _build_heads(self, make_head, layer3_features, layer4_features):
        focal_names = ("f", self.distortion_name)
        self.principal_point_head = make_head(
            layer3_features, ("cx", "cy"), spread_names=self._spread_names(("cx", "cy"))
        )
        self.focal_distortion_head = make_head(
            layer4_features, focal_names, spread_names=self._spread_names(focal_names)
        )

    def __call__(self, images, train: bool | None = None) -> dict[str, jax.Array]:
        flag = _eval_flag(train)
        features = self.backbone(images, flag)
        return self._with_lam(
            {
                **self.principal_point_head(features["layer3"], flag),
                **self.focal_distortion_head(features["layer4"], flag),
            }
        )


class MultiTask(_CalibrationNetwork):
    """The paper's baseline: all four parameters from ``layer4``."""

    def _build_heads(self, make_head, layer3_features, layer4_features):
        names = ("cx", "cy", "f", self.distortion_name)
        self.calibration_head = make_head(
            layer4_features, names, spread_names=self._spread_names(names)
        )

    def __call__(self, images, train: bool | None = None) -> dict[str, jax.Array]:
        flag = _eval_flag(train)
        return self._with_lam(self.calibration_head(self.backbone(images, flag)["layer4"], flag))


MODELS = {"deepsup": DeepSup, "multitask": MultiTask}


def create_model(
    name: str,
    *,
    width: int = 64,
    stage_sizes: Sequence[int] = RESNET34_STAGES,
    head_features: int | None = None,
    ranges: dict | None = None,
    distortion_target: str = "lam",
    spread: bool = False,
    compute_dtype: str = "float32",
    rngs: nnx.Rngs,
):
    """The model called ``name`` ("deepsup" | "multitask"); parameters are always float32,
    ``compute_dtype="bfloat16"`` runs the convolutions in bf16 (for GPUs). ``stage_sizes``
    other than ResNet-34's ``(3, 4, 6, 3)`` exist for fast tests of the training machinery."""
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; expected one of {sorted(MODELS)}")
    dtype = None if compute_dtype == "float32" else jnp.dtype(compute_dtype)
    return MODELS[name](
        width=width,
        stage_sizes=tuple(stage_sizes),
        head_features=head_features,
        ranges=ranges,
        distortion_target=distortion_target,
        spread=spread,
        dtype=dtype,
        rngs=rngs,
    )
