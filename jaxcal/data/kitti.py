"""KITTI Raw: calibration and OXTS files, drive layouts, the paper's splits, a data source.

Layouts (the KITTI Raw downloads, unpacked under one root):

- synced + rectified: ``DATE/DATE_drive_NNNN_sync/image_0X/data/%010d.png`` with
  ``DATE/calib_cam_to_cam.txt``. Images are undistorted and rectified; ``K`` is the left 3x3
  block of ``P_rect_0X`` (given for the ``S_rect_0X`` image size, rescaled if the files on disk
  have another size).
- unsynced + unrectified ("extract"): ``DATE/DATE_drive_NNNN_extract/image_0X/data/*.png``.
  Images keep the lens distortion; OpenCV's ``K_0X``, ``D_0X`` (for ``S_0X``) are converted to
  the one-parameter division model by :meth:`jaxcal.geometry.camera.Camera.from_opencv`, as the
  paper did for its test sequence: elements then carry ``"lam"`` next to the pinhole ``"K"``.

Camera poses (ground truth for SLAM) come from OXTS, as pykitti computes them: a Mercator
projection with scale ``s = cos(lat0)``, ``t = (s lon pi r / 180, s r ln tan((90 + lat) pi / 360),
alt)`` with ``r = 6378137`` m, and ``R = Rz(yaw) Ry(pitch) Rx(roll)``, relative to the first
frame's position. The IMU-to-camera transform is ``T_cam_velo T_velo_imu`` from
``calib_velo_to_cam.txt`` and ``calib_imu_to_velo.txt``, where ``T_cam_velo`` reaches the
rectified camera X as ``[I | K^-1 p4] R_rect_00 T_cam0_velo`` (``p4`` the last column of
``P_rect_0X``) and the unrectified camera X as ``[R_0X | T_0X] T_cam0_velo``. Without those files
the nominal axis change (IMU x forward, y left, z up -> camera x right, y down, z forward) is used,
with a warning, and :attr:`KittiDrive.pose_source` says so. Poses are camera-to-world, ``(N, 4,
4)`` float64, with the world the first frame's camera (x right, y down, z forward). Frames and
OXTS records pair one to one in the synced layout (a count mismatch is an error); in the extract
layout, where OXTS has its own clock, each frame takes the OXTS record nearest in time.

The paper's splits (Zhuang et al. 2019, Sec. IV-A): train on every drive of KITTI Raw's "City"
and "Residential" categories except the mostly static ``2011_09_26`` 0017, 0018, 0057, 0060 and
``2011_09_28`` 0001, and the validation and test drives; validate on ``2011_09_29_drive_0071``;
test on ``2011_10_03_drive_0027`` (unrectified, ground truth ``lam = -0.39``). KITTI's files do
not record categories: :data:`CITY_DRIVES` and :data:`RESIDENTIAL_DRIVES` are the drives listed
under "City" and "Residential" on the KITTI Raw data page
(www.cvlibs.net/datasets/kitti/raw_data.php). They give the paper's count: 28 City and 21
Residential drives, less 5 static, 1 validation and 1 test drive, leave 42 for training.
"""

from __future__ import annotations

import bisect
import dataclasses
import datetime
import math
import os
import warnings
from pathlib import Path

import numpy as np

from jaxcal.data.images import (
    FileRecords,
    check_on_error,
    division_from_opencv,
    fit_to_size,
    key_error,
    read_image,
    resize_K,
)
from jaxcal.validation import check_size

# ---- the paper's splits ---------------------------------------------------------------------


def _drives(date: str, numbers: str) -> tuple[str, ...]:
    return tuple(f"{date}_drive_{int(n):04d}" for n in numbers.split())


