"""experiments.calibration.sceaux: the source folder is checked file by file before any work."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.calibration import sceaux  # noqa: E402


def test_a_missing_or_altered_photograph_is_named(tmp_path):
    with pytest.raises(ValueError, match=r"100_7100\.JPG: missing"):
        sceaux.read_photographs(tmp_path)
    for name in sceaux.SHA256:
        (tmp_path / name).write_bytes(b"not the photograph")
    with pytest.raises(ValueError, match=r"100_7100\.JPG: sha256 differs"):
        sceaux.read_photographs(tmp_path)
    assert sceaux.main(["--source", str(tmp_path), "--out", str(tmp_path / "out")]) == 2
    assert not (tmp_path / "out").exists()  # nothing written before the check
