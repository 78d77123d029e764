"""The plant's supervisor (plant_emulator/supervisor.py) on its own: per-cycle facts in, decisions out, exact
cycles and reasons. Then the same decisions inside the real PlantDaemon's steps (tests/test_plant_steps.py's
fake-clock run)."""

import math

import numpy as np
import pytest
from conftest import CONFIGS
from test_plant_steps import run

from hil_core.config_load import load_config
from plant_emulator.records import TIMESERIES_COLUMNS
from plant_emulator.supervisor import Action, PlantSupervisor
from protocol.messages import CMD_FINAL, CMD_SAFE_STOP, TorqueCommand

FINAL = TorqueCommand(2, 7, 7, 0, 0, (0.0, 0.0), 0.0, CMD_FINAL)


def supervisor(watchdog_s=0.020, **kw) -> PlantSupervisor:
    args = dict(period_s=0.001, watchdog_s=watchdog_s, hard_force_limit_N=80.0, retract_time_s=0.4)
    args.update(kw)
    return PlantSupervisor(**args)


def first_trip(sup: PlantSupervisor, cycles, commands=()) -> int | None:
    """The cycle whose check trips, commands arriving during the cycles in `commands`."""
    for k in cycles:
        d = sup.check(k, k * 0.001)
        if d.action is Action.TRIP:
            return k
        assert d.action is Action.RUN
        if k in commands:
            sup.command(k)
    return None


def test_the_watchdog_trips_after_exactly_its_number_of_periods_without_a_command():
    sup = supervisor()
    assert sup.watchdog_cycles == 20
    assert first_trip(sup, range(1, 100)) == 20
    assert sup.fault == "watchdog: no valid command for 20 ms (plant.watchdog_s = 0.02 s)"
    assert sup.watchdog_trip and not sup.peer_gone and math.isclose(sup.fault_t, 0.020)


def test_each_command_restarts_the_watchdog_count():
    sup = supervisor()
    assert first_trip(sup, range(1, 200), commands={5, 24}) == 44  # the last one in cycle 24, 20 cycles before


@pytest.mark.parametrize(("watchdog_s", "cycles"), [(0.0205, 21), (0.0199, 20), (0.0001, 1), (0.003, 3)])
def test_a_watchdog_time_between_periods_rounds_up_to_whole_cycles(watchdog_s, cycles):
    sup = supervisor(watchdog_s)
    assert sup.watchdog_cycles == cycles
    assert first_trip(sup, range(1, 100)) == cycles


def test_the_watchdog_reason_names_what_the_inbound_filter_refused():
    sup = supervisor(rejects=lambda: "rejected 3 forged messages (MAC)")
    first_trip(sup, range(1, 30))
    assert sup.fault == ("watchdog: no valid command for 20 ms (plant.watchdog_s = 0.02 s); "
                         "rejected 3 forged messages (MAC)")


def test_a_hard_force_limit_breach_trips_on_that_cycle_with_its_reason():
    sup = supervisor()
    assert sup.check_force(80.0, 0.5).action is Action.RUN  # at the limit: not above it
    d = sup.check_force(80.05, 0.5)
    assert d.action is Action.TRIP and not d.watchdog and not d.peer_gone
    assert d.reason == sup.fault == "hard force limit: true Fn 80.0 N > 80 N at t=0.5000 s"
    assert sup.check_force(200.0, 0.501).action is Action.HOLD and sup.fault == d.reason  # the first trip wins


def test_non_finite_force_does_not_trip_the_force_limit():
    assert supervisor().check_force(math.nan, 0.1).action is Action.RUN


def test_after_a_trip_the_safe_reaction_runs_its_time_then_the_loop_ends():
    sup = supervisor()  # retract_time_s 0.4: the safe reaction lasts 0.4 + 0.1 s
    sup.check_force(100.0, 1.0)
    assert sup.check(1001, 1.001).action is Action.HOLD
    assert sup.check(1499, 1.499).action is Action.HOLD
    d = sup.check(1500, 1.5)
    assert d.action is Action.END and d.ends
    # no command any more, yet no second (watchdog) trip: the fault stays the force limit's
    assert sup.fault.startswith("hard force limit") and not sup.watchdog_trip


@pytest.mark.parametrize(("flags", "name"), [(CMD_FINAL, "CMD_FINAL"), (CMD_FINAL | CMD_SAFE_STOP,
                                                                          "CMD_FINAL|CMD_SAFE_STOP")])
