"""Training-step and inference throughput of jaxcal's DeepSup against the same network in PyTorch.

The job, per size (128x384 and 320x960) in one run:
- **train step**: forward in training mode (batch statistics), the four L1 losses, backward and
  one Adam update, on a batch of ready images (the on-device synthesis is excluded from both, so
  that the networks are compared alone; ``--with-synthesis`` times jaxcal's whole step as well);
- **inference**: forward in eval mode (running statistics), no gradients.

jaxcal: :class:`jaxcal.models.DeepSup` through the functional jit boundary of
:mod:`jaxcal.train` (state donated). PyTorch: torch's eager CPU kernels (oneDNN), ``channels_last``
tensors and model, the same layers — :func:`jaxcal.torch_convert.torch_resnet34` plus the
position-keeping heads written out below — ``torch.optim.Adam``. Both get every CPU thread.
Rounds alternate between the contenders so that load from other processes on a shared machine
falls on all alike, in an order rotated one place per round (the one timed first after another
framework's threads had run lost in every fixed order; each timing follows one untimed call of
its own contender); the figure is the median over rounds, and the spread (min-max over rounds)
is printed next to it. The figures below were measured in fixed orders.

Variants (``--variants``): ``jaxcal`` (float32 as jaxcal trains: its compiler options,
:mod:`jaxcal.compilation` -- YNNPACK keeps the reductions, the convolutions run on Eigen -- and
the convolutions' fusion barrier), ``jaxcal-no-barrier``, ``jaxcal-xla-default`` (XLA's
defaults: YNNPACK takes the convolutions too), ``jaxcal-ynn-off``, ``jaxcal-onednn``,
``jaxcal-bf16`` (bf16 compute, float32 parameters); ``--torch-bf16`` adds PyTorch under bf16
autocast. ``--xla-flags`` sets ``XLA_FLAGS`` before jax loads, for other levers. The last
output line is one JSON object with every figure.

Measured on the 2-core x86 machine with nothing else running (jax 0.10.2, torch 2.13.0, width
64); the machine's speed drifts between runs (PyTorch's train figure moved from 9.6 to 6.2 to
7.3 img/s within the hour), so compare within a run. img/s jaxcal / PyTorch and the ratio:

- ``--sizes 128x384 --rounds 3 --steps 2 --variants jaxcal jaxcal-no-barrier
  jaxcal-xla-default``, batch 16: train 5.61 / 7.32 (**0.77x**; without the barrier 0.73x,
  XLA's defaults 0.48x); inference 25.9 / 30.6 (**0.85x**; XLA's defaults 0.66x). A run of
  ``jaxcal`` against ``jaxcal-no-barrier`` alone: train 0.97x against 0.84x (+16 %).
- ``--sizes 320x960 --rounds 3 --steps 2 --variants jaxcal jaxcal-no-barrier
  jaxcal-xla-default``, batch 4 (the paper's input): train 1.16 / 1.29 (**0.90x**; without the
  barrier 0.76x, XLA's defaults 0.42x); inference 3.50 / 3.42 (**1.02x**; XLA's defaults 0.77x).
- Before the barrier, ``--sizes 128x384 320x960 --variants jaxcal jaxcal-xla-default
  jaxcal-bf16 --with-synthesis``: 128x384 train 6.86 / 9.64 (0.71x; XLA's defaults 0.45x, bf16
  0.63x, with the on-device synthesis 0.70x), inference 26.7 / 33.0 (0.81x; defaults 0.59x);
  320x960 batch 4 train 0.76 / 1.09 (0.70x; defaults 0.46x; with synthesis 0.75x), inference
  4.50 / 5.06 (0.89x; defaults 0.73x).

Where the time went (a profile of the train step at 128x384, ``jax.profiler`` thunk times,
before the barrier): of 2.4 s per step, about 0.74 s were the transposes XLA inserts in front of
each Eigen weight-gradient convolution (the activation to channels-major, the batch minor),
fused with the recomputed BatchNorm and ReLU: such a fused transpose runs 5x slower than a plain
one (8.5 vs 1.6 ms for a 16x32x96x64 tensor). An optimization barrier is removed by the CPU
pipeline and no XLA flag keeps the fusion apart; YNNPACK's element-wise fusions do, but cost
more elsewhere (0.63x); the one-trip loop of :func:`jaxcal.compilation.weight_gradient_input`
does. Writing the weight gradient as GEMMs (nine shifted taps, or one im2col) was 3-4x slower
than Eigen's convolution.
The >= 1.0x target is met for inference at 320x960 only (1.02x); training is at 0.77-0.90x.

Three more XLA levers (``--sizes 128x384 --rounds 3 --steps 2``, two runs with the variants in
opposite orders; batch 16): train ``jaxcal`` 0.55x / 0.81x, ``jaxcal-concurrent`` 0.73x / 0.77x,
``jaxcal-vec512`` 0.76x / 0.74x, ``jaxcal-fast-math`` 0.66x (first run only) -- the order moved
the train figures more than the levers did (the variant timed first in a round lost in both
runs): no lever closes the training gap. Inference: ``jaxcal`` 0.85x / 0.72x,
``jaxcal-concurrent`` 0.94x / 0.92x, ``jaxcal-vec512`` 0.99x / 0.93x, ``jaxcal-fast-math``
1.00x: the 512-bit vectors and the concurrency scheduler helped inference in both orders.

In rotated rounds (``--sizes 128x384 --rounds 4 --steps 2 --variants jaxcal jaxcal-vec512
jaxcal-concurrent``, idle cores): train ``jaxcal`` 6.46 img/s (0.69x PyTorch's 9.32),
``jaxcal-vec512`` 0.62x, ``jaxcal-concurrent`` **0.76x**; inference ``jaxcal`` 24.4 img/s
(0.73x PyTorch's 33.5), ``jaxcal-vec512`` 0.83x, ``jaxcal-concurrent`` **0.83x**. The
concurrency scheduler led ``jaxcal`` on inference in all three runs (+11 %, +28 %, +14 %) and on
training in two of three (+33 %, -5 %, +10 %): the candidate for ``jaxcal.compilation``'s
options. Neither reaches 1.0x. After the switch (``--variants jaxcal jaxcal-default-scheduler``,
the same flags): train 6.96 against 6.45 img/s (0.84x against 0.77x PyTorch's 8.32), inference
26.3 against 29.1 (0.73x against 0.81x PyTorch's 36.1): on inference the fourth run went the
other way (-10 %), so the scheduler's inference gain is within the machine's drift; on training
it led three runs of four. At the paper's input (``--sizes 320x960 --rounds 3 --steps 2
--variants jaxcal jaxcal-default-scheduler``, batch 4, idle cores): train 1.274 against 1.273
img/s (0.77x PyTorch's 1.65 both), inference 5.03 against 5.06 (0.87x against 0.88x PyTorch's
5.76): at 320x960 the scheduler changes nothing.

Winograd's F(2x2, 3x3) for the 128-256 channel convolutions when they are evaluated
(:mod:`jaxcal.winograd`; ``--variants jaxcal jaxcal-no-winograd``, idle cores; the training
step differentiates, so it runs XLA's convolution either way): at 128x384 (``--rounds 3``)
inference 22.0 against 19.6 img/s, **0.96x** against 0.85x PyTorch's 23.0, training 0.88x and
0.89x. At 320x960, in the same run, inference 2.46 against 2.58 img/s (0.92x against 0.96x; its
spread 2.36-3.09); run again with ``--rounds 5``, 3.31 against 3.06 img/s, **0.95x** against
0.87x PyTorch's 3.49, training 1.03x and 1.04x. In a run that shared the cores with other work:
+12 % at 128x384 and +14 % at 320x960. So Winograd's algorithm gains about a tenth on inference
in four runs of five and leaves it just under PyTorch's; the >= 1.0x target is still not met.
Kernels transformed once, as the predictor does at load (``jaxcal.models.
prepare_for_inference``; ``jaxcal`` now, against ``jaxcal-unprepared``, which transforms them in
every call and keeps Winograd's algorithm to 128-256 channels; ``--sizes 128x384 320x960
--rounds 3 --steps 2 --variants jaxcal jaxcal-unprepared``, idle cores): inference at 128x384
27.5 against 23.3 img/s, **1.13x** against 0.96x PyTorch's 24.4; at 320x960 3.90 against 3.40,
**1.18x** against 1.02x PyTorch's 3.32 (spreads 3.36-3.94 and 3.35-3.43). Run again with the
two variants in the other order (a slower spell of the machine: PyTorch 21.4 and 3.33 img/s):
**1.09x** against 0.96x and **1.13x** against 0.99x. The 512-channel layers now gain too. The
>= 1.0x target is met for inference in both runs; training 0.90x and 0.98x at 128x384, 1.01x at
320x960 (the training step differentiates, so it runs XLA's convolution either way).
The ``jaxcal-onednn`` variant changes nothing on this jaxlib: its compiled programs hold the
same Eigen convolutions and no oneDNN call (XLA was built without oneDNN).

The C heap (:mod:`jaxcal.allocator`, which ``import jaxcal`` applies, so PyTorch in the same
process gets it too; ``JAXCAL_TUNE_MALLOC=0`` before the run to compare): glibc had served every
large buffer of every step with fresh pages. ``--sizes 128x384 320x960 --rounds 3 --steps 2
--variants jaxcal``, off and on, twice each (a slower day of the machine: PyTorch's 128x384
train step 4.7-6.3 img/s): 128x384 train 4.59 and 5.30 img/s off, 6.01 and 5.86 on (+13 to
+31 %), PyTorch's alike (4.67 and 5.75 off, 6.33 and 6.00 on), so the ratio stayed at 0.92-0.98x;
at 320x960 +7 %. Inference moved within the drift.

Winograd's algorithm in the training step too, and F(4x4, 3x3) instead of F(2x2, 3x3)
(:mod:`jaxcal.winograd`: the forward pass and the input's gradient of the 64-256 channel
layers, 64-512 for a prepared inference network), against ``jaxcal-xla-training`` (XLA's
convolution forward and backward in the training step) and ``jaxcal-no-winograd``:
``--sizes 128x384 320x960 --rounds 3 --steps 2 --variants jaxcal jaxcal-xla-training
jaxcal-no-winograd``, idle cores:

- 128x384: train 6.55 img/s, **1.02x** PyTorch's 6.42 (XLA's training convolution 0.91x, no
  Winograd at all 0.90x); inference 29.4 img/s, **1.30x** PyTorch's 22.6 (no Winograd 0.84x);
- 320x960: train 0.96 img/s, **1.10x** PyTorch's 0.87 (0.98x, 0.97x); inference 5.01 img/s,
  **1.36x** PyTorch's 3.68 (0.84x);
- run again with the variants in the opposite order: train **1.04x** (0.94x, 1.00x) and
  **1.13x** (0.98x, 1.04x), inference **1.32x** (0.85x) and **1.33x** (0.81x).

The >= 1.0x target is met for training and inference at both sizes, in both runs.

With F(2x2, 3x3) in the training step (the same two 128-256 channel ranges; two runs, the
variants in either order): train 1.04x and 0.95x at 128x384 against 0.97x and 0.89x with XLA's
training convolution, 1.05x and 1.00x at 320x960 against 0.87x and 0.99x.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import statistics
import sys
import time
import typing
import unittest.mock

SIZES = {"128x384": ((128, 384), 16), "320x960": ((320, 960), 4)}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--batch", type=int, help="override the per-size batch (16 and 4)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=3, help="timed steps per round")
    parser.add_argument("--xla-flags", default=None, help="XLA_FLAGS for jax (set before import)")
    parser.add_argument(
        "--variants", nargs="+", default=["jaxcal", "jaxcal-xla-default", "jaxcal-bf16"],
        help="jaxcal configurations to time (see JAX_VARIANTS)",
    )  # fmt: skip
    parser.add_argument(
        "--torch-bf16", action="store_true", help="also PyTorch under bf16 autocast"
    )
    parser.add_argument("--skip-torch", action="store_true")
    parser.add_argument("--with-synthesis", action="store_true")
    return parser.parse_args(argv)


ARGS = parse_args() if __name__ == "__main__" else None
if ARGS is not None and ARGS.xla_flags is not None:
    os.environ["XLA_FLAGS"] = ARGS.xla_flags

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from flax import nnx  # noqa: E402

from jaxcal import checkpoints, compilation, models, winograd  # noqa: E402

NAMES = ("cx", "cy", "f", "lam")


# ---- jaxcal ------------------------------------------------------------------------------------


def _jaxcal_options(**extra) -> dict:
    """jaxcal's compiler options with ``extra`` XLA options on top."""
    return {**(compilation.compiler_options() or {}), **extra}


