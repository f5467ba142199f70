"""One results table from the calibration experiment's output folders, for the README and the
model card.

``python -m experiments.summary RESULTS [--model NAME] [--write FILE]`` reads
``RESULTS/<set>/<model>/results.json`` (``python -m experiments.calibration --out``, one folder
per test set and model) and prints, per set, the median relative errors of ``f`` and ``lam``
(``lam``'s absolute error where every true ``lam`` is 0) of the network alone, the hand-crafted
baseline (plumb lines and orthogonal vanishing points), ``calibrate``'s default (the network
fused with the plumb lines) and a constant guess, and the correlation of
the network's ``f`` with the truth. ``--write FILE`` replaces the lines between
``<!-- results:begin -->`` and ``<!-- results:end -->`` of ``FILE`` with the table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
METHODS = (
    ("deepsup", "network"),
    ("handcrafted", "plumb lines + VPs"),
    ("deepsup_fused", "calibrate (fused)"),
    ("constant", "constant"),
)


def _errors(method: dict) -> tuple[float | None, float | None, str]:
    """``(f, lam, lam's kind)`` medians of a method's summary."""
    summary = method.get("summary") or {}
    f = (summary.get("f") or {}).get("p50")
    lam = summary.get("lam") or {}
    if lam.get("p50") is None or lam.get("n", 0) == lam.get("undefined", 0):
        return f, (summary.get("lam_abs") or {}).get("p50"), "abs"
    return f, lam["p50"], "rel"


def focal_correlation(test_set: dict, method: str = "deepsup") -> float | None:
    """Pearson's r of the method's ``f`` and the true ``f`` over the set's images."""
    predictions = (test_set["methods"].get(method) or {}).get("predictions")
    if not predictions:
        return None
    predicted, true = (
        np.asarray(predictions, float)[:, 0],
        np.asarray(test_set["labels"], float)[:, 0],
    )
    if np.std(true) == 0 or np.std(predicted) == 0:
        return None
    return float(np.corrcoef(predicted, true)[0, 1])


def rows(results: Path, model: str) -> list[str]:
    lines = []
    for folder in sorted(p for p in results.iterdir() if (p / model / "results.json").is_file()):
        document = json.loads((folder / model / "results.json").read_text())
        for test_set in document["test_sets"].values():
            cells = []
            for key, _ in METHODS:
                method = test_set["methods"].get(key) or {}
                if not method.get("available", False):
                    cells.append("-")
                    continue
                f, lam, kind = _errors(method)
                # A median is None where most images got no estimate (the hand-crafted
                # baseline without lines or vanishing points): a failure, not a number.
                suffix = " abs" if kind == "abs" else ""
                lam_text = "fail" if lam is None else f"{lam:.3f}{suffix}"
                cells.append(f"{'fail' if f is None else f'{f:.3f}'} / {lam_text}")
            r = focal_correlation(test_set)
            correlation = "-" if r is None else f"{r:+.2f}"
            count = len(test_set["labels"])
            lines.append(f"| {folder.name} | {count} | {' | '.join(cells)} | {correlation} |")
    return lines


def table(results: Path, model: str) -> str:
    header = " | ".join(f"{label}: f / lam" for _, label in METHODS)
    return "\n".join(
        [
            f"| set | images | {header} | r(f) |",
            "| --- | --- | " + " | ".join("---" for _ in METHODS) + " | --- |",
            *rows(results, model),
        ]
    )


def replace_between_markers(text: str, block: str) -> str:
    start, end = text.index(BEGIN), text.index(END)
    return text[: start + len(BEGIN)] + "\n" + block + "\n" + text[end:]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.summary")
    parser.add_argument("results", type=Path)
    parser.add_argument("--model", default="shipped", help="the model folder inside each set's")
    parser.add_argument("--write", type=Path, help="a Markdown file with the two markers")
    args = parser.parse_args(argv)
    block = table(args.results, args.model)
    if args.write:
        text = args.write.read_text()
        if BEGIN not in text or END not in text:
            raise SystemExit(f"error: {args.write}: no {BEGIN} ... {END} markers")
        args.write.write_text(replace_between_markers(text, block))
    print(block)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
