"""The network's lam fused with one view's plumb lines (jaxcal.calibration.fusion), and the fit of
the
spreads that weigh them (experiments.calibration.fusion)."""

import math

import numpy as np
import pytest
from test_lines import line_image, manhattan_image

import jaxcal
from experiments.calibration import fusion as fusion_experiment
from jaxcal.calibration import fusion


def test_equal_spreads_give_the_geometric_mean():
    # The lines' spread 0.1 at every n_curves, equal to the network's: weight one half.
    lam, weight = fusion.fuse_lam(-0.2, -0.8, 10, network_spread=0.1, table=((1, 0.1), (50, 0.1)))
    assert weight == pytest.approx(0.5)
    assert lam == pytest.approx(-0.4)


def test_inverse_variance_weight_by_hand():
    # The lines' spread halfway from 2 (n = 0) to 0 (n = 8) at n = 4 is 1, the network's 0.5:
    # weight 0.25 / (0.25 + 1) = 0.2.
    table = ((0, 2.0), (8, 0.0))
    weight = fusion.lines_weight(4, network_spread=0.5, table=table)
    assert weight == pytest.approx(0.2)
    lam, got = fusion.fuse_lam(-0.1, -0.5, 4, network_spread=0.5, table=table)
    assert got == pytest.approx(0.2)
    assert lam == pytest.approx(-math.exp(0.2 * math.log(0.5) + 0.8 * math.log(0.1)))


def test_more_straight_curves_weigh_the_lines_more():
    weights = [fusion.lines_weight(n) for n in range(0, 200)]
    assert all(0.0 < w < 1.0 for w in weights)
    assert weights == sorted(weights) and weights[0] < 0.05
    # Held at the table's ends.
    last_count, last_spread = fusion.LINES_LOG_SPREAD[-1]
    spread = fusion.NETWORK_LOG_SPREAD
    assert weights[-1] == pytest.approx(spread**2 / (spread**2 + last_spread**2))
    assert fusion.lines_log_spread(10 * last_count) == last_spread


@pytest.mark.parametrize(
    "network_lam, lines_lam", [(-0.3, 0.2), (-0.3, 0.0), (-0.3, None), (0.0, -0.4)]
)
def test_not_both_barrel_keeps_the_network(network_lam, lines_lam):
    assert fusion.fuse_lam(network_lam, lines_lam, 50) == (network_lam, 0.0)


@pytest.mark.parametrize("f", [0.0, -0.5, float("nan")])
def test_a_focal_length_that_is_not_positive_is_refused(f):
    with pytest.raises(ValueError, match="f must be a positive finite focal length"):
        fusion.fuse_with_lines(np.zeros((64, 192, 3), np.uint8), f, 0.5, 0.5, -0.3)


def test_non_finite_readings_are_refused():
    with pytest.raises(ValueError, match="lines_lam must be finite"):
        fusion.fuse_lam(-0.3, float("nan"), 30)
    with pytest.raises(ValueError, match="network_lam must be finite"):
        fusion.fuse_lam(float("inf"), -0.3, 30)


def test_a_view_of_straight_lines_pulls_lam_towards_the_truth():
    hw, f, lam = (240, 720), 0.7, -0.45
    image = np.repeat(line_image(hw, f, lam, seed=3)[..., None], 3, 2)
    network_lam = -0.15  # a network reading a third of the truth
    # Through the public name, as users call it.
    result = jaxcal.fuse_with_lines(image, f, 0.5 - 0.5 / hw[1], 0.5 - 0.5 / hw[0], network_lam)
    assert result["n_curves"] >= 10
    assert result["lines_lam"] == pytest.approx(lam, rel=0.1)
    expected, weight = fusion.fuse_lam(network_lam, result["lines_lam"], result["n_curves"])
    assert (result["lam"], result["weight"]) == (expected, weight)
    assert abs(result["lam"] - lam) < abs(network_lam - lam)


def test_a_view_without_curves_keeps_the_network():
    flat = np.full((120, 360, 3), 128, np.uint8)
    result = fusion.fuse_with_lines(flat, 0.8, 0.5, 0.5, -0.3)
    assert result == {
        "f": 0.8,
        "lam": -0.3,
        "network_f": 0.8,
        "network_lam": -0.3,
        "vanishing_f": None,
        "lines_lam": None,
        "n_curves": 0,
        "weight": 0.0,
    }


def _pair(angles, support, f=1.0):
    return {"f": f, "angles_deg": list(angles), "support": support}


