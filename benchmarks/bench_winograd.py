"""Winograd's F(4x4, 3x3) against XLA's convolution, layer by layer, over the sweep's shapes.

Every 3x3 stride-1 backbone convolution of :mod:`bench_sweep`'s networks (ResNet-34 at widths 16
and 64; its four stages at 1/4 to 1/32 of the input) at batches 1, 8 and 40, two jobs:

- ``inference``: :func:`jaxcal.nn.winograd.winograd_conv3x3` with the kernel transformed beforehand
  (as a prepared network runs it) against :func:`jaxcal.nn.winograd.xla_conv3x3`;
- ``train``: the convolution's value and both gradients, :func:`jaxcal.nn.winograd.conv3x3`
  against XLA's.

Each shape's two contenders are timed side by side by :func:`measure.measure`; the ratio is
Winograd's throughput over XLA's with its 90 % interval. From the table, per job, the smallest
block count (:func:`jaxcal.nn.winograd.output_blocks`) at and above which no shape in jaxcal's
feature range with at least half its blocks inside the image
(:func:`jaxcal.nn.winograd.tile_fill`) is conclusively more than 5 % slower: the thresholds
:data:`jaxcal.nn.winograd.MIN_BLOCKS` and :data:`~jaxcal.nn.winograd.MIN_PREPARED_BLOCKS` are these.
Raw record: ``benchmarks/results/winograd/LABEL.json``, table in ``LABEL.md``.

    python benchmarks/bench_winograd.py --label 2026-12-25
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_sweep  # noqa: E402
import measure  # noqa: E402

STAGE_STRIDES = (4, 8, 16, 32)
MIN_CHANNELS = 32  # narrower layers are far outside Winograd's range
BATCHES = (1, 8, 40)  # the sweep's; 16 lies between 8 and 40 in blocks
TOLERANCE = 0.05  # a threshold admits no shape conclusively slower than this


def layer_shapes() -> list[tuple[int, int, int, int]]:
    """``(batch, height, width, channels)`` of every distinct backbone 3x3 convolution."""
    shapes = set()
    for (h, w), width in bench_sweep.NETWORKS.values():
        for stage, stride in enumerate(STAGE_STRIDES):
            channels = width * 2**stage
            if channels >= MIN_CHANNELS:
                for batch in BATCHES:
                    shapes.add((batch, h // stride, w // stride, channels))
    return sorted(shapes, key=lambda s: (s[3], s[0] * s[1] * s[2]))


def contenders(shape, job):
    import jax
    import jax.numpy as jnp

    from jaxcal.nn import compilation, winograd

    options = compilation.compiler_options()
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=shape).astype(np.float32))
    kernel = jnp.asarray(rng.normal(size=(3, 3, shape[3], shape[3])).astype(np.float32) * 0.05)
    if job == "inference":
        transformed = winograd.transformed_kernel(kernel)
        fast = jax.jit(winograd.winograd_conv3x3, compiler_options=options)
        slow = jax.jit(winograd.xla_conv3x3, compiler_options=options)
        return {
            "winograd": lambda: jax.block_until_ready(fast(x, kernel, transformed)),
            "xla": lambda: jax.block_until_ready(slow(x, kernel)),
        }
    cotangent = jnp.asarray(rng.normal(size=shape).astype(np.float32))

    def both_gradients(conv):
        def loss(x, kernel):
            return jnp.vdot(conv(x, kernel), cotangent)

        return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)), compiler_options=options)

    fast, slow = both_gradients(winograd.conv3x3), both_gradients(winograd.xla_conv3x3)
    return {
        "winograd": lambda: jax.block_until_ready(fast(x, kernel)),
        "xla": lambda: jax.block_until_ready(slow(x, kernel)),
    }


def measure_shape(shape, job, max_seconds) -> dict:
    from jaxcal.nn import winograd

    record = measure.measure(
        contenders(shape, job), shape[0], ratios=lambda s: [("winograd", "xla")],
        min_rounds=4, timing_seconds=0.25, max_seconds=max_seconds,
    )  # fmt: skip
    return {"shape": shape, "job": job, "blocks": winograd.output_blocks(shape), **record}


def min_blocks(rows, job, low, high, min_fill) -> int | None:
    """The smallest measured block count at and above which every conclusive shape of ``job``
    with ``low``-``high`` channels and at least ``min_fill`` of its blocks inside the image ran
    through Winograd's algorithm no more than :data:`TOLERANCE` slower than XLA's convolution,
    within its interval (``None``: no such count)."""
    from jaxcal.nn import winograd

    rows = [
        r for r in rows
        if r["job"] == job and low <= r["shape"][3] <= high and r["ratios"][0]["conclusive"]
        and winograd.tile_fill(r["shape"]) >= min_fill
    ]  # fmt: skip
    for blocks in sorted({r["blocks"] for r in rows}):
        if all(r["ratios"][0]["high"] >= 1 - TOLERANCE for r in rows if r["blocks"] >= blocks):
            return blocks
    return None


def thresholds(rows) -> dict:
    """Per job, the block threshold :func:`min_blocks` reads off ``rows`` in jaxcal's feature
    range and tile fill."""
    from jaxcal.nn import winograd

    ranges = {"inference": winograd.PREPARED_FEATURES,
              "train": (winograd.MIN_FEATURES, winograd.MAX_FEATURES)}  # fmt: skip
    jobs = sorted({r["job"] for r in rows})
    return {job: min_blocks(rows, job, *ranges[job], winograd.MIN_TILE_FILL) for job in jobs}


def write_summary(label, rows) -> Path:
    chosen = thresholds(rows)
    path = measure.RESULTS / "winograd" / f"{label}.md"
    text = (
        f"# Winograd / XLA by layer, {label}\n\n{table(rows)}\n\n"
        f"Smallest block count from which no shape (tile fill >= 0.5, jaxcal's feature ranges) "
        f"is conclusively more than {TOLERANCE:.0%} slower through Winograd's algorithm: "
        f"{chosen}\n"
    )
    path.write_text(text)
    return path


def table(rows) -> str:
    lines = ["| job | batch x H x W x C | blocks | Winograd / XLA (90 %) |", "|---|---|---|---|"]
    for r in rows:
        ratio = measure.Ratio.from_record(r["ratios"][0])
        shape = " x ".join(str(v) for v in r["shape"])
        lines.append(f"| {r['job']} | {shape} | {r['blocks']} | {ratio.text()} |")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--label", default=time.strftime("%Y-%m-%d"))
    parser.add_argument("--jobs", nargs="+", default=["inference", "train"])
    parser.add_argument("--max-seconds", type=float, default=8.0, help="timing budget per shape")
    parser.add_argument("--summarize", action="store_true", help="re-read LABEL's record")
    args = parser.parse_args(argv)
    if args.summarize:
        record = json.loads((measure.RESULTS / "winograd" / f"{args.label}.json").read_text())
        print(write_summary(args.label, record["rows"]).read_text())
        return 0
    from jaxcal import allocator

    allocator.tune()
    rows = []
    for job in args.jobs:
        for shape in layer_shapes():
            rows.append(measure_shape(shape, job, args.max_seconds))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    record = {"environment": measure.environment(), "rows": rows}
    measure.write_record("winograd", args.label, record)
    print(write_summary(args.label, rows).read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
