"""Checkpoints: orbax round trips, loading for inference, the safetensors export, bad inputs."""

import json
import os
import signal
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import optax
import pytest
from flax import nnx

from jaxcal.nn import checkpoints
from jaxcal.training.configs import TrainConfig

CONFIG = TrainConfig(
    model="deepsup", width=4, head_features=8, stage_sizes=(1, 1, 1, 1), image_hw=(32, 96)
).to_json_dict()
IMAGES = np.random.default_rng(0).uniform(size=(2, 32, 96, 3)).astype(np.float32)


def _model_state(seed=0):
    model = checkpoints.create_model_from_config(CONFIG, rngs=nnx.Rngs(seed))
    return checkpoints.split_model(model)


def _predict(model):
    graphdef, state = nnx.split(model)
    out = jax.jit(lambda s, x: nnx.merge(graphdef, s)(x, train=False))(state, IMAGES)
    return {k: np.asarray(v) for k, v in out.items()}


def _save(directory, step, model_state, *, loader=None):
    tx = optax.adam(1e-3)
    opt_state = tx.init(model_state["params"])
    # Non-zero moments, so that a restore that silently re-initialized would show.
    opt_state = jax.tree.map(lambda x: x + 1 if x.dtype == jnp.float32 else x, opt_state)
    manager = checkpoints.open_manager(directory)
    checkpoints.save(
        manager,
        step,
        model_state=model_state,
        opt_state=opt_state,
        loader_state=loader or {"next_step": step},
        meta={"rng_key": [1, 2], "config": CONFIG},
    )
    manager.wait_until_finished()
    manager.close()
    return opt_state


def _assert_same_predictions(model, graphdef, reference_state):
    """``model`` predicts exactly what the network ``graphdef`` with ``reference_state`` does."""
    expected = _predict(checkpoints.merge_model(graphdef, reference_state))
    for key, value in _predict(model).items():
        np.testing.assert_array_equal(value, expected[key])


def _assert_trees_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_save_restore_round_trip(tmp_path):
    _, model_state = _model_state()
    opt_state = _save(tmp_path / "ckpt", 7, model_state, loader={"next_step": 7, "v": 1})
    manager = checkpoints.open_manager(tmp_path / "ckpt", create=False)
    abstract = lambda tree: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)  # noqa: E731
    restored = checkpoints.restore(
        manager, model_target=abstract(model_state), opt_target=abstract(opt_state)
    )
    _assert_trees_equal(restored["model"], model_state)
    _assert_trees_equal(restored["optimizer"], opt_state)
    assert restored["loader"] == {"next_step": 7, "v": 1}
    assert restored["meta"]["step"] == 7 and restored["meta"]["rng_key"] == [1, 2]
    assert restored["meta"]["config"] == json.loads(json.dumps(CONFIG))


def test_load_for_inference_from_workdir_manager_and_step(tmp_path):
    graphdef, model_state = _model_state()
    _save(tmp_path / "run" / "checkpoints", 3, model_state)
    for path in (
        tmp_path / "run",
        tmp_path / "run" / "checkpoints",
        tmp_path / "run" / "checkpoints" / "3",
    ):
        model, config = checkpoints.load_model_for_inference(path)
        assert config["model"] == "deepsup" and list(config["image_hw"]) == [32, 96]
        _assert_same_predictions(model, graphdef, model_state)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16", "float16"])
def test_safetensors_export_predicts_what_the_checkpoint_predicts(tmp_path, dtype):
    graphdef, model_state = _model_state()
    _save(tmp_path / "run" / "checkpoints", 3, model_state)
    out = checkpoints.export_safetensors(
        tmp_path / "run", tmp_path / "model.safetensors", dtype=dtype
    )
    model, config = checkpoints.load_model_for_inference(out)
    assert config == json.loads(json.dumps(CONFIG))
    # The reference: the checkpoint's own arrays rounded to the stored precision.
    numpy_dtype = {"float32": np.float32, "bfloat16": ml_dtypes.bfloat16, "float16": np.float16}
    rounded = jax.tree.map(
        lambda x: np.asarray(x).astype(numpy_dtype[dtype]).astype(np.float32), model_state
    )
    _assert_same_predictions(model, graphdef, rounded)
    from safetensors import safe_open

    with safe_open(str(out), "np") as handle:
        assert handle.metadata()["format"] == "jaxcal-model"
        kernel = handle.get_tensor("params/backbone/conv1/kernel")
    assert kernel.dtype == numpy_dtype[dtype]
    # The training step travels with the model, and with a re-export of the file.
    assert checkpoints.training_step(out) == 3 == checkpoints.training_step(tmp_path / "run")
    again = checkpoints.export_safetensors(out, tmp_path / "again.safetensors", dtype=dtype)
    assert checkpoints.training_step(again) == 3


