"""Command line: render street sequences to disk, or a contact sheet of random views.

    python -m jaxcal.scenes sequence OUT_DIR [--seed 3] [--frames 100] [--motion drive]
    python -m jaxcal.scenes sheet OUT.png [--seeds 0 1 2 ...] [--columns 2]

A sequence folder gets ``image_02/data/%010d.png``, ``depth/%010d.npy`` (z-depth, metres),
``K.txt``, ``poses_tum.txt`` and ``poses_kitti.txt`` (camera-to-world) and
``timestamps.txt``, the KITTI-like layout the data loaders and experiments read.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import cv2
import numpy as np

from jaxcal.scenes import rigs, sequences


def _progress(iterable, total: int, label: str):
    try:
        from rich.progress import track

        return track(iterable, total=total, description=label)
    except ImportError:  # rich is a dependency; stay usable without it
        return iterable


def write_sequence(out_dir: pathlib.Path, result: dict) -> None:
    """Write a ``render_sequence`` result in the KITTI-like folder layout."""
    images = out_dir / "image_02" / "data"
    depths = out_dir / "depth"
    images.mkdir(parents=True, exist_ok=True)
    depths.mkdir(parents=True, exist_ok=True)
    n = len(result["images"])
    for i in _progress(range(n), n, "writing"):
        cv2.imwrite(str(images / f"{i:010d}.png"), result["images"][i][..., ::-1])
        np.save(depths / f"{i:010d}.npy", result["depth"][i])
    np.savetxt(out_dir / "K.txt", result["K"], fmt="%.6f")
    (out_dir / "poses_tum.txt").write_text(rigs.poses_to_tum(result["poses"], result["timestamps"]))
    (out_dir / "poses_kitti.txt").write_text(rigs.poses_to_kitti(result["poses"]))
    (out_dir / "timestamps.txt").write_text("".join(f"{t:.6f}\n" for t in result["timestamps"]))


def contact_sheet(images: np.ndarray, columns: int, scale: float = 0.5) -> np.ndarray:
    """Tile images ``(N, H, W, 3)`` into one ``(rows * h, columns * w, 3)`` sheet."""
    small = [
        cv2.resize(im, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) for im in images
    ]
    rows = -(-len(small) // columns)
    blank = np.zeros_like(small[0])
    small += [blank] * (rows * columns - len(small))
    return np.concatenate(
        [np.concatenate(small[r * columns : (r + 1) * columns], 1) for r in range(rows)], 0
    )


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m jaxcal.scenes", description=__doc__.splitlines()[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    seq = sub.add_parser("sequence", help="render a sequence with exact poses to a folder")
    seq.add_argument("out_dir", type=pathlib.Path)
    seq.add_argument("--seed", type=int, default=3)
    seq.add_argument("--frames", type=int, default=100)
    seq.add_argument("--motion", choices=sequences.MOTIONS, default="drive")
    seq.add_argument("--size", type=int, nargs=2, default=list(rigs.KITTI_HW), metavar=("H", "W"))
    seq.add_argument("--antialias", choices=("quincunx", "rgss", "none"), default="quincunx")
    sheet = sub.add_parser("sheet", help="a contact sheet of random KITTI-rig views")
    sheet.add_argument("out", type=pathlib.Path)
    sheet.add_argument("--seeds", type=int, nargs="+", default=list(range(12)))
    sheet.add_argument("--columns", type=int, default=2)
    sheet.add_argument("--scale", type=float, default=0.4, help="each frame's size in the sheet")
    sheet.add_argument("--size", type=int, nargs=2, default=list(rigs.KITTI_HW), metavar=("H", "W"))
    sheet.add_argument(
        "--viewpoint",
        choices=sequences.VIEWPOINTS,
        default="drive",
        help="where the cameras stand and look (drive: a dash camera; handheld: a photograph; "
        "indoor: a photograph inside a furnished room)",
    )
    sheet.add_argument("--example", type=pathlib.Path, help="also save one view at full size")
    sheet.add_argument("--example-seed", type=int, help="the example's scene (default: the first)")
    return parser


def main(argv=None) -> int:
    from jaxcal import allocator

    allocator.tune()  # before the first computation: XLA's buffers (jaxcal.allocator)
    args = _parser().parse_args(argv)
    try:
        if args.command == "sequence":
            result = sequences.render_sequence(
                args.seed,
                args.frames,
                motion=args.motion,
                size=tuple(args.size),
                antialias=args.antialias,
            )
            write_sequence(args.out_dir, result)
            print(f"wrote {args.frames} frames to {args.out_dir}")
            return 0
        options = {"size": tuple(args.size), "viewpoint": args.viewpoint}
        frames = [
            sequences.render_views(seed, 1, view_seed=0, **options)["images"][0]
            for seed in _progress(args.seeds, len(args.seeds), "rendering")
        ]
        args.out.parent.mkdir(parents=True, exist_ok=True)
        sheet_image = contact_sheet(np.stack(frames), args.columns, args.scale)
        cv2.imwrite(str(args.out), sheet_image[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if args.example is not None:
            example = frames[0]
            if args.example_seed is not None:
                example = sequences.render_views(args.example_seed, 1, **options)["images"][0]
            args.example.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(args.example), example[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(f"wrote {args.out}")
        return 0
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
