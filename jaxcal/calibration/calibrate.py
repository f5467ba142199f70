"""``python -m jaxcal.calibrate``: calibrate photos, folders and videos from the images alone.

Inputs are image files, folders (searched recursively, in sorted order), glob patterns and
videos (read with OpenCV; ``--every N`` keeps every N-th frame, ``--max-frames`` caps a video).
Each image gets ``f, cx, cy, lam`` in jaxcal's normalized convention (DESIGN.md) and its pixel
``K``. ``--sequence`` (automatic for a video) treats the inputs as frames of one camera and
aggregates them the paper's way, the median over the first 100 frames, with the Huber
M-estimate beside it and each parameter's spread. ``--undistort DIR`` writes undistorted PNGs
(the same ``K``, or with ``--alpha`` a new ``K`` between only-valid-pixels (0) and
all-source-pixels (1)) and their calibration (``DIR/calibration.json``, ``lam = 0``).
``--export FILE`` writes OpenCV YAML, ORB-SLAM2/3 YAML or COLMAP ``cameras.txt``.

For a sequence the default method keeps the network's focal length and takes the distortion
and the principal point (the distortion centre) from one plumb-line fit to the curves of the
aggregated frames pooled (:func:`jaxcal.calibration.lines.estimate_lambda_frames`): a hundred
frames of one camera pin both far better than the network's per-frame medians do (over 26
rendered drives and two real cameras the distortion in image units was closer on 26 of the 28,
the principal point on 23; experiments/slam/README.md, "Step (1) alone"). Frames with fewer
than :data:`jaxcal.calibration.lines.MIN_POOLED_CURVES` straight curves keep the per-frame
aggregate (the reason under the aggregate's ``lines_failed``). ``--sequence-lines`` asks for the
fit with ``--method
network`` too, and makes its failure an error; ``--no-sequence-lines`` keeps the per-frame
aggregate.

The default method, ``fused``, is the network with each image's straight lines fused in
(:func:`jaxcal.calibration.fusion.fuse_with_lines`): ``lam`` with the image's plumb lines (a
weighted geometric mean, the lines weighing more the more straight curves the view has), and ``f``
replaced by two orthogonal vanishing points' where the view shows a trusted pair (both points
well off the centre and short of infinity, as a wall, board or facade seen at a slant shows them;
a street view looking down its street shows none); about 0.1 s more an image on a CPU. The
principal point stays the network's. Each image's record keeps the readings and the weight under
``fusion``. On the held-out synthetic views and on both real calibrated sets it reads the
distortion better than the network alone, and on the real sets ``f`` too
(experiments/calibration/README.md, "Network and plumb lines fused" and "The focal length from
vanishing points"); ``--method network`` is the network alone.

``--method lines`` uses the hand-crafted plumb-line estimator instead of the network: it gives
the distortion and, with ``lines+ovp``, the focal length from orthogonal vanishing points; plain
``lines`` reports ``f`` (and ``lam``, which is measured in units of ``f``) as unknown unless
``--focal`` supplies one.

Compiled programs are cached between runs (:func:`enable_compilation_cache`). Exit status: 0 on
success, 1 on an error (one line on stderr), 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from jaxcal.calibration.export import EXPORT_FORMATS
from jaxcal.calibration.inputs import DEFAULT_FPS, Source, expand_inputs, iter_frames, video_info
from jaxcal.calibration.pipeline import (
    METHODS,
    NETWORK_METHODS,
    InputError,
    lines_records,
    network_records,
    plumb_line_aggregate,
)
from jaxcal.calibration.undistortion import record_camera, write_undistorted
from jaxcal.calibration.video import cli as video_cli

# Frames shown one line each on the terminal; beyond this only the summary.
_LISTED_FRAMES = 20


# ---- the command line ---------------------------------------------------------------------


def enable_compilation_cache() -> str | None:
    """Keep XLA's compiled programs between runs (the network's compilation is most of a first
    prediction): ``$JAXCAL_COMPILATION_CACHE``, else ``~/.cache/jaxcal/xla`` (under
    ``$XDG_CACHE_HOME`` when set); an empty ``JAXCAL_COMPILATION_CACHE`` turns it off. Returns
    the folder used, or ``None``."""
    import jax

    directory = os.environ.get("JAXCAL_COMPILATION_CACHE")
    if directory is None:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
        directory = str(Path(base) / "jaxcal" / "xla")
    if not directory:
        return None
    jax.config.update("jax_compilation_cache_dir", directory)
    # Every program kept, however quick to compile: the kernels' preparation compiles in under a
    # second, and compiling it again was a second of every cold process.
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return directory


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m jaxcal.calibrate",
        description="Estimate focal length, principal point and division-model distortion "
        "from images or video, undistort them and export the calibration.",
    )
    parser.add_argument("inputs", nargs="+", help="images, folders, glob patterns or videos")
    parser.add_argument(
        "--checkpoint",
        help="training workdir, orbax checkpoint or .safetensors model (default: the shipped one)",
    )
    parser.add_argument(
        "--method",
        choices=METHODS,
        default="fused",
        help="fused (default): the network, each image's lam fused with its plumb lines and f "
        "taken from trusted orthogonal vanishing points where it has them; network: the "
        "network alone; lines, lines+ovp: the hand-crafted baseline",
    )
    parser.add_argument(
        "--no-mirror",
        dest="mirror",
        action="store_false",
        help="the network alone (default: each estimate averaged with the mirrored image's)",
    )
    parser.add_argument(
        "--focal",
        type=float,
        help="focal length f_px / W for --method lines (lines give lam only in units of f)",
    )
    parser.add_argument("--json", metavar="OUT", help="write the results as JSON ('-': stdout)")
    parser.add_argument(
        "--sequence",
        action="store_true",
        help="aggregate all inputs as one camera (automatic when an input is a video)",
    )
    parser.add_argument(
        "--sequence-frames",
        type=int,
        default=100,
        metavar="N",
        help="aggregate over the first N frames (default 100, as the paper)",
    )
    parser.add_argument(
        "--aggregate", choices=("median", "huber"), default="median", help="the aggregate"
    )
    parser.add_argument(
        "--sequence-lines",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="the sequence's distortion and principal point from plumb lines pooled over the "
        "aggregated frames (the focal length stays the frames' aggregate); on by default with "
        "--method fused, where frames with too few straight curves keep the per-frame aggregate",
    )
    parser.add_argument("--every", type=int, default=1, metavar="N", help="keep every N-th frame")
    parser.add_argument("--max-frames", type=int, metavar="N", help="at most N frames per video")
    parser.add_argument("--undistort", metavar="DIR", help="write undistorted PNGs into DIR")
    parser.add_argument(
        "--alpha",
        type=float,
        help="undistorted view: 0 only valid pixels ... 1 all source pixels (default: same K)",
    )
    parser.add_argument("--export", metavar="FILE", help="write the calibration for other tools")
    parser.add_argument(
        "--format",
        choices=EXPORT_FORMATS,
        help="export format (default: by extension, .yaml OpenCV, .txt COLMAP)",
    )
    parser.add_argument("--fps", type=float, help="frame rate for ORB-SLAM (default: the video's)")
    parser.add_argument("--batch-size", type=int, default=8, help="images per network call")
    parser.add_argument(
        "--skip-errors", action="store_true", help="skip unreadable inputs and count them"
    )
    parser.add_argument(
        "--all-frames",
        action="store_true",
        help="a sequence: every frame through the network (default: only the --sequence-frames "
        "its result is taken over)",
    )
    parser.add_argument("--quiet", action="store_true", help="the result alone, no progress bar")
    parser.add_argument(
        "--refine",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="refine the sequence's camera by pycolmap's bundle adjustment where its motion "
        "allows (jaxcal.calibration.video; default: on for 100 frames or more where pycolmap is "
        "installed)",
    )
    return parser


def _check_arguments(parser: argparse.ArgumentParser, args) -> None:
    if args.every < 1 or args.batch_size < 1 or args.sequence_frames < 1:
        parser.error("--every, --batch-size and --sequence-frames must be at least 1")
    if args.max_frames is not None and args.max_frames < 1:
        parser.error("--max-frames must be at least 1")
    if args.alpha is not None and not 0.0 <= args.alpha <= 1.0:
        parser.error(f"--alpha must be in [0, 1], got {args.alpha}")
    if args.focal is not None and not (math.isfinite(args.focal) and args.focal > 0):
        parser.error(f"--focal must be a positive f_px / W, got {args.focal}")
    if args.alpha is not None and args.undistort is None:
        parser.error("--alpha needs --undistort DIR")
    if args.sequence_lines is True and args.method not in NETWORK_METHODS:
        parser.error(
            "--sequence-lines refines the network's aggregate: it needs --method network or fused"
        )


class _Errors:
    """Collects skippable input errors (``--skip-errors``) or raises the first one."""

    def __init__(self, skip: bool):
        self.skip = skip
        self.skipped: list[dict] = []

    def __call__(self, name: str, error: InputError):
        if not self.skip:
            raise error
        self.skipped.append({"path": name, "error": str(error)})


def _progress(console, enabled: bool):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        disable=not enabled,
        transient=True,
    )


def _expected_frames(sources: list[Source], every: int, max_frames: int | None) -> int:
    total = 0
    for source in sources:
        if source.kind == "image":
            total += 1
            continue
        try:
            count, _ = video_info(source.path)
        except InputError:
            continue
        count = math.ceil(count / every) if count > 0 else 0
        total += min(count, max_frames) if max_frames is not None else count
    return total


def _describe(record: dict) -> str:
    def value(key, fmt):
        return "unknown" if record.get(key) is None else format(record[key], fmt)

    std = record.get("std") or {}

    def pm(key):
        return "" if std.get(key) is None or record.get(key) is None else f"+-{std[key]:.3f}"

    f_px = "" if record.get("f") is None else f" ({record['f'] * record['width']:.1f} px)"
    text = (
        f"f={value('f', '.4f')}{pm('f')}{f_px} cx={value('cx', '.4f')}{pm('cx')} "
        f"cy={value('cy', '.4f')}{pm('cy')} lam={value('lam', '.4f')}{pm('lam')}"
    )
    if record.get("k_diag") is not None and record.get("lam") is None:
        text += f" k_diag={record['k_diag']:.4f} (per half-diagonal; pass --focal for lam)"
    return text


def _export_cameras(records: list[dict], aggregate: dict | None):
    from jaxcal.calibration.export import camera_from_record

    chosen = [aggregate] if aggregate is not None else records
    try:
        return [camera_from_record(r, source=r.get("path", "aggregate")) for r in chosen]
    except ValueError as error:
        raise ValueError(
            f"cannot export: {error} (lines give no focal length: pass --focal F or use "
            "--method lines+ovp)"
        ) from None


def _calibrate_all(args, sources, predictor, errors, progress, *, limit=None) -> list[dict]:
    """The JSON record of every readable input frame, in order (the first ``limit`` only)."""
    frames = iter_frames(sources, every=args.every, max_frames=args.max_frames, on_error=errors)
    if predictor is not None:
        estimates = network_records(
            predictor,
            frames,
            batch_size=args.batch_size,
            on_error=errors,
            fuse=args.method == "fused",
        )
    else:
        estimates = lines_records(frames, method=args.method, focal=args.focal, on_error=errors)
    records = []
    for record in estimates:
        records.append(record)
        progress()
        if limit is not None and len(records) >= limit:
            estimates.close()  # the frames after these are never decoded
            break
    if not records:
        raise ValueError("no input could be calibrated" + _skipped_note(errors))
    return records


def _pools_lines(args) -> bool:
    """``--sequence-lines``, or by default the ``fused`` method's reading of a sequence."""
    return args.method == "fused" if args.sequence_lines is None else args.sequence_lines


