"""The model shipped inside the package: one safe file, loads with no arguments, predicts."""

import json

import cv2
import jax
import numpy as np
import pytest
from safetensors import safe_open

import jaxcal
from jaxcal.calibration import inference
from jaxcal.nn.checkpoints import export_safetensors, load_model_for_inference

SHIPPED = inference.DEFAULT_CHECKPOINT
EXAMPLE = SHIPPED.parent / "example_drive.jpg"

pytestmark = pytest.mark.skipif(not SHIPPED.is_file(), reason="no model shipped")


def test_one_safetensors_file_under_50_mb_with_its_config():
    assert SHIPPED.stat().st_size <= 50 * 2**20
    with safe_open(str(SHIPPED), "np") as handle:
        metadata = handle.metadata()
        dtypes = {handle.get_tensor(name).dtype.name for name in handle.keys()}  # noqa: SIM118
    config = json.loads(metadata["config"])
    assert config["model"] in ("deepsup", "multitask")
    assert len(config["image_hw"]) == 2
    assert dtypes <= {"bfloat16", "float16", "float32"}


def test_reexport_at_the_stored_precision_predicts_identically(tmp_path):
    # Loading widens the stored weights to float32 exactly; writing them back at the stored
    # precision must therefore reproduce the same model bit for bit.
    model, config = load_model_for_inference(SHIPPED)
    again = export_safetensors(SHIPPED, tmp_path / "again.safetensors", dtype="bfloat16")
    model_again, config_again = load_model_for_inference(again)
    assert config_again == config
    h, w = config["image_hw"]
    images = jax.random.uniform(jax.random.key(0), (2, h, w, 3))
    first, second = model(images), model_again(images)
    for name in ("f", "cx", "cy", "lam"):
        np.testing.assert_array_equal(np.asarray(first[name]), np.asarray(second[name]))


def test_load_predictor_without_arguments_calibrates_the_example():
    image = cv2.cvtColor(cv2.imread(str(EXAMPLE)), cv2.COLOR_BGR2RGB)
    camera = jaxcal.load_predictor()(image)
    values = {
        name: float(np.asarray(getattr(camera, name)).reshape(-1)[0])
        for name in "f cx cy lam".split()
    }
    assert all(np.isfinite(v) for v in values.values())
    # The network's outputs are confined to the training ranges by construction; after the
    # conversion back to the example's 1242x375 frame they stay in a sane neighbourhood.
    assert 0.3 < values["f"] < 3.0
    assert 0.3 < values["cx"] < 0.7 and 0.3 < values["cy"] < 0.7
    assert -1.5 < values["lam"] <= 0.5


# ---- accuracy on a fixed synthetic set -----------------------------------------------------

# Median relative errors the shipped model must stay within on the set below (ACCURACY_SET),
# 1.5x its medians measured on it (f 0.073, lam 0.295). A freshly initialised network of the
# same architecture measured f 0.189, lam 0.295: on lam, drawn uniformly from [-1, 0], it is as
# good in median relative error as the shipped model, so only the f bound separates them (the
# lam bound catches a lam that gets worse). When the
# shipped file changes, re-measure with `python tests/test_shipped_model.py` and set each bound
# to 1.5x the shipped model's median, f's below the untrained network's.
ACCURACY_BOUNDS = {"f": 0.11, "lam": 0.44}
# The packaged pinhole view of test-split street 13 (jaxcal.scenes, KITTI's rig), warped to 16
# cameras drawn from this key at the network's input size. It is rendered already: rendering new
# views compiles the renderer for minutes on two cores. (The OpenCV-drawn street of jaxcal.demo
# is no substitute: the shipped model reads f 0.7 on every warp of it.)
ACCURACY_SET = {"key": 41, "variants": 16, "source_hw": (188, 620), "supersample": 3}
RELATIVE_ERROR_FLOOR = 1e-3  # lam near 0 (jaxcal.training.train's validation uses the same floor)


def accuracy_set(net_hw):
    """``(images (16, h, w, 3) float32, cameras)``: the fixed set at the input size ``net_hw``."""
    from jaxcal.data.images import fit_to_size, read_image

    image = read_image(EXAMPLE.with_name("example.png"))
    image, K = fit_to_size(image, np.asarray(_example_K(), np.float32), ACCURACY_SET["source_hw"])
    return jaxcal.synthesize(
        jax.random.key(ACCURACY_SET["key"]), image[None], K[None], tuple(net_hw),
        variants=ACCURACY_SET["variants"], supersample=ACCURACY_SET["supersample"],
    )  # fmt: skip


def _example_K():
    meta = EXAMPLE.with_name("example.json")
    if meta.exists():
        return json.loads(meta.read_text())["K"]
    from jaxcal.geometry.camera import Camera
    from jaxcal.synthesis.synth import KITTI_HW, kitti_intrinsics

    return Camera.from_K(kitti_intrinsics(), KITTI_HW).K(KITTI_HW)


def median_errors(predictor, images, cameras) -> dict:
    """``{"f", "lam"}``: the median relative errors of ``predictor`` on ``images``."""
    estimate = predictor(images)
    errors = {}
    for name in ACCURACY_BOUNDS:
        truth = np.asarray(getattr(cameras, name))
        relative = np.abs(np.asarray(getattr(estimate, name)) - truth)
        errors[name] = float(np.median(relative / np.maximum(np.abs(truth), RELATIVE_ERROR_FLOOR)))
    return errors


def untrained_predictor(shipped):
    """A freshly initialised network of the shipped one's architecture, as a predictor."""
    from jaxcal.nn.checkpoints import create_model_from_config

    model = create_model_from_config(shipped.config)
    model.eval()
    return inference.Predictor(model, shipped.config, "untrained", mirror=shipped.mirror)


def measure() -> dict:
    """The medians of the shipped model and an untrained one on the fixed set."""
    shipped = jaxcal.load_predictor()
    images, cameras = accuracy_set(shipped.net_hw)
    return {
        "shipped": median_errors(shipped, images, cameras),
        "untrained": median_errors(untrained_predictor(shipped), images, cameras),
    }


def test_shipped_model_is_accurate_and_an_untrained_one_is_not():
    measured = measure()
    for name, bound in ACCURACY_BOUNDS.items():
        assert measured["shipped"][name] < bound, (name, measured)
    # The bounds separate a trained network from chance: an untrained one fails f's.
    assert measured["untrained"]["f"] >= ACCURACY_BOUNDS["f"], measured


if __name__ == "__main__":
    print(json.dumps(measure(), indent=1))