class Variant(typing.NamedTuple):
    """A jaxcal configuration to time."""

    compute_dtype: str
    # XLA compiler options of the jitted programs
    compiler_options: dict | None
    # whether the convolutions' inputs pass jaxcal's fusion barrier when differentiated
    barrier: bool
    # how the inference program's convolutions run: "prepared" through Winograd's algorithm
    # where it applies, the kernels transformed once beforehand as the Predictor does at load
    # (jaxcal.winograd, jaxcal.models.prepare_for_inference), "per-call" transformed in the
    # program, "off" XLA's (in the training step too)
    conv: str
    # the training step's: "winograd" where it applies (jaxcal.winograd.conv3x3), "xla" XLA's
    # forward and backward
    training_conv: str = "winograd"


JAX_VARIANTS = {
    # jaxcal as it trains: YNNPACK keeps the reductions, the convolutions go to Eigen, the
    # concurrency scheduler (jaxcal.compilation), the fusion barrier on.
    "jaxcal": Variant("float32", compilation.compiler_options(), True, "prepared"),
    "jaxcal-bf16": Variant("bfloat16", compilation.compiler_options(), True, "prepared"),
    # jaxcal's compiler options without the fusion barrier.
    "jaxcal-no-barrier": Variant("float32", compilation.compiler_options(), False, "prepared"),
    # XLA's defaults: YNNPACK takes the convolutions too (its weight gradient is the slow case).
    "jaxcal-xla-default": Variant("float32", None, False, "prepared"),
    # YNNPACK off: Eigen convolutions, XLA's own reductions (slow over the batch axes).
    "jaxcal-ynn-off": Variant(
        "float32", {"xla_cpu_experimental_ynn_fusion_type": ""}, False, "prepared"
    ),
    # jaxcal before the concurrency scheduler joined its options (the figures above that name
    # ``jaxcal`` were measured so).
    "jaxcal-default-scheduler": Variant(
        "float32",
        _jaxcal_options(xla_cpu_scheduler_type="CPU_SCHEDULER_TYPE_DEFAULT"),
        True,
        "prepared",
    ),
    # as jaxcal, with one more XLA lever each: 512-bit vectors in XLA's own loops, fast math,
    # the convolutions through oneDNN.
    "jaxcal-vec512": Variant(
        "float32",
        _jaxcal_options(xla_cpu_prefer_vector_width=512),
        True,
        "prepared",
    ),
    "jaxcal-fast-math": Variant(
        "float32",
        _jaxcal_options(xla_cpu_enable_fast_math=True),
        True,
        "prepared",
    ),
    "jaxcal-onednn": Variant("float32", _jaxcal_options(xla_cpu_use_onednn=True), True, "prepared"),
    # as jaxcal, every convolution through XLA's own (jaxcal.winograd off).
    "jaxcal-no-winograd": Variant("float32", compilation.compiler_options(), True, "off"),
    # as jaxcal, the kernels Winograd's algorithm evaluates transformed at every call, and in
    # its per-call range only (MIN_FEATURES-MAX_FEATURES, MIN_BLOCKS).
    "jaxcal-unprepared": Variant("float32", compilation.compiler_options(), True, "per-call"),
    # as jaxcal, the training step through XLA's convolution forward and backward (Winograd's
    # algorithm where a convolution is evaluated only, as before it took the training step).
    "jaxcal-xla-training": Variant(
        "float32", compilation.compiler_options(), True, "prepared", training_conv="xla"
    ),
}
# The figures above name jaxcal plus the concurrency scheduler so; it is in jaxcal's options now.
JAX_VARIANTS["jaxcal-concurrent"] = JAX_VARIANTS["jaxcal"]


