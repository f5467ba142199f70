"""jaxcal's DeepSup against PyTorch at its best, training and inference, over the shapes users run.

A cell is a network and input (``64x192`` at width 16, the shipped model; ``64x192``,
``128x384`` and ``320x960`` at width 64, ResNet-34 proper), a batch (1, 8, 16, 40) and a job:

- ``train``: one step — forward with batch statistics, the four L1 losses, backward, one Adam
  update — on ready images (the on-device synthesis is excluded from both sides). Contenders:
  ``jaxcal`` (``jaxcal.nn.models.DeepSup`` through a donated jit step with jaxcal's compiler
  options, as :mod:`jaxcal.training.train` runs it), ``pytorch-eager`` (oneDNN kernels,
  ``channels_last``)
  and ``pytorch-compile`` (``torch.compile`` of the same module, inductor's C++ backend).
- ``inference``: forward with running statistics, no gradients. Contenders: ``jaxcal`` (kernels
  transformed once beforehand, as :class:`jaxcal.calibration.inference.Predictor` does at load),
  ``pytorch-eager`` (``inference_mode``), ``pytorch-frozen`` (``torch.jit.trace``, ``freeze``,
  ``optimize_for_inference``: oneDNN prepacking) and ``pytorch-compile``.

PyTorch's network is :func:`bench_train.torch_model` (torchvision's ResNet-34 layout and the same
heads), every contender gets both CPU threads, float32 throughout. Each cell runs in a fresh
process, its contenders timed side by side by :func:`measure.measure` (balanced orders, paired
ratios, 90 % intervals, inconclusive beyond +-10 %); the figure is jaxcal's ratio to the fastest
PyTorch contender of the cell. A contender that fails to build or run is recorded with its
error, not dropped silently. Raw records: ``benchmarks/results/sweep/LABEL/CELL.json``;
``--summarize LABEL`` writes their table to ``benchmarks/results/sweep/LABEL/summary.md``, after
the hand-written ``notes.md`` of that folder (how its cells were run) where there is one.

    python benchmarks/bench_sweep.py --label 2026-12-25            # every cell, in turn
    python benchmarks/bench_sweep.py --cell 128x384 16 train       # one cell
    python benchmarks/bench_sweep.py --summarize 2026-12-25
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import measure  # noqa: E402

NETWORKS = {  # name: (input height and width, base width)
    "64x192-w16": ((64, 192), 16),
    "64x192": ((64, 192), 64),
    "128x384": ((128, 384), 64),
    "320x960": ((320, 960), 64),
}
BATCHES = (1, 8, 16, 40)
JOBS = ("train", "inference")
PEERS = {
    "train": ("pytorch-eager", "pytorch-compile"),
    "inference": ("pytorch-eager", "pytorch-frozen", "pytorch-compile"),
}
# The cells the targets name first, then the rest; the largest last.
ORDER = (
    [("64x192-w16", b, "inference") for b in BATCHES]
    + [(n, b, j) for n in ("128x384", "320x960") for j in JOBS for b in BATCHES if b < 40]
    + [("64x192-w16", b, "train") for b in BATCHES]
    + [("64x192", b, j) for j in JOBS for b in BATCHES]
    + [(n, 40, j) for n in ("128x384", "320x960") for j in JOBS]
)


def cell_name(network: str, batch: int, job: str) -> str:
    return f"{network}-b{batch}-{job}"


# ---- contenders ----------------------------------------------------------------------------------


def jaxcal_contender(hw, width, batch, job):
    import bench_train
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    images = jnp.asarray(rng.uniform(size=(batch, *hw, 3)).astype(np.float32))
    label_array = bench_train.random_labels(rng, batch)
    labels = {n: jnp.asarray(label_array[:, i]) for i, n in enumerate(bench_train.NAMES)}
    train_step, infer, state = bench_train.jax_programs(
        hw, batch, bench_train.JAX_VARIANTS["jaxcal"], width=width
    )
    holder = [state]

    def train():
        holder[0] = train_step(holder[0], images, labels)
        jax.block_until_ready(holder[0][0])

    def inference():
        jax.block_until_ready(infer(holder[0], images))

    return train if job == "train" else inference


def pytorch_contender(name, hw, width, batch, job):
    import bench_train
    import torch

    torch.manual_seed(0)
    model = bench_train.torch_model(torch, width)
    rng = np.random.default_rng(0)
    images = torch.from_numpy(rng.uniform(size=(batch, 3, *hw)).astype(np.float32))
    images = images.contiguous(memory_format=torch.channels_last)
    labels = torch.from_numpy(bench_train.random_labels(rng, batch))
    widths = torch.tensor([0.1, 0.1, 1.2, 1.0])
    if job == "train":
        forward = torch.compile(model) if name == "pytorch-compile" else model
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
        model.train()

        def train():
            optimizer.zero_grad(set_to_none=True)
            loss = ((forward(images) - labels).abs() / widths).mean(0).sum()
            loss.backward()
            optimizer.step()

        return train
    model.eval()
    if name == "pytorch-frozen":
        with torch.no_grad():
            forward = torch.jit.optimize_for_inference(
                torch.jit.freeze(torch.jit.trace(model, images))
            )
    elif name == "pytorch-compile":
        forward = torch.compile(model)
    else:
        forward = model

    def inference():
        with torch.inference_mode():
            forward(images)

    return inference


def build_contenders(network, batch, job):
    """``(callables by name, build record by name)``: a contender that fails to build or to run
    once is left out of the timing, its error and traceback's last line recorded."""
    import torch

    torch.set_num_threads(os.cpu_count() or 1)
    hw, width = NETWORKS[network]
    contenders, built = {}, {}
    for name in ("jaxcal", *PEERS[job]):
        started = time.perf_counter()
        try:
            if name == "jaxcal":
                fn = jaxcal_contender(hw, width, batch, job)
            else:
                fn = pytorch_contender(name, hw, width, batch, job)
            fn()  # compiles, traces, allocates
        except Exception as error:  # noqa: BLE001 - a peer's failure is a result to report
            last = traceback.format_exc().strip().splitlines()[-1]
            built[name] = {"failed": f"{type(error).__name__}: {error}"[:500], "last": last}
            continue
        contenders[name] = fn
        built[name] = {"first_call_s": time.perf_counter() - started}
    return contenders, built


