"""The real PlantDaemon driven through its steps (PlantNode's docstring), on a fake clock, against a scripted
controller (the real law) over protocol/loopback.py: exact counts, no sleeping, no threads."""

import pytest
from conftest import CONFIGS

from controller.law import RobotState, make_law
from hil_core.config_load import load_config
from plant_emulator.daemon import PlantDaemon
from plant_emulator.node import DONE_CYCLES
from plant_emulator.records import RTT_COL
from plant_emulator.torque import DriveTorque
from protocol.loopback import loopback_pair
from protocol.messages import CMD_FINAL, FLAG_DONE, JointState, TorqueCommand
from protocol.transport import InboundFilterConfig

TRANSIT_NS = 150_000


class Clock:
    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


def run(tmp_path, answer=lambda seq: True, drain=True, sets=(), resends=0):
    """Prime, every cycle, the DONE states; the controller answers the state `seq` when answer(seq)."""
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "workpiece.length_mm=16", *sets])
    clock = Clock()
    p_t, c_t = loopback_pair(plant_filter=InboundFilterConfig(peer_sender_id=cfg.transport.controller_sender_id),
                             controller_filter=InboundFilterConfig(peer_sender_id=cfg.transport.plant_sender_id),
                             clock=lambda: clock.ns * 1e-9)
    d = PlantDaemon(cfg, tmp_path, clock_ns=clock, state_seq_base=0)
    d.use_transport(p_t)
    law, sent = make_law(cfg), [0]

    def controller():
        while (m := c_t.recv(0.0)) is not None:
            if type(m) is not JointState or not answer(m.seq):
                continue
            out = law(RobotState(m.plant_time_ns * 1e-9, *m.q, *m.qdot, *m.force_N), cfg.control.period_s)
            clock.ns += TRANSIT_NS
            c_t.send(TorqueCommand(cfg.transport.controller_sender_id, sent[0], m.seq, m.send_time_ns, clock.ns,
                                   (out.tau1, out.tau2), out.kn, CMD_FINAL if m.flags & FLAG_DONE else 0))
            sent[0] += 1

    for _ in range(resends):  # priming states the controller does not answer
        d.prime_send()
        c_t.recv(0.0)
        assert not d.prime_poll()
        clock.ns += 10_000_000
    d.prime_send()
    controller()
    assert d.prime_poll() and d.answers.prime_seq == resends  # the state just sent, answered
    t0 = clock.ns
    d.begin_loop()
    completed = True
    for k in range(d.n_cycles):
        clock.ns = max(clock.ns, t0 + k * d.period_ns)
        if not d.tick(k, clock.ns, 0.0):
            completed = False
            break
        controller()
        if drain:
            d.drain()
    d.end_loop(completed)
    if completed and d.fault is None:
        for i in range(DONE_CYCLES):
            clock.ns += d.period_ns
            if not d.done_tick(i):
                break
            controller()
    d.send_final_heartbeat()
    d.write_outputs()
    return d


def test_clean_wire_applies_every_answer_and_ends_on_cmd_final(tmp_path):
    d = run(tmp_path)
    n = d.n_cycles
    assert d.status == "ok" and d.exit_code == 0 and d.final_received is not None
    assert d.counts == {"commands_applied": n - 1, "held_last": 0, "substitute_hold": 0, "safe_reaction": 0,
                        "late_commands": 0, "duplicate_answers": 0, "future_state_seq": 0, "ignored_after_fault": 0,
                        "overrun_ticks": 0}
    assert d.mon.cycles == n and d.mon.misses == 0 and d.rec.n_rows == n
    assert d.rec.rows[:, RTT_COL].tolist() == [TRANSIT_NS * 1e-3] * n
    assert {p.name for p in tmp_path.iterdir()} == {"plant_metrics.json", "plant_timeseries.csv", "plant_profile.csv"}


