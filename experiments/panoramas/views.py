"""A calibrated folder of distorted views of a split's panoramas: a real test set, held out by
scene.

``python -m experiments.panoramas.views --pool POOL --split val --out DIR`` writes, for every
panorama of ``POOL/panoramas/<split>/``, ``--views`` PNG views at ``--size`` sampled from the
sphere straight into a distorted camera (:func:`jaxcal.data.panoramas.panorama_view`, one warp,
from the panorama at its full resolution, supersampled), and a ``calibration.json`` (jaxcal
JSON, :mod:`jaxcal.data.folder`) with each view's exact ``f, cx, cy, lam``. Cameras are uniform
in the paper's box (``f`` 0.6-1.8, ``cx, cy`` 0.45-0.55, ``lam`` -1-0); orientations as the
training views' (any heading, pitch within 25 degrees, roll within 10). Seeded: the same command
writes the same files. ``python -m experiments.calibration --photos DIR --no-synthetic`` measures
a network on it.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from jaxcal.synthesis.synth import SynthesisRanges

PITCH_DEG, ROLL_DEG = (-25.0, 25.0), (-10.0, 10.0)


PAPER_BOX = SynthesisRanges()


def view_camera(rng: np.random.Generator, ranges: SynthesisRanges = PAPER_BOX) -> dict:
    """A camera uniform in ``ranges`` and an orientation, as plain floats."""
    return {
        "f": rng.uniform(*ranges.f),
        "cx": rng.uniform(*ranges.cx),
        "cy": rng.uniform(*ranges.cy),
        "lam": rng.uniform(*ranges.lam),
        "yaw": rng.uniform(-math.pi, math.pi),
        "pitch": math.radians(rng.uniform(*PITCH_DEG)),
        "roll": math.radians(rng.uniform(*ROLL_DEG)),
    }


def write_views(pool: Path, split: str, out: Path, *, views: int, size, seed: int) -> int:
    """Write the views and their calibration; returns how many."""
    import jax

    from jaxcal import Camera
    from jaxcal.data.images import read_image, write_png
    from jaxcal.data.panoramas import list_panoramas, panorama_view, rotation_matrix

    paths = list_panoramas(pool / "panoramas" / split)
    if not paths:
        raise SystemExit(f"error: no panoramas in {pool / 'panoramas' / split}")
    out.mkdir(parents=True, exist_ok=True)
    height, width = size
    warp = jax.jit(panorama_view, static_argnames=("out_hw", "supersample"))
    entries = []
    for index, path in enumerate(paths):
        panorama = read_image(path)
        # Supersample until a view pixel holds at most about one panorama pixel across.
        pixels_per_radian = panorama.shape[1] / (2 * math.pi)
        for view in range(views):
            rng = np.random.default_rng((seed, index, view))
            c = view_camera(rng)
            supersample = max(1, min(4, math.ceil(pixels_per_radian / (c["f"] * width))))
            image = warp(
                panorama,
                rotation_matrix(c["yaw"], c["pitch"], c["roll"]),
                Camera(c["f"], c["cx"], c["cy"], c["lam"]),
                out_hw=(height, width),
                supersample=supersample,
            )
            name = f"{path.stem}_v{view:02d}.png"
            pixels = np.clip(np.rint(np.asarray(image) * 255), 0, 255).astype(np.uint8)
            write_png(out / name, pixels)
            entries.append(
                {"path": name, "width": width, "height": height, "panorama": path.name,
                 **{k: round(float(c[k]), 6) for k in ("f", "cx", "cy", "lam")},
                 "orientation_deg": [round(math.degrees(c[k]), 3)
                                     for k in ("yaw", "pitch", "roll")]}
            )  # fmt: skip
    calibration = {"version": 1, "images": entries}
    (out / "calibration.json").write_text(json.dumps(calibration, indent=1) + "\n")
    return len(entries)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.panoramas.views", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--pool", type=Path, default=Path("~/.cache/jaxcal/real"))
    parser.add_argument("--split", default="val", choices=("train", "val", "test"))
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--views", type=int, default=12, help="views per panorama")
    parser.add_argument("--size", type=int, nargs=2, default=(160, 480), metavar=("H", "W"))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    count = write_views(
        args.pool.expanduser(), args.split, args.out.expanduser(),
        views=args.views, size=tuple(args.size), seed=args.seed,
    )  # fmt: skip
    print(f"{count} views of the {args.split} panoramas in {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