def against_fastest_peer(job):
    def ratios(samples):
        peers = [p for p in PEERS[job] if p in samples]
        return [("jaxcal", measure.fastest(samples, peers))] if peers else []

    return ratios


def run_cell(network, batch, job, label, max_seconds) -> Path:
    from jaxcal import allocator

    allocator.tune()  # the heap jaxcal's own commands run with (jaxcal.allocator)
    contenders, built = build_contenders(network, batch, job)
    record = {"cell": {"network": network, "batch": batch, "job": job}}
    record["environment"] = measure.environment()
    record["contenders"] = built
    if "jaxcal" in contenders and len(contenders) > 1:
        record |= measure.measure(
            contenders, batch, ratios=against_fastest_peer(job), max_seconds=max_seconds
        )
    return measure.write_record(f"sweep/{label}", cell_name(network, batch, job), record)


# ---- the sweep -----------------------------------------------------------------------------------


def run_all(label, cells, max_seconds, timeout_s):
    for network, batch, job in cells:
        name = cell_name(network, batch, job)
        path = measure.RESULTS / "sweep" / label / f"{name}.json"
        if path.exists():
            print(f"{name}: done before", flush=True)
            continue
        command = [sys.executable, __file__, "--cell", network, str(batch), job, "--label", label,
                   "--max-seconds", str(max_seconds)]  # fmt: skip
        started = time.perf_counter()
        try:
            done = subprocess.run(command, timeout=timeout_s, capture_output=True, text=True)
            failure = None if done.returncode == 0 else done.stderr.strip().splitlines()[-1:]
        except subprocess.TimeoutExpired:
            failure = [f"did not finish in {timeout_s} s"]
        if failure is not None:
            record = {"cell": {"network": network, "batch": batch, "job": job},
                      "environment": measure.environment(), "failed": failure}  # fmt: skip
            measure.write_record(f"sweep/{label}", name, record)
        print(f"{name}: {time.perf_counter() - started:.0f} s {failure or ''}", flush=True)


def summary_rows(label):
    rows = []
    for network, batch, job in ORDER:
        path = measure.RESULTS / "sweep" / label / f"{cell_name(network, batch, job)}.json"
        if not path.exists():
            rows.append((network, batch, job, "not measured", "", "", ""))
            continue
        record = json.loads(path.read_text())
        if "failed" in record or not record.get("ratios"):
            reason = record.get("failed") or record.get("contenders", {}).get("jaxcal", {})
            rows.append((network, batch, job, f"failed: {reason}", "", "", ""))
            continue
        ratio = measure.Ratio.from_record(record["ratios"][0])
        medians = record["median_images_per_second"]
        failed = [n for n, b in record["contenders"].items() if "failed" in b]
        load = record["load_average_1min"]
        notes = f"{min(load):.1f}-{max(load):.1f}"
        notes += f"; failed: {', '.join(failed)}" if failed else ""
        speeds = f"{medians['jaxcal']:.1f} / {medians[ratio.denominator]:.1f}"
        rows.append((network, batch, job, ratio.text(), f"{speeds} ({ratio.denominator})",
                     f"{ratio.rounds}", notes))  # fmt: skip
    return rows


def write_summary(label) -> Path:
    """``summary.md`` of a sweep: its title, the hand-written ``notes.md`` beside the records
    (how the cells were run) where there is one, and the table of every cell."""
    header = ("network", "batch", "job", "jaxcal / fastest PyTorch (90 %)",
              "img/s jaxcal / peer", "rounds", "load; notes")  # fmt: skip
    notes = measure.RESULTS / "sweep" / label / "notes.md"
    lines = [f"# Sweep {label}", ""]
    if notes.exists():
        lines += [notes.read_text().strip(), ""]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in summary_rows(label)]
    path = measure.RESULTS / "sweep" / label / "summary.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--label", default=time.strftime("%Y-%m-%d"))
    parser.add_argument("--cell", nargs=3, metavar=("NETWORK", "BATCH", "JOB"))
    parser.add_argument("--max-seconds", type=float, default=300.0, help="timing budget per cell")
    parser.add_argument("--timeout", type=float, default=1800.0, help="a cell's process limit")
    parser.add_argument("--summarize", metavar="LABEL")
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.summarize:
        print(write_summary(args.summarize).read_text())
        return 0
    if args.cell:
        network, batch, job = args.cell
        if network not in NETWORKS or job not in JOBS:
            raise SystemExit(f"unknown cell {args.cell}: networks {list(NETWORKS)}, jobs {JOBS}")
        print(run_cell(network, int(batch), job, args.label, args.max_seconds))
        return 0
    run_all(args.label, ORDER, args.max_seconds, args.timeout)
    print(write_summary(args.label).read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