CITY_DRIVES = (
    _drives(
        "2011_09_26",
        "1 2 5 9 11 13 14 17 18 48 51 56 57 59 60 84 91 93 95 96 104 106 113 117",
    )
    + _drives("2011_09_28", "1 2")
    + _drives("2011_09_29", "26 71")
)
RESIDENTIAL_DRIVES = (
    _drives("2011_09_26", "19 20 22 23 35 36 39 46 61 64 79 86 87")
    + _drives("2011_09_30", "18 20 27 28 33 34")
    + _drives("2011_10_03", "27 34")
)
STATIC_DRIVES = _drives("2011_09_26", "17 18 57 60") + _drives("2011_09_28", "1")
VALIDATION_DRIVES = ("2011_09_29_drive_0071",)
TEST_DRIVES = ("2011_10_03_drive_0027",)
_HELD_OUT = set(STATIC_DRIVES) | set(VALIDATION_DRIVES) | set(TEST_DRIVES)
PAPER_SPLITS = {
    "train": tuple(d for d in CITY_DRIVES + RESIDENTIAL_DRIVES if d not in _HELD_OUT),
    "val": VALIDATION_DRIVES,
    "test": TEST_DRIVES,
}
# The layout each split is read in by default: the test drive is the paper's distorted one.
SPLIT_LAYOUTS = {"train": "sync", "val": "sync", "test": "extract"}
LAYOUTS = ("sync", "extract")
EARTH_RADIUS_M = 6378137.0
OXTS_FIELDS = 30

# IMU axes (x forward, y left, z up) expressed in camera axes (x right, y down, z forward).
NOMINAL_CAMERA_FROM_IMU = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


# ---- file formats ---------------------------------------------------------------------------


class CalibFile(dict):
    """``{key: float64 array}`` of a KITTI calibration file, with its ``path`` and ``text``."""

    def __init__(self, path: Path, text: str):
        super().__init__()
        self.path, self.text = path, text


def read_calib_file(path: str | os.PathLike) -> CalibFile:
    """A KITTI ``key: v v v`` calibration file -> ``{key: float64 array}`` (``calib_time`` a str).

    A malformed line raises ``ValueError`` naming the file, the line and the key."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: calibration file not found") from None
    values = CalibFile(path, text)
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, colon, rest = line.partition(":")
        key = key.strip()
        if not colon or not key:
            raise ValueError(f"{path}:{number}: expected 'key: values', got {line!r}")
        if key == "calib_time":
            values[key] = rest.strip()
            continue
        try:
            values[key] = np.array([float(v) for v in rest.split()], np.float64)
        except ValueError:
            raise ValueError(
                f"{path}:{number}: key {key!r}: expected numbers, got {rest.strip()!r}"
            ) from None
    return values


def calib_matrix(calib: CalibFile, key: str, shape: tuple[int, ...]) -> np.ndarray:
    """``calib[key]`` reshaped to ``shape``; a missing key or wrong count names file, key, line."""
    if key not in calib:
        raise key_error(calib.path, calib.text, key, "missing")
    value = calib[key]
    if value.size != math.prod(shape):
        problem = f"expected {math.prod(shape)} numbers, got {value.size}"
        raise key_error(calib.path, calib.text, key, problem)
    return value.reshape(shape)


def rigid(calib: CalibFile, rotation_key: str = "R", translation_key: str = "T") -> np.ndarray:
    """The 4x4 transform ``[R | T]`` of a calibration file."""
    transform = np.eye(4)
    transform[:3, :3] = calib_matrix(calib, rotation_key, (3, 3))
    transform[:3, 3] = calib_matrix(calib, translation_key, (3,))
    return transform


def read_timestamps(path: str | os.PathLike) -> np.ndarray:
    """``timestamps.txt`` (``YYYY-MM-DD hh:mm:ss.fffffffff`` lines) -> seconds ``(N,)`` float64,
    counted from midnight of the first line's day."""
    path = Path(path)
    seconds, first_day = [], None
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            day_text, clock = line.split()
            day = datetime.date.fromisoformat(day_text)
            hours, minutes, secs = clock.split(":")
            first_day = first_day or day
            offset = (day - first_day).days * 86400.0
            seconds.append(offset + int(hours) * 3600.0 + int(minutes) * 60.0 + float(secs))
        except ValueError:
            raise ValueError(f"{path}:{number}: not a timestamp: {line!r}") from None
    return np.array(seconds, np.float64)


