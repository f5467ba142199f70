"""``python -m experiments.calibration``: single-image calibration accuracy (the paper's Fig. 7).

DeepSup, MultiTask and the hand-crafted baseline on the synthetic test set (and on KITTI's test
drive with ``--kitti DIR``): relative errors of ``lam, f, cx, cy`` per image, their CDFs
(``cdf_<test set>.png``), and the median and 90th percentile per parameter per method
(``table.md``, ``results.json``).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path

from experiments.calibration import data, figures, methods, metrics
from experiments.calibration.networks import load_networks
from experiments.calibration.report import experiment_parser, json_ready, write_outputs
from jaxcal.scenes import VIEWPOINTS

DEFAULT_OUT = Path(__file__).resolve().parent / "results"


@dataclasses.dataclass(frozen=True)
class CalibrationConfig:
    """Everything that defines a run. The synthetic set has ``n_scenes * views_per_scene *
    variants`` images (500 by default)."""

    n_scenes: int = 50
    views_per_scene: int = 2
    variants: int = 5
    out_hw: tuple[int, int] = (320, 960)  # the synthesized images (the paper's network input)
    source_hw: tuple[int, int] = (375, 1242)  # the rendered test views they are made from
    source_focal: float | None = None  # their focal length (None: KITTI-like, 0.58)
    source_render_scale: int = 1  # rendered this much larger, area-averaged down
    focal_range: tuple[float, float] | None = None  # the cameras' f (None: the paper's range)
    seed: int = 0
    split: str = "test"  # the street scenes of the synthetic set ("train": scenes trained on)
    viewpoint: str = "drive"  # its views: a dash camera's, or "handheld" (jaxcal.scenes)
    methods: tuple[str, ...] = methods.METHODS
    checkpoints: tuple[str, ...] = ()
    mirror: bool = False  # average each network prediction with the mirrored image's
    cache_dir: str | None = None  # streets pool (None: the training cache, $JAXCAL_CACHE/streets)
    synthetic: bool = True
    kitti: str | None = None
    photos: str | None = None  # a calibrated folder (python -m experiments.calibration.middlebury)
    kitti_every: int = 10
    kitti_max_frames: int | None = None
    batch: int = 8


def quick(config: CalibrationConfig) -> CalibrationConfig:
    """32 small synthetic images: every step in a minute or two."""
    return dataclasses.replace(
        config,
        n_scenes=8,
        views_per_scene=1,
        variants=4,
        out_hw=(160, 480),
        source_hw=(188, 621),
        kitti_max_frames=config.kitti_max_frames or 32,
    )


def check_config(config: CalibrationConfig) -> CalibrationConfig:
    for name in ("n_scenes", "views_per_scene", "variants", "kitti_every", "batch"):
        if getattr(config, name) < 1:
            raise ValueError(f"{name} must be positive, got {getattr(config, name)}")
    unknown = [m for m in config.methods if m not in methods.METHODS]
    if unknown or not config.methods:
        raise ValueError(f"methods must be some of {list(methods.METHODS)}, got {config.methods}")
    if config.source_focal is not None and not config.source_focal > 0:
        raise ValueError(f"source_focal must be positive, got {config.source_focal}")
    from jaxcal.geometry.warp import check_positive_int

    check_positive_int(config.source_render_scale, "source_render_scale")
    if config.focal_range is not None and not 0 < config.focal_range[0] < config.focal_range[1]:
        raise ValueError(f"focal_range must be 0 < low < high, got {config.focal_range}")
    if not (config.synthetic or config.kitti or config.photos):
        raise ValueError(
            "nothing to evaluate: the synthetic set is off and no --kitti DIR or --photos DIR given"
        )
    return config


def evaluate(test_set: data.TestSet, networks, config: CalibrationConfig) -> dict:
    """Every method on one test set: availability, per-image errors, summary."""
    rows, done = {}, {}
    for key in config.methods:
        predicted = methods.predict(
            key, networks, test_set.images, batch=config.batch, earlier=done
        )
        done[key] = predicted
        row = {
            "label": methods.LABELS[key],
            "available": predicted["available"],
            "note": predicted["note"],
            "seconds": predicted["seconds"],
        }
        if predicted["available"]:
            per_image = metrics.errors(predicted["predictions"], test_set.labels)
            row["summary"] = metrics.summarize(per_image)
            row["f_bias_by_band"] = metrics.focal_bias_by_band(
                predicted["predictions"], test_set.labels
            )
            row["errors"] = {k: v.tolist() for k, v in per_image.items()}
            row["predictions"] = predicted["predictions"].tolist()
        rows[key] = row
    return {
        "name": test_set.name,
        **test_set.info,
        "images": len(test_set.labels),
        "labels": test_set.labels.tolist(),
        "methods": rows,
    }


def _cell(row: dict, name: str) -> str:
    entry = row["summary"][name]
    fmt = lambda v: "fail" if v is None else f"{v:.3f}"  # noqa: E731
    return f"{fmt(entry['p50'])} / {fmt(entry['p90'])}"


def _band(entry: dict) -> str:
    if entry["high"] is None:
        return f"f >= {entry['low']:g}"
    return f"f {entry['low']:g}-{entry['high']:g}"


def _bias_table(rows) -> list[str]:
    """Median signed relative error of ``f`` per band of the true ``f`` (n images), per method."""
    rows = [row for row in rows if row["available"]]
    if not rows:
        return []
    bands = rows[0]["f_bias_by_band"]
    header = "| Signed f error, median | " + " | ".join(f"{_band(b)} ({b['n']})" for b in bands)
    lines = [header + " |", "| --- |" + " --- |" * len(bands)]
    for row in rows:
        cells = [
            "n/a" if b["median"] is None else f"{b['median']:+.3f}" for b in row["f_bias_by_band"]
        ]
        lines.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    return lines


def markdown_table(results: dict) -> str:
    """Per test set: median / 90th percentile of each error, per method."""
    parts = []
    for test_set in results["test_sets"].values():
        parts.append(f"### {test_set['name']} ({test_set['images']} images)\n")
        header = "| Method | lam | f | cx | cy | abs. lam error | lam / f^2 | f, lam missing |"
        parts += [header, "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for row in test_set["methods"].values():
            if not row["available"]:
                parts.append(f"| {row['label']} | unavailable: {row['note']} | | | | | | |")
                continue
            missing = row["summary"]["f"]["failures"], row["summary"]["lam"]["failures"]
            cells = " | ".join(_cell(row, n) for n in metrics.REPORTED)
            parts.append(f"| {row['label']} | {cells} | {missing[0]}, {missing[1]} |")
        parts += ["", *_bias_table(test_set["methods"].values()), ""]
    note = (
        "Relative errors |p - p_true| / |p_true|, median / 90th percentile; 'fail' where that "
        "percentile falls on images the method could not estimate; 'abs. lam error' is "
        "|lam - lam_true|; 'lam / f^2' is the relative error of the distortion in image units "
        "(what the pixels show, apart from the focal length). The signed f error "
        "(f - f_true) / f_true per band of the true f shows the pull towards the middle of the "
        "training range: positive reads long."
    )
    return "\n".join(parts) + "\n" + note + "\n"


def run(config: CalibrationConfig, out: Path, argv: list[str], *, synthetic_source=None) -> dict:
    """The whole experiment; writes the CDF figures, ``table.md`` and ``results.json``."""
    from jaxcal.training.train import streets_cache_dir

    config = check_config(config)
    started, load = time.perf_counter(), os.getloadavg()
    networks = load_networks(config.checkpoints, mirror=config.mirror)
    test_sets, timings = {}, {}
    if config.synthetic:
        t0 = time.perf_counter()
        synthetic = data.synthetic_test_set(
            n_scenes=config.n_scenes,
            views_per_scene=config.views_per_scene,
            variants=config.variants,
            out_hw=config.out_hw,
            source_hw=config.source_hw,
            source_focal=config.source_focal,
            source_render_scale=config.source_render_scale,
            focal_range=config.focal_range,
            seed=config.seed,
            split=config.split,
            viewpoint=config.viewpoint,
            cache_dir=config.cache_dir or str(streets_cache_dir()),
            source=synthetic_source,
        )
        timings["synthetic_data_seconds"] = time.perf_counter() - t0
        test_sets["synthetic"] = evaluate(synthetic, networks, config)
    if config.kitti:
        kitti = data.kitti_test_set(
            config.kitti, every=config.kitti_every, max_frames=config.kitti_max_frames
        )
        test_sets["kitti"] = evaluate(kitti, networks, config)
    if config.photos:
        test_sets["photos"] = evaluate(data.photos_test_set(config.photos), networks, config)
    results = {
        "version": 1,
        "command": "python -m experiments.calibration " + " ".join(argv),
        "config": dataclasses.asdict(config),
        "networks": {k: n.describe() for k, n in networks.items()},
        "test_sets": test_sets,
        "timings": timings
        | {
            "total_seconds": time.perf_counter() - started,
            "load_average_start": list(load),
            "load_average_end": list(os.getloadavg()),
            "cpu_count": os.cpu_count(),
        },
    }
    results = json_ready(results)
    results["figures"] = [
        figures.cdfs(
            test_set, f"{test_set['name']}: CDF of relative errors", out / f"cdf_{key}.png"
        )
        for key, test_set in results["test_sets"].items()
    ]
    write_outputs(out, results, markdown_table(results))
    return results


def parse_args(argv):
    from jaxcal.data.streets import SPLIT_SEEDS

    parser = experiment_parser(
        "python -m experiments.calibration",
        "Calibration accuracy of DeepSup, MultiTask and the hand-crafted baseline: CDFs of "
        "relative errors, median and 90th percentile (figures, table.md, results.json).",
        out=DEFAULT_OUT,
        quick="32 small synthetic images",
        kitti="KITTI Raw root: also evaluate on 2011_10_03_drive_0027 (extract layout)",
    )
    parser.add_argument("--kitti-every", type=int, default=None, help="every N-th frame (10)")
    parser.add_argument("--kitti-max-frames", type=int, default=None)
    parser.add_argument(
        "--photos", default=None, metavar="DIR",
        help="also evaluate on a calibrated folder of photographs "
        "(python -m experiments.calibration.middlebury writes one)",
    )  # fmt: skip
    parser.add_argument("--no-synthetic", action="store_true", help="KITTI / photos only")
    parser.add_argument("--scenes", type=int, default=None, help="scenes of --split (50)")
    parser.add_argument("--views", type=int, default=None, help="views per scene (2)")
    parser.add_argument("--variants", type=int, default=None, help="cameras per view (5)")
    parser.add_argument("--seed", type=int, default=None, help="synthesis seed (0)")
    parser.add_argument(
        "--split", default=None, choices=tuple(SPLIT_SEEDS),
        help="street scenes of the synthetic set (test); train: the first training scenes, "
        "to measure the gap to scenes never seen",
    )  # fmt: skip
    parser.add_argument(
        "--viewpoint", default=None, choices=VIEWPOINTS,
        help="the synthetic set's views: a dash camera's (drive) or hand-held ones (any "
        "heading, tilted)",
    )  # fmt: skip
    parser.add_argument(
        "--source-hw", type=int, nargs=2, default=None, metavar=("H", "W"),
        help="rendered test views (375 1242)",
    )  # fmt: skip
    parser.add_argument(
        "--source-focal", type=float, default=None,
        help="their normalized focal length (KITTI-like 0.58); 0.35 is the cpu preset's",
    )  # fmt: skip
    parser.add_argument(
        "--source-render-scale", type=int, default=None, metavar="S",
        help="render the test views S times larger and area-average down (1)",
    )  # fmt: skip
    parser.add_argument(
        "--focal-range", type=float, nargs=2, default=None, metavar=("LOW", "HIGH"),
        help="draw the test cameras' f from [LOW, HIGH] (the paper's 0.6 1.8)",
    )  # fmt: skip
    parser.add_argument("--methods", nargs="+", default=None, choices=methods.METHODS)
    parser.add_argument(
        "--mirror", action="store_true", default=None,
        help="average each network prediction with the mirrored image's",
    )  # fmt: skip
    parser.add_argument("--cache", default=None, metavar="DIR", help="streets pool cache")
    return parser.parse_args(argv)


def config_from_args(args) -> CalibrationConfig:
    config = CalibrationConfig(
        checkpoints=tuple(args.checkpoint),
        kitti=args.kitti,
        photos=args.photos,
        synthetic=not args.no_synthetic,
    )
    if args.quick:
        config = quick(config)
    updates = {
        "kitti_every": args.kitti_every,
        "kitti_max_frames": args.kitti_max_frames,
        "n_scenes": args.scenes,
        "views_per_scene": args.views,
        "variants": args.variants,
        "seed": args.seed,
        "split": args.split,
        "viewpoint": args.viewpoint,
        "source_hw": None if args.source_hw is None else tuple(args.source_hw),
        "source_focal": args.source_focal,
        "source_render_scale": args.source_render_scale,
        "focal_range": None if args.focal_range is None else tuple(args.focal_range),
        "methods": None if args.methods is None else tuple(args.methods),
        "cache_dir": args.cache,
        "mirror": args.mirror,
    }
    return dataclasses.replace(config, **{k: v for k, v in updates.items() if v is not None})


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:
        results = run(config_from_args(args), args.out, argv)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(markdown_table(results), end="")
    seconds = results["timings"]["total_seconds"]
    print(
        f"wrote {', '.join(results['figures'])}, table.md and results.json to {args.out} "
        f"in {seconds:.0f} s"
    )
    return 0
