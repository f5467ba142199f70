"""Part (a): the forward-motion degeneracy, numerically.

1. Eq. 2: for every fake ``lam'`` the fake depths reproduce the forward-motion observations.
2. The pencil: ``D(lam) vec(E) = 0`` has a solution for *every* ``lam`` under forward motion
   (its smallest singular value is zero along the whole sweep); under lateral or general motion
   only at the roots, the true ``lam`` among them.
3. Recovery: the 9-point solver returns the true ``lam`` from noise-free lateral or general
   matches; with noise and outliers, RANSAC's ``lam`` is spread over the whole range under forward
   motion and concentrated under lateral or general motion.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from experiments.degeneracy import synthetic
from jaxcal.geometry import twoview


@dataclasses.dataclass(frozen=True)
class ProofConfig:
    n_scenes: int = 20
    n_points: int = 200
    depth_range: tuple[float, float] = (3.0, 60.0)  # in units of the step (about 1 m per frame)
    fake_lams: tuple[float, ...] = (-1.0, -0.8, -0.6, -0.39, -0.2, 0.0, 0.2)
    lam_grid: tuple[float, float, int] = (-1.5, 0.5, 201)
    trials: int = 30
    trial_points: int = 200
    noise_px: float = 0.5
    outlier_ratio: float = 0.1


QUICK_PROOF = ProofConfig(n_scenes=3, n_points=100, lam_grid=(-1.5, 0.5, 41), trials=5)


def _scene(rng, camera, motion: str, n: int, config: ProofConfig, **corruption):
    R, t = synthetic.relative_motion(rng, motion)
    return synthetic.random_scene_matches(
        rng, camera, R, t, n, depth_range=config.depth_range, **corruption
    )


def fake_depth_sweep(rng, camera: synthetic.StudyCamera, config: ProofConfig) -> dict:
    """Eq. 2 over random forward scenes and the sweep of fake ``lam'``.

    For each ``lam'``: the largest distance in pixels between the observed ``s_d2`` and the
    fake scene's reprojection (fake depths, fake distortion), the share of fake points in front
    of both cameras (``Z' > 1``: a physically valid scene), and the median ``|Z'/Z - 1|``."""
    scenes = [
        _scene(rng, camera, "forward", config.n_points, config) for _ in range(config.n_scenes)
    ]
    rows = []
    for fake_lam in config.fake_lams:
        errors, in_front, corruption = [], [], []
        for m in scenes:
            fake_depth = twoview.forward_fake_depth(
                m.depth1, m.x1, m.x2, lam1=camera.lam, fake_lam1=fake_lam
            )
            reprojected, valid = twoview.forward_motion_observations(
                fake_depth, m.x1, lam1=fake_lam
            )
            errors.append(camera.f_px * np.linalg.norm(reprojected - m.x2, axis=1)[valid])
            in_front.append(valid & (fake_depth > 1.0))
            corruption.append(np.abs(fake_depth / m.depth1 - 1.0))
        rows.append(
            {
                "fake_lam": fake_lam,
                "max_reprojection_error_px": float(np.max(np.concatenate(errors))),
                "fraction_valid": float(np.mean(np.concatenate(in_front))),
                "median_relative_depth_change": float(np.median(np.concatenate(corruption))),
            }
        )
    example = scenes[0]
    depths = {
        str(fake_lam): twoview.forward_fake_depth(
            example.depth1, example.x1, example.x2, lam1=camera.lam, fake_lam1=fake_lam
        ).tolist()
        for fake_lam in config.fake_lams
    }
    return {
        "rows": rows,
        "example": {"true_depth": example.depth1.tolist(), "fake_depth": depths},
        "n_scenes": config.n_scenes,
        "n_points": config.n_points,
    }


def _fixed_lam_fit_px(camera, m, lam: float) -> float:
    """RMS Sampson distance (px) of the best linear ``E`` for a fixed ``lam``."""
    null_vector = np.linalg.svd(twoview.design_matrix(m.x1, m.x2, lam), full_matrices=False)[2][-1]
    E = twoview.nearest_essential(null_vector.reshape(3, 3))
    return float(camera.f_px * np.sqrt(np.mean(twoview.sampson_distance(E, lam, m.x1, m.x2) ** 2)))


def pencil_sweep(rng, camera: synthetic.StudyCamera, config: ProofConfig) -> dict:
    """Singular values of ``D(lam)`` over a grid of ``lam``, for each motion (noise-free).

    Per motion and ``lam``: the median over scenes of ``sigma_9 / sigma_1`` of the
    ``N x 9`` system, of ``|det D|`` normalized by the row norms for 9 of the matches, and of the
    RMS Sampson distance (px) of the best ``E`` with that ``lam`` held fixed."""
    grid = np.linspace(*config.lam_grid)
    out = {"lam": grid.tolist(), "true_lam": camera.lam}
    for motion in synthetic.MOTIONS:
        sigma, det, fit = [], [], []
        for _ in range(config.n_scenes):
            m = _scene(rng, camera, motion, config.n_points, config)
            sigma.append(twoview.pencil_spectrum(m.x1, m.x2, grid)[:, -1])
            det.append(twoview.pencil_determinant(m.x1[:9], m.x2[:9], grid))
            fit.append([_fixed_lam_fit_px(camera, m, lam) for lam in grid])
        sigma, det, fit = (np.median(np.array(v), axis=0) for v in (sigma, det, fit))
        at_zero = int(np.argmin(np.abs(grid)))
        out[motion] = {
            "sigma_min_ratio": sigma.tolist(),
            "normalized_det_9pt": det.tolist(),
            "fixed_lam_rms_px": fit.tolist(),
            "max_sigma_min_ratio": float(sigma.max()),
            "sigma_min_ratio_at_lam_0": float(sigma[at_zero]),
            "fixed_lam_rms_px_at_lam_0": float(fit[at_zero]),
        }
    return out


def minimal_recovery(rng, camera: synthetic.StudyCamera, config: ProofConfig) -> dict:
    """The 9-point solver on noise-free matches: per motion, the error of the root nearest the
    true ``lam`` (largest over scenes) and the number of real roots returned."""
    out = {}
    for motion in synthetic.MOTIONS:
        errors, counts, roots = [], [], []
        for _ in range(config.n_scenes):
            m = _scene(rng, camera, motion, 9, config)
            _, lams = twoview.radial_essential_9pt(m.x1, m.x2)
            counts.append(len(lams))
            roots.extend(lams.tolist())
            errors.append(float(np.min(np.abs(lams - camera.lam))) if len(lams) else np.inf)
        out[motion] = {
            "max_lam_error": float(np.max(errors)),
            "median_lam_error": float(np.median(errors)),
            "mean_real_roots": float(np.mean(counts)),
            "roots_in_range": [r for r in roots if -1.0 <= r <= 0.0],
        }
    return out


def monte_carlo(rng, camera: synthetic.StudyCamera, config: ProofConfig) -> dict:
    """RANSAC on noisy matches with outliers, ``trials`` random scenes per motion."""
    options = twoview.RansacOptions()
    out = {}
    for motion in synthetic.MOTIONS:
        lams, rotation, translation = [], [], []
        for trial in range(config.trials):
            m = _scene(
                rng,
                camera,
                motion,
                config.trial_points,
                config,
                noise_px=config.noise_px,
                outlier_ratio=config.outlier_ratio,
            )
            estimate = twoview.ransac_radial_essential(trial, m.x1, m.x2, options=options)
            if estimate is None:
                continue
            lams.append(estimate.lam)
            rotation.append(twoview.rotation_error_deg(estimate.R, m.R))
            translation.append(twoview.translation_error_deg(estimate.t, m.t))
        lams = np.array(lams)
        out[motion] = {
            "lam": lams.tolist(),
            "lam_mean": float(lams.mean()),
            "lam_std": float(lams.std()),
            "lam_median_abs_error": float(np.median(np.abs(lams - camera.lam))),
            "median_rotation_error_deg": float(np.median(rotation)),
            "median_translation_error_deg": float(np.median(translation)),
            "failed": config.trials - len(lams),
        }
    out["spread_ratio_forward_over_lateral"] = out["forward"]["lam_std"] / out["lateral"]["lam_std"]
    out["settings"] = {
        "trials": config.trials,
        "matches": config.trial_points,
        "noise_px": config.noise_px,
        "outlier_ratio": config.outlier_ratio,
        "lam_range": list(options.lam_range),
        "threshold_px": options.threshold * camera.f_px,
    }
    return out


def run_proof(seed: int, camera: synthetic.StudyCamera, config: ProofConfig) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "fake_depth": fake_depth_sweep(rng, camera, config),
        "pencil": pencil_sweep(rng, camera, config),
        "minimal_solver": minimal_recovery(rng, camera, config),
        "monte_carlo": monte_carlo(rng, camera, config),
    }
