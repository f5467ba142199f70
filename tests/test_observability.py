"""``experiments.calibration.observability``: the principal point's visible residual."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.calibration import observability  # noqa: E402


def test_rotation_moves_the_optical_axis_by_the_tangent():
    axis = np.zeros((1, 2))
    np.testing.assert_allclose(
        observability.rotated(axis, 0.1, 0.0), [[np.tan(0.1), 0]], atol=1e-12
    )
    np.testing.assert_allclose(
        observability.rotated(axis, 0.0, 0.2), [[0, -np.tan(0.2)]], atol=1e-12
    )


def test_pixel_rays_follow_the_division_model_by_hand():
    # 4x8 image, f = 1, centred: pixel (0, 0) is at s_d = (-4, -2) / 8; s_u = s_d / (1 + lam r^2).
    rays = observability.pixel_rays((4, 8), 1.0, 0.5, 0.5, -0.5)
    s_d = np.array([-0.5, -0.25])
    np.testing.assert_allclose(rays[0], s_d / (1 - 0.5 * s_d @ s_d))


def test_no_offset_leaves_nothing_and_residuals_scale_with_the_image():
    assert observability.residual_pixels((16, 48), 1.0, -0.5, 0.0)["rms"] < 1e-6
    small = observability.residual_pixels((16, 48), 0.8, -0.9, 0.02)
    large = observability.residual_pixels((32, 96), 0.8, -0.9, 0.02)
    assert small["rms"] > 0.05  # a wide, strongly distorted lens shows its centre
    assert large["rms"] == pytest.approx(2 * small["rms"], rel=0.1)  # pixels scale with the size
    weak = observability.residual_pixels((16, 48), 0.8, -0.2, 0.02)
    assert weak["rms"] < small["rms"]  # less distortion, less to see


def test_cli_writes_the_table(tmp_path, capsys):
    code = observability.main(["--sizes", "16x48", "--offset", "0.02", "--out", str(tmp_path)])
    assert code == 0
    table = (tmp_path / "table.md").read_text()
    assert table.count("\n| 0.8 |") == 3 and "16x48" in table and table == capsys.readouterr().out
    with pytest.raises(SystemExit):
        observability.main(["--offset", "0.7", "--out", str(tmp_path)])
