"""Training: exact resume, overfitting one batch, 2 devices == 1 device, signals, the CLI."""

import dataclasses
import functools
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.nn import checkpoints
from jaxcal.synthesis import resolution
from jaxcal.synthesis.augment import AugmentConfig
from jaxcal.synthesis.synth import centred_intrinsics
from jaxcal.training import train
from jaxcal.training.configs import TrainConfig, config_from_dict, with_focal_range

# A tiny network (ResNet-34's layout at width 4, one block per stage) on 32x96 inputs: the
# training machinery compiles in seconds.
CONFIG = TrainConfig(
    preset="test",
    width=4,
    head_features=8,
    stage_sizes=(1, 1, 1, 1),
    image_hw=(32, 96),
    source_hw=(48, 160),
    batch_size=4,
    variants=2,
    max_steps=4,
    val_images=6,
    log_every_steps=1,
    checkpoint_every_steps=100,
    augment=AugmentConfig(),  # resume must reproduce the random augmentation too
)


class TextureSource:
    """Calibrated stand-in sources: blocky random textures with a pinhole ``K``."""

    def __init__(self, n, hw=(48, 160), seed=0):
        self.n, self.hw, self.seed = n, hw, seed
        height, width = hw
        f = 0.58 * width  # KITTI's f / W
        self.K = np.array(
            [[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float32
        )

    def __len__(self):
        return self.n

    def __getitem__(self, index):
        rng = np.random.default_rng(self.seed * 100_003 + index)
        height, width = self.hw
        coarse = rng.integers(0, 256, (height // 8 + 1, width // 8 + 1, 3), dtype=np.uint8)
        image = np.repeat(np.repeat(coarse, 8, 0), 8, 1)[:height, :width]
        return {"image": np.ascontiguousarray(image), "K": self.K}

    def __repr__(self):
        return f"TextureSource(n={self.n}, hw={self.hw}, seed={self.seed})"


def _texture_batch(n=2):
    """The first ``n`` TextureSource records as one host batch ``{"image", "K"}``."""
    source = TextureSource(n)
    images = np.stack([source[i]["image"] for i in range(n)])
    return {"image": images, "K": np.stack([source.K] * n)}


def _run(workdir, config=CONFIG, **kwargs):
    return train.train_and_evaluate(
        config,
        workdir,
        train_source=TextureSource(12),
        val_source=TextureSource(4, seed=1),
        progress=False,
        **kwargs,
    )


def _final_state(workdir):
    manager = checkpoints.open_manager(workdir / "checkpoints", create=False)
    _, _, target = train.create_train_state(
        CONFIG, key=jax.random.key(0), total_steps=4, shapes_only=True
    )
    restored = checkpoints.restore(manager, model_target=target.model, opt_target=target.opt_state)
    manager.close()
    return restored


def test_resume_continues_exactly(tmp_path):
    straight = _run(tmp_path / "straight")
    first = _run(tmp_path / "split", until_step=2)
    assert first["step"] == 2 and first["final_val"] is None
    resumed = _run(tmp_path / "split", resume=True)
    assert straight["step"] == resumed["step"] == 4
    a, b = _final_state(tmp_path / "straight"), _final_state(tmp_path / "split")
    for part in ("model", "optimizer"):
        for x, y in zip(jax.tree.leaves(a[part]), jax.tree.leaves(b[part]), strict=True):
            np.testing.assert_array_equal(x, y)
    assert a["loader"] == b["loader"] and a["meta"]["rng_key"] == b["meta"]["rng_key"]
    assert straight["final_val"] == resumed["final_val"]
    # The log of the resumed run reads as one run: steps 1..4 once each, then validation.
    records = [json.loads(line) for line in (tmp_path / "split" / "metrics.jsonl").open()]
    assert [r["step"] for r in records if r["kind"] == "train"] == [1, 2, 3, 4]
    for name in ("median_rel_lam", "p90_rel_f", "median_rel_cx", "p90_rel_cy"):
        assert np.isfinite(records[-1][name])
    assert (tmp_path / "split" / "curves.png").stat().st_size > 0
    config = json.loads((tmp_path / "split" / "config.json").read_text())["config"]
    assert config["width"] == 4 and config["image_hw"] == [32, 96]


def test_resume_refuses_a_different_run(tmp_path):
    _run(tmp_path / "run", until_step=1)
    with pytest.raises(ValueError, match="already holds checkpoints"):
        _run(tmp_path / "run")
    with pytest.raises(ValueError, match=r"different \['width'\]"):
        _run(tmp_path / "run", config=dataclasses.replace(CONFIG, width=8), resume=True)
    with pytest.raises(checkpoints.CheckpointError, match="no finished checkpoint"):
        _run(tmp_path / "empty", resume=True)


def test_a_finished_run_says_so_when_run_or_resumed_again(tmp_path, capsys):
    first = _run(tmp_path / "run")
    assert "training complete at step" in capsys.readouterr().err
    for resume in (True, False):
        again = _run(tmp_path / "run", resume=resume)
        assert again["complete"] and again["step"] == first["step"]
        err = " ".join(capsys.readouterr().err.split())  # the log wraps long lines
        assert f"training complete at step {first['step']}" in err
        assert "jaxcal.nn.checkpoints export" in err


def test_config_round_trips_through_json_with_its_augmentation():
    config = dataclasses.replace(CONFIG, augment=AugmentConfig(p_jpeg=0.25, blur_sigma=(0.1, 0.5)))
    restored = config_from_dict(json.loads(json.dumps(config.to_json_dict())))
    assert restored == config and hash(restored) == hash(config)
    assert config_from_dict({"preset": "old"}).augment == AugmentConfig.none()


def test_augmentation_and_camera_draw_are_applied_to_the_training_images():
    # The same sources and key with and without augmentation, and with the cameras drawn f
    # first: augmentation changes the pixels only, the draw changes the cameras.
    batch = _texture_batch()
    key = jax.random.key(3)
    outputs = {}
    for name, augment, draw in [
        ("plain", AugmentConfig.none(), "lam_first"),
        ("augmented", AugmentConfig(), "lam_first"),
        ("f_first", AugmentConfig.none(), "f_first"),
    ]:
        config = dataclasses.replace(CONFIG, augment=augment, camera_draw=draw)
        images, labels = jax.jit(train.training_images, static_argnums=2)(key, batch, config)
        outputs[name] = np.asarray(images), {n: np.asarray(v) for n, v in labels.items()}
    plain, augmented, f_first = outputs["plain"], outputs["augmented"], outputs["f_first"]
    assert np.all(np.isfinite(augmented[0])) and np.abs(augmented[0] - plain[0]).mean() > 0.02
    for name in train.PARAMETER_NAMES:
        np.testing.assert_array_equal(augmented[1][name], plain[1][name])
    assert not np.allclose(f_first[1]["f"], plain[1]["f"])


def test_the_train_step_trains_on_training_images(monkeypatch):
    # Tracing the step (no compilation) shows which images it trains on: training_images'
    # for this step's key and the run's config.
    seen, training_images = [], train.training_images

    def recording_training_images(step_key, batch, config):
        seen.append(config)
        return training_images(step_key, batch, config)

    monkeypatch.setattr(train, "training_images", recording_training_images)
    config = dataclasses.replace(CONFIG, camera_draw="f_first")
    graphdef, _, state = train.create_train_state(config, key=jax.random.key(0), total_steps=4)
    tx = train.make_optimizer(config, 4)
    batch = _texture_batch()
    step = functools.partial(train.train_step, graphdef=graphdef, tx=tx, config=config)
    _, metrics = jax.eval_shape(step, state, batch)
    assert seen == [config] and metrics["loss"].shape == ()


def test_jaxcal_init_starts_from_the_trained_network(tmp_path):
    _run(tmp_path / "first", until_step=2)
    config = dataclasses.replace(CONFIG, init=f"jaxcal:{tmp_path / 'first'}", learning_rate=1e-4)
    _, _, state = train.create_train_state(config, key=jax.random.key(1), total_steps=4)
    trained = _final_state(tmp_path / "first")["model"]
    assert jax.tree.structure(state.model) == jax.tree.structure(trained)
    for x, y in zip(jax.tree.leaves(state.model), jax.tree.leaves(trained), strict=True):
        np.testing.assert_array_equal(x, y)
    assert int(state.step) == 0  # a new run: new schedule, new optimizer state
    with pytest.raises(ValueError, match=r"differs in \['width'\]"):
        train.create_train_state(
            dataclasses.replace(config, width=8), key=jax.random.key(1), total_steps=4
        )


def test_a_fixed_batch_is_overfit():
    # The same step number draws the same cameras: repeating it must drive the loss down.
    mesh = train.make_mesh()
    graphdef, _, state = train.create_train_state(CONFIG, key=jax.random.key(0), total_steps=4)
    batch = train.global_batch(_texture_batch(), mesh)
    step = train.jit_train_step(graphdef, CONFIG, 4, mesh)
    state = jax.device_put(state, train.replicated(mesh))
    losses = []
    for _ in range(60):
        state, metrics = step(state, batch)
        state = dataclasses.replace(state, step=state.step - 1)
        losses.append(float(metrics["loss"]))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-5:]) < 0.3 * np.mean(losses[:5])


def test_validation_set_masks_its_padding():
    source = TextureSource(2)
    config = dataclasses.replace(CONFIG, val_images=5)
    val_set = train.build_validation_set(config, source, batch_sources=4)
    # 2 sources x 3 variants = 6 >= 5 images; one padded batch of 4 sources = 12 rows.
    assert val_set.variants == 3 and len(val_set.batches) == 1
    assert val_set.batches[0]["image"].shape == (4, 48, 160, 3)
    np.testing.assert_array_equal(val_set.masks[0], np.arange(12) < 5)


def test_validation_does_not_depend_on_the_batching():
    # The held-out set must be the same images whatever the device count cuts it into.
    mesh = train.make_mesh()
    graphdef, _, state = train.create_train_state(CONFIG, key=jax.random.key(0), total_steps=4)
    config = dataclasses.replace(CONFIG, val_images=5)
    eval_fn = train.jit_eval_step(graphdef, config, mesh, 2)
    summaries = [
        train.validate(
            eval_fn,
            state.model,
            train.build_validation_set(config, TextureSource(3), batch_sources=n),
            mesh,
        )
        for n in (1, 4)
    ]
    assert summaries[0].keys() == summaries[1].keys()
    for name, value in summaries[0].items():
        assert value == pytest.approx(summaries[1][name], rel=1e-4, abs=1e-7), name


def test_relative_error_summary_matches_numpy():
    labels = {"f": np.array([1.0, 0.8, 1.2]), "cx": np.array([0.5, 0.5, 0.5]),
              "cy": np.array([0.5, 0.45, 0.55]), "lam": np.array([-0.5, -0.2, 0.0])}  # fmt: skip
    predictions = {k: v * 1.1 for k, v in labels.items()}
    predictions["lam"] = np.array([-0.4, -0.2, -0.01])
    summary = train.relative_error_summary(predictions, labels)
    np.testing.assert_allclose(summary["median_rel_f"], 0.1, rtol=1e-6)
    lam = np.array([0.1 / 0.5, 0.0, 0.01 / 1e-3])  # |truth| floored at 1e-3
    assert summary["median_rel_lam"] == pytest.approx(np.median(lam))
    assert summary["p90_rel_lam"] == pytest.approx(np.percentile(lam, 90))


def test_torchvision_init_loads_the_backbone(tmp_path):
    torch = pytest.importorskip("torch")
    from safetensors.torch import save_file

    from jaxcal.nn import torch_convert

    torch.manual_seed(0)
    state_dict = torch_convert.torch_resnet34(4).state_dict()
    save_file({k: v.contiguous() for k, v in state_dict.items()}, tmp_path / "r34.safetensors")
    config = dataclasses.replace(
        CONFIG, stage_sizes=(3, 4, 6, 3), init=f"torchvision:{tmp_path / 'r34.safetensors'}"
    )
    _, _, state = train.create_train_state(config, key=jax.random.key(0), total_steps=1)
    backbone = state.model["params"]["backbone"]
    np.testing.assert_array_equal(
        backbone["layer3"][5]["conv2"]["kernel"],
        state_dict["layer3.5.conv2.weight"].numpy().transpose(2, 3, 1, 0),
    )
    np.testing.assert_array_equal(
        state.model["batch_stats"]["backbone"]["bn1"]["var"], state_dict["bn1.running_var"].numpy()
    )


def _two_steps(mesh):
    """Two steps of CONFIG on a fixed batch of two sources, on ``mesh``; host numpy results."""
    batch = _texture_batch()
    graphdef, _, state = train.create_train_state(CONFIG, key=jax.random.key(0), total_steps=4)
    state = jax.device_put(state, train.replicated(mesh))
    step = train.jit_train_step(graphdef, CONFIG, 4, mesh)
    sharded = train.global_batch(batch, mesh)
    assert len(sharded["image"].sharding.device_set) == mesh.size
    for _ in range(2):
        state, metrics = step(state, sharded)
    return jax.device_get((state.model, metrics))


TWO_DEVICES = textwrap.dedent(
    """
    import sys
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    from test_train import _two_steps
    from jaxcal.training import train

    assert jax.device_count() == 2
    model, metrics = _two_steps(train.make_mesh())
    leaves = {str(i): leaf for i, leaf in enumerate(jax.tree.leaves((model, metrics)))}
    np.savez(sys.argv[2], **leaves)
    """
)


def _subprocess_env(**extra):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    return {**env, **extra}


def test_two_devices_compute_the_one_device_step(tmp_path):
    env = _subprocess_env(XLA_FLAGS="--xla_force_host_platform_device_count=2")
    process = subprocess.Popen(
        [sys.executable, "-c", TWO_DEVICES, os.path.dirname(__file__), str(tmp_path / "two.npz")],
        env=env, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    one_device = jax.tree.leaves(_two_steps(train.make_mesh(jax.devices()[:1])))
    _, err = process.communicate(timeout=300)
    assert process.returncode == 0, err[-3000:]
    two_devices = np.load(tmp_path / "two.npz")
    assert len(two_devices.files) == len(one_device)
    for i, leaf in enumerate(one_device):
        # The same function; only the order of the cross-device sums differs. Adam moves each
        # parameter by about lr = 1e-3 per step whatever its gradient, so float noise in a
        # near-zero gradient can show as up to ~1e-3: 1e-5 (1 % of a step) is the tolerance.
        np.testing.assert_allclose(two_devices[str(i)], leaf, rtol=1e-4, atol=1e-5)


def _write_folder(root, n_train=6, n_val=2):
    """A user folder: train/ and val/ PNGs and one jaxcal-JSON calibration for all."""
    source = TextureSource(n_train + n_val)
    for split, indices in (("train", range(n_train)), ("val", range(n_train, n_train + n_val))):
        (root / split).mkdir(parents=True)
        for i in indices:
            cv2.imwrite(str(root / split / f"{i:03d}.png"), source[i]["image"][..., ::-1])
    aggregate = {"f": 0.58, "cx": 0.5, "cy": 0.5, "lam": 0.0}
    (root / "calibration.json").write_text(json.dumps({"version": 1, "aggregate": aggregate}))


CLI_FLAGS = (
    "--set width=4 --set stage_sizes=[1,1,1,1] --set image_hw=[32,96] --set source_hw=[48,160] "
    "--set batch_size=4 --set variants=2 --set val_images=4 --set log_every_steps=1 "
    "--set checkpoint_every_steps=1000 --no-progress"
).split()


def test_cli_sigterm_saves_and_resume_finishes(tmp_path):
    _write_folder(tmp_path / "images")
    workdir = tmp_path / "run"
    data = f"folder:{tmp_path / 'images'}"
    command = [sys.executable, "-m", "jaxcal.train", "--preset", "smoke", "--data", data,
               "--workdir", str(workdir), *CLI_FLAGS]  # fmt: skip
    # A shared on-disk compilation cache: the resumed process reuses the first one's programs.
    env = _subprocess_env(
        JAX_COMPILATION_CACHE_DIR=str(tmp_path / "xla-cache"),
        JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
    )
    process = subprocess.Popen(
        [*command, "--steps", "100000"], env=env, stderr=subprocess.PIPE, text=True
    )
    lines = []
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        lines.append(line)
        if "step 2/" in line or not line:
            break
    process.send_signal(signal.SIGTERM)
    _, rest = process.communicate(timeout=120)
    assert process.returncode == 128 + signal.SIGTERM, "".join(lines) + rest
    manager = checkpoints.open_manager(workdir / "checkpoints", create=False)
    saved = manager.latest_step()
    manager.close()
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").open()]
    assert saved >= 2 and records[-1]["step"] == saved
    done = subprocess.run(
        [*command, "--resume", "--steps", str(saved + 2)],
        env=env, capture_output=True, text=True, timeout=240,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert f"resumed from step {saved}" in done.stderr
    records = [json.loads(line) for line in (workdir / "metrics.jsonl").open()]
    assert [r["step"] for r in records if r["kind"] == "train"] == list(range(1, saved + 3))
    assert records[-1]["kind"] == "val" and (workdir / "curves.png").exists()


def test_cli_bad_input_is_one_line(tmp_path, capsys):
    code = train.main(["--preset", "smoke", "--set", "batch_size=5", "--workdir", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and "multiple of variants" in err
    for bad, message in (("batch-size=5", "not a TrainConfig field"), ("width", "FIELD=VALUE")):
        assert train.main(["--preset", "smoke", "--set", bad, "--workdir", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and message in err, err


# `python -m MODULE --help` as the command runs it, in a fresh interpreter.
HELP_WITHOUT_JAX = textwrap.dedent(
    """
    import runpy, sys
    sys.argv = [sys.argv[1], "--help"]
    try:
        runpy.run_module(sys.argv[0], run_name="__main__")
    except SystemExit as done:
        assert done.code == 0, done.code
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("jax", "flax", "optax"))
    assert not loaded, loaded
    """
)


@pytest.mark.parametrize(
    "module, usage",
    [("jaxcal.train", "--preset {cpu,paper,smoke}"), ("jaxcal.calibrate", "--refine")],
)
def test_help_and_argument_parsing_import_no_jax(module, usage):
    done = subprocess.run(
        [sys.executable, "-c", HELP_WITHOUT_JAX, module], env=_subprocess_env(),
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    assert usage in done.stdout


def test_parser_choices_are_the_library_names():
    from jaxcal.nn import models
    from jaxcal.training import cli as train_cli
    from jaxcal.training import configs

    assert sorted(train_cli.PRESET_NAMES) == sorted(configs.PRESETS)
    assert sorted(train_cli.MODELS) == sorted(models.MODELS)


def test_lam_image_loss_supervises_lam_over_f_squared():
    config = dataclasses.replace(CONFIG, distortion_target="lam_image")
    labels = {"cx": np.array([0.5]), "cy": np.array([0.5]), "f": np.array([1.2]),
              "lam": np.array([-0.72])}  # fmt: skip
    predictions = {**labels, "lam": np.array([-0.72]), "lam_image": np.array([-0.4])}
    losses = train.l1_losses(predictions, labels, config)
    # label lam / f^2 = -0.5; range (-1, 0) has width 1
    np.testing.assert_allclose(float(losses["lam_image"]), 0.1, rtol=1e-6)
    assert float(losses["lam"]) == 0.0
    assert "lam_image" not in train.l1_losses(predictions, labels, CONFIG)


def test_source_focal_sets_the_rendered_intrinsics_of_every_split(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXCAL_CACHE", str(tmp_path))
    config = dataclasses.replace(CONFIG, source_focal=0.35, source_hw=(40, 120))
    for split in ("train", "val"):
        source = train.make_data_source(config, split)
        np.testing.assert_allclose(np.asarray(source.K)[0, 0], 0.35 * 120)
        np.testing.assert_allclose(np.asarray(source.K)[:2, 2], (59.5, 19.5))
    with pytest.raises(ValueError, match="source_focal"):
        dataclasses.replace(CONFIG, source_focal=0.0).validate()
    with pytest.raises(ValueError, match="streets only"):
        dataclasses.replace(CONFIG, source_focal=0.4, data="folder:x").validate()


def test_hand_held_scenes_follow_the_limited_driving_views(tmp_path, monkeypatch):
    """handheld_scenes N: the training split is the first --source-records driving views, then
    one hand-held view of each of the first N scenes, all of them sampled; other splits and the
    driving pool are as without it."""
    from jaxcal.data.streets import split_seeds

    monkeypatch.setenv("JAXCAL_CACHE", str(tmp_path))
    argv = ["--preset", "cpu", "--scenes", "2000", "--set", "source_records=1500"]
    args = train.parse_args([*argv, "--set", "handheld_scenes=300"])
    config = train.resolve_config(args, tmp_path)
    assert config.handheld_scenes == 300
    assert config_from_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    source = train.make_data_source(config, "train")
    assert len(source) == 1800 and train.num_train_sources(config, source) == 1800
    drive, handheld = source._sources
    plain = train.resolve_config(train.parse_args(argv), tmp_path)
    assert drive.pool_dir() == train.make_data_source(plain, "train").pool_dir()
    assert train.num_train_sources(plain, drive) == 1500
    assert handheld.render_options == {"viewpoint": "handheld"} and handheld.K == drive.K
    assert [handheld.scene_and_view(k) for k in (0, 299)] == [(1000, 0), (1299, 0)]
    assert handheld.pool_dir() != drive.pool_dir()
    assert list(handheld.seeds) == list(split_seeds("train", 300))
    assert type(train.make_data_source(config, "val")) is type(drive)  # validation: driving views
    with pytest.raises(ValueError, match="handheld_scenes applies to rendered streets only"):
        folder = dict(data=f"folder:{tmp_path}", source_focal=None, source_render_scale=1)
        dataclasses.replace(config, **folder).validate()
    with pytest.raises(ValueError, match="handheld_scenes must be >= 0"):
        dataclasses.replace(config, handheld_scenes=-1).validate()


def test_indoor_scenes_follow_the_hand_held_views(tmp_path, monkeypatch):
    """indoor_scenes N: one indoor view (inside the room of each of the first N training
    seeds) after the driving and hand-held views, from a pool of its own."""
    monkeypatch.setenv("JAXCAL_CACHE", str(tmp_path))
    argv = ["--preset", "cpu", "--scenes", "2000", "--set", "source_records=1500"]
    args = train.parse_args([*argv, "--set", "handheld_scenes=300", "--set", "indoor_scenes=200"])
    config = train.resolve_config(args, tmp_path)
    assert config_from_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    source = train.make_data_source(config, "train")
    assert len(source) == 2000 and train.num_train_sources(config, source) == 2000
    drive, handheld, indoor = source._sources
    assert indoor.render_options == {"viewpoint": "indoor"} and indoor.K == drive.K
    assert [indoor.scene_and_view(k) for k in (0, 199)] == [(1000, 0), (1199, 0)]
    assert len({part.pool_dir() for part in (drive, handheld, indoor)}) == 3
    alone = train.resolve_config(train.parse_args([*argv, "--set", "indoor_scenes=200"]), tmp_path)
    assert len(train.make_data_source(alone, "train")) == 1500 + 200
    with pytest.raises(ValueError, match="indoor_scenes must be >= 0"):
        dataclasses.replace(config, indoor_scenes=-1).validate()
    above = train.parse_args([*argv, "--set", "indoor_scenes=200", "--set", "overlook_scenes=100"])
    parts = train.make_data_source(train.resolve_config(above, tmp_path), "train")._sources
    assert [part.render_options for part in parts[1:]] == [
        {"viewpoint": "indoor"},
        {"viewpoint": "overlook"},
    ]
    assert len(parts[2]) == 100 and parts[2].K == parts[0].K


def test_sources_kept_in_memory_train_the_same_network(tmp_path):
    plain = _run(tmp_path / "plain")
    cached = _run(tmp_path / "cached", config=dataclasses.replace(CONFIG, cache_sources=True))
    a, b = _final_state(tmp_path / "plain"), _final_state(tmp_path / "cached")
    for x, y in zip(jax.tree.leaves(a["model"]), jax.tree.leaves(b["model"]), strict=True):
        np.testing.assert_array_equal(x, y)
    assert plain["final_val"] == cached["final_val"]


def test_supersampled_training_images_are_the_box_filtered_warp():
    rng = np.random.default_rng(2)
    batch = {
        "image": rng.integers(0, 256, (2, 94, 310, 3), dtype=np.uint8),
        "K": np.tile(
            np.array([[180.0, 0, 154.5], [0, 180.0, 46.5], [0, 0, 1]], np.float32), (2, 1, 1)
        ),
    }
    config = dataclasses.replace(CONFIG, supersample=2)
    key = jax.random.key(5)
    images, labels = train.synthesize_batch(key, batch, config, variants=2, draw="lam_first")
    large_config = dataclasses.replace(CONFIG, image_hw=tuple(2 * v for v in CONFIG.image_hw))
    large, large_labels = train.synthesize_batch(
        key, batch, large_config, variants=2, draw="lam_first"
    )
    assert images.shape == (4, *CONFIG.image_hw, 3)
    reduced = np.asarray(large).reshape(4, CONFIG.image_hw[0], 2, CONFIG.image_hw[1], 2, 3)
    np.testing.assert_allclose(np.asarray(images), reduced.mean((2, 4)), atol=1e-5)
    np.testing.assert_allclose(labels["f"], large_labels["f"], rtol=1e-6)
    with pytest.raises(ValueError, match="supersample must be an integer in"):
        dataclasses.replace(CONFIG, supersample=0).validate()


def test_mirrored_training_images_carry_their_mirrored_principal_point(tmp_path):
    batch = _texture_batch()
    plain = dataclasses.replace(CONFIG, augment=AugmentConfig.none())
    key = jax.random.key(4)
    images, labels = train.training_images(key, batch, plain)
    synthesized, synthesized_labels = train.synthesize_batch(
        key, batch, plain, variants=2, draw="lam_first"
    )
    np.testing.assert_array_equal(images, synthesized)
    mirrored, mirrored_labels = train.training_images(
        key, batch, dataclasses.replace(plain, mirror=1.0)
    )
    width = CONFIG.image_hw[1]
    np.testing.assert_array_equal(mirrored, np.asarray(images)[:, :, ::-1])
    np.testing.assert_allclose(mirrored_labels["cx"], (width - 1) / width - labels["cx"], atol=1e-7)
    for name in ("f", "cy", "lam"):
        np.testing.assert_array_equal(mirrored_labels[name], labels[name])
    with pytest.raises(ValueError, match="mirror must be a probability"):
        dataclasses.replace(CONFIG, mirror=1.5).validate()
    assert train.resolve_config(train.parse_args(["--set", "mirror=0.5"]), tmp_path).mirror == 0.5


def test_workdir_may_be_a_symlink_to_a_folder_not_made_yet(tmp_path):
    link = tmp_path / "runs" / "link"
    link.parent.mkdir()
    link.symlink_to(tmp_path / "elsewhere" / "run")
    _run(link, until_step=1)
    assert (tmp_path / "elsewhere" / "run" / "config.json").exists()


def test_focal_range_widens_the_synthesis_but_not_the_heads(tmp_path):
    args = train.parse_args(["--preset", "smoke", "--focal-range", "0.5", "1.8"])
    config = train.resolve_config(args, tmp_path)
    assert config.synthesis_ranges_dict()["f"] == (0.5, 1.8)
    assert config.ranges_dict() == dict(train.PRESETS["smoke"].ranges)  # outputs mean the same
    assert config_from_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    # A wide source (f_px / W = 0.3) makes the whole widened interval feasible at lam = 0.
    rng = np.random.default_rng(3)
    K = np.array([[93.0, 0, 154.5], [0, 93.0, 46.5], [0, 0, 1]], np.float32)
    batch = {"image": rng.integers(0, 256, (64, 94, 310, 3), dtype=np.uint8),
             "K": np.tile(K, (64, 1, 1))}  # fmt: skip
    wide = with_focal_range(dataclasses.replace(CONFIG, source_hw=(94, 310)), 0.5, 1.8)
    _, labels = train.synthesize_batch(jax.random.key(0), batch, wide, variants=1, draw="lam_first")
    f = np.asarray(labels["f"])
    assert f.min() >= 0.5 and f.max() <= 1.8 and np.mean(f < 0.6) > 0.02
    _, paper = train.synthesize_batch(
        jax.random.key(0), batch, CONFIG, variants=1, draw="lam_first"
    )
    assert np.asarray(paper["f"]).min() >= 0.6
    with pytest.raises(ValueError, match=r"synthesis_ranges: f needs finite low < high"):
        with_focal_range(CONFIG, 0.9, 0.5).validate()


def test_camera_draw_reaches_the_train_step_but_not_validation(tmp_path):
    args = train.parse_args(["--preset", "smoke", "--set", "camera_draw=f_first"])
    config = train.resolve_config(args, tmp_path)
    assert config.camera_draw == "f_first" and train.PRESETS["smoke"].camera_draw == "lam_first"
    assert config_from_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    assert train.VALIDATION_CAMERA_DRAW == "lam_first"
    with pytest.raises(ValueError, match="camera_draw must be lam_first or f_first"):
        dataclasses.replace(CONFIG, camera_draw="f").validate()


def test_sharpen_adds_to_the_chosen_augmentation_and_survives_resume(tmp_path):
    args = train.parse_args(["--preset", "cpu", "--set", "augment.p_sharpen=0.5"])
    config = train.resolve_config(args, tmp_path)
    assert config.augment == dataclasses.replace(train.PRESETS["cpu"].augment, p_sharpen=0.5)
    args = train.parse_args(["--preset", "smoke", "--set", "augment=none"])
    assert train.resolve_config(args, tmp_path).augment == AugmentConfig.none()
    args = train.parse_args(
        ["--preset", "smoke", "--set", "augment=none", "--set", "augment.p_sharpen=1"]
    )
    config = train.resolve_config(args, tmp_path)
    assert config.augment == dataclasses.replace(AugmentConfig.none(), p_sharpen=1.0)
    (tmp_path / "config.json").write_text(json.dumps({"config": config.to_json_dict()}))
    resumed = train.resolve_config(train.parse_args(["--resume"]), tmp_path)
    assert resumed.augment == config.augment
    with pytest.raises(ValueError, match="AugmentConfig.p_sharpen"):
        train.resolve_config(train.parse_args(["--set", "augment.p_sharpen=2"]), tmp_path)


def test_input_blur_blurs_the_training_images_and_survives_resume(tmp_path):
    config = train.resolve_config(
        train.parse_args(["--preset", "smoke", "--set", "input_blur=1"]), tmp_path
    )
    assert config.input_blur == 1.0
    (tmp_path / "config.json").write_text(json.dumps({"config": config.to_json_dict()}))
    assert train.resolve_config(train.parse_args(["--resume"]), tmp_path).input_blur == 1.0
    with pytest.raises(ValueError, match="input_blur must be in"):
        train.resolve_config(train.parse_args(["--set", "input_blur=4"]), tmp_path)
    # The training images are the unblurred ones through jaxcal.synthesis.resolution.blur_to, each
    # at its
    # own magnification (f over its source's focal length).
    rng = np.random.default_rng(0)
    hw = config.source_hw
    batch = {
        "image": rng.integers(0, 256, (2, *hw, 3), dtype=np.uint8),
        "K": np.stack([centred_intrinsics(hw, 0.5), centred_intrinsics(hw, 0.7)]).astype(
            np.float32
        ),
    }
    key = jax.random.key(3)
    sharp_config = dataclasses.replace(config, input_blur=0.0)
    sharp, labels = train.training_images(key, batch, sharp_config)
    blurred, same_labels = train.training_images(key, batch, config)
    variants = sharp.shape[0] // 2
    focal_px = np.repeat(batch["K"][:, 0, 0], variants)
    magnification = np.asarray(labels["f"]) * config.image_hw[1] / focal_px
    expected = resolution.blur_to(sharp, jnp.asarray(magnification), 1.0)
    np.testing.assert_allclose(np.asarray(blurred), np.asarray(expected), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(same_labels["f"]), np.asarray(labels["f"]))
    assert float(jnp.abs(blurred - sharp).max()) > 0.05


def test_scenes_flag_sets_the_training_split_and_its_records(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXCAL_CACHE", str(tmp_path))  # pool_dir() writes the pool's key there
    args = train.parse_args(["--preset", "cpu", "--scenes", "3000"])
    config = train.resolve_config(args, tmp_path)
    assert dict(config.source_options) == {"n_scenes": 3000, "views_per_scene": 2}
    assert config_from_dict(json.loads(json.dumps(config.to_json_dict()))) == config
    source = train.make_data_source(config, "train")
    assert len(source) == 6000 and source.scene_and_view(2999) == (3999, 0)
    assert source.scene_and_view(3000) == (1000, 1)  # the first records are new scenes, not views
    assert source.pool_dir() == train.make_data_source(train.PRESETS["cpu"], "train").pool_dir()
    folder = train.parse_args(["--preset", "cpu", "--data", f"folder:{tmp_path}", "--scenes", "9"])
    with pytest.raises(ValueError, match="scenes apply to --data streets, not 'folder:"):
        train.resolve_config(folder, tmp_path)


def test_spread_heads_fit_the_laplace_scale_of_the_error():
    # The spread loss at the best constant scale b = mean |e| is below its value at 2b and b/2,
    # and the values' gradient comes from the L1 alone.
    config = dataclasses.replace(CONFIG, spread=True)
    labels = {n: jnp.zeros(64) for n in ("cx", "cy", "f", "lam")}
    errors = jnp.linspace(-0.2, 0.2, 64)
    predictions = {n: labels[n] + errors for n in labels}

    def nll(b):
        scaled = {**predictions, **{f"spread_{n}": jnp.full(64, b) for n in labels}}
        return float(train.spread_losses(scaled, labels, config)["nll_f"])

    width = 1.2  # f's range width: the loss is in range units
    best = float(jnp.mean(jnp.abs(errors)))
    assert nll(best) < nll(2 * best) and nll(best) < nll(best / 2)
    assert nll(best) == pytest.approx(1 + np.log(best / width), abs=1e-5)

    def value_loss(shift):
        moved = {**predictions, "f": predictions["f"] + shift}
        moved.update({f"spread_{n}": jnp.full(64, best) for n in labels})
        return train.spread_losses(moved, labels, config)["nll_f"]

    assert float(jax.grad(value_loss)(0.0)) == 0.0


def test_spread_network_trains_from_a_network_without_spreads(tmp_path):
    _run(tmp_path / "first", until_step=2)
    config = dataclasses.replace(CONFIG, init=f"jaxcal:{tmp_path / 'first'}", spread=True)
    graphdef, _, state = train.create_train_state(config, key=jax.random.key(1), total_steps=4)
    trained = _final_state(tmp_path / "first")["model"]["params"]
    params = state.model["params"]
    head = params["focal_distortion_head"]
    assert "spread" in head and "spread" not in trained["focal_distortion_head"]
    kernel = trained["focal_distortion_head"]["out"]["kernel"]
    np.testing.assert_array_equal(head["out"]["kernel"], kernel)
    result = train.train_and_evaluate(
        config, tmp_path / "second", train_source=TextureSource(12),
        val_source=TextureSource(4, seed=1), progress=False, until_step=2,
    )  # fmt: skip
    assert result["step"] == 2
    model, _ = checkpoints.load_model_for_inference(tmp_path / "second")
    outputs = model(jnp.zeros((2, 32, 96, 3)), train=False)
    for name in ("cx", "cy", "f", "lam"):
        assert outputs[f"spread_{name}"].shape == (2,)
        assert np.all(np.asarray(outputs[f"spread_{name}"]) > 0)
    records = [json.loads(line) for line in (tmp_path / "second" / "metrics.jsonl").open()]
    assert any("nll_f" in r for r in records)


def test_recipe_is_its_preset_with_fields_replaced(tmp_path):
    recipe = tmp_path / "real.json"
    recipe.write_text(json.dumps({
        "preset": "cpu", "spread": True, "real_sources": ["panoramas:~/pool"],
        "augment": {"p_jpeg": 0.25},
    }))  # fmt: skip
    config = train.resolve_config(
        train.parse_args(["--recipe", str(recipe), "--set", "learning_rate=3e-4"]), tmp_path / "run"
    )
    assert config.spread and config.real_sources == ("panoramas:~/pool",)
    assert config.learning_rate == 3e-4 and config.width == 16
    assert config.augment.p_jpeg == 0.25 and config.augment.p_noise == 0.7
    recipe.write_text(json.dumps({"preset": "nope"}))
    with pytest.raises(ValueError, match="real.json: a recipe needs"):
        train.read_recipe(recipe)
    recipe.write_text(json.dumps({"preset": "cpu", "real_sources": ["kitti:/x"]}))
    with pytest.raises(ValueError, match="real_sources entries"):
        train.read_recipe(recipe)


def test_real_sources_follow_the_rendered_views(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXCAL_CACHE", str(tmp_path))
    panoramas = tmp_path / "real" / "panoramas" / "train"
    panoramas.mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(panoramas / f"p{i}.png"), np.full((64, 128, 3), 40 * i, np.uint8))
    scene = tmp_path / "real" / "photos" / "train" / "place"
    scene.mkdir(parents=True)
    cv2.imwrite(str(scene / "a.jpg"), np.zeros((200, 300, 3), np.uint8))
    (scene / "calibration.json").write_text(json.dumps(
        {"version": 1, "images": [], "aggregate": {"f": 0.9, "cx": 0.5, "cy": 0.5, "lam": 0}}
    ))  # fmt: skip
    argv = [
        "--preset",
        "cpu",
        "--scenes",
        "1000",
        "--set",
        "source_records=10",
        "--set",
        "panorama_views=3",
        "--set",
        "real_sources="
        + json.dumps(
            [
                f"panoramas:{tmp_path / 'real' / 'panoramas'}",
                f"photos:{tmp_path / 'real' / 'photos'}",
            ]
        ),
    ]
    config = train.resolve_config(train.parse_args(argv), tmp_path / "run")
    source = train.make_data_source(config, "train")
    assert len(source) == 10 + 6 + 1 and train.num_train_sources(config, source) == 17
    panorama_view, photo = source[10], source[16]
    assert panorama_view["image"].shape == photo["image"].shape == (320, 830, 3)
    # Both at the preset's source size, each with its own focal length (f_px / W kept).
    np.testing.assert_allclose(panorama_view["K"][0, 0], 0.35 * 830, rtol=1e-6)
    np.testing.assert_allclose(photo["K"][0, 0], 0.9 * 830, rtol=1e-6)
