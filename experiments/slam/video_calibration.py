"""``python -m experiments.slam.video_calibration``: step (1) alone, on many drives.

A video's calibration three ways, over its first ``--frames`` frames:

- ``network``: DeepSup on each frame, the per-parameter median (the paper's procedure; the SLAM
  table's ``deepsup`` row);
- ``network, lam fused per frame``: the same, with each frame's ``lam`` fused with its own plumb
  lines before the median (:func:`jaxcal.calibration.fusion.fuse_with_lines`; ``python -m
  jaxcal.calibrate``'s default method);
- ``network + lines``: the same ``f``, with the distortion and its centre (the principal point)
  from one plumb-line fit to the curves of all those frames pooled
  (:func:`jaxcal.calibration.lines.estimate_lambda_frames`; the ``deepsup_lines`` row,
  ``python -m jaxcal.calibrate --sequence-lines``).

The drives: the SLAM drive itself (scene 82, KITTI's camera) and ``--drives`` more of other
test-split scenes (never trained on), each through a camera drawn at random (seeded) from
dash-cam-like ranges (:data:`CAMERA_RANGES`), rendered at half KITTI's size as the SLAM drive
is. With ``--kitti DIR``, KITTI's test drive with its OpenCV calibration (fitted by the division
model) instead; with ``--photos DIR``, a calibrated folder (``python -m
experiments.calibration.chessboard``: the views of each camera are its frames) instead.

The network reads each frame alone (no mirror averaging), as in the SLAM table. Errors per
drive: ``f`` relative, the distortion in image units (``lam / f^2``, which fixes the
undistorted image; the plumb lines' ``k`` up to a constant) relative, and the principal point's
offset in pixels. Writes ``results.json`` and ``table.md`` to ``--out``.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

from experiments.calibration.report import compute_and_publish, experiment_parser
from experiments.slam import methods, sequence
from experiments.slam import run as slam
from jaxcal.geometry.camera import Camera

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "video_calibration"
# Dash-cam-like cameras (normalized, DESIGN.md): focal lengths around KITTI's 0.58 and wider
# to narrower, principal points over the training box, barrel distortion across the paper's
# KITTI value (-0.39).
CAMERA_RANGES = {"f": (0.5, 0.9), "cx": (0.45, 0.55), "cy": (0.45, 0.55), "lam": (-0.5, -0.1)}
WAYS = ("network", "network_fused", "network_lines")
LABELS = {
    "network": "network",
    "network_fused": "network, lam fused per frame",
    "network_lines": "network + lines",
}


def draw_cameras(n: int, seed: int) -> list[Camera]:
    """``n`` cameras drawn uniformly from :data:`CAMERA_RANGES`."""
    rng = np.random.default_rng(seed)
    names = ("f", "cx", "cy", "lam")
    return [Camera(*(float(rng.uniform(*CAMERA_RANGES[k])) for k in names)) for _ in range(n)]


def drive_seeds(n: int, seed: int) -> list[int]:
    """``n`` test-split scene seeds other than the SLAM drive's, drawn without replacement."""
    from jaxcal.data.streets import SPLIT_SEEDS

    low, high = SPLIT_SEEDS["test"]
    pool = [s for s in range(low, high) if s != slam.TEST_SCENE_SEED]
    if n > len(pool):
        raise ValueError(f"--drives: at most {len(pool)} test scenes, got {n}")
    return sorted(int(s) for s in np.random.default_rng(seed).choice(pool, n, replace=False))


def calibration_errors(calibration: dict, truth: Camera, hw: tuple[int, int]) -> dict:
    """``f`` and ``lam / f^2`` relative errors and the principal point's offset in pixels."""
    height, width = hw
    f, lam = calibration["f"], calibration["lam"]
    true_f, true_lam = float(truth.f), float(truth.lam)
    dx = (calibration["cx"] - float(truth.cx)) * width
    dy = (calibration["cy"] - float(truth.cy)) * height
    return {
        "f": abs(f - true_f) / true_f,
        "f_signed": (f - true_f) / true_f,
        "lam_image": abs(lam / f**2 - true_lam / true_f**2) / abs(true_lam / true_f**2),
        "cx_px": dx,
        "cy_px": dy,
        "c_px": math.hypot(dx, dy),
    }


