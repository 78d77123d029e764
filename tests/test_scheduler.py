"""hil_core.scheduler.FixedRateTimer with a fake clock: absolute deadlines, spin, lateness, skip policy."""

from __future__ import annotations

import time

import pytest

from hil_core.scheduler import FixedRateTimer

US = 1_000
MS = 1_000_000


class FakeClock:
    """Time advances by `read_cost_ns` per read (the spin loop reads it) and by the slept time plus
    `oversleep_ns` per sleep (a kernel wake-up late by that much)."""

    def __init__(self, start_ns: int = 10 * 1_000_000_000, read_cost_ns: int = 1 * US, oversleep_ns: int = 0):
        self.now_ns = start_ns
        self.read_cost_ns = read_cost_ns
        self.oversleep_ns = oversleep_ns
        self.sleeps: list[float] = []

    def __call__(self) -> int:
        t = self.now_ns
        self.now_ns += self.read_cost_ns
        return t

    def sleep(self, s: float) -> None:
        assert s > 0.0, "never asked to sleep a non-positive time"
        self.sleeps.append(s)
        self.now_ns += int(round(s * 1e9)) + self.oversleep_ns

    def work(self, ns: int) -> None:
        self.now_ns += ns


def make(period_s=0.001, spin_us=200.0, **clock_kw):
    clock = FakeClock(**clock_kw)
    return FixedRateTimer(period_s, clock=clock, sleep=clock.sleep, spin_us=spin_us), clock


def test_absolute_deadlines_do_not_drift_and_spin_absorbs_wakeup_jitter():
    timer, clock = make(oversleep_ns=150 * US)  # late wake-ups, but less than the 200 us spin margin
    timer.start()
    start = timer.start_ns
    assert timer.wait().index == 0  # deadline 0 is the start itself
    for k in range(1, 1000):
        clock.work(300 * US)  # the loop body
        tick = timer.wait()
        assert tick.index == k and tick.skipped == 0
        assert tick.deadline_ns == start + k * MS
        assert 0 <= tick.lateness_ns <= clock.read_cost_ns  # the spin ends within one clock read
    # the sleep stopped spin_us before the deadline: 1000 us period - 300 us work - 200 us spin
    assert clock.sleeps[-1] == pytest.approx(500e-6, abs=5e-6)


def test_oversleep_beyond_spin_margin_shows_as_lateness_without_drift():
    timer, clock = make(oversleep_ns=300 * US)
    timer.start()
    start = timer.start_ns
    lateness = []
    for _ in range(500):
        tick = timer.wait()
        lateness.append(tick.lateness_ns)
    # tick 0 is due at start (returns at once); every later one wakes 300 - 200 us late
    assert all(abs(x - 100 * US) <= 3 * US for x in lateness[1:])
    assert tick.deadline_ns == start + 499 * MS  # lateness did not accumulate into the schedule


def test_overrun_skips_missed_ticks_instead_of_bursting():
    timer, clock = make()
    timer.start()
    t0 = timer.wait()
    assert t0.index == 0
    clock.work(int(3.5 * MS))  # the body overran: deadlines 1, 2 and 3 have passed
    t = timer.wait()
    assert (t.index, t.skipped) == (3, 2)  # run the most recent one at once, skip 1 and 2
    assert 0.5 * MS - 5 * US <= t.lateness_ns <= 0.5 * MS + 5 * US
    assert timer.skipped_total == 2
    n_sleeps = len(clock.sleeps)
    t = timer.wait()  # back on schedule: waits for deadline 4 (no burst of catch-up ticks)
    assert (t.index, t.skipped) == (4, 0) and t.lateness_ns <= clock.read_cost_ns
    assert len(clock.sleeps) == n_sleeps + 1


def test_late_by_less_than_a_period_runs_at_once_without_skip():
    timer, clock = make()
    timer.start()
    timer.wait()
    clock.work(int(1.3 * MS))
    t = timer.wait()
    assert (t.index, t.skipped) == (1, 0)
    assert abs(t.lateness_ns - 0.3 * MS) <= 5 * US
    assert timer.skipped_total == 0 and timer.ticks == 2


def test_no_sleep_inside_the_spin_window_and_spin_zero_only_sleeps():
    timer, clock = make(spin_us=200.0)
    timer.start()
    timer.wait()
    clock.work(900 * US)  # 100 us left < 200 us spin: spin only
    n = len(clock.sleeps)
    assert timer.wait().lateness_ns <= clock.read_cost_ns
    assert len(clock.sleeps) == n

    timer, clock = make(spin_us=0.0, oversleep_ns=50 * US)
    timer.start()
    timer.wait()
    t = timer.wait()
    assert clock.sleeps[-1] == pytest.approx(1e-3, abs=5e-6)  # minus the few fake clock reads
    assert abs(t.lateness_ns - 50 * US) <= 5 * US


def test_invalid_arguments():
    with pytest.raises(ValueError):
        FixedRateTimer(0.0)
    with pytest.raises(ValueError):
        FixedRateTimer(0.001, spin_us=-1.0)


def test_real_clock_keeps_the_rate():
    # generous bounds: this only checks the real clock path is wired (no drift, no early wake-ups)
    timer = FixedRateTimer(0.002, spin_us=200.0)
    t0 = time.monotonic_ns()
    timer.start(t0)
    for _ in range(51):
        tick = timer.wait()
        assert tick.lateness_ns >= 0
    elapsed_ms = (time.monotonic_ns() - t0) / 1e6
    assert 100.0 <= elapsed_ms < 100.0 + 2.0 * 3 + 2.0 * timer.skipped_total + 50.0


def test_before_spin_runs_once_after_the_sleep_and_only_where_the_timer_slept():
    timer, clock = make()
    timer.start()
    calls: list[tuple[int, int]] = []  # (clock at the call, the sleeps so far)

    def before_spin():
        calls.append((clock.now_ns, len(clock.sleeps)))
        clock.work(30 * US)  # the plant's warm-up takes a while: still inside the spin, not past the deadline

    timer.wait(before_spin)  # deadline 0 is now: no sleep, so no call
    assert calls == []
    clock.work(300 * US)
    tick = timer.wait(before_spin)
    assert len(calls) == 1 and calls[0][1] == 1  # once, after the one sleep
    assert tick.deadline_ns - calls[0][0] >= 150 * US  # it ran with the spin's time still ahead
    assert 0 <= tick.lateness_ns <= clock.read_cost_ns  # and the deadline is met as without it
    clock.work(1500 * US)  # an overrun: the next deadline is past, no sleep, no call
    timer.wait(before_spin)
    assert len(calls) == 1


def test_before_spin_is_skipped_when_the_sleep_woke_with_less_than_half_the_spin_left():
    timer, clock = make(oversleep_ns=120 * US)  # 80 us of the 200 us spin left after the sleep
    timer.start()
    calls = []
    timer.wait(calls.append)
    for _ in range(5):
        clock.work(300 * US)
        tick = timer.wait(lambda: calls.append(1))
        assert 0 <= tick.lateness_ns <= clock.read_cost_ns
    assert calls == []
    timer, clock = make(oversleep_ns=90 * US)  # 110 us left: called
    timer.start()
    timer.wait()
    clock.work(300 * US)
    timer.wait(lambda: calls.append(1))
    assert calls == [1]
