"""The live pair in one process: the real PlantDaemon and ControllerDaemon, lockstep on a fake clock through the
loopback transport (tests/lockstep_pair.py). Every fault is seeded, so every count is exact."""

import numpy as np
import pytest

from controller.records import RECORDER_COLUMNS
from grind.sim import simulate
from hil_core.config_load import load_config
from plant_emulator.drive import CommandMailbox, KnSwitchLatency, MissPolicy, Post
from protocol.faults import FaultConfig
from protocol.messages import CMD_FINAL, CMD_SAFE_STOP
from tests.conftest import CONFIGS
from tests.lockstep_pair import run_pair

CYCLES = 400


def config(*sets):
    return load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", *sets])


@pytest.fixture(scope="module")
def cfg():
    return config()


def controller_flags(run) -> np.ndarray:
    snap = run.controller.rec.recorder.snapshot()
    return snap[:, RECORDER_COLUMNS.index("cmd_flags")].astype(int)


def test_clean_run_is_the_offline_simulator_exactly_and_ends_on_cmd_final(cfg):
    run = run_pair(cfg)
    sim = simulate(cfg)
    np.testing.assert_array_equal(run.Fn, sim.rec["Fn"])  # every cycle of the scenario, bit for bit
    c = run.counts
    n = run.plant.n_cycles
    assert run.prime_sends == 1 and run.cycles_run == n
    assert c["commands_applied"] == n - 1 and c["startup_hold"] == 1
    assert c["held_last"] == c["substitute_hold"] == c["late_commands"] == run.plant_misses == 0
    assert run.applied[1:] == list(range(n - 1))  # cycle k applies the answer to state k - 1
    # the DONE state is answered with CMD_FINAL: both end ok
    assert run.controller.done and c["commands_sent"] == n + 1
    assert (run.plant.status, run.plant.exit_code) == ("ok", 0)
    assert (run.controller.status, run.controller.exit_code) == ("ok", 0)


def test_dropped_commands_are_held_once_then_substituted(cfg):
    run = run_pair(cfg, CYCLES, controller_faults=FaultConfig(drop_pct=10.0, seed=3))
    c = run.counts
    answered = c["commands_applied"] + c["startup_hold"]  # answers that reached the plant (all in time)
    lost = c["commands_sent"] - answered
    assert lost == 40 and c["commands_sent"] == CYCLES
    # one lost answer = one cycle without its command, a plant miss; every answer that got through applied
    assert c["held_last"] + c["substitute_hold"] == lost == run.plant_misses
    assert c["commands_applied"] == CYCLES - 1 - lost
    runs = "".join("x" if a == -1 else "." for a in run.applied[1:])
    assert c["held_last"] == runs.count(".x") + runs.startswith("x") == 35  # the first cycle of each gap
    assert run.longest_miss_run == max(len(g) for g in runs.split(".")) == 3
    assert run.plant.status == run.controller.status == "ok"


def test_duplicates_are_rejected_by_seq_and_never_applied_twice(cfg):
    run = run_pair(cfg, CYCLES, controller_faults=FaultConfig(duplicate_pct=30.0, seed=1))
    dup = run.controller.transport.fault_stats["duplicated"]
    assert dup == 130
    # every duplicated command is rejected as an old seq; a duplicated seq-0 heartbeat (the pairing one)
    # is taken as a restart announcement instead (the replay trade-off of protocol.transport.InboundFilter)
    assert run.plant.transport.rejects == {"seq": dup - 1}
    assert run.counts["commands_applied"] == CYCLES - 1 and run.plant_misses == 0
    applied = [a for a in run.applied if a >= 0]
    assert len(applied) == len(set(applied))


def test_answers_later_than_a_period_are_late_and_the_watchdog_trips(cfg):
    run = run_pair(cfg, 50, controller_faults=FaultConfig(delay_s=0.0015))
    c = run.counts
    # the answer to state k arrives at k T + 1.7 ms, after cycle k + 1 chose its torque: late, never applied.
    # Cycle 0 holds the priming answer, cycle 1 applies it; then one held cycle and substitutes until the
    # watchdog (plant.watchdog_s = 20 ms = 20 cycles since the last valid command, cycle 0) trips at cycle 20
    assert c["startup_hold"] == 1 and c["commands_applied"] == 1 and c["held_last"] == 1
    assert c["substitute_hold"] == 17 and c["safe_reaction"] == 50 - 20
    assert c["late_commands"] == 18 and run.plant_misses == run.longest_miss_run == 20
    assert run.plant.status.startswith("fault: watchdog: no valid command for 20 ms")
    # the controller answers the first faulted state with CMD_FINAL and stops: the plant tripped
    assert c["fault_states"] == 1 and run.controller.exit_code == 3
    assert run.controller.status.startswith("fault: the plant tripped (watchdog")


