"""``python -m experiments.slam.refine``: the camera ``python -m jaxcal.calibrate --refine``
prints, held fixed for mapping, on drives the other experiments never used.

Each drive is a test-split scene (never trained on) that none of the SLAM experiment, the
calibration experiment (scenes 0-49) or ``video_calibration`` and ``lines_frames`` (their
``--seed 0`` draws) used, rendered as the SLAM drive is (1 m a frame, 10 Hz, half KITTI's size)
through a camera drawn from ``video_calibration``'s dash-cam ranges (seeded). The drives with
turns are the first :data:`TURN_DRIVES` such scenes whose first ``--frames`` frames turn; the
forward-only drives the first :data:`FORWARD_DRIVES` that do not turn at all.

Per drive: the frames written as PNGs, ``python -m jaxcal.calibrate FOLDER --sequence
--refine`` run on them end to end (timed), and per-parameter errors of its single-frame and
printed cameras against the truth. On a drive with turns, pycolmap maps the frames (features
and sequential matches once; verification per camera; one mapping run, seed 0) with each of:
the printed camera fixed, the single-frame camera fixed, the true camera fixed, and COLMAP's
self-calibration from its default guess (refining ``f`` and ``k``, the principal point at the
centre); ATE with evo as in ``experiments.slam``. Forward-only drives cannot be aligned
(their centres lie on a line) and are judged by the verdict and the parameter errors.
Writes ``results.json`` and ``table.md`` to ``--out``.
"""

from __future__ import annotations

import concurrent.futures
import json
import multiprocessing
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments.calibration.report import write_outputs
from experiments.slam import colmap, evaluate, methods, sequence, video_calibration
from jaxcal.geometry.camera import Camera

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "refine"
TURN_DRIVES = 5
FORWARD_DRIVES = 2
FIRST_SEED = 50  # the test split's scenes 0-49 are the calibration experiment's
CAMERA_SEED = 39  # draws the drives' cameras
ROWS = ("refined", "single_frame", "ground_truth", "colmap_selfcal")
LABELS = {
    "refined": "calibrate --refine, fixed",
    "single_frame": "single-frame estimate, fixed",
    "ground_truth": "ground truth, fixed",
    "colmap_selfcal": "COLMAP self-calibration (default guess)",
}


def used_seeds() -> set[int]:
    """Test-split scenes another experiment rendered."""
    from experiments.slam import run as slam

    drawn = [video_calibration.drive_seeds(n, 0) for n in (6, 7, 12)]
    return set(range(FIRST_SEED)) | {slam.TEST_SCENE_SEED} | {s for d in drawn for s in d}


def turn_deg(seed: int, n_frames: int) -> float:
    """How much the drive of scene ``seed`` turns over its first ``n_frames`` frames (poses
    only, nothing rendered): ``render_sequence``'s own route."""
    from jaxcal.scenes import sequences

    options = sequences._options({})
    scene = sequences.scene_of(seed, options.scene_config)
    rng = np.random.default_rng(np.random.Philox(key=[int(seed), 0x5E0]))
    poses, _ = sequences.camera_poses(scene, n_frames, "drive", rng, options)
    return sequence.heading_change_deg(poses)


def choose_drives(n_frames: int) -> tuple[list[int], list[int]]:
    """``(scenes that turn, scenes that do not)``: the first of each beyond :func:`used_seeds`."""
    from jaxcal.data.streets import SPLIT_SEEDS

    turning, straight, used = [], [], used_seeds()
    for seed in range(FIRST_SEED, SPLIT_SEEDS["test"][1]):
        if seed in used:
            continue
        turns = turn_deg(seed, n_frames)
        if turns > 30 and len(turning) < TURN_DRIVES:
            turning.append(seed)
        elif turns < 1 and len(straight) < FORWARD_DRIVES:
            straight.append(seed)
    return turning, straight


def run_calibrate(seq: sequence.Sequence, work: Path) -> dict:
    """``python -m jaxcal.calibrate FOLDER --sequence --refine --json`` on the drive's frames:
    its JSON aggregate and the wall seconds it took."""
    from jaxcal.calibration import calibrate

    folder = work / "frames"
    colmap.write_frames(seq.frames, folder)
    out = work / "calibration.json"
    started = time.perf_counter()
    status = calibrate.main([str(folder), "--sequence", "--refine", "--json", str(out)])
    seconds = time.perf_counter() - started
    if status != 0:
        raise ValueError(f"calibrate failed on {seq.name} (exit {status})")
    return {"aggregate": json.loads(out.read_text())["aggregate"], "seconds": seconds}


def camera_of(fields: dict) -> Camera:
    return Camera(*(float(fields[n]) for n in ("f", "cx", "cy", "lam")))


