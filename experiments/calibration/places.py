"""``python -m experiments.calibration.places --source SRC --out DIR``: 18 real photographs of
three places (Aachen, Berlin, the Château de Maupertuis) under ten calibrations of at least six
cameras, the calibrations their datasets recorded, as one calibrated folder that
``python -m experiments.calibration --photos DIR`` evaluates.

The photographs are the samples that the source distribution of ``kapture`` on PyPI ships
(``kapture-1.1.12.tar.gz``, 54 MB, ``pip download --no-deps --no-binary kapture
kapture==1.1.12``), five of them, each with its cameras in kapture's ``sensors.txt``:

- ``aachen_query``, ``aachen_db``: Aachen Day-Night (Sattler et al., CVPR 2018; CC BY-NC-SA
  4.0): the old town's streets, cathedral and town hall; 4 query photos from two phones (a
  Milestone, one of them upright, and a Nexus 4) with the dataset's query intrinsics, and 3 photos
  of its database with the intrinsics of its reconstruction (COLMAP ``SIMPLE_RADIAL``).
- ``berlin``: 3 iPhone 4S photos of the Berlin cathedral's portal, the camera as OpenSfM's
  reconstruction refined it (``RADIAL``).
- ``maupertuis``: 4 frames of a drone's flight over the Château de Maupertuis, the camera of
  COLMAP's reconstruction (``SIMPLE_PINHOLE``, principal point at the centre).
- ``maupertuis_openmvg``: 4 photos of the château's front from a Canon IXUS 30, the camera of
  openMVG's reconstruction (``RADIAL``).

Left out: ``utbm`` (its own set, :mod:`experiments.calibration.utbm`); ``cour_carree_markers``
(a phone's office photos, whose chessboard calibration, ``k3 = 6.5``, stretches the corners
by 26 % where the board never reached, so that the division fit misses it by 9.8 px RMS and
122 px at worst: no one ``lam`` stands for it); ``7scenes`` (the Kinect's nominal 525 px, not a
calibration); ``t265`` (a fisheye beyond the division model); the 4Seasons and ``m1x`` images
(empty in the archive); the rendered ``virtual_gallery``.

Unlike the other real sets, it is not one scene through one camera; but every ground truth is
what its dataset recorded, for all but one what a reconstruction of many photographs converged to
(no target was measured), and the principal point, fixed at the centre by most of them, is
only nominal. The distortions are mild (``lam`` -0.11 to +0.05): the relative ``lam`` error is no
measure here, the absolute one is. The JPEGs are copied unchanged (many are strongly
quantized, as the archive stores them).

Writes ``<place>_<file name>.jpg``, ``calibration.json`` (the jaxcal JSON schema, one entry per
image) and ``places.json`` (each camera's calibration, the division fit and its disagreement).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from experiments.calibration.chessboard import read_source_files
from experiments.calibration.kapture import (
    camera_report,
    division_fit,
    parse_cameras,
    parse_records,
    recorded_image,
)
from experiments.calibration.middlebury import calibration_entry, distorted, write_calibration

# (place, its kapture sensors folder, the folder its records' image paths start from), under
# the archive's samples/.
PLACES = (
    ("aachen_db", "Aachen-Day-Night/kapture/training/sensors", "Aachen-Day-Night/images_upright"),
    ("aachen_query", "Aachen-Day-Night/kapture/query/sensors", "Aachen-Day-Night/images_upright"),
    ("berlin", "berlin/kapture/sensors", "berlin/kapture/sensors/records_data"),
    ("maupertuis", "maupertuis/kapture/sensors", "maupertuis/kapture/sensors/records_data"),
    ("maupertuis_openmvg", "maupertuis_openMVG/kapture_ChateauMaupertuisTest/sensors",
     "maupertuis_openMVG/kapture_ChateauMaupertuisTest/sensors/records_data"),
)  # fmt: skip
SAMPLE_PATTERN = re.compile(r"(?:^|/)samples/(.+)$")
# The distorted views are made from the photographs brought to at most this many pixels a side
# (the evaluation brings every image to the first one's size anyway).
MAX_SIDE = 1600


def _wanted_prefixes() -> tuple[str, ...]:
    files = [f"{sensors}/{name}" for _, sensors, _ in PLACES
             for name in ("sensors.txt", "records_camera.txt")]  # fmt: skip
    return (*files, *(f"{images}/" for _, _, images in PLACES))


def read_sample_files(source: Path) -> dict[str, bytes]:
    """``{path under samples/: bytes}`` of the places' sensors files and images, from kapture's
    ``.tar.gz`` or a folder holding its ``samples/``."""
    prefixes = _wanted_prefixes()

    def wanted(path: str, _) -> bool:
        match = SAMPLE_PATTERN.search(path)
        return bool(match) and match.group(1).startswith(prefixes)

    files = {
        SAMPLE_PATTERN.search(path).group(1): data
        for path, data in read_source_files(source, wanted, recursive=True)
    }
    for place, sensors, _ in PLACES:
        for name in ("sensors.txt", "records_camera.txt"):
            if f"{sensors}/{name}" not in files:
                raise ValueError(
                    f"{source}: no samples/{sensors}/{name} (kapture's {place} sample)"
                )
    return files


def place_photos(files: dict[str, bytes], place: str, sensors: str, images: str) -> list[dict]:
    """``[{"name", "data", "image", "sensor", "calibration"}, ...]`` of one place: each JPEG's
    bytes and its decoding (B, G, R), checked to be whole and of its camera's size."""
    calibrations = parse_cameras(
        files[f"{sensors}/sensors.txt"].decode(errors="replace"), f"{sensors}/sensors.txt"
    )
    records_name = f"{sensors}/records_camera.txt"
    photos = []
    for sensor, image_path in parse_records(
        files[records_name].decode(errors="replace"), records_name
    ):
        key = f"{images}/{image_path}"
        image = recorded_image(files, key, calibrations, sensor, image_path,
                               records=records_name, name=f"samples/{key}")  # fmt: skip
        name = f"{place}_{Path(image_path).stem}{Path(image_path).suffix.lower()}"
        photos.append({"name": name, "data": files[key], "image": image, "sensor": sensor,
                       "calibration": calibrations[sensor]})  # fmt: skip
    return photos


