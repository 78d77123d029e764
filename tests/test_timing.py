"""hil_core.timing.DeadlineMonitor: budgets, misses, runs, success rate, trip, percentiles, summary."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from pydantic import ValidationError

from hil_core.timing import DeadlineMonitor, TimingConfig


def monitor(**budgets_us: float) -> DeadlineMonitor:
    return DeadlineMonitor(TimingConfig(budgets_us=budgets_us or {"lateness_us": 100.0, "compute_us": 50.0}))


def test_miss_only_when_a_budget_is_exceeded_or_marked():
    m = monitor()
    assert m.cycle(lateness_us=100.0, compute_us=50.0) is False  # at budget is not over it
    assert m.cycle(lateness_us=100.5, compute_us=10.0) is True
    assert m.cycle(lateness_us=1.0, compute_us=51.0) is True
    assert m.cycle(lateness_us=1.0, rtt_us=1e6) is False  # rtt_us has no budget here: recorded only
    assert m.cycle(missed=True) is True  # e.g. no command arrived
    s = m.summary()
    assert s["cycles"] == 5 and s["misses"] == 3 and s["marked_misses"] == 1
    assert s["quantities"]["lateness_us"]["over_budget"] == 1
    assert s["quantities"]["compute_us"]["over_budget"] == 1
    assert s["quantities"]["rtt_us"]["over_budget"] == 0 and s["quantities"]["rtt_us"]["budget"] is None
    assert s["misses_per_million"] == pytest.approx(600_000.0)


def test_consecutive_runs_and_trip():
    m = DeadlineMonitor(TimingConfig(budgets_us={"lateness_us": 100.0}, consecutive_miss_limit_s=0.020))
    period_s = 0.001
    for _ in range(3):
        m.cycle(lateness_us=500.0)
    m.cycle(lateness_us=5.0)
    assert m.consecutive_misses == 0 and m.max_consecutive_misses == 3
    for i in range(20):  # 20 misses = 20 ms: not longer than the limit yet
        m.cycle(lateness_us=500.0)
        assert not m.trip_due(period_s), i
    m.cycle(missed=True)  # the 21st: 21 ms > 20 ms
    assert m.trip_due(period_s)
    assert m.consecutive_misses == 21 and m.max_consecutive_misses == 21
    m.cycle(lateness_us=5.0)
    assert not m.trip_due(period_s) and m.max_consecutive_misses == 21


def test_rolling_success_rate_over_window():
    m = DeadlineMonitor(TimingConfig(budgets_us={"lateness_us": 100.0}, success_window_cycles=100))
    assert m.success_rate == 1.0
    for _ in range(4):
        m.cycle(missed=True)
    assert m.success_rate == 0.0  # only 4 cycles seen, all missed
    for _ in range(96):
        m.cycle(lateness_us=1.0)
    assert m.success_rate == pytest.approx(0.96)
    for _ in range(4):  # the 4 misses fall out of the window
        m.cycle(lateness_us=1.0)
    assert m.success_rate == 1.0
    for _ in range(10):
        m.cycle(lateness_us=1000.0)
    assert m.success_rate == pytest.approx(0.90)
    assert m.summary()["success_rate"] == pytest.approx(0.90)


def test_percentiles_follow_the_recorded_distribution():
    m = monitor()
    for v in range(1, 10_001):  # 1 .. 10000 us, uniform
        m.cycle(lateness_us=float(v))
    q = m.summary()["quantities"]["lateness_us"]
    assert q["count"] == 10_000
    assert q["p50"] == pytest.approx(5000, rel=2e-3)
    assert q["p99"] == pytest.approx(9900, rel=2e-3)
    assert q["p999"] == pytest.approx(9990, rel=2e-3)
    assert q["max"] == 10_000
    assert q["over_budget"] == 10_000 - 100


def test_out_of_range_values_are_clamped_not_fatal():
    m = monitor()
    m.cycle(lateness_us=-3.0)  # clock step backwards: counts as 0 us
    m.cycle(lateness_us=1e12)  # absurd: clamped into the histogram, still a miss
    q = m.summary()["quantities"]["lateness_us"]
    assert q["count"] == 2 and q["over_budget"] == 1 and q["max"] == 1e12


def test_summary_is_json_and_line_is_concise():
    m = DeadlineMonitor()  # default budgets
    for i in range(1000):
        m.cycle(lateness_us=2.0 + i % 7, compute_us=40.0, state_age_us=300.0, rtt_us=150.0,
                missed=(i == 500))
    s = json.loads(json.dumps(m.summary()))
    assert s["cycles"] == 1000 and s["misses"] == 1 and s["misses_per_million"] == 1000.0
    assert set(s["quantities"]) >= {"lateness_us", "compute_us", "state_age_us", "rtt_us"}
    keys = {"count", "p50", "p99", "p999", "max", "budget", "over_budget"}
    assert set(s["quantities"]["compute_us"]) == keys
    line = m.summary_line()
    assert "\n" not in line and len(line) < 400
    assert line.startswith("timing: 1000 cycles, 1 misses (1000 ppm), max run 1, success ")
    assert "compute_us p50 40 p99 40 max 40/500" in line


def test_config_validation():
    for bad in ({"budgets_us": {"lateness": 10.0}}, {"budgets_us": {"lateness_us": 0.0}},
                {"consecutive_miss_limit_s": -1.0}, {"success_window_cycles": 0}, {"budget_us": {}}):
        with pytest.raises(ValidationError):
            TimingConfig(**bad)


def test_recording_a_cycle_is_cheap():
    # The real figure is in bench/bench_loop_jitter.py; this bound is ~20x generous so it only catches
    # an accidental O(n) per cycle (e.g. recomputing percentiles or scanning the window).
    m = DeadlineMonitor()
    for _ in range(2000):
        m.cycle(lateness_us=3.0, compute_us=40.0, state_age_us=200.0, rtt_us=150.0, period_us=1000.0)
    n = 20_000
    t0 = time.perf_counter()
    for _ in range(n):
        m.cycle(lateness_us=3.0, compute_us=40.0, state_age_us=200.0, rtt_us=150.0, period_us=1000.0)
    mean_us = (time.perf_counter() - t0) / n * 1e6
    assert mean_us < 100.0, mean_us


def test_inline_histogram_counting_matches_hdrhistogram_record_value():
    from hdrh.histogram import HdrHistogram

    from hil_core.timing import HIST_HIGHEST_US, _Quantity

    rng = np.random.default_rng(7)
    values = np.concatenate([
        np.arange(0, 5000),  # every value across the first buckets' boundaries (2048, 4096)
        rng.integers(0, HIST_HIGHEST_US + 1, 20_000),
        2 ** np.arange(1, 26), 2 ** np.arange(1, 26) - 1, [HIST_HIGHEST_US],
    ]).astype(int)
    q = _Quantity(None)
    ref = HdrHistogram(1, HIST_HIGHEST_US, 3)
    for v in values:
        q.record(float(v))
        assert ref.record_value(int(v))
    h = q.sync()
    assert list(h.counts) == list(ref.counts)
    assert (h.get_total_count(), h.get_min_value(), h.get_max_value()) == (
        ref.get_total_count(), ref.get_min_value(), ref.get_max_value())
    for p in (50.0, 99.0, 99.9, 100.0):
        assert h.get_value_at_percentile(p) == ref.get_value_at_percentile(p)
