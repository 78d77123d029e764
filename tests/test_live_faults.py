"""Faults injected into the live pair (transport.faults.* on one side, or a killed process): each is
detected within its bound, the arm stays safe (no NaN, true force under the hard limit, no command
applied twice), the stop reason is logged and in the metrics, and the data up to the fault is kept.

Faults that lose messages or need a deadline (drops, corruption, stale states, freezes, kills at the real
rate) run at the plant clock and assert what the logic guarantees (each one counted, each miss accounted,
detection within bounds counted in plant cycles, which a stall of the VM does not advance). Faults that lose
nothing (delay, jitter, duplicates, reordering) and the hard force limit run in lockstep, where the
physics is the simulator's exactly; a killed peer in lockstep is detected after transport.lockstep_timeout_s.
"""

from __future__ import annotations

import re
import signal
import time

import numpy as np
import pytest
from test_live import (
    GENEROUS,
    LOCKSTEP,
    assert_arm_safe,
    assert_every_cycle_accounted,
    assert_is_the_simulator,
    make_pairs,
)

FLAG_FAULT = 1


@pytest.fixture
def pairs(tmp_path):
    yield from make_pairs(tmp_path)


def _trip_index(ts) -> int:
    faulted = (ts["flags"].astype(int) & FLAG_FAULT) != 0
    assert faulted.any(), "the plant never applied its safe reaction"
    assert faulted[-1], "the safe reaction must last to the end"
    return int(np.argmax(faulted))


def _last_command_before(ts, i: int) -> int:
    applied = np.where(ts["cmd_state_seq"][:i] >= 0)[0]
    return int(applied[-1])


def test_drop_commands(pairs):
    pair = pairs(common=GENEROUS, controller=["transport.faults.drop_pct=8", "transport.faults.seed=3"])
    assert pair.wait() == (0, 0), pair.plant.text() + pair.controller.text()
    m, pm = pair.metrics(), pair.plant_metrics()
    dropped = m["transport"]["faults"]["dropped"]
    assert dropped > 30
    # every dropped answer is a miss at the plant, substituted (held one cycle, then the plant's own hold)
    assert pm["timing"]["marked_misses"] >= 0.8 * dropped
    assert pm["commands"]["held_last"] >= 0.5 * dropped
    assert_every_cycle_accounted(pm)
    assert_arm_safe(pair)


def test_delay_and_jitter_states_in_lockstep(pairs):
    pair = pairs(common=LOCKSTEP, plant=["transport.faults.delay_s=0.0002", "transport.faults.jitter_s=0.0003"])
    assert pair.wait() == (0, 0), pair.plant.text() + pair.controller.text()
    m, pm = pair.metrics(), pair.plant_metrics()
    assert pm["transport"]["faults"]["delayed"] > 1000
    age = m["timing"]["quantities"]["state_age_us"]
    assert age["p50"] >= 200  # the delay is seen in the state age the controller records
    assert pm["timing"]["quantities"]["rtt_us"]["p50"] >= 200
    # a late state is only late: paced by command, the physics is the simulator's
    assert_is_the_simulator(pm, pair.cfg, assert_arm_safe(pair))


def test_stale_states_are_never_computed_on(pairs):
    # delays of 0.2-1.0 ms on top of a ~0.2-0.4 ms path against a 1.0 ms age budget: a good share of the
    # states arrive too old, most do not
    pair = pairs(common=[*GENEROUS, "safety.max_state_age_s=0.001"],
                 plant=["transport.faults.delay_s=0.0002", "transport.faults.jitter_s=0.0008"])
    rc = pair.wait()
    m = pair.metrics()
    assert m["commands"]["stale_states"] > 50, m["commands"]
    ts = np.genfromtxt(pair.out / "timeseries.csv", delimiter=",", names=True)
    assert ts.size > 100, m["commands"]
    assert ts["state_age_us"].max() <= 1000.0  # every computed cycle used a state within the budget
    assert rc[1] in (0, 3) and m["status"] != ""
    assert_arm_safe(pair)