def winograd_convolutions(enabled: bool):
    """While tracing: jaxcal's Winograd convolutions as they are, or XLA's for all of them."""
    if enabled:
        return contextlib.nullcontext()
    return unittest.mock.patch.object(winograd, "applies", lambda *args, **kwargs: False)


@jax.custom_vjp
def _winograd_when_evaluated_only(x, kernel):
    return winograd.winograd_conv3x3(x, kernel)


_winograd_when_evaluated_only.defvjp(
    lambda x, kernel: (winograd.xla_conv3x3(x, kernel), (x, kernel)),
    lambda residuals, cotangent: jax.vjp(winograd.xla_conv3x3, *residuals)[1](cotangent),
)


def training_convolutions(kind: str):
    """While tracing: jaxcal's differentiated convolutions as they are ("winograd"), or XLA's
    forward and backward wherever Winograd's algorithm applies ("xla")."""
    if kind == "winograd":
        return contextlib.nullcontext()
    return unittest.mock.patch.object(winograd, "conv3x3", _winograd_when_evaluated_only)


def fusion_barrier(enabled: bool):
    """While tracing: jaxcal's fusion barrier as it is, or replaced by the identity."""
    if enabled:
        return contextlib.nullcontext()
    return unittest.mock.patch.object(compilation, "weight_gradient_input", lambda x: x)


