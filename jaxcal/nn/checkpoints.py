"""Checkpoints: orbax behind one module, and the one-file safetensors export used for inference.

A training checkpoint is an orbax ``CheckpointManager`` step with four items:

- ``model``: ``{"params": ..., "batch_stats": ...}`` — the network's pure-dict state,
- ``optimizer``: the optax state,
- ``loader``: the data iterator's JSON state (resume yields exactly the remaining batches),
- ``meta`` (JSON): ``{"format": "jaxcal-train-checkpoint", "version", "step", "rng_key",
  "config"}`` — the resolved training config is what rebuilds the model.

Orbax writes a step into a temporary directory and commits it only when every item is on disk,
so a process killed during a save leaves the previous step as the latest loadable one.

The exported model (``export_safetensors``) is one ``.safetensors`` file: every array of
``model`` under its ``/``-joined path (``params/backbone/conv1/kernel``), stored as bf16, fp16
or fp32, with the training config JSON in the file's metadata. Loading it needs only
``safetensors`` and numpy — no pickle anywhere.

An ensemble file (``export_ensemble``) holds several such models in one ``.safetensors``: member
``i``'s arrays under ``member<i>/``, and in the metadata ``members``, the JSON list of each
member's ``{"config", "step"}``. :func:`load_models_for_inference` reads either kind;
:func:`jaxcal.load_predictor` averages an ensemble's members (:class:`jaxcal.calibration.inference.
EnsemblePredictor`).

A weight average (``export_weight_average``) is one model again: the weighted mean of the arrays
of models that share an architecture, in practice a network and its own fine-tune (the
fine-tune's gains kept in part, the forgetting undone in part; Wortsman et al., "Robust
fine-tuning of zero-shot models", CVPR 2022). Its config is the last model's, with the members'
weights and steps under ``weight_average``.
"""

from __future__ import annotations

import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from jaxcal.nn.model_file import (
    EXPORT_FORMAT,
    MEASUREMENTS_KEY,
    CheckpointError,
    check_layout,
    read_measurements,
    read_members,
    read_model_file,
)
from jaxcal.nn.model_file import one_line as _one_line

FORMAT = "jaxcal-train-checkpoint"
VERSION = 1
CHECKPOINT_SUBDIR = "checkpoints"
_EXPORT_DTYPES = {"bfloat16": jnp.bfloat16, "float16": np.float16, "float32": np.float32}


def _ocp():
    # orbax is heavy to import; only training and checkpoint loading need it.
    import orbax.checkpoint as ocp

    return ocp


# ---- the training checkpoint manager ---------------------------------------------------------


def open_manager(directory, *, max_to_keep: int = 3, create: bool = True):
    """An orbax ``CheckpointManager`` over ``directory`` (absolute path; created if asked)."""
    ocp = _ocp()
    options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create)
    return ocp.CheckpointManager(pathlib.Path(directory).absolute(), options=options)


def save(manager, step: int, *, model_state, opt_state, loader_state: dict, meta: dict) -> None:
    """Start saving ``step`` (asynchronously; ``manager.wait_until_finished()`` before exit).

    Arrays are copied to host numpy first, so the caller may donate or overwrite its device
    buffers while the write proceeds."""
    ocp = _ocp()
    meta = {"format": FORMAT, "version": VERSION, "step": int(step), **meta}
    manager.save(
        int(step),
        args=ocp.args.Composite(
            model=ocp.args.StandardSave(jax.device_get(model_state)),
            optimizer=ocp.args.StandardSave(jax.device_get(opt_state)),
            loader=ocp.args.JsonSave(loader_state),
            meta=ocp.args.JsonSave(meta),
        ),
        force=True,
    )


def _check_meta(meta, where) -> dict:
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{where} is not a jaxcal training checkpoint (no jaxcal meta item)")
    if meta.get("version") != VERSION:
        raise CheckpointError(f"{where}: unsupported checkpoint version {meta.get('version')!r}")
    return meta


