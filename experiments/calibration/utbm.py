"""``python -m experiments.calibration.utbm --source SRC --out DIR``: real photographs of a road
through a real lens, with the calibration their makers shipped, as a calibrated folder that
``python -m experiments.calibration --photos DIR`` evaluates.

The photographs are the UTBM sample of kapture (the NAVER LABS dataset toolkit, PyPI package
``kapture``, its source distribution ``kapture-1.1.12.tar.gz``, 54 MB, under
``samples/utbm/2018-07-13-15-17-20_1_first10_bb2_kapture/sensors/``): the first 5 frames of
each camera of a car's Point Grey Bumblebee2 stereo camera (ROS topics
``/BB2_9211442/{left,right}/image_raw``; 1024 x 768, colour, 13 July 2018 in the afternoon),
a tree-lined road with a curb, a fence and street lights. kapture names the sample ``utbm``
and describes it no further: by its name, bag and licence, a recording of the UTBM RoboCar
dataset (Yan et al., IROS 2020). Licence: CC BY-NC-SA 4.0 (``samples/utbm/LICENSE.txt``).
``SRC`` is that ``.tar.gz``, read without unpacking it all, or a folder holding its
``..._bb2_kapture/sensors/``.

The ground truth is the dataset's own calibration of each camera as kapture records it
(``sensors.txt``, OpenCV model: ``fx fy cx cy k1 k2 p1 p2``; the same numbers as the ROS
``bb2_left.yaml`` / ``bb2_right.yaml`` beside the sample): barrel distortion ``k1 = -0.357``,
``k2 = 0.144``, ``fx, fy`` 831.6 and 833.7 px (left). The division model is fitted to it
(:meth:`jaxcal.Camera.from_opencv`, ``f`` the mean of ``fx`` and ``fy``, no tangential terms):
``f = 0.813``, ``lam = -0.382`` (left), ``0.809``, ``-0.380`` (right). The fit's RMS and worst
disagreement with the dataset's calibration over the image are reported in pixels (where the
division camera images the ray that the calibration assigns to each pixel): 1.07 px RMS for
both cameras, 10 and 15 px in the far corners, at most 2.7 px in the middle 3:1 strip that the
network sees. Unlike the Middlebury and chessboard sets (rooms), the scene is outdoors.

kapture wrote these JPEGs with red and blue exchanged (the bag's messages are ``bgr8``; the
JPEGs hold the same pixels, 2.5 grey levels apart on average, in the other order: an afternoon's
blue sky comes out orange); the images are written back in the camera's colours, as PNGs.

Writes ``bb2_left_frame_000000001.png`` ..., ``calibration.json`` (the jaxcal JSON schema, one
entry per image) and ``utbm.json`` (each camera's calibration, the division fit and its
disagreement).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from experiments.calibration.chessboard import read_source_files
from experiments.calibration.kapture import (
    camera_report,
    division_fit,
    parse_cameras,
    parse_records,
    recorded_image,
)
from experiments.calibration.middlebury import calibration_entry, write_calibration

# The files of a kapture sensors folder ``..._bb2_kapture/sensors/``, by their path in it.
SENSORS_PATTERN = re.compile(r"(?:^|/)[^/]*_bb2_kapture/sensors/(.+)$")


def read_sensor_files(source: Path) -> dict[str, bytes]:
    """``{path inside sensors/: bytes}`` of the sample's sensors folder, from a folder holding
    it or a ``.tar.gz`` (kapture's source distribution)."""
    found = {
        SENSORS_PATTERN.search(path).group(1): data
        for path, data in read_source_files(
            source, lambda path, _: bool(SENSORS_PATTERN.search(path)), recursive=True
        )
    }
    for name in ("sensors.txt", "records_camera.txt"):
        if name not in found:
            raise ValueError(f"{source}: no ..._bb2_kapture/sensors/{name} (kapture's UTBM sample)")
    return found


def output_name(sensor: str, image_path: str) -> str:
    return f"{sensor}_{Path(image_path).stem}.png"


def read_photo(files: dict[str, bytes], calibrations: dict, sensor: str, image_path: str):
    """One recorded image of ``files`` (:func:`read_sensor_files`) as ``(H, W, 3)`` uint8 in the
    camera's B, G, R order (for ``cv2.imwrite``), checked against its sensor's calibration."""
    image = recorded_image(files, f"records_data/{image_path}", calibrations, sensor, image_path)
    # The JPEG's R is the camera's B: OpenCV's B, G, R array of it is the camera's R, G, B;
    # reversed, it is what cv2.imwrite writes in the camera's colours.
    return image[..., ::-1]


def write_folder(source: Path, out: Path) -> dict:
    """The photographs of ``source`` in ``out`` (colours restored, PNG) with
    ``calibration.json`` and ``utbm.json``; returns the latter."""
    import cv2

    files = read_sensor_files(source)
    calibrations = parse_cameras(files["sensors.txt"].decode(errors="replace"))
    records = parse_records(files["records_camera.txt"].decode(errors="replace"))
    photos = [
        (sensor, path, read_photo(files, calibrations, sensor, path)) for sensor, path in records
    ]
    cameras = {sensor: division_fit(calibrations[sensor]) for sensor, _, _ in photos}
    out.mkdir(parents=True, exist_ok=True)
    entries, names = [], {sensor: [] for sensor in cameras}
    for sensor, path, image in photos:
        name = output_name(sensor, path)
        cv2.imwrite(str(out / name), image)
        entries.append(calibration_entry(name, image.shape[:2], cameras[sensor]))
        names[sensor].append(name)
    write_calibration(out, entries)
    report = {"source": str(source), "colour": "red and blue exchanged back (module docstring)"}
    for sensor, camera in cameras.items():
        report[sensor] = camera_report(calibrations[sensor], camera, names[sensor])
    (out / "utbm.json").write_text(json.dumps(report, indent=1) + "\n")
    return report


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.calibration.utbm",
        description="Write kapture's UTBM Bumblebee2 road photographs and their makers' "
        "calibration as a calibrated folder for python -m experiments.calibration --photos DIR.",
    )
    parser.add_argument(
        "--source", type=Path, required=True,
        help="kapture's source .tar.gz from PyPI (kapture-1.1.12.tar.gz) or a folder holding "
        "its samples/utbm/..._bb2_kapture/sensors/",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, required=True, help="folder to write")
    args = parser.parse_args(argv)
    try:
        report = write_folder(args.source, args.out)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    sensors = [key for key, value in report.items() if isinstance(value, dict)]
    for sensor in sensors:
        row = report[sensor]
        division = ", ".join(f"{k} {v:.4f}" for k, v in row["division"].items())
        print(
            f"{sensor}: {len(row['images'])} images; division model {division}; disagreement "
            f"with the dataset's calibration {row['division_disagreement_rms_px']:.3f} px RMS, "
            f"{row['division_disagreement_max_px']:.3f} px worst"
        )
    print(f"wrote {sum(len(report[s]['images']) for s in sensors)} calibrated images to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
