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
import dataclasses
import glob
import math
import os
import sys
from pathlib import Path

import numpy as np

from jaxcal.calibration.export import EXPORT_FORMATS
from jaxcal.calibration.pipeline import (
    METHODS,
    NETWORK_METHODS,
    Frame,
    InputError,
    lines_records,
    network_records,
    plumb_line_aggregate,
)
from jaxcal.calibration.video import cli as video_cli

IMAGE_SUFFIXES = frozenset(
    {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pbm", ".jp2"}
)
VIDEO_SUFFIXES = frozenset(
    {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv", ".ts"}
)
DEFAULT_FPS = 30.0
# Frames shown one line each on the terminal; beyond this only the summary.
_LISTED_FRAMES = 20


@dataclasses.dataclass(frozen=True)
class Source:
    path: Path
    kind: str  # "image" | "video"


# ---- inputs ---------------------------------------------------------------------------------


def _source(path: Path) -> Source:
    return Source(path, "video" if path.suffix.lower() in VIDEO_SUFFIXES else "image")


def expand_inputs(arguments: list[str]) -> list[Source]:
    """Files, folders (recursive, sorted; images only) and glob patterns -> sources in order.

    Raises ``ValueError`` for a path that does not exist, a folder without images or a pattern
    that matches no file."""
    sources = []
    for argument in arguments:
        path = Path(argument)
        if path.is_dir():
            files = sorted(
                p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
            )
            if not files:
                known = " ".join(sorted(IMAGE_SUFFIXES))
                raise ValueError(f"{argument}: folder holds no images ({known})")
            sources += [Source(p, "image") for p in files]
        elif path.exists():
            sources.append(_source(path))
        elif glob.has_magic(argument):
            matches = sorted(Path(p) for p in glob.glob(argument, recursive=True))
            files = [p for p in matches if p.is_file()]
            if not files:
                raise ValueError(f"{argument}: no file matches")
            sources += [_source(p) for p in files]
        else:
            raise ValueError(f"{argument}: no such file or folder")
    return sources


def read_image(path: Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB (grey expanded, 16-bit reduced to 8 bits); ``InputError`` naming
    the file if it cannot be decoded or is cut short (:func:`jaxcal.data.images.read_image`)."""
    from jaxcal.data.images import read_image as decode

    try:
        return decode(path)
    except ValueError as error:
        raise InputError(str(error)) from None


def open_video(path: Path):
    """An open ``cv2.VideoCapture`` of ``path``; ``InputError`` naming it otherwise."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        capture.release()
        raise InputError(f"{path}: cannot open as a video")
    return capture


def video_frames(path: Path, *, every: int = 1, max_frames: int | None = None):
    """``(index, image RGB)`` of every ``every``-th frame, at most ``max_frames`` of them."""
    import cv2

    capture = open_video(path)
    try:
        index = taken = 0
        while max_frames is None or taken < max_frames:
            if not capture.grab():
                break
            if index % every == 0:
                ok, image = capture.retrieve()
                if not ok or image is None:
                    raise InputError(f"{path}: cannot decode frame {index}")
                taken += 1
                yield index, cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
            index += 1
        reported = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        capture.release()
    if taken == 0:
        raise InputError(f"{path}: video holds no frames (empty, truncated or corrupt)")
    if max_frames is None or taken < max_frames:
        check_video_length(path, index, reported)


# Containers estimate their frame count from the duration; a few frames short is not a cut.
VIDEO_COUNT_SLACK = 0.02


def check_video_length(path: Path, decoded: int, reported: int) -> None:
    """``InputError`` if a video read to its end decoded clearly fewer frames than its container
    says it holds: the file was cut short (OpenCV stops at the cut without an error)."""
    if reported > 0 and decoded < reported * (1.0 - VIDEO_COUNT_SLACK) - 1:
        raise InputError(
            f"{path}: video ends after {decoded} of the {reported} frames its container lists "
            "(truncated or corrupt)"
        )


def video_info(path: Path) -> tuple[int, float]:
    """``(frame count, frames per second)`` as the container reports them (0 if unknown)."""
    import cv2

    capture = open_video(path)
    try:
        return int(capture.get(cv2.CAP_PROP_FRAME_COUNT)), float(capture.get(cv2.CAP_PROP_FPS))
    finally:
        capture.release()


def iter_frames(sources: list[Source], *, every: int, max_frames: int | None, on_error):
    """Every frame of ``sources`` in order. An unreadable source goes to ``on_error(name,
    error)``, which re-raises or records it (then the rest of that source is skipped)."""
    for source in sources:
        try:
            if source.kind == "image":
                yield Frame(str(source.path), read_image(source.path))
                continue
            for index, image in video_frames(source.path, every=every, max_frames=max_frames):
                yield Frame(f"{source.path}#frame={index}", image)
        except InputError as error:
            on_error(str(source.path), error)


# ---- estimators -------------------------------------------------------------------------


def record_camera(record: dict):
    """``(Camera, hw)`` that undistorts as ``record`` says: its own camera, or for plumb lines
    without a focal length, one built from ``k_diag`` (the undistorted image needs no ``f``)."""
    from jaxcal.calibration.export import camera_from_record
    from jaxcal.calibration.lines import camera_for_undistortion

    hw = (int(record["height"]), int(record["width"]))
    if record.get("f") is None or record.get("lam") is None:
        if record.get("k_diag") is None:
            raise ValueError(f"{record.get('path', 'aggregate')}: no distortion estimate")
        return camera_for_undistortion(record, hw), hw
    return camera_from_record(record, source=record.get("path", "aggregate"))


# ---- undistortion -------------------------------------------------------------------------


def undistorted_camera(camera, hw: tuple[int, int], alpha: float | None):
    """The pinhole camera (``lam = 0``) of the undistorted image, at the same size ``hw``.

    ``alpha=None`` keeps ``K``. Otherwise, as OpenCV's ``getOptimalNewCameraMatrix`` but with
    square pixels: the image border is undistorted, ``alpha = 0`` zooms so that every output
    pixel is valid (the largest axis-aligned rectangle inside the undistorted border), ``alpha =
    1`` so that every source pixel is kept (its bounding box), in between interpolates."""
    from jaxcal.geometry.camera import Camera

    f, cx, cy = (float(v) for v in (camera.f, camera.cx, camera.cy))
    if alpha is None:
        return Camera(f, cx, cy, 0.0)
    sides = _undistorted_border(camera, hw)
    every = np.concatenate(list(sides.values()))
    outer = np.concatenate([every.min(0), every.max(0)])
    inner = np.array(
        [
            sides["left"][:, 0].max(),
            sides["top"][:, 1].max(),
            sides["right"][:, 0].min(),
            sides["bottom"][:, 1].min(),
        ]
    )
    # Pixel edges span W and H pixels: the rectangles are widened by half a pixel each side.
    height, width = hw
    extent = np.array([width, height], np.float64)

    def zoom(rect, pick):
        size = rect[2:] - rect[:2] + 1.0
        return pick(size / extent), 0.5 * (rect[:2] + rect[2:])

    scale_in, centre_in = zoom(inner, np.min)
    scale_out, centre_out = zoom(outer, np.max)
    scale = (1.0 - alpha) * scale_in + alpha * scale_out
    centre = (1.0 - alpha) * centre_in + alpha * centre_out
    f_px, cx_px, cy_px = camera.pixel_params(hw)
    # Output pixel x' looks along the ray of camera pixel c + scale (x' - c').
    new_f_px = float(f_px) / scale
    new_c = (extent - 1.0) / 2.0 - (centre - np.array([float(cx_px), float(cy_px)])) / scale
    return Camera(new_f_px / width, new_c[0] / width, new_c[1] / height, 0.0)


def _undistorted_border(camera, hw, count: int = 64) -> dict[str, np.ndarray]:
    """The image border's pixels, undistorted into the pinhole pixels of ``camera``'s ``K``:
    ``{"top", "bottom", "left", "right"}`` each ``(n, 2)``; points beyond a barrel pole (whose
    rays point behind the camera) are left out."""
    from jaxcal.geometry.distortion import undistort_with_valid

    height, width = hw
    xs = np.linspace(0.0, width - 1.0, count)
    ys = np.linspace(0.0, height - 1.0, count)
    sides = {
        "top": np.stack([xs, np.zeros(count)], 1),
        "bottom": np.stack([xs, np.full(count, height - 1.0)], 1),
        "left": np.stack([np.zeros(count), ys], 1),
        "right": np.stack([np.full(count, width - 1.0), ys], 1),
    }
    result = {}
    for name, pixels in sides.items():
        s_d = camera.pixel_to_normalized(pixels.astype(np.float32), hw)
        s_u, valid = undistort_with_valid(s_d, camera.lam)
        undistorted = np.asarray(camera.normalized_to_pixel(s_u, hw), np.float64)
        result[name] = undistorted[np.asarray(valid)]
        if not len(result[name]):
            raise ValueError(
                f"lam = {float(camera.lam):.3g} puts the whole {name} border "
                "beyond the distortion's pole: no undistorted view to fit"
            )
    return result


def undistort_to(image, camera, new_camera):
    """Undistort ``image`` (``camera``'s view) into the pinhole ``new_camera`` at the same size.

    Pure ``jnp``: output pixel -> ray of ``new_camera`` -> the same ray in ``camera``'s pinhole
    pixels -> distorted pixel (closed form) -> bilinear sample. Returns ``(image float32,
    valid)``."""
    import jax.numpy as jnp

    from jaxcal.geometry.warp import bilinear_sample

    hw = image.shape[:2]
    ys, xs = jnp.meshgrid(jnp.arange(hw[0]), jnp.arange(hw[1]), indexing="ij")
    out_xy = jnp.stack([xs, ys], -1).astype(jnp.float32)
    rays = new_camera.pixel_to_normalized(out_xy, hw)
    pinhole_xy = camera.normalized_to_pixel(rays, hw)
    source_xy, root_valid = camera.distort_pixels(pinhole_xy, hw)
    values, inside = bilinear_sample(image, source_xy)
    valid = root_valid & inside
    return jnp.where(valid[..., None], values, 0.0), valid


def _undistorted_name(frame: Frame, taken: set[str]) -> str:
    source, _, index = frame.name.partition("#frame=")
    stem = Path(source).stem + (f"_{int(index):06d}" if index else "")
    name, n = f"{stem}.png", 1
    while name in taken:
        name, n = f"{stem}_{n}.png", n + 1
    taken.add(name)
    return name


def write_undistorted(frames, cameras_of, directory: Path, *, alpha, checkpoint, progress):
    """Undistort every frame into ``directory`` as PNG; write ``calibration.json`` with the new
    (pinhole) calibration of each. ``cameras_of(frame)`` gives ``(Camera, hw)`` or ``None`` to
    skip the frame."""
    import jax

    from jaxcal.calibration.export import calibration_document, camera_record, write_json
    from jaxcal.data.images import write_png
    from jaxcal.geometry.warp import undistort_image

    directory.mkdir(parents=True, exist_ok=True)
    same_K = jax.jit(undistort_image)
    new_K = jax.jit(undistort_to)
    records, taken = [], set()
    for frame in frames:
        found = cameras_of(frame)
        if found is None:
            continue
        camera, hw = found
        new_camera = undistorted_camera(camera, hw, alpha)
        if alpha is None:
            image, _ = same_K(frame.image, camera)
        else:
            image, _ = new_K(frame.image, camera, new_camera)
        pixels = np.clip(np.round(np.asarray(image) * 255.0), 0, 255).astype(np.uint8)
        name = _undistorted_name(frame, taken)
        write_png(directory / name, pixels)  # atomic: a killed run leaves no half image
        records.append({"path": name, **camera_record(hw, new_camera, source=frame.name)})
        progress()
    document = calibration_document(records, checkpoint=checkpoint, method="undistorted")
    write_json(directory / "calibration.json", document)
    return len(records)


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
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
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
                records,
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
