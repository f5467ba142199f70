"""Writing results: JSON-ready values and the output files (shared by the experiments)."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np


def json_ready(value):
    """A JSON-ready copy: arrays and numpy scalars to Python, non-finite floats to ``None`` (a
    failure or an unavailable value; JSON has no infinity)."""
    if isinstance(value, dict):
        return {str(k): json_ready(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def without_home(text: str) -> str:
    """``text`` with the user's home folder written ``~``, so results name no machine's paths."""
    return text.replace(str(Path.home()), "~")


def write_outputs(out: Path, results: dict, table: str) -> None:
    """``results.json`` and ``table.md`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(without_home(table))
    text = json.dumps(json_ready(results), indent=1) + "\n"
    (out / "results.json").write_text(without_home(text))


def publish(out: Path, prog: str, argv: list[str], results: dict, markdown_table) -> dict:
    """``results`` headed by the command line that made them (``prog`` and ``argv``), written to
    ``out`` with ``markdown_table(results)``, which is printed too; returns them."""
    results = {"command": f"{prog} " + " ".join(argv)} | results
    table = markdown_table(results)
    write_outputs(out, results, table)
    print(table, end="")
    return results


def compute_and_publish(
    out: Path, prog: str, argv: list[str], compute: Callable[[], dict], markdown_table
) -> int:
    """An experiment's exit status: ``compute()``'s results published as :func:`publish` does
    (0), or its ``ValueError`` (bad input, a failed run) as one line on stderr (1)."""
    try:
        results = compute()
    except ValueError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    publish(out, prog, argv, results, markdown_table)
    return 0


def experiment_parser(prog: str, description: str, *, out: Path, quick: str, kitti: str):
    """The arguments both experiments take: ``--out``, ``--quick``, ``--checkpoint`` (repeatable)
    and ``--kitti DIR``."""
    import argparse

    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--out", type=Path, default=out, help="output directory")
    parser.add_argument("--quick", action="store_true", help=quick)
    parser.add_argument(
        "--checkpoint",
        action="append",
        default=[],
        metavar="PATH",
        help="a DeepSup or MultiTask checkpoint (workdir or .safetensors); repeat for both",
    )
    parser.add_argument("--kitti", default=None, metavar="DIR", help=kitti)
    return parser
