"""Spreads: the network's scales through the predictor, their temperature and shape in the
model file, and the coverage arithmetic of experiments.calibration.spreads."""

import numpy as np
import pytest
from flax import nnx

from experiments.calibration import spreads
from jaxcal import Camera
from jaxcal.calibration.inference import Predictor, load_predictor, predict_cameras
from jaxcal.nn import checkpoints
from jaxcal.training.configs import TrainConfig

CONFIG = TrainConfig(
    width=4, head_features=8, stage_sizes=(1, 1, 1, 1), image_hw=(32, 96), spread=True
).to_json_dict()


def _model(seed=0):
    return checkpoints.create_model_from_config(CONFIG, rngs=nnx.Rngs(seed))


@pytest.fixture(scope="module")
def model_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.safetensors"
    tensors = checkpoints._stored_tensors(_model(), "float32")
    import json

    return checkpoints._write_model_file(tensors, path, config=json.dumps(CONFIG))


def test_spreads_map_to_the_image_as_the_values_do():
    # An image of another aspect is cropped and resized: f's spread scales as f, cx's as cx,
    # cy's by the crop, lam's not at all; each is the difference the conversion makes.
    graphdef, state = nnx.split(_model())
    images = np.random.default_rng(0).uniform(size=(2, 60, 240, 3)).astype(np.float32)
    camera, spread = predict_cameras(graphdef, state, images, (32, 96))
    assert spread is not None
    model = nnx.merge(graphdef, state)
    from jaxcal.calibration.inference import network_input

    raw = model(network_input(images, (32, 96)), train=False)
    at_network = Camera(*(raw[n] for n in ("f", "cx", "cy", "lam")))
    plus = Camera(*(raw[n] + raw[f"spread_{n}"] for n in ("f", "cx", "cy", "lam")))
    expected = {
        n: np.asarray(getattr(plus.from_network((60, 240), (32, 96)), n))
        - np.asarray(getattr(at_network.from_network((60, 240), (32, 96)), n))
        for n in ("f", "cx", "cy", "lam")
    }
    for name, value in expected.items():
        np.testing.assert_allclose(np.asarray(getattr(spread, name)), value, rtol=1e-5, atol=1e-7)
    # The crop keeps the full height (the image is wider than 1:3): f scales by 180 / 240.
    np.testing.assert_allclose(
        np.asarray(spread.f), np.asarray(raw["spread_f"]) * 180 / 240, rtol=1e-5
    )
    np.testing.assert_allclose(np.asarray(spread.lam), np.asarray(raw["spread_lam"]), rtol=1e-6)


def test_temperature_travels_in_the_model_file(model_file, tmp_path):
    plain = load_predictor(model_file, mirror=False)
    assert plain.has_spread and plain.spread_temperature == dict.fromkeys(
        ("f", "cx", "cy", "lam"), 1.0
    )
    images = np.zeros((1, 32, 96, 3), np.uint8)
    camera, raw = plain.estimate(images)
    calibrated_file = checkpoints.with_measurements(
        model_file, tmp_path / "calibrated.safetensors",
        {"spread_temperature": {"f": 2.0, "cx": 1.0, "cy": 0.5, "lam": 3.0}},
    )  # fmt: skip
    calibrated = load_predictor(calibrated_file, mirror=False)
    again, scaled = calibrated.estimate(images)
    np.testing.assert_array_equal(np.asarray(again.f), np.asarray(camera.f))
    np.testing.assert_allclose(np.asarray(scaled.f), 2 * np.asarray(raw.f), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(scaled.cy), 0.5 * np.asarray(raw.cy), rtol=1e-6)
    assert checkpoints.read_measurements(calibrated_file)["spread_temperature"]["lam"] == 3.0
    assert checkpoints.read_measurements(model_file) == {}
    assert plain.spread_shape == dict.fromkeys(("f", "cx", "cy", "lam"), 1.0)
    shaped = checkpoints.with_measurements(
        model_file, tmp_path / "shaped.safetensors", {"spread_shape": {"f": 2.0}}
    )
    assert load_predictor(shaped, mirror=False).spread_shape == {
        "f": 2.0, "cx": 1.0, "cy": 1.0, "lam": 1.0
    }  # fmt: skip


def test_a_network_without_spread_heads_gives_none():
    config = {**CONFIG, "spread": False}
    model = checkpoints.create_model_from_config(config, rngs=nnx.Rngs(0))
    predictor = Predictor(model, config, "memory")
    camera, spread = predictor.estimate(np.zeros((32, 96, 3), np.uint8))
    assert spread is None and camera.f.shape == (1,)