def restore_meta(manager, step: int | None = None) -> dict:
    """The ``meta`` item of ``step`` (default: the latest)."""
    ocp = _ocp()
    step = latest_step(manager) if step is None else step
    where = f"{manager.directory}/{step}"
    try:
        item = manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    except Exception as error:  # orbax raises many types; the user needs one line
        raise CheckpointError(
            f"{where} is not a readable jaxcal checkpoint: {_one_line(error)}"
        ) from None
    return _check_meta(item["meta"], where)


def latest_step(manager) -> int:
    step = manager.latest_step()
    if step is None:
        raise CheckpointError(f"{manager.directory} holds no finished checkpoint")
    return step


def restore(manager, *, model_target, opt_target=None, step: int | None = None) -> dict:
    """Restore ``step`` (default: the latest) into abstract targets (``jax.ShapeDtypeStruct``
    pytrees, from ``jax.eval_shape``). Returns ``{"model", "meta"}`` plus ``"optimizer"`` and
    ``"loader"`` when ``opt_target`` is given. A truncated or foreign checkpoint raises
    :class:`CheckpointError` with a one-line reason."""
    ocp = _ocp()
    step = latest_step(manager) if step is None else step
    meta = restore_meta(manager, step)
    items = {"model": ocp.args.StandardRestore(model_target)}
    if opt_target is not None:
        items["optimizer"] = ocp.args.StandardRestore(opt_target)
        items["loader"] = ocp.args.JsonRestore()
    try:
        restored = manager.restore(step, args=ocp.args.Composite(**items))
    except Exception as error:
        raise CheckpointError(
            f"{manager.directory}/{step} is truncated or corrupt: {_one_line(error)}"
        ) from None
    result = {name: restored[name] for name in items}
    result["meta"] = meta
    return result


# ---- model state <-> model --------------------------------------------------------------------


def create_model_from_config(config: dict, *, rngs: nnx.Rngs | None = None):
    """The (randomly initialized) network a training ``config`` dict describes."""
    from jaxcal.nn import models

    try:
        ranges = {name: tuple(bounds) for name, bounds in config["ranges"]}
        return models.create_model(
            config["model"],
            width=int(config["width"]),
            stage_sizes=tuple(config.get("stage_sizes", models.RESNET34_STAGES)),
            head_features=config.get("head_features"),
            ranges=ranges,
            distortion_target=config.get("distortion_target", "lam"),
            spread=bool(config.get("spread", False)),
            compute_dtype=config.get("compute_dtype", "float32"),
            rngs=nnx.Rngs(0) if rngs is None else rngs,
        )
    except (KeyError, TypeError) as error:
        raise CheckpointError(f"checkpoint config is incomplete: {_one_line(error)}") from None


def split_model(model):
    """``(graphdef, {"params": pure dict, "batch_stats": pure dict})``."""
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return graphdef, {
        "params": nnx.to_pure_dict(params),
        "batch_stats": nnx.to_pure_dict(batch_stats),
    }


def abstract_model_state(config: dict):
    """``(graphdef, model_state)`` of ``config``'s network with ``jax.ShapeDtypeStruct`` leaves,
    allocating nothing."""
    abstract = nnx.eval_shape(lambda: create_model_from_config(config))
    return split_model(abstract)


def state_arrays(model_state) -> dict:
    """Every array of a model state under its ``/``-joined name, as a model file stores it."""
    return _flatten(model_state)


def state_from_arrays(target, arrays: dict):
    """``target`` (a model state, of arrays or shapes) with each leaf replaced by the array of
    its name in ``arrays``."""
    return jax.tree_util.tree_map_with_path(
        lambda key_path, _: arrays[_path_name(key_path)], target
    )


def state_layout(model_state) -> dict[str, tuple]:
    """``{name: shape}`` of a model state's arrays under their ``/``-joined names, as a model
    file stores them."""
    return {name: tuple(value.shape) for name, value in _flatten(model_state).items()}


