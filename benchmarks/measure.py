"""Side-by-side throughput measurement: balanced orders, paired ratios with intervals, raw JSON.

A measurement times several contenders (functions that each do one unit of work of ``items``
images) in rounds. Within a round each contender runs once untimed (its thread pool and caches
warm again after the previous contender's; skipped for calls of 2 s and more), then as many
calls as make about ``timing_seconds``, timed. The rounds' orders
form a Williams design: every contender takes every position, and follows every other
contender, equally often, so neither the first place nor a particular predecessor's leftover
load falls on one contender more than another.

A ratio of two contenders is estimated from the rounds' paired ratios (both were timed in the
same round, under the same load): the geometric mean with a Student-t interval on the mean of
the log-ratios. Rounds are added one full design at a time until every ratio asked for is known
to within ``max_half_width`` (+-10 %) or the round or time budget runs out; a ratio whose
interval is wider than that is reported as inconclusive, never as a figure.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
CONFIDENCE = 0.90
MAX_HALF_WIDTH = 0.10
SETTLE_BELOW_S = 2.0

# Two-sided 90 % Student-t quantiles (0.95 one-sided) by degrees of freedom.
_T95 = {1: 6.314, 2: 2.920, 3: 2.353, 4: 2.132, 5: 2.015, 6: 1.943, 7: 1.895, 8: 1.860,
        9: 1.833, 10: 1.812, 11: 1.796, 12: 1.782, 13: 1.771, 14: 1.761, 15: 1.753, 16: 1.746,
        17: 1.740, 18: 1.734, 19: 1.729, 20: 1.725, 24: 1.711, 30: 1.697, 40: 1.684, 60: 1.671,
        120: 1.658}  # fmt: skip


def t_quantile_95(degrees: int) -> float:
    """The 0.95 quantile of Student's t with ``degrees`` degrees of freedom (table, rounded
    down to the nearest tabulated degree: conservative)."""
    if degrees < 1:
        raise ValueError(f"an interval needs at least two rounds, got {degrees + 1}")
    return _T95[max(d for d in _T95 if d <= degrees)] if degrees <= 120 else 1.645


def williams_orders(n: int) -> list[list[int]]:
    """A Williams design for ``n`` contenders: rows of ``range(n)`` in which each contender
    takes each position equally often and directly follows each other contender equally often
    (``n`` rows for an even ``n``, ``2 n`` for an odd one; ``[[0]]`` for one)."""
    if n == 1:
        return [[0]]
    first, low, high = [0], 1, n - 1
    while len(first) < n:
        first.append(low)
        low += 1
        if len(first) < n:
            first.append(high)
            high -= 1
    rows = [[(c + shift) % n for c in first] for shift in range(n)]
    return rows if n % 2 == 0 else rows + [row[::-1] for row in rows]


@dataclasses.dataclass(frozen=True)
class Ratio:
    """``numerator`` / ``denominator`` throughput: geometric mean of the paired rounds' ratios and
    its ``CONFIDENCE`` interval."""

    numerator: str
    denominator: str
    value: float
    low: float
    high: float
    rounds: int

    @property
    def half_width(self) -> float:
        """The interval's larger relative distance from the value."""
        return max(self.high / self.value - 1.0, 1.0 - self.low / self.value)

    @property
    def conclusive(self) -> bool:
        return self.half_width <= MAX_HALF_WIDTH

    def to_record(self) -> dict:
        """The ratio as a record writes it: its fields and whether it is conclusive."""
        return dataclasses.asdict(self) | {"conclusive": self.conclusive}

    @classmethod
    def from_record(cls, record: dict) -> Ratio:
        return cls(**{k: v for k, v in record.items() if k != "conclusive"})

    def text(self) -> str:
        if not self.conclusive:
            return f"inconclusive (+-{100 * self.half_width:.0f} %)"
        return f"{self.value:.2f}x [{self.low:.2f}, {self.high:.2f}]"