def errors(camera: Camera, truth: Camera, hw) -> dict:
    """Per-parameter errors: ``f`` relative, ``cx``/``cy`` in pixels, ``lam`` absolute and the
    distortion in image units ``lam / f^2`` relative."""
    fields = methods._fields(camera)
    base = video_calibration.calibration_errors(fields, truth, hw)
    return {
        "f_rel": base["f_signed"],
        "cx_px": base["cx_px"],
        "cy_px": base["cy_px"],
        "lam": fields["lam"] - float(truth.lam),
        "lam_image_rel": base["lam_image"],
    }


def mapping_job(job: dict) -> dict:
    """Verification with the job's camera and one mapping run (a worker's entry point)."""
    verification = colmap.verify_for_method(
        Path(job["shared_db"]), Path(job["db_path"]), job["hw"], job["spec"], job["options"]
    )
    result = colmap.map_sequence(
        Path(job["db_path"]), Path(job["image_dir"]), Path(job["out_dir"]), job["spec"], 0,
        job["options"],
    )  # fmt: skip
    return {"row": job["row"], "verification": verification} | result


def map_rows(seq: sequence.Sequence, cameras: dict, work: Path, options, *, selfcal=True):
    """Every row's mapping run scored with evo: ``{row: scored run}``."""
    image_dir = work / "frames"
    names = colmap.frame_names(len(seq.frames))
    guess = methods.division_spec(methods.default_guess(seq.hw), seq.hw, refine=True)
    shared = work / "shared.db"
    colmap.build_database(image_dir, names, shared, seq.hw, guess, options)
    specs = {row: methods.division_spec(camera, seq.hw) for row, camera in cameras.items()}
    if selfcal:
        specs["colmap_selfcal"] = guess
    jobs = [
        {
            "row": row, "spec": spec, "shared_db": str(shared), "db_path": str(work / f"{row}.db"),
            "hw": tuple(seq.hw), "image_dir": str(image_dir), "out_dir": str(work / row),
            "options": options,
        }
        for row, spec in specs.items()
    ]  # fmt: skip
    context = multiprocessing.get_context("spawn")  # the parent holds JAX's threads
    with concurrent.futures.ProcessPoolExecutor(options.workers, mp_context=context) as pool:
        results = list(pool.map(mapping_job, jobs))
    scored = {}
    for result in results:
        run = evaluate.evaluate_run(result, seq.poses, min_registered=evaluate.MIN_REGISTERED)
        run.pop("aligned", None)
        scored[result["row"]] = run | {"verification": result["verification"]}
    return scored


def evaluate_drive(seq: sequence.Sequence, *, map_it: bool, options, rows=ROWS) -> dict:
    with tempfile.TemporaryDirectory(prefix="refine-") as temporary:
        work = Path(temporary)
        calibration = run_calibrate(seq, work)
        refinement = calibration["aggregate"]["refinement"]
        cameras = {
            "refined": camera_of(calibration["aggregate"]),
            "single_frame": camera_of(refinement["initial"]),
            "ground_truth": seq.camera,
        }
        drive = {
            "name": seq.name,
            "sequence": seq.info,
            "true_camera": methods._fields(seq.camera),
            "calibrate_seconds": calibration["seconds"],
            "refinement": refinement,
            "errors": {row: errors(c, seq.camera, seq.hw) for row, c in cameras.items()},
        }
        drifted = refinement["provenance"].get("drifted_camera")
        if drifted is not None:
            drive["errors"]["drifted"] = errors(camera_of(drifted), seq.camera, seq.hw)
        if map_it:
            started = time.perf_counter()
            mapped = {row: camera for row, camera in cameras.items() if row in rows}
            drive["runs"] = map_rows(seq, mapped, work, options, selfcal="colmap_selfcal" in rows)
            drive["mapping_seconds"] = time.perf_counter() - started
            selfcal = drive["runs"].get("colmap_selfcal", {}).get("camera_params")
            if selfcal is not None:
                camera = Camera.from_colmap(selfcal, seq.hw)
                drive["errors"]["colmap_selfcal"] = errors(camera, seq.camera, seq.hw)
        return drive


def ate_of(drive: dict, row: str) -> float | None:
    run = drive["runs"].get(row)
    return None if run is None or run["failed"] else run["ate"]["rmse"]


def summarize(drives: list[dict]) -> dict:
    turning = [d for d in drives if "runs" in d]
    ratios = {
        row: [
            (ate_of(d, row) or float("inf")) / ate_of(d, "ground_truth")
            for d in turning
            if ate_of(d, "ground_truth") and row in d["runs"]
        ]
        for row in ROWS
    }
    ahead = [
        (ate_of(d, "refined") or float("inf")) < (ate_of(d, "colmap_selfcal") or float("inf"))
        for d in turning
    ]
    forward = [d for d in drives if "runs" not in d]
    return {
        "median_ratio": {row: float(np.median(v)) if v else None for row, v in ratios.items()},
        "ratios": ratios,
        "refined_ahead_of_colmap_selfcal": ahead,
        "forward_degenerate": [
            d["refinement"]["degeneracy"]["verdict"] == "degenerate" for d in forward
        ],
        "forward_kept_single_frame": [d["refinement"]["method"] == "single_frame" for d in forward],
        "calibrate_seconds": [d["calibrate_seconds"] for d in drives],
    }