def _lines_aggregate(args, sources, records: list[dict], aggregate: dict) -> dict:
    """:func:`plumb_line_aggregate` of the aggregated frames. By default (no
    ``--sequence-lines``) frames the plumb lines cannot read keep the per-frame aggregate, with
    the reason under ``lines_failed``; asked for, that is an error."""
    from jaxcal.calibration.lines import MIN_POOLED_CURVES

    frames = _aggregated_frames(args, sources, records, aggregate)
    try:
        pooled = plumb_line_aggregate(aggregate, frames)
    except ValueError as error:
        if args.sequence_lines:
            raise
        return {**aggregate, "lines_failed": str(error)}
    fit = pooled["distortion"]
    if args.sequence_lines is None and fit["n_curves"] < MIN_POOLED_CURVES:
        reason = (
            f"{fit['n_curves']} straight curves in {fit['n_frames']} frames, fewer than the "
            f"{MIN_POOLED_CURVES} the plumb lines are pooled from by default"
        )
        return {**aggregate, "lines_failed": reason}
    return pooled


def _aggregated_frames(args, sources, records: list[dict], aggregate: dict):
    """The images of the records ``aggregate`` was taken over, read again, in order."""
    wanted = {record["path"] for record in records[: aggregate["n"]]}
    frames = iter_frames(
        sources, every=args.every, max_frames=args.max_frames, on_error=_Errors(skip=True)
    )
    seen = 0
    for frame in frames:
        if frame.name in wanted:
            yield frame.image
            seen += 1
            if seen == len(wanted):
                return


