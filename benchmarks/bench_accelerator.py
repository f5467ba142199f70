"""Images/s and model FLOP utilization of the ``paper`` preset's training step, per compute dtype.

``python benchmarks/bench_accelerator.py`` on a machine with a GPU (jax with its CUDA plugin):
the whole jitted training step of ``python -m jaxcal.train --preset paper`` (320x960, batch 40:
the synthesis from uint8 KITTI-sized sources on the device, DeepSup forward and backward, Adam)
in float32 and in bfloat16 compute (parameters float32, ``--compute-dtype``), and the eval-mode
forward alone. Every figure is the median over ``--rounds`` of ``--steps`` steps each, after
one untimed call.

**Model FLOP utilization** = model FLOPs per second / the device's peak. Model FLOPs are what
XLA counts for the network alone (the cost analysis of the lowered eval-mode forward): ``3 x``
that for a training step (the forward, the input's gradient, the kernel's gradient), so the
synthesis and the optimizer are work the step does but not model FLOPs. The peak is the dense
tensor-core figure of the compute dtype from :data:`PEAK_TFLOPS` (float32 convolutions on these
GPUs run as TF32 under XLA's default precision, so float32 is held against TF32's peak);
``--peak-tflops`` gives it for any other device (the CPU has none: its utilization is left out).

On the CPU (``--hw 64 192 --batch 4 --rounds 1 --steps 1``, about three minutes on two cores) it
runs the same code, which is how it is checked without a GPU; there the count is of the program
as the CPU runs it, whose Winograd convolutions (:mod:`jaxcal.nn.winograd`, CPU only) do fewer
multiplications than the network's definition. The last output line is one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time

import jax
import numpy as np
from flax import nnx

from jaxcal.training import train
from jaxcal.training.configs import KITTI_HW, PRESETS

# Dense tensor-core TFLOP/s by device kind (jax's ``device_kind``) and compute dtype; float32 is
# TF32 (NVIDIA's H100 and H200 data sheets; SXM parts, the PCIe H100 lower).
PEAK_TFLOPS = {
    "NVIDIA H100 80GB HBM3": {"bfloat16": 989.0, "float32": 494.0},
    "NVIDIA H100 PCIe": {"bfloat16": 756.0, "float32": 378.0},
    "NVIDIA H200": {"bfloat16": 989.0, "float32": 494.0},
}


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"],
                        choices=["float32", "bfloat16"])  # fmt: skip
    parser.add_argument("--hw", nargs=2, type=int, default=list(PRESETS["paper"].image_hw))
    parser.add_argument("--batch", type=int, default=PRESETS["paper"].batch_size)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=10, help="timed steps per round")
    parser.add_argument("--peak-tflops", type=float, help="the device's peak (default: the table)")
    return parser.parse_args(argv)


def peak_tflops(device_kind: str, compute_dtype: str, override: float | None) -> float | None:
    """The peak to hold model FLOPs against: ``override``, else :data:`PEAK_TFLOPS`'s entry,
    else ``None`` (unknown device: no utilization)."""
    if override is not None:
        return override
    return PEAK_TFLOPS.get(device_kind, {}).get(compute_dtype)


def counted_flops(staged) -> float | None:
    """XLA's FLOP count of a lowered or compiled program (``cost_analysis`` is a dict, or a list
    of one per program on some jax versions); ``None`` where XLA gives none."""
    analysis = staged.cost_analysis()
    if isinstance(analysis, list | tuple):
        analysis = analysis[0] if analysis else {}
    flops = float((analysis or {}).get("flops", 0.0))
    return flops if flops > 0 else None


def timed_median(run, *, rounds: int, steps: int) -> tuple[float, list[float]]:
    """Median seconds per call of ``run`` (which blocks until its results are ready) over
    ``rounds`` rounds of ``steps`` calls, after one untimed call; and the per-round figures."""
    run()
    per_round = []
    for _ in range(rounds):
        start = time.perf_counter()
        for _ in range(steps):
            run()
        per_round.append((time.perf_counter() - start) / steps)
    return statistics.median(per_round), per_round


def paper_config(compute_dtype: str, hw, batch: int):
    return dataclasses.replace(
        PRESETS["paper"], compute_dtype=compute_dtype, image_hw=tuple(hw), batch_size=batch
    ).validate()


def source_batch(config, rng: np.random.Generator) -> dict:
    """uint8 KITTI-sized sources with KITTI's intrinsics, one per ``variants`` images."""
    from jaxcal.synthesis.synth import kitti_intrinsics

    count = config.batch_size // config.variants
    return {
        "image": rng.integers(0, 256, (count, *KITTI_HW, 3), dtype=np.uint8),
        "K": np.broadcast_to(kitti_intrinsics(), (count, 3, 3)).copy(),
    }


