"""Fixed-rate loop timer: absolute deadlines, sleep then spin, skip (not burst) on overrun.

Deadline k is `start + k * period` (integer nanoseconds), never `last_wake + period`, so the loop does not
drift. `wait()` sleeps until `deadline - spin`, then spins on the clock until the deadline: on this VM
time.sleep alone wakes ~90 us late (p50), the final spin brings that to ~0.2 us (platform-notes.md).

Overrun policy: when `wait()` is called after the next deadline has already passed, the most recent passed
deadline is run at once (its lateness is < one period) and every earlier passed deadline is skipped and
counted. The loop never runs a burst of catch-up ticks (which would hammer the plant with stale commands)
and keeps its phase. The caller decides whether a skipped tick is a deadline miss (it usually is).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple


class Tick(NamedTuple):
    index: int  # k of deadline start + k * period
    deadline_ns: int
    lateness_ns: int  # wake-up time minus deadline (>= 0 with a real clock)
    skipped: int  # deadlines passed over before this one (overrun)


_new_tuple = tuple.__new__


class FixedRateTimer:
    def __init__(
        self,
        period_s: float,
        clock: Callable[[], int] = time.monotonic_ns,
        sleep: Callable[[float], None] = time.sleep,
        spin_us: float = 200.0,
    ):
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if spin_us < 0.0:
            raise ValueError(f"spin_us must be >= 0, got {spin_us}")
        self.period_ns = int(round(period_s * 1e9))
        self.spin_ns = int(round(spin_us * 1e3))
        self._clock = clock
        self._sleep = sleep
        self.start_ns: int | None = None
        self._next_index = 0
        self.ticks = 0  # ticks returned by wait()
        self.skipped_total = 0  # deadlines skipped because of overruns

    def start(self, start_ns: int | None = None) -> None:
        """Set deadline 0 (default: now, so the first wait() returns at once). Called by wait() if needed."""
        self.start_ns = self._clock() if start_ns is None else start_ns
        self._next_index = 0

    def deadline_ns(self, index: int) -> int:
        assert self.start_ns is not None
        return self.start_ns + index * self.period_ns

    def wait(self, before_spin: Callable[[], None] | None = None) -> Tick:
        """Block until the next deadline; return which tick it is and how late we woke.

        before_spin: called once after the sleep, before the spin, where the timer slept and at least half the
        spin is still left before the deadline (a sleep that woke late skips it, so that it does not turn the
        sleep's jitter into lateness): work that uses the spin's time (the live plant runs its cycle's native
        code once on scratch data there, plant.warm_cycle)."""
        if self.start_ns is None:
            self.start()
        clock = self._clock
        k = self._next_index
        deadline = self.start_ns + k * self.period_ns
        now = clock()
        skipped = 0
        if now > deadline:
            # overrun: jump to the most recent passed deadline, skipping the older ones
            behind = (now - deadline) // self.period_ns
            if behind > 0:
                skipped = behind
                k += behind
                deadline += behind * self.period_ns
        # the timer's own bookkeeping before the wait, not between the deadline and the caller's cycle
        self._next_index = k + 1
        self.ticks += 1
        self.skipped_total += skipped
        if now <= deadline:
            sleep_ns = deadline - now - self.spin_ns
            if sleep_ns > 0:
                self._sleep(sleep_ns * 1e-9)
                if before_spin is not None and deadline - clock() >= self.spin_ns >> 1:
                    before_spin()
            now = clock()
            while now < deadline:  # spin the last bit: sleep's wake-up jitter is far larger than this
                now = clock()
        # the tuple built directly: a NamedTuple's own __new__ is a Python function (on this VM 5.3 against
        # 3.3 us right after the sleep and spin, 0.8 against 0.4 us in a hot loop: bench/bench_cold_calls.py)
        return _new_tuple(Tick, (k, deadline, now - deadline, skipped))
