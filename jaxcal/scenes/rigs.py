"""Camera rigs and poses: KITTI-like and wide intrinsics, pose construction, trajectory files.

Conventions: pixel ``K`` (3, 3) with pixel centres at integers (OpenCV); image sizes
``hw = (height, width)``. Poses are camera-to-world ``(4, 4)`` float64 matrices whose rotation
columns are the camera axes (x right, y down, z forward) in the world. The world of the street
scenes is ``X`` east, ``Y`` down (gravity), ``Z`` north, with the road surface at ``Y = 0``; a
camera ``h`` metres above the road sits at ``Y = -h``. A level camera with heading 0 looks
along ``+Z``.
"""

from __future__ import annotations

import numpy as np

from jaxcal.synthesis.synth import KITTI_HW
from jaxcal.validation import check_size as _check_hw

KITTI_F_PX = 721.5
KITTI_C_PX = (609.6, 172.9)
KITTI_CAMERA_HEIGHT_M = 1.65


def kitti_K(size: tuple[int, int] = KITTI_HW) -> np.ndarray:
    """KITTI's rectified colour camera ``K (3, 3) float32``, scaled exactly to ``size = (H, W)``.

    At 1242x375: ``f = 721.5`` px, ``c = (609.6, 172.9)``. Another size scales the image plane
    about the top-left pixel corner, ``(-0.5, -0.5)`` in pixel-centre coordinates, so that the
    same field of view maps onto the new pixel grid (``x' = (x + 0.5) * s - 0.5``).
    """
    height, width = _check_hw(size)
    sx, sy = width / KITTI_HW[1], height / KITTI_HW[0]
    fx, fy = KITTI_F_PX * sx, KITTI_F_PX * sy
    cx = (KITTI_C_PX[0] + 0.5) * sx - 0.5
    cy = (KITTI_C_PX[1] + 0.5) * sy - 0.5
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], np.float32)


def wide_K(size: tuple[int, int] = KITTI_HW, f_over_w: float = 0.4) -> np.ndarray:
    """A wider pinhole ``K (3, 3) float32``: ``f = f_over_w * W``, principal point at the centre.

    KITTI's rig has ``f / W = 0.58``; synthesizing the paper's range (``f`` down to ``0.6 W``
    with barrel distortion ``lam = -1``) must sample rays outside that field of view, so the
    training source renders with ``f_over_w`` around 0.3 to 0.45.
    """
    height, width = _check_hw(size)
    if not 0.05 <= f_over_w <= 10.0:
        raise ValueError(f"f_over_w must be in [0.05, 10], got {f_over_w}")
    f = f_over_w * width
    return np.array(
        [[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]], np.float32
    )


def check_K(K, name: str = "K") -> np.ndarray:
    """``K`` as ``(3, 3) float32``; a clear error for a non-pinhole or non-finite matrix."""
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"{name} must be a finite (3, 3) matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[0, 1]) > 1e-6 or np.any(K[2] != (0, 0, 1)):
        raise ValueError(f"{name} must be an upper-triangular pinhole matrix, got {K.tolist()}")
    return K.astype(np.float32)


def rotation_yxz(heading, pitch, roll) -> np.ndarray:
    """Camera-to-world rotations ``(..., 3, 3)`` from angles in radians.

    ``heading`` turns right about the world's down axis (0 looks along ``+Z``, ``pi / 2``
    along ``+X``), ``pitch`` raises the optical axis (positive looks up) and ``roll`` turns the
    camera about its optical axis, positive tipping its x axis towards the ground (the horizon
    then rises to the right in the image): ``R = R_y(heading) R_x(pitch) R_z(roll)``.
    """
    heading, pitch, roll = np.broadcast_arrays(
        *(np.asarray(a, np.float64) for a in (heading, pitch, roll))
    )
    ch, sh = np.cos(heading), np.sin(heading)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    one, zero = np.ones_like(ch), np.zeros_like(ch)
    r_y = np.stack([ch, zero, sh, zero, one, zero, -sh, zero, ch], -1).reshape(ch.shape + (3, 3))
    # Positive pitch tilts the optical axis towards -Y (up, since Y points down).
    r_x = np.stack([one, zero, zero, zero, cp, -sp, zero, sp, cp], -1).reshape(ch.shape + (3, 3))
    r_z = np.stack([cr, -sr, zero, sr, cr, zero, zero, zero, one], -1).reshape(ch.shape + (3, 3))
    return r_y @ r_x @ r_z


