"""Synthetic two-view data: a KITTI-like distorted camera, random and street-like point scenes.

Everything is float64 numpy on the normalized distorted plane of the study camera (f, c known).
Poses are camera-to-world ``(4, 4)`` with x right, y down, z forward; a relative pose maps view-1
points to view 2 as ``X2 = R X1 + t``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial.transform import Rotation

from jaxcal.geometry import twoview


@dataclasses.dataclass(frozen=True)
class StudyCamera:
    """A KITTI-like camera (KITTI's rectified ``K`` at 1242x375) with division distortion."""

    hw: tuple[int, int] = (375, 1242)
    f_px: float = 721.5
    cx_px: float = 609.6
    cy_px: float = 172.9
    lam: float = -0.39

    def to_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Pixels ``(N, 2)`` -> normalized distorted plane."""
        return (np.asarray(xy, np.float64) - (self.cx_px, self.cy_px)) / self.f_px

    def to_pixels(self, s: np.ndarray) -> np.ndarray:
        """Normalized plane ``(N, 2)`` -> pixels."""
        return s * self.f_px + (self.cx_px, self.cy_px)

    def inside(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: pixel inside the image (centres at integers)."""
        height, width = self.hw
        return (
            (xy[:, 0] >= 0) & (xy[:, 0] <= width - 1) & (xy[:, 1] >= 0) & (xy[:, 1] <= height - 1)
        )

    def project(self, X: np.ndarray):
        """Camera points ``(N, 3)`` -> distorted normalized points ``(N, 2)`` and visibility."""
        in_front = X[:, 2] > 1e-6
        s_u = X[:, :2] / np.where(in_front, X[:, 2], 1.0)[:, None]
        s_d, real = twoview.distort_points(s_u, self.lam)
        return s_d, in_front & real & self.inside(self.to_pixels(s_d))

    def random_pixels(self, rng: np.random.Generator, n: int) -> np.ndarray:
        height, width = self.hw
        return rng.uniform((0.0, 0.0), (width - 1.0, height - 1.0), size=(n, 2))


MOTIONS = ("forward", "lateral", "general")


def relative_motion(rng: np.random.Generator, motion: str, step: float = 1.0):
    """``(R, t)`` of a two-view motion of length ``step``.

    ``forward``: ``R = I``, the camera moves along its optical axis (``t = (0, 0, -step)``);
    ``lateral``: ``R = I``, sideways along x; ``general``: a random direction at least 30
    degrees off the optical axis and a random rotation of up to 6 degrees."""
    if motion == "forward":
        return np.eye(3), np.array([0.0, 0.0, -step])
    if motion == "lateral":
        return np.eye(3), np.array([-step, 0.0, 0.0])
    if motion == "general":
        while True:
            direction = rng.normal(size=3)
            direction /= np.linalg.norm(direction)
            if abs(direction[2]) < np.cos(np.radians(30.0)):
                break
        axis = rng.normal(size=3)
        angle = np.radians(rng.uniform(2.0, 6.0))
        R = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
        return R, step * direction
    raise ValueError(f"motion must be one of {MOTIONS}, got {motion!r}")


@dataclasses.dataclass(frozen=True)
class Matches:
    """Matches of one view pair: distorted normalized ``x1, x2 (N, 2)``, view-1 depths ``(N,)``
    (NaN for outliers), the relative pose ``R, t`` and which matches are true ``inliers``."""

    x1: np.ndarray
    x2: np.ndarray
    depth1: np.ndarray
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray


def random_scene_matches(
    rng: np.random.Generator,
    camera: StudyCamera,
    R: np.ndarray,
    t: np.ndarray,
    n: int,
    *,
    depth_range=(4.0, 40.0),
    noise_px: float = 0.0,
    outlier_ratio: float = 0.0,
) -> Matches:
    """``n`` matches of random points seen by both views: pixels uniform over image 1, depths
    uniform in ``depth_range``, Gaussian pixel noise, and a share of matches replaced by random
    pixels in image 2 (outliers)."""
    chosen = []
    while sum(len(c[0]) for c in chosen) < n:
        s_d1 = camera.to_normalized(camera.random_pixels(rng, 4 * n))
        depth = rng.uniform(*depth_range, size=4 * n)
        X1 = np.concatenate([twoview.undistort_points(s_d1, camera.lam), np.ones((4 * n, 1))], 1)
        s_d2, visible = camera.project(depth[:, None] * X1 @ R.T + t)
        chosen.append((s_d1[visible], s_d2[visible], depth[visible]))
    s_d1, s_d2, depth = (np.concatenate(parts)[:n] for parts in zip(*chosen, strict=True))
    return _corrupt(rng, camera, s_d1, s_d2, depth, R, t, noise_px, outlier_ratio)


def _corrupt(rng, camera, s_d1, s_d2, depth, R, t, noise_px, outlier_ratio) -> Matches:
    n = len(s_d1)
    sigma = noise_px / camera.f_px
    x1 = s_d1 + rng.normal(0.0, sigma, s_d1.shape)
    x2 = s_d2 + rng.normal(0.0, sigma, s_d2.shape)
    inliers = np.ones(n, bool)
    outliers = rng.choice(n, int(round(outlier_ratio * n)), replace=False)
    inliers[outliers] = False
    x2[outliers] = camera.to_normalized(camera.random_pixels(rng, len(outliers)))
    depth = np.where(inliers, depth, np.nan)
    return Matches(x1=x1, x2=x2, depth1=depth, R=R, t=t, inliers=inliers)


# ---- street scenes and trajectories --------------------------------------------------------

CAMERA_HEIGHT = 1.65  # metres above the road, as KITTI's


def _extended_path(vehicle_poses: np.ndarray, behind: int, ahead: int) -> np.ndarray:
    """The path with ``behind`` poses before its start and ``ahead`` after its end, 1 m apart
    along the first and last headings, so the street reaches beyond every camera's view."""

    def extend(pose, steps):
        poses = np.repeat(pose[None], len(steps), axis=0)
        poses[:, :3, 3] += steps[:, None] * pose[:3, 2]
        return poses

    before = extend(vehicle_poses[0], -np.arange(behind, 0, -1.0))
    after = extend(vehicle_poses[-1], np.arange(1.0, ahead + 1.0))
    return np.concatenate([before, vehicle_poses, after])


def street_points(rng: np.random.Generator, vehicle_poses: np.ndarray, per_metre: int = 150):
    """World points ``(n, 3)`` of a street that follows the vehicle's path.

    Along the path (extended 30 m back and 60 m ahead), each segment between consecutive poses
    holds, in the vehicle's frame (x right, y down, z forward), the road (``y`` = camera height,
    30%), facades 6 to 12 m to either side up to 13 m high (50%) and clutter (cars, poles, trees)
    by the kerbs (20%), at a density of ``per_metre`` points per metre of path."""
    path = _extended_path(vehicle_poses, behind=30, ahead=60)
    points = []
    for pose, following in zip(path[:-1], path[1:], strict=True):
        length = float(np.linalg.norm(following[:3, 3] - pose[:3, 3]))
        n = max(1, int(round(per_metre * length)))
        kind = rng.choice(3, size=n, p=(0.3, 0.5, 0.2))
        side = rng.choice((-1.0, 1.0), size=n)
        x = np.choose(
            kind,
            [
                rng.uniform(-7.0, 7.0, n),
                side * rng.uniform(6.0, 12.0, n),
                side * rng.uniform(3.0, 5.5, n),
            ],
        )
        y = np.choose(
            kind,
            [
                np.full(n, CAMERA_HEIGHT),
                rng.uniform(-13.0, CAMERA_HEIGHT, n),
                rng.uniform(-2.0, CAMERA_HEIGHT, n),
            ],
        )
        z = rng.uniform(0.0, length, n)
        points.append(np.stack([x, y, z], axis=1) @ pose[:3, :3].T + pose[:3, 3])
    return np.concatenate(points)


TRAJECTORIES = ("drive", "turn", "lateral")


def trajectory(rng: np.random.Generator, kind: str, n_frames: int):
    """``(camera_poses, vehicle_poses)``, camera-to-world ``(n_frames, 4, 4)`` each, at 10 Hz.

    ``drive``: about 1 m per frame straight ahead with the small heading, pitch and roll jitter
    of a car (near-forward motion, as the start of KITTI's 2011_10_03 drive 0027);
    ``turn``: the same speed, the heading swinging by 3 degrees per frame (a winding road);
    ``lateral``: a camera looking sideways (at the left facades) while the car drives, so the
    translation is along the image x axis."""
    if kind not in TRAJECTORIES:
        raise ValueError(f"trajectory must be one of {TRAJECTORIES}, got {kind!r}")
    frames = np.arange(n_frames)
    if kind == "turn":
        rate = np.radians(3.0) * np.where(np.sin(2 * np.pi * (frames + 0.5) / 40.0) > 0, 1.0, -1.0)
        heading = np.cumsum(rate) - rate[0]
    else:
        heading = np.radians(0.5) * np.sin(2 * np.pi * frames / 60.0)
    speed = 1.0 + 0.05 * rng.normal(size=n_frames)
    position = np.zeros((n_frames, 3))
    for i in range(1, n_frames):
        direction = np.array([np.sin(heading[i - 1]), 0.0, np.cos(heading[i - 1])])
        position[i] = position[i - 1] + speed[i] * direction
    vehicle = np.tile(np.eye(4), (n_frames, 1, 1))
    vehicle[:, :3, :3] = Rotation.from_euler("y", heading[:, None]).as_matrix()
    vehicle[:, :3, 3] = position
    # The camera's mount: a sideways look for "lateral", and the car's pitch and roll jitter.
    look = -np.pi / 2 if kind == "lateral" else 0.0
    jitter = np.radians(0.15) * rng.normal(size=(n_frames, 2))
    mount = Rotation.from_euler("yxz", np.c_[np.full(n_frames, look), jitter]).as_matrix()
    cameras = vehicle.copy()
    cameras[:, :3, :3] = vehicle[:, :3, :3] @ mount
    return cameras, vehicle


def relative_pose_between(pose1: np.ndarray, pose2: np.ndarray):
    """``(R, t)`` mapping points of camera 1 to camera 2 for camera-to-world ``pose1, pose2``."""
    R1, t1, R2, t2 = pose1[:3, :3], pose1[:3, 3], pose2[:3, :3], pose2[:3, 3]
    return R2.T @ R1, R2.T @ (t1 - t2)


def sequence_matches(
    rng: np.random.Generator,
    camera: StudyCamera,
    world: np.ndarray,
    pose1: np.ndarray,
    pose2: np.ndarray,
    *,
    max_matches: int = 400,
    noise_px: float = 0.5,
    outlier_ratio: float = 0.1,
) -> Matches:
    """Matches between two frames of a point-cloud sequence: world points seen by both cameras
    (at least 2 m away), at most ``max_matches``, with noise and outliers."""
    R, t = relative_pose_between(pose1, pose2)
    X1 = (world - pose1[:3, 3]) @ pose1[:3, :3]  # world -> camera 1 (R^T (X - c))
    s_d1, seen1 = camera.project(X1)
    s_d2, seen2 = camera.project(X1 @ R.T + t)
    keep = np.flatnonzero(seen1 & seen2 & (X1[:, 2] > 2.0))
    keep = rng.permutation(keep)[:max_matches]
    return _corrupt(rng, camera, s_d1[keep], s_d2[keep], X1[keep, 2], R, t, noise_px, outlier_ratio)
