"""Loader throughput: decoded 375x1242 PNG images per second with 0, 1 and 2 workers, beside the
rate at which the training step consumes source images.

The images are written by the benchmark (smooth structure plus sensor-like noise, so that PNG
sizes and decode costs are close to KITTI's ~0.8 MB frames) into a folder with a jaxcal JSON
calibration, and read through ``FolderSource`` -> ``Batch`` -> ``DataLoader`` exactly as training
reads a folder or KITTI: decode, crop/resize to the source size (here a no-op: the frames are
already 375x1242), stack, hand over from the workers.

The consumption rate is measured on this machine with a jitted ``jaxcal.training.train`` step of the
chosen preset (``--preset``, default ``cpu``, whose sources are 375x1242 too) on random uint8
sources, as source images per second (``sources_per_step / step time``). A preset with other
source sizes (``smoke``) also gets the loader timed at its size, so that the headroom compares
like with like. The paper preset on an accelerator cannot be measured here; its rate is stated
from an assumption, printed with the table.

    python benchmarks/bench_loader.py [--images 24] [--batch 8] [--seconds 8] [--preset cpu]

The last line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

KITTI_HW = (375, 1242)
# Assumed paper-preset consumption on one H100 (not measured here): ResNet-34 trains at roughly
# 1500 images/s at 224x224 in float32/TF32; 320x960 has 6.1x the pixels, so ~250 synthetic
# images/s, i.e. ~250 source images/s at variants = 1.
ASSUMED_ACCELERATOR_SOURCES_PER_S = 250.0


def write_frames(folder: Path, n: int, hw=KITTI_HW, seed: int = 0) -> float:
    """``n`` PNG frames of ``hw`` and a calibration.json; returns the mean file size in MB."""
    import cv2

    from jaxcal.data.images import write_png

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    sizes = []
    for i in range(n):
        coarse = rng.uniform(0, 255, (hw[0] // 8 + 1, hw[1] // 8 + 1, 3)).astype(np.float32)
        smooth = cv2.resize(coarse, (hw[1], hw[0]), interpolation=cv2.INTER_CUBIC)
        noise = rng.normal(0.0, 6.0, (*hw, 3))
        image = np.clip(smooth + noise, 0, 255).astype(np.uint8)
        path = folder / f"{i:010d}.png"
        write_png(path, image)
        sizes.append(path.stat().st_size)
    calibration = {
        "version": 1,
        "aggregate": {"K": [[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]]},
    }
    (folder / "calibration.json").write_text(json.dumps(calibration))
    return float(np.mean(sizes)) / 1e6


def loader_rate(folder: Path, hw, *, workers: int, batch: int, seconds: float) -> dict:
    """Images/s through the loader after its workers have started (first batch excluded)."""
    from jaxcal.data.folder import FolderSource
    from jaxcal.data.loader import Batch, DataLoader, IndexSampler

    source = FolderSource(folder, size=hw)
    loader = DataLoader(
        data_source=source,
        sampler=IndexSampler(len(source), shuffle=True, num_epochs=None, seed=0),
        operations=[Batch(batch, drop_remainder=True)],
        worker_count=workers,
        worker_buffer_size=2,
    )
    started = time.perf_counter()
    iterator = iter(loader)
    first = next(iterator)
    assert first["image"].shape == (batch, *hw, 3)
    startup_s = time.perf_counter() - started
    images, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        images += len(next(iterator)["image"])
    elapsed = time.perf_counter() - t0
    iterator.close()
    return {"images_per_s": images / elapsed, "startup_s": startup_s, "images": images}


def time_loader(folder: Path, hw, worker_counts, args) -> dict:
    rates = {}
    for workers in worker_counts:
        rates[workers] = loader_rate(
            folder, hw, workers=workers, batch=args.batch, seconds=args.seconds
        )
        print(
            f"{hw[1]}x{hw[0]}, workers={workers}: {rates[workers]['images_per_s']:7.1f} images/s",
            file=sys.stderr,
        )
    return rates


def step_rate(preset_name: str, steps: int) -> dict:
    """Source images/s consumed by a jitted training step of ``preset_name`` on this machine."""
    import jax

    from jaxcal.training import train
    from jaxcal.training.configs import preset

    config = preset(preset_name)
    total_steps = steps + 2
    graphdef, _, state = train.create_train_state(
        config, key=jax.random.key(0), total_steps=total_steps
    )
    mesh = train.make_mesh()
    step_fn = train.jit_train_step(graphdef, config, total_steps, mesh)
    state = jax.device_put(state, train.replicated(mesh))
    n = config.sources_per_step
    rng = np.random.default_rng(0)
    height, width = config.source_hw
    batch = {
        "image": rng.integers(0, 256, (n, height, width, 3), dtype=np.uint8),
        "K": np.tile(
            np.array([[0.58 * width, 0, 0.5 * width], [0, 0.58 * width, 0.5 * height], [0, 0, 1]],
                     np.float32),
            (n, 1, 1),
        ),
    }  # fmt: skip
    t0 = time.perf_counter()
    state, metrics = step_fn(state, train.global_batch(batch, mesh))
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(steps):
        state, metrics = step_fn(state, train.global_batch(batch, mesh))
    jax.block_until_ready(metrics)
    step_s = (time.perf_counter() - t0) / steps
    return {
        "preset": preset_name,
        "source_hw": list(config.source_hw),
        "image_hw": list(config.image_hw),
        "sources_per_step": n,
        "step_s": step_s,
        "compile_s": compile_s,
        "sources_per_s": n / step_s,
        "device": str(jax.devices()[0].platform),
    }


def main(argv=None) -> int:
    from jaxcal import allocator

    allocator.tune()  # the heap the measurements assume (jaxcal.allocator)
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=24, help="distinct PNG frames to read")
    parser.add_argument("--batch", type=int, default=8, help="images per batch")
    parser.add_argument("--seconds", type=float, default=8.0, help="timed seconds per setting")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--preset", default="cpu", help="training preset to time (cpu|smoke)")
    parser.add_argument("--steps", type=int, default=5, help="timed training steps")
    args = parser.parse_args(argv)

    results: dict = {"hw": list(KITTI_HW), "batch": args.batch, "cpu_count": os.cpu_count()}
    try:
        results["step"] = step_rate(args.preset, args.steps)
    except Exception as error:  # the trainer is optional for this benchmark
        results["step"] = {"error": f"{type(error).__name__}: {error}"}
    step = results["step"]
    step_hw = tuple(step.get("source_hw", KITTI_HW))
    with tempfile.TemporaryDirectory() as tmp:
        results["png_mb"] = write_frames(Path(tmp) / "kitti", args.images)
        rates = time_loader(Path(tmp) / "kitti", KITTI_HW, args.workers, args)
        results["loader"] = {str(k): v for k, v in rates.items()}
        if step_hw != KITTI_HW:
            write_frames(Path(tmp) / "step", args.images, hw=step_hw)
            step_rates = time_loader(Path(tmp) / "step", step_hw, [0, max(args.workers)], args)
            results["loader_at_step_size"] = {str(k): v for k, v in step_rates.items()}
        else:
            step_rates = rates
    results["assumed_accelerator_sources_per_s"] = ASSUMED_ACCELERATOR_SOURCES_PER_S

    print(
        f"\nDecoded {KITTI_HW[1]}x{KITTI_HW[0]} PNG ({results['png_mb']:.2f} MB each) through "
        f"FolderSource -> Batch({args.batch}) -> DataLoader, {os.cpu_count()} CPU cores"
    )
    print(f"{'workers':>8} {'images/s':>10} {'startup s':>10}")
    for workers, rate in rates.items():
        print(f"{workers:>8} {rate['images_per_s']:>10.1f} {rate['startup_s']:>10.1f}")
    best = max(rate["images_per_s"] for rate in rates.values())
    if "error" in step:
        print(f"training step: not measured ({step['error']})")
    else:
        best_at_step = max(rate["images_per_s"] for rate in step_rates.values())
        results["headroom"] = best_at_step / step["sources_per_s"]
        print(
            f"training step ({step['preset']} preset, {step['device']}): {step['step_s']:.3f} s "
            f"per step of {step['sources_per_step']} sources of {step_hw[1]}x{step_hw[0]} -> "
            f"{step['sources_per_s']:.1f} source images/s consumed; the loader delivers "
            f"{best_at_step:.1f}/s at that size (headroom x{results['headroom']:.1f})"
        )
    results["assumed_accelerator_coverage"] = best / ASSUMED_ACCELERATOR_SOURCES_PER_S
    # Decode is per process: one in-process reader is the per-core rate to scale from.
    per_core = rates[0]["images_per_s"] if 0 in rates else best
    results["cores_for_assumed_accelerator"] = int(
        np.ceil(ASSUMED_ACCELERATOR_SOURCES_PER_S / per_core)
    )
    print(
        f"paper preset on one accelerator (assumed, not measured): ~"
        f"{ASSUMED_ACCELERATOR_SOURCES_PER_S:.0f} source images/s; the loader here gives "
        f"{best:.0f}/s (x{results['assumed_accelerator_coverage']:.2f}); at {per_core:.0f} "
        f"images/s per core that needs ~{results['cores_for_assumed_accelerator']} worker cores"
    )
    print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