def read_oxts_file(path: str | os.PathLike) -> np.ndarray:
    """One OXTS record (a line of 30 numbers: lat lon alt roll pitch yaw ...) -> ``(30,)``."""
    path = Path(path)
    try:
        fields = path.read_text().split()
        values = np.array([float(v) for v in fields], np.float64)
    except FileNotFoundError:
        raise ValueError(f"{path}: OXTS file not found") from None
    except ValueError:
        raise ValueError(f"{path}:1: OXTS record is not numeric") from None
    if values.size != OXTS_FIELDS:
        raise ValueError(f"{path}:1: OXTS record has {values.size} values, expected {OXTS_FIELDS}")
    return values


# ---- OXTS to poses --------------------------------------------------------------------------


def _rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotations ``(N, 3, 3)`` by ``angle (N,)`` radians about ``axis`` (0 x, 1 y, 2 z)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = (axis + 1) % 3, (axis + 2) % 3  # cyclic, so that every rotation is right-handed
    rotation = np.zeros((*np.shape(angle), 3, 3))
    rotation[..., axis, axis] = 1.0
    rotation[..., i, i], rotation[..., j, j] = c, c
    rotation[..., i, j], rotation[..., j, i] = -s, s
    return rotation


def oxts_to_imu_poses(oxts: np.ndarray) -> np.ndarray:
    """OXTS records ``(N, 30)`` -> IMU-to-world poses ``(N, 4, 4)`` (Mercator, first frame at 0).

    World axes are east, north, up; the Mercator scale is fixed by the first frame's latitude."""
    oxts = np.asarray(oxts, np.float64)
    lat, lon, alt, roll, pitch, yaw = oxts[:, :6].T
    scale = np.cos(np.deg2rad(lat[0]))
    translation = np.stack(
        [
            scale * lon * np.pi * EARTH_RADIUS_M / 180.0,
            scale * EARTH_RADIUS_M * np.log(np.tan((90.0 + lat) * np.pi / 360.0)),
            alt,
        ],
        axis=1,
    )
    poses = np.tile(np.eye(4), (len(oxts), 1, 1))
    poses[:, :3, :3] = _rotation(2, yaw) @ _rotation(1, pitch) @ _rotation(0, roll)
    poses[:, :3, 3] = translation - translation[0]
    return poses


def camera_poses(imu_poses: np.ndarray, camera_from_imu: np.ndarray) -> np.ndarray:
    """Camera-to-world ``(N, 4, 4)`` with the world the first frame's camera."""
    world_from_camera = imu_poses @ np.linalg.inv(camera_from_imu)
    return np.linalg.inv(world_from_camera[0]) @ world_from_camera


def camera_from_imu(date_dir: Path, cam_to_cam: CalibFile, camera: int, rectified: bool):
    """``(T_cam_imu (4, 4), description)`` from the date folder's extrinsic calibration files."""
    velo_path = date_dir / "calib_velo_to_cam.txt"
    imu_path = date_dir / "calib_imu_to_velo.txt"
    if not (velo_path.exists() and imu_path.exists()):
        warnings.warn(
            f"{date_dir}: calib_velo_to_cam.txt or calib_imu_to_velo.txt missing: poses use the "
            "nominal IMU-to-camera axes (no lever arm)",
            stacklevel=3,
        )
        return NOMINAL_CAMERA_FROM_IMU.copy(), "nominal IMU-to-camera axes"
    cam0_from_velo = rigid(read_calib_file(velo_path))
    velo_from_imu = rigid(read_calib_file(imu_path))
    if rectified:
        P = calib_matrix(cam_to_cam, f"P_rect_{camera:02d}", (3, 4))
        rectify = np.eye(4)
        rectify[:3, :3] = calib_matrix(cam_to_cam, "R_rect_00", (3, 3))
        offset = np.eye(4)
        offset[:3, 3] = np.linalg.solve(P[:, :3], P[:, 3])  # P = K [I | t]
        camera_from_cam0 = offset @ rectify
        what = f"rectified camera {camera:02d}"
    else:
        camera_from_cam0 = rigid(cam_to_cam, f"R_{camera:02d}", f"T_{camera:02d}")
        what = f"unrectified camera {camera:02d}"
    description = f"{imu_path.name}, {velo_path.name}, calib_cam_to_cam.txt ({what})"
    return camera_from_cam0 @ cam0_from_velo @ velo_from_imu, description


