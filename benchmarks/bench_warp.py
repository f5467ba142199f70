"""Synthetic-warp throughput: ``jaxcal.synthesize`` against the peers' augmentation pipelines.

The job: a batch of 40 calibrated 375x1242 ``uint8`` sources (random pixels, KITTI's ``K``), one
random feasible camera each, warped (distortion + crop + resize in one pull warp, bilinear) to
320x960 ``float32`` in [0, 1]. Every contender but the floor does all of it, per call:

- ``synthesize``: ``jaxcal.synthesize``, jitted and warm (it also draws the cameras): sampling
  maps and the gather in one compiled program on XLA's CPU threads; NHWC out.
- ``OpenCV full``: per image a numpy ``float32`` map from the camera, ``cv2.remap``
  (``INTER_LINEAR``, zero border) and ``* (1 / 255)`` into a ``float32`` batch; a pool of 2
  threads over the images (OpenCV's own threads set to 1); NHWC out.
- ``torch grid_sample``: the batch's maps in torch ops (the division model vectorized over the
  batch, already normalized to ``grid_sample``'s [-1, 1] with ``align_corners=True``: -1 and 1
  are the centres of the corner pixels, jaxcal's and OpenCV's pixel-centre convention), the
  sources ``uint8`` -> ``float32`` (channels-last), ``grid_sample`` (bilinear, zero padding)
  and ``* (1 / 255)``; ``torch.set_num_threads(2)``; NCHW out, as a torch model takes it.
- ``OpenCV remap (floor)``: only ``cv2.remap`` with the maps precomputed outside the timer,
  ``uint8`` out, OpenCV's 2 threads: the warp's floor, reported separately from the peers.

The peers get the cameras ``synthesize`` drew (same key). Before timing, their outputs are
checked against ``synthesize``'s on those cameras (torch to ``TORCH_MAX_ABS``, float32 rounding;
OpenCV, which rounds to ``uint8``, to ``OPENCV_MAX_ABS`` and ``OPENCV_MEAN_ABS``) and the run
stops if they disagree.

Timing is ``benchmarks/measure.py``'s: warm calls in a balanced (Williams) order of rounds, and
the ratios ``synthesize`` / each peer and / the floor, by wall-clock images/s, as paired-round
geometric means with 90 % intervals (``inconclusive`` when wider than +-10 %). Target:
``synthesize`` >= 1.0x every peer; beyond it, >= 1.0x the floor. Also recorded: each contender's
process CPU time per image, and its fraction of memory bandwidth (the minimum traffic its job
needs, sources read once, maps read by the floor, output written once, at its median rate, over
the larger of 1- and 2-thread ``np.copyto`` bandwidth). The raw record goes to
``benchmarks/results/warp/LABEL.json``. What was tried to speed the warp up:
docs/performance.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import cv2
import jax
import jax.numpy as jnp
import measure
import numpy as np
import torch
import torch.nn.functional as F

from jaxcal.synthesis.synth import kitti_intrinsics, synthesize

SRC_HW, OUT_HW, BATCH = (375, 1242), (320, 960), 40
THREADS = 2
SYNTH = "synthesize"
FULL = "OpenCV full"
TORCH = "torch grid_sample"
REMAP = "OpenCV remap (floor)"
PEERS = (FULL, TORCH)
# torch against synthesize: the same float32 math, rounded differently (map and the
# [-1, 1] normalization): a few 1e-4 px at most, times a gradient of at most 1 per px.
TORCH_MAX_ABS = 2e-3
# OpenCV against synthesize: uint8 rounding (0.5 / 255; OpenCV 5.1 measured 0.52 / 255 at most);
# OpenCV's 1/32 px fixed-point weights (4.x) add up to 1/64 of a neighbour difference <= 255:
# 4 / 255 at worst on random pixels, a fraction of one on average.
OPENCV_MAX_ABS, OPENCV_MEAN_ABS = 6 / 255, 0.5 / 255


def numpy_map(K_src, camera, out_hw):
    """float32 remap maps for one camera (the same formula as
    jaxcal.geometry.warp.distortion_map)."""
    h, w = out_hw
    f, cx, cy, lam = camera
    focal = f * w
    s_x = ((np.arange(w, dtype=np.float32) - cx * w) / focal)[None, :]
    s_y = ((np.arange(h, dtype=np.float32) - cy * h) / focal)[:, None]
    scale = 1.0 / (1.0 + lam * (s_x * s_x + s_y * s_y))
    map_x = K_src[0, 2] + (K_src[0, 0] * s_x) * scale
    map_y = K_src[1, 2] + (K_src[1, 1] * s_y) * scale
    return map_x.astype(np.float32), map_y.astype(np.float32)


def torch_grid(K_src, cameras, out_hw, src_hw):
    """``grid_sample``'s ``(B, h, w, 2)`` grid for ``cameras (B, 4)`` (``f, cx, cy, lam``, the
    output's normalized convention) over a source of intrinsics ``K_src`` and size ``src_hw``:
    output pixel -> ``s_d = (p - c) / f`` -> ``s_u = s_d / (1 + lam |s_d|^2)`` -> source pixel
    ``c_src + f_src s_u``, mapped affinely to [-1, 1] across the source's pixel centres
    (``align_corners=True``)."""
    h, w = out_hw
    src_h, src_w = src_hw
    f, cx, cy, lam = (cameras[:, i, None, None] for i in range(4))
    focal = f * w
    s_x = (torch.arange(w, dtype=torch.float32) - cx * w) / focal  # (B, 1, w)
    s_y = (torch.arange(h, dtype=torch.float32)[:, None] - cy * h) / focal  # (B, h, 1)
    scale = torch.reciprocal((s_x * s_x + s_y * s_y).mul_(lam).add_(1.0))  # (B, h, w)
    # grid = 2 (c_src + f_src s_u) / (size - 1) - 1, folded into one multiply-add per component.
    gx = (s_x * (2.0 * float(K_src[0, 0]) / (src_w - 1))) * scale
    gy = (s_y * (2.0 * float(K_src[1, 1]) / (src_h - 1))) * scale
    gx.add_(2.0 * float(K_src[0, 2]) / (src_w - 1) - 1.0)
    gy.add_(2.0 * float(K_src[1, 2]) / (src_h - 1) - 1.0)
    return torch.stack((gx, gy), dim=-1)


def torch_warp(sources_u8, K_src, cameras, out_hw):
    """The torch pipeline: ``(B, H, W, 3) uint8`` tensor -> ``(B, 3, h, w) float32`` in [0, 1]."""
    grid = torch_grid(K_src, cameras, out_hw, sources_u8.shape[1:3])
    sources = sources_u8.permute(0, 3, 1, 2).float()  # NCHW view of channels-last memory
    warped = F.grid_sample(sources, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return warped.mul_(1.0 / 255.0)


def copy_bandwidth(threads: int, megabytes: int = 256, repeats: int = 5) -> float:
    """Bytes per second read + written by ``np.copyto`` of a large array split over threads
    (the best of ``repeats``)."""
    source = np.ones(megabytes * 2**20 // 4, np.float32)
    target = np.empty_like(source)
    np.copyto(target, source)  # touch every page first
    parts = [(c[0], c[-1] + 1) for c in np.array_split(np.arange(source.size), threads)]

    def copy_part(bound):
        np.copyto(target[bound[0] : bound[1]], source[bound[0] : bound[1]])

    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        workers = [threading.Thread(target=copy_part, args=(b,)) for b in parts]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
        best = min(best, time.perf_counter() - started)
    return 2 * source.nbytes / best


class CpuAccounted:
    """A contender that adds up the process CPU time (all threads) of its calls."""

    def __init__(self, fn):
        self.fn, self.seconds, self.calls = fn, 0.0, 0

    def __call__(self):
        started = time.process_time()
        self.fn()
        self.seconds += time.process_time() - started
        self.calls += 1


def contenders(images, K_src):
    """The four contenders on one batch, the cameras they share and the agreement figures
    (checked here, once, before any timing)."""
    batch = images.shape[0]
    key = jax.random.key(0)
    images_device, K_device = jnp.asarray(images), jnp.asarray(K_src)
    synth = jax.jit(synthesize, static_argnames=("out_hw", "ranges", "variants"))
    synth_out, cameras = synth(key, images_device, K_device, OUT_HW)
    synth_out = np.asarray(synth_out)
    camera_rows = np.stack([np.asarray(getattr(cameras, k)) for k in ("f", "cx", "cy", "lam")], 1)

    def run_synthesize():
        synth(key, images_device, K_device, OUT_HW)[0].block_until_ready()

    pool = ThreadPoolExecutor(THREADS)

    def opencv_full():
        cv2.setNumThreads(1)  # the pool provides the threads
        out = np.empty((batch, *OUT_HW, 3), np.float32)

        def one(index):
            map_x, map_y = numpy_map(K_src, camera_rows[index], OUT_HW)
            warped = cv2.remap(
                images[index], map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
            np.multiply(warped, np.float32(1 / 255), out=out[index])

        list(pool.map(one, range(batch)))
        return out

    torch.set_num_threads(THREADS)
    sources_torch = torch.from_numpy(images)
    cameras_torch = torch.from_numpy(camera_rows.astype(np.float32))

    def run_torch():
        return torch_warp(sources_torch, K_src, cameras_torch, OUT_HW)

    maps = [numpy_map(K_src, row, OUT_HW) for row in camera_rows]

    def opencv_remap():
        cv2.setNumThreads(THREADS)
        for image, (map_x, map_y) in zip(images, maps, strict=True):
            cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    torch_out = run_torch().permute(0, 2, 3, 1).numpy()  # NCHW -> NHWC to compare
    opencv_out = opencv_full()
    torch_diff = np.abs(torch_out - synth_out)
    opencv_diff = np.abs(opencv_out - synth_out)
    agreement = {
        "torch_max_abs": float(torch_diff.max()),
        "torch_mean_abs": float(torch_diff.mean()),
        "opencv_max_abs_x255": float(opencv_diff.max() * 255),
        "opencv_mean_abs_x255": float(opencv_diff.mean() * 255),
        "tolerances": {
            "torch_max_abs": TORCH_MAX_ABS,
            "opencv_max_abs_x255": OPENCV_MAX_ABS * 255,
            "opencv_mean_abs_x255": OPENCV_MEAN_ABS * 255,
        },
    }
    if agreement["torch_max_abs"] > TORCH_MAX_ABS:
        raise AssertionError(f"torch grid_sample disagrees with synthesize: {agreement}")
    if opencv_diff.max() > OPENCV_MAX_ABS or opencv_diff.mean() > OPENCV_MEAN_ABS:
        raise AssertionError(f"OpenCV full disagrees with synthesize: {agreement}")
    functions = {SYNTH: run_synthesize, FULL: opencv_full, TORCH: run_torch, REMAP: opencv_remap}
    return functions, agreement


def main(argv=None):
    from jaxcal import allocator

    allocator.tune()  # the heap the measurements assume (jaxcal.allocator)
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, help=f"images per call (default {BATCH}, quick 4)")
    parser.add_argument("--label", default=time.strftime("%Y%m%d-%H%M%S"), help="record name")
    parser.add_argument("--quick", action="store_true", help="smoke test: batch 4, 4 rounds")
    args = parser.parse_args(argv)
    batch = args.batch or (4 if args.quick else BATCH)
    budget = {"min_rounds": 4, "max_rounds": 4, "timing_seconds": 0.3} if args.quick else {}
    images = np.random.default_rng(0).integers(0, 256, (batch, *SRC_HW, 3), dtype=np.uint8)
    K_src = kitti_intrinsics()
    functions, agreement = contenders(images, K_src)
    accounted = {name: CpuAccounted(fn) for name, fn in functions.items()}
    floor = [(SYNTH, REMAP)]
    result = measure.measure(
        accounted, batch, ratios=lambda s: [(SYNTH, p) for p in PEERS] + floor, **budget
    )
    cpu_ms = {n: 1e3 * a.seconds / (a.calls * batch) for n, a in accounted.items()}
    bandwidth = {"1_thread": copy_bandwidth(1) / 1e9, "2_threads": copy_bandwidth(2) / 1e9}
    pixels = batch * OUT_HW[0] * OUT_HW[1]
    float_job = images.nbytes + pixels * 3 * 4
    traffic = {SYNTH: float_job, FULL: float_job, TORCH: float_job}
    traffic[REMAP] = images.nbytes + pixels * 2 * 4 + pixels * 3
    median = result["median_images_per_second"]
    gb_per_s = {n: traffic[n] * median[n] / batch / 1e9 for n in functions}
    fraction = {n: gb_per_s[n] / max(bandwidth.values()) for n in functions}

    print(
        f"batch {batch} x {SRC_HW[1]}x{SRC_HW[0]} uint8 -> {OUT_HW[1]}x{OUT_HW[0]} float32 [0, 1]; "
        f"{len(result['orders'])} rounds in {result['seconds']:.0f} s"
    )
    print(
        f"memory copy bandwidth {bandwidth['1_thread']:.1f} GB/s (1 thread), "
        f"{bandwidth['2_threads']:.1f} GB/s (2 threads)"
    )
    print(f"{'contender':22s} {'median img/s':>12} {'cpu ms/img':>11} {'GB/s':>6} {'of bw':>6}")
    for name in functions:
        print(
            f"{name:22s} {median[name]:12.1f} {cpu_ms[name]:11.2f} {gb_per_s[name]:6.2f} "
            f"{fraction[name]:6.1%}"
        )
    fields = [field.name for field in dataclasses.fields(measure.Ratio)]
    ratios = [measure.Ratio(**{k: r[k] for k in fields}) for r in result["ratios"]]
    for ratio in ratios:
        role = "floor" if ratio.denominator == REMAP else "peer, target >= 1.0x"
        print(f"{ratio.numerator} / {ratio.denominator} ({role}): {ratio.text()}")
    print(
        f"agreement with synthesize: torch max |diff| {agreement['torch_max_abs']:.2g} "
        f"(mean {agreement['torch_mean_abs']:.2g}); OpenCV max "
        f"{agreement['opencv_max_abs_x255']:.2f} / 255, mean "
        f"{agreement['opencv_mean_abs_x255']:.3f} / 255"
    )
    record = {
        "job": {
            "batch": batch,
            "src_hw": SRC_HW,
            "out_hw": OUT_HW,
            "output": "float32 in [0, 1]; NHWC, torch grid_sample NCHW; the floor uint8 NHWC",
            "threads": THREADS,
        },
        "peers": PEERS,
        "floor": REMAP,
        "environment": measure.environment(),
        "device": str(jax.devices()[0]),
        "measurement": result,
        "cpu_ms_per_image": cpu_ms,
        "copy_bandwidth_GBps": bandwidth,
        "traffic_GB_per_s": gb_per_s,
        "bandwidth_fraction": fraction,
        "agreement": agreement,
        "quick": args.quick,
    }
    print(f"record: {measure.write_record('warp', args.label, record)}")


if __name__ == "__main__":
    main()
