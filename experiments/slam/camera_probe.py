"""``python -m experiments.slam.camera_probe``: is a network's calibration of the drive off
because of the camera or because of the drive's street?

The network reads (a) the drive's first ``calib_frames`` frames one by one, and (b) views of
other streets — test-split scenes (never trained on, not the drive's) rendered with the drive's
own source rig (:func:`experiments.slam.sequence.source_rig`) and warped into the drive's camera
exactly as its frames are: the same camera, other scenes. If (b) comes out right and (a) does
not, the drive's scene misleads the network (every frame shares its street widths and building
heights, so the median over frames cannot average it out); if (b) is off by as much, the camera
is what the network gets wrong (e.g. an ``f`` at the edge of its training range).

Writes ``results.json`` and ``table.md`` (per network and image set: median and 10th-90th
percentiles of ``f`` and ``lam``, the median's relative error, and a 90 % moving-block bootstrap
interval of its signed error) to ``--out``.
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

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "camera_probe"
# The calibration experiment's test scenes (jaxcal.data.streets: test seeds 0-99), which the
# drive's seed (82) is not among.
OTHER_SCENES = 50
PROBED = ("f", "lam")
# Consecutive frames of a drive see the same stretch of street, so the frames are resampled in
# runs of this many (a moving-block bootstrap) for the median's interval; resampling frames one
# by one would treat them as independent and give too narrow an interval.
BOOTSTRAP_BLOCK = 10
BOOTSTRAP_RESAMPLES = 2000


def block_bootstrap_medians(values: np.ndarray, *, block: int = BOOTSTRAP_BLOCK, seed: int = 0):
    """Medians of ``BOOTSTRAP_RESAMPLES`` moving-block resamples of the sequence ``values``
    (each resample: random runs of ``block`` consecutive values, joined and cut to its length)."""
    values = np.asarray(values, np.float64)
    n = len(values)
    block = max(1, min(block, n))
    starts = np.random.default_rng(seed).integers(
        0, n - block + 1, size=(BOOTSTRAP_RESAMPLES, -(-n // block))
    )
    index = (starts[..., None] + np.arange(block)).reshape(BOOTSTRAP_RESAMPLES, -1)[:, :n]
    return np.median(values[index], axis=1)


def other_scene_frames(camera, hw, n_views: int, *, render_scale: int = 1, cache_dir=None):
    """``n_views`` views of the first test-split scenes (up to :data:`OTHER_SCENES`, then more
    views of each) rendered with the source rig of ``camera`` at ``hw`` and distorted into it:
    ``(frames (n_views, H, W, 3) uint8, scene seeds)``."""
    from jaxcal.data.streets import StreetsSource

    if n_views < 1:
        raise ValueError(f"views must be positive, got {n_views}")
    K_src, src_hw = sequence.source_rig(camera, hw)
    n_scenes = min(n_views, OTHER_SCENES)
    source = StreetsSource(
        "test",
        size=src_hw,
        n_scenes=n_scenes,
        views_per_scene=math.ceil(n_views / n_scenes),
        K=K_src,
        cache_dir=cache_dir,
        render_scale=render_scale,
    )
    images = np.stack([source[k]["image"] for k in range(n_views)])
    frames, valid = sequence.distort_frames(images, K_src, camera, hw)
    if valid < 0.999:
        raise ValueError(f"the distorted views reach outside the source ({valid:.4f} valid)")
    return frames, sorted({source.scene_and_view(k)[0] for k in range(n_views)})


def spread(rows: np.ndarray, truth) -> dict:
    """Per probed parameter: median, 10th and 90th percentiles over the images, the median's
    relative error ``|median - true| / |true|``, its signed error ``(median - true) / |true|``
    and that signed error's 90 % block-bootstrap interval (``_p5`` to ``_p95``; images taken in
    their order)."""
    columns = dict(zip(("f", "cx", "cy", "lam"), rows.T, strict=True))
    summary = {}
    for name in PROBED:
        values, true = columns[name], float(getattr(truth, name))
        median = float(np.median(values))
        signed_error = (median - true) / abs(true) if true else math.nan
        resampled = (block_bootstrap_medians(values) - true) / abs(true) if true else [math.nan]
        summary[name] = {
            "median": median,
            "p10": float(np.percentile(values, 10)),
            "p90": float(np.percentile(values, 90)),
            "median_relative_error": abs(signed_error),
            "median_signed_error": signed_error,
            "median_signed_error_p5": float(np.percentile(resampled, 5)),
            "median_signed_error_p95": float(np.percentile(resampled, 95)),
        }
    return summary


def probe(config: slam.SlamConfig, n_views: int, *, renderer=None, cache_dir=None) -> dict:
    """Every network of ``config.checkpoints`` on the drive's first frames and on other scenes
    seen through the drive's camera."""
    from experiments.calibration.networks import load_networks, predict_parameters

    started = time.perf_counter()
    networks = load_networks(config.checkpoints)  # none given: the shipped model
    drive = slam.load_sequence(config, renderer)
    drive_frames = drive.frames[: config.calib_frames]
    others, seeds = other_scene_frames(drive.camera, drive.hw, n_views, cache_dir=cache_dir)
    sets = {"drive": drive_frames, "other_scenes": others}
    results = {}
    for name, network in networks.items():
        if network.predictor is None:
            results[name] = {"checkpoint": network.checkpoint, "reason": network.reason}
            continue
        results[name] = {"checkpoint": network.checkpoint} | {
            key: spread(predict_parameters(network.predictor, frames), drive.camera)
            for key, frames in sets.items()
        }
    return {
        "true_camera": methods._fields(drive.camera),
        "hw": list(drive.hw),
        "drive": {"name": drive.name, "frames": len(drive_frames)},
        "other_scenes": {"views": n_views, "scene_seeds": seeds},
        "networks": results,
        "seconds": time.perf_counter() - started,
    }