def test_priming_re_sends_shift_the_cycle_seqs(tmp_path):
    d = run(tmp_path, answer=lambda seq: seq not in (2 + 100,), resends=2)  # cycle k's state: seq 2 + k
    assert d.answers.cycle_seq_base == 2 and d.counts["held_last"] == 1 and d.mon.misses == 1
    assert d.status == "ok" and d.rec.rows[0, RTT_COL] == TRANSIT_NS * 1e-3


@pytest.mark.parametrize("drain", [True, False])
def test_three_lost_answers_hold_once_then_substitute(tmp_path, drain):
    d = run(tmp_path, answer=lambda seq: seq not in (100, 101, 102), drain=drain)  # cycle k's state: seq k
    assert d.counts["held_last"] == 1 and d.counts["substitute_hold"] == 2
    assert d.counts["commands_applied"] == d.n_cycles - 1 - 3
    assert d.mon.misses == 3 and d.mon.max_consecutive_misses == 3 and d.status == "ok"


def test_frozen_controller_trips_the_watchdog_at_its_exact_cycle(tmp_path):
    d = run(tmp_path, answer=lambda seq: seq < 500)
    wc = d.watchdog_cycles
    assert wc == 20
    assert d.status.startswith("peer lost: watchdog: no valid command for 20 ms") and d.exit_code == 4
    assert d.counts["commands_applied"] == 500 and d.counts["held_last"] == 1
    assert d.counts["substitute_hold"] == wc - 3  # cycles 502 .. 498 + wc; the trip at cycle 499 + wc
    post_trip_cycles = round((d.cfg.safety.retract_time_s + 0.1) / d.Ts)
    assert abs(d.counts["safe_reaction"] - post_trip_cycles) <= 1
    assert (tmp_path / "flight_recorder_plant.csv").exists()


def test_drive_torque_trip_forgets_pending_answers(tmp_path):
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "workpiece.length_mm=16"])
    d = PlantDaemon(cfg, tmp_path, state_seq_base=0)
    drive: DriveTorque = d.drive
    cmd = TorqueCommand(2, 0, 0, 0, 0, (1.0, 2.0), 0.5, 0)
    drive.mailbox.post(0, cmd, 0)
    tau, a = drive.choose(0, d.data)  # start-up: the first answer, not counted as applied
    assert tau == (1.0, 2.0) and a.cmd_seq == -1 and a.kn == 0.5 and d.counts["commands_applied"] == 0
    drive.mailbox.post(1, cmd, 1)
    drive.trip(d.data)
    tau, a = drive.choose(2, d.data)
    assert a.flags and a.cmd_seq == -1 and d.counts["safe_reaction"] == 1 and not drive.mailbox.answers


def test_priming_ends_at_once_when_the_controller_gives_up_and_says_why(tmp_path):
    """The controller's FAULT heartbeat (e.g. every state stale) ends the plant's priming with its reason,
    not the 10 s start-up timeout later."""
    from protocol.messages import ROLE_CONTROLLER, STATUS_FAULT, Heartbeat

    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "workpiece.length_mm=16"])
    clock = Clock()

    def ticking() -> int:  # 1 ms per reading: without the fix the start-up timeout ends it, 10 s later
        clock.ns += 1_000_000
        return clock.ns

    p_t, c_t = loopback_pair(plant_filter=InboundFilterConfig(peer_sender_id=cfg.transport.controller_sender_id),
                             controller_filter=InboundFilterConfig(peer_sender_id=cfg.transport.plant_sender_id),
                             clock=lambda: clock.ns * 1e-9)
    d = PlantDaemon(cfg, tmp_path, clock_ns=ticking)
    d.use_transport(p_t)
    why = "21 consecutive misses: all 21 states since the last computed one stale (age 3.8 ms > 2 ms)"
    c_t.send(Heartbeat(cfg.transport.controller_sender_id, 5, clock.ns, ROLE_CONTROLLER, STATUS_FAULT,
                       extra={"status": why}))
    assert d._prime() is False
    assert d.status == f"peer lost: the controller gave up before answering the first state: {why}"
    assert d.exit_code == 4 and clock.ns < 0.1e9  # at once, on the fake clock