def test_reordered_answers_cost_one_cycle_each(cfg):
    run = run_pair(cfg, CYCLES, controller_faults=FaultConfig(reorder_pct=10.0, seed=5))
    reordered = run.controller.transport.fault_stats["reordered"]
    assert reordered == 39
    c = run.counts
    # a held answer is written right after its successor: the filter rejects it as an old seq; when the
    # successor was held too, the first one goes out in order but after its cycle: late
    seq = run.plant.transport.rejects["seq"]
    assert (seq, c["late_commands"]) == (36, 3) and seq + c["late_commands"] == reordered
    assert c["held_last"] + c["substitute_hold"] == reordered == run.plant_misses
    assert c["commands_applied"] == CYCLES - 1 - reordered


def test_stale_states_are_never_computed_on_so_the_plant_never_starts():
    run = run_pair(config("safety.max_state_age_s=0.002"), 60, plant_faults=FaultConfig(delay_s=0.003),
                   prime_timeout_s=0.1)
    c = run.counts
    # every priming state (one per 10 ms for 100 ms) arrives 3 ms old: none computed on, none answered
    assert not run.primed and run.prime_sends == 10
    assert c["stale_states"] == 9 and c["commands_sent"] == 0  # the tenth is still on its way
    # 3 ms on the wire, taken at the harness's next poll (the live plant's priming loop polls every 2 ms)
    assert run.controller.gate.stale_text() == "all 9 states since the last computed one stale (age 3.8 ms > 2 ms)"


def test_a_controller_that_gives_up_on_stale_states_tells_the_priming_plant_why():
    """The controller gave up (all states stale) and the plant noticed only at its 10 s start-up
    timeout. Its FAULT heartbeat carries the reason; the priming plant takes it (the live _prime then ends
    the session at once, test_plant_steps)."""
    run = run_pair(config("safety.max_state_age_s=0.002", "timing.consecutive_miss_limit_s=0.02"), 60,
                   plant_faults=FaultConfig(delay_s=0.003), prime_timeout_s=0.5)
    assert not run.primed and run.controller.safe_stop is not None
    why = run.plant.peer_gave_up
    assert why is not None and "consecutive misses" in why and "stale (age 3." in why and "> 2 ms)" in why, why


def test_a_controller_frozen_less_than_the_watchdog_costs_one_unbroken_miss_run(cfg):
    run = run_pair(cfg, 200, controller_faults=FaultConfig(freeze_at_s=0.05, freeze_for_s=0.015))
    assert run.controller.transport.fault_stats["frozen"] == 15
    c = run.counts
    assert run.longest_miss_run == run.plant_misses == 15
    assert c["held_last"] == 1 and c["substitute_hold"] == 14 and c["safe_reaction"] == 0
    assert run.plant.status == run.controller.status == "ok"


def test_a_controller_frozen_past_the_watchdog_trips_the_plant_which_holds_safe(cfg):
    run = run_pair(cfg, CYCLES, controller_faults=FaultConfig(freeze_at_s=0.05, freeze_for_s=0.03))
    c = run.counts
    # 19 missed cycles then the trip (20 cycles since the last valid command); the safe reaction runs for
    # retract_time_s + 0.1 s (301 cycles) and the session ends: the controller's heartbeats were frozen too
    assert run.longest_miss_run == run.plant_misses == 19
    assert c["held_last"] == 1 and c["substitute_hold"] == 17 and c["safe_reaction"] == 301
    assert run.cycles_run == c["commands_applied"] + 1 + 1 + 17 + 301 == 369
    assert run.plant.status.startswith("peer lost: watchdog: no valid command for 20 ms")
    assert run.plant.exit_code == 4
    # the controller's first faulted state after the freeze: CMD_FINAL | CMD_SAFE_STOP, then it stops
    assert c["fault_states"] == 1 and run.controller.exit_code == 3