def jax_programs(hw, batch, variant: Variant):
    """``(train_step(state, images, labels) -> state, infer(state, images) -> outputs,
    initial state)`` of a :class:`Variant`. With prepared kernels, ``infer`` transforms them
    from the state it first sees, once, outside its compiled program."""
    compute_dtype, compiler_options, barrier, conv, training_conv = variant
    fast_conv = conv != "off"
    model = models.create_model("deepsup", compute_dtype=compute_dtype, rngs=nnx.Rngs(0))
    graphdef, model_state = checkpoints.split_model(model)
    tx = optax.adam(1e-3)
    widths = {k: hi - lo for k, (lo, hi) in models.PAPER_RANGES.items()}

    def train_step(state, images, labels):
        params, batch_stats, opt_state = state

        def loss_fn(params):
            net = nnx.merge(graphdef, params, batch_stats)
            with (
                fusion_barrier(barrier),
                winograd_convolutions(fast_conv),
                training_convolutions(training_conv),
            ):
                out = net(images, train=True)
            loss = sum(jnp.mean(jnp.abs(out[k] - labels[k])) / widths[k] for k in NAMES)
            return loss, nnx.to_pure_dict(nnx.state(net, nnx.BatchStat))

        grads, batch_stats = jax.grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), batch_stats, opt_state

    def infer(state, images):
        params, batch_stats, _ = state
        with winograd_convolutions(fast_conv):
            return nnx.merge(graphdef, params, batch_stats)(images, train=False)

    def prepare(state):
        params, batch_stats, _ = state
        net = models.prepare_for_inference(nnx.merge(graphdef, params, batch_stats))
        return nnx.split(net, nnx.Param, nnx.BatchStat, models.TransformedKernel)

    state = (model_state["params"], model_state["batch_stats"], tx.init(model_state["params"]))
    prepared = {}

    def infer_with_prepared_kernels(state, images):
        if not prepared:  # once, as a Predictor does at load
            prepared_graphdef, *prepared["arrays"] = prepare(state)

            def infer_prepared(params, batch_stats, transformed, images):
                net = nnx.merge(prepared_graphdef, params, batch_stats, transformed)
                return net(images, train=False)

            prepared["run"] = jax.jit(infer_prepared, compiler_options=compiler_options)
        return prepared["run"](*prepared["arrays"], images)

    return (
        jax.jit(train_step, donate_argnums=0, compiler_options=compiler_options),
        infer_with_prepared_kernels
        if conv == "prepared"
        else jax.jit(infer, compiler_options=compiler_options),
        state,
    )


