"""hil_core.flight_recorder: ring order, 2 s window, CSV dump with reason, round trip."""

from __future__ import annotations

import numpy as np
import pytest

from hil_core.flight_recorder import FlightRecorder, read_dump

COLS = ("t_s", "q0", "q1", "tau0", "lateness_us")


def rows(n: int, dt_s: float = 0.001, t0_s: float = 0.0) -> np.ndarray:
    k = np.arange(n, dtype=np.float64)
    return np.column_stack([t0_s + k * dt_s, np.sin(k), np.cos(k), k * 0.1, k % 7])


def test_ring_keeps_the_last_capacity_rows_in_time_order():
    fr = FlightRecorder(COLS, capacity_cycles=1000)
    data = rows(2500)
    for r in data:
        fr.append(tuple(r))
    snap = fr.snapshot()
    assert len(fr) == 1000 and fr.appended == 2500
    np.testing.assert_array_equal(snap, data[-1000:])


def test_partially_filled_buffer():
    fr = FlightRecorder(COLS, capacity_cycles=1000)
    data = rows(10)
    for r in data:
        fr.append(r)
    np.testing.assert_array_equal(fr.snapshot(), data)


def test_dump_writes_last_two_seconds_with_reason(tmp_path):
    fr = FlightRecorder(COLS, capacity_cycles=4000)
    data = rows(5000)  # 5 s at 1 kHz; the buffer holds the last 4 s
    for r in data:
        fr.append(r)
    path = fr.dump(tmp_path / "sub" / "fault.csv", reason="consecutive misses 21 > 20 ms\nsecond line")
    reason, columns, back = read_dump(path)
    assert reason == "consecutive misses 21 > 20 ms second line"
    assert columns == COLS
    t = back[:, 0]
    assert np.all(np.diff(t) > 0)
    assert t[-1] == data[-1, 0] and t[-1] - t[0] == pytest.approx(2.0, abs=1.5e-3)
    np.testing.assert_array_equal(back, data[data[:, 0] >= data[-1, 0] - 2.0])  # exact float round trip
    # generic readers need no code of ours: '#' comment header, then one line of column names
    loaded = np.genfromtxt(path, delimiter=",", skip_header=4, names=True)
    assert loaded.dtype.names == COLS
    np.testing.assert_array_equal(loaded["tau0"], back[:, 3])


def test_empty_and_untimed_dumps(tmp_path):
    fr = FlightRecorder(("a", "b"), capacity_cycles=5, time_column=None)
    _, cols, back = read_dump(fr.dump(tmp_path / "empty.csv", "nothing yet"))
    assert cols == ("a", "b") and back.shape == (0, 2)
    for i in range(7):
        fr.append((i, -i))
    _, _, back = read_dump(fr.dump(tmp_path / "all.csv", "untimed"))
    np.testing.assert_array_equal(back[:, 0], [2, 3, 4, 5, 6])


def test_bad_construction_and_rows():
    with pytest.raises(ValueError):
        FlightRecorder(("t_s", "t_s"))
    with pytest.raises(ValueError):
        FlightRecorder(("a", "b"))  # default time column t_s missing
    with pytest.raises(ValueError):
        FlightRecorder(("t_s", "x,y"))
    fr = FlightRecorder(COLS, capacity_cycles=3)
    with pytest.raises(ValueError):
        fr.append((1.0, 2.0))