def _print_summary(console, records: list[dict], aggregate: dict | None) -> None:
    for record in records[:_LISTED_FRAMES]:
        console.print(f"{record['path']}: {_describe(record)}")
    if len(records) > _LISTED_FRAMES:
        console.print(f"... {len(records) - _LISTED_FRAMES} more (see --json)")
    if aggregate is not None:
        console.print(f"sequence ({aggregate_sources(aggregate)}): {_describe(aggregate)}")
        alternative = {**aggregate["alternative"], "width": aggregate["width"]}
        console.print(f"  {alternative['method']}: {_describe(alternative)}")
        spread = ", ".join(f"{k} {v['mad']:.3g}" for k, v in aggregate["spread"].items())
        console.print(f"  spread over the frames (robust std): {spread}")
        if "distortion" in aggregate:
            fit, network = aggregate["distortion"], aggregate["distortion"]["network"]
            console.print(
                f"  lam and c from plumb lines: {fit['n_curves']} straight curves in "
                f"{fit['n_frames']} frames, {fit['residual_px']:.2g} px rms (the network's: "
                f"lam {network['lam']:+.3f}, c ({network['cx']:.3f}, {network['cy']:.3f}))"
            )
        if "lines_failed" in aggregate:
            console.print(f"  lam and c per frame: no plumb-line fit ({aggregate['lines_failed']})")


