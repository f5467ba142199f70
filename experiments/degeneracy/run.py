"""``python -m experiments.degeneracy``: the whole study, figures and ``results.json``.

(a) the proof, numerically (:mod:`experiments.degeneracy.proof`); (b) the geometric approach on
the first 100 pairs of a near-forward driving sequence, beside the network's per-frame
predictions; (c) the same under turns and lateral motion as controls
(:mod:`experiments.degeneracy.sequence`), on point-cloud street sequences and, where the renderer
is available, on rendered and distorted image sequences.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from experiments.degeneracy import figures, proof, sequence, synthetic
from jaxcal.geometry import twoview

DEFAULT_OUT = Path(__file__).resolve().parent / "results"


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    seed: int = 0
    pairs: int = 100
    proof: proof.ProofConfig = proof.ProofConfig()
    noise_px: float = 0.5  # point-cloud sequences
    outlier_ratio: float = 0.1
    max_matches: int = 400
    point_cloud_motions: tuple[str, ...] = synthetic.TRAJECTORIES
    # Scene seeds (offsets from ``seed``) of the rendered sequences: the lateral sequence of
    # scene 1 leaves the city after 88 frames into a textureless field; scene 2's stays inside.
    rendered_motions: tuple[tuple[str, int], ...] = (("drive", 0), ("lateral", 2))
    rendered_pairs: int = 100
    render_hw: tuple[int, int] = (375, 1242)
    render: bool = True
    checkpoint: str | None = None


def quick(config: StudyConfig) -> StudyConfig:
    """A run of a few seconds: the same code paths, small sizes."""
    return dataclasses.replace(
        config, proof=proof.QUICK_PROOF, pairs=6, rendered_pairs=3, render_hw=(188, 621)
    )


def _progress(items, total: int, description: str):
    from rich.progress import track

    return track(items, total=total, description=description, transient=True)


def point_cloud_studies(config: StudyConfig, camera, options) -> dict:
    out = {}
    for offset, motion in enumerate(config.point_cloud_motions):
        pairs = sequence.point_cloud_pairs(
            config.seed + 1000 * (offset + 1),
            camera,
            motion,
            config.pairs,
            noise_px=config.noise_px,
            outlier_ratio=config.outlier_ratio,
            max_matches=config.max_matches,
        )
        pairs = _progress(pairs, config.pairs, f"point cloud {motion}")
        out[motion] = sequence.study(pairs, camera, options, config.seed)
    return out


def rendered_studies(config: StudyConfig, camera, options) -> dict:
    reason = None if config.render else "rendered sequences skipped: --no-render"
    reason = reason or sequence.renderer_status()
    if reason is not None:
        return {"skipped": reason}
    from jaxcal.calibration.calibrate import enable_compilation_cache

    enable_compilation_cache()  # the ray caster's compilation is most of a quick run
    out = {}
    for motion, offset in config.rendered_motions:
        started = time.perf_counter()
        frames, poses, valid = sequence.render_distorted(
            config.seed + offset, config.rendered_pairs + 1, motion, camera, src_hw=config.render_hw
        )
        render_s = time.perf_counter() - started
        pairs = _progress(
            sequence.rendered_pairs(frames, poses, camera), len(frames) - 1, f"rendered {motion}"
        )
        started = time.perf_counter()
        result = sequence.study(pairs, camera, options, config.seed)
        study_s = time.perf_counter() - started
        network, note = sequence.network_lams(frames, config.checkpoint)
        result |= {
            "render_hw": list(config.render_hw),
            "render_seconds": render_s,
            "match_and_estimate_seconds": study_s,
            "min_valid_fraction": valid,
            "network_note": note,
            "network_lam": None if network is None else network.tolist(),
        }
        if network is not None:
            result["summary"]["network_lam_mean"] = float(network.mean())
            result["summary"]["network_lam_std"] = float(network.std())
            result["summary"]["network_lam_median"] = float(np.median(network))
        out[motion] = result
    return out


def draw(results: dict, out: Path) -> list[str]:
    true_lam = results["camera"]["lam"]
    names = [
        figures.fake_depth(results["proof"], out / "fake_depth.png"),
        figures.pencil(results["proof"]["pencil"], out / "pencil.png"),
        figures.monte_carlo(results["proof"]["monte_carlo"], out / "monte_carlo.png"),
    ]
    for motion, study in results["point_cloud"].items():
        path = out / f"sequence_points_{motion}.png"
        names.append(figures.sequence(f"points, {motion}", study, true_lam, path))
    for motion, study in results["rendered"].items():
        if motion == "skipped":
            continue
        network = None
        if study["network_lam"] is not None:
            network = (study["network_lam"], "network (per frame)")
        path = out / f"sequence_rendered_{motion}.png"
        names.append(figures.sequence(f"rendered, {motion}", study, true_lam, path, network))
    return names


def _finite_json(value):
    """JSON-ready copy; a NaN or infinity would be invalid JSON, so it is refused."""
    if isinstance(value, dict):
        return {str(k): _finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_json(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        raise ValueError(f"results contain a non-finite number ({value})")
    return value


def print_table(results: dict) -> None:
    mc = results["proof"]["monte_carlo"]
    print(f"{'part':34s} {'lam mean':>9s} {'lam std':>8s} {'rot err':>8s} {'t err':>8s}")
    for motion in synthetic.MOTIONS:
        row = mc[motion]
        print(
            f"{'(a) random scenes, ' + motion:34s} {row['lam_mean']:9.3f} {row['lam_std']:8.3f} "
            f"{row['median_rotation_error_deg']:8.3f} {row['median_translation_error_deg']:8.3f}"
        )
    for source in ("point_cloud", "rendered"):
        for motion, study in results[source].items():
            if motion == "skipped":
                print(f"{source}: {study}")
                continue
            s = study["summary"]
            if "lam_mean" not in s:
                print(f"{source} {motion}: every pair failed")
                continue
            print(
                f"{'(b/c) ' + source + ', ' + motion:34s} {s['lam_mean']:9.3f} {s['lam_std']:8.3f} "
                f"{s['median_rotation_error_deg']:8.3f} {s['median_translation_error_deg']:8.3f}"
            )
            if source == "rendered":
                print(f"    {study['network_note']}")
    worst = max(r["max_reprojection_error_px"] for r in results["proof"]["fake_depth"]["rows"])
    print(f"Eq. 2 largest reprojection error over every fake lam: {worst:.2e} px")
    print(f"forward / lateral spread of lam: {mc['spread_ratio_forward_over_lateral']:.1f}x")


def run(config: StudyConfig, out: Path, argv: list[str]) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    camera = synthetic.StudyCamera()
    options = twoview.RansacOptions()
    started = time.perf_counter()
    results = {
        "version": 1,
        "command": "python -m experiments.degeneracy " + " ".join(argv),
        "config": dataclasses.asdict(config),
        "camera": dataclasses.asdict(camera),
        "ransac": dataclasses.asdict(options) | {"threshold_px": options.threshold * camera.f_px},
        "proof": proof.run_proof(config.seed, camera, config.proof),
        "point_cloud": point_cloud_studies(config, camera, options),
        "rendered": rendered_studies(config, camera, options),
    }
    results["seconds"] = time.perf_counter() - started
    results["figures"] = draw(results, out)
    (out / "results.json").write_text(json.dumps(_finite_json(results), indent=1) + "\n")
    return results


def parse_args(argv):
    parser = argparse.ArgumentParser(
        prog="python -m experiments.degeneracy",
        description="Two-view radial self-calibration under forward motion: the proof, "
        "numerically, and the geometric approach on driving sequences (figures + results.json).",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory")
    parser.add_argument("--quick", action="store_true", help="small sizes (seconds), same code")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pairs", type=int, default=None, help="frame pairs per sequence (100)")
    parser.add_argument("--checkpoint", default=None, help="network checkpoint (default: shipped)")
    parser.add_argument("--no-render", action="store_true", help="skip the rendered sequences")
    parser.add_argument(
        "--render-hw", type=int, nargs=2, default=None, metavar=("H", "W"), help="render size"
    )
    return parser.parse_args(argv)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    config = StudyConfig(seed=args.seed, render=not args.no_render, checkpoint=args.checkpoint)
    if args.quick:
        config = quick(config)
    if args.pairs is not None:
        if args.pairs < 1:
            raise SystemExit(f"error: --pairs must be positive, got {args.pairs}")
        config = dataclasses.replace(config, pairs=args.pairs, rendered_pairs=args.pairs)
    if args.render_hw is not None:
        config = dataclasses.replace(config, render_hw=tuple(args.render_hw))
    results = run(config, args.out, argv)
    print_table(results)
    print(
        f"wrote {len(results['figures'])} figures and results.json to {args.out} "
        f"in {results['seconds']:.0f} s"
    )
    return 0