def _fmt(value, spec=".3f") -> str:
    return "X" if value is None else format(value, spec)


def markdown_table(results: dict) -> str:
    lines = [
        "| drive | turns (deg) | verdict | row | ATE (m) | / ground truth | f err | cx, cy (px) "
        "| lam/f^2 err |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for d in results["drives"]:
        verdict = d["refinement"]["degeneracy"]["verdict"]
        turns = f"{d['sequence']['heading_change_deg']:.0f}"
        truth = ate_of(d, "ground_truth") if "runs" in d else None
        for row in ROWS + ("drifted",):
            e = d["errors"].get(row)
            if e is None and row not in d.get("runs", {}):
                continue
            ate = ate_of(d, row) if "runs" in d and row in d["runs"] else None
            ratio = None if ate is None or not truth else ate / truth
            label = LABELS.get(row, "bundle adjustment's drifted camera (not printed)")
            errs = (
                ("-", "-", "-") if e is None
                else (f"{e['f_rel']:+.3f}", f"{e['cx_px']:+.1f}, {e['cy_px']:+.1f}",
                      f"{e['lam_image_rel']:.3f}")
            )  # fmt: skip
            mapped = row in d.get("runs", {})
            ate_text, ratio_text = (_fmt(ate), _fmt(ratio, ".2f")) if mapped else ("-", "-")
            lines.append(
                f"| {d['name']} | {turns} | {verdict} | {label} | {ate_text} | {ratio_text} | "
                f"{' | '.join(errs)} |"
            )
    s = results["summary"]
    lines += [
        "",
        "Median ATE / ground truth over the drives with turns: "
        + ", ".join(f"{LABELS[r]} {_fmt(v, '.2f')}" for r, v in s["median_ratio"].items()),
        "calibrate --refine ahead of COLMAP's self-calibration: "
        f"{s['refined_ahead_of_colmap_selfcal']}",
        f"forward-only drives: degenerate {s['forward_degenerate']}, single-frame camera kept "
        f"{s['forward_kept_single_frame']}",
        "calibrate --refine end to end (s): "
        + ", ".join(f"{v:.0f}" for v in s["calibrate_seconds"]),
    ]
    return "\n".join(lines) + "\n"


def merge(directories: list[Path], out: Path) -> int:
    """The drives of several runs' ``results.json`` (by scene seed) in one set of outputs."""
    runs = [json.loads((d / "results.json").read_text()) for d in directories]
    drives = {d["sequence"]["seed"]: d for run in runs for d in run["drives"]}
    ordered = [drives[s] for s in sorted(drives, key=lambda s: ("runs" not in drives[s], s))]
    results = {
        "command": " ; ".join(run["command"] for run in runs),
        "frames": runs[0]["frames"], "hw": runs[0]["hw"], "drives": ordered,
        "summary": summarize(ordered), "seconds": [run["seconds"] for run in runs],
    }  # fmt: skip
    write_outputs(out, results, markdown_table(results))
    print(markdown_table(results))
    return 0


def main(argv: list[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m experiments.slam.refine", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--hw", type=int, nargs=2, default=(188, 621))
    parser.add_argument("--only", type=int, nargs="+", metavar="SEED", help="these drives only")
    parser.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS), help="mapped rows")
    parser.add_argument(
        "--merge", type=Path, nargs="+", metavar="DIR", help="merge the results.json of runs"
    )
    args = parser.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.out)
    options = colmap.ColmapOptions()
    turning, straight = choose_drives(args.frames)
    cameras = video_calibration.draw_cameras(len(turning) + len(straight), CAMERA_SEED)
    started, drives = time.perf_counter(), []
    for seed, camera in zip(turning + straight, cameras, strict=True):
        if args.only and seed not in args.only:
            continue
        t = time.perf_counter()
        seq = sequence.rendered_sequence(
            seed, args.frames, hw=tuple(args.hw), lam=float(camera.lam), camera=camera
        )
        render_seconds = time.perf_counter() - t
        drive = evaluate_drive(seq, map_it=seed in turning, options=options, rows=args.rows)
        drive["render_seconds"] = render_seconds
        drives.append(drive)
        print(f"{seq.name}: done in {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
        results = {
            "command": "python -m experiments.slam.refine " + " ".join(argv or sys.argv[1:]),
            "frames": args.frames, "hw": list(args.hw), "drives": drives,
            "summary": summarize(drives), "seconds": time.perf_counter() - started,
        }  # fmt: skip
        write_outputs(
            args.out, results, markdown_table(results)
        )  # after each drive: partial results
    print(markdown_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
