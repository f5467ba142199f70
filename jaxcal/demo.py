"""``python -m jaxcal.demo``: the synthetic training data, made from one built-in image.

The built-in image is ``jaxcal/assets/example.png`` when the package ships one (intrinsics from
``example.json`` beside it, else KITTI's scaled to its size); otherwise a calibrated street-like
test image drawn here with OpenCV: a pinhole rendering, through KITTI's ``K``, of a road with
lane markings between building facades with window grids and a checkerboard — straight 3D
lines stay straight, so every distortion the synthesis adds is visible.

The demo draws ``--variants`` random feasible cameras (:func:`jaxcal.synthesize`), writes a
contact sheet ``synthesis.png`` and the sampled cameras ``cameras.json`` into ``--out``, and
prints a table of the cameras.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from jaxcal.geometry.camera import Camera
from jaxcal.synthesis.synth import KITTI_HW, kitti_intrinsics

ASSETS = Path(__file__).parent / "assets"
OUT_HW = (320, 960)

# ---- a calibrated street-like test image ---------------------------------------------------

_CAMERA_HEIGHT_M = 1.6
_NEAR_M = 1.0


def _project(points, K):
    """Camera-frame points ``(n, 3)`` (x right, y down, z forward) -> pixels ``(n, 2)``."""
    points = np.asarray(points, np.float64)
    return (points[:, :2] / points[:, 2:3]) * [K[0, 0], K[1, 1]] + K[:2, 2]


def _fill(canvas, polygon_3d, colour, K, scale):
    """Fill a planar 3D polygon in front of the camera (vertices at depth >= the near plane)."""
    pixels = _project(polygon_3d, K) * scale
    cv2.fillPoly(canvas, [np.round(pixels * 16).astype(np.int32)], colour, cv2.LINE_AA, shift=4)


def _ground_quad(x0, x1, z0, z1):
    y = _CAMERA_HEIGHT_M
    return [(x0, y, z0), (x1, y, z0), (x1, y, z1), (x0, y, z1)]


def _facade_quad(x, z0, z1, top, bottom=_CAMERA_HEIGHT_M):
    return [(x, bottom, z0), (x, bottom, z1), (x, top, z1), (x, top, z0)]


def street_image(hw=KITTI_HW, K=None, *, supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Draw the calibrated test image. Returns ``(image (H, W, 3) uint8 RGB, K (3, 3))``.

    Drawn at ``supersample`` times the size with the matching intrinsics and reduced with
    ``INTER_AREA``, whose pixel-centre mapping ``x' = (x + 0.5) / s - 0.5`` keeps ``K`` exact."""
    height, width = hw
    if K is None:
        K = np.asarray(Camera.from_K(kitti_intrinsics(), KITTI_HW).K(hw), np.float64)
    K = np.asarray(K, np.float64)
    s = supersample
    K_big = K.copy()
    K_big[:2, :2] *= s
    K_big[:2, 2] = (K[:2, 2] + 0.5) * s - 0.5
    canvas = np.zeros((height * s, width * s, 3), np.uint8)
    horizon = int(round(K_big[1, 2]))
    rows = np.linspace(0.0, 1.0, max(horizon, 1))[:, None]
    sky = (np.array([120, 170, 230]) * (1 - rows) + np.array([215, 230, 245]) * rows).astype(
        np.uint8
    )
    canvas[:horizon] = sky[:, None, :]
    canvas[horizon:] = (96, 104, 92)

    def fill(polygon, colour):
        _fill(canvas, polygon, colour, K_big, 1.0)

    far = 120.0
    fill(_ground_quad(-30, 30, _NEAR_M, far), (110, 118, 100))  # verges
    fill(_ground_quad(-6.5, 6.5, _NEAR_M, far), (150, 150, 146))  # pavements
    fill(_ground_quad(-4.0, 4.0, _NEAR_M, far), (70, 72, 76))  # asphalt
    for x in (-3.7, 3.7):  # solid edge lines
        fill(_ground_quad(x - 0.08, x + 0.08, _NEAR_M, far), (235, 235, 235))
    for z in np.arange(2.0, far, 6.0):  # dashed centre line
        fill(_ground_quad(-0.08, 0.08, z, z + 3.0), (240, 220, 90))
    blocks = [  # (side x, z start, z end, top y, wall colour)
        (-7.0, 4.0, 16.0, -9.0, (176, 120, 96)),
        (-7.0, 17.0, 31.0, -14.0, (200, 190, 170)),
        (-7.0, 32.0, 52.0, -6.0, (150, 160, 180)),
        (-7.0, 53.0, 90.0, -18.0, (190, 150, 130)),
        (7.0, 3.0, 14.0, -7.0, (205, 200, 190)),
        (7.0, 15.0, 36.0, -12.0, (160, 110, 100)),
        (7.0, 37.0, 60.0, -16.0, (180, 185, 195)),
        (7.0, 61.0, 90.0, -8.0, (200, 170, 140)),
    ]
    for x, z0, z1, top, colour in sorted(blocks, key=lambda b: -b[1]):  # far to near
        fill(_facade_quad(x, z0, z1, top), colour)
        for level in np.arange(_CAMERA_HEIGHT_M - 3.2, top + 1.0, -3.0):  # windows, 3 m floors
            for z in np.arange(z0 + 0.8, z1 - 1.4, 2.2):
                fill(_facade_quad(x, z, z + 1.2, level - 1.5, level), (55, 70, 90))
    # A checkerboard (0.5 m squares) on the nearest right-hand facade, just off the wall.
    for i in range(9):
        for j in range(6):
            colour = (250, 250, 250) if (i + j) % 2 else (20, 20, 20)
            z, bottom = 9.0 + 0.5 * i, 1.2 - 0.5 * j
            fill(_facade_quad(6.95, z, z + 0.5, bottom - 0.5, bottom), colour)
    image = cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA)
    return image, K.astype(np.float32)


