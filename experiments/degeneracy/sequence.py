"""Parts (b) and (c): the geometric approach, pair by pair, along a sequence.

Each consecutive frame pair gives matches on the normalized distorted plane of the study camera
(known ``f`` and ``c``); RANSAC around the 9-point solver (``lam`` kept in ``[-1, 0]`` as the
paper does) gives ``(R, t, lam)``, compared with the ground-truth relative pose and ``lam``.

Two sources of matches:
- point-cloud street sequences (:mod:`experiments.degeneracy.synthetic`): exact geometry,
  Gaussian noise and outliers, no image processing in between;
- rendered street sequences (``jaxcal.scenes.render_sequence``), distorted with
  ``jaxcal.distort_image`` into the KITTI-like camera with ``lam = -0.39``, and matched with
  OpenCV SIFT, Lowe's ratio test and a mutual check: the paper's experiment on images.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path

import cv2
import numpy as np

from experiments.degeneracy import synthetic
from jaxcal.geometry import twoview

REPO = Path(__file__).resolve().parents[2]


@dataclasses.dataclass(frozen=True)
class PairInput:
    """One frame pair: distorted normalized matches ``x1, x2 (N, 2)`` and the true ``R, t``."""

    x1: np.ndarray
    x2: np.ndarray
    R: np.ndarray
    t: np.ndarray


def _off_axis_deg(R: np.ndarray, t: np.ndarray) -> float:
    """Angle between the direction of travel and camera 1's optical axis, in degrees."""
    centre2 = -R.T @ t  # camera 2's centre in camera 1
    return twoview.translation_error_deg(centre2, np.array([0.0, 0.0, 1.0]))


def estimate_pair(index: int, pair: PairInput, options: twoview.RansacOptions, seed: int) -> dict:
    """The geometric approach on one pair: errors against the truth, the ``lam`` estimates."""
    record = {
        "pair": index,
        "matches": int(len(pair.x1)),
        "true_rotation_deg": twoview.rotation_error_deg(pair.R, np.eye(3)),
        "true_off_axis_deg": _off_axis_deg(pair.R, pair.t),
    }
    if len(pair.x1) < twoview.MINIMAL_SAMPLE:
        return record | {"failed": f"only {len(pair.x1)} matches"}
    estimate = twoview.ransac_radial_essential(seed + index, pair.x1, pair.x2, options=options)
    if estimate is None:
        return record | {"failed": "no minimal sample gave lam inside the range"}
    return record | {
        "inliers": int(estimate.inliers.sum()),
        "lam": estimate.lam,
        "minimal_lam": estimate.minimal_lam,
        "rotation_error_deg": twoview.rotation_error_deg(estimate.R, pair.R),
        "translation_error_deg": twoview.translation_error_deg(estimate.t, pair.t),
        "iterations": estimate.iterations,
    }


def summarize(records: list[dict], true_lam: float) -> dict:
    """Medians and spreads of the per-pair results (pairs that failed are counted)."""
    done = [r for r in records if "lam" in r]
    lams = np.array([r["lam"] for r in done])
    summary = {"pairs": len(records), "failed": len(records) - len(done)}
    if not done:
        return summary
    for key in ("rotation_error_deg", "translation_error_deg"):
        values = np.array([r[key] for r in done])
        summary[f"median_{key}"] = float(np.median(values))
        summary[f"p90_{key}"] = float(np.percentile(values, 90))
    relative = np.abs(lams - true_lam) / abs(true_lam)
    summary |= {
        "lam_mean": float(lams.mean()),
        "lam_median": float(np.median(lams)),
        "lam_std": float(lams.std()),
        "lam_iqr": float(np.subtract(*np.percentile(lams, [75, 25]))),
        "fraction_lam_within_10_percent": float(np.mean(relative <= 0.1)),
        "fraction_lam_at_range_bounds": float(np.mean((lams <= -1.0 + 1e-6) | (lams >= -1e-6))),
        "median_matches": float(np.median([r["matches"] for r in records])),
        "median_inliers": float(np.median([r["inliers"] for r in done])),
        "median_true_off_axis_deg": float(np.median([r["true_off_axis_deg"] for r in records])),
        "median_true_rotation_deg": float(np.median([r["true_rotation_deg"] for r in records])),
    }
    return summary


def study(pairs, camera: synthetic.StudyCamera, options: twoview.RansacOptions, seed: int):
    """Run :func:`estimate_pair` over ``pairs`` (an iterable of :class:`PairInput`)."""
    records = [estimate_pair(i, pair, options, seed) for i, pair in enumerate(pairs)]
    return {"pairs": records, "summary": summarize(records, camera.lam)}


# ---- point-cloud sequences -------------------------------------------------------------------


def point_cloud_pairs(seed: int, camera: synthetic.StudyCamera, kind: str, n_pairs: int, **kw):
    """:class:`PairInput` of ``n_pairs`` consecutive pairs of a point-cloud street sequence."""
    rng = np.random.default_rng(seed)
    poses, vehicle = synthetic.trajectory(rng, kind, n_pairs + 1)
    world = synthetic.street_points(rng, vehicle)
    for i in range(n_pairs):
        m = synthetic.sequence_matches(rng, camera, world, poses[i], poses[i + 1], **kw)
        yield PairInput(m.x1, m.x2, m.R, m.t)


# ---- rendered sequences ------------------------------------------------------------------------


