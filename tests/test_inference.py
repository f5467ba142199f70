"""The jit-compiled predictor: the resize, crop/resize consistency, compilation count, the
sequence aggregation."""

import contextlib
import json

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal.calibration import inference
from jaxcal.geometry.camera import aspect_crop_box
from jaxcal.nn import checkpoints
from jaxcal.synthesis import resolution
from jaxcal.training import configs

NET_HW = (64, 192)  # the smoke preset's network input


def _leaf_name(path) -> str:
    return "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def tiny_model_state(seed: int = 0):
    """``(graphdef, state, config)`` of the smoke-preset network with numpy-random weights
    (LeCun-normal kernels, unit BatchNorm statistics): random, yet built without compiling
    the flax initializers, which costs many seconds on a CPU."""
    config = configs.preset("smoke").to_json_dict()
    graphdef, abstract = checkpoints.abstract_model_state(config)
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        name = _leaf_name(path)
        if name.endswith("kernel"):
            fan_in = int(np.prod(leaf.shape[:-1]))
            return (rng.standard_normal(leaf.shape) / np.sqrt(fan_in)).astype(np.float32)
        if name.endswith(("var", "scale")):
            return np.ones(leaf.shape, np.float32)
        return np.zeros(leaf.shape, np.float32)

    return graphdef, jax.tree_util.tree_map_with_path(fill, abstract), config


def tiny_model(seed: int = 0):
    graphdef, state, config = tiny_model_state(seed)
    return checkpoints.merge_model(graphdef, state), config


