"""plant.cycle_parts' bookkeeping (plant_emulator/cycle_parts.py) on a clock the test sets: each part gets the time
between its marks, and a cycle's row holds that cycle's time only (the row is cleared after each cycle's last mark,
not at the next cycle's start, so that the clearing falls in no part)."""

from __future__ import annotations

import pytest

from plant_emulator import cycle_parts as cp


class Clock:
    def __init__(self):
        self.t = 1_000_000

    def __call__(self) -> int:
        return self.t


@pytest.fixture
def clock(monkeypatch):
    c = Clock()
    monkeypatch.setattr(cp, "_now", c)
    return c


def _cycle(parts: cp.CycleParts, clock: Clock, k: int, steps: dict[int, int], wake_ago_ns: int) -> None:
    parts.begin(clock.t - wake_ago_ns)
    for part in range(cp.DRAIN, cp.AFTER + 1):
        if part == cp.PUT:
            continue  # inside the ENCODE step's time, split off it by mark_send
        clock.t += steps.get(part, 0)
        if part == cp.ENCODE:
            # the transport's write timed inside the send: PUT_NS of the ENCODE step's time
            parts.put_ns = steps.get(cp.PUT, 0)
            parts.mark_send()
        else:
            parts.mark(part) if part != cp.AFTER else parts.end(k)


def test_each_cycle_row_holds_only_its_own_time(clock):
    parts = cp.CycleParts(3)
    _cycle(parts, clock, 0, {cp.DRAIN: 5000, cp.ENCODE: 9000, cp.PUT: 4000, cp.PHYSICS: 7000, cp.AFTER: 30_000},
           wake_ago_ns=2000)
    _cycle(parts, clock, 1, {cp.DRAIN: 1000, cp.TORQUE: 3000, cp.AFTER: 10_000}, wake_ago_ns=500)
    row0, row1 = parts.ns[0].tolist(), parts.ns[1].tolist()
    assert row0[cp.WAKE] == 2000 and row0[cp.DRAIN] == 5000 and row0[cp.ENCODE] == 5000 and row0[cp.PUT] == 4000
    assert row0[cp.PHYSICS] == 7000 and row0[cp.AFTER] == 30_000 and row0[cp.TORQUE] == 0
    # nothing of cycle 0's carried into cycle 1's row
    expect1 = [0] * len(cp.PARTS)
    expect1[cp.WAKE], expect1[cp.DRAIN], expect1[cp.TORQUE], expect1[cp.AFTER] = 500, 1000, 3000, 10_000
    assert row1 == expect1
    s = parts.summary()
    assert s["cycles"] == 2
    assert s["total"]["mean"] == pytest.approx((2000 + 5000 + 9000 + 7000 + 500 + 1000 + 3000) / 2 * 1e-3)
