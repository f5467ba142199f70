"""``benchmarks/measure.py``: the balanced design and the paired-ratio interval."""

import collections
import itertools
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import measure  # noqa: E402


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 6])
def test_williams_orders_balance_positions_and_predecessors(n):
    rows = measure.williams_orders(n)
    assert all(sorted(row) == list(range(n)) for row in rows)
    positions = collections.Counter((c, p) for row in rows for p, c in enumerate(row))
    assert len(set(positions.values())) == 1 and len(positions) == n * n
    follows = collections.Counter((a, b) for row in rows for a, b in itertools.pairwise(row))
    if n > 1:
        assert len(follows) == n * (n - 1) and len(set(follows.values())) == 1


def test_paired_ratio_matches_a_direct_t_interval():
    rng = np.random.default_rng(0)
    load = rng.uniform(0.5, 1.0, 12)  # the shared load cancels in the paired ratio
    noise = np.exp(rng.normal(0, 0.03, 12))
    samples = {"a": list(2.0 * load * noise), "b": list(load)}
    ratio = measure.paired_ratio(samples, "a", "b")
    logs = np.log(2.0 * noise)
    half = 1.796 * logs.std(ddof=1) / math.sqrt(12)  # t(0.95, 11)
    assert ratio.value == pytest.approx(math.exp(logs.mean()))
    assert ratio.low == pytest.approx(math.exp(logs.mean() - half))
    assert ratio.high == pytest.approx(math.exp(logs.mean() + half))
    assert ratio.conclusive and ratio.text().startswith(f"{ratio.value:.2f}x [")


def test_a_wide_interval_is_reported_inconclusive():
    samples = {"a": [1.0, 2.0, 1.0, 2.0], "b": [1.0, 1.0, 1.0, 1.0]}
    ratio = measure.paired_ratio(samples, "a", "b")
    assert not ratio.conclusive and ratio.text().startswith("inconclusive (+-")


def test_measure_runs_each_contender_in_every_round():
    counts = collections.Counter()

    def contender(name):
        return lambda: counts.update([name])

    record = measure.measure(
        {"x": contender("x"), "y": contender("y")}, 4,
        ratios=lambda samples: [("x", "y")], min_rounds=4, max_rounds=4, timing_seconds=0.0,
    )  # fmt: skip
    assert [len(v) for v in record["images_per_second"].values()] == [4, 4]
    assert sorted(map(tuple, record["orders"])) == [("x", "y"), ("x", "y"), ("y", "x"), ("y", "x")]
    assert counts["x"] == counts["y"] == 2 + 4 * 2  # warm-up and calibration, then untimed+timed


def test_the_cold_start_child_times_every_step_of_the_command(capsys):
    # bench_calibrate's child does what `python -m jaxcal.calibrate` does, step by step: it
    # must keep up with the command's modules (it broke once when read_image moved).
    import json

    import bench_calibrate

    root = Path(__file__).resolve().parents[1]
    bench_calibrate.child(str(root / "jaxcal" / "assets" / "example_drive.jpg"))
    times = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    steps = ("import_calibrate_s", "load_predictor_s", "read_image_s", "first_prediction_s",
             "second_prediction_s", "fusion_s")  # fmt: skip
    assert all(times[step] >= 0 for step in steps), times