def _one_line_error(path, match):
    with pytest.raises(checkpoints.CheckpointError, match=match) as info:
        checkpoints.load_model_for_inference(path)
    assert "\n" not in str(info.value)


def test_foreign_and_missing_checkpoints_are_clear_errors(tmp_path):
    import orbax.checkpoint as ocp

    _one_line_error(tmp_path / "nowhere", "does not exist")
    (tmp_path / "empty").mkdir()
    _one_line_error(tmp_path / "empty", "holds no finished checkpoint")
    foreign = ocp.CheckpointManager(tmp_path / "foreign")
    foreign.save(1, args=ocp.args.Composite(weights=ocp.args.StandardSave({"w": np.ones(3)})))
    foreign.wait_until_finished()
    _one_line_error(tmp_path / "foreign", "not a readable jaxcal checkpoint")
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 64)
    _one_line_error(tmp_path / "junk.safetensors", "not a readable safetensors file")
    from safetensors.numpy import save_file

    save_file({"w": np.ones(3, np.float32)}, str(tmp_path / "other.safetensors"))
    _one_line_error(tmp_path / "other.safetensors", "not a jaxcal model file")


def test_truncated_checkpoint_is_a_clear_error(tmp_path):
    _, model_state = _model_state()
    _save(tmp_path / "ckpt", 1, model_state)
    data = [p for p in (tmp_path / "ckpt" / "1" / "model").rglob("*") if p.is_file()]
    for path in data:
        if path.name not in ("commit_success.txt",):
            path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 3])
    _one_line_error(tmp_path / "ckpt", "truncated or corrupt")