def source_K_for(camera: synthetic.StudyCamera, src_hw: tuple[int, int]) -> np.ndarray:
    """A centred pinhole ``K`` for a ``src_hw`` render that covers every ray of the distorted
    study camera (1% and one pixel of margin for the bilinear sampler)."""
    height, width = camera.hw
    xs, ys = np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64)
    border = np.concatenate(
        [
            np.stack([xs, np.zeros_like(xs)], 1),
            np.stack([xs, np.full_like(xs, height - 1)], 1),
            np.stack([np.zeros_like(ys), ys], 1),
            np.stack([np.full_like(ys, width - 1), ys], 1),
        ]
    )
    s_u = twoview.undistort_points(camera.to_normalized(border), camera.lam)
    if np.any(1.0 + camera.lam * np.sum(camera.to_normalized(border) ** 2, 1) <= 0):
        raise ValueError(f"lam = {camera.lam}: the image corners see rays behind the camera")
    src_h, src_w = src_hw
    half = np.array([(src_w - 1) / 2 - 1.0, (src_h - 1) / 2 - 1.0])
    f_src = 0.99 * float(np.min(half / np.abs(s_u).max(axis=0)))
    return np.array([[f_src, 0.0, (src_w - 1) / 2], [0.0, f_src, (src_h - 1) / 2], [0, 0, 1.0]])


def renderer_status() -> str | None:
    """``None`` when the renderer and the warp can be imported, else why not (one line)."""
    try:
        scenes = importlib.import_module("jaxcal.scenes")
        warp = importlib.import_module("jaxcal.geometry.warp")
    except ImportError as error:
        return f"rendered sequences skipped: {error}"
    for module, name in ((scenes, "render_sequence"), (warp, "distort_image")):
        if not hasattr(module, name):
            return f"rendered sequences skipped: {module.__name__}.{name} is not available"
    return None


def render_distorted(seed: int, n_frames: int, motion: str, camera, *, src_hw):
    """Render ``n_frames`` of ``motion`` and distort them into the study camera.

    Returns ``(frames (N, h, w, 3) uint8, poses (N, 4, 4), valid_fraction)``."""
    import jax

    from jaxcal import Camera
    from jaxcal.geometry.warp import distort_image
    from jaxcal.scenes import render_sequence

    K_src = source_K_for(camera, src_hw)
    rendered = render_sequence(seed, n_frames, motion=motion, size=tuple(src_hw), K=K_src)
    height, width = camera.hw
    target = Camera(camera.f_px / width, camera.cx_px / width, camera.cy_px / height, camera.lam)
    warp = jax.jit(lambda image: distort_image(image, rendered["K"], target, camera.hw))
    frames, valid = [], []
    for image in rendered["images"]:
        distorted, inside = warp(image)
        frames.append(np.asarray(np.clip(np.round(distorted * 255.0), 0, 255), np.uint8))
        valid.append(float(np.mean(inside)))
    return np.stack(frames), np.asarray(rendered["poses"], np.float64), float(np.min(valid))


def sift_features(image: np.ndarray, *, max_features: int = 4000):
    """SIFT keypoints ``(n, 2)`` pixels and descriptors ``(n, 128)`` of an RGB uint8 image."""
    sift = cv2.SIFT_create(nfeatures=max_features)
    keypoints, descriptors = sift.detectAndCompute(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), None)
    xy = np.array([k.pt for k in keypoints], np.float64).reshape(-1, 2)
    return xy, np.zeros((0, 128), np.float32) if descriptors is None else descriptors


def match_features(features1, features2, *, ratio: float = 0.8):
    """Lowe's ratio test and a mutual-nearest check: matching pixels ``(xy1, xy2)``."""
    (xy1, descriptors1), (xy2, descriptors2) = features1, features2
    if len(xy1) < 2 or len(xy2) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(descriptors1, descriptors2, k=2)
    backward = {m.queryIdx: m.trainIdx for m in matcher.match(descriptors2, descriptors1)}
    good = [
        pair[0]
        for pair in forward
        if len(pair) == 2
        and pair[0].distance < ratio * pair[1].distance
        and backward.get(pair[0].trainIdx) == pair[0].queryIdx
    ]
    first = np.array([m.queryIdx for m in good], int)
    second = np.array([m.trainIdx for m in good], int)
    return xy1[first].reshape(-1, 2), xy2[second].reshape(-1, 2)


def rendered_pairs(frames: np.ndarray, poses: np.ndarray, camera: synthetic.StudyCamera):
    """:class:`PairInput` for every consecutive pair of distorted frames (SIFT once a frame)."""
    previous = sift_features(frames[0])
    for i in range(len(frames) - 1):
        current = sift_features(frames[i + 1])
        xy1, xy2 = match_features(previous, current)
        R, t = synthetic.relative_pose_between(poses[i], poses[i + 1])
        yield PairInput(camera.to_normalized(xy1), camera.to_normalized(xy2), R, t)
        previous = current


# ---- the network's per-frame predictions --------------------------------------------------------


def network_lams(frames: np.ndarray, checkpoint: str | None, *, batch: int = 8):
    """Per-frame ``lam`` from ``jaxcal.load_predictor(checkpoint)``: ``(lams or None, note)``.

    The note says which checkpoint was used, or in one line why there are no predictions."""
    try:
        import jaxcal

        predictor = jaxcal.load_predictor(checkpoint, mirror=False)
    except (ImportError, AttributeError, FileNotFoundError, OSError, ValueError) as error:
        where = checkpoint or "the shipped checkpoint"
        # Results are shared files: no absolute paths of this machine in them.
        message = str(error).replace(str(REPO) + "/", "")
        return None, f"network predictions unavailable ({where}): {type(error).__name__}: {message}"
    lams = []
    for start in range(0, len(frames), batch):
        cameras = predictor(frames[start : start + batch])
        lams.extend(np.asarray(cameras.lam, np.float64).ravel().tolist())
    return np.array(lams), f"network predictions from {checkpoint or 'the shipped checkpoint'}"
