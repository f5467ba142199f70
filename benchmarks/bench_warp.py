"""Synthetic-warp throughput: ``jaxcal.synthesize`` against OpenCV doing the same warp.

The job: a batch of 40 calibrated 375x1242 ``uint8`` sources, one random feasible camera each,
warped (distortion + crop + resize in one pull warp, bilinear) to 320x960 ``float32`` in [0, 1].

Contenders, measured in one run on the same machine:
- ``jaxcal.synthesize``: jitted and warm; camera sampling, sampling maps and the gather in one
  compiled program (all of XLA's CPU threads).
- ``naive JAX``: float32 image, the map as a stacked array, four advanced-indexing gathers of
  the float image, ``jnp.where`` outside the source, vmapped: the straightforward port.
- ``OpenCV remap``: ``cv2.remap`` (``INTER_LINEAR``, 2 threads) with the maps precomputed
  outside the timer, ``uint8`` out: OpenCV's floor for the warp alone.
- ``OpenCV full``: the same job as synthesize: per image a numpy float32 map from the camera,
  ``cv2.remap`` and the ``float32 / 255`` output, over a pool of 2 threads.

Memory bandwidth is measured with a large numpy copy (1 and 2 threads); each contender's
"fraction" is the minimum traffic its job needs (source read once, maps read if it reads maps,
output written once) over its time, divided by the larger copy bandwidth. Besides wall time the
process CPU time per image is reported, and ratios by both (``images/s`` ratio: higher is
better for synthesize). The last line of output is one JSON object with every figure.

Levers tried for ``jaxcal.warp.sample_image_stack`` (measured with this script's job on the
shared 2-core CPU; kept where it helped):
- vmap of the one-image warp: XLA concatenates a batch index into the gather indices and
  materializes them (147 MB of int32 per batch); ``synthesize`` instead folds the batch into one
  flat index per pixel, computed inside the gather's fusion: no index array. Kept.
- the ``(..., 2)`` point functions (stack and ``|s|^2`` reduction) were materialized as full-size
  arrays (the reduction even as a separate library call); the map is written per component on a
  separable grid, leaving only ``1 / (1 + lam r^2)`` (49 MB) materialized. Kept.
- masking with a select put a branch per pixel in XLA's loop; a product mask is about 1.5x
  faster. Kept.
- uint8 read directly by the gather (no float copy of the sources). Kept.
- one ``(2, 2, C)`` slice gather with a two-component index: slower than four flat gathers.
- RGB packed into uint32 words (one word per neighbour, packing alone 1.3 ms/image): 4 to 5x
  slower. 32-bit gathers become hardware vector gathers, which are very slow on this CPU (an
  Intel Xeon under KVM; consistent with the Gather Data Sampling mitigation), while byte gathers
  are emitted as inserts. A float32 copy of the sources gathers 32-bit words too: no gain.
- materializing the source coordinates to take the map arithmetic out of the gather loop: no
  measurable change. Sanitizing non-finite coordinates costs about 8 %; kept for safety.
XLA:CPU vectorizes the fused loop but emulates each byte gather with one insert per byte (12 per
pixel); OpenCV's remap gathers in fixed-point SIMD, hence the remaining gap to it.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from jaxcal.synth import SynthesisRanges, kitti_intrinsics, sample_cameras, synthesize
from jaxcal.warp import distortion_map

SRC_HW, OUT_HW, BATCH = (375, 1242), (320, 960), 40


def timed(fn, repeats):
    """Median and best wall time of ``fn()`` over ``repeats`` calls after one warm-up, and the
    median CPU time of the process (all threads) per call: on a shared machine the CPU time
    is the steadier measure of the work done."""
    fn()
    times, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return float(np.median(times)), float(np.min(times)), float(np.median(cpu))


def copy_bandwidth(threads: int, megabytes: int = 256) -> float:
    """Bytes per second read + written by ``np.copyto`` of a large array split over threads."""
    source = np.ones(megabytes * 2**20 // 4, np.float32)
    target = np.empty_like(source)
    np.copyto(target, source)  # touch every page first
    chunks = np.array_split(np.arange(source.size), threads)
    bounds = [(c[0], c[-1] + 1) for c in chunks]

    def copy_part(bound):
        np.copyto(target[bound[0] : bound[1]], source[bound[0] : bound[1]])

    def run():
        if threads == 1:
            np.copyto(target, source)
            return
        workers = [threading.Thread(target=copy_part, args=(b,)) for b in bounds]
        for w in workers:
            w.start()
        for w in workers:
            w.join()

    _, best, _ = timed(run, 5)
    return 2 * source.nbytes / best


def numpy_map(K_src, camera, out_hw):
    """float32 remap maps for one camera (the same formula as jaxcal.warp.distortion_map)."""
    h, w = out_hw
    f, cx, cy, lam = camera
    focal = f * w
    s_x = ((np.arange(w, dtype=np.float32) - cx * w) / focal)[None, :]
    s_y = ((np.arange(h, dtype=np.float32) - cy * h) / focal)[:, None]
    scale = 1.0 / (1.0 + lam * (s_x * s_x + s_y * s_y))
    map_x = K_src[0, 2] + (K_src[0, 0] * s_x) * scale
    map_y = K_src[1, 2] + (K_src[1, 1] * s_y) * scale
    return map_x.astype(np.float32), map_y.astype(np.float32)


def naive_jax_warp(images, K_src, cameras, out_hw):
    """The straightforward port: float image, a stacked map, four fancy-indexing gathers and
    ``jnp.where`` for the points outside the source (the same output as synthesize's warp)."""

    def one(image, camera):
        image = image.astype(jnp.float32) / 255.0
        x, y, _ = distortion_map(K_src, camera, out_hw)
        xy = jnp.stack([x, y], -1)
        h, w = image.shape[:2]
        valid = (
            (xy[..., 0] >= 0) & (xy[..., 0] <= w - 1) & (xy[..., 1] >= 0) & (xy[..., 1] <= h - 1)
        )
        x0 = jnp.clip(jnp.floor(xy[..., 0]), 0, w - 2)
        y0 = jnp.clip(jnp.floor(xy[..., 1]), 0, h - 2)
        wx, wy = (xy[..., 0] - x0)[..., None], (xy[..., 1] - y0)[..., None]
        x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
        value = (
            image[y0, x0] * (1 - wx) * (1 - wy)
            + image[y0, x0 + 1] * wx * (1 - wy)
            + image[y0 + 1, x0] * (1 - wx) * wy
            + image[y0 + 1, x0 + 1] * wx * wy
        )
        return jnp.where(valid[..., None], value, 0.0)

    return jax.vmap(one)(images, cameras)


REMAP = "OpenCV remap (maps given)"
FULL = "OpenCV full (map + remap + float)"
SYNTH = "jaxcal.synthesize"
NAIVE = "naive JAX gather"


def measure(images, K_src, repeats):
    """Time every contender on the same batch; returns ``{name: (median, best, cpu)}``."""
    batch = images.shape[0]
    images_device, K_device = jnp.asarray(images), jnp.asarray(K_src)
    key = jax.random.key(0)
    cameras = sample_cameras(key, batch, K_src, SRC_HW, out_hw=OUT_HW, ranges=SynthesisRanges())
    camera_rows = np.stack([np.asarray(getattr(cameras, k)) for k in ("f", "cx", "cy", "lam")], 1)
    results = {}
    synth = jax.jit(synthesize, static_argnames=("out_hw", "ranges", "variants"))
    results[SYNTH] = timed(
        lambda: synth(key, images_device, K_device, OUT_HW)[0].block_until_ready(), repeats
    )
    naive = jax.jit(naive_jax_warp, static_argnums=3)
    results[NAIVE] = timed(
        lambda: naive(images_device, K_device, cameras, OUT_HW).block_until_ready(), repeats
    )
    cv2.setNumThreads(2)
    maps = [numpy_map(K_src, row, OUT_HW) for row in camera_rows]

    def opencv_remap():
        for image, (map_x, map_y) in zip(images, maps, strict=True):
            cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    results[REMAP] = timed(opencv_remap, repeats)

    def opencv_one(index):
        map_x, map_y = numpy_map(K_src, camera_rows[index], OUT_HW)
        warped = cv2.remap(images[index], map_x, map_y, cv2.INTER_LINEAR)
        return warped.astype(np.float32) * np.float32(1 / 255)

    cv2.setNumThreads(1)  # the pool provides the two threads
    with ThreadPoolExecutor(2) as pool:
        results[FULL] = timed(lambda: list(pool.map(opencv_one, range(batch))), repeats)
        opencv_out = np.stack(list(pool.map(opencv_one, range(batch))))
    cv2.setNumThreads(2)
    # The contenders do the same warp: their outputs agree (OpenCV rounds to uint8 and uses
    # 1/32 px fixed-point weights, hence its small difference).
    synth_out = np.asarray(synth(key, images_device, K_device, OUT_HW)[0])
    naive_out = np.asarray(naive(images_device, K_device, cameras, OUT_HW))
    agreement = {
        "naive_max_abs_diff": float(np.abs(naive_out - synth_out).max()),
        "opencv_mean_abs_diff_x255": float(np.abs(opencv_out - synth_out).mean() * 255),
    }
    return results, agreement


def main(argv=None):
    from jaxcal import allocator

    allocator.tune()  # the heap the measurements assume (jaxcal.allocator)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--batch", type=int, default=BATCH)
    args = parser.parse_args(argv)
    batch = args.batch
    images = np.random.default_rng(0).integers(0, 256, (batch, *SRC_HW, 3), dtype=np.uint8)
    results, agreement = measure(images, kitti_intrinsics(), args.repeats)
    bandwidth_1, bandwidth_2 = copy_bandwidth(1), copy_bandwidth(2)
    bandwidth = max(bandwidth_1, bandwidth_2)
    pixels = batch * OUT_HW[0] * OUT_HW[1]
    float_out = images.nbytes + pixels * 3 * 4
    traffic = {
        SYNTH: float_out,
        NAIVE: float_out,
        REMAP: images.nbytes + pixels * 2 * 4 + pixels * 3,
        FULL: float_out,
    }
    print(f"batch {batch} x {SRC_HW[1]}x{SRC_HW[0]} uint8 -> {OUT_HW[1]}x{OUT_HW[0]} float32")
    print(f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at the end")
    print(
        f"memory copy bandwidth: {bandwidth_1 / 1e9:.1f} GB/s (1 thread), "
        f"{bandwidth_2 / 1e9:.1f} GB/s (2 threads); fractions are of the larger"
    )
    print(
        f"{'contender':36s} {'median ms':>10} {'img/s':>8} {'best img/s':>11} "
        f"{'cpu ms/img':>11} {'GB/s':>6} {'of bw':>6}"
    )
    figures = {}
    for name, (median, best, cpu) in results.items():
        figures[name] = {
            "median_ms": median * 1e3,
            "images_per_s": batch / median,
            "best_images_per_s": batch / best,
            "cpu_ms_per_image": cpu / batch * 1e3,
            "GB_per_s": traffic[name] / median / 1e9,
            "bandwidth_fraction": traffic[name] / median / bandwidth,
        }
        entry = figures[name]
        print(
            f"{name:36s} {median * 1e3:10.1f} {entry['images_per_s']:8.0f} "
            f"{entry['best_images_per_s']:11.0f} {entry['cpu_ms_per_image']:11.2f} "
            f"{entry['GB_per_s']:6.2f} {entry['bandwidth_fraction']:6.1%}"
        )

    def rate(name):
        return figures[name]["images_per_s"]

    def cpu(name):
        return figures[name]["cpu_ms_per_image"]

    ratios = {
        "synthesize_over_opencv_remap": rate(SYNTH) / rate(REMAP),
        "synthesize_over_opencv_full": rate(SYNTH) / rate(FULL),
        "naive_over_opencv_remap": rate(NAIVE) / rate(REMAP),
        "cpu_synthesize_over_opencv_remap": cpu(REMAP) / cpu(SYNTH),
        "cpu_synthesize_over_opencv_full": cpu(FULL) / cpu(SYNTH),
    }
    for name, value in ratios.items():
        print(f"{name}: {value:.2f}")
    print(
        f"outputs agree: naive max |diff| {agreement['naive_max_abs_diff']:.2g}, OpenCV mean "
        f"|diff| {agreement['opencv_mean_abs_diff_x255']:.3f} / 255"
    )
    summary = {
        "batch": batch,
        "src_hw": SRC_HW,
        "out_hw": OUT_HW,
        "device": str(jax.devices()[0]),
        "copy_bandwidth_GBps": {"1_thread": bandwidth_1 / 1e9, "2_threads": bandwidth_2 / 1e9},
        "load_average": os.getloadavg()[0],
        "results": figures,
        "ratios": ratios,
        "agreement": agreement,
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