KILL_DURING_SAVE = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from orbax.checkpoint._src.path import atomicity
    from jaxcal.nn import checkpoints

    def die(self, *args, **kwargs):
        # Every array is written; the commit (rename or success file) never happens.
        os.kill(os.getpid(), signal.SIGKILL)

    atomicity.AtomicRenameTemporaryPath.finalize = die
    atomicity.CommitFileTemporaryPath.finalize = die
    manager = checkpoints.open_manager(sys.argv[1])
    checkpoints.save(manager, 2, model_state={"w": np.zeros(1000, np.float32)},
                     opt_state={"m": np.zeros(3)}, loader_state={}, meta={"config": {}})
    manager.wait_until_finished()
    """
)


def test_kill_during_save_leaves_the_previous_checkpoint(tmp_path):
    graphdef, model_state = _model_state()
    _save(tmp_path / "run" / "checkpoints", 1, model_state)
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    result = subprocess.run(
        [sys.executable, "-c", KILL_DURING_SAVE, str(tmp_path / "run" / "checkpoints")],
        env=env, capture_output=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == -signal.SIGKILL, result.stderr.decode()[-2000:]
    leftovers = [p.name for p in (tmp_path / "run" / "checkpoints").iterdir()]
    assert any(name.startswith("2") for name in leftovers)  # the unfinished save is on disk
    manager = checkpoints.open_manager(tmp_path / "run" / "checkpoints", create=False)
    assert manager.latest_step() == 1
    model, _ = checkpoints.load_model_for_inference(tmp_path / "run")
    _assert_same_predictions(model, graphdef, model_state)


def test_export_command_line(tmp_path, capsys):
    _, model_state = _model_state()
    _save(tmp_path / "run" / "checkpoints", 3, model_state)
    out = tmp_path / "model.safetensors"
    assert checkpoints.main(["export", str(tmp_path / "run"), str(out), "--dtype", "float16"]) == 0
    model, config = checkpoints.load_model_for_inference(out)
    assert config["width"] == 4
    assert checkpoints.main(["export", str(tmp_path / "missing"), str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_ensemble_file_holds_each_member_at_the_stored_precision(tmp_path, capsys):
    states = [_model_state(seed) for seed in (0, 1)]
    for index, (_, state) in enumerate(states):
        _save(tmp_path / f"run{index}" / "checkpoints", 3 + index, state)
    out = tmp_path / "ensemble.safetensors"
    sources = [str(tmp_path / "run0"), str(tmp_path / "run1")]
    assert checkpoints.main(["ensemble", str(out), *sources, "--dtype", "bfloat16"]) == 0
    members = checkpoints.load_models_for_inference(out)
    assert len(members) == 2
    for (graphdef, state), (model, config) in zip(states, members, strict=True):
        assert config == json.loads(json.dumps(CONFIG))
        rounded = jax.tree.map(
            lambda x: np.asarray(x).astype(ml_dtypes.bfloat16).astype(np.float32), state
        )
        _assert_same_predictions(model, graphdef, rounded)
    # A single model file reads as a list of one; an ensemble is refused where one is expected.
    single = checkpoints.export_safetensors(sources[0], tmp_path / "one.safetensors")
    assert len(checkpoints.load_models_for_inference(single)) == 1
    _one_line_error(out, "an ensemble of 2 models, not one")
    assert checkpoints.main(["ensemble", str(out), sources[0]]) == 2
    assert "at least two models" in capsys.readouterr().err


def test_broken_ensemble_files_are_clear_errors(tmp_path):
    from safetensors.numpy import save_file

    _, state = _model_state()
    _save(tmp_path / "run" / "checkpoints", 1, state)
    out = checkpoints.export_ensemble([tmp_path / "run"] * 2, tmp_path / "ensemble.safetensors")
    data = out.read_bytes()
    out.write_bytes(data[: len(data) // 2])
    with pytest.raises(checkpoints.CheckpointError, match="not a readable safetensors file"):
        checkpoints.load_models_for_inference(out)
    meta = {"format": checkpoints.EXPORT_FORMAT, "version": "1", "members": "{not json"}
    save_file({"w": np.ones(3, np.float32)}, str(tmp_path / "bad.safetensors"), metadata=meta)
    with pytest.raises(checkpoints.CheckpointError, match="not a list of members"):
        checkpoints.load_models_for_inference(tmp_path / "bad.safetensors")
    # A member's arrays missing: named with the member.
    meta["members"] = json.dumps([{"config": CONFIG, "step": 1}] * 2)
    thin = tmp_path / "thin.safetensors"
    save_file({"member0/w": np.ones(3, np.float32)}, str(thin), metadata=meta)
    with pytest.raises(checkpoints.CheckpointError, match="member 0 does not match its config"):
        checkpoints.load_models_for_inference(thin)


def test_weight_average_is_the_weighted_mean_of_the_arrays(tmp_path, capsys):
    states = [_model_state(seed) for seed in (0, 1)]
    for index, (_, state) in enumerate(states):
        _save(tmp_path / f"run{index}" / "checkpoints", 3 + index, state)
    sources = [str(tmp_path / "run0"), str(tmp_path / "run1")]
    out = tmp_path / "average.safetensors"
    argv = ["average", str(out), *sources, "--weights", "1", "3", "--dtype", "float32"]
    assert checkpoints.main(argv) == 0
    model, config = checkpoints.load_model_for_inference(out)
    assert [m["weight"] for m in config["weight_average"]] == [0.25, 0.75]
    assert [m["step"] for m in config["weight_average"]] == [3, 4]
    assert {k: v for k, v in config.items() if k != "weight_average"} == json.loads(
        json.dumps(CONFIG)
    )
    graphdef, first = states[0]
    expected = jax.tree.map(
        lambda a, b: (0.25 * np.asarray(a, np.float64) + 0.75 * np.asarray(b, np.float64)).astype(
            np.float32
        ),
        first,
        states[1][1],
    )
    _assert_trees_equal(checkpoints.split_model(model)[1], expected)
    # A model averaged with itself is itself, prediction for prediction.
    again = checkpoints.export_weight_average(
        [sources[0]] * 2, tmp_path / "self.safetensors", dtype="float32"
    )
    itself, _ = checkpoints.load_model_for_inference(again)
    _assert_same_predictions(itself, graphdef, first)


def test_weight_average_refuses_other_networks_and_bad_weights(tmp_path, capsys):
    _, state = _model_state()
    _save(tmp_path / "run" / "checkpoints", 1, state)
    run = str(tmp_path / "run")
    blurred_config = dict(CONFIG, input_blur=0.7)
    other = checkpoints.create_model_from_config(blurred_config, rngs=nnx.Rngs(0))
    tensors = checkpoints._stored_tensors(other, "float32")
    from safetensors.numpy import save_file

    meta = {
        "format": checkpoints.EXPORT_FORMAT,
        "version": "1",
        "config": json.dumps(blurred_config),
    }
    save_file(tensors, str(tmp_path / "blurred.safetensors"), metadata=meta)
    out = str(tmp_path / "average.safetensors")
    assert checkpoints.main(["average", out, run, str(tmp_path / "blurred.safetensors")]) == 2
    assert "differs from" in (err := capsys.readouterr().err) and "input_blur" in err
    assert checkpoints.main(["average", out, run, run, "--weights", "1"]) == 2
    assert "2 models need 2 weights" in capsys.readouterr().err
    assert checkpoints.main(["average", out, run, run, "--weights", "-1", "2"]) == 2
    assert "weights must be >= 0" in capsys.readouterr().err
    assert checkpoints.main(["average", out, run]) == 2
    assert "at least two models" in capsys.readouterr().err
