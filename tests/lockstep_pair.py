"""The live pair in one process, lockstep: the real PlantDaemon (PlantNode's steps) and the real
ControllerDaemon (ControllerCycle.on_message), exchanging JointState / TorqueCommand / Heartbeat through the
loopback Transport pair (the real codec, MAC, InboundFilter and fault injection) on one fake clock. No
sleeping, no threads: the same config and faults (seeded) give the same counts, cycle for cycle.

What is the live daemons' own code here: every decision (the plant's mailbox, miss policy, watchdog, trips,
safe reaction, DONE phase; the controller's gate, law, safe stop, CMD_FINAL). What the harness does instead of
the processes: the pairing (a heartbeat each way), the clock, and the waits: the live plant's priming loop
(re-send sample 0 every PRIME_RESEND_S until answered) and its wait for the answer within the cycle, the live
controller's blocking recv.

Cycle k at t = k T: plant.tick(k) (drain, close cycle k - 1, supervise, choose the torque, publish state k,
one period of physics); at t = k T + transit the controller takes what has arrived and answers; then the plant
drains (its wait for the answer, which the live loop does until the next deadline).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.daemon import ControllerDaemon
from hil_core.config import Config
from plant_emulator.daemon import PRIME_RESEND_S, PlantDaemon
from plant_emulator.node import DONE_CYCLES
from plant_emulator.records import TIMESERIES_COLUMNS
from protocol.faults import FaultConfig
from protocol.loopback import loopback_pair
from protocol.messages import STATUS_OK
from protocol.security import Authenticator
from protocol.transport import InboundFilterConfig

COL = {c: i for i, c in enumerate(TIMESERIES_COLUMNS)}
NOWHERE = Path("/nonexistent")  # the daemons write nothing unless asked (write_outputs)


class FakeClock:
    def __init__(self) -> None:
        self.ns = 0

    def __call__(self) -> int:
        return self.ns

    def seconds(self) -> float:
        return self.ns * 1e-9


@dataclass
class PairRun:
    plant: PlantDaemon
    controller: ControllerDaemon
    primed: bool
    cycles_run: int  # plant cycles that ran (a stop ends the loop early)
    prime_sends: int  # sample-0 states the plant published before one was answered
    commands_in_flight: int  # still delayed inside the controller's fault injector at the end

    @property
    def rows(self) -> np.ndarray:
        return self.plant.rec.rows[: self.plant.rec.n_rows]

    @property
    def Fn(self) -> np.ndarray:
        return self.rows[:, COL["Fn"]]

    @property
    def applied(self) -> list[int]:
        """Per cycle: the state seq whose answer drove it (-1: none; the start-up hold, a held or a substitute
        torque). Primed with one send, state seq k is cycle k's."""
        return [int(x) for x in self.rows[:, COL["cmd_state_seq"]]]

    @property
    def counts(self) -> dict:
        c = dict(self.plant.counts)
        flags = self.rows[:, COL["flags"]]
        c["startup_hold"] = int(np.sum((self.rows[:, COL["cmd_state_seq"]] == -1) & (flags == 0)))
        c["stale_states"] = self.controller.gate.stale_states
        c["skipped_states"] = self.controller.gate.skipped_states
        c.update(self.controller.counts)
        return c

    @property
    def plant_misses(self) -> int:
        return self.plant.mon.misses

    @property
    def longest_miss_run(self) -> int:
        return self.plant.mon.max_consecutive_misses


