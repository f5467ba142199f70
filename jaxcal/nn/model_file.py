"""Reading a jaxcal model file (one ``.safetensors``, :mod:`jaxcal.nn.checkpoints`) without
building its network: the tensors, the training configs and the measurements, with safetensors
and numpy alone (no flax, orbax or jax), so that a predictor whose programs are cached starts
without them."""

from __future__ import annotations

import json
import pathlib

EXPORT_FORMAT = "jaxcal-model"
# Metadata key of what was measured of a model file after training (read_measurements).
MEASUREMENTS_KEY = "measurements"


class CheckpointError(ValueError):
    """A checkpoint that is missing, truncated, corrupt or not jaxcal's."""


def one_line(error: BaseException) -> str:
    """``error`` as one line: its type and the first line of its message."""
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0] if text else ''}"[:300]


def read_model_file(path: pathlib.Path) -> tuple[dict, dict]:
    """``(metadata, tensors)`` of a jaxcal model file; :class:`CheckpointError` otherwise."""
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), "np") as handle:
            metadata = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()}  # noqa: SIM118
    except (SafetensorError, OSError) as error:
        raise CheckpointError(
            f"{path} is not a readable safetensors file: {one_line(error)}"
        ) from None
    if metadata.get("format") != EXPORT_FORMAT or not {"config", "members"} & set(metadata):
        raise CheckpointError(f"{path} is not a jaxcal model file (no jaxcal config metadata)")
    return metadata, tensors


def read_members(path) -> list[tuple[dict, dict, str]]:
    """``[(tensors, config, where), ...]``: the one model of a model file, or each member of an
    ensemble file (member ``i``'s tensors under ``member<i>/``, the prefix removed); ``where``
    names it in messages."""
    path = pathlib.Path(path)
    metadata, tensors = read_model_file(path)
    if "members" not in metadata:
        return [(tensors, json.loads(metadata["config"]), str(path))]
    try:
        configs = [member["config"] for member in json.loads(metadata["members"])]
    except (ValueError, TypeError, KeyError):
        raise CheckpointError(f"{path}: its ensemble metadata is not a list of members") from None
    prefixes = tuple(f"member{index}/" for index in range(len(configs)))
    stray = [name for name in tensors if not name.startswith(prefixes)]
    if stray:
        raise CheckpointError(f"{path}: {stray[0]} belongs to no member of the ensemble")
    return [
        (
            {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)},
            config,
            f"{path} member {index}",
        )
        for index, (prefix, config) in enumerate(zip(prefixes, configs, strict=True))
    ]


def check_layout(tensors: dict, layout: dict, where) -> None:
    """:class:`CheckpointError` unless ``tensors`` has exactly the names of ``layout``
    (``{name: shape}``, the network's) with those shapes."""
    missing = sorted(set(layout) - set(tensors))
    unexpected = sorted(set(tensors) - set(layout))
    if missing or unexpected:
        raise CheckpointError(
            f"{where} does not match its config: missing {missing[:3]}, unexpected {unexpected[:3]}"
        )
    for name, shape in layout.items():
        if tuple(tensors[name].shape) != tuple(shape):
            raise CheckpointError(
                f"{where}: {name} has shape {tuple(tensors[name].shape)}, expected {tuple(shape)}"
            )


def read_measurements(path) -> dict:
    """What was measured of the model file at ``path`` on validation sets and stored with it
    (:func:`jaxcal.nn.checkpoints.with_measurements`): JSON ``{"spread_temperature": {name: t},
    ...}``; ``{}`` for files without, ensembles, and checkpoints."""
    path = pathlib.Path(path)
    if not path.is_file():
        return {}
    from safetensors import safe_open

    with safe_open(str(path), "np") as handle:
        text = (handle.metadata() or {}).get(MEASUREMENTS_KEY)
    return {} if text is None else json.loads(text)
