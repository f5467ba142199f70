"""``python -m experiments.calibration.sharpness``: does a network read ``f`` from the blur?

The same scenes and cameras, made sharper or softer in three ways (docs/synthesis.md,
"Sharpness"), and the network's focal-length error on each: the median relative error and the
median signed error (the bias), overall and by true ``f``. A network that reads the geometry
gives the same figures on every row; one that learnt "soft means narrow" reads sharper images
as wider cameras (a negative bias that grows with ``f``).

Rows:

- ``val, direct``: validation-split views rendered as the ``cpu`` preset's sources (320 x 830,
  ``f_px / W = 0.35``), warped straight to the network input (one bilinear sample a pixel);
- ``val, supersample 3``: the same, warped at three times the size and box-filtered down;
- ``val, 320x960 + resize``: warped to 320 x 960, then the predictor's area resize (how the
  calibration experiment's test images reach the network);
- ``test 640x1660, area to 320x830``: test-split views rendered at twice that resolution (the
  same field of view), area-averaged to 320 x 830, warped to 320 x 960;
- ``test 640x1660``: the same renders at their full resolution.

Writes ``sharpness.json`` (and prints the table); the views come from the streets pool
(rendered on first use).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

F_BINS = ((0.6, 0.9), (0.9, 1.2), (1.2, 1.5), (1.5, 1.8))
NETWORK_HW = (64, 192)


def _sources(split: str, hw, count: int):
    from jaxcal import configs, train
    from jaxcal.data import make_source
    from jaxcal.synth import centred_intrinsics

    if split == "val":
        source = train.make_data_source(configs.PRESETS["cpu"], "val")
    else:
        spec = f"streets:{train.streets_cache_dir()}"
        K = centred_intrinsics(hw, 0.35)
        source = make_source(spec, split="test", size=hw, n_scenes=50, views_per_scene=2, K=K)
    records = [source[i] for i in range(min(count, len(source)))]
    images = np.stack([r["image"] for r in records])
    return images, np.stack([np.asarray(r["K"], np.float32) for r in records])


def _area_halved(images, K):
    import cv2

    from jaxcal.data.images import resize_K

    hw = images.shape[1:3]
    half = (hw[0] // 2, hw[1] // 2)
    small = np.stack([cv2.resize(i, half[::-1], interpolation=cv2.INTER_AREA) for i in images])
    return small, np.stack([resize_K(k, hw, half).astype(np.float32) for k in K])


def focal_errors(predictor, images, K, out_hw, *, supersample=1, seed=0, batch=8) -> dict:
    """The network's ``f`` on two random cameras per source: errors overall and by true ``f``."""
    import functools

    import jax

    from jaxcal.synth import synthesize

    warp = jax.jit(
        functools.partial(synthesize, out_hw=tuple(out_hw), variants=2, supersample=supersample)
    )
    truth, predicted = [], []
    for start in range(0, len(images), batch):
        key = jax.random.fold_in(jax.random.key(seed), start)
        warped, cameras = warp(key, images[start : start + batch], K[start : start + batch])
        quantized = np.clip(np.round(np.asarray(warped) * 255.0), 0, 255).astype(np.uint8)
        predicted.append(np.asarray(predictor(quantized).f, np.float64))
        truth.append(np.asarray(cameras.f, np.float64))
    f, estimate = np.concatenate(truth), np.concatenate(predicted)
    signed = (estimate - f) / f
    by_bin = {}
    for low, high in F_BINS:
        inside = (f >= low) & (f < high) if high < F_BINS[-1][1] else (f >= low) & (f <= high)
        by_bin[f"{low}-{high}"] = float(np.median(signed[inside])) if inside.any() else None
    return {
        "images": len(f),
        "median_relative_error": float(np.median(np.abs(signed))),
        "bias": float(np.median(signed)),
        "bias_by_f": by_bin,
    }


def run(checkpoint: str | None, count: int) -> dict:
    from jaxcal.inference import load_predictor

    predictor = load_predictor(checkpoint)
    val_images, val_K = _sources("val", None, count)
    test_images, test_K = _sources("test", (640, 1660), count)
    halved = _area_halved(test_images, test_K)
    rows = {
        "val, direct": (val_images, val_K, NETWORK_HW, 1),
        "val, supersample 3": (val_images, val_K, NETWORK_HW, 3),
        "val, 320x960 + resize": (val_images, val_K, (320, 960), 1),
        "test 640x1660, area to 320x830": (*halved, (320, 960), 1),
        "test 640x1660": (test_images, test_K, (320, 960), 1),
    }
    results = {
        name: focal_errors(predictor, images, K, out_hw, supersample=supersample)
        for name, (images, K, out_hw, supersample) in rows.items()
    }
    return {"checkpoint": predictor.checkpoint, "sources_per_row": count, "rows": results}


def markdown(results: dict) -> str:
    bins = [f"bias f {b[0]}-{b[1]}" for b in F_BINS]
    lines = [
        "| images | median rel. error | bias | " + " | ".join(bins) + " |",
        "| --- " * (3 + len(bins)) + "|",
    ]
    for name, row in results["rows"].items():
        cells = [f"{v:+.3f}" if v is not None else "-" for v in row["bias_by_f"].values()]
        lines.append(
            f"| {name} | {row['median_relative_error']:.3f} | {row['bias']:+.3f} | "
            + " | ".join(cells)
            + " |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.calibration.sharpness",
        description="The network's focal-length bias on the same scenes made sharper or softer.",
    )
    parser.add_argument("--checkpoint", default=None, help="workdir or .safetensors (shipped)")
    parser.add_argument("--sources", type=int, default=100, help="views per row (2 cameras each)")
    parser.add_argument("--out", type=Path, default=None, help="write sharpness.json here")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        results = run(args.checkpoint, args.sources)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(markdown(results), end="")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "sharpness.json").write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