def make_poses(positions, heading, pitch=0.0, roll=0.0) -> np.ndarray:
    """Camera-to-world poses ``(N, 4, 4) float64`` from positions ``(N, 3)`` and angles ``(N,)``."""
    positions = np.asarray(positions, np.float64).reshape(-1, 3)
    rotations = np.broadcast_to(rotation_yxz(heading, pitch, roll), (len(positions), 3, 3))
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    poses[:, :3, :3] = rotations
    poses[:, :3, 3] = positions
    return poses


def relative_poses(poses) -> np.ndarray:
    """``inv(P_i) @ P_{i+1}`` for consecutive camera-to-world poses: ``(N - 1, 4, 4)``."""
    poses = np.asarray(poses, np.float64)
    return np.linalg.inv(poses[:-1]) @ poses[1:]


def _check_poses(poses) -> np.ndarray:
    poses = np.asarray(poses, np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.all(np.isfinite(poses)):
        raise ValueError(f"poses must be a finite (N, 4, 4) array, got shape {poses.shape}")
    return poses


def _matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix (Shepperd)."""
    r = rotation
    trace = np.trace(r)
    candidates = np.array([trace, r[0, 0], r[1, 1], r[2, 2]])
    k = int(np.argmax(candidates))
    if k == 0:
        w = 0.5 * np.sqrt(1.0 + trace)
        q = np.array([(r[2, 1] - r[1, 2]), (r[0, 2] - r[2, 0]), (r[1, 0] - r[0, 1]), 0.0]) / (4 * w)
        q[3] = w
    else:
        i = k - 1
        j, l = (i + 1) % 3, (i + 2) % 3
        q = np.zeros(4)
        q[i] = 0.5 * np.sqrt(1.0 + r[i, i] - r[j, j] - r[l, l])
        q[j] = (r[j, i] + r[i, j]) / (4 * q[i])
        q[l] = (r[l, i] + r[i, l]) / (4 * q[i])
        q[3] = (r[l, j] - r[j, l]) / (4 * q[i])
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def _quaternion_to_matrix(q) -> np.ndarray:
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def poses_to_tum(poses, timestamps) -> str:
    """TUM trajectory text: one line ``t tx ty tz qx qy qz qw`` per camera-to-world pose."""
    poses = _check_poses(poses)
    timestamps = np.asarray(timestamps, np.float64).reshape(-1)
    if len(timestamps) != len(poses):
        raise ValueError(f"timestamps has {len(timestamps)} entries for {len(poses)} poses")
    lines = []
    for t, pose in zip(timestamps, poses, strict=True):
        q = _matrix_to_quaternion(pose[:3, :3])
        values = [t, *pose[:3, 3], *q]
        lines.append(" ".join(f"{v:.9f}" for v in values))
    return "\n".join(lines) + "\n"


def poses_to_kitti(poses) -> str:
    """KITTI odometry trajectory text: the first three rows of each pose, 12 numbers a line."""
    poses = _check_poses(poses)
    return "\n".join(" ".join(f"{v:.9e}" for v in pose[:3].reshape(-1)) for pose in poses) + "\n"


def _numeric_rows(text: str, columns: int, name: str) -> np.ndarray:
    rows = [line.split() for line in text.splitlines() if line.strip() and not line.startswith("#")]
    if not rows or any(len(row) != columns for row in rows):
        raise ValueError(f"{name} needs {columns} numbers on every line")
    return np.array(rows, np.float64)


def tum_to_poses(text: str) -> tuple[np.ndarray, np.ndarray]:
    """Parse TUM trajectory text into ``(poses (N, 4, 4), timestamps (N,))``."""
    rows = _numeric_rows(text, 8, "TUM trajectory")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for pose, row in zip(poses, rows, strict=True):
        pose[:3, :3] = _quaternion_to_matrix(row[4:8])
        pose[:3, 3] = row[1:4]
    return poses, rows[:, 0]


def kitti_to_poses(text: str) -> np.ndarray:
    """Parse KITTI odometry trajectory text into poses ``(N, 4, 4)``."""
    rows = _numeric_rows(text, 12, "KITTI trajectory")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = rows.reshape(-1, 3, 4)
    return poses