def test_laplace_errors_cover_their_nominal_levels():
    rng = np.random.default_rng(0)
    scale = rng.uniform(0.01, 0.2, size=(20000, 4))
    errors = rng.laplace(0.0, scale)
    laplace = dict.fromkeys(("f", "cx", "cy", "lam"), 1.0)
    covered = spreads.coverage(errors, scale, laplace)
    for name in ("f", "cx", "cy", "lam"):
        for p in spreads.LEVELS:
            assert covered[name][f"{p:.1f}"] == pytest.approx(p, abs=0.015)
    # Spreads that are too small by 2 get a temperature of 2, and the Laplace law's shape.
    found = spreads.temperatures(errors, scale / 2)
    assert all(t == pytest.approx(2.0, rel=0.03) for t in found.values())
    assert all(k == pytest.approx(1.0, rel=0.05) for k in spreads.shapes(errors, scale).values())


def test_gaussian_errors_get_a_lighter_tail_that_covers_both_levels():
    # Errors lighter-tailed than Laplace: with the temperature alone the 90 % interval would
    # cover about 97 %; the fitted shape brings both levels back.
    rng = np.random.default_rng(1)
    scale = rng.uniform(0.01, 0.2, size=(20000, 4))
    errors = rng.normal(0.0, scale)
    t = spreads.temperatures(errors, scale)
    calibrated = scale * np.asarray([t[n] for n in ("f", "cx", "cy", "lam")])
    laplace = spreads.coverage(errors, calibrated, dict.fromkeys(("f", "cx", "cy", "lam"), 1.0))
    assert all(c["0.9"] > 0.95 for c in laplace.values())
    shape = spreads.shapes(errors, calibrated)
    covered = spreads.coverage(errors, calibrated, shape)
    for name in ("f", "cx", "cy", "lam"):
        assert shape[name] == pytest.approx(1.34, abs=0.05)  # a half-normal |e|: ratio 2.44
        assert covered[name]["0.5"] == pytest.approx(0.5, abs=0.015)
        assert covered[name]["0.9"] == pytest.approx(0.9, abs=0.015)


def test_reliable_images_are_those_with_a_narrow_f_interval():
    values = np.array([[1.0, 0.5, 0.5, -0.1], [1.0, 0.5, 0.5, -0.1]])
    labels = np.array([[1.05, 0.5, 0.5, -0.1], [1.5, 0.5, 0.5, -0.1]])
    widths = np.array([[0.05, 0.01, 0.01, 0.01], [0.5, 0.01, 0.01, 0.01]])
    split = spreads.reliability_split(values, widths, labels)
    assert (split["reliable"], split["rest"]) == (1, 1)
    assert split["reliable_f"] == pytest.approx(0.05 / 1.05)
    assert split["rest_f"] == pytest.approx(0.5 / 1.5)


def test_calibrate_shows_and_writes_the_spreads_and_flags_a_wide_one(model_file, tmp_path, capsys):
    import cv2

    from jaxcal.calibration import calibrate, export

    rng = np.random.default_rng(0)
    coarse = rng.uniform(0, 255, (12, 36, 3)).astype(np.float32)
    image = np.clip(cv2.resize(coarse, (360, 120), interpolation=cv2.INTER_CUBIC), 0, 255)
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), image.astype(np.uint8))
    unsure = checkpoints.with_measurements(
        model_file, tmp_path / "unsure.safetensors",
        {"spread_temperature": {"f": 1000.0, "cx": 1.0, "cy": 1.0, "lam": 1.0}},
    )  # fmt: skip
    for checkpoint, wide in ((model_file, False), (unsure, True)):
        out_json = tmp_path / f"{wide}.json"
        code = calibrate.main(
            [str(photo), "--checkpoint", str(checkpoint), "--method", "network",
             "--json", str(out_json)]
        )  # fmt: skip
        out, err = capsys.readouterr()
        assert code == 0, err
        record = export.read_json(out_json)["images"][0]  # validates against the schema
        assert set(record["std"]) == set(record["interval90"]) == {"f", "cx", "cy", "lam"}
        assert all(v > 0 for v in record["std"].values())
        # The Laplace law (no shape stored): std sqrt(2) s, the 90 % half-width s ln 10.
        for name, std in record["std"].items():
            assert record["interval90"][name] == pytest.approx(std / 2**0.5 * np.log(10))
        assert f"f={record['f']:.4f}+-{record['std']['f']:.3f}" in out
        assert ("is uncertain" in err) == wide
        assert ("warnings" in record) == wide