def aggregate_sources(aggregate: dict) -> str:
    """What each number of a sequence's aggregate comes from, in words."""
    how = f"{aggregate['method']} of {aggregate['n']} frames"
    if "distortion" not in aggregate:
        return f"each the per-frame {how}"
    fit = aggregate["distortion"]
    return (
        f"f the per-frame {how}; lam, cx, cy one plumb-line fit to {fit['n_curves']} curves "
        f"pooled over {fit['n_frames']} frames"
    )


def _print_result(console, records: list[dict], aggregate: dict | None) -> None:
    """The result alone (``--quiet``): the sequence's line, else one line per image."""
    if aggregate is not None:
        console.print(_describe(aggregate))
        return
    for record in records:
        console.print(f"{record['path']}: {_describe(record)}")


def focal_edge_note(records: list[dict], aggregate: dict | None, focal_range) -> str | None:
    """One line where the network's ``f`` (the sequence's, else each image's) lies at an end of
    the focal lengths it was trained on (:func:`jaxcal.calibration.inference.focal_edge`), ``None``
    else."""
    from jaxcal.calibration.inference import focal_edge

    chosen = [aggregate] if aggregate is not None else records
    edges = [focal_edge(r["f"], focal_range) for r in chosen if r.get("f") is not None]
    counts = {edge: edges.count(edge) for edge in ("wide", "narrow") if edge in edges}
    if not counts:
        return None
    edge = max(counts, key=counts.get)
    low, high = focal_range
    if aggregate is not None:
        subject = f"the sequence's f {aggregate['f']:.3f} is"
    else:
        subject = f"{counts[edge]} of {len(records)} image(s) read f"
    beyond, bound = ("wider", "upper") if edge == "wide" else ("narrower", "lower")
    return (
        f"note: {subject} at the {edge} end of the cameras this network was trained on "
        f"(f {low:.2f} to {high:.2f}); a {beyond} lens reads about as {edge}, so take f as an "
        f"{bound} bound"
    )