def merge_model(graphdef, model_state, *, train: bool = False):
    model = nnx.merge(graphdef, model_state["params"], model_state["batch_stats"])
    model.train() if train else model.eval()
    return model


# ---- loading for inference --------------------------------------------------------------------


def _checkpoint_directory(path: pathlib.Path) -> tuple[pathlib.Path, int | None]:
    """A workdir, a manager directory or one step's directory -> (manager dir, step or None)."""
    if (path / CHECKPOINT_SUBDIR).is_dir():
        return path / CHECKPOINT_SUBDIR, None
    if path.name.isdigit() and (path / "meta").is_dir():
        return path.parent, int(path.name)
    return path, None


def load_model_for_inference(path) -> tuple[nnx.Module, dict]:
    """``(model in eval mode, config dict)`` from a training workdir, an orbax checkpoint
    directory (its latest step, or one step's directory) or an exported ``.safetensors`` file.
    Parameters come back as float32 whatever precision they were stored in."""
    path = pathlib.Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.is_file():
        return _load_safetensors_model(path)
    directory, step = _checkpoint_directory(path)
    manager = open_manager(directory, create=False)
    try:
        meta = restore_meta(manager, step)
        graphdef, target = abstract_model_state(meta["config"])
        restored = restore(manager, model_target=target, step=meta["step"])
    finally:
        manager.close()
    return merge_model(graphdef, _as_float32(restored["model"])), meta["config"]


def _as_float32(tree):
    """Every leaf as a float32 jax array. Host arrays (a model file's bf16 tensors) are cast on
    the host: cast on the device, each distinct shape would compile a conversion of its own."""

    def cast(x):
        if isinstance(x, np.ndarray):
            return jnp.asarray(np.asarray(x, np.float32))
        return jnp.asarray(x, jnp.float32)

    return jax.tree.map(cast, tree)


def _flatten(tree, prefix="") -> dict[str, np.ndarray]:
    flat = {}
    for key, value in tree.items():
        name = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, dict):
            flat.update(_flatten(value, name))
        else:
            flat[name] = value
    return flat


def _check_export_dtype(dtype: str) -> None:
    if dtype not in _EXPORT_DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_EXPORT_DTYPES)}, got {dtype!r}")


def _stored_tensors(model, dtype: str) -> dict[str, np.ndarray]:
    """Every array of ``model``'s state under its ``/``-joined name, in ``dtype``."""
    _, state = split_model(model)
    return {name: _as_stored(value, dtype) for name, value in _flatten(state).items()}


def _as_stored(value, dtype: str) -> np.ndarray:
    return np.asarray(np.asarray(value), dtype=_EXPORT_DTYPES[dtype])


def _write_model_file(tensors: dict, out_path, **metadata: str) -> pathlib.Path:
    """``tensors`` to the jaxcal model file ``out_path``, ``metadata`` beside the format's own."""
    from safetensors.numpy import save

    from jaxcal.validation import write_bytes_atomic

    out_path = pathlib.Path(out_path)
    header = {"format": EXPORT_FORMAT, "version": str(VERSION)} | metadata
    # Through a temporary file and a rename: a killed export leaves no half-written model.
    write_bytes_atomic(out_path, save(tensors, metadata=header))
    return out_path


def export_safetensors(src_path, out_path, *, dtype: str = "bfloat16") -> pathlib.Path:
    """Write the model of ``src_path`` (anything :func:`load_model_for_inference` reads) to one
    ``.safetensors`` file in ``dtype`` (bfloat16 | float16 | float32), the config JSON and the
    training step (:func:`training_step`) in its metadata. Returns the written path."""
    _check_export_dtype(dtype)
    model, config = load_model_for_inference(src_path)
    step = training_step(src_path)
    metadata = {"config": json.dumps(config)} | ({} if step is None else {"step": str(step)})
    return _write_model_file(_stored_tensors(model, dtype), out_path, **metadata)


