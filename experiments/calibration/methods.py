"""The calibration methods compared: the two networks and the hand-crafted baseline.

'HandCrafted+OVP' (the paper's baseline, :func:`jaxcal.calibration.lines.estimate_lambda` with
``vanishing_points=True``): plumb lines give the distortion in image units, two orthogonal
vanishing points the focal length, and with it ``lam``; the principal point is the image centre
(not estimated). An image without enough curves, or without a pair of orthogonal vanishing
points, has no ``f`` and no ``lam`` (``NaN``).

'DeepSup + plumb lines' is DeepSup's camera fused with the view's straight lines
(:func:`jaxcal.calibration.fusion.fuse_with_lines`, ``python -m jaxcal.calibrate --method fused``):
``lam`` with the plumb lines, ``f`` replaced by a trusted pair of orthogonal vanishing points'
where the
view has one; the principal point stays the network's.

'Constant' is the floor every method must beat: the centre of each synthesis range for every
image, which is also what an untrained network predicts (``jaxcal.nn.models``).
"""

from __future__ import annotations

import time

import numpy as np

from experiments.calibration.networks import MODEL_LABELS, Network, predict_parameters

METHODS = ("deepsup", "multitask", "deepsup_fused", "handcrafted", "constant")
LABELS = MODEL_LABELS | {
    "deepsup_fused": "DeepSup + straight lines (lam fused, f where vanishing points are trusted)",
    "handcrafted": "HandCrafted+OVP",
    "constant": "Constant (range centres)",
}


def constant_parameters(n_images: int) -> np.ndarray:
    """``(n_images, 4)``: the centres of the paper's ranges of ``(f, cx, cy, lam)``."""
    from jaxcal.geometry.camera import PARAMETER_NAMES
    from jaxcal.training.configs import PAPER_RANGES

    centres = {name: 0.5 * (low + high) for name, (low, high) in PAPER_RANGES}
    return np.tile([centres[n] for n in PARAMETER_NAMES], (n_images, 1))


def handcrafted_parameters(images) -> tuple[np.ndarray, dict]:
    """``(predictions (N, 4) with NaN where unknown, counts)`` of the plumb-line estimator."""
    from jaxcal.calibration.lines import estimate_lambda

    rows, no_curves, no_focal = [], 0, 0
    for i in range(len(images)):
        try:
            result = estimate_lambda(images[i], vanishing_points=True)
        except ValueError:
            no_curves += 1
            rows.append([np.nan] * 4)
            continue
        if result["f"] is None:
            no_focal += 1
        unknown = np.nan
        rows.append(
            [
                unknown if result["f"] is None else result["f"],
                result["cx"],
                result["cy"],
                unknown if result["lam"] is None else result["lam"],
            ]
        )
    counts = {"too_few_curves": no_curves, "no_vanishing_points": no_focal}
    return np.asarray(rows, np.float64).reshape(-1, 4), counts


def fused_parameters(images, predictions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(predictions fused with each view's straight lines, the lines' weights in lam)``:
    ``lam`` with the plumb lines, ``f`` with trusted vanishing points
    (:func:`jaxcal.calibration.fusion.fuse_with_lines`)."""
    from jaxcal.calibration.fusion import fuse_with_lines

    fused = np.array(predictions, np.float64)
    weights = np.zeros(len(fused))
    for i in range(len(fused)):
        result = fuse_with_lines(images[i], *fused[i])
        fused[i, 0], fused[i, 3], weights[i] = result["f"], result["lam"], result["weight"]
    return fused, weights


def predict(
    method: str, networks: dict[str, Network], images, *, batch: int = 8, earlier=None
) -> dict:
    """``{"available", "note", "predictions" (N, 4) or None, "seconds"}`` for one method.

    ``earlier``: the results of methods already run on the same ``images``, by key;
    ``deepsup_fused`` fuses DeepSup's predictions from it rather than running DeepSup again."""
    started = time.perf_counter()
    if method == "handcrafted":
        predictions, counts = handcrafted_parameters(images)
        note = (
            f"{counts['too_few_curves']} images with too few curves, "
            f"{counts['no_vanishing_points']} more without orthogonal vanishing points (no f, lam)"
        )
        return {
            "available": True,
            "note": note,
            "predictions": predictions,
            "seconds": time.perf_counter() - started,
        }
    if method == "constant":
        return {
            "available": True,
            "note": "the centres of the synthesis ranges",
            "predictions": constant_parameters(len(images)),
            "seconds": time.perf_counter() - started,
        }
    if method == "deepsup_fused":
        return _fused_prediction(networks, images, batch, (earlier or {}).get("deepsup"))
    network = networks[method]
    if network.predictor is None:
        return {"available": False, "note": network.reason, "predictions": None, "seconds": 0.0}
    return {
        "available": True,
        "note": f"checkpoint {network.checkpoint}",
        "predictions": predict_parameters(network.predictor, images, batch=batch),
        "seconds": time.perf_counter() - started,
    }


def _fused_prediction(networks: dict[str, Network], images, batch: int, deepsup) -> dict:
    """DeepSup's result (``deepsup``, or run now when ``None``) with each view's ``lam`` fused."""
    if deepsup is None:
        deepsup = predict("deepsup", networks, images, batch=batch)
    if not deepsup["available"]:
        return deepsup
    started = time.perf_counter()
    predictions, weights = fused_parameters(images, deepsup["predictions"])
    return {
        "available": True,
        "note": f"{deepsup['note']}; lines' weight in log |lam|: median {np.median(weights):.2f}",
        "predictions": predictions,
        "seconds": deepsup["seconds"] + time.perf_counter() - started,
    }