def test_hard_force_limit_trips_the_plant_in_the_cycle_it_is_crossed():
    run = run_pair(config("safety.hard_force_limit_N=100"))
    c = run.counts
    trip = run.plant.fault
    assert trip.startswith("hard force limit: true Fn 100.5 N > 100 N at t=0.7040 s")
    k_trip = int(np.argmax(run.rows[:, 9] > 100.0))  # the first cycle whose true Fn exceeds the limit
    assert run.rows[k_trip - 1, 9] <= 100.0 < run.rows[k_trip, 9]
    assert c["commands_applied"] == 703 and c["safe_reaction"] == 301
    assert (run.plant.exit_code, run.controller.exit_code) == (3, 3)
    assert run.controller.status == f"fault: the plant tripped ({trip})"


def test_sigterm_on_the_controller_retracts_for_retract_time_then_final(cfg):
    def sigterm(k, plant, controller):
        if k == 100:
            controller.stop_requested = "SIGTERM"  # what the signal handler sets

    run = run_pair(cfg, before_cycle=sigterm)
    flags = controller_flags(run)
    # the safe stop begins on state 100 (t = 0.100 s): CMD_SAFE_STOP on every answer for retract_time_s
    # (states 100..300), the last one CMD_FINAL too
    assert run.controller.safe_stop_t == pytest.approx(0.100)
    assert int(np.sum((flags & CMD_SAFE_STOP) > 0)) == 201 and int(np.sum((flags & CMD_FINAL) > 0)) == 1
    assert (flags[-1] & (CMD_FINAL | CMD_SAFE_STOP)) == CMD_FINAL | CMD_SAFE_STOP
    assert (run.controller.status, run.controller.exit_code) == ("interrupted (SIGTERM)", 130)
    # the plant honours CMD_FINAL (it answers a state it sent) in the next cycle: trip, safe hold, session over;
    # an announced stop, not a lost peer: the plant ends cleanly
    assert run.plant.status == "ended early: controller stopped before the end (CMD_FINAL|CMD_SAFE_STOP at t=0.3010 s)"
    assert run.plant.exit_code == 0
    assert run.counts["commands_applied"] == 300 and run.counts["safe_reaction"] == 301 and run.cycles_run == 602


def test_mailbox_rules():
    mb = CommandMailbox(delay=1)
    assert mb.post(0, "c0", 0) is Post.ACCEPTED
    assert mb.post(0, "again", 0) is Post.DUPLICATE
    assert mb.post(2, "c2", 1) is Post.FUTURE
    assert mb.post(None, "x", 1) is Post.UNKNOWN
    assert mb.choose(0) == ("c0", True)  # start-up hold
    assert mb.post(1, "c1", 1) is Post.ACCEPTED
    assert mb.choose(1) == ("c0", False)
    assert mb.post(0, "late dup", 2) is Post.DUPLICATE  # applied already
    assert mb.choose(2) == ("c1", False)
    assert mb.post(2, "c2 late", 3) is Post.ACCEPTED
    assert mb.choose(3) == ("c2 late", False)
    assert mb.choose(4) == (None, False)  # no answer to state 3
    assert mb.post(3, "c3 too late", 4) is Post.LATE
    mb.post(4, "c4", 4)
    mb.clear()
    assert mb.choose(5) == (None, False)


def test_mailbox_controller_clock_applies_the_newest_new_answer():
    mb = CommandMailbox(delay=1, mode="controller")
    assert mb.post(3, "c3", 4) is Post.ACCEPTED
    assert mb.post(2, "c2", 4) is Post.SUPERSEDED
    assert mb.post(4, "c4", 4) is Post.ACCEPTED
    assert mb.choose(5) == ("c4", False)
    assert mb.choose(6) == (None, False)
    assert mb.post(4, "c4 again", 6) is Post.DUPLICATE


def test_miss_policy_holds_once_then_substitutes():
    m = MissPolicy()
    assert [m.miss() for _ in range(3)] == ["held_last", "substitute_hold", "substitute_hold"]
    m.hit()
    assert m.miss() == "held_last"


def test_kn_switch_latency_counts_cycles_and_times():
    kn = KnSwitchLatency(F_nmax=150.0, hysteresis_N=0.0, timeout_cycles=100, budget_us=2000.0)
    kn.sample(10, 149.0, 10_000_000)
    kn.applied(10, False, 10_000_100)
    kn.sample(11, 151.0, 11_000_000)  # crossing at cycle 11
    kn.applied(11, False, 11_000_100)
    kn.sample(12, 155.0, 12_000_000)
    kn.applied(12, True, 12_000_050)  # one cycle later
    kn.sample(13, 140.0, 13_000_000)
    kn.sample(20, 160.0, 20_000_000)  # second crossing, never answered
    for k in range(20, 122):
        kn.applied(k, False, k * 1_000_000)
    s = kn.summary()
    assert s["events"] == 1 and s["unanswered"] == 1
    assert s["p50_cycles"] == 1 and s["max_us"] == pytest.approx(1000.1)
    assert s["over_budget"] == 0