def jax_synthesis_step(hw, batch):
    """jaxcal's whole training step (synthesis included) from uint8 KITTI-sized sources."""
    import dataclasses

    from jaxcal import train
    from jaxcal.configs import PRESETS
    from jaxcal.synth import kitti_intrinsics

    config = dataclasses.replace(PRESETS["paper"], image_hw=hw, batch_size=batch, max_steps=10)
    mesh = train.make_mesh()
    graphdef, _, state = train.create_train_state(config, key=jax.random.key(0), total_steps=10)
    step = train.jit_train_step(graphdef, config, 10, mesh)
    rng = np.random.default_rng(0)
    sources = {
        "image": rng.integers(0, 256, (batch, 375, 1242, 3), dtype=np.uint8),
        "K": np.broadcast_to(kitti_intrinsics(), (batch, 3, 3)).copy(),
    }
    holder = [jax.device_put(state, train.replicated(mesh)), train.global_batch(sources, mesh)]

    def run():
        holder[0], metrics = step(holder[0], holder[1])
        jax.block_until_ready(metrics)

    return run


# ---- PyTorch -----------------------------------------------------------------------------------


def torch_model(torch):
    """DeepSup in PyTorch: torchvision's ResNet-34 layout and the same position-keeping heads."""
    from torch import nn

    from jaxcal.torch_convert import torch_resnet34

    def coordinates(x):
        n, _, h, w = x.shape
        xs = (torch.arange(w, dtype=x.dtype) + 0.5) * (2.0 / w) - 1.0
        ys = (torch.arange(h, dtype=x.dtype) + 0.5) * (2.0 / h) - 1.0
        grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), 0)
        return torch.cat([x, grid.expand(n, 2, h, w).contiguous(memory_format=x_format(x))], 1)

    def x_format(x):
        channels_last = x.is_contiguous(memory_format=torch.channels_last)
        return torch.channels_last if channels_last else torch.contiguous_format

    class Head(nn.Module):
        def __init__(self, in_features, names, features, hidden):
            super().__init__()
            self.names = names
            self.convs = nn.ModuleList(
                [nn.Conv2d(c + 2, features, 3, 1, 1, bias=False) for c in (in_features, features)]
            )
            self.norms = nn.ModuleList([nn.BatchNorm2d(features) for _ in range(2)])
            self.hidden = nn.Conv2d(features + 2, hidden, 1, bias=False)
            self.out = nn.Conv2d(hidden + 2, 2 * len(names), 1, bias=False)
            ranges = [models.PAPER_RANGES[n] for n in names]
            self.register_buffer("centres", torch.tensor([(lo + hi) / 2 for lo, hi in ranges]))
            self.register_buffer("widths", torch.tensor([hi - lo for lo, hi in ranges]))

        def forward(self, x):
            for conv, norm in zip(self.convs, self.norms, strict=True):
                x = torch.relu(norm(conv(coordinates(x))))
            x = self.out(coordinates(torch.relu(self.hidden(coordinates(x)))))
            n = len(self.names)
            values, logits = x[:, :n].flatten(2), x[:, n:].flatten(2)
            offsets = (torch.softmax(logits, -1) * values).sum(-1)
            return self.centres + self.widths * offsets

    class DeepSup(nn.Module):
        def __init__(self):
            super().__init__()
            self.backbone = torch_resnet34(64)
            self.principal_point_head = Head(256, ("cx", "cy"), 256, 128)
            self.focal_distortion_head = Head(512, ("f", "lam"), 256, 128)

        def forward(self, x):
            b = self.backbone
            x = b.maxpool(b.relu(b.bn1(b.conv1(x))))
            layer3 = b.layer3(b.layer2(b.layer1(x)))
            layer4 = b.layer4(layer3)
            return torch.cat(
                [self.principal_point_head(layer3), self.focal_distortion_head(layer4)], 1
            )

    return DeepSup().to(memory_format=torch.channels_last)


