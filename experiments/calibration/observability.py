"""How visible is the principal point? The image change a principal-point error makes, in pixels.

A shifted principal point is, to first order, a rotated camera: every ray moves by about the
same angle. What is left once a camera rotation (yaw, pitch) and a re-fit of ``f`` and ``lam``
have absorbed what they can is all a network can see of it, since the scene is unknown. This
module measures that residual: for the pixel grid of an input size, the rays of a camera whose
``cx`` is ``offset * W`` off the centre against the best-fitting centred camera (least squares
over yaw, pitch, ``f``, ``lam``), in pixels of that input: the root mean square over the grid and
the maximum. The division model as in DESIGN.md: ``s_u = s_d / (1 + lam |s_d|^2)``, ``s_d`` the
pixel's normalized coordinates.

    python -m experiments.calibration.observability [--offset 0.01] [--sizes 64x192 320x960]

writes ``results/observability/`` (``table.md``, ``results.json``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "observability"
SIZES = ((64, 192), (128, 384), (320, 960))  # the cpu preset's input, twice it, the paper's
CAMERAS = ((0.8, -0.2), (0.8, -0.5), (0.8, -0.9), (1.2, -0.2), (1.2, -0.5), (1.2, -0.9))


def pixel_rays(hw, f: float, cx: float, cy: float, lam: float) -> np.ndarray:
    """``(H * W, 2)`` undistorted normalized rays of every pixel centre (normalized convention:
    ``cx_px = cx * W``, ``cy_px = cy * H``, ``f_px = f * W``)."""
    height, width = hw
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    s_d = np.stack([(xs.ravel() - cx * width), (ys.ravel() - cy * height)], -1) / (f * width)
    return s_d / (1.0 + lam * np.sum(s_d**2, -1))[:, None]


def rotated(rays: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """Pinhole rays ``(N, 2)`` of a camera turned by ``yaw`` (about y) then ``pitch`` (about x)."""
    directions = np.concatenate([rays, np.ones_like(rays[:, :1])], 1)
    cy_, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    turn_yaw = np.array([[cy_, 0, sy], [0, 1, 0], [-sy, 0, cy_]])
    turn_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    directions = directions @ (turn_pitch @ turn_yaw).T
    return directions[:, :2] / directions[:, 2:]


def residual_pixels(hw, f: float, lam: float, offset: float) -> dict:
    """The rays of the camera ``(f, 0.5 + offset, 0.5, lam)`` against the best centred camera
    with rotation, ``f`` and ``lam`` free: ``{"rms", "max"}`` in pixels of ``hw``."""
    target = pixel_rays(hw, f, 0.5 + offset, 0.5, lam)
    scale = f * hw[1]  # normalized-plane units -> pixels

    def difference(params):
        yaw, pitch, log_f, d_lam = params
        fitted = rotated(pixel_rays(hw, f * np.exp(log_f), 0.5, 0.5, lam + d_lam), yaw, pitch)
        return ((fitted - target) * scale).ravel()

    fit = least_squares(difference, np.zeros(4), x_scale=[0.01, 0.01, 0.01, 0.01])
    distance = np.hypot(*fit.fun.reshape(-1, 2).T)
    return {"rms": float(np.sqrt(np.mean(distance**2))), "max": float(distance.max())}


def run(sizes=SIZES, cameras=CAMERAS, offset: float = 0.01) -> dict:
    rows = []
    for f, lam in cameras:
        cells = {f"{h}x{w}": residual_pixels((h, w), f, lam, offset) for h, w in sizes}
        rows.append({"f": f, "lam": lam, "residual_px": cells})
    return {"offset": offset, "sizes": [f"{h}x{w}" for h, w in sizes], "rows": rows}


def markdown(results: dict) -> str:
    sizes = results["sizes"]
    lines = [
        f"Principal point off by {results['offset']:g} W ({results['offset'] / 0.5:.0%} "
        "relative): image change left after the best camera rotation and re-fit of f and lam, "
        "pixels rms / max",
        "",
        "| f | lam | " + " | ".join(sizes) + " |",
        "| --- | --- | " + " | ".join("---" for _ in sizes) + " |",
    ]
    for row in results["rows"]:
        cells = [
            f"{row['residual_px'][s]['rms']:.2f} / {row['residual_px'][s]['max']:.2f}"
            for s in sizes
        ]
        lines.append(f"| {row['f']:g} | {row['lam']:g} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _size(text: str) -> tuple[int, int]:
    try:
        height, width = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be HxW, got {text!r}") from None
    if height < 2 or width < 2:
        raise argparse.ArgumentTypeError(f"size must be at least 2x2, got {text!r}")
    return height, width


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.calibration.observability",
        description="How many pixels a principal-point error changes in the image, once a "
        "camera rotation and a re-fit of f and lam have absorbed what they can.",
    )
    parser.add_argument("--offset", type=float, default=0.01, help="cx error, fraction of W")
    parser.add_argument("--sizes", type=_size, nargs="+", default=list(SIZES), metavar="HxW")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    if not 0 < args.offset < 0.5:
        parser.error(f"--offset must be in (0, 0.5), got {args.offset}")
    results = run(tuple(args.sizes), offset=args.offset)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    table = markdown(results)
    (args.out / "table.md").write_text(table)
    print(table, end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
