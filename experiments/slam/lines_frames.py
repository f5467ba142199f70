"""``python -m experiments.slam.lines_frames``: how many frames the pooled plumb lines need.

``python -m jaxcal.calibrate`` takes a sequence's distortion and principal point from one
plumb-line fit to the curves of its frames pooled
(:func:`jaxcal.calibration.lines.estimate_lambda_frames`) when they hold enough straight curves,
and keeps the network's per-frame median otherwise. This measures where "enough" lies: on the
drives of :mod:`experiments.slam.video_calibration` (the same scenes and cameras for the same
``--seed``), the fit to ``k`` frames spread evenly over the first ``--frames`` against DeepSup's
median over the same ``k`` frames, for ``k`` in ``--counts``. Errors as there: the distortion in
image units (``lam / f^2``, relative; it does not depend on ``f``) and the principal point's
offset in pixels. Writes ``results.json`` and ``table.md`` to ``--out``.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from experiments.calibration.report import compute_and_publish
from experiments.slam import methods, video_calibration
from jaxcal.geometry.camera import Camera

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "lines_frames"
DEFAULT_COUNTS = (1, 2, 4, 8, 16, 32, 100)
ERRORS = ("lam_image", "c_px")


def evenly_spaced(n: int, k: int) -> np.ndarray:
    """``k`` indices spread evenly over ``range(n)``, the first and the last included."""
    if not 1 <= k <= n:
        raise ValueError(f"cannot take {k} of {n} frames")
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(int))


def _errors(camera: Camera, truth: Camera, hw) -> dict:
    errors = video_calibration.calibration_errors(methods._fields(camera), truth, hw)
    return {name: abs(errors[name]) for name in ERRORS}


def drive_rows(network, seq, frames: int, counts) -> list[dict]:
    """Per frame count: the pooled fit's curves and errors, and the network median's errors."""
    from jaxcal.calibration.lines import estimate_lambda_frames

    used = seq.frames[:frames]
    rows_all, _ = methods.network_predictions(network, used, len(used))
    out = []
    for k in counts:
        index = evenly_spaced(len(used), min(k, len(used)))
        median = Camera(*np.median(rows_all[index], axis=0))
        row = {"frames": len(index), "network": _errors(median, seq.camera, seq.hw)}
        try:
            fit = estimate_lambda_frames(used[index], f=seq.camera.f)
        except ValueError as error:
            row |= {"n_curves": 0, "lines": None, "note": str(error)}
        else:
            lines = Camera(seq.camera.f, fit["cx"], fit["cy"], fit["lam"])
            row |= {"n_curves": fit["n_curves"], "lines": _errors(lines, seq.camera, seq.hw)}
        out.append(row)
    return out


def summarize(drives: list[dict], counts) -> list[dict]:
    """Per frame count, over the drives: median curves and errors, and how often the lines win."""
    summary = []
    for i, k in enumerate(counts):
        rows = [d["rows"][i] for d in drives]
        read = [r for r in rows if r["lines"] is not None]
        entry = {"frames": k, "drives": len(rows), "read": len(read)}
        entry["median_curves"] = float(np.median([r["n_curves"] for r in rows]))
        for name in ERRORS:
            network = [r["network"][name] for r in rows]
            entry[f"network_{name}"] = float(np.median(network))
            lines = [r["lines"][name] for r in read]
            entry[f"lines_{name}"] = float(np.median(lines)) if read else None
            wins = sum(r["lines"][name] < r["network"][name] for r in read)
            entry[f"lines_closer_{name}"] = int(wins)
        summary.append(entry)
    return summary


def markdown_table(results: dict) -> str:
    lines = [
        f"Plumb lines pooled over k of the first {results['config']['frames']} frames of "
        f"{len(results['drives'])} drives, against DeepSup's median over the same k frames; "
        "medians over the drives (lam / f^2 relative, c in pixels); 'closer': drives where the "
        "lines beat the network.",
        "",
        "| k | curves | lines read | lam / f^2: lines, network, closer | c (px): lines, network, "
        "closer |",
        "| --- | --- | --- | --- | --- |",
    ]
    for s in results["summary"]:
        cells = []
        for name, digits in (("lam_image", 3), ("c_px", 1)):
            value = s[f"lines_{name}"]
            shown = "n/a" if value is None else f"{value:.{digits}f}"
            cells.append(
                f"{shown}, {s[f'network_{name}']:.{digits}f}, "
                f"{s[f'lines_closer_{name}']}/{s['read']}"
            )
        lines.append(
            f"| {s['frames']} | {s['median_curves']:.0f} | {s['read']}/{s['drives']} | "
            + " | ".join(cells)
            + " |"
        )
    lines += ["", "| drive | k | curves | lam / f^2: lines, network | c (px): lines, network |"]
    lines.append("| --- | --- | --- | --- | --- |")
    for drive in results["drives"]:
        for row in drive["rows"]:
            n = row["network"]
            if row["lines"] is None:
                lam, c = f"n/a, {n['lam_image']:.3f}", f"n/a, {n['c_px']:.1f}"
            else:
                line = row["lines"]
                lam = f"{line['lam_image']:.3f}, {n['lam_image']:.3f}"
                c = f"{line['c_px']:.1f}, {n['c_px']:.1f}"
            lines.append(f"| {drive['name']} | {row['frames']} | {row['n_curves']} | {lam} | {c} |")
    return "\n".join(lines) + "\n"


def evaluate(config: video_calibration.VideoConfig, counts, *, renderer=None) -> dict:
    if not counts or min(counts) < 1:
        raise ValueError(f"--counts must be positive frame counts, got {list(counts)}")
    started = time.perf_counter()
    network = video_calibration.deepsup_network(config)
    drives = []
    for seq in video_calibration.sequences(config, renderer):
        rows = drive_rows(network, seq, config.frames, counts)
        drives.append({"name": seq.name, "true_camera": methods._fields(seq.camera), "rows": rows})
    return {
        "checkpoint": network.checkpoint,
        "config": dataclasses.asdict(config),
        "counts": list(counts),
        "drives": drives,
        "summary": summarize(drives, counts),
        "seconds": time.perf_counter() - started,
    }


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = video_calibration.drives_parser(
        "python -m experiments.slam.lines_frames",
        "How many frames (straight curves) plumb lines pooled over a video need to read its "
        "distortion and principal point better than the network's median.",
        out=DEFAULT_OUT,
        quick="one drive besides the SLAM one, 30 frames, counts 1 and 30",
        drives=7,
        frames="the frames the subsets come from",
    )
    parser.add_argument("--counts", type=int, nargs="+", default=list(DEFAULT_COUNTS))
    args = parser.parse_args(argv)
    config = video_calibration.parsed_config(parser, args)
    counts = (1, 30) if args.quick else tuple(args.counts)
    return compute_and_publish(
        args.out, parser.prog, argv, lambda: evaluate(config, counts), markdown_table
    )


if __name__ == "__main__":
    sys.exit(main())