def torch_programs(torch, hw, batch, *, bf16=False):
    model = torch_model(torch)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    widths = torch.tensor([0.1, 0.1, 1.2, 1.0])
    rng = np.random.default_rng(0)
    images = torch.from_numpy(rng.uniform(size=(batch, 3, *hw)).astype(np.float32))
    images = images.contiguous(memory_format=torch.channels_last)
    labels = torch.from_numpy(random_labels(rng, batch))

    def precision():
        return torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)

    def train_step():
        model.train()
        optimizer.zero_grad(set_to_none=True)
        with precision():
            loss = ((model(images).float() - labels).abs() / widths).mean(0).sum()
        loss.backward()
        optimizer.step()

    def infer():
        model.eval()
        with torch.inference_mode(), precision():
            model(images)

    return train_step, infer


def random_labels(rng, batch):
    """``(batch, 4)`` labels ``cx, cy, f, lam`` uniform in the paper's ranges."""
    columns = [rng.uniform(*models.PAPER_RANGES[n], batch) for n in NAMES]
    return np.stack(columns, 1).astype(np.float32)


# ---- timing ------------------------------------------------------------------------------------


def images_per_second(fn, batch, steps):
    """``(images per wall second, images per CPU second of this process)``: the second counts
    only the time this process ran (all its threads), so it moves less with other load — though
    threads that spin while waiting (OpenMP's) count against it."""
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        fn()
    return batch * steps / (time.perf_counter() - wall), batch * steps / (time.process_time() - cpu)