def with_measurements(src_path, out_path, measurements: dict) -> pathlib.Path:
    """A copy of the model file ``src_path`` at ``out_path`` (the same path is allowed) whose
    metadata also carries ``measurements`` (merged over what it held)."""
    src_path = pathlib.Path(src_path)
    metadata, tensors = read_model_file(src_path)
    merged = read_measurements(src_path) | dict(measurements)
    metadata = {k: v for k, v in metadata.items() if k not in ("format", "version")}
    metadata[MEASUREMENTS_KEY] = json.dumps(merged, sort_keys=True)
    return _write_model_file(tensors, out_path, **metadata)


def export_ensemble(src_paths, out_path, *, dtype: str = "bfloat16") -> pathlib.Path:
    """Write the models of ``src_paths`` (two or more, anything :func:`load_model_for_inference`
    reads) to one ``.safetensors`` ensemble file in ``dtype``. Returns the written path."""
    _check_export_dtype(dtype)
    if len(src_paths) < 2:
        raise ValueError(f"an ensemble needs at least two models, got {len(src_paths)}")
    tensors, members = {}, []
    for index, src in enumerate(src_paths):
        model, config = load_model_for_inference(src)
        for name, value in _stored_tensors(model, dtype).items():
            tensors[f"member{index}/{name}"] = value
        members.append({"config": config, "step": training_step(src)})
    return _write_model_file(tensors, out_path, members=json.dumps(members))


# What a model file's predictions depend on: members of a weight average must agree on all of it.
_INFERENCE_KEYS = (
    "model",
    "width",
    "stage_sizes",
    "head_features",
    "ranges",
    "distortion_target",
    "image_hw",
    "input_blur",
    "synthesis_ranges",
)


def _checked_weights(weights, count: int) -> np.ndarray:
    weights = np.full(count, 1.0 / count) if weights is None else np.asarray(weights, float)
    if weights.shape != (count,):
        raise ValueError(f"{count} models need {count} weights, got {weights.tolist()}")
    if not np.all(np.isfinite(weights)) or np.any(weights < 0) or weights.sum() <= 0:
        raise ValueError(f"weights must be >= 0 with a positive sum, got {weights.tolist()}")
    return weights / weights.sum()


def export_weight_average(
    src_paths, out_path, *, weights=None, dtype: str = "bfloat16"
) -> pathlib.Path:
    """Write the weighted mean of the models of ``src_paths`` (two or more, anything
    :func:`load_model_for_inference` reads, one architecture and input) to one ``.safetensors``
    model file in ``dtype``. ``weights`` default to equal; they are normalized to sum to 1.
    Batch-norm statistics are averaged like the parameters. Returns the written path."""
    _check_export_dtype(dtype)
    if len(src_paths) < 2:
        raise ValueError(f"a weight average needs at least two models, got {len(src_paths)}")
    weights = _checked_weights(weights, len(src_paths))
    total, configs = None, []
    for src, weight in zip(src_paths, weights, strict=True):
        model, config = load_model_for_inference(src)
        differing = [k for k in _INFERENCE_KEYS if configs and config.get(k) != configs[0].get(k)]
        if differing:
            raise ValueError(f"{src} differs from {src_paths[0]} in {', '.join(differing)}")
        configs.append(config)
        tensors = _stored_tensors(model, "float32")
        scaled = {name: weight * value.astype(np.float64) for name, value in tensors.items()}
        total = scaled if total is None else {k: total[k] + scaled[k] for k in total}
    config = dict(configs[-1])
    config["weight_average"] = [
        {"source": pathlib.Path(src).name, "weight": float(w), "step": training_step(src)}
        for src, w in zip(src_paths, weights, strict=True)
    ]
    stored = {name: _as_stored(value.astype(np.float32), dtype) for name, value in total.items()}
    return _write_model_file(stored, out_path, config=json.dumps(config))


