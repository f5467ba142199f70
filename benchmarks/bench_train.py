"""Training-step and inference throughput of jaxcal's DeepSup against the same network in PyTorch.

The job, per size (128x384 and 320x960) in one run:
- **train step**: forward in training mode (batch statistics), the four L1 losses, backward and
  one Adam update, on a batch of ready images (the on-device synthesis is excluded from both, so
  that the networks are compared alone; ``--with-synthesis`` times jaxcal's whole step as well);
- **inference**: forward in eval mode (running statistics), no gradients.

jaxcal: :class:`jaxcal.nn.models.DeepSup` through the functional jit boundary of
:mod:`jaxcal.training.train` (state donated). PyTorch: torch's eager CPU kernels (oneDNN),
``channels_last`` tensors and model, the same layers —
:func:`jaxcal.nn.torch_convert.torch_resnet34` plus the
position-keeping heads written out below — ``torch.optim.Adam``. Both get every CPU thread.

Variants (``--variants``): ``jaxcal`` (float32 as jaxcal trains: its compiler options,
:mod:`jaxcal.nn.compilation` -- YNNPACK keeps the reductions, the convolutions run on Eigen -- and
the convolutions' fusion barrier), ``jaxcal-no-barrier``, ``jaxcal-xla-default`` (XLA's
defaults: YNNPACK takes the convolutions too), ``jaxcal-ynn-off``, ``jaxcal-onednn``,
``jaxcal-bf16`` (bf16 compute, float32 parameters); ``--torch-bf16`` adds PyTorch under bf16
autocast. ``--xla-flags`` sets ``XLA_FLAGS`` before jax loads, for other levers. The last
output line is one JSON object with every figure.

Rounds are timed by :func:`measure.measure` (balanced orders, paired ratios with 90 %
intervals, inconclusive beyond +-10 %); the ratio of each variant is against ``pytorch``. This
script compares jaxcal's levers; the claim against PyTorch at its best over the shapes users run
is :mod:`bench_sweep`'s. The levers' history: docs/performance.md.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import typing
import unittest.mock

SIZES = {"128x384": ((128, 384), 16), "320x960": ((320, 960), 4)}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--batch", type=int, help="override the per-size batch (16 and 4)")
    parser.add_argument("--rounds", type=int, default=6, help="at least this many rounds")
    parser.add_argument("--max-rounds", type=int, default=24)
    parser.add_argument("--timing-seconds", type=float, default=1.5, help="per timing")
    parser.add_argument("--label", help="write the raw record to benchmarks/results/train/")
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

from jaxcal.nn import checkpoints, compilation, models, winograd  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import measure  # noqa: E402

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
    # (jaxcal.nn.winograd, jaxcal.nn.models.prepare_for_inference), "per-call" transformed in the
    # program, "off" XLA's (in the training step too)
    conv: str
    # the training step's: "winograd" where it applies (jaxcal.nn.winograd.conv3x3), "xla" XLA's
    # forward and backward
    training_conv: str = "winograd"


JAX_VARIANTS = {
    # jaxcal as it trains: YNNPACK keeps the reductions, the convolutions go to Eigen, the
    # concurrency scheduler (jaxcal.nn.compilation), the fusion barrier on.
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
    # as jaxcal, every convolution through XLA's own (jaxcal.nn.winograd off).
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


def jax_programs(hw, batch, variant: Variant, width: int = 64):
    """``(train_step(state, images, labels) -> state, infer(state, images) -> outputs,
    initial state)`` of a :class:`Variant`. With prepared kernels, ``infer`` transforms them
    from the state it first sees, once, outside its compiled program."""
    compute_dtype, compiler_options, barrier, conv, training_conv = variant
    fast_conv = conv != "off"
    model = models.create_model(
        "deepsup", width=width, compute_dtype=compute_dtype, rngs=nnx.Rngs(0)
    )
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

    from jaxcal.synthesis.synth import kitti_intrinsics
    from jaxcal.training import train
    from jaxcal.training.configs import PRESETS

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


def torch_model(torch, width: int = 64):
    """DeepSup in PyTorch: torchvision's ResNet-34 layout and the same position-keeping heads."""
    from torch import nn

    from jaxcal.nn.torch_convert import torch_resnet34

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
            self.backbone = torch_resnet34(width)
            features, hidden = 4 * width, max(2 * width, 8)  # as jaxcal.nn.models.DeepSup's
            self.principal_point_head = Head(4 * width, ("cx", "cy"), features, hidden)
            self.focal_distortion_head = Head(8 * width, ("f", "lam"), features, hidden)

        def forward(self, x):
            b = self.backbone
            x = b.maxpool(b.relu(b.bn1(b.conv1(x))))
            layer3 = b.layer3(b.layer2(b.layer1(x)))
            layer4 = b.layer4(layer3)
            return torch.cat(
                [self.principal_point_head(layer3), self.focal_distortion_head(layer4)], 1
            )

    return DeepSup().to(memory_format=torch.channels_last)


def torch_programs(torch, hw, batch, *, bf16=False, width: int = 64):
    model = torch_model(torch, width)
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


def measure_contenders(contenders: dict, batch: int, args) -> dict:
    """:func:`measure.measure` of ``contenders``, each jaxcal variant's ratio against
    ``pytorch`` (where PyTorch runs)."""

    def ratios(samples):
        if "pytorch" not in samples:
            return []
        return [(name, "pytorch") for name in samples if name.startswith("jaxcal")]

    return measure.measure(
        contenders, batch, ratios=ratios, min_rounds=args.rounds, max_rounds=args.max_rounds,
        timing_seconds=args.timing_seconds,
    )  # fmt: skip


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
        "train": measure_contenders(train_contenders, batch, args),
        "inference": measure_contenders(infer_contenders, batch, args),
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
    print(f"{'size':8} {'job':10} {'contender':18} {'img/s':>8}  vs pytorch (90 %)")
    for label, result in results.items():
        for job in ("train", "inference"):
            ratios = {r["numerator"]: r for r in result[job]["ratios"]}
            for name, median in result[job]["median_images_per_second"].items():
                ratio = ratios.get(name)
                text = measure.Ratio.from_record(ratio).text() if ratio else ""
                print(f"{label:8} {job:10} {name:18} {median:8.2f}  {text}")
    figures = {
        "environment": measure.environment(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "variants": {name: JAX_VARIANTS[name] for name in args.variants},
        "results": results,
    }
    if args.label:
        print(measure.write_record("train", args.label, figures))
    print(json.dumps(figures, default=str))


if __name__ == "__main__":
    sys.exit(main())
