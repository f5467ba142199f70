"""``python -m experiments.slam``: the paper's two-step uncalibrated SLAM, end to end.

(1) calibrate the first 100 frames of a test sequence (:mod:`experiments.slam.methods`), (2) run
pycolmap on the whole sequence with that calibration (:mod:`experiments.slam.colmap`), (3) score
the trajectory against the ground truth with evo (:mod:`experiments.slam.evaluate`). Writes
``results.json``, ``table.md`` and top-view trajectory figures to the output directory.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import multiprocessing
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

from experiments.calibration.report import experiment_parser, json_ready, write_outputs
from experiments.slam import colmap, evaluate, figures, methods, sequence

DEFAULT_OUT = Path(__file__).resolve().parent / "results"
# A scene of the test split (jaxcal.data.streets.SPLIT_SEEDS: test 0-99), never trained on and
# not among the test scenes the calibration experiment uses (0-49): its drive turns at
# intersections three times in 400 m (frames 104-112, 220-231, 288-306), the first one 104 m in.
TEST_SCENE_SEED = 82
TARGET_RATIO = 1.10


@dataclasses.dataclass(frozen=True)
class SlamConfig:
    """Everything that defines a run of the experiment."""

    seed: int = TEST_SCENE_SEED
    n_frames: int = 400
    calib_frames: int = 100
    runs: int = 5
    hw: tuple[int, int] = (188, 621)  # half KITTI: the frames COLMAP and the calibration see
    lam: float = -0.39  # the paper's KITTI test camera
    motion: str = "drive"
    speed_mps: float = 10.0  # 1 m a frame at 10 Hz
    methods: tuple[str, ...] = methods.METHODS
    min_registered: float = evaluate.MIN_REGISTERED
    colmap: colmap.ColmapOptions = colmap.ColmapOptions()
    checkpoints: tuple[str, ...] = ()
    kitti: str | None = None  # KITTI Raw root: run the real test drive instead
    kitti_scale: float = 0.5


def quick(config: SlamConfig) -> SlamConfig:
    """60 frames and one run: every step, in minutes. The drive goes twice as fast (2 m a frame)
    so that its 120 m reach the first intersection: a straight drive cannot be aligned."""
    options = dataclasses.replace(config.colmap, max_features=1024, overlap=6)
    return dataclasses.replace(
        config, n_frames=60, calib_frames=60, runs=1, speed_mps=20.0, colmap=options
    )


def check_config(config: SlamConfig) -> SlamConfig:
    if config.n_frames < 10 and not (config.kitti and config.n_frames == 0):
        raise ValueError(f"n_frames must be at least 10 (0: all of KITTI), got {config.n_frames}")
    if not 1 <= config.calib_frames:
        raise ValueError(f"calib_frames must be positive, got {config.calib_frames}")
    if config.runs < 1:
        raise ValueError(f"runs must be positive, got {config.runs}")
    if not -1.0 <= config.lam <= 0.0:
        raise ValueError(f"lam must be in the paper's range [-1, 0], got {config.lam}")
    if not config.speed_mps > 0:
        raise ValueError(f"speed_mps must be positive, got {config.speed_mps}")
    if not 0.0 < config.min_registered <= 1.0:
        raise ValueError(f"min_registered must be in (0, 1], got {config.min_registered}")
    unknown = [m for m in config.methods if m not in methods.METHODS]
    if unknown or not config.methods:
        raise ValueError(f"methods must be some of {list(methods.METHODS)}, got {config.methods}")
    return config


# ---- the steps ---------------------------------------------------------------------------------


def load_sequence(config: SlamConfig, renderer=None) -> sequence.Sequence:
    if config.kitti:
        frames = config.n_frames or None
        return sequence.kitti_sequence(config.kitti, frames, scale=config.kitti_scale)
    return sequence.rendered_sequence(
        config.seed,
        config.n_frames,
        hw=config.hw,
        lam=config.lam,
        motion=config.motion,
        speed_mps=config.speed_mps,
        renderer=renderer,
    )


def _networks(config: SlamConfig) -> dict:
    from experiments.calibration.networks import load_networks

    if not set(methods.NETWORK_METHODS) & set(config.methods):
        return {}
    return load_networks(config.checkpoints)


def _children_cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _track(iterable, total: int, description: str):
    from rich.progress import track

    return track(iterable, total=total, description=description, transient=True)


def run_mapping_jobs(jobs: list[dict], workers: int) -> list[dict]:
    """:func:`colmap.mapping_job` on every job, ``workers`` processes side by side (``spawn``:
    the parent holds JAX's threads, which must not be forked)."""
    if workers <= 1:
        return [colmap.mapping_job(job) for job in _track(jobs, len(jobs), "mapping")]
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = [pool.submit(colmap.mapping_job, job) for job in jobs]
        done = concurrent.futures.as_completed(futures)
        for _ in _track(done, len(futures), "mapping"):
            pass
        return [future.result() for future in futures]


def clear_work(work: Path) -> None:
    """Remove what an earlier run left in ``work`` (frames, databases, models): COLMAP would
    otherwise add to them."""
    for path in [work / "images", work / "sparse"]:
        shutil.rmtree(path, ignore_errors=True)
    for path in work.glob("*.db*"):
        path.unlink()


def reconstruct(seq: sequence.Sequence, rows: list[methods.Method], config: SlamConfig, work: Path):
    """Step (2) for every available row: ``({key: [mapping runs]}, {key: verification},
    database summary, timings)``."""
    options = config.colmap
    clear_work(work)
    image_dir = work / "images"
    names = colmap.write_frames(seq.frames, image_dir)
    guess = methods.division_spec(methods.default_guess(seq.hw), seq.hw, refine=True)
    shared = work / "shared.db"
    database = colmap.build_database(image_dir, names, shared, seq.hw, guess, options)
    verification, jobs = {}, []
    started = time.perf_counter()
    for row in rows:
        if row.spec is None:
            continue
        db_path = work / f"{row.key}.db"
        verification[row.key] = colmap.verify_for_method(shared, db_path, seq.hw, row.spec, options)
        for run in range(config.runs):
            jobs.append(
                {
                    "method": row.key,
                    "run": run,
                    "db_path": str(db_path),
                    "shared_db": str(shared),
                    "hw": tuple(seq.hw),
                    "image_dir": str(image_dir),
                    "out_dir": str(work / "sparse" / f"{row.key}_{run}"),
                    "spec": row.spec,
                    "seed": run,
                    "options": options,
                }
            )
    verified = time.perf_counter()
    results = run_mapping_jobs(jobs, options.workers)
    runs: dict[str, list] = {}
    for result in results:
        runs.setdefault(result.pop("method"), []).append(result)
    timings = {
        "extract_seconds": database["extract_seconds"],
        "match_seconds": database["match_seconds"],
        "verify_seconds": verified - started,
        "mapping_seconds": time.perf_counter() - verified,
    }
    return runs, verification, database, timings


def score(seq: sequence.Sequence, rows, runs, verification, config: SlamConfig) -> dict:
    """Every row with its scored runs and summary."""
    table = {}
    for row in rows:
        scored = [
            evaluate.evaluate_run(run, seq.poses, min_registered=config.min_registered)
            for run in runs.get(row.key, [])
        ]
        table[row.key] = {
            "method": row.describe(),
            "verification": verification.get(row.key),
            "summary": evaluate.summarize(scored),
            "runs": scored,
        }
    return table


def verdict(table: dict) -> dict:
    """The issue's targets, measured: ATE(jaxcal) / ATE(ground truth) <= 1.10, and jaxcal ahead
    of COLMAP's self-calibration and of no calibration ('X' counts as infinitely bad)."""

    def ate(key):
        if key not in table or not table[key]["method"]["available"]:
            return None
        value = table[key]["summary"]["ate_rmse_median"]
        return math.inf if value is None else value

    truth = ate("ground_truth")
    out = {}
    for key in methods.NETWORK_METHODS:
        mine = ate(key)
        if mine is None:
            out[key] = {"available": False}
            continue
        ratio = None if truth in (None, math.inf) or mine == math.inf else mine / truth
        beats = {}
        for other in methods.PEER_METHODS:
            theirs = ate(other)
            beats[other] = None if theirs is None else bool(mine < theirs)
        out[key] = {
            "available": True,
            "ratio_to_ground_truth": ratio,
            "ratio_target_met": None if ratio is None else bool(ratio <= TARGET_RATIO),
            "ahead_of": beats,
        }
    return out


def _calibration_text(row: dict) -> str:
    calibration = row["method"]["calibration"]
    if calibration is None:
        return "-"
    lam = calibration.get("lam")
    text = f"f {calibration['f']:.3f}, lam " + ("-" if lam is None else f"{lam:+.3f}")
    return text + f", c ({calibration['cx']:.3f}, {calibration['cy']:.3f})"


def _refined_text(row: dict, hw) -> str:
    run = figures._median_run(row)
    if run is None or run["camera_params"] is None or len(run["camera_params"]) != 4:
        return ""
    f_px, cx_px, cy_px, k = run["camera_params"]
    text = f" -> f {f_px / hw[1]:.3f}, lam {k:+.3f}"
    if row["method"]["principal_point_refined"]:
        text += f", c ({cx_px / hw[1]:.3f}, {cy_px / hw[0]:.3f})"
    return text


def markdown_table(results: dict) -> str:
    hw = results["sequence"]["hw"]
    n = results["sequence"]["frames"]
    truth = results["methods"].get("ground_truth", {}).get("summary", {}).get("ate_rmse_median")
    lines = [
        f"| Method | Calibration (normalized) | ATE RMSE (m), median of {results['config']['runs']}"
        f" | ATE / ground truth | Runs ok | Registered frames (of {n}) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for row in results["methods"].values():
        label = row["method"]["label"]
        if not row["method"]["available"]:
            lines.append(f"| {label} | unavailable: {row['method']['note']} | - | - | - | - |")
            continue
        summary = row["summary"]
        ate = summary["ate_rmse_median"]
        ratio = "-" if ate is None or not truth else f"{ate / truth:.2f}"
        calibration = _calibration_text(row)
        if row["method"]["refined_by_colmap"]:
            calibration += _refined_text(row, hw)
        lines.append(
            f"| {label} | {calibration} | {'X' if ate is None else f'{ate:.3f}'} | {ratio} | "
            f"{summary['succeeded']}/{summary['runs']} | {summary['registered_median']:.0f} |"
        )
    return "\n".join(lines) + "\n"


def run(
    config: SlamConfig, out: Path, argv: list[str], *, work: Path | None = None, renderer=None
) -> dict:
    """The whole experiment; writes ``results.json``, ``table.md`` and the figures to ``out``."""
    config = check_config(config)
    out.mkdir(parents=True, exist_ok=True)
    started, load = time.perf_counter(), os.getloadavg()
    seq = load_sequence(config, renderer)
    sequence.check_alignable(seq.poses, seq.name)
    loaded = time.perf_counter()
    rows = methods.build_methods(
        seq, _networks(config), min(config.calib_frames, len(seq.frames)), config.methods
    )
    calibrated = time.perf_counter()
    temporary = work is None
    work = Path(tempfile.mkdtemp(prefix="jaxcal-slam-")) if temporary else work
    work.mkdir(parents=True, exist_ok=True)
    try:
        runs, verification, database, timings = reconstruct(seq, rows, config, work)
    finally:
        if temporary:
            shutil.rmtree(work, ignore_errors=True)
    table = score(seq, rows, runs, verification, config)
    results = {
        "version": 1,
        "command": "python -m experiments.slam " + " ".join(argv),
        "config": dataclasses.asdict(config),
        "sequence": {"name": seq.name, **seq.info, "true_camera": methods._fields(seq.camera)},
        "database": database,
        "methods": table,
        "verdict": verdict(table),
        "ground_truth_poses": seq.poses,
        "timings": {
            "sequence_seconds": loaded - started,
            "calibration_seconds": calibrated - loaded,
            **timings,
            "total_seconds": time.perf_counter() - started,
            "process_cpu_seconds": time.process_time(),
            "children_cpu_seconds": _children_cpu_seconds(),
            "load_average_start": list(load),
            "load_average_end": list(os.getloadavg()),
            "cpu_count": os.cpu_count(),
        },
    }
    results = json_ready(results)
    results["figures"] = [
        figures.trajectories(results, out / "trajectories.png"),
        figures.overlay(results, out / "trajectories_overlay.png"),
    ]
    write_outputs(out, results, markdown_table(results))
    return results


def parse_args(argv):
    parser = experiment_parser(
        "python -m experiments.slam",
        "Uncalibrated SLAM, two steps: calibrate the first frames with jaxcal, run pycolmap "
        "with that calibration fixed, ATE against the ground truth (table, figures, "
        "results.json).",
        out=DEFAULT_OUT,
        quick="60 frames, one run",
        kitti="KITTI Raw root: run the real test drive 2011_10_03_drive_0027 (extract layout, "
        "OXTS poses)",
    )
    parser.add_argument("--kitti-scale", type=float, default=None, help="KITTI frame scale (0.5)")
    parser.add_argument("--frames", type=int, default=None, help="frames (400; KITTI 0 = all)")
    parser.add_argument("--runs", type=int, default=None, help="mapping runs per method (5)")
    parser.add_argument("--seed", type=int, default=None, help="scene seed (test split)")
    parser.add_argument("--lam", type=float, default=None, help="true distortion (-0.39)")
    parser.add_argument("--speed", type=float, default=None, help="driving speed, m/s (10)")
    parser.add_argument("--hw", type=int, nargs=2, default=None, metavar=("H", "W"))
    parser.add_argument("--methods", nargs="+", default=None, choices=methods.METHODS)
    parser.add_argument("--features", type=int, default=None, help="SIFT features per frame")
    parser.add_argument("--overlap", type=int, default=None, help="sequential matching overlap")
    parser.add_argument("--workers", type=int, default=None, help="mapping jobs in parallel (2)")
    parser.add_argument("--work", type=Path, default=None, help="keep COLMAP's files here")
    parser.add_argument("--verbose", action="store_true", help="COLMAP's log on stderr")
    return parser.parse_args(argv)


def config_from_args(args) -> SlamConfig:
    config = SlamConfig(checkpoints=tuple(args.checkpoint), kitti=args.kitti)
    if args.quick:
        config = quick(config)
    updates = {
        "n_frames": args.frames,
        "runs": args.runs,
        "seed": args.seed,
        "lam": args.lam,
        "speed_mps": args.speed,
        "hw": None if args.hw is None else tuple(args.hw),
        "methods": None if args.methods is None else tuple(args.methods),
        "kitti_scale": args.kitti_scale,
    }
    config = dataclasses.replace(config, **{k: v for k, v in updates.items() if v is not None})
    colmap_updates = {
        "max_features": args.features,
        "overlap": args.overlap,
        "workers": args.workers,
        "verbose": args.verbose or None,
    }
    options = dataclasses.replace(
        config.colmap, **{k: v for k, v in colmap_updates.items() if v is not None}
    )
    return dataclasses.replace(config, colmap=options)


def print_summary(results: dict) -> None:
    print(markdown_table(results), end="")
    for key, verdict_row in results["verdict"].items():
        if not verdict_row["available"]:
            continue
        ratio = verdict_row["ratio_to_ground_truth"]
        ahead = ", ".join(f"{k}: {v}" for k, v in verdict_row["ahead_of"].items())
        ratio_text = "n/a" if ratio is None else f"{ratio:.3f}"
        print(
            f"{key}: ATE / ground truth = {ratio_text} (target <= {TARGET_RATIO}); ahead: {ahead}"
        )
    t = results["timings"]
    print(
        f"{t['total_seconds']:.0f} s (sequence {t['sequence_seconds']:.0f}, calibration "
        f"{t['calibration_seconds']:.0f}, features {t['extract_seconds']:.0f}, matching "
        f"{t['match_seconds']:.0f}, verification {t['verify_seconds']:.0f}, mapping "
        f"{t['mapping_seconds']:.0f}); load average {t['load_average_start'][0]:.1f} -> "
        f"{t['load_average_end'][0]:.1f} on {t['cpu_count']} cores"
    )


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:
        config = check_config(config_from_args(args))
        results = run(config, args.out, argv, work=args.work)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print_summary(results)
    print(f"wrote {', '.join(results['figures'])}, table.md and results.json to {args.out}")
    return 0