def round_orders(names: list, rounds: int) -> list[list]:
    """The contenders' order in each round, rotated one place per round: the one timed first
    after another framework's threads ran lost in every fixed order, so each takes that place
    equally often (with ``rounds`` a multiple of the contenders' count)."""
    return [names[r % len(names) :] + names[: r % len(names)] for r in range(rounds)]


def measure(contenders: dict, batch: int, rounds: int, steps: int) -> dict:
    """Warm every contender, then rounds in rotated orders, each timing preceded by one untimed
    call of the same contender (its thread pool and caches warm again after the other one's);
    per contender the median and range."""
    for fn in contenders.values():
        fn()
        fn()
    samples = {name: [] for name in contenders}
    for order in round_orders(list(contenders), rounds):
        for name in order:
            contenders[name]()
            samples[name].append(images_per_second(contenders[name], batch, steps))
    return {
        name: {
            "median": statistics.median(w for w, _ in v),
            "min": min(w for w, _ in v),
            "max": max(w for w, _ in v),
            "per_cpu_second": statistics.median(c for _, c in v),
        }
        for name, v in samples.items()
    }


def jax_contenders(name, hw, batch, images, labels):
    train_step, infer, state = jax_programs(hw, batch, JAX_VARIANTS[name])
    holder = [state]

    def train():
        holder[0] = train_step(holder[0], images, labels)
        jax.block_until_ready(holder[0][0])

    def inference():
        jax.block_until_ready(infer(holder[0], images))

    return train, inference


def bench_size(hw, batch, args, torch):
    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(size=(batch, *hw, 3)).astype(np.float32))
    label_array = random_labels(rng, batch)
    labels = {n: jnp.asarray(label_array[:, i]) for i, n in enumerate(NAMES)}
    train_contenders, infer_contenders = {}, {}
    for name in args.variants:
        train_contenders[name], infer_contenders[name] = jax_contenders(
            name, hw, batch, images, labels
        )
    if args.with_synthesis:
        train_contenders["jaxcal+synthesis"] = jax_synthesis_step(hw, batch)
    if torch is not None:
        for name, bf16 in (("pytorch", False), ("pytorch-bf16", True)):
            if bf16 and not args.torch_bf16:
                continue
            train_contenders[name], infer_contenders[name] = torch_programs(
                torch, hw, batch, bf16=bf16
            )
    result = {
        "batch": batch,
        "train": measure(train_contenders, batch, args.rounds, args.steps),
        "inference": measure(infer_contenders, batch, args.rounds, args.steps),
    }
    if torch is not None:
        for job in ("train", "inference"):
            reference = result[job]["pytorch"]["median"]
            result[job]["ratio_vs_pytorch"] = {
                name: figures["median"] / reference
                for name, figures in result[job].items()
                if name.startswith("jaxcal")
            }
    return result


def main():
    from jaxcal import allocator

    allocator.tune()  # the heap the measurements assume (jaxcal.allocator)
    args = ARGS or parse_args()
    torch = None
    if not args.skip_torch:
        import torch

        torch.set_num_threads(os.cpu_count() or 1)
    results = {}
    for label in args.sizes:
        hw, batch = SIZES[label]
        results[label] = bench_size(hw, args.batch or batch, args, torch)
    print(
        f"{'size':8} {'job':10} {'contender':18} {'img/s':>8} {'min-max':>13} {'vs torch':>8} "
        f"{'img/cpu-s':>9}"
    )
    for label, result in results.items():
        for job in ("train", "inference"):
            ratios = result[job].get("ratio_vs_pytorch", {})
            for name, figures in result[job].items():
                if name == "ratio_vs_pytorch":
                    continue
                spread = f"{figures['min']:.2f}-{figures['max']:.2f}"
                ratio = f"{ratios[name]:.2f}x" if name in ratios else ""
                print(
                    f"{label:8} {job:10} {name:18} {figures['median']:8.2f} {spread:>13} "
                    f"{ratio:>8} {figures['per_cpu_second']:9.2f}"
                )
    figures = {
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "jax": jax.__version__,
        "torch": None if torch is None else torch.__version__,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "variants": {name: JAX_VARIANTS[name] for name in args.variants},
        "results": results,
    }
    print(json.dumps(figures))


if __name__ == "__main__":
    sys.exit(main())