def measure(compute_dtype: str, hw, batch: int, *, rounds: int, steps: int) -> dict:
    """Training-step and forward timings and FLOP counts of one compute dtype."""
    config = paper_config(compute_dtype, hw, batch)
    mesh = train.make_mesh()
    graphdef, _, state = train.create_train_state(config, key=jax.random.key(0), total_steps=100)
    state = jax.device_put(state, train.replicated(mesh))
    sources = train.global_batch(source_batch(config, np.random.default_rng(0)), mesh)
    step = train.jit_train_step(graphdef, config, 100, mesh)
    step_flops = counted_flops(step.lower(state, sources).compile())
    holder = [state]

    def run_step():
        holder[0], metrics = step(holder[0], sources)
        jax.block_until_ready(metrics)

    step_seconds, step_rounds = timed_median(run_step, rounds=rounds, steps=steps)

    images = jax.device_put(
        np.random.default_rng(1).random((batch, *config.image_hw, 3), np.float32),
        train.batch_sharded(mesh),
    )

    def forward(model_state, images):
        model = nnx.merge(graphdef, model_state["params"], model_state["batch_stats"])
        return model(images, train=False)

    forward_jit = jax.jit(forward)
    # Counted on the lowered program, before the backend turns convolutions into library calls
    # whose FLOPs its cost analysis may not know.
    forward_flops = counted_flops(forward_jit.lower(holder[0].model, images))
    if forward_flops is None:
        raise RuntimeError("XLA gave no FLOP count for the forward pass")

    def run_forward():
        jax.block_until_ready(forward_jit(holder[0].model, images))

    forward_seconds, forward_rounds = timed_median(run_forward, rounds=rounds, steps=steps)
    return {
        "compute_dtype": compute_dtype,
        "train_images_per_s": batch / step_seconds,
        "train_round_images_per_s": [batch / s for s in step_rounds],
        "inference_images_per_s": batch / forward_seconds,
        "inference_round_images_per_s": [batch / s for s in forward_rounds],
        "step_flops": step_flops,
        "forward_flops": forward_flops,
        # the forward, the input's gradient and the kernel's gradient
        "train_model_flops": 3.0 * forward_flops,
        "train_model_tflops_per_s": 3.0 * forward_flops / step_seconds / 1e12,
        "inference_model_tflops_per_s": forward_flops / forward_seconds / 1e12,
    }


def with_utilization(result: dict, peak: float | None) -> dict:
    """``result`` with the model FLOP utilization of training and inference (``None`` without
    a peak)."""
    utilization = {
        "peak_tflops": peak,
        "train_mfu": None if peak is None else result["train_model_tflops_per_s"] / peak,
        "inference_mfu": None if peak is None else result["inference_model_tflops_per_s"] / peak,
    }
    return {**result, **utilization}


def main(argv=None) -> int:
    from jaxcal import allocator

    allocator.tune()  # the heap the measurements assume (jaxcal.allocator)
    args = parse_args(argv)
    device = jax.devices()[0]
    print(f"device: {device.platform} {device.device_kind} x{jax.device_count()}; "
          f"{args.hw[0]}x{args.hw[1]}, batch {args.batch}")  # fmt: skip
    results = []
    for compute_dtype in args.dtypes:
        result = measure(compute_dtype, args.hw, args.batch, rounds=args.rounds, steps=args.steps)
        peak = peak_tflops(device.device_kind, compute_dtype, args.peak_tflops)
        result = with_utilization(result, peak)
        results.append(result)
        mfu = "" if peak is None else f", MFU {result['train_mfu']:.1%} of {peak:.0f} TFLOP/s"
        print(f"{compute_dtype}: train {result['train_images_per_s']:.1f} img/s "
              f"({result['train_model_tflops_per_s']:.2f} model TFLOP/s{mfu}); "
              f"inference {result['inference_images_per_s']:.1f} img/s")  # fmt: skip
    summary = {
        "command": "python benchmarks/bench_accelerator.py",
        "device": f"{device.platform} {device.device_kind}",
        "devices": jax.device_count(),
        "jax": jax.__version__,
        "hw": list(args.hw),
        "batch": args.batch,
        "results": results,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
