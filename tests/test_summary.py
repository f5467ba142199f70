"""experiments.summary: the README's results table from results files."""

import json

import numpy as np
import pytest

from experiments import summary


def _results(folder, f_pred, f_true, lam_true):
    labels = [[f, 0.5, 0.5, lam] for f, lam in zip(f_true, lam_true, strict=True)]
    method = {
        "available": True,
        "summary": {"f": {"p50": 0.1}, "lam": {"p50": 0.2, "n": 3, "undefined": 0},
                    "lam_abs": {"p50": 0.05}},
        "predictions": [[f, 0.5, 0.5, -0.3] for f in f_pred],
    }  # fmt: skip
    document = {"test_sets": {"photos": {"labels": labels, "methods": {"deepsup": method}}}}
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps(document))


def test_table_reads_each_set_and_correlates_f(tmp_path):
    _results(tmp_path / "road" / "shipped", [0.8, 1.0, 1.2], [0.7, 1.0, 1.3], [-0.1, -0.2, -0.3])
    _results(tmp_path / "room" / "shipped", [1.0, 1.0, 1.1], [0.7, 1.0, 1.3], [0.0, 0.0, 0.0])
    lines = summary.table(tmp_path, "shipped").splitlines()
    assert lines[2].startswith("| road | 3 | 0.100 / 0.200 | - | - | - |")
    expected = np.corrcoef([0.8, 1.0, 1.2], [0.7, 1.0, 1.3])[0, 1]
    assert lines[2].endswith(f"| {expected:+.2f} |")
    # Every true lam 0: the relative lam error is undefined, the absolute one is shown.
    room = json.loads((tmp_path / "room" / "shipped" / "results.json").read_text())
    room["test_sets"]["photos"]["methods"]["deepsup"]["summary"]["lam"]["undefined"] = 3
    (tmp_path / "room" / "shipped" / "results.json").write_text(json.dumps(room))
    assert "0.100 / 0.050 abs" in summary.table(tmp_path, "shipped").splitlines()[3]


def test_write_replaces_only_between_the_markers(tmp_path):
    page = tmp_path / "README.md"
    page.write_text(f"top\n{summary.BEGIN}\nold\n{summary.END}\nbottom\n")
    _results(tmp_path / "r" / "m" / "road", [1.0], [1.0], [-0.1])
    assert summary.main([str(tmp_path / "r" / "m"), "--model", "road", "--write", str(page)]) == 0
    text = page.read_text()
    assert text.startswith("top\n") and text.endswith("bottom\n") and "old" not in text
    page.write_text("no markers")
    with pytest.raises(SystemExit, match="markers"):
        summary.main([str(tmp_path / "r" / "m"), "--model", "road", "--write", str(page)])


def test_a_method_without_a_median_reads_fail(tmp_path):
    # Most images without an estimate (the hand-crafted baseline on a view with no lines): the
    # median is null in results.json and the cell says "fail", not a number or a dash.
    _results(tmp_path / "road" / "shipped", [0.8, 1.0, 1.2], [0.7, 1.0, 1.3], [-0.1, -0.2, -0.3])
    path = tmp_path / "road" / "shipped" / "results.json"
    document = json.loads(path.read_text())
    failed = {"available": True, "summary": {"f": {"p50": None}, "lam": {"p50": None, "n": 3}}}
    document["test_sets"]["photos"]["methods"]["handcrafted"] = failed
    path.write_text(json.dumps(document))
    assert "| 0.100 / 0.200 | fail / fail | - | - |" in summary.table(tmp_path, "shipped")