def builtin_image() -> tuple[np.ndarray, np.ndarray, str]:
    """The packaged example image if there is one, else the drawn street. Returns ``(image
    uint8 RGB, K (3, 3), description)``."""
    path = ASSETS / "example.png"
    if path.exists():
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{path}: not a readable image")
        image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        hw = image.shape[:2]
        meta = path.with_suffix(".json")
        if meta.exists():
            K = np.asarray(json.loads(meta.read_text())["K"], np.float32)
        else:
            K = np.asarray(Camera.from_K(kitti_intrinsics(), KITTI_HW).K(hw), np.float32)
        return image, K, str(path.name)
    image, K = street_image()
    return image, K, "drawn street (KITTI K)"


# ---- the demo --------------------------------------------------------------------------


def _label(camera: dict) -> str:
    return (
        f"f={camera['f']:.3f} cx={camera['cx']:.3f} cy={camera['cy']:.3f} lam={camera['lam']:+.3f}"
    )


def contact_sheet(source: np.ndarray, warped: np.ndarray, cameras: list[dict]) -> np.ndarray:
    """The source on top (width 960), the variants below two per row at half size, labelled."""
    width = OUT_HW[1]
    top = cv2.resize(
        source, (width, round(source.shape[0] * width / source.shape[1])), cv2.INTER_AREA
    )
    cv2.putText(top, "source (pinhole)", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
    tiles = []
    for image, camera in zip(warped, cameras, strict=True):
        tile = cv2.resize(image, (width // 2, OUT_HW[0] // 2), interpolation=cv2.INTER_AREA)
        cv2.putText(
            tile,
            _label(camera),
            (6, 16),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.42,
            (255, 255, 0),
            1,
            cv2.LINE_AA,
        )
        tiles.append(tile)
    if len(tiles) % 2:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i : i + 2], axis=1) for i in range(0, len(tiles), 2)]
    return np.concatenate([top, *rows], axis=0)


