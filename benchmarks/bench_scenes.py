"""Street-scene renderer speed: frames/s at 1242x375 with antialiasing.

    python benchmarks/bench_scenes.py [--frames 12] [--size 375 1242] [--antialias quincunx none]

Measures, after one warm-up call (the compile), the renderer alone (prebuilt scene and poses,
``sequences.render_cameras``) and end to end (``render_views``: scene generation, random
poses and looks, rendering, uint8 conversion) and a 10 Hz drive (``render_sequence``). Wall
time is what a user waits; CPU time (all threads) shows the work when the machine is shared,
and the load average at the start says how shared it was. Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import numpy as np

from jaxcal.scenes import appearance, layout, rigs, sequences


def _timed(fn, repeats: int):
    """Best-of-``repeats`` wall and CPU seconds of ``fn()`` (after one warm-up call)."""
    start = time.perf_counter()
    fn()
    compile_s = time.perf_counter() - start
    walls, cpus = [], []
    for _ in range(repeats):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    return compile_s, min(walls), float(np.median(walls)), float(np.median(cpus))


def bench(hw, antialias: str, frames: int, repeats: int, batch: int) -> dict:
    options = sequences.RenderOptions(antialias=antialias, batch=batch)
    cfg = options.trace_config()
    scene = layout.make_scene(7)
    rng = np.random.default_rng(0)
    poses = sequences.random_view_poses(scene, frames, rng, options)
    looks = appearance.stack_pytrees([appearance.sample_look(rng) for _ in range(frames)])
    sensors = appearance.stack_pytrees([appearance.sample_sensor(rng) for _ in range(frames)])
    keys = jax.random.split(jax.random.key(0), frames)
    K = rigs.kitti_K(hw)

    def renderer():
        sequences.render_cameras(
            scene, K, poses, looks, sensors, np.zeros(frames), keys, hw=hw, cfg=cfg, batch=batch
        )

    def views():
        sequences.render_views(7, frames, size=hw, antialias=antialias, batch=batch)

    def drive():
        sequences.render_sequence(
            7, frames, motion="drive", size=hw, antialias=antialias, batch=batch
        )

    compile_s, best, median, cpu = _timed(renderer, repeats)
    _, views_best, _, _ = _timed(views, 1)
    _, drive_best, _, _ = _timed(drive, 1)
    return {
        "antialias": antialias,
        "rays_per_pixel": {"none": 1, "quincunx": 2, "rgss": 5}[antialias],
        "compile_s": round(compile_s, 2),
        "render_fps": round(frames / best, 2),
        "render_fps_median": round(frames / median, 2),
        "render_cpu_s_per_frame": round(cpu / frames, 4),
        "views_fps": round(frames / views_best, 2),
        "drive_fps": round(frames / drive_best, 2),
    }


def main() -> None:
    from jaxcal import allocator

    allocator.tune()  # the heap the measurements assume (jaxcal.allocator)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--size", type=int, nargs=2, default=list(rigs.KITTI_HW), metavar=("H", "W")
    )
    parser.add_argument("--frames", type=int, default=12)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument(
        "--antialias", nargs="+", default=["quincunx"], choices=["quincunx", "none", "rgss"]
    )
    args = parser.parse_args()
    hw = tuple(args.size)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    layout.make_scene(123)
    scene_ms = (time.perf_counter() - t0) * 1000
    rows = [bench(hw, aa, args.frames, args.repeats, args.batch) for aa in args.antialias]
    device = jax.devices()[0]
    cpu = platform.processor() or platform.machine()
    print(
        f"street scenes at {hw[1]}x{hw[0]} on {device.platform} ({cpu}, {os.cpu_count()} cpus, "
        f"load average {load:.1f} at start); scene generation {scene_ms:.0f} ms"
    )
    columns = ("antialias", "rays_per_pixel", "compile_s", "render_fps", "render_fps_median")
    columns += ("render_cpu_s_per_frame", "views_fps", "drive_fps")
    titles = ("antialias", "rays/px", "compile s", "render fps", "median", "cpu s/frame")
    titles += ("views fps", "drive fps")
    print(" ".join(f"{t:>11}" for t in titles))
    for r in rows:
        print(" ".join(f"{r[c]!s:>11}" for c in columns))
    summary = {
        "benchmark": "scenes",
        "size": list(hw),
        "device": device.platform,
        "cpus": os.cpu_count(),
        "load_average_at_start": round(load, 2),
        "scene_generation_ms": round(scene_ms, 1),
        "target_fps": 5.0,
        "results": rows,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