def test_duplicate_and_reorder_commands_in_lockstep(pairs):
    pair = pairs(common=LOCKSTEP, controller=["transport.faults.duplicate_pct=20",
                                              "transport.faults.reorder_pct=10", "transport.faults.seed=5"])
    assert pair.wait() == (0, 0), pair.plant.text() + pair.controller.text()
    m, pm = pair.metrics(), pair.plant_metrics()
    f = m["transport"]["faults"]
    assert f["duplicated"] > 50 and f["reordered"] > 20
    # duplicates and overtaken messages fail the sequence check: counted, never applied (a duplicate of the
    # last command or two can arrive after the plant has ended its session and closed its subscriber)
    assert pm["transport"]["rejects"]["seq"] >= f["duplicated"] - 2
    assert "rejected" in pair.plant.text()  # logged (rate-limited)
    assert pair.plant.text().count("(seq)") < 10
    assert_is_the_simulator(pm, pair.cfg, assert_arm_safe(pair))


def test_corrupt_states(pairs):
    pair = pairs(common=GENEROUS, plant=["transport.faults.corrupt_pct=5", "transport.faults.seed=7"])
    assert pair.wait() == (0, 0), pair.plant.text() + pair.controller.text()
    m, pm = pair.metrics(), pair.plant_metrics()
    corrupted = pm["transport"]["faults"]["corrupted"]
    assert corrupted > 20
    # every one caught by the CRC (a few go out before the controller listens or after it finished)
    assert 0.9 * corrupted <= sum(m["transport"]["rejects"].values()) <= corrupted
    assert m["commands"]["skipped_states"] >= corrupted - 5
    assert_arm_safe(pair)


def test_freeze_controller_sender_trips_plant_watchdog(pairs):
    # the plant's watchdog is 3x the 20 ms default: host stalls of this VM (up to ~150 ms, rare) must not trip
    # it before the injected freeze; the controller gets a generous peer-lost time
    pair = pairs(common=["scenario.passes=3", "timing.consecutive_miss_limit_s=0.3"],
                 plant=["plant.watchdog_s=0.06"],
                 controller=["plant.watchdog_s=0.3", "transport.faults.freeze_at_s=2.0",
                             "transport.faults.freeze_for_s=0.25"])
    rc_plant, rc_ctrl = pair.wait()
    pm, m = pair.plant_metrics(), pair.metrics()
    # the controller sees the faulted states and stops; its last words are lost in the freeze, so at the
    # end of its safe reaction the plant may find it gone (exit 4) or not (3)
    assert rc_plant in (3, 4) and "watchdog: no valid command" in pm["status"], pm["status"]
    assert rc_ctrl == 3 and "plant tripped" in m["status"], m["status"]
    ts = assert_arm_safe(pair)
    i = _trip_index(ts)
    watchdog_cycles = round(0.06 / pair.cfg.control.period_s)
    # detected within the watchdog: no valid command for 60 cycles, trip at the next cycle start
    assert i - _last_command_before(ts, i) <= watchdog_cycles + 2
    assert i > 100  # the run up to the fault is in the output
    assert ts["Fn"][-1] < 1.0  # retracted
    assert "watchdog" in (pair.out / "flight_recorder_plant.csv").read_text().splitlines()[1]
    assert "trip at" in pair.plant.text()


def test_freeze_plant_sender_controller_detects(pairs):
    pair = pairs(common=["scenario.passes=3"],
                 plant=["plant.watchdog_s=0.3", "timing.consecutive_miss_limit_s=0.3",
                        "transport.faults.freeze_at_s=2.0", "transport.faults.freeze_for_s=0.2"],
                 controller=["plant.watchdog_s=0.05"])
    rc_plant, rc_ctrl = pair.wait()
    m = pair.metrics()
    assert rc_ctrl == 4, pair.controller.text()
    ms = int(re.search(r"no state from the plant for (\d+) ms", m["status"]).group(1))
    assert 50 <= ms <= 50 + 150  # detected at its bound (+ margin for a stall of this VM)
    assert m["timing"]["cycles"] > 100
    assert (pair.out / "flight_recorder_controller.csv").exists()
    # the plant, its commands gone, reacts on its own watchdog
    assert rc_plant in (3, 4)
    assert "watchdog" in pair.plant_metrics()["status"]
    assert_arm_safe(pair)


def test_kill_controller(pairs):
    """Real rate: the plant's watchdog (0.15 s) trips on a killed controller, counted from its last command.
    The controller is GENEROUS so that a host stall before the kill does not make it stop safely first."""
    pair = pairs(common=["scenario.passes=2"], plant=["plant.watchdog_s=0.15"], controller=GENEROUS)
    pair.wait_ready()
    time.sleep(0.6)
    pair.controller.proc.send_signal(signal.SIGKILL)
    rc_plant = pair.plant.wait(15)
    pm = pair.plant_metrics()
    assert rc_plant == 4 and pm["status"].startswith("peer lost: watchdog"), pm["status"]
    ts = assert_arm_safe(pair)
    i = _trip_index(ts)
    assert i - _last_command_before(ts, i) <= round(0.15 / pair.cfg.control.period_s) + 2
    assert i > 400  # the trip is the kill (0.6 s after ready), not an earlier host stall
    assert ts["Fn"][-1] < 1.0
    assert (pair.out / "flight_recorder_plant.csv").exists()