def calibrate_drive(network, seq: sequence.Sequence, frames: int) -> dict:
    """Every way on the first ``frames`` frames of ``seq``, with their errors."""
    # One network pass serves both medians.
    predicted = methods.network_predictions(network, seq.frames, frames)
    row = methods.network_method(network, seq.frames, frames, predicted=predicted)
    fused = methods.network_method(network, seq.frames, frames, fuse=True, predicted=predicted)
    with_lines = methods.network_lines_method(row, seq.frames, frames)
    out = {"name": seq.name, "true_camera": methods._fields(seq.camera), "hw": list(seq.hw)}
    for way, method in zip(WAYS, (row, fused, with_lines), strict=True):
        if method.calibration is None:
            out[way] = {"available": False, "note": method.note}
            continue
        out[way] = {
            "available": True,
            "calibration": method.calibration,
            "errors": calibration_errors(method.calibration, seq.camera, seq.hw),
            "seconds": method.seconds,
            "note": method.note,
        }
    return out


def summarize(drives: list[dict]) -> dict:
    """Per way: the median over the drives of each error."""
    summary = {}
    for way in WAYS:
        rows = [d[way]["errors"] for d in drives if d[way]["available"]]
        summary[way] = {
            "drives": len(rows),
            **{
                f"median_{name}": float(np.median([abs(r[name]) for r in rows])) if rows else None
                for name in ("f", "lam_image", "c_px")
            },
        }
    return summary


