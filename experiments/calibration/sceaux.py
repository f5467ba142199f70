"""``python -m experiments.calibration.sceaux --source SRC --out DIR``: a calibrated folder of
narrow real photographs of a building, for choosing models (never a test set).

The 11 photographs of the Château de Sceaux that openMVG ships as its structure-from-motion
sample (repository ``openMVG/ImageDataset_SceauxCastle`` at ``fde7f5f``, ``images/``; Pierre
Moulon, 2012): one Kodak Z612 at one zoom, 2832 x 2128, a facade from 11 places around it, the
kind of view the ``places`` test photographs show. ``SRC`` is that ``images/`` folder (a clone's);
every file is checked against its sha256 first.

The dataset's ``K.txt`` (``f = 2905.88`` px, principal point at the centre) is the EXIF focal
length over a sensor width, not a calibration; so the label is the photographs' own bundle
adjustment: pycolmap's SIFT, every pair matched, incremental mapping with one shared COLMAP
``SIMPLE_DIVISION`` camera that starts from ``K.txt`` with ``k = 0`` and refines ``f`` and ``k``
(the principal point stays at the centre, COLMAP's default: 11 views do not fix it). The folder
gets the JPEGs as they are, ``calibration.json`` (the jaxcal JSON schema, one camera for all) and
``sceaux.json`` (the reconstruction: registered images, reprojection error, the camera's
standard deviations from the bundle adjustment's covariance, ``K.txt``'s reading beside it).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from experiments.calibration.middlebury import calibration_entry, write_calibration

SOURCE = "github:openMVG/ImageDataset_SceauxCastle@fde7f5f images/"
HW = (2128, 2832)
K_TXT_FOCAL_PX = 2905.88
SHA256 = {
    "100_7100.JPG": "b475a1f74cd54536b6fe186fb165431ef0ee502f56b0d9895d6da576e364ee1e",
    "100_7101.JPG": "05de696ef02054a3d22af94f48fa3cb88df801cfe48561ad82010a130f408723",
    "100_7102.JPG": "9c25103cf8411909773a189d524eb959a0f8a9ac74a1632b3ca343b605b7e034",
    "100_7103.JPG": "eebf00b09b773aff229e53c4d8c744c5f64f3c004fa8edece0f3d8c917a19411",
    "100_7104.JPG": "3b18d6112bb68aa15e1e20d3be234ea4fa88ecf349f42d89bd7830d75ebe4fc6",
    "100_7105.JPG": "e67d29ccf210fab3227fec99e5a32862d3266f81bf4694eeb30cbe984a0b309f",
    "100_7106.JPG": "83a977d2a1b5eb733c88bde10646e649ff87f75a94faa240354907920c070cda",
    "100_7107.JPG": "7719235b80e88646ae8dfd8fddfcfcb4a03d4ef9133a62a551004cd5ccfd86c5",
    "100_7108.JPG": "f1e6fd28a291337d578488a70c713f580d53f4d5073a66659a0d2401ff7071b2",
    "100_7109.JPG": "64ae29fe51d7f45f81edec73d9004d6c99e1c198192487aa9e3d00ff4cd3d433",
    "100_7110.JPG": "cdc7bd37efaf04e6c84f7cc3cafdf5e6890b01756c936d60faae53dab95bf8e9",
}


def read_photographs(source: Path) -> dict[str, bytes]:
    """The 11 JPEGs of ``source`` by name; ``ValueError`` naming the first missing or altered."""
    photos = {}
    for name, digest in SHA256.items():
        path = Path(source) / name
        if not path.is_file():
            raise ValueError(f"{path}: missing (SRC is the dataset's images/ folder)")
        data = path.read_bytes()
        if hashlib.sha256(data).hexdigest() != digest:
            raise ValueError(f"{path}: sha256 differs from the dataset's")
        photos[name] = data
    return photos


def self_calibrate(image_dir: Path, work: Path, seed: int = 0) -> dict:
    """The photographs' shared camera from their bundle adjustment (module docstring)."""
    from jaxcal.calibration.video.colmap import (
        CameraSpec,
        ColmapOptions,
        build_database,
        incremental_mapping,
        intrinsics_covariance,
        reprojection_error_px,
        verify_for_method,
    )

    names = sorted(SHA256)
    start = (K_TXT_FOCAL_PX, HW[1] / 2, HW[0] / 2, 0.0)
    spec = CameraSpec("SIMPLE_DIVISION", start, refine=True)
    # Sequential pairs with an overlap past the last image: every pair is matched.
    options = ColmapOptions(overlap=len(names), max_features=8192)
    db = work / "database.db"
    database = build_database(image_dir, names, db, HW, spec, options)
    verified = verify_for_method(db, db, HW, spec, options)
    models = incremental_mapping(db, image_dir, work / "sparse", spec, seed, options)
    if not models or models[0].num_reg_images() < len(names) - 2:
        registered = models[0].num_reg_images() if models else 0
        raise RuntimeError(f"bundle adjustment registered {registered} of {len(names)} images")
    model = models[0]
    (camera,) = model.cameras.values()
    covariance = intrinsics_covariance(model, spec)
    std = None if covariance is None else np.sqrt(np.diag(covariance)).tolist()
    return {
        "colmap_params": [float(p) for p in camera.params],
        "colmap_params_std": std,
        "registered": int(model.num_reg_images()),
        "points": int(model.num_points3D()),
        "reprojection_error_px": reprojection_error_px(model),
        "matched_pairs": database["matched_pairs"],
        "verified_pairs": verified["verified_pairs"],
    }


def write_folder(source: Path, out: Path) -> dict:
    """The photographs in ``out`` with ``calibration.json`` and ``sceaux.json``; returns the
    latter."""
    from jaxcal.geometry.camera import Camera

    photos = read_photographs(source)
    with tempfile.TemporaryDirectory() as work:  # the folder is written once the label exists
        images = Path(work) / "images"
        images.mkdir()
        for name, data in photos.items():
            (images / name).write_bytes(data)
        reconstruction = self_calibrate(images, Path(work))
    out.mkdir(parents=True, exist_ok=True)
    for name, data in photos.items():
        (out / name).write_bytes(data)
    camera = Camera.from_colmap(reconstruction["colmap_params"], HW)
    write_calibration(out, [calibration_entry(name, HW, camera) for name in photos])
    report = {
        "source": SOURCE,
        "camera": {n: float(getattr(camera, n)) for n in ("f", "cx", "cy", "lam")},
        "k_txt_f": K_TXT_FOCAL_PX / HW[1],
        **reconstruction,
    }
    (out / "sceaux.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.calibration.sceaux")
    parser.add_argument("--source", type=Path, required=True, help="the dataset's images/ folder")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        report = write_folder(args.source, args.out)
    except (ValueError, RuntimeError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    c = report["camera"]
    print(
        f"{report['registered']} of {len(SHA256)} registered, "
        f"{report['reprojection_error_px']:.2f} px; f {c['f']:.4f} "
        f"(K.txt {report['k_txt_f']:.4f}), lam {c['lam']:+.4f}; "
        f"wrote {len(SHA256)} calibrated images to {args.out}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
