"""``jaxcal.Calibration`` and ``jaxcal.calibrate_images``: the result type's round trips, and the
library's calibrations equal to what ``python -m jaxcal.calibrate`` writes for the same files."""

import json

import cv2
import numpy as np
import pytest

# The command line's fixtures, shared: tests taking ``checkpoint`` shadow the imported name.
# ruff: noqa: F811
from test_calibrate import checkpoint, no_compilation_cache  # noqa: F401
from test_lines import manhattan_image

import jaxcal
from jaxcal.calibration import calibrate


@pytest.fixture(scope="module")
def photo(tmp_path_factory):
    image = np.repeat(manhattan_image((240, 320), 0.7, -0.3)[..., None], 3, 2)
    path = tmp_path_factory.mktemp("photos") / "room.png"
    assert cv2.imwrite(str(path), image)
    return path


def _cli_record(capsys, *argv) -> dict:
    assert calibrate.main([str(a) for a in argv] + ["--json", "-", "--quiet"]) == 0
    out, _ = capsys.readouterr()
    return json.loads(out[out.index("{") :])["images"][0]


def test_a_calibration_survives_its_record_and_json():
    camera = jaxcal.Camera(0.61, 0.49, 0.52, -0.3)
    calibration = jaxcal.Calibration.of_camera(
        camera, (375, 1242), "fused", std={"f": 0.02, "cx": None, "cy": None, "lam": 0.05},
        warnings=("a warning",), source="a.png", provenance={"checkpoint": "m"},
        evidence={"fusion": {"weight": 0.4}},
    )  # fmt: skip
    record = calibration.to_record()
    assert record["path"] == "a.png" and record["fusion"] == {"weight": 0.4}
    again = jaxcal.Calibration.from_record(record, method="fused", provenance={"checkpoint": "m"})
    assert again == calibration
    assert jaxcal.Calibration.from_json(calibration.to_json()) == calibration
    np.testing.assert_allclose(calibration.K, np.asarray(camera.K((375, 1242))), rtol=1e-6)
    np.testing.assert_allclose(record["K"], calibration.K, rtol=1e-6)


def test_an_unknown_focal_length_is_no_camera_and_a_bad_value_is_refused():
    partial = jaxcal.Calibration(None, 0.5, 0.5, None, (100, 200), "lines", source="x.png")
    assert not partial.complete and partial.K is None
    with pytest.raises(ValueError, match="x.png: f is unknown"):
        _ = partial.camera
    with pytest.raises(ValueError, match="cx must be a finite number"):
        jaxcal.Calibration(0.6, float("nan"), 0.5, -0.2, (100, 200), "network")
    with pytest.raises(ValueError, match="image size must be positive"):
        jaxcal.Calibration(0.6, 0.5, 0.5, -0.2, (0, 200), "network")


def test_the_library_and_the_command_line_agree_on_the_plumb_lines(photo, capsys):
    (calibration,) = jaxcal.calibrate_images([photo], method="lines+ovp")
    assert calibration.to_record() == _cli_record(capsys, photo, "--method", "lines+ovp")
    assert calibration.method == "lines+ovp" and calibration.source == str(photo)


def test_the_library_and_the_command_line_agree_on_the_fused_network(photo, checkpoint, capsys):
    image = cv2.cvtColor(cv2.imread(str(photo)), cv2.COLOR_BGR2RGB)
    (from_file,) = jaxcal.calibrate_images([photo], checkpoint=checkpoint)
    (from_array,) = jaxcal.calibrate_images(image[None], checkpoint=checkpoint, names=[str(photo)])
    assert from_file.to_record() == _cli_record(capsys, photo, "--checkpoint", checkpoint)
    assert from_array == from_file
    assert from_file.provenance["checkpoint"] == checkpoint and from_file.method == "fused"


def test_bad_arguments_fail_before_any_work(checkpoint):
    with pytest.raises(ValueError, match="method must be one of"):
        jaxcal.calibrate_images([np.zeros((64, 64, 3), np.uint8)], method="magic")
    with pytest.raises(ValueError, match="image 0"):
        jaxcal.calibrate_images([np.full((64, 64, 3), 300.0)], checkpoint=checkpoint)