def markdown_table(results: dict) -> str:
    truth = results["true_camera"]
    lines = [
        f"True camera: f {truth['f']:.3f}, lam {truth['lam']:.3f}; "
        f"the drive's first {results['drive']['frames']} frames against "
        f"{results['other_scenes']['views']} views of other test scenes through the same camera.",
        "",
        "| network | images | f median (p10 to p90) | f error | signed, 90 % interval "
        "| lam median (p10 to p90) | lam error | signed, 90 % interval |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, row in results["networks"].items():
        if "reason" in row:
            lines.append(f"| {name} | n/a: {row['reason']} | | | | | | |")
            continue
        for key in ("drive", "other_scenes"):
            cells = [
                f"{s['median']:.3f} ({s['p10']:.3f} to {s['p90']:.3f}) "
                f"| {s['median_relative_error']:.3f} | {s['median_signed_error']:+.3f} "
                f"({s['median_signed_error_p5']:+.3f} to {s['median_signed_error_p95']:+.3f})"
                for s in (row[key][p] for p in PROBED)
            ]
            lines.append(f"| {name} | {key.replace('_', ' ')} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = experiment_parser(
        "python -m experiments.slam.camera_probe",
        "A network on the SLAM drive's first frames and on other test scenes seen through the "
        "drive's camera: the camera's share of its error against the scene's.",
        out=DEFAULT_OUT,
        quick="the quick drive (60 frames) and 20 other views",
        kitti="not used (the probe needs the rendered drive's source rig)",
    )
    parser.add_argument("--views", type=int, default=None, help="other-scene views (100)")
    args = parser.parse_args(argv)

    def compute() -> dict:
        if args.kitti:
            raise ValueError("--kitti: the probe renders other scenes with the drive's rig")
        config = slam.SlamConfig(checkpoints=tuple(args.checkpoint))
        config = slam.check_config(slam.quick(config) if args.quick else config)
        views = args.views or (20 if args.quick else 100)
        from jaxcal.training.train import streets_cache_dir

        results = probe(config, views, cache_dir=streets_cache_dir())  # renders views once
        return results | {"config": dataclasses.asdict(config)}

    return compute_and_publish(args.out, parser.prog, argv, compute, markdown_table)


if __name__ == "__main__":
    sys.exit(main())
