"""How far to trust each estimate: the spread heads' calibration, coverage and use.

A network trained with spread heads (``TrainConfig.spread``) gives each parameter a scale
``b``; the error law of :mod:`jaxcal.calibration.uncertainty` turns a scale into intervals with a
temperature ``t`` and a shape ``k`` per parameter. ``calibrate`` sets both on validation sets
alone: ``t`` so that the median of ``|error| / (t b)`` over them is ``ln 2`` (the 50 % interval
covers half of them), ``k`` so that the 90 % interval covers 90 %; it writes a copy of the model
file with them in its metadata (:func:`jaxcal.nn.checkpoints.with_measurements`), where
:class:`jaxcal.calibration.inference.Predictor` reads them. ``report`` measures, on any sets:
the coverage of the 50 % and 90 % intervals per parameter, a reliability plot (nominal against
observed coverage), and the median ``f`` error of the images whose ``f`` spread is under
:data:`RELIABLE_F_SPREAD` against the rest.

```
python -m experiments.calibration.spreads calibrate --checkpoint RUN --out MODEL.safetensors \
    --photos VAL_DIR ... [--synthetic-split val]
python -m experiments.calibration.spreads report --checkpoint MODEL.safetensors \
    --photos DIR ... [--synthetic-split test] --out RESULTS_DIR
```

Sets are named by their folder; ``--synthetic-split S`` adds rendered street views of split
``S`` (:func:`experiments.calibration.data.synthetic_test_set`, KITTI-like sources, 500
images for ``test``, 200 for ``val``). Errors are in each parameter's own units (``f``
normalized by the width), as the spreads are.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from experiments.calibration.report import without_home
from jaxcal.calibration import uncertainty
from jaxcal.calibration.fusion import RELIABLE_F_INTERVAL as RELIABLE_F_SPREAD
from jaxcal.geometry.camera import PARAMETER_NAMES

LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)


def estimates(predictor, images, *, batch: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """``(values, spreads)``, each ``(N, 4)`` float64 in :data:`PARAMETER_NAMES` order, the
    spreads with the predictor's temperature; batches padded to one compiled shape."""
    from jaxcal.calibration.inference import camera_rows, padded_batches

    values, spreads = [], []
    for chunk, count in padded_batches(images, batch):
        camera, spread = predictor.estimate(chunk)
        if spread is None:
            raise SystemExit(f"error: {predictor.checkpoint} has no spread heads")
        values.append(camera_rows(camera, count))
        spreads.append(camera_rows(spread, count))
    return np.concatenate(values), np.concatenate(spreads)


def temperatures(errors: np.ndarray, spreads: np.ndarray) -> dict[str, float]:
    """Per parameter, the factor on the spreads that makes the 50 % interval cover half."""
    return {
        n: uncertainty.fit_temperature(errors[:, i], spreads[:, i])
        for i, n in enumerate(PARAMETER_NAMES)
    }


def shapes(errors: np.ndarray, spreads: np.ndarray) -> dict[str, float]:
    """Per parameter, the error law's shape that makes the 90 % interval cover 90 % (spreads
    already multiplied by their :func:`temperatures`)."""
    return {
        n: uncertainty.fit_shape(errors[:, i], spreads[:, i]) for i, n in enumerate(PARAMETER_NAMES)
    }


def coverage(errors: np.ndarray, spreads: np.ndarray, shape: dict, levels=LEVELS) -> dict:
    """``{name: {p: fraction of |error| <= half-width(p)}}``."""
    inside = {}
    for i, name in enumerate(PARAMETER_NAMES):
        inside[name] = {
            f"{p:.1f}": float(
                np.mean(
                    np.abs(errors[:, i])
                    <= uncertainty.half_width(spreads[:, i], p, shape.get(name, 1.0))
                )
            )
            for p in levels
        }
    return inside


def reliability_split(
    values, spreads, labels, f_shape: float = 1.0, limit: float = RELIABLE_F_SPREAD
) -> dict:
    """Median relative ``f`` error of the images whose 90 % ``f`` interval is within ``limit``
    (relative) and of the rest, and how many of each."""
    f, f_true = values[:, 0], labels[:, 0]
    error = np.abs(f - f_true) / f_true
    reliable = uncertainty.half_width(spreads[:, 0], 0.9, f_shape) / f <= limit
    summary = {"limit": limit, "reliable": int(reliable.sum()), "rest": int((~reliable).sum())}
    for key, mask in (("reliable_f", reliable), ("rest_f", ~reliable)):
        summary[key] = float(np.median(error[mask])) if mask.any() else None
    return summary