def test_vanishing_pairs_are_trusted_inside_the_angles_with_support():
    low, high = fusion.VANISHING_ANGLES_DEG
    support = fusion.VANISHING_MIN_SUPPORT
    inside = _pair((low + 1, high - 1), support, f=0.7)
    assert fusion.trusted_vanishing_focal([inside]) is inside
    for pair in (
        _pair((low - 1, high - 1), 10 * support),  # one point near the centre
        _pair((low + 1, high + 1), 10 * support),  # one near infinity
        _pair((low + 1, high - 1), 0.9 * support),  # too few lines behind it
    ):
        assert fusion.trusted_vanishing_focal([pair]) is None
    stronger = _pair((60, 70), 3 * support, f=0.9)
    assert fusion.trusted_vanishing_focal([inside, stronger, _pair((10, 89), 9.0)]) is stronger
    assert fusion.trusted_vanishing_focal([]) is None


def test_a_slanted_view_of_a_box_world_corrects_a_wrong_focal_length():
    # The default camera sees two scene axes 62 and 76 degrees off its optical axis.
    hw, f, lam = (480, 640), 0.8, -0.3
    image = np.repeat(manhattan_image(hw, f, lam)[..., None], 3, 2)
    centre = (0.5 - 0.5 / hw[1], 0.5 - 0.5 / hw[0])
    network_f, network_lam = 1.5, -0.3 * (1.5 / 0.8) ** 2  # f 88 % long, lam / f^2 exact
    result = fusion.fuse_with_lines(image, network_f, *centre, network_lam)
    assert result["vanishing_f"] == pytest.approx(f, rel=0.05)
    assert result["f"] == result["vanishing_f"] and result["network_f"] == network_f
    assert result["network_lam"] == network_lam
    assert result["lam"] == pytest.approx(lam, rel=0.1)  # carried to the new f, then fused


def test_a_view_along_a_scene_axis_keeps_the_network_focal_length():
    # Looking along one axis: its point at the centre, the others at infinity.
    hw, f, lam = (480, 640), 0.8, -0.3
    image = np.repeat(manhattan_image(hw, f, lam, angles=(0.03, -0.02, 0.0))[..., None], 3, 2)
    result = fusion.fuse_with_lines(image, 0.9, 0.5, 0.5, -0.35)
    assert result["vanishing_f"] is None
    assert result["f"] == 0.9 and result["network_f"] == 0.9


def test_log_errors_count_a_wrong_sign_as_infinite():
    errors = fusion_experiment.log_errors([-0.2, 0.1, -0.4, 0.0], [-0.4, -0.4, -0.4, -0.4])
    assert errors[0] == pytest.approx(math.log(2))
    assert np.isinf(errors[1]) and errors[2] == 0.0 and np.isinf(errors[3])


def test_non_increasing_fit_pools_violators_by_hand():
    fitted = fusion_experiment.non_increasing([2.0, 0.4, 0.3, 0.2, 0.35, 0.3], [1, 1, 1, 2, 1, 1])
    # (0.2 x2, 0.35) pool to 0.25, which is below 0.3 still; then (0.25 x3, 0.3) to 0.2625.
    assert fitted == pytest.approx([2.0, 0.4, 0.3, 0.2625, 0.2625, 0.2625])
    assert fusion_experiment.non_increasing([3.0, 2.0, 1.0], [1, 1, 1]).tolist() == [3, 2, 1]


def test_spread_table_bins_by_curves_and_caps_failures():
    n = np.array([1.0, 2, 3, 10, 11, 12, 20, 21, 22])
    errors = np.array([np.inf, np.inf, 0.1, 0.5, 0.4, 0.6, 0.3, 0.7, 0.2])
    law = fusion_experiment.spread_table(n, errors, bins=3)
    assert [row["views"] for row in law["bins"]] == [3, 3, 3]
    assert [row["n_curves_mean"] for row in law["bins"]] == [2.0, 11.0, 21.0]
    assert np.isinf(law["bins"][0]["median_log_error"])
    assert law["table"] == [(2.0, fusion_experiment.FAILED_SPREAD), (11.0, 0.5), (21.0, 0.3)]
    with pytest.raises(ValueError, match="need at least two"):
        fusion_experiment.spread_table(n[:1], errors[:1], bins=3)