def test_cmd_final_before_the_end_trips_saying_the_controller_stopped(flags, name):
    sup = supervisor()
    assert sup.check(3, 0.003).action is Action.RUN
    sup.final(TorqueCommand(2, 7, 7, 0, 0, (0.0, 0.0), 0.0, flags))
    d = sup.check(4, 0.004)
    assert d.action is Action.TRIP and d.peer_gone and not d.watchdog
    assert sup.fault == f"controller stopped before the end ({name} at t=0.0040 s)"


def test_cmd_final_after_the_scenario_ends_the_session_cleanly():
    sup = supervisor()
    assert sup.check_done().action is Action.RUN
    sup.final(FINAL)
    d = sup.check_done()
    assert d.action is Action.END and d.reason == "CMD_FINAL" and sup.fault is None


def test_a_stop_request_interrupts_a_running_session_and_ends_a_tripped_one():
    sup = supervisor()
    assert sup.check(1, 0.001, stop_requested=True).action is Action.INTERRUPT
    assert sup.check_done(stop_requested=True).action is Action.END
    sup.check_force(100.0, 0.002)
    assert sup.check(3, 0.003, stop_requested=True).action is Action.END
    assert sup.fault.startswith("hard force limit")


def test_the_lockstep_wait_trips_at_its_timeout_exactly():
    sup = supervisor(lockstep_timeout_s=2.5)
    assert sup.check_wait(7, 2_499_999_999, 0.007).action is Action.RUN
    d = sup.check_wait(7, 2_500_000_000, 0.007)
    assert d.action is Action.TRIP and d.watchdog and d.peer_gone
    assert sup.fault == ("watchdog: no valid command answering state 7 for 2.5 s (lockstep: "
                         "transport.lockstep_timeout_s = 2.5 s)")
    assert supervisor().check_wait(7, 10**15, 0.0).action is Action.RUN  # no lockstep timeout given: none


def test_after_a_watchdog_trip_the_controller_is_gone_only_when_its_heartbeats_stopped():
    sup = supervisor()
    first_trip(sup, range(1, 30))
    assert not sup.peer_lost(300_000_000)  # 3 heartbeat periods: still alive
    assert sup.peer_lost(300_000_001)
    cmd_final = supervisor()
    cmd_final.final(FINAL)
    cmd_final.check(1, 0.001)
    assert cmd_final.peer_lost(0)  # CMD_FINAL before the end: it said it is gone
    force = supervisor()
    force.check_force(100.0, 0.0)
    assert not force.peer_lost(10**12)  # a force trip is the plant's: a fault, not a lost peer


def test_from_config_reads_the_keys():
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["plant.watchdog_s=0.05", "safety.retract_time_s=0.3"])
    sup = PlantSupervisor.from_config(cfg)
    assert sup.watchdog_cycles == round(0.05 / cfg.control.period_s)
    assert sup.hard_force_limit_N == cfg.hard_force_limit_N == 2.0 * cfg.control.F_nmax_N
    assert math.isclose(sup.post_trip_s, 0.4)
    assert sup.lockstep_timeout_s == cfg.transport.lockstep_timeout_s


def test_the_plant_trips_on_the_first_cycle_whose_true_force_exceeds_the_hard_limit(tmp_path):
    """The real daemon's steps: the trip's cycle is the first one whose recorded Fn_peak is above the limit."""
    limit = 10.0
    d = run(tmp_path, sets=(f"safety.hard_force_limit_N={limit}",))
    rows = d.rec.rows[: d.rec.n_rows]
    peak = rows[:, TIMESERIES_COLUMNS.index("Fn_peak")]
    above = np.flatnonzero(peak > limit)
    assert len(above), "the run never exceeds the limit: the test proves nothing"
    k_trip = int(above[0])
    t_end = rows[k_trip, TIMESERIES_COLUMNS.index("t")] + d.Ts  # the physics of cycle k ends one period later
    assert d.fault == f"hard force limit: true Fn {peak[k_trip]:.1f} N > {limit:g} N at t={t_end:.4f} s"
    assert d.status.startswith("fault: hard force limit") and d.exit_code != 0
    assert not d.watchdog_trip and d.counts["safe_reaction"] >= 1
    # the safe reaction from the next cycle on, for retract_time_s + 0.1 s of plant time
    post = round((d.cfg.safety.retract_time_s + 0.1) / d.Ts)
    assert abs(d.rec.n_rows - (k_trip + 1 + post)) <= 1