def paired_ratio(samples: dict, numerator: str, denominator: str) -> Ratio:
    """The :class:`Ratio` of two contenders' per-round throughputs (``samples[name]`` lists of
    images/s, one per round, the rounds aligned)."""
    logs = [math.log(a / b) for a, b in zip(samples[numerator], samples[denominator], strict=True)]
    mean = statistics.fmean(logs)
    spread = t_quantile_95(len(logs) - 1) * statistics.stdev(logs) / math.sqrt(len(logs))
    return Ratio(
        numerator, denominator, math.exp(mean), math.exp(mean - spread), math.exp(mean + spread),
        len(logs),
    )  # fmt: skip


def _time_calls(fn: Callable[[], None], calls: int) -> float:
    started = time.perf_counter()
    for _ in range(calls):
        fn()
    return time.perf_counter() - started


def calls_per_timing(fn: Callable[[], None], seconds: float) -> tuple[int, float]:
    """How many calls of ``fn`` make a timing of about ``seconds`` (at least one), and one warm
    call's seconds."""
    single = _time_calls(fn, 1)
    return max(1, round(seconds / max(single, 1e-6))), single


def measure(
    contenders: dict[str, Callable[[], None]],
    items: int,
    *,
    ratios: Callable[[dict], list[tuple[str, str]]],
    min_rounds: int = 6,
    max_rounds: int = 24,
    max_seconds: float = 600.0,
    timing_seconds: float = 1.5,
) -> dict:
    """Time ``contenders`` (each call does ``items`` images) in balanced rounds until every
    ratio ``ratios(samples)`` names (pairs of contender names, chosen from the samples so far,
    such as against the fastest peer) is conclusive, or the budget runs out.

    Returns the raw record: each contender's images/s per round, the orders, the calls per
    timing, the load average before each round, and the ratios (``Ratio`` fields)."""
    names = list(contenders)
    for fn in contenders.values():  # compile, allocate, settle the thread pools
        fn()
    calls, single = {}, {}
    for name, fn in contenders.items():
        calls[name], single[name] = calls_per_timing(fn, timing_seconds)
    # A call this long is its own warm-up: the untimed call before each timing is skipped.
    settle = {name: single[name] < SETTLE_BELOW_S for name in names}
    samples = {name: [] for name in names}
    orders, load = [], []
    design = williams_orders(len(names))
    started = time.perf_counter()
    while True:
        for row in design:
            order = [names[i] for i in row]
            orders.append(order)
            load.append(os.getloadavg()[0])
            for name in order:
                if settle[name]:
                    contenders[name]()
                seconds = _time_calls(contenders[name], calls[name])
                samples[name].append(items * calls[name] / seconds)
        rounds = len(orders)
        if rounds < max(min_rounds, 2):
            continue
        found = [paired_ratio(samples, a, b) for a, b in ratios(samples)]
        out_of_budget = (
            rounds + len(design) > max_rounds or time.perf_counter() - started > max_seconds
        )
        if all(r.conclusive for r in found) or out_of_budget:
            break
    return {
        "items_per_call": items,
        "calls_per_timing": calls,
        "first_warm_call_s": single,
        "images_per_second": samples,
        "median_images_per_second": {n: statistics.median(v) for n, v in samples.items()},
        "orders": orders,
        "load_average_1min": load,
        "seconds": time.perf_counter() - started,
        "ratios": [r.to_record() for r in found],
    }


def fastest(samples: dict, names) -> str:
    """The contender among ``names`` with the highest median throughput."""
    return max(names, key=lambda n: statistics.median(samples[n]))


def environment() -> dict:
    """The machine and the libraries a measurement ran on."""
    record = {
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "machine": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "load_average": os.getloadavg(),
    }
    for module in ("jax", "jaxlib", "torch", "cv2", "numpy"):
        try:
            record[module] = __import__(module).__version__
        except ImportError:
            record[module] = None
    return record


def write_record(bench: str, label: str, record: dict) -> Path:
    """``benchmarks/results/BENCH/LABEL.json``: the raw record of one run."""
    path = RESULTS / bench / f"{label}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=1, default=str) + "\n")
    return path
