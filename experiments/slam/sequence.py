"""The test sequences: a rendered street drive seen through a distorted camera, or KITTI's.

Rendered: ``jaxcal.scenes.render_sequence`` renders a pinhole sequence (exact poses) whose field
of view covers the study camera's; :func:`jaxcal.distort_image` warps every frame into the study
camera (KITTI-like intrinsics, division-model ``lam`` inside the paper's range). The source is
rendered with the study camera's focal length, so the warp neither blurs nor aliases the centre.

KITTI: the paper's test drive ``2011_10_03_drive_0027`` in the unrectified ("extract") layout,
the ground-truth division model fitted to its OpenCV calibration
(:func:`jaxcal.data.kitti.load_drive`) and camera poses from OXTS.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from jaxcal.geometry.camera import Camera

# KITTI's colour camera (1242x375, f = 721.5 px, c = (609.6, 172.9)) in the normalized convention.
KITTI_CAMERA = {"f": 721.5 / 1242, "cx": 609.6 / 1242, "cy": 172.9 / 375}
SOURCE_MARGIN_PX = 2.0


@dataclasses.dataclass(frozen=True)
class Sequence:
    """Frames of one camera with their ground truth.

    ``frames`` ``(N, H, W, 3)`` uint8 (distorted), ``poses`` ``(N, 4, 4)`` camera-to-world
    (metres), ``camera`` the true calibration in the frames' normalized convention, ``info`` a
    JSON-able description."""

    name: str
    frames: np.ndarray
    poses: np.ndarray
    camera: Camera
    info: dict

    @property
    def hw(self) -> tuple[int, int]:
        return tuple(int(v) for v in self.frames.shape[1:3])


def study_camera(lam: float) -> Camera:
    """KITTI's intrinsics with division distortion ``lam`` (normalized, any image size)."""
    return Camera(KITTI_CAMERA["f"], KITTI_CAMERA["cx"], KITTI_CAMERA["cy"], float(lam))


def border_pixels(hw: tuple[int, int], count: int = 128) -> np.ndarray:
    """``(4 count, 2)`` pixel centres along the image border."""
    height, width = hw
    xs, ys = np.linspace(0, width - 1, count), np.linspace(0, height - 1, count)
    return np.concatenate(
        [
            np.stack([xs, np.zeros(count)], 1),
            np.stack([xs, np.full(count, height - 1.0)], 1),
            np.stack([np.zeros(count), ys], 1),
            np.stack([np.full(count, width - 1.0), ys], 1),
        ]
    )


def source_rig(camera: Camera, hw: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
    """``(K_src (3, 3), src_hw)``: the pinhole source that ``camera`` at size ``hw`` sees inside.

    Same focal length in pixels as the study camera; the undistorted image of the study camera's
    border (the extreme rays, for barrel distortion) plus a margin fits in the source."""
    f_px, cx_px, cy_px = (float(v) for v in camera.pixel_params(hw))
    s_d = (border_pixels(hw) - (cx_px, cy_px)) / f_px
    denominator = 1.0 + float(camera.lam) * np.sum(s_d**2, axis=1)
    if np.any(denominator <= 0.05):
        raise ValueError(f"lam = {float(camera.lam)}: the image border sees rays behind the camera")
    s_u = s_d / denominator[:, None]
    low = f_px * s_u.min(axis=0) - SOURCE_MARGIN_PX
    high = f_px * s_u.max(axis=0) + SOURCE_MARGIN_PX
    src_w, src_h = (int(math.ceil(v)) + 1 for v in high - low)
    K_src = np.array([[f_px, 0.0, -low[0]], [0.0, f_px, -low[1]], [0.0, 0.0, 1.0]])
    return K_src, (src_h, src_w)


def distort_frames(images: np.ndarray, K_src: np.ndarray, camera: Camera, hw) -> tuple:
    """Warp pinhole frames ``(N, h, w, 3)`` into ``camera`` at ``hw``: ``(frames uint8, valid
    fraction of the worst frame)``."""
    import jax

    from jaxcal.geometry.warp import distort_image

    warp = jax.jit(lambda image: distort_image(image, K_src, camera, hw))
    frames, valid = [], 1.0
    for image in images:
        distorted, inside = warp(image)
        frames.append(np.asarray(np.clip(np.round(distorted * 255.0), 0, 255), np.uint8))
        valid = min(valid, float(np.mean(inside)))
    return np.stack(frames), valid


def heading_change_deg(poses: np.ndarray) -> float:
    """Total absolute change of the optical axis' heading (about the world's vertical), in
    degrees: how much the drive turns."""
    axis = poses[:, :3, 2]
    heading = np.unwrap(np.arctan2(axis[:, 0], axis[:, 2]))
    return float(np.degrees(np.sum(np.abs(np.diff(heading)))))


def path_length_m(poses: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))