def _export(args, sources, records, aggregate, console) -> None:
    from jaxcal.calibration.export import export_calibration, export_format

    fps = args.fps or _video_fps(sources, args.every) or DEFAULT_FPS
    fmt = export_format(args.export, args.format)
    max_error = export_calibration(
        args.export, _export_cameras(records, aggregate), fmt=fmt, fps=fps
    )
    how = "exact" if fmt == "colmap" else f"fitted, worst error {max_error:.3g} px"
    console.print(f"wrote {args.export} ({fmt}: {how})")


def _undistort_all(args, sources, records, aggregate, checkpoint, progress) -> int:
    """Second pass over the inputs: each calibrated frame undistorted with the aggregate (a
    sequence) or its own estimate."""
    by_name = {r["path"]: r for r in records}
    fixed = record_camera(aggregate) if aggregate is not None else None

    def cameras_of(frame):
        if fixed is not None:  # a sequence: every frame, calibrated or not, takes its camera
            return fixed
        if frame.name not in by_name:  # skipped in the first pass
            return None
        return record_camera(by_name[frame.name])

    frames = iter_frames(
        sources, every=args.every, max_frames=args.max_frames, on_error=_Errors(skip=True)
    )
    return write_undistorted(
        frames,
        cameras_of,
        Path(args.undistort),
        alpha=args.alpha,
        checkpoint=checkpoint,
        progress=progress,
    )


def run(args) -> int:
    from rich.console import Console

    from jaxcal.calibration.export import calibration_document, dumps_document, export_format
    from jaxcal.calibration.inference import aggregate_records
    from jaxcal.validation import write_text_atomic

    text_console = Console(stderr=args.json == "-", highlight=False, soft_wrap=True)
    status_console = Console(stderr=True, highlight=False, soft_wrap=True)
    if args.export:
        export_format(args.export, args.format)  # an unknown format fails before the work
    for line in check_outputs(args):
        status_console.print(line)
    sources = expand_inputs(args.inputs)
    errors = _Errors(args.skip_errors)
    enable_compilation_cache()
    predictor = None
    if args.method in NETWORK_METHODS:
        from jaxcal.calibration.inference import load_predictor

        predictor = load_predictor(args.checkpoint, mirror=args.mirror)
    checkpoint = predictor.checkpoint if predictor is not None else None
    mirror_averaged = predictor.mirror if predictor is not None else None
    total = _expected_frames(sources, args.every, args.max_frames)
    show_progress = not args.quiet and total > 1
    sequence = args.sequence or any(s.kind == "video" for s in sources)
    # A sequence's result is set by its first frames: only those go through the network.
    limit = args.sequence_frames if sequence and not args.all_frames else None
    calibrated = total if limit is None else min(total, limit)
    with _progress(status_console, show_progress) as bar:
        task = bar.add_task("calibrating", total=calibrated or None)
        records = _calibrate_all(
            args, sources, predictor, errors, lambda: bar.advance(task), limit=limit
        )
    aggregate = None
    if sequence:
        aggregate = aggregate_records(records, first=args.sequence_frames, method=args.aggregate)
        if _pools_lines(args):
            aggregate = _lines_aggregate(args, sources, records, aggregate)
    elif args.sequence_lines:
        raise ValueError("--sequence-lines needs a sequence: pass --sequence or a video")
    refinement = None
    if video_cli.refines(args.refine, len(records), aggregate is not None):
        again = dict(every=args.every, max_frames=args.max_frames, on_error=_Errors(skip=True))
        with _progress(status_console, not args.quiet) as bar:
            aggregate, refinement = video_cli.refine_aggregate(
                aggregate,
                iter_frames(sources, **again),
                progress=video_cli.rich_progress(bar),
            )
        for warning in refinement.warnings:
            status_console.print(f"warning: {warning}")
    document = calibration_document(
        records, checkpoint=checkpoint, method=args.method, mirror_averaged=mirror_averaged,
        aggregate=aggregate, skipped=errors.skipped,
    )  # fmt: skip
    # The result is on the terminal before any file is written: a failed write loses no work.
    if args.quiet:
        _print_result(text_console, records, aggregate)
    else:
        _print_summary(text_console, records, aggregate)
        if refinement is not None:
            video_cli.print_refinement(text_console, refinement)
    if args.json == "-":
        sys.stdout.write(dumps_document(document))
    elif args.json:
        write_text_atomic(args.json, dumps_document(document))
    if args.export:
        _export(args, sources, records, aggregate, text_console)
        if refinement is not None:
            video_cli.annotate_export(args.export, refinement)
    if args.undistort:
        with _progress(status_console, show_progress) as bar:
            task = bar.add_task("undistorting", total=total if aggregate else len(records))
            written = _undistort_all(
                args, sources, records, aggregate, checkpoint, lambda: bar.advance(task)
            )
        text_console.print(f"wrote {written} undistorted images to {args.undistort}")
    refined_f = refinement is not None and refinement.method == "bundle_adjusted"
    note = (
        None
        if predictor is None or refined_f  # the bundle adjustment's f is not the network's
        else focal_edge_note(records, aggregate, predictor.trained_focal_range)
    )
    if note:
        status_console.print(note)
    for line in warning_lines(records, aggregate):
        status_console.print(line)
    if errors.skipped:
        status_console.print(
            f"skipped {len(errors.skipped)} unreadable input(s){_skipped_note(errors)}"
        )
    return 0