def run(out_dir: Path, variants: int, seed: int) -> dict:
    """Synthesize ``variants`` cameras for the built-in image; write the sheet and the JSON."""
    import jax

    from jaxcal.synthesis.synth import SynthesisRanges, synthesize

    image, K, description = builtin_image()
    hw = image.shape[:2]
    synth = jax.jit(synthesize, static_argnames=("out_hw", "ranges", "variants"))
    start = time.perf_counter()
    warped, cameras = synth(jax.random.key(seed), image[None], K, OUT_HW, variants=variants)
    warped = np.asarray(warped)
    seconds = time.perf_counter() - start
    records = []
    for i in range(variants):
        camera = Camera(
            *(float(np.asarray(getattr(cameras, k))[i]) for k in ("f", "cx", "cy", "lam"))
        )
        records.append(
            {
                "index": i,
                "f": camera.f,
                "cx": camera.cx,
                "cy": camera.cy,
                "lam": camera.lam,
                "K": np.asarray(camera.K(OUT_HW)).round(4).tolist(),
            }
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    sheet = contact_sheet(image, (warped * 255).round().astype(np.uint8), records)
    sheet_path = out_dir / "synthesis.png"
    cv2.imwrite(str(sheet_path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    summary = {
        "version": 1,
        "source": {
            "image": description,
            "height": hw[0],
            "width": hw[1],
            "K": np.asarray(K).round(4).tolist(),
        },
        "output": {"height": OUT_HW[0], "width": OUT_HW[1]},
        "seed": seed,
        "ranges": {k: list(v) for k, v in vars(SynthesisRanges()).items()},
        "cameras": records,
    }
    json_path = out_dir / "cameras.json"
    json_path.write_text(json.dumps(summary, indent=1))
    print(
        f"source: {description}, {hw[1]}x{hw[0]}; {variants} variants at {OUT_HW[1]}x{OUT_HW[0]} "
        f"in {seconds:.2f} s (compile included)"
    )
    print(f"{'#':>3} {'f':>7} {'cx':>7} {'cy':>7} {'lam':>7} {'f_px':>8}")
    for record in records:
        print(
            f"{record['index']:>3} {record['f']:7.3f} {record['cx']:7.3f} {record['cy']:7.3f} "
            f"{record['lam']:+7.3f} {record['f'] * OUT_HW[1]:8.1f}"
        )
    print(f"wrote {sheet_path} and {json_path}")
    return summary


# ---- the augmentation's contact sheet (docs/augment.md) ----


def _tile(planes_or_image, label: str, *, zoom: int = 1) -> np.ndarray:
    import cv2

    image = np.asarray(planes_or_image)
    if image.shape[0] == 3:
        image = np.moveaxis(image, 0, -1)
    tile = np.round(np.clip(image, 0.0, 1.0) * 255).astype(np.uint8)
    if zoom > 1:
        tile = np.repeat(np.repeat(tile, zoom, axis=0), zoom, axis=1)
    tile = np.ascontiguousarray(tile)
    (text_w, text_h), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)
    cv2.rectangle(tile, (0, 0), (text_w + 8, text_h + 8), (0, 0, 0), -1)
    cv2.putText(
        tile, label, (4, text_h + 3), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 0), 1, cv2.LINE_AA
    )
    return tile


def augment_contact_sheet(seed: int = 0, *, hw=(128, 384), columns: int = 3, draws: int = 3):
    """The built-in calibrated image synthesized to ``columns`` random cameras at ``hw`` (top
    row), each augmented ``draws`` times with the default config (rows below), then a grid of
    2x zoomed crops with each transform alone at its strongest default. Returns ``uint8 RGB``."""
    import jax
    import jax.numpy as jnp

    from jaxcal.synthesis.augment import augment, showcase
    from jaxcal.synthesis.synth import synthesize

    source, K, _ = builtin_image()
    key_synth, key_augment = jax.random.split(jax.random.key(seed))
    images, _ = synthesize(key_synth, source[None], K, hw, variants=columns)
    rows = [[_tile(image, "synthesized") for image in images]]
    for draw in range(draws):
        augmented = augment(jax.random.fold_in(key_augment, draw), images)
        rows.append([_tile(image, f"augmented, draw {draw + 1}") for image in augmented])
    top = np.concatenate([np.concatenate(row, axis=1) for row in rows], axis=0)
    height, width = hw
    crop_h, crop_w = height // 2, width // 4
    y0, x0 = height // 4, (width - crop_w) // 2
    crop = jnp.moveaxis(images[0, y0 : y0 + crop_h, x0 : x0 + crop_w], -1, 0)
    tiles = [_tile(planes, label, zoom=2) for label, planes in showcase(crop).items()]
    per_row = top.shape[1] // tiles[0].shape[1]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % per_row)
    grid = [np.concatenate(tiles[i : i + per_row], axis=1) for i in range(0, len(tiles), per_row)]
    grid = np.concatenate(grid, axis=0)
    grid = np.pad(grid, ((0, 0), (0, top.shape[1] - grid.shape[1]), (0, 0)))
    return np.concatenate([top, np.full((6, top.shape[1], 3), 255, np.uint8), grid], axis=0)


def write_contact_sheet(path: Path, seed: int, hw: tuple[int, int]) -> None:
    sheet = augment_contact_sheet(seed, hw=hw)
    bgr = cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), bgr, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"{path}: could not write the contact sheet")
    print(f"wrote {path} ({sheet.shape[1]}x{sheet.shape[0]})")


def main(argv=None) -> int:
    from jaxcal import allocator

    allocator.tune()  # before the first computation: XLA's buffers (jaxcal.allocator)
    parser = argparse.ArgumentParser(
        prog="python -m jaxcal.demo",
        description="Synthesize randomly distorted training images from the built-in image.",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("jaxcal-demo"),
        help="output folder (default: ./jaxcal-demo)",
    )
    parser.add_argument("--variants", type=int, default=8, help="cameras to draw (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed (default 0)")
    parser.add_argument(
        "--augment-sheet", metavar="PNG", type=Path,
        help="instead: write a before/after contact sheet of the photometric augmentation",
    )  # fmt: skip
    parser.add_argument("--hw", type=int, nargs=2, default=(128, 384), metavar=("H", "W"),
                        help="the contact sheet's image size (default 128 384)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.variants < 1:
        parser.error("--variants must be >= 1")
    try:
        if args.augment_sheet is not None:
            write_contact_sheet(args.augment_sheet, args.seed, tuple(args.hw))
        else:
            run(args.out, args.variants, args.seed)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