def check_alignable(poses: np.ndarray, name: str) -> None:
    """Raise ``ValueError`` when the camera centres lie on a line: a Sim(3) alignment to them is
    then undetermined (evo refuses it), and the drive has no turn to speak of."""
    centres = poses[:, :3, 3] - poses[:, :3, 3].mean(axis=0)
    singular = np.linalg.svd(centres, compute_uv=False)
    if len(poses) < 3 or singular[1] <= 1e-3 * singular[0]:
        raise ValueError(
            f"{name}: the {len(poses)} camera centres lie on a straight line, so the trajectory "
            "cannot be aligned: use more frames or a faster drive to reach a turn"
        )


def renderer_status() -> str | None:
    """``None`` when ``jaxcal.scenes.render_sequence`` exists, else why not (one line)."""
    try:
        from jaxcal import scenes
    except ImportError as error:
        return f"jaxcal.scenes cannot be imported: {error}"
    if not hasattr(scenes, "render_sequence"):
        return "jaxcal.scenes.render_sequence is not available"
    return None


def rendered_sequence(
    seed: int,
    n_frames: int,
    *,
    hw: tuple[int, int],
    lam: float,
    motion: str = "drive",
    speed_mps: float = 10.0,
    renderer=None,
    camera: Camera | None = None,
) -> Sequence:
    """Render ``n_frames`` of scene ``seed`` and distort them into :func:`study_camera` (or
    ``camera``, when given, whose ``lam`` then replaces ``lam``).

    ``speed_mps`` is the driving speed (frames are 10 Hz: 10 m/s is 1 m a frame). ``renderer``
    defaults to ``jaxcal.scenes.render_sequence`` (same signature)."""
    if renderer is None:
        reason = renderer_status()
        if reason is not None:
            raise ValueError(f"cannot render the test sequence: {reason}")
        from jaxcal.scenes import render_sequence as renderer
    camera = study_camera(lam) if camera is None else camera
    K_src, src_hw = source_rig(camera, hw)
    rendered = renderer(
        seed, n_frames, motion=motion, size=src_hw, K=K_src.astype(np.float32), speed_mps=speed_mps
    )
    K_used = np.asarray(rendered["K"], np.float64)
    if not np.allclose(K_used, K_src, atol=1e-3):
        raise ValueError(f"the renderer used K = {K_used.tolist()}, asked for {K_src.tolist()}")
    frames, valid = distort_frames(np.asarray(rendered["images"]), K_used, camera, hw)
    if valid < 0.999:
        raise ValueError(f"the distorted frames reach outside the source ({valid:.4f} valid)")
    poses = np.asarray(rendered["poses"], np.float64)
    info = {
        "kind": "rendered",
        "seed": int(seed),
        "motion": motion,
        "speed_mps": float(speed_mps),
        "frames": int(n_frames),
        "hw": list(hw),
        "source_hw": list(src_hw),
        "source_K": K_src.tolist(),
        "path_length_m": path_length_m(poses),
        "heading_change_deg": heading_change_deg(poses),
    }
    return Sequence(f"rendered seed {seed}", frames, poses, camera, info)


def kitti_sequence(root, n_frames: int | None, *, scale: float = 1.0) -> Sequence:
    """The first ``n_frames`` (``None``: all) of KITTI's test drive, camera 2, unrectified.

    Frames are resized by ``scale`` (area filter); the ground-truth camera follows exactly."""
    import cv2

    from jaxcal.data import kitti
    from jaxcal.data.images import read_image

    (drive_name,) = kitti.TEST_DRIVES
    drive_dir = kitti.find_drive(Path(root).expanduser(), drive_name, "extract")
    if drive_dir is None:
        raise ValueError(f"{root}: no {drive_name}_extract drive under it (KITTI Raw, unsynced)")
    drive = kitti.load_drive(drive_dir, camera=2, with_poses=True)
    names = drive.frames[:n_frames] if n_frames else drive.frames
    frames = []
    for name in names:
        image = read_image(drive.path / "image_02" / "data" / name)
        if scale != 1.0:
            size = (round(image.shape[1] * scale), round(image.shape[0] * scale))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        frames.append(image)
    frames = np.stack(frames)
    truth = Camera.from_K(drive.K, drive.image_hw, drive.lam)
    truth = truth.resize(drive.image_hw, frames.shape[1:3])
    poses = np.asarray(drive.poses[: len(names)], np.float64)
    info = {
        "kind": "kitti",
        "drive": drive_name,
        "frames": len(names),
        "hw": list(frames.shape[1:3]),
        "scale": scale,
        "pose_source": drive.pose_source,
        "path_length_m": path_length_m(poses),
        "heading_change_deg": heading_change_deg(poses),
    }
    return Sequence(drive_name, frames, poses, truth, info)
