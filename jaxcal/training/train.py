"""Training: short functions, one ``train_and_evaluate``, and ``python -m jaxcal.train``.

What one step does (all inside one ``jax.jit``, the state donated):

    key = fold_in(run_key, step)
    images, cameras = jaxcal.synthesize(key, uint8 sources, K, out_hw, variants=...)  # on device
    images, cameras = mirror (--mirror P) and photometric augmentation (--augment, --sharpen)
    images = every image blurred to one sharpness (input_blur; jaxcal.synthesis.resolution)
    predictions = model(images, train=True)        # DeepSup or MultiTask (jaxcal.nn.models)
    loss = sum over (cx, cy, f, lam[, lam_image]) of mean |prediction - label| / range width
    Adam update (optax)

The jit boundary is functional (flax's NNX performance guidance): the model is split once into a
``graphdef`` and pure-dict state (``params``, ``batch_stats``), and the jitted function merges
them inside. The train state is a plain pytree (:class:`TrainState`).

**Loss.** The paper's L1 regression loss per parameter with weight 1.0, computed on the
normalized labels (DESIGN.md) divided by each parameter's range width (``loss_scale="range"``):
``f`` spans 1.2 and ``cx`` 0.1, so without the scaling the principal point would contribute 12x
less gradient than the focal length for the same fraction of its range wrong. Scaled, each term is
"the fraction of its range the prediction is off", and the accuracy targets (``f`` within 5 %,
``lam`` 15 %, ``cx``/``cy`` 2 % relative) are all about 5-10 % of their ranges: comparable terms
deserve comparable weights.

**Scale-out.** Data parallel over every local device: a 1-D ``jax.sharding.Mesh`` named
``data``, the batch sharded along it, the state replicated; XLA inserts the gradient all-reduce
(and BatchNorm's cross-device batch statistics, so the step computes the same function on any
number of devices). ``--distributed`` calls ``jax.distributed.initialize()`` first; each process
then reads its own shard of the sources (``ShardByJaxProcess``) and contributes its local rows of
the global batch.

**Checkpoints** (:mod:`jaxcal.nn.checkpoints`): model, optimizer, loader state, step, RNG key and
config every ``checkpoint_every_steps``, at the end, and on SIGINT/SIGTERM (the signal finishes
the current step, saves, and exits with 128 + the signal number). ``--resume`` continues
exactly: the same parameters as a run that never stopped. ``--init jaxcal:RUN`` instead starts a
new run (its own schedule and optimizer state) from another run's network, to train on once a
schedule has ended; ``--init torchvision:PATH`` loads ImageNet weights into the backbone.

**What a user sees**: a progress bar (step, images/s, loss, ETA); ``config.json``,
``metrics.jsonl`` (one JSON object per log line, ``"kind": "train" | "val"``) and, at the end,
``curves.png`` in the workdir. Validation, at every epoch and every ``val_every_steps``, runs
on a fixed held-out synthetic set: the first ``val_images`` sources of the ``val`` split (street
seeds never trained on), each warped with a camera drawn from a fixed key, so every evaluation
sees the same images; it reports median and 90th-percentile relative errors of ``lam``, ``f``,
``cx`` and ``cy``.

**The cpu preset** (jaxcal.training.configs) fits in two hours on two cores; its comment says what
it reaches.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import math
import os
import pathlib
import shlex
import signal
import sys
import time
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxcal import allocator
from jaxcal.data import loader
from jaxcal.data.loader import InMemoryDataSource
from jaxcal.nn import checkpoints, compilation, models
from jaxcal.synthesis import resolution
from jaxcal.synthesis.augment import augment
from jaxcal.synthesis.synth import SynthesisRanges, centred_intrinsics, random_mirror
from jaxcal.training.cli import parse_args
from jaxcal.training.configs import (
    PRESETS,
    TrainConfig,
    config_from_dict,
    with_focal_range,
    with_overrides,
    with_train_scenes,
)

PARAMETER_NAMES = models.PARAMETER_NAMES  # the heads' order
DATA_AXIS = "data"
# The held-out set's cameras come from this seed whatever the run's seed, so that runs compare.
VALIDATION_SEED = 20190602
# Relative errors divide by max(|truth|, this): lam is drawn from [-1, 0] and may be ~0.
RELATIVE_ERROR_FLOOR = 1e-3
# Fields a resumed run may change; every other field defines the run and must match.
RESUMABLE_OVERRIDES = (
    "epochs",
    "max_steps",
    "val_every_steps",
    "log_every_steps",
    "checkpoint_every_steps",
    "keep_checkpoints",
    "loader_workers",
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TrainState:
    """The whole optimization state as a pytree: ``model = {"params", "batch_stats"}``."""

    model: dict
    opt_state: Any
    step: jax.Array  # int32 ()
    key: jax.Array  # typed PRNG key (); per-step keys are fold_in(key, step)


# ---- model, optimizer, state ----------------------------------------------------------------


def learning_rate_schedule(config: TrainConfig, total_steps: int) -> optax.Schedule:
    """Linear warmup to ``learning_rate``, then constant or cosine decay to 0 at the end."""
    warmup = min(config.warmup_steps, max(total_steps - 1, 0))
    if config.lr_schedule == "cosine":
        decay = optax.cosine_decay_schedule(config.learning_rate, max(total_steps - warmup, 1))
    else:
        decay = optax.constant_schedule(config.learning_rate)
    if warmup == 0:
        return decay
    ramp = optax.linear_schedule(
        config.learning_rate / max(warmup, 1), config.learning_rate, warmup
    )
    return optax.join_schedules([ramp, decay], [warmup])


@functools.lru_cache(maxsize=16)
def make_optimizer(config: TrainConfig, total_steps: int) -> optax.GradientTransformation:
    """Adam (the paper's optimizer) on the schedule above; cached, so that the jitted step of an
    identical run (a resumed one, in the same process) is the one already compiled."""
    return optax.adam(learning_rate_schedule(config, total_steps))


# What must agree for a jaxcal checkpoint's weights to initialize a run.
# ``distortion_target`` is not among them: the layers are the same, and a network trained on one
# target is a fair starting point for the other.
ARCHITECTURE_KEYS = ("model", "width", "stage_sizes", "head_features", "ranges")


def _load_init_weights(config: TrainConfig, graphdef, model_state: dict) -> dict:
    """``model_state`` replaced by ``config.init``'s weights: ``torchvision:PATH`` (the
    backbone) or ``jaxcal:PATH`` (the whole network: a workdir, checkpoint or exported file)."""
    from jaxcal.nn import torch_convert

    kind, _, path = config.init.partition(":")
    if kind == "jaxcal" and path:
        return _overlay(model_state, _jaxcal_init_weights(config, path))
    if kind != "torchvision" or not path:
        raise ValueError(f"--init must be torchvision:PATH or jaxcal:PATH, got {config.init!r}")
    model = checkpoints.merge_model(graphdef, model_state, train=True)
    torch_convert.load_torchvision_backbone(model.backbone, path)
    return checkpoints.split_model(model)[1]


def _overlay(fresh: dict, loaded: dict) -> dict:
    """``fresh`` with every leaf that ``loaded`` also has replaced by ``loaded``'s: a network
    gaining spread heads keeps the rest of its weights and starts the new layers fresh."""
    if not isinstance(fresh, dict):
        return loaded
    return {k: _overlay(v, loaded[k]) if k in loaded else v for k, v in fresh.items()}


def _jaxcal_init_weights(config: TrainConfig, path: str) -> dict:
    """Parameters and BatchNorm statistics of a jaxcal model with the same architecture (to go
    on training it with a new schedule, data or resolution)."""
    model, stored = checkpoints.load_model_for_inference(path)
    ours = config.to_json_dict()
    different = [k for k in ARCHITECTURE_KEYS if json.dumps(stored.get(k)) != json.dumps(ours[k])]
    if different:
        raise ValueError(
            f"--init jaxcal:{path}: its network differs in {different} "
            f"({', '.join(f'{k}={stored.get(k)!r}' for k in different)})"
        )
    return checkpoints.split_model(model)[1]


def create_train_state(
    config: TrainConfig, *, key: jax.Array, total_steps: int, shapes_only: bool = False
):
    """``(graphdef, optimizer, TrainState)`` at step 0; ``key`` seeds init and the run.

    ``shapes_only`` gives ``jax.ShapeDtypeStruct`` leaves (a target to restore into) without
    computing anything."""
    config_dict = config.to_json_dict()
    tx = make_optimizer(config, total_steps)
    init_key, run_key = jax.random.split(key)

    def init(key):
        model = checkpoints.create_model_from_config(config_dict, rngs=nnx.Rngs(params=key))
        return checkpoints.split_model(model)

    if shapes_only:
        graphdef, model_state = nnx.eval_shape(lambda: init(init_key))
        opt_state = jax.eval_shape(tx.init, model_state["params"])
    else:
        graphdef, model_state = init(init_key)
        if config.init:
            model_state = _load_init_weights(config, graphdef, model_state)
        # One compiled program: eagerly, each parameter's zeros would be its own dispatch.
        opt_state = jax.jit(tx.init)(model_state["params"])
    state = TrainState(
        model=model_state, opt_state=opt_state, step=jnp.zeros((), jnp.int32), key=run_key
    )
    return graphdef, tx, state


# ---- the jitted computations (pure; jit-ed once in train_and_evaluate) -----------------------


def synthesis_ranges(config: TrainConfig) -> SynthesisRanges:
    """The camera ranges the training images are drawn from (``TrainConfig`` keeps them as
    plain tuples so that configs stays free of jax)."""
    return SynthesisRanges(**config.synthesis_ranges_dict())


# Validation cameras are always drawn lam first, whatever the training draw: validation
# figures stay comparable between runs trained with either.
VALIDATION_CAMERA_DRAW = "lam_first"


def synthesize_batch(key, batch: dict, config: TrainConfig, *, variants: int, draw: str):
    """uint8 sources ``{"image": (B, H, W, 3), "K": (B, 3, 3)}`` -> ``(images (B variants, h, w,
    3) float32, labels {name: (B variants,)})`` in the output image's normalized convention,
    cameras drawn from ``synthesis_ranges(config)`` in the order ``draw``."""
    from jaxcal.synthesis.synth import synthesize

    images, cameras = synthesize(
        key,
        batch["image"],
        batch["K"],
        config.image_hw,
        ranges=synthesis_ranges(config),
        variants=variants,
        supersample=config.supersample,
        draw=draw,
    )
    return images, {name: getattr(cameras, name) for name in PARAMETER_NAMES}


def l1_losses(predictions: dict, labels: dict, config: TrainConfig) -> dict:
    """Per-parameter mean L1 over the batch, in units of the range widths (or raw); with
    ``distortion_target="lam_image"`` also on ``lam_image = lam / f**2`` (jaxcal.nn.models)."""
    ranges = {**config.ranges_dict(), "lam_image": models.LAM_IMAGE_RANGE}
    names = PARAMETER_NAMES
    if config.distortion_target == "lam_image":
        labels = {**labels, "lam_image": models.lam_image(labels["lam"], labels["f"])}
        names = (*PARAMETER_NAMES, "lam_image")
    losses = {}
    for name in names:
        error = jnp.abs(predictions[name] - labels[name])
        if config.loss_scale == "range":
            error = error / (ranges[name][1] - ranges[name][0])
        losses[name] = jnp.mean(error)
    return losses


def spread_losses(predictions: dict, labels: dict, config: TrainConfig) -> dict:
    """Per-parameter mean Laplace negative log-likelihood ``|e| / b + log b`` of each value's
    error ``e`` under its predicted scale ``b`` (``spread_NAME``), both in units of the range
    width as the L1 is, the error held fixed: the spreads learn how far to trust a value, and the
    values are trained by the L1 alone."""
    ranges = config.ranges_dict()
    losses = {}
    for name in PARAMETER_NAMES:
        width = ranges[name][1] - ranges[name][0] if config.loss_scale == "range" else 1.0
        error = jax.lax.stop_gradient(jnp.abs(predictions[name] - labels[name])) / width
        scale = predictions[f"spread_{name}"] / width
        losses[f"nll_{name}"] = jnp.mean(error / scale + jnp.log(scale))
    return losses


def training_images(step_key, batch: dict, config: TrainConfig):
    """A step's training images and labels: the synthesis, the random mirror, the photometric
    augmentation (validation images get the synthesis only)."""
    images, labels = synthesize_batch(
        step_key, batch, config, variants=config.variants, draw=config.camera_draw
    )
    if config.mirror:
        mirror_key = jax.random.fold_in(step_key, 2)
        images, cx = random_mirror(mirror_key, images, labels["cx"], config.mirror)
        labels = {**labels, "cx": cx}
    if config.augment.enabled:
        images = augment(jax.random.fold_in(step_key, 1), images, config=config.augment)
    return matched_sharpness(images, labels["f"], batch["K"], config), labels


def matched_sharpness(images, f, source_K, config: TrainConfig):
    """``images`` blurred to ``config.input_blur`` from each one's magnification (its ``f``
    over its source's focal length; ``source_K (B, 3, 3)`` of the sources, each the source of
    the same number of consecutive images; jaxcal.synthesis.resolution), as the predictor blurs
    every
    input."""
    if not config.input_blur:
        return images
    variants = images.shape[0] // source_K.shape[0]
    source_focal = jnp.repeat(source_K[:, 0, 0], variants)
    magnification = resolution.synthesis_magnification(f, config.image_hw[1], source_focal)
    return resolution.blur_to(images, magnification, config.input_blur)


def train_step(state: TrainState, batch: dict, *, graphdef, tx, config: TrainConfig):
    """One optimization step -> ``(new state, metrics {"loss", "l1_cx", ...} scalars)``."""
    images, labels = training_images(jax.random.fold_in(state.key, state.step), batch, config)

    def loss_fn(params):
        model = nnx.merge(graphdef, params, state.model["batch_stats"])
        predictions = model(images, train=True)
        losses = l1_losses(predictions, labels, config)
        total = sum(losses.values())
        if config.spread:
            nll = spread_losses(predictions, labels, config)
            total = total + config.spread_weight * sum(nll.values())
            losses = {**losses, **nll}
        batch_stats = nnx.to_pure_dict(nnx.state(model, nnx.BatchStat))
        return total, (losses, batch_stats)

    grads, (losses, batch_stats) = jax.grad(loss_fn, has_aux=True)(state.model["params"])
    updates, opt_state = tx.update(grads, state.opt_state, state.model["params"])
    params = optax.apply_updates(state.model["params"], updates)
    new_state = TrainState(
        model={"params": params, "batch_stats": batch_stats},
        opt_state=opt_state,
        step=state.step + 1,
        key=state.key,
    )
    l1 = {n: v for n, v in losses.items() if not n.startswith("nll_")}
    metrics = {
        "loss": sum(l1.values()),
        **{f"l1_{n}": v for n, v in l1.items()},
        **{n: v for n, v in losses.items() if n.startswith("nll_")},
    }
    return new_state, metrics


def eval_step(model_state: dict, batch: dict, key, *, graphdef, config: TrainConfig, variants: int):
    """Predictions (BatchNorm running averages) and labels for a batch of val sources.

    Source ``i`` of the set (``batch["index"]``) is warped with ``fold_in(key, i)`` on its own,
    so the held-out images do not depend on how the set is cut into batches (device count)."""

    def one_source(index, image, K):
        single = {"image": image[None], "K": K[None]}
        key_i = jax.random.fold_in(key, index)
        return synthesize_batch(
            key_i, single, config, variants=variants, draw=VALIDATION_CAMERA_DRAW
        )

    images, labels = jax.vmap(one_source)(batch["index"], batch["image"], batch["K"])
    images = images.reshape(-1, *images.shape[2:])
    labels = jax.tree.map(lambda v: v.reshape(-1), labels)
    images = matched_sharpness(images, labels["f"], batch["K"], config)
    model = nnx.merge(graphdef, model_state["params"], model_state["batch_stats"])
    predictions = model(images, train=False)
    return {"prediction": predictions, "label": labels}


# ---- devices ----------------------------------------------------------------------------------


def make_mesh(devices=None) -> Mesh:
    """A 1-D data-parallel mesh over ``devices`` (default: every device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def replicate(tree, mesh: Mesh):
    """Host values -> arrays replicated over ``mesh``. On several hosts ``device_put`` cannot
    address the other hosts' devices: each process provides its copy of every leaf."""
    sharding = replicated(mesh)
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def leaf(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(leaf(jax.random.key_data(x)))
        host = np.asarray(x)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree.map(leaf, tree)


def batch_sharded(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec(DATA_AXIS))


def global_batch(local_batch: dict, mesh: Mesh) -> dict:
    """This process's rows -> global arrays sharded along the batch axis."""
    sharding = batch_sharded(mesh)
    return {
        name: jax.make_array_from_process_local_data(sharding, np.asarray(value))
        for name, value in local_batch.items()
    }


@functools.lru_cache(maxsize=16)
def jit_train_step(graphdef, config: TrainConfig, total_steps: int, mesh: Mesh):
    """The jitted :func:`train_step` (state donated, outputs replicated over ``mesh``); cached
    per run definition, as jax caches compilations per jitted function."""
    tx = make_optimizer(config, total_steps)
    step = functools.partial(train_step, graphdef=graphdef, tx=tx, config=config)
    return compilation.jit(step, donate_argnums=0, out_shardings=replicated(mesh))


@functools.lru_cache(maxsize=16)
def jit_eval_step(graphdef, config: TrainConfig, mesh: Mesh, variants: int):
    step = functools.partial(eval_step, graphdef=graphdef, config=config, variants=variants)
    return compilation.jit(step, out_shardings=replicated(mesh))


# ---- data -------------------------------------------------------------------------------------


def streets_cache_dir() -> pathlib.Path:
    """Where rendered street views are cached: ``$JAXCAL_CACHE/streets`` (default
    ``~/.cache/jaxcal/streets``), so that every run after the first reads PNGs."""
    root = os.environ.get("JAXCAL_CACHE") or os.path.join("~", ".cache", "jaxcal")
    return pathlib.Path(os.path.expanduser(root)) / "streets"


def make_data_source(config: TrainConfig, split: str):
    """``jaxcal.data.make_source(config.data, split=split, size=config.source_hw)``; plain
    ``streets`` is cached in :func:`streets_cache_dir`, ``source_options`` go to the training
    split's source. With ``handheld_scenes``, ``indoor_scenes`` or ``overlook_scenes`` the
    training split is the driving views (the first ``source_records`` of them) followed by that
    many hand-held views, then that many indoor ones, then that many from above."""
    from jaxcal import data

    spec = f"streets:{streets_cache_dir()}" if config.data == "streets" else config.data
    options = dict(config.source_options) if split == "train" else {}
    if config.source_focal is not None:
        options["K"] = centred_intrinsics(config.source_hw, config.source_focal)
    if config.source_render_scale != 1:
        options["render_scale"] = config.source_render_scale
    source = data.make_source(spec, split=split, size=config.source_hw, **options)
    extras = config.extra_viewpoint_scenes()
    if split != "train" or not (extras or config.real_sources):
        return source
    parts = [source]
    for viewpoint, n_scenes in extras:
        extra_options = {
            **options,
            "n_scenes": n_scenes,
            "views_per_scene": 1,
            "render_options": {**options.get("render_options", {}), "viewpoint": viewpoint},
        }
        parts.append(data.make_source(spec, split=split, size=config.source_hw, **extra_options))
    real = make_real_sources(config)
    lengths = [config.source_records] + [None] * (len(extras) + len(real))
    return loader.ConcatDataSource(parts + real, lengths=lengths)


def make_real_sources(config: TrainConfig) -> list:
    """The training split of ``config.real_sources``: a :class:`~jaxcal.data.panoramas.
    PanoramaSource` per ``panoramas:DIR`` (views at ``source_hw`` and the streets' source focal
    length, shared out per scene where ``DIR/../pool.json`` names them), a
    :class:`~jaxcal.data.folder.FolderSource` per scene folder of ``photos:DIR``."""
    from jaxcal.data.folder import FolderSource
    from jaxcal.data.panoramas import PanoramaSource, scenes_of_pool

    focal = 0.35 if config.source_focal is None else config.source_focal
    parts = []
    for spec in config.real_sources:
        kind, _, where = spec.partition(":")
        root = pathlib.Path(where).expanduser()
        if kind == "panoramas":
            parts.append(
                PanoramaSource(
                    root,
                    "train",
                    size=config.source_hw,
                    focal=focal,
                    views_per_panorama=config.panorama_views,
                    seed=config.seed,
                    scene_of=scenes_of_pool(root.parent / "pool.json"),
                )
            )
            continue
        folder = root / "train"
        scenes = sorted(d for d in folder.iterdir() if d.is_dir()) if folder.is_dir() else []
        if not scenes:
            raise ValueError(f"real source {spec!r}: no scene folders in {folder}")
        parts += [FolderSource(scene, split="all", size=config.source_hw) for scene in scenes]
    return parts


class SelectSourceFields(loader.MapTransform):
    """Loader map keeping what the step reads (``image``, ``K``) from a record."""

    def map(self, element: dict) -> dict:
        return {"image": element["image"], "K": np.asarray(element["K"], np.float32)}


def num_train_sources(config: TrainConfig, source) -> int:
    """The records the sampler draws from: the first ``source_records`` (all by default), or
    with added viewpoints all of them (the limit is on the driving part, already applied)."""
    n = len(source)
    if config.source_records is None or config.extra_viewpoint_scenes() or config.real_sources:
        return n
    return min(n, config.source_records)


def make_train_loader(config: TrainConfig, source, *, num_records: int, distributed: bool):
    """Endless shuffled passes over this process's shard, ``sources_per_step / processes``
    records per batch."""
    processes = jax.process_count()
    if config.sources_per_step % processes:
        raise ValueError(
            f"batch_size / variants = {config.sources_per_step} sources per step must divide "
            f"over {processes} processes"
        )
    shard = (
        loader.ShardByJaxProcess(drop_remainder=True)
        if distributed
        else loader.ShardOptions(shard_index=0, shard_count=1)
    )
    sampler = loader.IndexSampler(
        num_records, shard_options=shard, shuffle=True, num_epochs=None, seed=config.seed
    )
    return loader.DataLoader(
        data_source=source,
        sampler=sampler,
        operations=[
            SelectSourceFields(),
            loader.Batch(config.sources_per_step // processes, drop_remainder=True),
        ],
        worker_count=config.loader_workers,
    )


@dataclasses.dataclass(frozen=True)
class ValidationSet:
    """The fixed held-out set: ``sources`` batches (host numpy, padded) and a row mask.

    Each source is warped ``variants`` times from its own key (:func:`eval_step`); the mask
    marks the ``num_images`` real synthetic images among the padded ones."""

    batches: tuple
    masks: tuple
    variants: int
    num_images: int


def build_validation_set(config: TrainConfig, source, *, batch_sources: int) -> ValidationSet:
    """The first ``ceil(val_images / variants)`` val sources, read once, in padded batches."""
    variants = max(1, math.ceil(config.val_images / len(source)))
    needed = math.ceil(config.val_images / variants)
    records = [source[i] for i in range(needed)]
    batches, masks = [], []
    for start in range(0, needed, batch_sources):
        chunk = records[start : start + batch_sources]
        padded = chunk + [chunk[-1]] * (batch_sources - len(chunk))
        indices = np.minimum(np.arange(start, start + batch_sources), needed - 1)
        batches.append(
            {
                "image": np.stack([r["image"] for r in padded]),
                "K": np.stack([np.asarray(r["K"], np.float32) for r in padded]),
                "index": indices.astype(np.int32),
            }
        )
        first = start * variants
        rows = first + np.arange(batch_sources * variants)
        # synthesize orders its output source-major: row = source * variants + variant.
        real = (rows < config.val_images) & (rows // variants - start < len(chunk))
        masks.append(real)
    return ValidationSet(tuple(batches), tuple(masks), variants, config.val_images)


def relative_error_summary(predictions: dict, labels: dict) -> dict:
    """``{"median_rel_lam", "p90_rel_lam", ...}`` and mean absolute errors, over numpy rows."""
    summary = {}
    for name in PARAMETER_NAMES:
        truth, estimate = np.asarray(labels[name]), np.asarray(predictions[name])
        relative = np.abs(estimate - truth) / np.maximum(np.abs(truth), RELATIVE_ERROR_FLOOR)
        summary[f"median_rel_{name}"] = float(np.median(relative))
        summary[f"p90_rel_{name}"] = float(np.percentile(relative, 90))
        summary[f"mae_{name}"] = float(np.mean(np.abs(estimate - truth)))
    return summary


def validate(eval_fn, model_state, val_set: ValidationSet, mesh: Mesh) -> dict:
    """Run the held-out set and summarize its relative errors."""
    key = jax.random.key(VALIDATION_SEED)
    collected = {"prediction": [], "label": []}
    process_rows = _process_rows(mesh)
    for batch, mask in zip(val_set.batches, val_set.masks, strict=True):
        local = {name: value[process_rows(len(value))] for name, value in batch.items()}
        out = jax.device_get(eval_fn(model_state, global_batch(local, mesh), key))
        for part in collected:
            collected[part].append({n: np.asarray(v)[mask] for n, v in out[part].items()})
    merged = {
        part: {n: np.concatenate([c[n] for c in chunks]) for n in PARAMETER_NAMES}
        for part, chunks in collected.items()
    }
    return relative_error_summary(merged["prediction"], merged["label"])


def _process_rows(mesh: Mesh):
    """This process's slice of a global batch of ``n`` rows."""
    count, index = jax.process_count(), jax.process_index()

    def rows(n):
        per = n // count
        return slice(index * per, (index + 1) * per)

    return rows


# ---- what the user sees -----------------------------------------------------------------------


class MetricsLog:
    """``metrics.jsonl``: one JSON object per line; on resume, lines past the restored step
    (written after the last checkpoint of the interrupted run) are dropped. Only the primary
    process of a multi-host run writes (``enabled``)."""

    def __init__(self, path: pathlib.Path, *, resume_step: int | None = None, enabled=True):
        self.path, self.enabled = path, enabled
        if not enabled:
            return
        if resume_step is None or not path.exists():
            path.write_text("")
        else:
            kept = [
                line
                for line in path.read_text().splitlines()
                if line.strip() and json.loads(line).get("step", 0) <= resume_step
            ]
            path.write_text("".join(f"{line}\n" for line in kept))

    def write(self, record: dict) -> None:
        if not self.enabled:
            return
        with self.path.open("a") as handle:
            handle.write(json.dumps(record) + "\n")

    def records(self) -> list[dict]:
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]


def plot_curves(records: list[dict], out_path: pathlib.Path) -> pathlib.Path | None:
    """Training loss and validation median relative errors against step, as a PNG (None
    without matplotlib)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    train = [r for r in records if r.get("kind") == "train"]
    val = [r for r in records if r.get("kind") == "val"]
    figure, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    curves = ("loss", *(f"l1_{n}" for n in (*PARAMETER_NAMES, "lam_image")))
    for name in (n for n in curves if train and n in train[0]):
        left.plot([r["step"] for r in train], [r[name] for r in train], label=name)
    left.set(xlabel="step", ylabel="L1 (fraction of range)", yscale="log", title="training")
    left.legend()
    for name in PARAMETER_NAMES:
        right.plot(
            [r["step"] for r in val], [r[f"median_rel_{name}"] for r in val], "o-", label=name
        )
    right.set(xlabel="step", ylabel="median relative error", yscale="log", title="validation")
    right.legend()
    figure.tight_layout()
    figure.savefig(out_path, dpi=100)
    plt.close(figure)
    return out_path


class StopOnSignal:
    """SIGINT/SIGTERM set ``signum`` instead of killing the process, so that the loop can
    finish its step and save; a second SIGINT interrupts at once."""

    def __init__(self):
        self.signum = None
        self._previous = {}

    def _handle(self, signum, frame):
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not the main thread: no handlers
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc_info):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def requested(self) -> int | None:
        """The signal received, by any process: all processes of a multi-host run agree (one
        tiny all-gather per step), so that they stop, and save, at the same step."""
        if jax.process_count() == 1:
            return self.signum
        from jax.experimental import multihost_utils

        received = multihost_utils.process_allgather(np.int32(self.signum or 0))
        return int(np.max(received)) or None


def _progress(console, *, enabled: bool = True):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("step {task.completed}/{task.total}"),
        BarColumn(),
        TextColumn("{task.fields[images_per_s]:.1f} img/s"),
        TextColumn("loss {task.fields[loss]:.4f}"),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        console=console,
        disable=not enabled,
    )


# ---- the run ----------------------------------------------------------------------------------


def check_resumable(stored: TrainConfig, config: TrainConfig) -> None:
    """Raise ``ValueError`` if ``config`` changes a field that defines the stored run."""
    changed = [
        f.name
        for f in dataclasses.fields(TrainConfig)
        if f.name not in RESUMABLE_OVERRIDES and getattr(stored, f.name) != getattr(config, f.name)
    ]
    if changed:
        raise ValueError(f"--resume: the checkpoint was trained with different {changed}")


def write_config(workdir: pathlib.Path, config: TrainConfig, command: str | None) -> None:
    record = {"config": config.to_json_dict(), "command": command}
    (workdir / "config.json").write_text(json.dumps(record, indent=2) + "\n")


@dataclasses.dataclass
class _Run:
    """Host-side objects of one run, shared by the loop's helpers."""

    config: TrainConfig
    workdir: pathlib.Path
    manager: Any
    console: Any
    mesh: Mesh
    iterator: Any
    total_steps: int
    steps_per_epoch: int
    log: MetricsLog | None = None

    def save(self, state: TrainState, step: int) -> None:
        checkpoints.save(
            self.manager,
            step,
            model_state=state.model,
            opt_state=state.opt_state,
            loader_state=self.iterator.get_state(),
            meta={
                "rng_key": np.asarray(jax.random.key_data(state.key)).tolist(),
                "config": self.config.to_json_dict(),
            },
        )

    def restore(self, target: TrainState) -> TrainState:
        restored = checkpoints.restore(
            self.manager, model_target=target.model, opt_target=target.opt_state
        )
        meta = restored["meta"]
        self.iterator.set_state(restored["loader"])
        self.console.log(f"resumed from step {meta['step']} in {self.manager.directory}")
        return TrainState(
            model=restored["model"],
            opt_state=restored["optimizer"],
            step=jnp.asarray(meta["step"], jnp.int32),
            key=jax.random.wrap_key_data(jnp.asarray(meta["rng_key"], jnp.uint32)),
        )

    def epoch(self, step: int) -> float:
        return step / self.steps_per_epoch

    def validation_due(self, step: int) -> bool:
        every = self.config.val_every_steps
        return (
            step % self.steps_per_epoch == 0
            or step == self.total_steps
            or bool(every and step % every == 0)
        )

    def checkpoint_due(self, step: int) -> bool:
        return step % self.config.checkpoint_every_steps == 0 or step == self.total_steps


def _check_workdir(manager, workdir, config: TrainConfig, resume: bool) -> bool:
    """Whether ``workdir`` holds checkpoints of this run (same config); ``ValueError`` where it
    holds another run's (or, with ``resume``, a different config's)."""
    if resume:
        stored = config_from_dict(checkpoints.restore_meta(manager)["config"])
        check_resumable(stored, config)
        return True
    if manager.latest_step() is None:
        return False
    try:
        check_resumable(config_from_dict(checkpoints.restore_meta(manager)["config"]), config)
    except (ValueError, checkpoints.CheckpointError):
        raise ValueError(
            f"{workdir} already holds checkpoints: pass --resume, or choose a new --workdir"
        ) from None
    return True


def finished_message(workdir: pathlib.Path, step: int, *, curves: pathlib.Path | None) -> str:
    """Where a finished run's model and curves are, and how to use the model."""
    model = workdir / checkpoints.CHECKPOINT_SUBDIR
    drawn = (
        f"curves {curves}"
        if curves is not None
        else "curves not drawn (matplotlib is missing: pip install matplotlib)"
    )
    return (
        f"training complete at step {step}: model in {model} (use it with python -m "
        f"jaxcal.calibrate IMAGE --checkpoint {workdir}, or export one file with python -m "
        f"jaxcal.nn.checkpoints export {workdir} OUT.safetensors); {drawn}"
    )


def _check_sources(config: TrainConfig, source, mesh: Mesh) -> None:
    """One clear error before compiling anything: device split and source field of view."""
    from jaxcal.synthesis.synth import check_source_covers

    if config.sources_per_step % mesh.size:
        raise ValueError(
            f"{config.sources_per_step} sources per step do not divide over {mesh.size} devices"
        )
    record = source[0]
    if abs(float(record.get("lam", 0.0))) > 1e-6:
        raise ValueError(
            f"{source!r} has distorted images (lam = {float(record['lam']):.4g}): the synthesis "
            "needs undistorted (pinhole) sources"
        )
    check_source_covers(
        record["K"], record["image"].shape[:2], config.image_hw,
        synthesis_ranges(config), name=repr(source),
    )  # fmt: skip


def _train_record(run: _Run, step: int, pending: list, images: int, window_start: float, lr):
    """The mean of the steps' metrics since the last log line, as one JSON-able record.

    The clock stops after the fetch: steps are dispatched asynchronously, so before it the
    window would hold only their dispatch time."""
    fetched = jax.device_get(pending)
    seconds = time.perf_counter() - window_start
    averaged = {name: float(np.mean([m[name] for m in fetched])) for name in fetched[0]}
    return {
        "kind": "train",
        "step": step,
        "epoch": run.epoch(step),
        "lr": float(lr),
        "images_per_s": images / max(seconds, 1e-9),
        "time": time.time(),
        **averaged,
    }


def _validation_record(run: _Run, step: int, summary: dict) -> dict:
    run.console.log(
        f"val step {step}: median relative error "
        + ", ".join(f"{n} {summary[f'median_rel_{n}']:.3f}" for n in PARAMETER_NAMES)
    )
    return {"kind": "val", "step": step, "epoch": run.epoch(step), **summary}


def train_and_evaluate(
    config: TrainConfig,
    workdir,
    *,
    resume: bool = False,
    train_source=None,
    val_source=None,
    mesh: Mesh | None = None,
    distributed: bool = False,
    command: str | None = None,
    progress: bool = True,
    until_step: int | None = None,
) -> dict:
    """Train ``config`` in ``workdir`` (sources default to ``config.data``'s train/val splits).

    ``until_step`` stops early (saving a checkpoint) as a preemption would, for time-sliced
    jobs: a later ``resume=True`` call continues the same run. Returns ``{"step",
    "final_val", "interrupted"}`` (``interrupted``: the signal number, or None)."""
    from rich.console import Console

    config.validate()
    workdir = pathlib.Path(workdir)
    # resolve(): a workdir that is a symlink to a folder not made yet (runs kept on another disk)
    workdir.resolve().mkdir(parents=True, exist_ok=True)
    primary = jax.process_index() == 0
    console = Console(stderr=True, log_path=False, quiet=not primary)
    manager = checkpoints.open_manager(
        workdir / checkpoints.CHECKPOINT_SUBDIR, max_to_keep=config.keep_checkpoints
    )
    try:
        same_run = _check_workdir(manager, workdir, config, resume)
        mesh = make_mesh() if mesh is None else mesh
        train_source = make_data_source(config, "train") if train_source is None else train_source
        if config.cache_sources:
            train_source = InMemoryDataSource(train_source)
        val_source = make_data_source(config, "val") if val_source is None else val_source
        _check_sources(config, train_source, mesh)
        num_sources = num_train_sources(config, train_source)
        loader = make_train_loader(
            config, train_source, num_records=num_sources, distributed=distributed
        )
        total_steps = config.total_steps(num_sources)
        done = manager.latest_step() if same_run else None
        if done is not None and done >= total_steps:
            curves = workdir / "curves.png"
            console.log(finished_message(workdir, done, curves=curves if curves.exists() else None))
            return {"step": done, "final_val": None, "interrupted": None, "complete": True}
        if same_run and not resume:
            raise ValueError(
                f"{workdir} already holds checkpoints: pass --resume, or choose a new --workdir"
            )
        if primary:
            write_config(workdir, config, command)
        graphdef, _, state = create_train_state(
            config, key=jax.random.key(config.seed), total_steps=total_steps, shapes_only=resume
        )
        iterator = iter(loader)
        run = _Run(
            config, workdir, manager, console, mesh, iterator,
            total_steps, config.steps_per_epoch(num_sources),
        )  # fmt: skip
        if resume:
            state = run.restore(state)
        run.log = MetricsLog(
            workdir / "metrics.jsonl",
            resume_step=int(state.step) if resume else None,
            enabled=primary,
        )
        console.log(
            f"{config.preset} preset, {config.model}, {num_sources} sources, {total_steps} "
            f"steps ({run.steps_per_epoch} per epoch), {config.batch_size} images per step on "
            f"{mesh.size} device(s); workdir {workdir}"
        )
        return _loop(run, graphdef, state, val_source, progress, until_step)
    finally:
        manager.wait_until_finished()
        manager.close()


def _loop(run: _Run, graphdef, state: TrainState, val_source, show_progress, until_step):
    config, mesh, console = run.config, run.mesh, run.console
    step = int(state.step)
    state = replicate(state, mesh)
    train_fn = jit_train_step(graphdef, config, run.total_steps, mesh)
    val_set = build_validation_set(
        config, val_source, batch_sources=_round_up(config.sources_per_step, mesh.size)
    )
    eval_fn = jit_eval_step(graphdef, config, mesh, val_set.variants)
    schedule = learning_rate_schedule(config, run.total_steps)
    stop_step = run.total_steps if until_step is None else min(until_step, run.total_steps)
    last_val, pending, saved_step = None, [], None
    window_start, window_images = time.perf_counter(), 0
    with StopOnSignal() as stop, _progress(console, enabled=show_progress) as bar:
        task = bar.add_task("", total=run.total_steps, completed=step, images_per_s=0.0, loss=0.0)
        while step < stop_step and not stop.requested():
            state, metrics = train_fn(state, global_batch(next(run.iterator), mesh))
            step += 1
            pending.append(metrics)
            window_images += config.batch_size
            if step % config.log_every_steps == 0 or step == stop_step:
                record = _train_record(
                    run, step, pending, window_images, window_start, schedule(step - 1)
                )
                run.log.write(record)
                bar.update(
                    task, completed=step, images_per_s=record["images_per_s"], loss=record["loss"]
                )
                if not (show_progress and console.is_terminal):
                    console.log(
                        f"step {step}/{run.total_steps} loss {record['loss']:.4f} "
                        f"{record['images_per_s']:.1f} img/s"
                    )
                pending, window_images = [], 0
            if run.validation_due(step):
                last_val = _validation_record(
                    run, step, validate(eval_fn, state.model, val_set, mesh)
                )
                run.log.write(last_val)
            if run.checkpoint_due(step):
                run.save(state, step)
                saved_step = step
            if not pending:  # validation and saving are not training time
                window_start = time.perf_counter()
    if saved_step != step:
        run.save(state, step)
    signum = stop.requested()
    if signum is not None:
        console.log(f"signal {signum}: saved step {step} in {run.manager.directory}")
    elif step == run.total_steps and run.log.enabled:
        curves = plot_curves(run.log.records(), run.workdir / "curves.png")
        console.log(finished_message(run.workdir, step, curves=curves))
    return {"step": step, "final_val": last_val, "interrupted": signum}


def _round_up(n: int, multiple: int) -> int:
    return -(-n // multiple) * multiple


# ---- command line -----------------------------------------------------------------------------


def resolve_config(args: argparse.Namespace, workdir: pathlib.Path) -> TrainConfig:
    """The recipe or preset with ``--set`` and the flags applied; with ``--resume``, the
    workdir's stored config instead of the preset."""
    flags = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(TrainConfig)
        if f.name != "preset" and getattr(args, f.name, None) is not None
    }
    config_path = workdir / "config.json"
    if args.resume and config_path.exists():
        base = config_from_dict(json.loads(config_path.read_text())["config"])
    elif args.recipe:
        base = read_recipe(args.recipe)
    else:
        base = PRESETS[args.preset]
    config = with_overrides(dataclasses.replace(base, **flags), args.overrides)
    if args.focal_range is not None:
        config = with_focal_range(config, *args.focal_range)
    if args.scenes is not None:
        config = with_train_scenes(config, args.scenes)
    return config.validate()


def read_recipe(path) -> TrainConfig:
    """A recipe file: JSON ``{"preset": NAME, FIELD: VALUE, ...}``, the preset's config with
    those fields replaced (``augment`` a dict of :class:`AugmentConfig` fields over the
    preset's)."""
    path = pathlib.Path(path)
    try:
        values = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"{path}: not a readable JSON recipe ({error})") from None
    if not isinstance(values, dict) or values.get("preset") not in PRESETS:
        raise ValueError(f'{path}: a recipe needs "preset": one of {sorted(PRESETS)}')
    base = PRESETS[values["preset"]].to_json_dict()
    if isinstance(values.get("augment"), dict):
        values["augment"] = {**base["augment"], **values["augment"]}
    try:
        return config_from_dict({**base, **values}).validate()
    except (TypeError, ValueError) as error:
        raise ValueError(f"{path}: {error}") from None


def main(argv=None) -> int:
    args = parse_args(argv)
    allocator.tune()  # before the first computation: XLA's buffers (jaxcal.allocator)
    try:
        if args.distributed:
            jax.distributed.initialize(
                coordinator_address=args.coordinator,
                num_processes=args.num_processes,
                process_id=args.process_id,
            )
        model = args.model or PRESETS[args.preset].model
        name = pathlib.Path(args.recipe).stem if args.recipe else f"{args.preset}-{model}"
        workdir = pathlib.Path(args.workdir or f"runs/{name}")
        config = resolve_config(args, workdir)
        command = shlex.join(
            ["python", "-m", "jaxcal.train", *(sys.argv[1:] if argv is None else argv)]
        )
        result = train_and_evaluate(
            config, workdir, resume=args.resume, distributed=args.distributed,
            command=command, progress=not args.no_progress,
        )  # fmt: skip
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if result["interrupted"] is not None:
        return 128 + int(result["interrupted"])
    return 0
