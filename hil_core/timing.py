"""Deadline monitor shared by the controller and the plant emulator.

Per cycle the loop passes named timing quantities in microseconds (no clocks in here: the caller measures),
e.g. `mon.cycle(lateness_us=3.2, compute_us=41.0, state_age_us=120.0)`. Each quantity goes into an HDR
histogram (hdrhistogram, 1 us .. 60 s, 3 significant digits) for p50/p99/p99.9/max. A cycle is a *miss* if
any quantity with a budget exceeds it, or the caller marks it missed (e.g. no command arrived). Like
libfranka's `control_command_success_rate`, a rolling success rate over the last N cycles is kept; like
ros2_control, misses are counted rather than hidden. `trip_due(period_s)` says whether consecutive misses
have lasted longer than the configured limit, which is the daemon's cue for its safe reaction.

Cost: one `cycle()` call with 5 quantities is a few microseconds on the dev VM (see _Quantity for why
it bypasses hdrhistogram's `record_value`); bench/bench_loop_jitter.py measures and reports it.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, field_validator

HIST_LOWEST_US = 1
HIST_HIGHEST_US = 60_000_000  # 60 s: anything longer is clamped (and still exceeds every sane budget)
HIST_SIGNIFICANT_DIGITS = 3

DEFAULT_BUDGETS_US: dict[str, float] = {
    "lateness_us": 500.0,  # wake-up after the tick's deadline
    "compute_us": 500.0,  # control law / plant step, from wake-up to send
    "state_age_us": 1500.0,  # age of the JointState the command is computed from
    "rtt_us": 2000.0,  # state send -> command receive, same host
}


class TimingConfig(BaseModel):
    """Deadline monitor settings (section `timing` of a daemon config)."""

    model_config = ConfigDict(extra="forbid")

    budgets_us: dict[str, float] = Field(
        default_factory=lambda: dict(DEFAULT_BUDGETS_US),
        description="per-quantity budget in us; keys are quantity names ending in '_us'; a cycle whose "
        "quantity exceeds its budget is a miss; quantities without a budget are only recorded",
    )
    consecutive_miss_limit_s: float = Field(
        0.020, ge=0.0, le=10.0, description="trip when consecutive misses last longer than this (s)"
    )
    success_window_cycles: int = Field(
        100, ge=1, le=1_000_000, description="cycles in the rolling success-rate window"
    )

    @field_validator("budgets_us")
    @classmethod
    def _check_budgets(cls, v: dict[str, float]) -> dict[str, float]:
        for name, budget in v.items():
            if not name.endswith("_us"):
                raise ValueError(f"quantity name {name!r} must end in '_us' (values are microseconds)")
            if not (0.0 < budget <= HIST_HIGHEST_US):
                raise ValueError(f"budget for {name!r} must be in (0, {HIST_HIGHEST_US}] us, got {budget}")
        return v


class _Quantity:
    """One named quantity: an HdrHistogram plus budget accounting.

    The hot path increments the histogram's counts array directly, with the bucket arithmetic of
    hdrh's `_counts_index_for` done inline (one call instead of five): `record_value` costs ~0.8 us per
    value, `record` here ~0.4 us including the budget check. `sync()` puts total/min/max into the histogram
    before percentiles are read. tests/test_timing.py checks the counts match `record_value` exactly.
    """

    __slots__ = ("hist", "counts", "budget_us", "_limit_us", "over_budget", "max_us", "min_us", "n",
                 "_mask", "_unit_mag", "_bucket_offset", "_half_mag", "_half_count")

    def __init__(self, budget_us: float | None):
        from hdrh.histogram import HdrHistogram  # here: the config schema needs no hdrh

        h = self.hist = HdrHistogram(HIST_LOWEST_US, HIST_HIGHEST_US, HIST_SIGNIFICANT_DIGITS)
        self.counts = h.counts
        self._mask = h.sub_bucket_mask
        self._unit_mag = h.unit_magnitude
        self._bucket_offset = h.unit_magnitude + h.sub_bucket_half_count_magnitude + 1
        self._half_mag = h.sub_bucket_half_count_magnitude
        self._half_count = h.sub_bucket_half_count
        self.budget_us = budget_us
        self._limit_us = budget_us if budget_us is not None else math.inf
        self.over_budget = 0
        self.max_us = -math.inf  # exact (unbinned) extremes
        self.min_us = math.inf
        self.n = 0

    def record(self, v: float) -> bool:
        """Record value v (us); True if it is over budget."""
        self.n += 1
        if v > self.max_us:
            self.max_us = v
        if v < self.min_us:
            self.min_us = v
        # the histogram holds integer us: round, clamp negatives (early) to 0 and huge values to the top
        iv = int(v + 0.5) if v > 0.0 else 0
        if iv > HIST_HIGHEST_US:
            iv = HIST_HIGHEST_US
        bucket = (iv | self._mask).bit_length() - self._bucket_offset
        sub_bucket = iv >> (bucket + self._unit_mag)
        self.counts[((bucket + 1) << self._half_mag) + sub_bucket - self._half_count] += 1
        if v > self._limit_us:
            self.over_budget += 1
            return True
        return False

    @staticmethod
    def _to_iv(v: float) -> int:
        iv = int(v + 0.5) if v > 0.0 else 0
        return iv if iv <= HIST_HIGHEST_US else HIST_HIGHEST_US

    def sync(self):
        h = self.hist
        h.total_count = self.n
        if self.n:
            h.min_value = self._to_iv(self.min_us)
            h.max_value = self._to_iv(self.max_us)
        return h


class DeadlineMonitor:
    """Per-cycle deadline accounting. Single-threaded: call from the loop thread only."""

    def __init__(self, cfg: TimingConfig | None = None):
        self.cfg = cfg or TimingConfig()
        self._q: dict[str, _Quantity] = {name: _Quantity(b) for name, b in self.cfg.budgets_us.items()}
        self.cycles = 0
        self.misses = 0
        self.marked_misses = 0  # misses the caller declared (no command, skipped tick, ...)
        self.consecutive_misses = 0
        self.max_consecutive_misses = 0
        n = self.cfg.success_window_cycles
        self._window = bytearray(n)  # 1 = miss, ring buffer over the last n cycles
        self._window_pos = 0
        self._window_misses = 0
        self._window_fill = 0

    def _quantity(self, name: str) -> _Quantity:
        q = self._q.get(name)
        if q is None:  # first sighting of an unbudgeted quantity
            q = self._q[name] = _Quantity(None)
        return q

    def cycle(self, missed: bool = False, **values_us: float) -> bool:
        """Record one cycle; `missed=True` marks it missed whatever the values. Returns True on a miss."""
        miss = missed
        q_by_name = self._q
        for name, v in values_us.items():
            q = q_by_name.get(name) or self._quantity(name)
            if q.record(v):
                miss = True

        self.cycles += 1
        pos = self._window_pos
        old = self._window[pos]
        new = 1 if miss else 0
        self._window[pos] = new
        self._window_misses += new - old
        self._window_pos = pos + 1 if pos + 1 < len(self._window) else 0
        if self._window_fill < len(self._window):
            self._window_fill += 1

        if miss:
            self.misses += 1
            if missed:
                self.marked_misses += 1
            self.consecutive_misses += 1
            if self.consecutive_misses > self.max_consecutive_misses:
                self.max_consecutive_misses = self.consecutive_misses
        else:
            self.consecutive_misses = 0
        return miss

    @property
    def success_rate(self) -> float:
        """Share of non-missed cycles among the last `success_window_cycles` (1.0 before any cycle)."""
        if self._window_fill == 0:
            return 1.0
        return 1.0 - self._window_misses / self._window_fill

    def trip_due(self, period_s: float) -> bool:
        """True when the current run of consecutive misses has lasted longer than the configured limit."""
        return self.consecutive_misses * period_s > self.cfg.consecutive_miss_limit_s

    def quantity_summary(self, name: str) -> dict:
        q = self._q[name]
        h = q.sync()
        n = q.n
        return {
            "count": n,
            "p50": h.get_value_at_percentile(50.0) if n else None,
            "p99": h.get_value_at_percentile(99.0) if n else None,
            "p999": h.get_value_at_percentile(99.9) if n else None,
            "max": round(q.max_us, 3) if n else None,
            "budget": q.budget_us,
            "over_budget": q.over_budget,
        }

    def summary(self) -> dict:
        """JSON-able summary for metrics.json["timing"] (percentiles in us, HDR-binned to 3 digits)."""
        return {
            "cycles": self.cycles,
            "quantities": {name: self.quantity_summary(name) for name in self._q},
            "misses": self.misses,
            "marked_misses": self.marked_misses,
            "misses_per_million": (self.misses * 1e6 / self.cycles) if self.cycles else 0.0,
            "consecutive_misses": self.consecutive_misses,
            "max_consecutive_misses": self.max_consecutive_misses,
            "success_rate": self.success_rate,
            "consecutive_miss_limit_s": self.cfg.consecutive_miss_limit_s,
        }

    def summary_line(self) -> str:
        """One log line: counts, then per recorded quantity p99/max against its budget."""
        s = self.summary()
        parts = [
            f"timing: {s['cycles']} cycles, {s['misses']} misses ({s['misses_per_million']:.0f} ppm), "
            f"max run {s['max_consecutive_misses']}, success {100.0 * s['success_rate']:.1f}%"
        ]
        for name, q in s["quantities"].items():
            if not q["count"]:
                continue
            budget = f"/{q['budget']:g}" if q["budget"] is not None else ""
            parts.append(f"{name} p50 {q['p50']} p99 {q['p99']} max {q['max']:.0f}{budget}")
        return "; ".join(parts)


MISSED_DEADLINES_NOTE_SHARE = 0.01  # a run that missed more than this share of its cycles gets the note


def missed_deadlines_note(status: str, cycles: int, misses: int, period_s: float) -> str:
    """A plain sentence for a run's summary when it stopped on missed deadlines (the plant's command
    watchdog, the controller's consecutive-miss trip) or missed more than MISSED_DEADLINES_NOTE_SHARE of its
    cycles, pointing to `grind doctor`; "" otherwise. A peer that crashed is not a missed deadline: no note."""
    stopped = "watchdog:" in status or "consecutive misses" in status
    share = misses / cycles if cycles else 0.0
    if not stopped and share <= MISSED_DEADLINES_NOTE_SHARE:
        return ""
    what = "stopped on missed deadlines" if stopped else "missed its deadlines"
    return (f"deadlines: the run {what} ({misses} of {cycles} cycles without their command); this machine may be "
            f"too slow or too busy for {1e-3 / period_s:g} kHz right now: `grind doctor` measures what it can hold")


# ---- do late events line up with a period? (a machine that stalls every 100 ms: a CPU quota's period) ------
STALL_PERIOD_MS = 100.0  # the period of a CFS bandwidth quota (cpu.cfs_period_us, cpu.max) and of docker --cpus


def alignment(t_ms, periods_ms):
    """The resultant length |mean(exp(2 pi i t / P))| of event times t (ms) for each period P (ms): 1 when every
    event sits at the same phase of P, about 1 / sqrt(N) for N events at random phases (the chance level)."""
    import numpy as np

    t = np.asarray(t_ms, dtype=float)
    p = np.asarray(periods_ms, dtype=float)
    return np.abs(np.exp(2j * np.pi * t[None, :] / p[:, None]).mean(axis=1))


def periodicity(t_ms) -> dict:
    """How strongly event times (ms, CLOCK_MONOTONIC) line up with a period between 50 and 260 ms: the best period
    and its resultant length, the resultant length at 100 and 250 ms, the events' mean phase within the 100 ms of
    the clock, and the chance level 1 / sqrt(N). A divisor of a true period aligns as well (50 ms for 100), so the
    best period of a 100 ms stall may come out as 50. Fewer than 3 events: only their count."""
    import numpy as np

    t = np.asarray(t_ms, dtype=float)
    if len(t) < 3:
        return {"events": int(len(t))}
    periods = np.arange(50.0, 260.0, 0.05)
    r = alignment(t, periods)
    i = int(np.argmax(r))
    at = alignment(t, np.array([STALL_PERIOD_MS, 250.0]))
    # the phase within the 100 ms of CLOCK_MONOTONIC (one clock for every process: two sleepers on two CPUs that
    # stall at the same phase saw one stall of the whole machine)
    phase = float(np.angle(np.exp(2j * np.pi * t / STALL_PERIOD_MS).mean())) / (2 * np.pi) * STALL_PERIOD_MS
    return {"events": int(len(t)), "best_period_ms": round(float(periods[i]), 2), "best_r": round(float(r[i]), 2),
            "r_at_100ms": round(float(at[0]), 2), "r_at_250ms": round(float(at[1]), 2),
            "phase_in_100ms_of_monotonic_ms": round(phase % STALL_PERIOD_MS, 1),
            "chance_r": round(float(1.0 / np.sqrt(len(t))), 2)}
