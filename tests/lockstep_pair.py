"""The live pair's decisions, lockstep in one process: the plant's drive (CommandMailbox + MissPolicy +
the true physics) and the controller's law, exchanging JointState / TorqueCommand through a loopback
Transport pair (the real codec, InboundFilter and fault injection) on an injected clock.

Cycle k: the plant drains its inbound queue (answers filed by the cycle of the state they answer),
chooses the torque for k, publishes state k at t = k T, and integrates; the controller receives at
t = k T + transit, computes, answers. Deterministic: the same faults (seeded) give the same counts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from controller.daemon import ControllerDaemon
from hil_core.config import Config
from plant_emulator.drive import CommandMailbox, MissPolicy, Post
from plant_emulator.plant import PlantData, PlantModel, measure_force, step
from protocol.faults import FaultConfig
from protocol.loopback import loopback_pair
from protocol.messages import ROLE_CONTROLLER, ROLE_PLANT, Heartbeat, JointState, TorqueCommand
from protocol.transport import InboundFilterConfig

PLANT_ID, CTRL_ID = 1, 2


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@dataclass
class PairRun:
    Fn: list[float] = field(default_factory=list)
    applied: list[int] = field(default_factory=list)  # cycle whose answer drove each cycle (-1: none)
    counts: dict = field(default_factory=lambda: {
        "commands_applied": 0, "startup_hold": 0, "held_last": 0, "substitute_hold": 0, "late_commands": 0,
        "duplicate_answers": 0, "future_state_seq": 0, "stale_states": 0, "commands_sent": 0})
    longest_miss_run: int = 0
    commands_in_flight: int = 0  # still delayed inside the controller's fault injector at the end
    plant_rejects: dict = field(default_factory=dict)
    controller_rejects: dict = field(default_factory=dict)
    plant_faults: dict | None = None
    controller_faults: dict | None = None
    controller: object = None  # the ControllerDaemon that ran (its monitor, gate, records)


def run_pair(cfg: Config, cycles: int, *, plant_faults: FaultConfig | None = None,
             controller_faults: FaultConfig | None = None, transit_s: float = 0.0002,
             max_state_age_s: float | None = None) -> PairRun:
    Ts = cfg.control.period_s
    clock = FakeClock()
    plant_t, ctrl_t = loopback_pair(
        plant_filter=InboundFilterConfig(peer_sender_id=CTRL_ID), controller_filter=InboundFilterConfig(
            peer_sender_id=PLANT_ID), plant_faults=plant_faults, controller_faults=controller_faults, clock=clock)
    model, data = PlantModel.from_config(cfg), PlantData(PlantModel.from_config(cfg), cfg)
    # the real controller (controller.cycle.ControllerCycle's decisions), on the fake clock
    ctrl_cfg = cfg if max_state_age_s is None else cfg.model_copy(
        update={"safety": cfg.safety.model_copy(update={"max_state_age_s": max_state_age_s})})
    ctrl = ControllerDaemon(ctrl_cfg, Path("/nonexistent"), clock_ns=lambda: int(round(clock.t * 1e9)))
    ctrl.transport = ctrl_t
    mailbox = CommandMailbox(cfg.plant.command_delay_cycles)
    misses = MissPolicy()
    run = PairRun()
    # pairing, as the daemons' handshake does
    ctrl_t.send(Heartbeat(CTRL_ID, 0, 0, ROLE_CONTROLLER, 1))
    plant_t.send(Heartbeat(PLANT_ID, 0, 0, ROLE_PLANT, 1))
    plant_t.recv(0.0), ctrl.on_message(ctrl_t.recv(0.0))
    ctrl.gate.begin(0)
    tau = (0.0, 0.0)
    miss_run = 0

    def publish_state(k: int) -> None:
        fx, fy = measure_force(model, data)
        plant_t.send(JointState(PLANT_ID, k, int(round(data.t * 1e9)), int(round(clock.t * 1e9)),
                                (data.q1, data.q2), (data.qd1, data.qd2), (fx, fy)))

    def controller_cycle(t: float) -> None:
        clock.t = t
        plant_t.pump_due(), ctrl_t.pump_due()  # each writes its own delayed sends that fell due
        while (msg := ctrl_t.recv(0.0)) is not None:  # the real controller's step: gate, law, command out
            if ctrl.on_message(msg):
                return

    def plant_drain(k: int) -> None:
        plant_t.pump_due(), ctrl_t.pump_due()
        while (msg := plant_t.recv(0.0)) is not None:
            if type(msg) is TorqueCommand:
                posted = mailbox.post(msg.state_seq if msg.state_seq <= k else k + 1, msg, k)
                if posted is not Post.ACCEPTED:
                    run.counts[posted.value] += 1

    # priming, as the live plant does: sample 0 is answered before cycle 0 starts
    publish_state(0)
    controller_cycle(transit_s)
    for k in range(cycles):
        clock.t = k * Ts
        plant_drain(k)
        cmd, startup = mailbox.choose(k)
        if cmd is not None:
            misses.hit()
            miss_run = 0
            tau = cmd.tau
            run.counts["startup_hold" if startup else "commands_applied"] += 1
            run.applied.append(-1 if startup else cmd.state_seq)
        else:
            run.counts[misses.miss()] += 1  # the tests compare counts; the torque held is the last one
            miss_run += 1
            run.longest_miss_run = max(run.longest_miss_run, miss_run)
            run.applied.append(-1)
        if k > 0:
            publish_state(k)
        run.Fn.append(data.Fn)
        controller_cycle(k * Ts + transit_s)
        step(model, data, tau[0], tau[1])
    plant_drain(cycles)  # what arrived after the last cycle is counted too
    run.commands_in_flight = ctrl_t._faults.pending() if ctrl_t._faults is not None else 0
    run.counts["stale_states"] = ctrl.gate.stale_states
    run.counts["commands_sent"] = ctrl.counts["commands_sent"]
    run.controller = ctrl
    run.plant_rejects, run.controller_rejects = dict(plant_t.rejects), dict(ctrl_t.rejects)
    run.plant_faults, run.controller_faults = plant_t.fault_stats, ctrl_t.fault_stats
    return run
