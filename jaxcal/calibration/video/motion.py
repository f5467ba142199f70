"""How much a sequence's camera rotates and translates off its optical axis, window by window,
and whether that lets a bundle adjustment fix the focal length and the distortion.

The paper's Sec. III: two views related by a translation along the optical axis and no rotation
say nothing about the division model's ``lam`` (any ``lam`` is explained by a matching fake
depth, :func:`jaxcal.geometry.twoview.forward_fake_depth`), and nothing about ``f`` either (the
image flow is radial from the principal point whatever the focal length). A dash-cam driving down a
straight street is that motion; its turns are not. A window is *informative* when the camera
turns by at least :data:`MIN_ROTATION_DEG` across it or moves at least
:data:`MIN_OFF_AXIS_DEG` off its optical axis; a sequence lets the bundle adjustment fix ``f``
and ``lam`` when :data:`MIN_INFORMATIVE_WINDOWS` of its windows are.

Poses are ``(n, 4, 4)`` camera-to-world (x right, y down, z forward: the optical axis), the
reconstruction's own (scale-free: only directions and angles are used).
"""

from __future__ import annotations

import numpy as np

WINDOW_FRAMES = 10  # a window spans this many frames of the sequence
# A straight forward drive measures well under a degree of rotation across a 10-frame window
# (the reconstruction's noise); a turn at an intersection turns by 10-30 degrees across one.
MIN_ROTATION_DEG = 4.0
MIN_OFF_AXIS_DEG = 15.0
MIN_INFORMATIVE_WINDOWS = 3
DEGENERATE_PARAMETERS = ("f", "lam")


def rotation_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """The angle of the rotation between two camera-to-world rotations, in degrees."""
    cosine = (np.trace(R1.T @ R2) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))))


def off_axis_deg(pose1: np.ndarray, pose2: np.ndarray) -> float:
    """The angle between the camera's travel from pose 1 to pose 2 and pose 1's optical axis,
    in degrees (0: straight ahead, 90: sideways); 0 where it does not move."""
    travel = pose1[:3, :3].T @ (pose2[:3, 3] - pose1[:3, 3])
    length = np.linalg.norm(travel)
    if length <= 1e-12:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(abs(travel[2]) / length, 0.0, 1.0))))


def window_motion(frames, poses: np.ndarray, window: int = WINDOW_FRAMES) -> list[dict]:
    """Rotation and off-axis travel across each window of ``window`` frames (stepping half a
    window) of a registered trajectory: ``[{"start", "end", "rotation_deg", "off_axis_deg"}]``.

    ``frames``: the registered frames' indices (sorted), ``poses`` their ``(n, 4, 4)`` poses; a
    window runs from a registered frame to the last registered frame at most ``window`` later."""
    frames = np.asarray(frames, np.int64)
    if len(frames) < 2:
        return []
    windows, step = [], max(1, window // 2)
    for start in range(int(frames[0]), int(frames[-1]), step):
        inside = np.flatnonzero((frames >= start) & (frames <= start + window))
        if len(inside) < 2:
            continue
        i, j = inside[0], inside[-1]
        windows.append(
            {
                "start": int(frames[i]),
                "end": int(frames[j]),
                "rotation_deg": rotation_deg(poses[i, :3, :3], poses[j, :3, :3]),
                "off_axis_deg": off_axis_deg(poses[i], poses[j]),
            }
        )
    return windows


def is_informative(window: dict) -> bool:
    return window["rotation_deg"] >= MIN_ROTATION_DEG or window["off_axis_deg"] >= MIN_OFF_AXIS_DEG


def verdict(windows: list[dict]) -> dict:
    """Whether the sequence's motion fixes ``f`` and ``lam``: ``{"verdict": "observable" |
    "degenerate", "informative_windows", "windows", "max_rotation_deg", "max_off_axis_deg",
    "unobservable": [names]}``."""
    informative = [w for w in windows if is_informative(w)]
    observable = len(informative) >= MIN_INFORMATIVE_WINDOWS
    return {
        "verdict": "observable" if observable else "degenerate",
        "informative_windows": len(informative),
        "windows": len(windows),
        "informative_frames": sorted({w["start"] for w in informative}),
        "max_rotation_deg": max((w["rotation_deg"] for w in windows), default=0.0),
        "max_off_axis_deg": max((w["off_axis_deg"] for w in windows), default=0.0),
        "unobservable": [] if observable else list(DEGENERATE_PARAMETERS),
    }