@pytest.mark.parametrize("sets", [["plant.preset=industrial"], ["plant.preset=industrial", "plant.kernel=python"]])
def test_industrial_plant_live_is_the_offline_simulator_exactly(sets):
    """Every element on (the sensor chain, two-mass joints read on the motor side, ...): the live pair and
    `grind sim` still agree bit for bit, compiled or pure-Python kernel."""
    cfg = config("scenario.pass_duration_s=0.3", *sets)
    run = run_pair(cfg)
    sim = simulate(cfg)
    np.testing.assert_array_equal(run.Fn, sim.rec["Fn"])
    snap = run.controller.rec.recorder.snapshot()
    n = len(sim.rec["t"])  # the states of the scenario's cycles, then the DONE state
    for c in ("q1", "q2", "qd1", "qd2"):  # what the controller was sent: the motor-side encoders
        np.testing.assert_array_equal(snap[:n, RECORDER_COLUMNS.index(c)], sim.rec[c])
    assert np.any(sim.rec["q1"] != sim.rec["q1"][0])


def test_the_compiled_kernel_is_ready_before_the_first_cycle(tmp_path, monkeypatch):
    """Building the plant compiles (or loads) the kernel for the types the loop calls it with: the live cycles
    add no specialisation (no compile inside the loop). numba's JIT here (an empty cache: no module built
    ahead of time, whose one signature is fixed when it is built)."""
    pytest.importorskip("numba")
    from plant_emulator import kernel as kn
    from plant_emulator import plant

    monkeypatch.setenv("GRIND_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setattr(kn, "_compiled", {})
    monkeypatch.setattr(plant, "_warmed_up", set())
    cfg = config("scenario.pass_duration_s=0.1", "plant.preset=industrial")
    from plant_emulator.plant import PlantModel

    model = PlantModel.from_config(cfg)
    assert model.kernel_name == "compiled"
    before = list(model.kernel.signatures)
    assert len(before) == 1
    run = run_pair(cfg)
    assert run.plant.model.kernel is model.kernel  # one compiled kernel per process
    assert list(model.kernel.signatures) == before


def test_cycle_parts_time_every_cycle_and_change_no_result(cfg):
    """plant.cycle_parts: every cycle's parts recorded (the put split from the encode), the same run otherwise."""
    timed = run_pair(config("plant.cycle_parts=true"), CYCLES)
    plain = run_pair(cfg, CYCLES)
    np.testing.assert_array_equal(timed.Fn, plain.Fn)
    assert timed.counts == plain.counts
    parts = timed.plant.metrics()["timing"]["cycle_parts"]
    assert parts["cycles"] == CYCLES
    assert "cycle_parts" not in plain.plant.metrics()["timing"]
    from plant_emulator.cycle_parts import PARTS

    assert set(PARTS) | {"total", "cycles"} == set(parts)
    # the loopback transport's write is a real call: timed apart from the encode
    assert parts["put"]["mean"] > 0.0 and parts["encode"]["mean"] > 0.0
    from plant_emulator.cycle_parts import COMPUTE_PARTS

    assert parts["total"]["mean"] == pytest.approx(sum(parts[p]["mean"] for p in COMPUTE_PARTS), abs=0.1)


def test_the_industrial_run_with_the_hand_over_bleed_is_the_offline_simulator_exactly():
    """The industrial configuration (the touch-off, the hand-over bleed and its restore on, two passes): the live
    controller reads the plant's time in whole ns off the wire, and the offline simulator hands the law the same
    time, so the bleed's and the restore's windows after the touch-off end on the same cycle in both, and every
    cycle of the run is the same to the bit."""
    cfg = load_config(CONFIGS / "case3_1khz_force_limit_industrial.yaml")
    assert cfg.control.registration.handover_integral_bleed_restore_s is not None and cfg.scenario.passes == 2
    run = run_pair(cfg)
    sim = simulate(cfg)
    np.testing.assert_array_equal(run.Fn, sim.rec["Fn"])
    assert run.controller.status == "ok"