def write_tiny_checkpoint(path, seed: int = 0, **config_changes):
    """An exported ``.safetensors`` model file of :func:`tiny_model`, in the checkpoint format
    ``jaxcal.nn.checkpoints`` reads (float32), its config's fields replaced by
    ``config_changes``."""
    from safetensors.numpy import save_file

    _, state, config = tiny_model_state(seed)
    config = {**config, **config_changes}
    tensors = {_leaf_name(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(state)}
    metadata = {
        "format": checkpoints.EXPORT_FORMAT,
        "version": str(checkpoints.VERSION),
        "config": json.dumps(config),
    }
    save_file(tensors, str(path), metadata=metadata)
    return path


@pytest.fixture(scope="module")
def predictor():
    model, config = tiny_model()
    return inference.Predictor(model, config, "tiny")


def _image(hw, seed=0):
    """A smooth random colour image (structure at several scales, so crops differ)."""
    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, (max(2, hw[0] // 8), max(2, hw[1] // 8), 3)).astype(np.float32)
    smooth = cv2.resize(coarse, hw[::-1], interpolation=cv2.INTER_CUBIC)
    return np.clip(smooth + rng.normal(0, 20, smooth.shape), 0, 255).astype(np.uint8)


def _fields(camera):
    return np.stack([np.asarray(getattr(camera, n), np.float64) for n in ("f", "cx", "cy", "lam")])


# ---- the resize ---------------------------------------------------------------------------


@pytest.mark.parametrize("out_hw", [(320, 960), (100, 333), (37, 1000)])
def test_shrinking_matches_opencv_inter_area(out_hw):
    image = np.random.default_rng(0).uniform(0, 1, (375, 1242, 3)).astype(np.float32)
    ours = np.asarray(inference.resize_images(jnp.asarray(image[None]), out_hw))[0]
    reference = cv2.resize(image, out_hw[::-1], interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(ours, reference, atol=2e-6)


def test_enlarging_matches_opencv_inter_linear():
    image = np.random.default_rng(1).uniform(0, 1, (30, 50, 3)).astype(np.float32)
    ours = np.asarray(inference.resize_images(jnp.asarray(image[None]), (64, 192)))[0]
    reference = cv2.resize(image, (192, 64), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_allclose(ours, reference, atol=1e-5)


def test_resize_taps_rows_sum_to_one():
    for in_size, out_size in [(1242, 960), (100, 7), (5, 64), (1, 3), (64, 64)]:
        _, weights = inference.resize_taps(in_size, out_size)
        np.testing.assert_allclose(weights.sum(1), 1.0, atol=1e-6)


# ---- the predictor ------------------------------------------------------------------------


@pytest.mark.parametrize("hw", [(100, 240), (200, 150)])
def test_prediction_on_the_crop_converts_back_to_the_image(predictor, hw):
    """Wide and tall images: the network sees the same pixels either way."""
    image = _image(hw, seed=hw[0])
    offset, crop_hw = aspect_crop_box(hw, NET_HW)
    crop = image[offset[1] : offset[1] + crop_hw[0], offset[0] : offset[0] + crop_hw[1]]
    on_image = predictor(image)
    on_crop = predictor(crop).uncrop(hw, offset, crop_hw)
    np.testing.assert_allclose(_fields(on_crop), _fields(on_image), rtol=1e-5, atol=1e-6)
    if offset != (0, 0):
        # The conversion is not the identity: the principal point moves with the crop.
        assert not np.allclose(_fields(predictor(crop)), _fields(on_image), atol=1e-4)


def test_prediction_on_an_enlarged_image_converts_back(predictor):
    """Doubling every pixel leaves the area-resized network input unchanged, so the prediction
    on the doubled image must be the original's, resized (half-pixel convention included)."""
    hw = (100, 240)
    image = _image(hw, seed=5)
    doubled = np.repeat(np.repeat(image, 2, axis=0), 2, axis=1)
    expected = predictor(image).resize(hw, doubled.shape[:2])
    np.testing.assert_allclose(_fields(predictor(doubled)), _fields(expected), rtol=1e-5)


def test_batch_equals_single_images_and_float_equals_uint8(predictor):
    images = np.stack([_image((100, 240), seed=s) for s in range(3)])
    batch = predictor(images)
    assert batch.f.shape == (3,)
    for i in range(3):
        np.testing.assert_allclose(
            _fields(predictor(images[i]))[:, 0], _fields(batch)[:, i], rtol=1e-5, atol=1e-6
        )
    as_float = predictor(images.astype(np.float32) / 255.0)
    np.testing.assert_allclose(_fields(as_float), _fields(batch), rtol=1e-5, atol=1e-6)


def test_mirror_averaged_prediction_mirrors_with_the_image():
    """Mirroring the image mirrors the averaged prediction exactly (``cx -> (W - 1) / W - cx``,
    the rest unchanged), which the plain random network does not; and it is the mean of the
    plain predictions on the image and on its mirror."""
    model, config = tiny_model()
    plain = inference.Predictor(model, config, "tiny")
    averaged = inference.Predictor(model, config, "tiny", mirror=True)
    hw = (2 * NET_HW[0], 2 * NET_HW[1])  # the network's aspect: the centre crop is the image
    image = _image(hw, seed=7)
    mirrored = np.ascontiguousarray(image[:, ::-1])
    on_image, on_mirror = averaged(image), averaged(mirrored)
    width = hw[1]
    np.testing.assert_allclose(on_mirror.cx, (width - 1) / width - on_image.cx, atol=1e-6)
    for name in ("f", "cy", "lam"):
        np.testing.assert_allclose(getattr(on_mirror, name), getattr(on_image, name), rtol=1e-5)
    assert abs(float(plain(mirrored).f[0]) - float(plain(image).f[0])) > 1e-4
    mean_cx = 0.5 * (plain(image).cx + (width - 1) / width - plain(mirrored).cx)
    np.testing.assert_allclose(on_image.cx, mean_cx, atol=1e-6)
    np.testing.assert_allclose(on_image.f, 0.5 * (plain(image).f + plain(mirrored).f), rtol=1e-5)


@contextlib.contextmanager
def programs_kept_in(directory):
    """The program cache (jaxcal.calibration.programs) in ``directory``; off for ``None``."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", None if directory is None else str(directory))
    try:
        yield
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


@programs_kept_in(None)
def test_one_compilation_per_input_shape():
    model, config = tiny_model()
    predictor = inference.Predictor(model, config, "tiny")
    first = _image((80, 200), seed=1)
    assert predictor.traces == predictor.programs == 1  # the kernels' preparation
    predictor(first)
    predictor(_image((80, 200), seed=2))
    assert predictor.traces == predictor.programs == 2
    predictor(_image((81, 200), seed=2))
    assert predictor.traces == predictor.programs == 3
    predictor(first)
    assert predictor.traces == predictor.programs == 3


def test_a_program_traced_once_serves_a_later_predictor_and_new_weights(tmp_path):
    # Kept by the program cache: a predictor of the same network and input shape, another
    # process's in practice, reads the program instead of tracing it, and its own weights go in.
    with programs_kept_in(tmp_path):
        on_first, on_other = _predicted_through_the_cache(tmp_path)
    # The cached program computes what tracing the other weights computes.
    model, config = tiny_model(1)
    with programs_kept_in(None):
        traced = inference.Predictor(model, config, "traced", mirror=True)
        np.testing.assert_allclose(
            _fields(traced(_image((90, 240), seed=3))), on_other, rtol=1e-6, atol=1e-7
        )
    assert not np.allclose(on_other, on_first)


def _predicted_through_the_cache(tmp_path):
    image = _image((90, 240), seed=3)
    first = inference.load_predictor(write_tiny_checkpoint(tmp_path / "a.safetensors", 0))
    on_first = _fields(first(image))
    assert first.traces == 2 and any((tmp_path / "jaxcal-programs").glob("*.program"))
    again = inference.load_predictor(write_tiny_checkpoint(tmp_path / "b.safetensors", 0))
    np.testing.assert_array_equal(_fields(again(image)), on_first)
    other = inference.load_predictor(write_tiny_checkpoint(tmp_path / "c.safetensors", 1))
    on_other = _fields(other(image))
    assert again.traces == other.traces == 0 and again.programs == other.programs == 2
    return on_first, on_other


@pytest.mark.parametrize(
    ("images", "message"),
    [
        (np.zeros((1, 1, 3), np.uint8), "too small"),
        (np.zeros((64, 192, 4), np.uint8), r"\(B, H, W, 3\)"),
        (np.zeros((64, 192, 3), np.int32), "dtype"),
        (np.full((64, 192, 3), np.nan, np.float32), "NaN"),
        (np.full((64, 192, 3), 200.0, np.float32), r"\[0, 1\].*divide 0-255 values by 255"),
        (np.full((64, 192, 3), -0.5, np.float32), r"\[0, 1\]"),
    ],
)
def test_bad_images_raise_clear_errors(predictor, images, message):
    with pytest.raises(ValueError, match=message):
        predictor(images)


def test_uint16_and_grey_images_read_as_their_8_bit_rgb(predictor):
    image = _image((64, 192))
    expected = _fields(predictor(image))
    wide = image.astype(np.uint16) * 257  # 0-255 -> 0-65535
    np.testing.assert_allclose(_fields(predictor(wide)), expected, rtol=1e-5, atol=1e-6)
    grey = image[..., 1]
    np.testing.assert_allclose(
        _fields(predictor(grey)), _fields(predictor(np.repeat(grey[..., None], 3, -1))), atol=1e-6
    )


def test_missing_shipped_model_says_how_to_get_one(monkeypatch, tmp_path):
    monkeypatch.setattr(inference, "DEFAULT_CHECKPOINT", tmp_path / "model.safetensors")
    with pytest.raises(ValueError, match=r"python -m jaxcal\.train.*--checkpoint"):
        inference.load_predictor()


def test_load_predictor_reads_an_exported_model(tmp_path, predictor):
    path = write_tiny_checkpoint(tmp_path / "tiny.safetensors")
    loaded = inference.load_predictor(path, mirror=False)
    assert inference.load_predictor(path).mirror  # mirror-averaged by default
    image = _image((100, 240), seed=7)
    assert loaded.net_hw == NET_HW and loaded.checkpoint == str(path)
    np.testing.assert_allclose(_fields(loaded(image)), _fields(predictor(image)), rtol=1e-6)


# ---- sequences ----------------------------------------------------------------------------


def test_huber_location_resists_outliers_and_equals_the_mean_on_clean_data():
    rng = np.random.default_rng(0)
    clean = rng.normal(-0.39, 0.02, 200)
    spoiled = np.concatenate([clean, np.full(40, 0.5)])  # 17 % of frames far off
    assert abs(inference.huber_location(spoiled) + 0.39) < 0.01
    assert abs(np.mean(spoiled) + 0.39) > 0.1
    # Within c robust sigmas every point has weight one: the estimate is the mean.
    tight = np.array([1.0, 1.1, 0.9, 1.05, 0.95])
    assert inference.huber_location(tight) == pytest.approx(np.mean(tight), abs=1e-9)
    assert inference.huber_location(np.ones(5)) == 1.0


def _records(values, hw=(375, 1242)):
    from jaxcal.calibration.export import calibration_record

    return [calibration_record(hw, f=f, cx=0.5, cy=0.5, lam=lam) for f, lam in values]


def test_aggregate_is_the_median_of_the_first_frames():
    values = [(0.5 + 0.001 * i, -0.4) for i in range(150)]
    aggregate = inference.aggregate_records(_records(values), first=100)
    assert aggregate["n"] == 100 and aggregate["method"] == "median"
    assert aggregate["f"] == pytest.approx(np.median([v[0] for v in values[:100]]))
    assert aggregate["K"][0][0] == pytest.approx(aggregate["f"] * 1242)
    assert aggregate["alternative"]["method"] == "huber"
    assert aggregate["spread"]["lam"]["std"] == pytest.approx(0.0, abs=1e-12)
    assert aggregate["spread"]["f"]["p90"] > aggregate["spread"]["f"]["p10"]
    huber_first = inference.aggregate_records(_records(values), method="huber")
    assert huber_first["alternative"]["f"] == pytest.approx(aggregate["f"])


def test_aggregate_keeps_unknowns_unknown_and_rejects_mixed_sizes():
    records = _records([(0.5, -0.4)] * 3)
    for record in records:
        record.update(f=None, lam=None, K=None, k_diag=-0.1)
    aggregate = inference.aggregate_records(records)
    assert aggregate["f"] is None and aggregate["K"] is None
    assert aggregate["k_diag"] == pytest.approx(-0.1)
    with pytest.raises(ValueError, match="one size"):
        inference.aggregate_records(_records([(0.5, -0.4)]) + _records([(0.5, -0.4)], (10, 10)))


def test_a_network_trained_on_blurred_inputs_sees_every_input_blurred_as_in_training():
    # An image at the network's own size is not resized (magnification 1): the predictor must
    # see exactly what jaxcal.synthesis.resolution.blur_to makes of it, and a checkpoint from
    # before the
    # option (no input_blur in its config) blurs nothing.
    model, config = tiny_model()
    assert "input_blur" not in config or config["input_blur"] == 0.0
    legacy = {k: v for k, v in config.items() if k != "input_blur"}
    plain = inference.Predictor(model, legacy, "tiny")
    blurring = inference.Predictor(model, {**config, "input_blur": 1.2}, "tiny")
    assert plain.input_blur == 0.0 and blurring.input_blur == 1.2
    image = _image(NET_HW, seed=3).astype(np.float32) / 255.0
    blurred = resolution.blur_to(jnp.asarray(image)[None], 1.0, 1.2)
    np.testing.assert_allclose(_fields(blurring(image)), _fields(plain(blurred)), rtol=1e-5)
    assert abs(float(blurring(image).f[0]) - float(plain(image).f[0])) > 1e-5


def test_trained_focal_range_is_the_synthesis_range_else_the_heads():
    heads = {"ranges": [["f", [0.6, 1.8]], ["lam", [-1.0, 0.0]]]}
    assert inference.trained_focal_range(heads) == (0.6, 1.8)
    assert inference.trained_focal_range({**heads, "synthesis_ranges": None}) == (0.6, 1.8)
    wider = {**heads, "synthesis_ranges": [["f", [0.5, 1.8]], ["lam", [-1.0, 0.0]]]}
    assert inference.trained_focal_range(wider) == (0.5, 1.8)


@pytest.mark.parametrize(
    "f, edge",
    [(0.45, "wide"), (0.59, "wide"), (0.61, None), (1.2, None), (1.49, None), (1.51, "narrow")],
)
def test_focal_edge_is_a_fifth_of_either_end(f, edge):
    # 0.5 * 1.2 = 0.6 and 1.8 / 1.2 = 1.5: the margin is relative at both ends.
    assert inference.focal_edge(f, (0.5, 1.8)) == edge


def test_ensemble_predicts_the_average_of_its_members(tmp_path):
    paths = [write_tiny_checkpoint(tmp_path / f"m{seed}.safetensors", seed) for seed in (0, 1)]
    out = checkpoints.export_ensemble(paths, tmp_path / "ensemble.safetensors", dtype="float32")
    ensemble = inference.load_predictor(out, mirror=False)
    assert isinstance(ensemble, inference.EnsemblePredictor) and len(ensemble.members) == 2
    images = np.stack([_image((120, 400), seed) for seed in range(3)])
    got = _fields(ensemble(images))
    # Each member as its own file predicts (the members' weights round-trip exactly in float32:
    # test_checkpoints); here the members already compiled are asked again.
    each = np.stack([_fields(member(images)) for member in ensemble.members])
    assert not np.allclose(each[0], each[1])  # two different networks
    np.testing.assert_allclose(got[0], np.sqrt(each[0, 0] * each[1, 0]), rtol=1e-5)
    np.testing.assert_allclose(got[1:], each[:, 1:].mean(0), rtol=1e-5, atol=1e-7)
    assert ensemble.net_hw == ensemble.members[0].net_hw and ensemble.mirror is False
    assert ensemble.programs == 4  # a preparation and a prediction per member


def test_ensemble_members_must_share_an_aspect():
    model, config = tiny_model()
    square = inference.Predictor(model, {**config, "image_hw": [64, 64]}, "square")
    wide = inference.Predictor(model, config, "wide")
    with pytest.raises(ValueError, match="different aspects"):
        inference.EnsemblePredictor([wide, square], "pair")
    with pytest.raises(ValueError, match="at least two members"):
        inference.EnsemblePredictor([wide], "one")
    # The members' common focal range: the narrower ends.
    narrow = inference.Predictor(model, {**config, "synthesis_ranges": [["f", [0.7, 1.5]]]}, "n")
    pair = inference.EnsemblePredictor([wide, narrow], "pair")
    assert pair.trained_focal_range == (0.7, min(wide.trained_focal_range[1], 1.5))


def test_weighted_median_matches_numpy_for_equal_weights_and_follows_weights():
    from jaxcal.calibration.inference import weighted_median

    rng = np.random.default_rng(0)
    for n in (1, 2, 5, 8):
        values = rng.normal(size=n)
        assert weighted_median(values, np.ones(n)) == pytest.approx(float(np.median(values)))
    # A frame that is sure outweighs two that are not.
    assert weighted_median(np.array([1.0, 2.0, 3.0]), np.array([10.0, 1.0, 1.0])) == 1.0


def test_sequence_aggregate_weighs_frames_by_their_spreads():
    from jaxcal.calibration.export import calibration_record
    from jaxcal.calibration.inference import aggregate_records

    def frame(f, std_f):
        record = calibration_record((100, 300), f=f, cx=0.5, cy=0.5, lam=-0.2)
        return {**record, "std": {"f": std_f, "cx": 0.01, "cy": 0.01, "lam": 0.05}}

    records = [frame(0.9, 0.01), frame(1.4, 0.5), frame(1.5, 0.5)]
    aggregate = aggregate_records(records)
    assert aggregate["f"] == pytest.approx(0.9)  # the unweighted median would be 1.4
    assert aggregate["std"]["f"] == pytest.approx(0.5) and "weighted_by" in aggregate
    plain = aggregate_records([{k: v for k, v in r.items() if k != "std"} for r in records])
    assert plain["f"] == pytest.approx(1.4) and "std" not in plain


def test_a_corrupt_program_entry_is_traced_again(tmp_path):
    image = _image((90, 240), seed=4)
    path = write_tiny_checkpoint(tmp_path / "a.safetensors", 0)
    with programs_kept_in(tmp_path):
        expected = _fields(inference.load_predictor(path)(image))
        for entry in (tmp_path / "jaxcal-programs").glob("*.program"):
            entry.write_bytes(entry.read_bytes()[:100])  # cut short, as by a full disk
        again = inference.load_predictor(path)
        np.testing.assert_array_equal(_fields(again(image)), expected)
    assert again.traces == 2  # both programs traced anew, and kept again