def test_spread_experiment_end_to_end_on_line_images(tmp_path):
    from test_inference import write_tiny_checkpoint

    from experiments.calibration.data import TestSet

    hw, f = (120, 360), 0.8
    lams = [-0.1, -0.2, -0.3, -0.4, -0.5, -0.6]
    images = np.stack(
        [np.repeat(line_image(hw, f, lam, seed=i)[..., None], 3, 2) for i, lam in enumerate(lams)]
    )
    labels = np.array([[f, 0.5, 0.5, lam] for lam in lams])
    test_set = TestSet("lines", images, labels, {"kind": "test"})
    predictor = jaxcal.load_predictor(write_tiny_checkpoint(tmp_path / "tiny.safetensors"))
    results = fusion_experiment.run(predictor, test_set, bins=2)
    views = results["views"]
    assert results["test_set"]["views"] == len(lams)
    np.testing.assert_array_equal(views["true_lam"], lams)
    expected = fusion_experiment.log_errors(views["network_lam"], lams)
    np.testing.assert_allclose(views["network_log_error"], expected)
    assert results["network_spread"] == pytest.approx(np.median(expected))
    assert [row["views"] for row in results["lines_law"]["bins"]] == [3, 3]
    assert "jaxcal.calibration.fusion table" in fusion_experiment.markdown(results)

    # The measured spreads travel in the model file to the predictor and weigh its fusion.
    model_file = tmp_path / "tiny.safetensors"
    assert predictor.fusion_spreads["network"] == fusion.NETWORK_LOG_SPREAD
    fusion_experiment.write_spreads(str(model_file), results)
    measured = jaxcal.load_predictor(model_file)
    assert measured.fusion_spreads["network"] == pytest.approx(results["network_spread"], abs=5e-4)
    table = measured.fusion_spreads["lines"]
    assert [n for n, _ in table] == pytest.approx(
        [n for n, _ in results["lines_law"]["table"]], abs=0.05
    )
    from jaxcal.calibration.pipeline import fused_record

    record = {"f": f, "cx": 0.5, "cy": 0.5, "lam": -0.3}
    record = {**record, "path": "x", "width": hw[1], "height": hw[0], "K": [[1, 0, 0]] * 3}
    own = fused_record(images[2], record, spreads={"network": 5.0, "lines": table})
    default = fused_record(images[2], record)
    assert own["fusion"]["weight"] > default["fusion"]["weight"]  # an unsure network: lines win


def test_a_network_spread_weighs_the_lines_by_the_image():
    from jaxcal.calibration.fusion import NETWORK_LOG_SPREAD, lines_weight, network_log_spread

    # The Laplace scale's median absolute error, relative to lam.
    assert network_log_spread(-0.4, 0.1) == pytest.approx(0.1 * math.log(2) / 0.4)
    assert network_log_spread(-0.4, None) == NETWORK_LOG_SPREAD
    assert network_log_spread(0.0, 0.1) == NETWORK_LOG_SPREAD
    assert network_log_spread(-0.4, 100.0) == 3.0
    # An unsure network leaves more to the lines than a sure one.
    unsure = lines_weight(20, network_spread=network_log_spread(-0.4, 0.4))
    sure = lines_weight(20, network_spread=network_log_spread(-0.4, 0.02))
    assert unsure > 0.8 > 0.2 > sure


def _fused(lam, network_lam, lines_lam, n_curves):
    fusion = {"network_lam": network_lam, "lines_lam": lines_lam, "n_curves": n_curves}
    return {"lam": lam, "fusion": fusion}


def test_evidence_warnings_name_each_disagreement_and_are_silent_otherwise():
    from jaxcal.calibration.fusion import evidence_warnings

    assert evidence_warnings(_fused(-0.4, -0.45, -0.35, 60)) == []
    (against,) = evidence_warnings(_fused(-0.4, -0.4, 0.2, 95))
    assert "95 straight curves" in against and "network's kept" in against
    (thin,) = evidence_warnings(_fused(-0.71, -0.71, None, 7))
    assert "only 7 straight curves" in thin
    (outside,) = evidence_warnings(_fused(-1.3, -1.3, -1.3, 40))
    assert "outside the network's trained range" in outside


def test_a_record_with_warnings_is_a_valid_document():
    from jaxcal.calibration import calibrate, export, pipeline

    record = {
        "path": "a.png",
        **export.calibration_record((120, 360), f=0.6, cx=0.5, cy=0.5, lam=-0.71),
        "fusion": {
            "network_f": 0.6, "vanishing_f": None, "network_lam": -0.71, "lines_lam": None,
            "n_curves": 7, "weight": 0.0,
        },
    }  # fmt: skip
    record = pipeline.with_warnings(record)
    document = export.calibration_document([record], checkpoint="x", method="fused")
    assert document["images"][0]["warnings"]
    assert calibrate.warning_lines([record], None)[0].startswith("warning: a.png: lam -0.710")