def check_outputs(args) -> list[str]:
    """Check every output path before the work (:mod:`jaxcal.validation`): each file's folder
    exists or is created, is writable, and the name is not a folder; ``--undistort`` is a folder
    or can be made one. Returns a line for each folder created; ``ValueError`` naming the
    option and path otherwise."""
    from jaxcal.validation import check_output_dir, check_output_file

    created = []
    if args.json and args.json != "-":
        created.append(check_output_file(args.json, "--json"))
    if args.export:
        created.append(check_output_file(args.export, "--export"))
    if args.undistort:
        created.append(check_output_dir(args.undistort, "--undistort"))
    return [line for line in created if line]


def warning_lines(records: list[dict], aggregate: dict | None) -> list[str]:
    """One line per image whose record carries ``warnings`` (at most :data:`_LISTED_FRAMES`,
    then a count); for a sequence, only the frames its aggregate was taken over."""
    used = records[: aggregate["n"]] if aggregate is not None else records
    warned = [r for r in used if r.get("warnings")]
    lines = [f"warning: {r['path']}: {'; '.join(r['warnings'])}" for r in warned[:_LISTED_FRAMES]]
    if len(warned) > _LISTED_FRAMES:
        lines.append(f"warning: {len(warned) - _LISTED_FRAMES} more frames warned (see --json)")
    return lines


def _skipped_note(errors: _Errors) -> str:
    if not errors.skipped:
        return ""
    return f"; first: {errors.skipped[0]['error']}"


def _video_fps(sources: list[Source], every: int) -> float | None:
    for source in sources:
        if source.kind == "video":
            try:
                _, fps = video_info(source.path)
            except InputError:
                continue
            if fps > 0:
                return fps / every
    return None


def main(argv: list[str] | None = None) -> int:
    from jaxcal import allocator

    allocator.tune()  # before the first computation: XLA's buffers (jaxcal.allocator)
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_arguments(parser, args)
    try:
        return run(args)
    except ValueError as error:
        message = str(error).strip().splitlines()
        print(f"{parser.prog}: error: {message[0] if message else error}", file=sys.stderr)
        return 1
    except OSError as error:  # a file system failure outside the checked writes
        where = f"{error.filename}: " if error.filename else ""
        print(f"{parser.prog}: error: {where}{error.strerror or error}", file=sys.stderr)
        return 1