def load_sets(photos, synthetic_split: str | None) -> dict:
    """``{name: TestSet}`` of the folders and the synthetic split asked for."""
    from experiments.calibration import data

    sets = {}
    for folder in photos:
        test_set = data.photos_test_set(folder)
        sets[Path(folder).expanduser().name] = test_set
    if synthetic_split:
        from jaxcal.training.train import streets_cache_dir

        count = {"test": (50, 2, 5), "val": (20, 2, 5)}[synthetic_split]
        sets[f"synthetic_{synthetic_split}"] = data.synthetic_test_set(
            n_scenes=count[0], views_per_scene=count[1], variants=count[2], out_hw=(320, 960),
            source_hw=(375, 1242), split=synthetic_split, cache_dir=str(streets_cache_dir()),
        )  # fmt: skip
    if not sets:
        raise SystemExit("error: no sets: pass --photos DIR and/or --synthetic-split SPLIT")
    return sets


def measure(predictor, sets: dict) -> dict:
    """Per set: the values, spreads and labels, each ``(N, 4)``."""
    measured = {}
    for name, test_set in sets.items():
        values, spreads = estimates(predictor, test_set.images)
        measured[name] = {"values": values, "spreads": spreads, "labels": test_set.labels}
    return measured


def reliability_figure(report: dict, path: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("reliability plot skipped: matplotlib is not installed", file=sys.stderr)
        return None
    names = list(report["sets"])
    fig, axes = plt.subplots(1, len(names), figsize=(3.2 * len(names), 3.2), squeeze=False)
    for axis, name in zip(axes[0], names, strict=True):
        for parameter, observed in report["sets"][name]["coverage"].items():
            axis.plot(LEVELS, [observed[f"{p:.1f}"] for p in LEVELS], marker=".", label=parameter)
        axis.plot([0, 1], [0, 1], color="grey", linewidth=0.8)
        axis.set(title=name, xlabel="nominal", xlim=(0, 1), ylim=(0, 1))
    axes[0][0].set_ylabel("observed coverage")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fusion_comparison(images, values, spreads, labels) -> dict:
    """Median relative ``lam`` and ``f`` errors of the fusion with the plumb lines
    (:func:`jaxcal.calibration.fusion.fuse_with_lines`) weighing the network by the constant
    :data:`jaxcal.calibration.fusion.NETWORK_LOG_SPREAD` and by each image's own spread."""
    from jaxcal.calibration.fusion import fuse_with_lines, network_log_spread

    rows = {"constant": [], "learnt": []}
    for i in range(len(values)):
        f, cx, cy, lam = (float(v) for v in values[i])
        image = np.asarray(images[i])
        own = network_log_spread(lam, float(spreads[i, 3]))
        for key, options in (("constant", {}), ("learnt", {"network_spread": own})):
            fused = fuse_with_lines(image, f, cx, cy, lam, **options)
            rows[key].append((fused["f"], fused["lam"]))
    summary = {}
    for key, pairs in rows.items():
        fused = np.asarray(pairs, np.float64)
        f_error = np.abs(fused[:, 0] - labels[:, 0]) / labels[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            lam_error = np.abs(fused[:, 1] - labels[:, 3]) / np.abs(labels[:, 3])
        summary[key] = {
            "f": float(np.median(f_error)),
            "lam": float(np.median(lam_error[np.isfinite(lam_error)]))
            if np.isfinite(lam_error).any()
            else None,
            "abs_lam": float(np.median(np.abs(fused[:, 1] - labels[:, 3]))),
        }
    return summary


def report_sets(measured: dict, shape: dict, sets: dict | None = None) -> dict:
    """Per set: coverage, the reliable/rest split and, with ``sets`` (their images), the
    fusion with constant against learnt network spreads."""
    report = {}
    for name, m in measured.items():
        errors = m["values"] - m["labels"]
        split = reliability_split(m["values"], m["spreads"], m["labels"], shape["f"])
        report[name] = {
            "images": len(errors),
            "coverage": coverage(errors, m["spreads"], shape),
            "reliability_split": split,
            "median_relative_spread_f": float(np.median(m["spreads"][:, 0] / m["values"][:, 0])),
        }
        if sets is not None:
            report[name]["fusion"] = fusion_comparison(
                sets[name].images, m["values"], m["spreads"], m["labels"]
            )
    return report


def markdown(report: dict) -> str:
    lines = [
        "| set | images | 50 % covers (f, cx, cy, lam) | 90 % covers (f, cx, cy, lam) | "
        "f error: reliable (n) / rest (n) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, s in report["sets"].items():
        c50 = ", ".join(f"{s['coverage'][n]['0.5']:.2f}" for n in PARAMETER_NAMES)
        c90 = ", ".join(f"{s['coverage'][n]['0.9']:.2f}" for n in PARAMETER_NAMES)
        r = s["reliability_split"]

        def cell(v):
            return "-" if v is None else f"{v:.3f}"

        split = f"{cell(r['reliable_f'])} ({r['reliable']}) / {cell(r['rest_f'])} ({r['rest']})"
        lines.append(f"| {name} | {s['images']} | {c50} | {c90} | {split} |")
    fused = [(name, s["fusion"]) for name, s in report["sets"].items() if "fusion" in s]
    if fused:
        lines += [
            "",
            "| set | fused with constant spread: f, lam, abs. lam | with learnt spreads |",
            "| --- | --- | --- |",
        ]
        for name, c in fused:
            cells = [
                ", ".join(
                    "-" if c[k][m] is None else f"{c[k][m]:.3f}" for m in ("f", "lam", "abs_lam")
                )
                for k in ("constant", "learnt")
            ]
            lines.append(f"| {name} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.calibration.spreads")
    parser.add_argument("command", choices=("calibrate", "report"))
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--photos", nargs="*", default=[], help="calibrated folders")
    parser.add_argument("--synthetic-split", choices=("val", "test"))
    parser.add_argument("--out", required=True, help="calibrate: the model file; report: a folder")
    parser.add_argument("--dtype", default="bfloat16", help="calibrate: the exported dtype")
    parser.add_argument("--no-mirror", action="store_true")
    parser.add_argument(
        "--fusion", action="store_true", help="report: also the fusion, constant vs learnt spreads"
    )
    args = parser.parse_args(argv)

    from jaxcal.calibration.inference import load_predictor
    from jaxcal.nn import checkpoints

    out = Path(args.out)
    source = Path(args.checkpoint)
    if args.command == "calibrate" and not source.is_file():
        exported = out.with_suffix(".uncalibrated.safetensors")
        source = checkpoints.export_safetensors(source, exported, dtype=args.dtype)
    predictor = load_predictor(source, mirror=not args.no_mirror)
    sets = load_sets(args.photos, args.synthetic_split)
    measured = measure(predictor, sets)
    if args.command == "calibrate":
        errors = np.concatenate([m["values"] - m["labels"] for m in measured.values()])
        spreads = np.concatenate([m["spreads"] for m in measured.values()])
        found = temperatures(errors, spreads)
        stored = {n: found[n] * predictor.spread_temperature[n] for n in PARAMETER_NAMES}
        found_shape = shapes(errors, spreads * np.asarray([found[n] for n in PARAMETER_NAMES]))
        fitted = {
            "spread_temperature": stored,
            "spread_shape": found_shape,
            "spread_calibrated_on": sorted(sets),
        }
        checkpoints.with_measurements(source, out, fitted)
        print(json.dumps(fitted))
        return 0
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "checkpoint": str(args.checkpoint),
        "mirror": not args.no_mirror,
        "spread_temperature": predictor.spread_temperature,
        "spread_shape": predictor.spread_shape,
        "reliable_f_spread": RELIABLE_F_SPREAD,
        "sets": report_sets(measured, predictor.spread_shape, sets if args.fusion else None),
    }
    (out / "spreads.json").write_text(without_home(json.dumps(report, indent=1) + "\n"))
    (out / "spreads.md").write_text(without_home(markdown(report)))
    reliability_figure(report, out / "reliability.png")
    print(markdown(report))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
