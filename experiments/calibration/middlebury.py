"""``python -m experiments.calibration.middlebury --out DIR``: real calibrated photographs, as a
calibrated folder that ``python -m experiments.calibration --photos DIR`` evaluates.

The photographs are the Middlebury 2014 "Motorcycle" stereo pair (Scharstein et al., GCPR 2014)
in the 741 x 500 copies that scikit-image ships (``skimage/data``, a 4x area reduction of the
dataset's images), with the dataset's calibration for that size (scikit-image's
``stereo_motorcycle`` documents it): focal length 994.978 px, principal point (311.193, 254.877)
in the left image and 31.086 px further right in the right one. The pair is rectified, so the
photographs as taken are pinhole images (``lam = 0``; ``f = 1.343``, a 41-degree view, and
``cx = 0.42`` / ``0.46``, outside the synthesis's ``[0.45, 0.55]``).

Beside them, each photograph is warped by the division model to each ``lam`` of ``--lam`` at the
widest focal length that keeps every pixel inside the photograph
(:func:`jaxcal.synthesis.synth.min_feasible_focal`), the principal point and the size kept: real
image content with a known synthetic distortion, which is how the paper made its training data from
KITTI's photographs. A network trained on rendered streets meets a real indoor scene here.

Writes the PNGs and ``calibration.json`` (the jaxcal JSON schema, one entry per image).
"""

from __future__ import annotations

import argparse
import importlib.resources
import json
import sys
from pathlib import Path

import numpy as np

# (file in skimage/data, focal length px, principal point x, y px) for the 741 x 500 images.
PHOTOS = (
    ("motorcycle_left.png", 994.978, 311.193, 254.877),
    ("motorcycle_right.png", 994.978, 311.193 + 31.086, 254.877),
)
LAMS = (-0.2, -0.4, -0.6, -0.8, -1.0)


def photo(name: str) -> np.ndarray:
    """One of :data:`PHOTOS` as ``(H, W, 3)`` uint8 RGB, from the installed scikit-image."""
    from jaxcal.data.images import read_image

    try:
        folder = importlib.resources.files("skimage") / "data"
    except ModuleNotFoundError:
        raise ValueError(
            "the Middlebury photographs come with scikit-image: pip install -e '.[experiments]'"
        ) from None
    return read_image(Path(str(folder / name)))


def distorted(image: np.ndarray, K: np.ndarray, lam: float, source_lam: float = 0.0):
    """``(image uint8, Camera)``: ``image`` seen through the division model with ``lam``, the
    principal point and size kept, at the smallest ``f`` that samples only inside it.

    ``image`` is a photograph through ``K`` with the division distortion ``source_lam`` (0: a
    pinhole image): each output pixel's ray is projected through that distortion into it, so a
    mildly distorted photograph gives the same view as its pinhole original would, in one
    resampling."""
    import jax.numpy as jnp

    from jaxcal.geometry.camera import Camera
    from jaxcal.geometry.twoview import distort_points
    from jaxcal.geometry.warp import distortion_map, sample_image_stack
    from jaxcal.synthesis.synth import min_feasible_focal

    hw = image.shape[:2]
    f_px, cx_px, cy_px = float(K[0, 0]), float(K[0, 2]), float(K[1, 2])
    cx, cy = cx_px / hw[1], cy_px / hw[0]
    # Exact for a pinhole source; a distorted one may need a slightly narrower view.
    f = float(min_feasible_focal(K, hw, cx, cy, lam, out_hw=hw))
    for _ in range(40):
        camera = Camera(*(jnp.float32(v) for v in (f, cx, cy, lam)))
        x, y, ray_valid = distortion_map(K, camera, hw)
        x, y, ray_valid = (
            np.asarray(x, np.float64),
            np.asarray(y, np.float64),
            np.asarray(ray_valid),
        )
        if source_lam != 0.0:
            rays = np.stack([(x - cx_px) / f_px, (y - cy_px) / f_px], axis=-1)
            s_d, root_valid = distort_points(rays.reshape(-1, 2), source_lam)
            x, y = np.moveaxis(s_d.reshape(rays.shape) * f_px + (cx_px, cy_px), -1, 0)
            ray_valid = ray_valid & root_valid.reshape(x.shape)
        warped, valid = sample_image_stack(image[None], 0, jnp.asarray(x, jnp.float32),
                                           jnp.asarray(y, jnp.float32))  # fmt: skip
        if bool(np.all(ray_valid & np.asarray(valid))):
            return np.asarray(
                np.clip(np.round(np.asarray(warped) * 255.0), 0, 255), np.uint8
            ), camera
        if source_lam == 0.0:
            break
        f *= 1.01
    raise ValueError(f"lam = {lam}: the warp reaches outside the photograph")


def calibration_entry(path: str, hw, camera) -> dict:
    f, cx, cy, lam = (float(getattr(camera, n)) for n in ("f", "cx", "cy", "lam"))
    height, width = hw
    K = np.asarray(camera.K(hw), np.float64).tolist()
    return {"path": path, "width": width, "height": height, "f": f, "cx": cx, "cy": cy,
            "lam": lam, "K": K}  # fmt: skip


def write_calibration(out: Path, entries: list[dict]) -> dict:
    """``out/calibration.json`` holding ``entries`` (:func:`calibration_entry`); returns it."""
    calibration = {"version": 1, "images": entries}
    (out / "calibration.json").write_text(json.dumps(calibration, indent=1) + "\n")
    return calibration


def write_folder(out: Path, lams=LAMS) -> dict:
    """The photographs and their distorted views in ``out`` with ``calibration.json``."""
    import cv2

    from jaxcal.geometry.camera import Camera

    if any(not -1.0 <= lam < 0.0 for lam in lams):
        raise ValueError(f"lam values must be in [-1, 0), got {list(lams)}")
    out.mkdir(parents=True, exist_ok=True)
    entries = []
    for name, f_px, cx_px, cy_px in PHOTOS:
        image = photo(name)
        hw = image.shape[:2]
        K = np.array([[f_px, 0, cx_px], [0, f_px, cy_px], [0, 0, 1]], np.float32)
        views = [(name, image, Camera.from_K(K, hw))]
        for lam in lams:
            warped, camera = distorted(image, K, lam)
            views.append((f"{Path(name).stem}_lam{lam:+.1f}.png", warped, camera))
        for file_name, view, camera in views:
            cv2.imwrite(str(out / file_name), cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
            entries.append(calibration_entry(file_name, hw, camera))
    return write_calibration(out, entries)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.calibration.middlebury",
        description="Write the Middlebury Motorcycle photographs (as taken and distorted) and "
        "their calibration to a folder for python -m experiments.calibration --photos DIR.",
    )
    parser.add_argument("--out", type=Path, required=True, help="folder to write")
    parser.add_argument("--lam", type=float, nargs="*", default=list(LAMS), help="distortions")
    args = parser.parse_args(argv)
    try:
        calibration = write_folder(args.out, tuple(args.lam))
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    print(f"wrote {len(calibration['images'])} calibrated images to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
