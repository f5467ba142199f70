"""The networks under test: one DeepSup and one MultiTask checkpoint, each optional.

``--checkpoint PATH`` (repeatable) names a training workdir, an orbax checkpoint or an exported
``.safetensors`` file; the architecture comes from the checkpoint's own config (``"model"``).
Without any, the model shipped in the package is used where it exists. A network that is not
given, or cannot be loaded, is *unavailable*: its rows say so and why, the rest of the
experiment runs.
"""

from __future__ import annotations

import dataclasses

import numpy as np

MODEL_LABELS = {"deepsup": "DeepSup", "multitask": "MultiTask"}


@dataclasses.dataclass
class Network:
    """A loaded predictor (``jaxcal.load_predictor``), or the reason there is none."""

    model: str
    predictor: object | None = None
    checkpoint: str | None = None
    reason: str | None = None

    @property
    def label(self) -> str:
        return MODEL_LABELS[self.model]

    def describe(self) -> dict:
        """JSON-able: which checkpoint, or why the row is unavailable."""
        if self.predictor is None:
            return {"available": False, "reason": self.reason}
        config = self.predictor.config
        described = {
            "available": True,
            "checkpoint": self.checkpoint,
            "preset": config.get("preset"),
            "image_hw": list(config.get("image_hw", [])),
            "mirror": self.predictor.mirror,
        }
        if hasattr(self.predictor, "members"):  # an ensemble: image_hw is its first member's
            described["members_image_hw"] = [list(m.net_hw) for m in self.predictor.members]
        return described


SHIPPED_NAME = "jaxcal/assets/model.safetensors"


def load_networks(checkpoints, *, mirror: bool = False) -> dict[str, Network]:
    """``{"deepsup": Network, "multitask": Network}`` from the given checkpoint paths;
    ``mirror`` averages each prediction with the mirrored image's (``jaxcal.load_predictor``)."""
    from jaxcal.calibration.inference import DEFAULT_CHECKPOINT, load_predictor

    paths = [str(p) for p in checkpoints or ()]
    if not paths and DEFAULT_CHECKPOINT.is_file():
        paths = [str(DEFAULT_CHECKPOINT)]
    networks: dict[str, Network] = {}
    failures = []
    for path in paths:
        try:
            predictor = load_predictor(path, mirror=mirror)
        except ValueError as error:  # CheckpointError is a ValueError
            failures.append(f"{path}: {error}")
            continue
        model = predictor.config.get("model")
        if model not in MODEL_LABELS:
            failures.append(f"{path}: unknown model {model!r}")
            continue
        if model in networks:
            raise ValueError(
                f"two {MODEL_LABELS[model]} checkpoints given ({networks[model].checkpoint} and "
                f"{path}): pass one per architecture"
            )
        # The shipped model is named as in the repository, not by where it is installed.
        shown = SHIPPED_NAME if path == str(DEFAULT_CHECKPOINT) else path
        networks[model] = Network(model, predictor, shown)
    for model, label in MODEL_LABELS.items():
        if model not in networks:
            reason = f"no {label} checkpoint given (--checkpoint PATH)"
            if failures:
                reason += "; could not load " + "; ".join(failures)
            networks[model] = Network(model, reason=reason)
    return networks


def predict_parameters(predictor, images: np.ndarray, *, batch: int = 8) -> np.ndarray:
    """Per-image ``(f, cx, cy, lam)`` ``(N, 4)`` float64 (normalized, each image's own
    convention) for ``images (N, H, W, 3)`` of one size
    (:func:`jaxcal.calibration.inference.predict_rows`)."""
    from jaxcal.calibration.inference import predict_rows

    return predict_rows(predictor, images, batch=batch)
