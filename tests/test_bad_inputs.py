"""docs/bad_inputs.md walked through the command line: every row's input gets its message."""

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_inference import write_tiny_checkpoint

from jaxcal.calibration import calibrate

TABLE = Path(__file__).resolve().parents[1] / "docs" / "bad_inputs.md"
HW = (120, 360)


def _rows() -> dict[str, str]:
    """``{case: message}`` of the command-line table."""
    rows = {}
    for line in TABLE.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and re.fullmatch(r"[a-z][a-z-]*", cells[0]) and cells[0] != "case":
            rows[cells[0]] = cells[2].strip("`")
    return rows


def _png(path, hw=HW):
    rng = np.random.default_rng(0)
    assert cv2.imwrite(str(path), rng.integers(0, 255, (*hw, 3), dtype=np.uint8))
    return path.name


def _video(path, frames=20):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, HW[::-1])
    rng = np.random.default_rng(1)
    for _ in range(frames):
        writer.write(rng.integers(0, 255, (*HW, 3), dtype=np.uint8))
    writer.release()


def _cut(path, fraction):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def _setup(case: str) -> list[str]:
    """Make the files of ``case`` in the current folder; its command-line arguments."""
    image = _png(Path("a.png"))
    if case == "missing":
        return ["nothing.png"]
    if case == "empty-folder":
        Path("empty").mkdir()
        Path("empty/notes.txt").write_text("no images")
        return ["empty"]
    if case == "no-match":
        return ["*.jpg"]
    if case == "not-an-image":
        Path("notes.png").write_text("not an image")
        return ["notes.png"]
    if case == "truncated-jpeg":
        ok, data = cv2.imencode(".jpg", cv2.imread(image))
        Path("t.jpg").write_bytes(data.tobytes()[:2048])
        return ["t.jpg"]
    if case == "truncated-png":
        _png(Path("t.png"))
        _cut(Path("t.png"), 0.5)
        return ["t.png"]
    if case == "empty-file":
        Path("empty.jpg").write_bytes(b"")
        return ["empty.jpg"]
    if case == "bad-video":
        Path("broken.mp4").write_bytes(b"\x00" * 1000)
        return ["broken.mp4"]
    if case == "truncated-video":
        _video(Path("cut.avi"))
        _cut(Path("cut.avi"), 0.5)
        return ["cut.avi", "--method", "network"]
    if case == "too-small":
        return [_png(Path("dot.png"), (1, 1))]
    if case == "missing-checkpoint":
        return [image, "--checkpoint", "none"]
    if case == "export-format":
        return [image, "--export", "calib.cfg"]
    if case == "json-into-folder":
        Path("existing_folder").mkdir()
        return [image, "--json", "existing_folder"]
    if case == "json-parent-file":
        return [image, "--json", "a.png/out.json"]
    if case == "undistort-onto-file":
        return [image, "--undistort", "a.png"]
    if case == "export-parent-file":
        return [image, "--export", "a.png/cameras.txt"]
    if case == "alpha":
        return [image, "--alpha", "2", "--undistort", "out"]
    if case == "every":
        return [image, "--every", "0"]
    if case == "focal":
        return [image, "--method", "lines", "--focal", "-1"]
    if case == "sequence-lines":
        return [image, "--sequence-lines"]
    raise AssertionError(f"docs/bad_inputs.md: no test setup for case {case!r}")


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return str(write_tiny_checkpoint(tmp_path_factory.mktemp("model") / "tiny.safetensors"))


def test_the_table_has_rows():
    assert len(_rows()) >= 15


@pytest.mark.parametrize("case", list(_rows()))
def test_each_bad_input_gets_its_documented_message(
    case, tmp_path, monkeypatch, capsys, checkpoint
):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("JAXCAL_COMPILATION_CACHE", "")
    argv = _setup(case)
    if "--checkpoint" not in argv:
        argv += ["--checkpoint", checkpoint]
    try:
        code = calibrate.main(argv)
    except SystemExit as exit_info:  # argparse's errors
        code = exit_info.code
    _, err = capsys.readouterr()
    message = _rows()[case]
    assert code in (1, 2), err
    assert message in err, err
    if code == 1:
        assert len(err.strip().splitlines()) == 1, err
