"""The README's Python snippet runs as written, from the repository root."""

import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), re.DOTALL)


def test_the_readme_python_snippet_runs_as_written(monkeypatch):
    (snippet,) = _python_blocks()
    monkeypatch.chdir(ROOT)
    names: dict = {}
    exec(compile(snippet, "README.md", "exec"), names)
    assert names["images"].shape == (1, 320, 960, 3)
    f = float(np.asarray(names["estimates"].f)[0])
    assert 0.3 < f < 1.5
    assert names["K_cv"].shape == (3, 3)
    result = names["result"]
    assert result.method == "fused" and result.hw == (375, 1242) and 0.3 < result.f < 1.5


def test_the_readme_orbslam3_example_asks_for_the_orbslam3_format():
    text = (ROOT / "README.md").read_text()
    for line in re.findall(
        r"^python -m jaxcal\.calibrate .*--export orbslam\d\.yaml.*$", text, re.M
    ):
        assert re.search(r"--format orbslam\d", line), line


def _commands(module: str) -> list[list[str]]:
    """The README's ``python -m MODULE ...`` lines as argument lists, comments dropped."""
    text = (ROOT / "README.md").read_text()
    lines = re.findall(rf"^python -m {re.escape(module)}(?: (.*?))?(?:\s+#.*)?$", text, re.M)
    return [line.split() for line in lines]


def test_the_readme_training_commands_parse_and_resolve(tmp_path):
    from jaxcal.training import train

    commands = _commands("jaxcal.train")
    assert len(commands) >= 2
    for argv in commands:
        # The configuration each command would train (recipes read, --set applied, checked).
        train.resolve_config(train.parse_args(argv), tmp_path / "run")


def test_the_readme_calibrate_commands_parse():
    from jaxcal.calibration import calibrate

    commands = _commands("jaxcal.calibrate")
    assert len(commands) >= 5
    parser = calibrate.build_parser()
    for argv in commands:
        parser.parse_args(argv)