def markdown_table(results: dict) -> str:
    lines = [
        f"First {results['frames']} frames of each drive; f and lam / f^2: relative errors; "
        "c: the principal point's offset in pixels (x, y).",
        "",
        "| drive | true f, c, lam | way | f | lam / f^2 | c (px) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for drive in results["drives"]:
        t = drive["true_camera"]
        truth = f"{t['f']:.3f}, ({t['cx']:.3f}, {t['cy']:.3f}), {t['lam']:+.3f}"
        for way in WAYS:
            row = drive[way]
            if not row["available"]:
                lines.append(f"| {drive['name']} | {truth} | {LABELS[way]} | n/a | | |")
                continue
            e = row["errors"]
            lines.append(
                f"| {drive['name']} | {truth} | {LABELS[way]} | {e['f_signed']:+.3f} "
                f"| {e['lam_image']:.3f} | {e['c_px']:.1f} ({e['cx_px']:+.1f}, {e['cy_px']:+.1f}) |"
            )
    lines += ["", "| way | drives | median f | median lam / f^2 | median c (px) |"]
    lines.append("| --- | --- | --- | --- | --- |")
    for way, s in results["summary"].items():
        cells = [
            "n/a" if s[f"median_{n}"] is None else f"{s[f'median_{n}']:.{p}f}"
            for n, p in (("f", 3), ("lam_image", 3), ("c_px", 1))
        ]
        lines.append(f"| {LABELS[way]} | {s['drives']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    drives: int = 8
    frames: int = 100
    seed: int = 0
    hw: tuple[int, int] = (188, 621)
    checkpoint: str | None = None
    kitti: str | None = None
    kitti_scale: float = 0.5
    photos: str | None = None


def photo_sequences(root) -> list[sequence.Sequence]:
    """A calibrated folder's images grouped by camera (the same true calibration): each group
    of at least two views is one 'video' (no poses)."""
    from experiments.calibration.data import photos_test_set

    photos = photos_test_set(root)
    groups: dict[tuple, list[int]] = {}
    for index, label in enumerate(photos.labels):
        groups.setdefault(tuple(np.round(label, 9)), []).append(index)
    out = []
    for label, members in groups.items():
        if len(members) < 2:
            continue
        names = [photos.info["files"][i] for i in members]
        frames = np.stack([photos.images[i] for i in members])
        name = f"{photos.info['folder']} {names[0]}..{names[-1]}"
        info = {"kind": "photos", "files": names}
        poses = np.zeros((len(members), 4, 4))
        out.append(sequence.Sequence(name, frames, poses, Camera(*label), info))
    if not out:
        raise ValueError(f"{root}: no camera with two or more calibrated views")
    return out


def sequences(config: VideoConfig, renderer=None):
    """The drives, one at a time (each is rendered only when its turn comes)."""
    if config.photos:
        yield from photo_sequences(config.photos)
        return
    if config.kitti:
        yield sequence.kitti_sequence(config.kitti, config.frames, scale=config.kitti_scale)
        return
    yield slam.load_sequence(
        slam.SlamConfig(n_frames=config.frames, hw=config.hw), renderer=renderer
    )
    seeds = drive_seeds(config.drives, config.seed)
    for seed, camera in zip(seeds, draw_cameras(config.drives, config.seed), strict=True):
        yield sequence.rendered_sequence(
            seed, config.frames, hw=config.hw, lam=camera.lam, renderer=renderer, camera=camera
        )


def deepsup_network(config: VideoConfig):
    """The DeepSup network of ``config.checkpoint`` (the shipped one without); an error without
    one."""
    from experiments.calibration.networks import load_networks

    checkpoints = () if config.checkpoint is None else (config.checkpoint,)
    network = load_networks(checkpoints)["deepsup"]
    if network.predictor is None:
        raise ValueError(f"no DeepSup network: {network.reason}")
    return network


def evaluate_videos(config: VideoConfig, *, renderer=None) -> dict:
    if config.frames < 2 or config.drives < 0:
        raise ValueError(f"need at least 2 frames and 0 drives, got {config}")
    started = time.perf_counter()
    network = deepsup_network(config)
    drives = [calibrate_drive(network, seq, config.frames) for seq in sequences(config, renderer)]
    return {
        "checkpoint": network.checkpoint,
        "frames": config.frames,
        "config": dataclasses.asdict(config),
        "camera_ranges": CAMERA_RANGES,
        "drives": drives,
        "summary": summarize(drives),
        "seconds": time.perf_counter() - started,
    }


def drives_parser(prog: str, description: str, *, out: Path, quick: str, drives: int, frames: str):
    """The arguments of the experiments over :func:`sequences`' drives."""
    parser = experiment_parser(
        prog,
        description,
        out=out,
        quick=quick,
        kitti="KITTI Raw root: its test drive (2011_10_03_drive_0027) instead of rendered ones",
    )
    parser.add_argument(
        "--drives", type=int, default=drives, help="rendered drives besides the SLAM one"
    )
    parser.add_argument("--frames", type=int, default=100, help=frames)
    parser.add_argument("--seed", type=int, default=0, help="draws the scenes and cameras")
    return parser


def parsed_config(parser, args, *, photos: str | None = None) -> VideoConfig:
    """``args`` of :func:`drives_parser` (``--quick``: one more drive, 30 frames), and a
    calibrated folder's cameras as further drives (``photos``)."""
    if len(args.checkpoint) > 1:
        parser.error("--checkpoint: one DeepSup network")
    return VideoConfig(
        drives=1 if args.quick else args.drives,
        frames=30 if args.quick else args.frames,
        seed=args.seed,
        checkpoint=args.checkpoint[0] if args.checkpoint else None,
        kitti=args.kitti,
        photos=photos,
    )


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = drives_parser(
        "python -m experiments.slam.video_calibration",
        "A video's calibration from DeepSup's per-frame median, and with the distortion and "
        "principal point of plumb lines pooled over the same frames, on many rendered drives.",
        out=DEFAULT_OUT,
        quick="two drives of 30 frames",
        drives=8,
        frames="frames calibrated per drive",
    )
    parser.add_argument(
        "--photos", metavar="DIR", help="a calibrated folder: each camera's views as its frames"
    )
    args = parser.parse_args(argv)
    config = parsed_config(parser, args, photos=args.photos)
    return compute_and_publish(
        args.out, parser.prog, argv, lambda: evaluate_videos(config), markdown_table
    )


if __name__ == "__main__":
    sys.exit(main())