def test_kill_plant(pairs):
    pair = pairs(common=["scenario.passes=2"], plant=GENEROUS, controller=["plant.watchdog_s=0.05"])
    pair.wait_ready()
    time.sleep(0.6)
    t0 = time.monotonic()
    pair.plant.proc.send_signal(signal.SIGKILL)
    rc_ctrl = pair.controller.wait(15)
    assert time.monotonic() - t0 < 1.0
    m = pair.metrics()
    assert rc_ctrl == 4 and m["status"].startswith("peer lost"), m["status"]
    assert m["timing"]["cycles"] > 100  # the data up to the kill is in the output
    assert (pair.out / "flight_recorder_controller.csv").exists()


def test_kill_controller_in_lockstep_is_detected_after_the_timeout(pairs):
    pair = pairs(common=[*LOCKSTEP, "scenario.passes=20", "transport.lockstep_timeout_s=1.0"])
    pair.wait_ready()
    time.sleep(0.6)
    pair.controller.proc.send_signal(signal.SIGKILL)
    t0 = time.monotonic()
    rc_plant = pair.plant.wait(20)
    pm = pair.plant_metrics()
    assert rc_plant == 4, pair.plant.text()
    assert pm["status"].startswith("peer lost: watchdog: no valid command answering state"), pm["status"]
    assert "transport.lockstep_timeout_s = 1 s" in pm["status"]
    assert 1.0 <= time.monotonic() - t0 < 15.0
    ts = assert_arm_safe(pair)
    i = _trip_index(ts)
    assert i == _last_command_before(ts, i) + 1  # nothing is missed before the verdict: the trip is next
    assert ts["Fn"][-1] < 1.0  # retracted
    assert (pair.out / "flight_recorder_plant.csv").exists()


def test_kill_plant_in_lockstep_is_detected_after_the_timeout(pairs):
    pair = pairs(common=[*LOCKSTEP, "scenario.passes=20", "transport.lockstep_timeout_s=1.0"])
    pair.wait_ready()
    time.sleep(0.6)
    pair.plant.proc.send_signal(signal.SIGKILL)
    rc_ctrl = pair.controller.wait(20)
    m = pair.metrics()
    assert rc_ctrl == 4, pair.controller.text()
    assert "transport.lockstep_timeout_s = 1 s" in m["status"], m["status"]
    ms = int(re.search(r"no state from the plant for (\d+) ms", m["status"]).group(1))
    assert ms >= 1000
    assert m["timing"]["misses"] == 0  # slowness is never a miss in lockstep; the loss is the verdict
    assert (pair.out / "flight_recorder_controller.csv").exists()


def test_hard_force_limit_stops_at_once(pairs):
    pair = pairs(common=[*LOCKSTEP, "safety.hard_force_limit_N=120"])
    rc = pair.wait()
    pm, m = pair.plant_metrics(), pair.metrics()
    assert rc == (3, 3), pair.plant.text() + pair.controller.text()
    assert "hard force limit" in pm["status"]
    assert "plant tripped" in m["status"] or "hard force limit" in m["status"]
    ts = pair.plant_series()
    i = _trip_index(ts)
    # tripped in the cycle the true force crossed the limit; the overshoot is one cycle's worth
    first_over = int(np.argmax(ts["Fn_peak"] > 120.0))
    assert i == first_over + 1
    assert ts["Fn_peak"].max() < 1.2 * 120.0
    assert ts["Fn"][-1] < 1.0 and np.all(np.isfinite(ts["q1"]))
    # up to the trip, the simulator's force exactly (the same config, which the simulator stops at the limit
    # or runs on: either way its first cycles are the live ones)
    from grind.sim import simulate

    sim_fn = simulate(pair.cfg).rec["Fn"]
    n = min(i, len(sim_fn))
    assert n > 100
    np.testing.assert_allclose(ts["Fn"][:n], sim_fn[:n], rtol=1e-8, atol=1e-9)