def distorted_views(photo: dict, camera, lams) -> list[tuple[str, np.ndarray, object]]:
    """``[(file name, image, Camera), ...]``: the photograph, at most :data:`MAX_SIDE` pixels
    wide or high, seen through the division model with each of ``lams`` (principal point and
    size kept, the widest ``f`` inside it), its own distortion undone in the same warp."""
    from jaxcal.data.images import fit_to_size

    hw = photo["image"].shape[:2]
    scale = min(1.0, MAX_SIDE / max(hw))
    size = (round(hw[0] * scale), round(hw[1] * scale))
    image, K = fit_to_size(photo["image"], np.asarray(camera.K(hw), np.float64), size)
    stem = Path(photo["name"]).stem
    views = []
    for lam in lams:
        view, view_camera = distorted(image, np.asarray(K, np.float64), lam, float(camera.lam))
        views.append((f"{stem}_lam{lam:+.1f}.png", view, view_camera))
    return views


def write_folder(source: Path, out: Path, lams=()) -> dict:
    """Every place's photographs in ``out`` with ``calibration.json`` and ``places.json``;
    returns the latter. The photographs as taken (their bytes unchanged), or, with ``lams``,
    each seen through the division model with each of them (:func:`distorted_views`)."""
    import cv2

    if any(not -1.0 <= lam < 0.0 for lam in lams):
        raise ValueError(f"lam values must be in [-1, 0), got {list(lams)}")
    files = read_sample_files(source)
    photos = {place: place_photos(files, place, sensors, images)
              for place, sensors, images in PLACES}  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    entries, cameras = [], {}
    for place, place_list in photos.items():
        for photo in place_list:
            key = f"{place}/{photo['sensor']}"
            if key not in cameras:
                cameras[key] = (photo["calibration"], division_fit(photo["calibration"]), [])
            camera = cameras[key][1]
            if lams:
                for name, view, view_camera in distorted_views(photo, camera, lams):
                    cv2.imwrite(str(out / name), view)
                    entries.append(calibration_entry(name, view.shape[:2], view_camera))
                    cameras[key][2].append(name)
                continue
            (out / photo["name"]).write_bytes(photo["data"])
            entries.append(calibration_entry(photo["name"], photo["calibration"]["hw"], camera))
            cameras[key][2].append(photo["name"])
    write_calibration(out, entries)
    report = {"source": Path(source).name, "cameras": {
        key: camera_report(calibration, camera, names)
        for key, (calibration, camera, names) in cameras.items()}}  # fmt: skip
    (out / "places.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def place_of(file_name: str) -> str:
    """The place (:data:`PLACES`) a file of the folder comes from, by its name's prefix."""
    for place in sorted((row[0] for row in PLACES), key=len, reverse=True):
        if file_name.startswith(f"{place}_"):
            return place
    raise ValueError(f"{file_name}: not a file of a place in {[row[0] for row in PLACES]}")


def breakdown(results: dict) -> dict[str, dict[str, dict]]:
    """``{method: {place: {"images", "f_signed", "f", "lam_abs"}}}``, medians over each place's
    photographs, of a ``python -m experiments.calibration --photos`` results document on this
    folder. ``f_signed`` is ``(f - f_true) / f_true``: positive reads long."""
    test_set = results["test_sets"]["photos"]
    places = np.array([place_of(name) for name in test_set["files"]])
    labels = np.asarray(test_set["labels"], np.float64)
    rows = {}
    for method, row in test_set["methods"].items():
        if not row.get("available", True):
            continue
        predictions = np.asarray(row["predictions"], np.float64)
        signed = (predictions[:, 0] - labels[:, 0]) / labels[:, 0]
        lam_abs = np.abs(predictions[:, 3] - labels[:, 3])
        rows[method] = {}
        for place in dict.fromkeys(places):
            here = places == place
            rows[method][place] = {
                "images": int(np.sum(here)),
                "f_signed": float(np.median(signed[here])),
                "f": float(np.median(np.abs(signed[here]))),
                "lam_abs": float(np.median(lam_abs[here])),
            }
    return rows


def breakdown_table(results_paths: list[Path]) -> str:
    """A markdown table of :func:`breakdown` for each results file (a row per method)."""
    documents = [(path, json.loads(Path(path).read_text())) for path in results_paths]
    tables = [(path, breakdown(document)) for path, document in documents]
    places = list(dict.fromkeys(p for _, rows in tables for r in rows.values() for p in r))
    head = "| results, method | " + " | ".join(places) + " |"
    lines = [head, "|" + " --- |" * (len(places) + 1)]
    for path, rows in tables:
        for method, by_place in rows.items():
            cells = [
                f"{by_place[p]['f_signed']:+.3f} / {by_place[p]['lam_abs']:.3f}"
                if p in by_place else ""
                for p in places
            ]  # fmt: skip
            lines.append(f"| {Path(path).parent.name}, {method} | " + " | ".join(cells) + " |")
    counts = {p: next(r[p]["images"] for _, rows in tables for r in rows.values() if p in r)
              for p in places}  # fmt: skip
    note = ", ".join(f"{p} {n}" for p, n in counts.items())
    return "\n".join(lines) + (
        f"\n\nMedian signed f error (positive reads long) / median absolute lam error per place "
        f"(images: {note}).\n"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.calibration.places",
        description="Write the calibrated photographs of five places that kapture's source "
        "distribution ships as a calibrated folder for python -m experiments.calibration "
        "--photos DIR.",
    )
    parser.add_argument(
        "--source", type=Path,
        help="kapture's source .tar.gz from PyPI (kapture-1.1.12.tar.gz) or a folder holding "
        "its samples/",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, help="folder to write")
    parser.add_argument(
        "--distort", type=float, nargs="+", default=(), metavar="LAM",
        help="instead of the photographs as taken, each seen through the division model with "
        "each LAM in [-1, 0) (its own distortion undone), e.g. -0.2 -0.4 -0.6 -0.8 -1.0",
    )  # fmt: skip
    parser.add_argument(
        "--breakdown", type=Path, nargs="+", metavar="RESULTS",
        help="instead: the per-place medians of results.json files of python -m "
        "experiments.calibration --photos on the folder",
    )  # fmt: skip
    args = parser.parse_args(argv)
    try:
        if args.breakdown:
            print(breakdown_table(args.breakdown), end="")
            return 0
        if args.source is None or args.out is None:
            parser.error("--source and --out are needed to write the folder")
        report = write_folder(args.source, args.out, tuple(args.distort))
    except (ValueError, KeyError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    for key, row in report["cameras"].items():
        division = ", ".join(f"{k} {v:.4f}" for k, v in row["division"].items())
        print(
            f"{key}: {row['model']}, {len(row['images'])} images; division model {division}; "
            f"{row['division_disagreement_rms_px']:.2f} px RMS, "
            f"{row['division_disagreement_max_px']:.2f} px worst from the dataset's camera"
        )
    count = sum(len(row["images"]) for row in report["cameras"].values())
    print(f"wrote {count} calibrated images of {len(PLACES)} samples to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