# ---- drives ---------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class KittiDrive:
    """One drive of one camera: its frames, intrinsics and (optionally) poses.

    ``K`` is for images of ``image_hw`` (the calibration's size); ``lam`` is ``None`` for
    rectified images. ``poses`` are camera-to-world ``(N, 4, 4)`` (module docstring)."""

    name: str
    path: Path
    layout: str
    camera: int
    frames: tuple[str, ...]
    K: np.ndarray
    image_hw: tuple[int, int]
    lam: float | None = None
    poses: np.ndarray | None = None
    pose_source: str | None = None


def drive_dir_name(drive: str, layout: str) -> str:
    return f"{drive}_{layout}"


def find_drive(root: Path, drive: str, layout: str) -> Path | None:
    """The folder of ``drive`` in ``layout`` under ``root`` (``root/DATE/...`` or ``root/...``)."""
    name = drive_dir_name(drive, layout)
    for candidate in (root / drive[:10] / name, root / name):
        if candidate.is_dir():
            return candidate
    return None


def _cam_to_cam(drive_dir: Path) -> CalibFile:
    for folder in (drive_dir.parent, drive_dir):
        if (folder / "calib_cam_to_cam.txt").exists():
            return read_calib_file(folder / "calib_cam_to_cam.txt")
    raise ValueError(f"{drive_dir}: no calib_cam_to_cam.txt beside or inside the drive folder")


def _hw(calib: CalibFile, key: str) -> tuple[int, int]:
    width, height = calib_matrix(calib, key, (2,))
    return int(round(height)), int(round(width))


def load_drive(drive_dir: str | os.PathLike, *, camera: int = 2, with_poses: bool = False):
    """Read one drive folder (``..._sync`` or ``..._extract``) for ``camera`` (0-3)."""
    drive_dir = Path(drive_dir)
    if camera not in (0, 1, 2, 3):
        raise ValueError(f"camera must be 0, 1, 2 or 3, got {camera!r}")
    layout = drive_dir.name.rsplit("_", 1)[-1]
    if layout not in LAYOUTS:
        raise ValueError(f"{drive_dir}: not a KITTI Raw drive folder (..._sync or ..._extract)")
    image_dir = drive_dir / f"image_{camera:02d}" / "data"
    frames = tuple(sorted(p.name for p in image_dir.glob("*.png"))) if image_dir.is_dir() else ()
    if not frames:
        raise ValueError(f"{image_dir}: no PNG frames")
    calib = _cam_to_cam(drive_dir)
    lam = None
    if layout == "sync":
        K = calib_matrix(calib, f"P_rect_{camera:02d}", (3, 4))[:, :3].copy()
        image_hw = _hw(calib, f"S_rect_{camera:02d}")
    else:
        image_hw = _hw(calib, f"S_{camera:02d}")
        opencv_K = calib_matrix(calib, f"K_{camera:02d}", (3, 3))
        dist = calib_matrix(calib, f"D_{camera:02d}", (5,))
        K, lam = division_from_opencv(opencv_K, dist, image_hw)
    poses = pose_source = None
    if with_poses:
        poses, pose_source = _drive_poses(drive_dir, calib, camera, layout, len(frames))
    return KittiDrive(
        drive_dir.name[: -len(layout) - 1],
        drive_dir,
        layout,
        camera,
        frames,
        K,
        image_hw,
        lam,
        poses,
        pose_source,
    )


