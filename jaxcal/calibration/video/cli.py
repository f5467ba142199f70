"""``python -m jaxcal.calibrate --refine``: a sequence's aggregate refined by
:func:`jaxcal.calibration.video.calibrate_video`, printed, and carried into the JSON and the
exports.

The aggregate (the single-frame estimate: the network's ``f``, the plumb lines' ``lam`` and
principal point) becomes the refined camera (``f``, ``cx``, ``cy``, ``lam``, ``K``); what it was
and how the refinement went is kept under ``aggregate["refinement"]`` (:meth:`VideoCalibration.
to_dict`). ``--refine`` is the default for a sequence of at least :data:`AUTO_REFINE_FRAMES`
frames where pycolmap is installed.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

# The paper's single-frame estimate is a median over 100 frames; a sequence that long is also
# one the bundle adjustment reconstructs in a few minutes on two cores.
AUTO_REFINE_FRAMES = 100


def refines(asked: bool | None, n_frames: int, is_sequence: bool) -> bool:
    """``--refine`` / ``--no-refine`` as asked, else on for a sequence of at least
    :data:`AUTO_REFINE_FRAMES` frames where pycolmap is installed."""
    if asked is not None:
        if asked and not is_sequence:
            raise ValueError("--refine calibrates a sequence: pass a video or --sequence")
        return asked
    installed = importlib.util.find_spec("pycolmap") is not None
    return is_sequence and installed and n_frames >= AUTO_REFINE_FRAMES


def rich_progress(bar):
    """A ``progress(description, total) -> advance(n)`` of
    :func:`jaxcal.calibration.video.calibrate_video`
    on a ``rich.progress.Progress``: a bar per stage."""

    def stage(description: str, total: int | None):
        task = bar.add_task(description, total=total)
        return lambda n=1: bar.advance(task, n)

    return stage


def refine_aggregate(aggregate: dict, frames, *, progress=None) -> tuple[dict, object]:
    """``aggregate`` with the camera :func:`jaxcal.calibration.video.calibrate_video` gives
    ``frames`` (:class:`jaxcal.calibration.pipeline.Frame` s in order), started from it, and the
    :class:`VideoCalibration`. Every frame read goes to the bundle adjustment, not only the
    first ones the network saw: a turn late in the video is what fixes ``f``."""
    from jaxcal.calibration.export import camera_record
    from jaxcal.calibration.video.calibration import calibrate_video, check_one_camera
    from jaxcal.geometry.camera import Camera

    if aggregate.get("f") is None or aggregate.get("lam") is None:
        raise ValueError("--refine starts from a full camera: this method gives no f or lam")
    frames = list(frames)
    names = [frame.name for frame in frames]
    check_one_camera([Path(name) for name in names if "#frame=" not in name])
    initial = Camera(*(float(aggregate[n]) for n in ("f", "cx", "cy", "lam")))
    result = calibrate_video(
        [frame.image for frame in frames], names=names, initial=initial, progress=progress
    )
    refined = camera_record(result.hw, result.camera)
    method = aggregate["method"]
    if result.method == "bundle_adjusted":
        method += ", refined by bundle adjustment"
    out = {**aggregate, **refined, "method": method, "refinement": result.to_dict()}
    if result.method == "bundle_adjusted" and "std" in aggregate:
        # What the bundle adjustment refined carries its covariance's std, the rest the frames'.
        out["std"] = {n: result.std.get(n) or aggregate["std"][n] for n in aggregate["std"]}
        if "interval90" in aggregate:
            # The covariance's errors are Gaussian: the 90 % half-width is 1.645 std.
            out["interval90"] = {
                n: GAUSSIAN_90 * result.std[n] if result.std.get(n) else aggregate["interval90"][n]
                for n in aggregate["interval90"]
            }
    return out, result


GAUSSIAN_90 = 1.6449  # the 95th percentile of the unit normal


def _value(value, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def print_refinement(console, result) -> None:
    """The single-frame and the refined camera side by side, the standard deviations, the
    reprojection error, the registered frames and the degeneracy verdict."""
    from rich.table import Table

    table = Table(title=f"video calibration ({result.method.replace('_', '-')})")
    for column in ("", "single-frame", "refined", "std (BA covariance)"):
        table.add_column(column, justify="right")
    for name in ("f", "cx", "cy", "lam"):
        initial, final = float(getattr(result.initial, name)), float(getattr(result.camera, name))
        table.add_row(name, f"{initial:.4f}", f"{final:.4f}", _value(result.std[name], ".2g"))
    console.print(table)
    degeneracy = result.degeneracy
    console.print(
        f"  {result.registered_frames} of {result.frames_used} frames registered, reprojection "
        f"error {_value(result.reprojection_error_px, '.3f')} px; motion: "
        f"{degeneracy['verdict']} ({degeneracy.get('informative_windows', 0)} of "
        f"{degeneracy.get('windows', 0)} windows turn or move sideways)"
    )


def export_comments(result) -> list[str]:
    """Comment lines for an exported calibration file: how the video refined it."""
    std = ", ".join(f"{n} {_value(v, '.3g')}" for n, v in result.std.items())
    return [
        f"jaxcal video calibration: {result.method}; motion {result.degeneracy['verdict']}",
        f"std (BA covariance, normalized): {std}",
        f"reprojection error {_value(result.reprojection_error_px, '.3f')} px; "
        f"{result.registered_frames} of {result.frames_used} frames registered",
    ]


def annotate_export(path, result) -> None:
    """Append :func:`export_comments` to an exported file (``#`` comments in every format)."""
    lines = "".join(f"# {line}\n" for line in export_comments(result))
    with open(path, "a") as file:
        file.write(lines)