def load_models_for_inference(path) -> list[tuple[nnx.Module, dict]]:
    """``[(model, config), ...]``: the members of an ensemble file, or the one model of anything
    else :func:`load_model_for_inference` reads."""
    path = pathlib.Path(path)
    if not path.is_file():
        return [load_model_for_inference(path)]
    return [_model_from_tensors(*member) for member in read_members(path)]


def training_step(path) -> int | None:
    """The training step of the model at ``path``: the orbax checkpoint's step (the latest for
    a workdir or manager directory), or the ``step`` an exported file records (``None`` when it
    records none)."""
    path = pathlib.Path(path)
    if path.is_file():
        from safetensors import safe_open

        with safe_open(str(path), "np") as handle:
            step = (handle.metadata() or {}).get("step")
        return None if step is None else int(step)
    directory, step = _checkpoint_directory(path)
    manager = open_manager(directory, create=False)
    try:
        return int(restore_meta(manager, step)["step"])
    finally:
        manager.close()


def _model_from_tensors(tensors: dict, config: dict, where) -> tuple[nnx.Module, dict]:
    """The model ``config`` describes, its state from ``tensors`` (``/``-joined names)."""
    graphdef, target = abstract_model_state(config)
    check_layout(tensors, state_layout(target), where)
    return merge_model(graphdef, _as_float32(state_from_arrays(target, tensors))), config


def _load_safetensors_model(path: pathlib.Path):
    metadata, tensors = read_model_file(path)
    if "config" not in metadata:
        raise CheckpointError(
            f"{path} is an ensemble of {len(json.loads(metadata['members']))} models, not one "
            "(jaxcal.nn.checkpoints.load_models_for_inference reads it)"
        )
    return _model_from_tensors(tensors, json.loads(metadata["config"]), path)


def _path_name(key_path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in key_path)


def main(argv=None) -> int:
    """``python -m jaxcal.nn.checkpoints export SRC OUT.safetensors [--dtype D]``, or
    ``ensemble OUT.safetensors SRC SRC... [--dtype D]``, or
    ``average OUT.safetensors SRC SRC... [--weights W W...] [--dtype D]``."""
    from jaxcal import allocator

    allocator.tune()  # before the first computation: XLA's buffers (jaxcal.allocator)
    import argparse
    import sys

    parser = argparse.ArgumentParser(
        prog="python -m jaxcal.nn.checkpoints",
        description="Export a training checkpoint (or an ensemble of them) to one .safetensors "
        "model file.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    export = commands.add_parser("export", help="checkpoint -> .safetensors (config in metadata)")
    export.add_argument("src", help="training workdir, orbax checkpoint directory or step")
    export.add_argument("out", help="the .safetensors file to write")
    export.add_argument("--dtype", default="bfloat16", choices=sorted(_EXPORT_DTYPES))
    for name, help_text in (
        ("ensemble", "two or more checkpoints -> one .safetensors ensemble (averaged)"),
        ("average", "two or more checkpoints of one network -> their weighted mean, one model"),
    ):
        many = commands.add_parser(name, help=help_text)
        many.add_argument("out", help="the .safetensors file to write")
        many.add_argument("src", nargs="+", help="training workdirs, checkpoints or model files")
        many.add_argument("--dtype", default="bfloat16", choices=sorted(_EXPORT_DTYPES))
        if name == "average":
            many.add_argument(
                "--weights", type=float, nargs="+", help="one per model (default equal)"
            )
    args = parser.parse_args(argv)
    try:
        if args.command == "average":
            out = export_weight_average(args.src, args.out, weights=args.weights, dtype=args.dtype)
        elif args.command == "ensemble":
            out = export_ensemble(args.src, args.out, dtype=args.dtype)
        else:
            out = export_safetensors(args.src, args.out, dtype=args.dtype)
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{out} ({out.stat().st_size / 2**20:.1f} MiB, {args.dtype})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