def _drive_poses(drive_dir: Path, calib: CalibFile, camera: int, layout: str, n_frames: int):
    oxts_dir = drive_dir / "oxts" / "data"
    oxts_files = sorted(oxts_dir.glob("*.txt")) if oxts_dir.is_dir() else []
    if not oxts_files:
        raise ValueError(f"{oxts_dir}: no OXTS records (needed for poses)")
    oxts = np.stack([read_oxts_file(p) for p in oxts_files])
    if len(oxts) != n_frames:
        if layout == "sync":
            raise ValueError(
                f"{drive_dir}: {n_frames} frames in image_{camera:02d} but {len(oxts)} OXTS "
                "records: a synced drive pairs them one to one"
            )
        oxts = oxts[_nearest_in_time(drive_dir, camera, n_frames, len(oxts))]
    # The extrinsic files sit beside calib_cam_to_cam.txt (the date folder, as KITTI ships them).
    transform, description = camera_from_imu(
        calib.path.parent, calib, camera, rectified=layout == "sync"
    )
    return camera_poses(oxts_to_imu_poses(oxts), transform), description


def _nearest_in_time(drive_dir: Path, camera: int, n_frames: int, n_oxts: int) -> np.ndarray:
    """For each frame, the index of the OXTS record closest in time (unsynced layout)."""
    frame_path = drive_dir / f"image_{camera:02d}" / "timestamps.txt"
    oxts_path = drive_dir / "oxts" / "timestamps.txt"
    for path in (frame_path, oxts_path):
        if not path.exists():
            raise ValueError(
                f"{drive_dir}: {n_frames} frames and {n_oxts} OXTS records need {path.name} "
                f"({path}) to be paired"
            )
    frame_times, oxts_times = read_timestamps(frame_path), read_timestamps(oxts_path)
    if len(frame_times) != n_frames or len(oxts_times) != n_oxts:
        raise ValueError(
            f"{drive_dir}: timestamps ({len(frame_times)} frames, {len(oxts_times)} OXTS) do "
            f"not match the files ({n_frames} frames, {n_oxts} OXTS)"
        )
    after = np.clip(np.searchsorted(oxts_times, frame_times), 1, n_oxts - 1)
    before = after - 1
    nearer_before = frame_times - oxts_times[before] < oxts_times[after] - frame_times
    return np.where(nearer_before, before, after)


# ---- split reports and the source -----------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SplitReport:
    """Which drives of a split were found under a root, and which are missing."""

    split: str
    layout: str
    found: tuple[str, ...]
    missing: tuple[str, ...]

    def message(self, root) -> str:
        total = len(self.found) + len(self.missing)
        text = f"KITTI {self.split} ({self.layout}): {len(self.found)} of {total} drives in {root}"
        if self.missing:
            text += "; missing: " + ", ".join(self.missing)
        return text


def split_drives(split: str) -> tuple[str, ...]:
    if split not in PAPER_SPLITS:
        raise ValueError(f"split must be one of {tuple(PAPER_SPLITS)}, got {split!r}")
    return PAPER_SPLITS[split]


def split_report(root, split: str, *, layout: str | None = None, drives=None) -> SplitReport:
    """Look for a split's drives (or the given ``drives``) under ``root``."""
    layout = layout or SPLIT_LAYOUTS.get(split, "sync")
    names = tuple(drives) if drives is not None else split_drives(split)
    found = tuple(d for d in names if find_drive(Path(root), d, layout) is not None)
    missing = tuple(d for d in names if d not in found)
    return SplitReport(split, layout, found, missing)


