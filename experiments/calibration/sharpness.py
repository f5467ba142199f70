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

With ``--photos DIR`` (a calibrated folder, ``python -m experiments.calibration.middlebury``),
rows of real photographs follow, each blurred before the predictor by a Gaussian of
:data:`PHOTO_BLURS` network pixels (scaled to the photograph's resolution): a network that
reads ``f`` from the blur reads the same photograph as a longer lens the softer it is.
``--sources 0`` leaves out the synthetic rows.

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
# Gaussian sigmas, in network pixels, that the photographs are blurred by (0: as taken).
PHOTO_BLURS = (0.0, 0.35, 0.7, 1.0, 1.5, 2.0)


def _records(split: str, hw, count: int) -> list[dict]:
    from jaxcal.data import make_source
    from jaxcal.synthesis.synth import centred_intrinsics
    from jaxcal.training import configs, train

    if split == "val":
        source = train.make_data_source(configs.PRESETS["cpu"], "val")
    else:
        spec = f"streets:{train.streets_cache_dir()}"
        K = centred_intrinsics(hw, 0.35)
        source = make_source(spec, split="test", size=hw, n_scenes=50, views_per_scene=2, K=K)
    return [source[i] for i in range(min(count, len(source)))]


def _area_halved(records: list[dict]) -> list[dict]:
    import cv2

    from jaxcal.data.images import resize_K

    halved = []
    for record in records:
        hw = record["image"].shape[:2]
        half = (hw[0] // 2, hw[1] // 2)
        image = cv2.resize(record["image"], half[::-1], interpolation=cv2.INTER_AREA)
        halved.append({"image": image, "K": resize_K(record["K"], hw, half).astype(np.float32)})
    return halved


def focal_errors(predictor, test_set) -> dict:
    """The network's ``f`` on a :class:`experiments.calibration.data.TestSet`: the median
    relative and signed errors, overall and by true ``f``."""
    from experiments.calibration.networks import predict_parameters
    from jaxcal.geometry.camera import PARAMETER_NAMES

    column = PARAMETER_NAMES.index("f")
    f = test_set.labels[:, column]
    estimate = predict_parameters(predictor, test_set.images)[:, column]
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


def blurred_photos(test_set, sigma_network_px: float):
    """``test_set`` (photographs) with every image blurred by ``sigma_network_px`` pixels of
    the network's input, that is by ``sigma * W / w`` of the photograph's own."""
    import dataclasses

    import cv2

    if sigma_network_px == 0:
        return test_set
    sigma = sigma_network_px * test_set.images.shape[2] / NETWORK_HW[1]
    images = np.stack([cv2.GaussianBlur(image, (0, 0), sigma) for image in test_set.images])
    return dataclasses.replace(test_set, images=images)


def photo_rows(predictor, folder) -> dict:
    from experiments.calibration.data import photos_test_set

    photos = photos_test_set(folder)
    return {
        f"photos, blurred {sigma} px": focal_errors(predictor, blurred_photos(photos, sigma))
        for sigma in PHOTO_BLURS
    }


def run(checkpoint: str | None, count: int, photos=None) -> dict:
    from jaxcal.calibration.inference import load_predictor

    predictor = load_predictor(checkpoint, mirror=False)
    results = synthetic_rows(predictor, count) if count > 0 else {}
    if photos is not None:
        results.update(photo_rows(predictor, photos))
    # The shipped model by name, not by where the package happens to be installed.
    name = checkpoint if checkpoint is not None else "the shipped model"
    return {"checkpoint": name, "sources_per_row": count, "rows": results}


def synthetic_rows(predictor, count: int) -> dict:
    from experiments.calibration.data import synthetic_test_set

    val = _records("val", None, count)
    test = _records("test", (640, 1660), count)
    rows = {
        "val, direct": (val, NETWORK_HW, 1),
        "val, supersample 3": (val, NETWORK_HW, 3),
        "val, 320x960 + resize": (val, (320, 960), 1),
        "test 640x1660, area to 320x830": (_area_halved(test), (320, 960), 1),
        "test 640x1660": (test, (320, 960), 1),
    }
    results = {}
    for name, (records, out_hw, supersample) in rows.items():
        test_set = synthetic_test_set(
            n_scenes=0,
            views_per_scene=0,
            variants=2,
            out_hw=out_hw,
            source_hw=records[0]["image"].shape[:2],
            source=records,
            supersample=supersample,
        )
        results[name] = focal_errors(predictor, test_set)
    return results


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
    parser.add_argument(
        "--sources", type=int, default=100, help="views per row (2 cameras each; 0: none)"
    )
    parser.add_argument("--photos", default=None, metavar="DIR", help="+ blurred photographs")
    parser.add_argument("--out", type=Path, default=None, help="write sharpness.json here")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        results = run(args.checkpoint, args.sources, args.photos)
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