def run_pair(cfg: Config, cycles: int | None = None, *, plant_faults: FaultConfig | None = None,
             controller_faults: FaultConfig | None = None, transit_s: float = 0.0002, prime_timeout_s: float = 0.1,
             done_phase: bool = True, auth: Authenticator | None = None,
             before_cycle: Callable[[int, PlantDaemon, ControllerDaemon], None] | None = None,
             after_tick: Callable[[int, PlantDaemon], None] | None = None, state_seq_base: int | None = 0,
             tap: list[bytes] | None = None, plant_tap: list[bytes] | None = None) -> PairRun:
    """Prime, then up to `cycles` plant cycles (all of the scenario by default), then (if the scenario ran to
    its end) the DONE phase until the controller's CMD_FINAL. before_cycle(k, plant, controller), if given,
    runs before each plant cycle (e.g. a stop request: what the signal handler sets); after_tick(k, plant)
    right after the plant published state k, before the controller answers (e.g. an intruder's frames).
    state_seq_base: the plant's first state seq (0: state seq k is cycle k's; None: random, as a live plant
    process). tap, plant_tap: every item the controller's (plant's) transport writes (encoded, tagged, the
    session handshake's too) is appended to it."""
    clock = FakeClock()
    transit_ns = int(round(transit_s * 1e9))
    t = cfg.transport
    plant_t, ctrl_t = loopback_pair(
        plant_filter=InboundFilterConfig(peer_sender_id=t.controller_sender_id),
        controller_filter=InboundFilterConfig(peer_sender_id=t.plant_sender_id),
        plant_faults=plant_faults, controller_faults=controller_faults, clock=clock.seconds, auth=auth)
    plant = PlantDaemon(cfg, NOWHERE, clock_ns=clock, state_seq_base=state_seq_base)
    ctrl = ControllerDaemon(cfg, NOWHERE, clock_ns=clock)
    plant.use_transport(plant_t)  # as PlantDaemon.open does
    ctrl.transport = ctrl_t
    for transport, into in ((ctrl_t, tap), (plant_t, plant_tap)):
        if into is not None:
            def tapped(item: bytes, write=transport._write, into=into) -> None:
                into.append(item)
                write(item)

            transport._write = tapped

    def pump() -> None:
        plant_t.pump_due(), ctrl_t.pump_due()  # each writes its own delayed sends that fell due

    def controller_at(t_ns: int) -> None:
        """The controller takes what has arrived by t_ns (its blocking recv in the live loop)."""
        clock.ns = max(clock.ns, t_ns)
        pump()
        if not ctrl.running:  # the controller process has ended: what still comes reaches nobody
            while ctrl_t.recv(0.0) is not None:
                pass
            return
        ctrl._heartbeat_due()  # as every pass of its loop does
        while (msg := ctrl_t.recv(0.0)) is not None:
            if ctrl.on_message(msg):
                break

    # pairing, as the handshakes do: a heartbeat each way
    ctrl._send_heartbeat(STATUS_OK)
    plant._send_heartbeat(STATUS_OK)
    plant.drain()
    controller_at(transit_ns)
    ctrl.gate.begin(clock.ns)
    # priming, as the live plant's _prime: sample 0, re-sent every PRIME_RESEND_S until answered
    primed, sends, last_send = False, 0, 0
    step_ns = int(round(cfg.control.period_s * 1e9))
    t_prime = clock.ns
    while not primed and clock.ns - t_prime <= prime_timeout_s * 1e9:
        if sends == 0 or clock.ns - last_send >= PRIME_RESEND_S * 1e9:
            plant.prime_send()
            sends, last_send = sends + 1, clock.ns
        controller_at(clock.ns + transit_ns)
        pump()
        primed = plant.prime_poll()
        if not primed:
            clock.ns += step_ns
    run = PairRun(plant, ctrl, primed, 0, sends, 0)
    if not primed:
        return _finish(run, ctrl_t)
    n = plant.n_cycles if cycles is None else min(cycles, plant.n_cycles)
    t0 = clock.ns + step_ns
    plant.begin_loop()
    for k in range(n):
        clock.ns = t0 + k * plant.period_ns
        if before_cycle is not None:
            before_cycle(k, plant, ctrl)
        pump()
        if not plant.tick(k, clock.ns, 0.0):
            break
        run.cycles_run = k + 1
        if after_tick is not None:
            after_tick(k, plant)
        controller_at(clock.ns + transit_ns)
        pump()
        plant.drain()
    completed = run.cycles_run == plant.n_cycles
    plant.end_loop(completed)
    if completed and plant.fault is None and done_phase:
        for i in range(DONE_CYCLES):
            clock.ns = t0 + (plant.n_cycles + i) * plant.period_ns
            pump()
            if not plant.done_tick(i):
                break
            controller_at(clock.ns + transit_ns)
            pump()
        plant.drain()
    return _finish(run, ctrl_t)


def _finish(run: PairRun, ctrl_t) -> PairRun:
    run.commands_in_flight = ctrl_t._faults.pending() if ctrl_t._faults is not None else 0
    return run