class KittiSource(FileRecords):
    """KITTI Raw frames of one camera as ``{"image": uint8 (h, w, 3), "K": float32 (3, 3)}``.

    Images are brought to ``size = (h, w)`` (centre-crop to its aspect, then resize; ``K``
    follows exactly). The extract layout adds ``"lam"`` (float32 scalar, the division model);
    ``with_poses`` adds ``"pose"`` (float64 (4, 4), camera-to-world). Drives of the split that
    are not under ``root`` are reported in a warning (``missing``; an error with
    ``allow_missing=False``). ``on_error="skip"`` replaces an unreadable frame by the next one,
    with a warning, instead of raising."""

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        split: str = "train",
        size=(375, 1242),
        camera: int = 2,
        layout: str | None = None,
        drives=None,
        with_poses: bool = False,
        allow_missing: bool = True,
        on_error: str = "raise",
    ):
        self.root = Path(root)
        if not self.root.is_dir():
            raise ValueError(f"{self.root}: KITTI root folder not found")
        self.split = split
        self.size = check_size(size)
        self.layout = layout or SPLIT_LAYOUTS.get(split, "sync")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        self.on_error = check_on_error(on_error)
        report = split_report(self.root, split, layout=self.layout, drives=drives)
        self.report = report
        self.missing = report.missing
        if not report.found:
            raise ValueError(f"no drive found: {report.message(self.root)}")
        if report.missing:
            if not allow_missing:
                raise ValueError(report.message(self.root))
            warnings.warn(report.message(self.root), stacklevel=2)
        self.drives = tuple(
            load_drive(
                find_drive(self.root, name, self.layout), camera=camera, with_poses=with_poses
            )
            for name in report.found
        )
        self.camera = camera
        self.with_poses = with_poses
        self._starts = np.cumsum([0] + [len(d.frames) for d in self.drives]).tolist()
        self.skipped: set[str] = set()

    def __len__(self) -> int:
        return self._starts[-1]

    def locate(self, key: int) -> tuple[KittiDrive, int]:
        """The drive and frame number of record ``key``."""
        if not 0 <= key < len(self):
            raise IndexError(f"record {key} outside [0, {len(self)})")
        which = bisect.bisect_right(self._starts, key) - 1
        return self.drives[which], key - self._starts[which]

    @staticmethod
    def frame_path(drive: KittiDrive, frame: int) -> Path:
        return drive.path / f"image_{drive.camera:02d}" / "data" / drive.frames[frame]

    def _read(self, key: int) -> dict:
        drive, frame = self.locate(key)
        image = read_image(self.frame_path(drive, frame))
        # The calibration is for image_hw; files on disk of another size were resized from it.
        K = resize_K(drive.K, drive.image_hw, image.shape[:2])
        image, K = fit_to_size(image, K, self.size)
        element = {"image": image, "K": K}
        if drive.lam is not None:
            element["lam"] = np.float32(drive.lam)
        if drive.poses is not None:
            element["pose"] = drive.poses[frame]
        return element

    def __repr__(self) -> str:
        return (
            f"KittiSource(root={str(self.root)!r}, split={self.split!r}, layout={self.layout!r}, "
            f"camera={self.camera}, size={self.size}, drives={len(self.drives)}, "
            f"frames={len(self)}, with_poses={self.with_poses})"
        )


def main(argv=None) -> int:
    """``python -m jaxcal.data.kitti ROOT``: which drives of the paper's splits ROOT holds."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m jaxcal.data.kitti",
        description="Report which drives of the paper's KITTI Raw splits are under ROOT.",
    )
    parser.add_argument("root", help="folder holding the DATE/DATE_drive_NNNN_{sync,extract} trees")
    parser.add_argument(
        "--layout", choices=LAYOUTS, help="default: sync for train/val, extract for test"
    )
    args = parser.parse_args(argv)
    if not Path(args.root).is_dir():
        parser.error(f"{args.root}: not a folder")
    complete = True
    for split in PAPER_SPLITS:
        report = split_report(args.root, split, layout=args.layout)
        print(report.message(args.root))
        complete = complete and not report.missing
    return 0 if complete else 1


if __name__ == "__main__":
    raise SystemExit(main())
