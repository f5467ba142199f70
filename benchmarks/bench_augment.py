"""Cost of the photometric augmentation (:func:`jaxcal.synthesis.augment`) per batch, against the
synthesis it follows and, with ``--train-step``, the whole training step of the ``cpu`` preset.

Each transform is timed alone at probability 1 (the work a batch does when every image draws
it; under ``vmap`` a drawn-out transform is still computed and then not selected, so the
default config costs about the sum of its enabled transforms), then the default config and
:meth:`AugmentConfig.none`. Figures per call: the minimum and median wall time over rounds, and
the process CPU time (all threads), which other processes' load on a shared machine inflates
less than the wall time. The last line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import time

os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxcal.synthesis.augment import AugmentConfig, augment  # noqa: E402

TRANSFORMS = (
    "blur",
    "motion_blur",
    "vignette",
    "white_balance",
    "saturation",
    "hue",
    "brightness",
    "contrast",
    "gamma",
    "colour_cast",
    "noise",
    "chroma_noise",
    "quantize",
    "jpeg",
)


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hw", type=int, nargs=2, default=(128, 384), metavar=("H", "W"))
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--train-step", action="store_true", help="also time the cpu train step")
    return parser.parse_args(argv)


def measure(fn, *args, rounds: int) -> dict:
    """Compile, then ``rounds`` timed calls with fresh keys: wall min / median and CPU median."""
    jax.block_until_ready(fn(jax.random.key(0), *args))
    wall, cpu = [], []
    for i in range(rounds):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(jax.random.key(i + 1), *args))
        wall.append(time.perf_counter() - start_wall)
        cpu.append(time.process_time() - start_cpu)
    return {
        "wall_min_ms": 1000 * min(wall),
        "wall_median_ms": 1000 * statistics.median(wall),
        "cpu_median_ms": 1000 * statistics.median(cpu),
    }


def time_augment(config: AugmentConfig, images, rounds: int) -> dict:
    fn = jax.jit(lambda key, x: augment(key, x, config=config))
    return measure(fn, images, rounds=rounds)


def time_synthesis(batch: int, out_hw, rounds: int) -> dict:
    from jaxcal.synthesis.synth import KITTI_HW, kitti_intrinsics, synthesize

    sources = jnp.asarray(
        np.random.default_rng(0).integers(0, 256, (batch, *KITTI_HW, 3), dtype=np.uint8)
    )
    fn = jax.jit(lambda key, x: synthesize(key, x, kitti_intrinsics(), out_hw)[0])
    return measure(fn, sources, rounds=rounds)


def time_train_step(rounds: int) -> dict:
    """The cpu preset's jitted step (synthesis, forward, backward, Adam) on random sources."""
    from jaxcal.synthesis.synth import kitti_intrinsics
    from jaxcal.training import train
    from jaxcal.training.configs import preset

    config = preset("cpu")
    graphdef, _, state = train.create_train_state(config, key=jax.random.key(0), total_steps=100)
    step = train.jit_train_step(graphdef, config, 100, train.make_mesh())
    n = config.sources_per_step
    rng = np.random.default_rng(0)
    batch = {
        "image": jnp.asarray(rng.integers(0, 256, (n, *config.source_hw, 3), dtype=np.uint8)),
        "K": jnp.asarray(np.tile(kitti_intrinsics(), (n, 1, 1))),
    }
    state, metrics = step(state, batch)
    jax.block_until_ready(metrics)
    wall, cpu = [], []
    for _ in range(rounds):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        state, metrics = step(state, batch)
        jax.block_until_ready(metrics)
        wall.append(time.perf_counter() - start_wall)
        cpu.append(time.process_time() - start_cpu)
    return {
        "batch": config.batch_size,
        "image_hw": list(config.image_hw),
        "wall_min_ms": 1000 * min(wall),
        "wall_median_ms": 1000 * statistics.median(wall),
        "cpu_median_ms": 1000 * statistics.median(cpu),
    }


def main(argv=None) -> dict:
    from jaxcal import allocator

    allocator.tune()  # the heap the measurements assume (jaxcal.allocator)
    args = parse_args(argv)
    hw = tuple(args.hw)
    images = jax.random.uniform(jax.random.key(0), (args.batch, *hw, 3), jnp.float32)
    none = AugmentConfig.none()
    default = AugmentConfig()
    rows = {}
    for name in TRANSFORMS:
        alone = dataclasses.replace(none, **{f"p_{name}": 1.0})
        rows[name] = time_augment(alone, images, args.rounds)
    rows["default config"] = time_augment(default, images, args.rounds)
    rows["none (identity)"] = time_augment(none, images, args.rounds)
    rows["synthesize (reference)"] = time_synthesis(args.batch, hw, args.rounds)
    if args.train_step:
        rows["cpu train step (reference)"] = time_train_step(max(3, args.rounds // 3))
    print(f"augment, batch {args.batch} at {hw[0]}x{hw[1]}, {platform.processor() or 'cpu'}, ")
    print(f"{jax.device_count()} {jax.default_backend()} device(s), {os.cpu_count()} cpus")
    print(f"{'transform (p = 1)':28s} {'wall min':>9s} {'wall med':>9s} {'cpu med':>9s}  ms")
    for name, row in rows.items():
        print(
            f"{name:28s} {row['wall_min_ms']:9.1f} {row['wall_median_ms']:9.1f} "
            f"{row['cpu_median_ms']:9.1f}"
        )
    result = {
        "benchmark": "augment",
        "batch": args.batch,
        "hw": list(hw),
        "backend": jax.default_backend(),
        "cpus": os.cpu_count(),
        "load_average": list(os.getloadavg()),
        "rows": rows,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
