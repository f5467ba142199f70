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
