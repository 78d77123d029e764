"""The drive's decisions under faults, in one process, deterministic (tests/lockstep_pair.py)."""

import numpy as np
import pytest

from grind.sim import simulate
from hil_core.config import load_config
from plant_emulator.drive import CommandMailbox, KnSwitchLatency, MissPolicy, Post
from protocol.faults import FaultConfig
from tests.conftest import CONFIGS
from tests.lockstep_pair import run_pair

CYCLES = 400


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1"])


def test_clean_wire_matches_the_offline_simulator_exactly(cfg):
    run = run_pair(cfg, CYCLES)
    sim = simulate(cfg)
    np.testing.assert_array_equal(np.array(run.Fn), sim.rec["Fn"][:CYCLES])
    c = run.counts
    assert c["commands_applied"] == CYCLES - 1 and c["startup_hold"] == 1
    assert c["held_last"] == c["substitute_hold"] == c["late_commands"] == 0
    assert run.applied[1:] == list(range(CYCLES - 1))  # cycle k applies the answer to state k - 1


def test_dropped_commands_are_held_once_then_substituted(cfg):
    run = run_pair(cfg, CYCLES, controller_faults=FaultConfig(drop_pct=10.0, seed=3))
    dropped = run.controller_faults["dropped"]
    c = run.counts
    assert dropped > 20
    # one lost answer = one cycle without its command; every answer that got through was applied
    assert c["held_last"] + c["substitute_hold"] == dropped
    assert c["commands_applied"] == CYCLES - 1 - dropped
    runs = "".join("x" if a == -1 else "." for a in run.applied[1:])
    assert c["held_last"] == runs.count(".x") + runs.startswith("x")  # the first cycle of each gap


def test_duplicates_are_rejected_by_seq_and_never_applied_twice(cfg):
    run = run_pair(cfg, CYCLES, controller_faults=FaultConfig(duplicate_pct=30.0, seed=1))
    dup = run.controller_faults["duplicated"]
    assert dup > 50
    # every duplicated command is rejected as an old seq; a duplicated seq-0 heartbeat (the pairing one)
    # is taken as a restart announcement instead (the replay trade-off of protocol.transport.InboundFilter)
    assert dup - 1 <= run.plant_rejects.get("seq", 0) <= dup
    assert run.counts["commands_applied"] == CYCLES - 1
    applied = [a for a in run.applied if a >= 0]
    assert len(applied) == len(set(applied))


def test_answers_later_than_a_period_are_late_and_never_applied(cfg):
    run = run_pair(cfg, 50, controller_faults=FaultConfig(delay_s=0.0015))
    c = run.counts
    # the answer to state k arrives at k T + 1.7 ms: after cycle k + 1's torque was chosen
    assert c["commands_applied"] == 0
    # (with no torque applied the arm sags and some answers exceed tau_max: rejected on the wire)
    assert c["late_commands"] + run.plant_rejects.get("range", 0) == c["commands_sent"] - run.commands_in_flight
    assert c["held_last"] == 1 and c["substitute_hold"] == 49


def test_reordered_answers_cost_one_cycle_each(cfg):
    run = run_pair(cfg, CYCLES, controller_faults=FaultConfig(reorder_pct=10.0, seed=5))
    reordered = run.controller_faults["reordered"]
    assert reordered > 20
    c = run.counts
    # a held answer is written right after its successor: the filter rejects it as an old seq; when the
    # successor was held too, the first one goes out in order but after its cycle: late
    lost = run.plant_rejects.get("seq", 0) + c["late_commands"]
    assert reordered - 1 <= lost <= reordered
    assert c["held_last"] + c["substitute_hold"] == lost
    assert c["commands_applied"] == CYCLES - 1 - lost


def test_stale_states_are_never_computed_on(cfg):
    run = run_pair(cfg, 60, plant_faults=FaultConfig(delay_s=0.003), max_state_age_s=0.002)
    c = run.counts
    # the first state arrives after 3 ms, then one per cycle, every one too old to compute on
    assert c["commands_sent"] == 0 and c["stale_states"] >= 60 - 4
    assert c["commands_applied"] == 0 and run.longest_miss_run == 60


def test_frozen_controller_gives_one_unbroken_miss_run(cfg):
    run = run_pair(cfg, 200, controller_faults=FaultConfig(freeze_at_s=0.05, freeze_for_s=0.03))
    assert run.controller_faults["frozen"] == 30
    assert run.longest_miss_run == 30
    assert run.counts["held_last"] == 1 and run.counts["substitute_hold"] == 29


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
