"""The live plant's steps (PlantNode): the emulator's cycle on the node's clock, never blocking.

Cycle k: drain the inbound queue -> close cycle k - 1 (answered in time or missed) -> supervise -> the
torque (plant_emulator.torque: the answer to the state of cycle k - plant.command_delay_cycles, as the
offline simulator applies it, or the miss policies) -> send JointState k -> one period of physics -> the
records (plant_emulator.records) -> heartbeat / progress when due.

Trips (decided by plant_emulator.supervisor.PlantSupervisor): no valid command for plant.watchdog_s of
plant time (counted in cycles: a stall of the plant itself is not blamed on the controller), the
controller's CMD_FINAL before the scenario's end, or a true normal force above
safety.hard_force_limit_N (default 2 x F_nmax). Then the safe reaction (joint hold + retract, FLAG_FAULT),
every command ignored until re-armed, states published for the retract time + 0.1 s, and the session
ends (flight recorder dumped with the outputs; after an early CMD_FINAL, an announced stop, it ends cleanly:
exit 0, status "ended early: ..."). A command is applied at most once (dedupe by
state_seq). Plant time is cycle count x period: a stalled plant does not jump its physics, it is late.
plant_emulator.daemon.PlantDaemon is the live process around these steps.
"""

from __future__ import annotations

import logging
import math
import secrets
import time
from pathlib import Path

from hil_core.arm import forward_kinematics
from hil_core.config import Config, ConfigError, resolved_dict
from hil_core.node import RUNNING, ExitCode, Node, StopKind, session_dir_path
from hil_core.sdnotify import SdNotifier
from hil_core.timing import DeadlineMonitor, TimingConfig
from plant_emulator import cycle_parts as cp
from plant_emulator.drive import AnswerLedger, KnSwitchLatency, Post
from plant_emulator.plant import PlantData, PlantModel, measure_force, step
from plant_emulator.records import PlantRecords, Sample
from plant_emulator.supervisor import RUN as RUN_DECISION
from plant_emulator.supervisor import Action, PlantSupervisor
from plant_emulator.torque import DriveTorque
from protocol.messages import (
    CMD_FINAL,
    CMD_KN_ACTIVE,
    FLAG_DONE,
    HEARTBEAT_PERIOD_S,
    STATUS_FAULT,
    STATUS_RUNNING,
    STATUS_STOPPING,
    Heartbeat,
    TorqueCommand,
)

log = logging.getLogger("plant")

PROGRESS_PERIOD_S = 5.0  # a progress line (and sd_notify STATUS=) this often on long runs
DONE_CYCLES = 50  # publish FLAG_DONE states at most this many cycles, waiting for CMD_FINAL
KN_EVENT_TIMEOUT_S = 0.1  # a crossing not answered by kn within this counts as unanswered
COUNTS = ("commands_applied", "held_last", "substitute_hold", "safe_reaction", "late_commands",
          "duplicate_answers", "future_state_seq", "ignored_after_fault", "overrun_ticks")


def plant_budgets(cfg: Config) -> tuple[float, TimingConfig]:
    """(the kn switch budget in us, the timing config of the plant's deadline monitor)."""
    budgets = dict(cfg.timing.budgets_us)
    for name in ("state_age_us", "state_to_command_us"):  # the controller's quantities
        budgets.pop(name, None)
    # plant clock: the answer to the crossing sample is applied `delay` cycles later, one held cycle
    # allowed; controller clock: the command waits for our next cycle start on top
    delay = cfg.plant.command_delay_cycles + (2 if cfg.transport.clock == "controller" else 1)
    kn_budget_us = budgets.pop("kn_switch_us", delay * cfg.control.period_s * 1e6)
    if cfg.transport.paced_by_command:
        budgets = {}  # lockstep: the quantities are recorded, none makes a cycle a miss
    return kn_budget_us, cfg.timing.model_copy(update={"budgets_us": budgets})


SEQ_REBASE_AT = 1 << 31  # a session starting at or above this state seq starts at a new random base below 2**30


class PlantNode(Node):
    """The plant's node: its state per session, its message handling, its steps, its outputs.

    The steps never block and read no clock but the node's (`clock_ns`, self.now_ns()), so a test can run
    the real PlantDaemon on a fake clock, in lockstep with a controller, through protocol/loopback.py's pair
    (`d.transport` = the plant's end, instead of open(); handshake as the test likes), in this order:

        d.prime_send()                      # publish sample 0 (each call a re-send with a new seq)
        run the controller; d.prime_poll()  # True once it answered sample 0; False: prime_send() again
        d.begin_loop()
        for k in range(d.n_cycles):         # the clock at k * period_ns (d.period_ns)
            if not d.tick(k, k * period_ns, 0.0):  # drain, close k - 1, supervise, cycle k, heartbeat
                completed = False; break    # the safe reaction is over, a stop request, non-finite physics
            run the controller
            d.drain()                       # optional: its answer to state k within cycle k, as the live
                                            # plant's _await_answer (else tick(k + 1) drains it: the same
                                            # torques, but the watchdog credits it to cycle k + 1)
        d.end_loop(completed)               # close the last cycle, the profiles, a trip's stop reason
        if completed and d.fault is None:   # optional: the DONE states, until the controller's CMD_FINAL
            for i in range(DONE_CYCLES):
                if not d.done_tick(i): break
                run the controller
        d.send_final_heartbeat(); d.write_outputs()   # d.status, d.exit_code, d.counts, d.metrics()
    """

    ROLE = "plant"
    log = log
    _closed: tuple | None = None  # the cycle closed this tick, not yet in the deadline monitor

    def __init__(self, cfg: Config, out_dir: Path, telemetry=None, notifier: SdNotifier | None = None,
                 clock_ns=time.monotonic_ns, state_seq_base: int | None = None):
        if cfg.plant.command_delay_cycles < 1:
            raise ConfigError("plant.command_delay_cycles",
                              "a live plant needs >= 1 (the command computed from state k arrives during "
                              "cycle k and can be applied at cycle k+1 at the earliest)")
        super().__init__(cfg, out_dir, telemetry, notifier, clock_ns)
        self.period_ns = int(round(self.Ts * 1e9))
        self.model = PlantModel.from_config(cfg)
        self.n_cycles = int(round(self.model.timeline.total_s / self.Ts))
        # The hold's torque is computed once per control cycle (zero-order hold), so its discrete-time
        # stability depends on bandwidth x period: keep 10 Hz at 1 kHz, and the same product at slower
        # rates (the ~100 Hz runs inside the QEMU vcan harness: 10 Hz there pushed the tool into the part).
        self.hold_bw_hz = min(10.0, 0.01 / self.Ts)
        self.kn_budget_us, self.timing_cfg = plant_budgets(cfg)
        self.rec = PlantRecords(cfg, self.model, self.n_cycles, telemetry)
        # JointState seq (also counts priming re-sends). Across sessions (plant.serve) the numbers go on (a new
        # controller accepts any first one). Each process starts at a random base: the plant applies
        # only commands answering states it sent, so commands recorded from an earlier plant process (the
        # service key outlives it) answer seqs this one never sends. Below 2**31: CAN carries 32 bits of it.
        self.seq = secrets.randbelow(1 << 31) if state_seq_base is None else state_seq_base
        self.session = 0  # sessions begun (a controller paired); plant.serve runs one after the other
        # a serving plant restarted into the same run directory (systemd) numbers its session directories on
        # after the ones already there: nothing an earlier plant process wrote is overwritten
        self.session_dir_base = existing_sessions(self.out) if cfg.plant.serve else 0
        self.last_session_status: str | None = None
        self._new_session()

    def _new_session(self) -> None:
        """The emulator's state for the next controller (plant.serve re-arms with it): a fresh part, the
        arm at its start pose, new records, monitors and counters. The transport, the RT setup and the
        sequence numbers stay."""
        self.stop = RUNNING
        self.session_paired = False  # this session got past the handshake: it has outputs to write
        if self.seq >= SEQ_REBASE_AT:
            # a service running for weeks: a new controller's CAN codec takes the first state's seq from its
            # 32-bit freshness value, so every session starts below 2**32 (a fresh random base, far below
            # the last sessions' seqs)
            self.seq = secrets.randbelow(1 << 30)
        self.session_first_seq = self.seq  # the states of this session: seqs session_first_seq .. self.seq - 1
        self.wall0, self.wall_loop_s = time.perf_counter(), 0.0
        self.data = PlantData(self.model, self.cfg)
        # warm_cycle()'s scratch plant: stepped by nothing (n = 0), so never moves; its first step now (it draws
        # the sensor's first noise block), not in the first warm-up
        self._warm_data = None
        if self.cfg.plant.warm_cycle:
            self._warm_data = PlantData(self.model, self.cfg)
            step(self.model, self._warm_data, 0.0, 0.0, n=0)
        self.warm_ups = 0  # warm_cycle() runs this session (the timer skips it after a late sleep)
        self.warm_cycle_error: str | None = None  # the warm-up's failure this session (it is then off)
        self.mon = DeadlineMonitor(self.timing_cfg)
        self.rec.reset()
        self.counts = dict.fromkeys(COUNTS, 0)  # reported in plant_metrics.json["commands"]
        self.drive = DriveTorque(self.cfg, self.model, self.hold_bw_hz, self.counts)  # the torque of cycle k
        # warm_cycle()'s scratch drive: its own mailbox, miss policy and counters, fed the command the plant's drive
        # last applied; nothing reads what it chooses
        self._warm_drive = None
        if self.cfg.plant.warm_cycle:
            self._warm_drive = DriveTorque(self.cfg, self.model, self.hold_bw_hz, dict.fromkeys(COUNTS, 0))
        self.answers = AnswerLedger(self.clock_mode)  # state seq -> cycle, round trips, hits
        self.kn = KnSwitchLatency(self.cfg.control.F_nmax_N, self.cfg.control.hysteresis_N,
                                  KN_EVENT_TIMEOUT_S / self.Ts, self.kn_budget_us)
        self.sample0: tuple[float, float] | None = None  # the sensor's report in the priming state
        self.prime_sent: dict[int, int] = {}  # priming states: seq -> send time
        self.peer_gave_up: str | None = None  # priming: the controller's FAULT/STOPPING heartbeat, its status
        self.k = 0  # the cycle running (or, after the scenario, the DONE state's)
        self.last_peer_rx_ns = 0  # any valid message from the controller
        # the watchdog, CMD_FINAL, the hard force limit, the trip
        self.supervisor = PlantSupervisor.from_config(self.cfg, rejects=self._rejects)
        self.next_hb = self.next_progress = 0.0  # heartbeat, progress due (node clock, s)
        # plant.cycle_parts: the cycle's parts timed (plant_emulator/cycle_parts.py); None: not timed
        self.parts = cp.CycleParts(self.n_cycles) if self.cfg.plant.cycle_parts else None
        if self.parts is not None and getattr(self, "transport", None) is not None:
            self._time_writes(self.transport)

    # ---- the supervisor's state, read by the daemon, the outputs and the tests -----------------------------
    @property
    def fault(self) -> str | None:
        """The trip's reason (None: not tripped)."""
        return self.supervisor.fault

    @property
    def final_received(self) -> TorqueCommand | None:
        return self.supervisor.final_received

    @property
    def watchdog_trip(self) -> bool:
        return self.supervisor.watchdog_trip

    @property
    def watchdog_cycles(self) -> int:
        return self.supervisor.watchdog_cycles

    def _rejects(self) -> str:
        """What the inbound filter refused (e.g. "rejected N forged messages (MAC)"), for a watchdog trip."""
        return self.transport.filter.summary()

    # ---- messages -----------------------------------------------------------------------------------
    def use_transport(self, transport) -> None:
        """The node's transport; its inbound filter refuses commands that answer no state of this session
        (protocol.transport.InboundFilter.answers_state) before they touch its seq history."""
        self.transport = transport
        transport.filter.answers_state = self.sent_state
        if self.parts is not None:
            self._time_writes(transport)

    def _time_writes(self, transport) -> None:
        """plant.cycle_parts: the transport's write (the put) timed into this session's parts: _write, and the
        state's own write where the backend binds one (Zenoh's put, Transport._write_control)."""
        write = getattr(transport, "_untimed_write", None) or transport._write
        transport._untimed_write = write
        transport._write = self.parts.timed_write(write)
        own = vars(transport)
        control = own.get("_untimed_write_control") or own.get("_write_control")
        if control is not None:
            transport._untimed_write_control = control
            transport._write_control = self.parts.timed_write(control)

    def sent_state(self, state_seq: int) -> bool:
        """Did this session send the state with this seq (priming re-sends, cycles, DONE states)?"""
        return self.session_first_seq <= state_seq < self.seq

    def _on_message(self, msg, rx_ns: int) -> None:
        if type(msg) is Heartbeat:
            self.last_peer_rx_ns = rx_ns
            return
        if type(msg) is not TorqueCommand:
            return
        self.last_peer_rx_ns = rx_ns
        if self.fault is not None:
            self.counts["ignored_after_fault"] += 1
            return
        cycle = self.answers.cycle_of(msg.state_seq)
        if cycle is None:
            self.counts[Post.UNKNOWN.value] += 1  # answers a priming state or something older
            return
        posted = self.drive.mailbox.post(cycle, msg, self.k)
        if posted is not Post.FUTURE and msg.flags & CMD_FINAL:
            # honoured only here: authenticated (transport), from the peer, in the seq window, and answering a
            # state this plant did send (a lone forged CMD_FINAL must not end the run)
            self.supervisor.final(msg)
        if posted is Post.FUTURE or posted is Post.DUPLICATE:
            self.counts[posted.value] += 1
            return
        if self.clock_mode == "controller":
            # a cycle is served when any new command arrived during it (the newest is applied next)
            if posted is Post.ACCEPTED:
                self.supervisor.command(self.k)  # watchdog: fed only by a command that will be applied
                self.answers.fresh(cycle, rx_ns, self.k)
            return
        late_rtt_us = self.answers.answer(cycle, rx_ns)
        if late_rtt_us is not None and 0 < cycle < self.rec.n_rows:
            # after its cycle closed: a miss for the monitor, but its round trip still goes into the time
            # series, or the column would hold only the answers faster than a period (censored percentiles)
            self.rec.set_rtt(cycle, late_rtt_us)
        if posted is Post.LATE:
            self.counts["late_commands"] += 1  # the torque of the cycle it was due in is already chosen
            return
        self.supervisor.command(self.k)  # watchdog: fed only by a command that can still be applied

    def warm_cycle(self) -> None:
        """Before a deadline, in the timer's spin (plant.warm_cycle; the daemon's loop passes it to the timer):
        the native code the next cycle reaches first, run once on scratch data, so that the cycle does not
        meet it cold after the sleep: the receive's (Transport.warm_recv: Zenoh's recv(0.0) run, what it takes
        kept for the drain), the drive's choice of torque (on a scratch drive of its own, given the command
        the plant's drive last applied), the state as it stands encoded and sealed but not sent (nothing counted),
        and the physics step (its wrapper and the kernel's call) with nothing to step on a scratch plant of its
        own. Changes no state of the plant's. It only saves time: an exception in it is logged once and turns it
        off for the rest of the session; it never leaves here (it would end the live run mid-cut)."""
        if self.warm_cycle_error is not None or self._warm_data is None:
            return
        self.warm_ups += 1
        try:
            data = self.data
            self.transport.warm_recv()  # the receive's code (Zenoh's pull ring), for the cycle's drain
            cmd, k = self.drive.last_cmd, self.k + 1
            delay = self.drive.mailbox.delay
            if cmd is not None and k >= delay:  # the drive's choice of the next cycle's torque, on the scratch drive
                wd = self._warm_drive
                wd.mailbox.post(k - delay, cmd, k)
                wd.choose(k, self._warm_data)
            self.transport.warm_send_state(self.sender_id, self.seq, int(round(data.t * 1e9)), self.now_ns(),
                                           *data.encoders(self.model), data.Fx, data.Fy, 0, data.pass_index)
            step(self.model, self._warm_data, data.tau1, data.tau2, n=0)
        except Exception as exc:
            self.warm_cycle_error = f"{type(exc).__name__}: {exc}"
            log.warning("plant.warm_cycle: the warm-up failed (%s); off for the rest of this session",
                        self.warm_cycle_error)

    def drain(self) -> None:
        """Receive everything queued now (no wait)."""
        recv = self.transport.recv
        while (msg := recv(0.0)) is not None:
            self._on_message(msg, self.now_ns())

    def _send_heartbeat(self, status: int, final: bool = False) -> None:
        extra = {"t_s": round(self.data.t, 6), "status": self.fault or self.status,
                 "kn_switch_events": len(self.kn.latency_us), "final": final}
        if self.cfg.plant.serve:
            extra["session"] = self.session_number()
        if self.kn.latency_us:
            extra["kn_switch_max_us"] = round(max(self.kn.latency_us), 1)
        if final:
            extra["kn_switch"] = self.kn.summary()
        self.send_heartbeat(status, extra)

    def _send_state(self, flags: int, fx: float, fy: float, enc: tuple | None = None) -> int:
        """JointState out (enc: the encoders' reading, when the caller has it); returns its send time."""
        d = self.data
        now = self.now_ns()
        seq = self.seq
        self.seq += 1  # before the send: an answer checked on a receive thread (sent_state) finds it sent
        # what the encoders read (motor side of two-mass joints)
        q1, q2, qd1, qd2 = d.encoders(self.model) if enc is None else enc
        parts = self.parts
        if parts is not None:
            parts.mark(cp.STATE)
        # send(JointState(...)) without the message object (protocol.transport.Transport.send_state)
        self.transport.send_state(self.sender_id, seq, int(round(d.t * 1e9)), now, q1, q2, qd1, qd2, fx, fy,
                                  flags, d.pass_index)
        if parts is not None:
            parts.mark_send()
        return now

    # ---- the steps (never blocking, on the node's clock) -------------------------------------------------
    def prime_send(self) -> None:
        """Publish sample 0, the state the loop starts from (each call a re-send with a new seq)."""
        if self.sample0 is None:
            self.sample0 = measure_force(self.model, self.data)
        seq = self.seq  # read before the send (`prime_sent[self.seq] = send()` keys it with the next seq)
        self.prime_sent[seq] = self._send_state(0, *self.sample0)

    def prime_poll(self, timeout_s: float = 0.0) -> bool:
        """Drain the inbound queue (the first receive may wait timeout_s): True once the controller answered
        one of the priming states (that command drives cycle 0; the messages after it stay queued)."""
        recv = self.transport.recv
        msg = recv(timeout_s)
        while msg is not None:
            rx_ns = self.last_peer_rx_ns = self.now_ns()
            if type(msg) is Heartbeat and msg.status in (STATUS_FAULT, STATUS_STOPPING):
                # the paired controller gave up before answering (e.g. every state stale): say why, at once,
                # rather than at transport.ready_timeout_s
                why = msg.extra.get("status") if isinstance(msg.extra.get("status"), str) else None
                self.peer_gave_up = why or ("its heartbeat says FAULT" if msg.status == STATUS_FAULT
                                            else "its heartbeat says STOPPING")
            if type(msg) is TorqueCommand and msg.state_seq in self.prime_sent:
                self.answers.primed(msg.state_seq, self.seq, self.prime_sent[msg.state_seq], rx_ns)
                self.drive.mailbox.post(0, msg, 0)
                return True
            msg = recv(0.0)
        return False

    def begin_loop(self) -> None:
        """After priming, before cycle 0."""
        self.rec.begin_passes(self.data)
        self.prev: tuple | None = None  # (lateness_us, compute_us, period_us) of the previous cycle
        self.last_wake: int | None = None
        self.next_hb = self.now_s() + HEARTBEAT_PERIOD_S
        self.next_progress = self.now_s() + PROGRESS_PERIOD_S

    def tick(self, k: int, wake_ns: int, lateness_us: float, skipped: int = 0) -> bool:
        """Cycle k, woken at wake_ns (lateness_us after its deadline, `skipped` ticks overrun): drain, close
        cycle k - 1, supervise, the cycle itself, heartbeat/progress. False when the loop must end."""
        self.k = k
        parts = self.parts
        if parts is not None:
            parts.begin(wake_ns)
        if skipped:
            self.counts["overrun_ticks"] += skipped
        recv = self.transport.recv  # drain(), inline: everything queued now, no wait
        while (msg := recv(0.0)) is not None:
            self._on_message(msg, self.now_ns())
        if parts is not None:
            parts.mark(cp.DRAIN)
        # cycle k - 1 closes now (answered in time or not): no answer is taken in from here to the end of the
        # cycle, so the ledger's close itself and the deadline monitor's accounting wait until cycle k's state
        # is out and its physics done (_cycle): not on the path to the send. Whether the cycle counts as
        # fault-free is decided now, before this cycle's supervision may trip.
        closing = (k - 1, self.supervisor.fault is None) if self.prev is not None else None
        if parts is not None:
            parts.mark(cp.CLOSE)
        # stop request, the controller's CMD_FINAL, the command watchdog, the end of the safe reaction (the
        # supervisor decides; RUN, every cycle but the last few of a session, needs nothing more)
        decision = self.supervisor.check(k, self.data.t, self.stop_requested is not None)
        if decision is not RUN_DECISION and not self._act_on(decision):
            self._close_prev(closing)
            self._account_closed()
            return False
        if parts is not None:
            parts.mark(cp.SUPERVISE)
        compute_us = self._cycle(k, wake_ns, lateness_us, closing)
        if compute_us is None:
            return False
        # systemd's watchdog: fed by every cycle the loop runs, whatever the controller does (a missing
        # controller is the command watchdog's business, a stuck plant loop is systemd's); after the state's send
        # and the physics, not on the way to them
        self.watchdog.feed()
        self.prev = (lateness_us, compute_us, (wake_ns - self.last_wake) * 1e-3 if self.last_wake is not None
                     else None)
        self.last_wake = wake_ns
        self._periodic(k)
        if parts is not None:
            parts.end(k)
        return True

    def end_loop(self, completed: bool) -> None:
        """After the last tick (`completed`: every cycle ran): the last cycle closed, the last pass's profile,
        the trip's stop reason."""
        if completed:
            self.k = self.n_cycles
            if self.prev is not None:
                self.drain()
                self._close_cycle(self.n_cycles - 1, *self.prev)
        self.rec.end_passes(self.data)
        if self.fault is not None and self.supervisor.final_trip:
            # the controller announced its stop (CMD_FINAL) before the scenario's end: after the safe
            # reaction the session ends cleanly (exit 0), the status says it ended early
            self.end(StopKind.ENDED_EARLY, self.fault)
        elif self.fault is not None:
            # at the end of the safe reaction: is the controller still alive (its heartbeats)?
            peer_lost = self.supervisor.peer_lost(self.now_ns() - self.last_peer_rx_ns)
            self.end(StopKind.PEER_LOST if peer_lost else StopKind.FAULT, self.fault)

    def done_tick(self, i: int) -> bool:
        """The scenario is over: DONE state i (of at most DONE_CYCLES), unless the controller's CMD_FINAL is in
        (or a stop was requested): then False."""
        if i == 0:
            self.done_f = measure_force(self.model, self.data)
        self.k = self.n_cycles + i  # the DONE state of this cycle may be answered (with CMD_FINAL)
        self.drain()
        if self.supervisor.check_done(self.stop_requested is not None).ends:
            return False
        self._send_state(FLAG_DONE, *self.done_f)
        return True

    def _enter_safe_reaction(self, reason: str) -> None:
        """The supervisor decided a trip: the drive's safe reaction, the log, the FAULT heartbeat."""
        self.drive.trip(self.data)
        log.warning("trip at t=%.4f s: %s", self.data.t, reason)
        self._send_heartbeat(STATUS_FAULT)  # tells the controller why, before the faulted states arrive
        self.notifier.status(f"plant safe hold: session {self.session}, {reason}")

    def _close_cycle(self, j: int, lateness_us: float, compute_us: float, period_us: float | None) -> bool:
        self._closed = self._close_answer(j, lateness_us, compute_us, period_us)
        return self._account_closed()

    def _close_answer(self, j: int, lateness_us: float, compute_us: float, period_us: float | None,
                      fault_free: bool | None = None) -> tuple:
        """Cycle j closes: an answer arriving from now on is late. What the monitor is to record of it."""
        got, rtt = self.answers.close(j)
        return j, got, rtt, self.fault is None if fault_free is None else fault_free, lateness_us, compute_us, \
            period_us

    def _close_prev(self, closing: tuple | None) -> None:
        """tick()'s close of cycle k - 1 ((k - 1, fault-free), None for cycle 0), for _account_closed."""
        self._closed = self._close_answer(closing[0], *self.prev, closing[1]) if closing is not None else None

    def _account_closed(self) -> bool:
        """The closed cycle into the deadline monitor (and its round trip into the records); True: a miss."""
        closed, self._closed = self._closed, None
        if closed is None:
            return False
        j, got, rtt, fault_free, lateness_us, compute_us, period_us = closed
        vals = {"lateness_us": lateness_us, "compute_us": compute_us}
        if period_us is not None:
            vals["period_us"] = period_us
        if got and math.isfinite(rtt):
            vals["rtt_us"] = rtt
            if j < self.rec.n_rows:
                self.rec.set_rtt(j, rtt)
        return self.mon.cycle(missed=not got and fault_free, **vals)

    def _cycle(self, k: int, wake_ns: int, lateness_us: float, closing: tuple | None = None) -> float | None:
        """Cycle k: the torque, sample k out, one period of physics, then cycle k - 1's close (`closing`, from
        tick()) and the records. Returns the compute time (wake-up to physics done), us, or None when the run
        must end (non-finite physics)."""
        model, data = self.model, self.data
        rec = self.rec
        if data.pass_index != rec.k_pass:  # a new pass began (the test of rec.track_pass, once a cycle)
            rec.track_pass(data)
        tau, applied = self.drive.choose(k, data)
        parts = self.parts
        if parts is not None:
            parts.mark(cp.TORQUE)
        enc = data.encoders(model)  # the state as sent (the encoders' reading), before its physics step
        if k == 0:  # sample 0 went out while priming
            fx, fy = self.sample0
            send_ns = self.answers.send_time(0)
        else:
            fx, fy = measure_force(model, data)
            # _send_state(applied.flags, fx, fy, enc), inline: one Python call less on the way to the send
            send_ns = self.now_ns()
            seq = self.seq
            self.seq += 1  # before the send: an answer checked on a receive thread (sent_state) finds it sent
            if parts is not None:
                parts.mark(cp.STATE)
            self.transport.send_state(self.sender_id, seq, int(round(data.t * 1e9)), send_ns, *enc, fx, fy,
                                      applied.flags, data.pass_index)
            if parts is not None:
                parts.mark_send()
        # what the records, the ledger and the kn latency take of the state as sent, read before the step
        # and used after it (the step changes data in place)
        t, Fn, Ft, s_mm, surface_mm, q1, q2 = data.t, data.Fn, data.Ft, data.s_mm, data.h_surface_mm, data.q1, data.q2
        applied_ns = self.now_ns()  # the command is applied with this step
        if parts is not None:
            parts.mark(cp.SAMPLE)
        step(model, data, tau[0], tau[1])
        compute_us = (self.now_ns() - wake_ns) * 1e-3
        if parts is not None:
            parts.mark(cp.PHYSICS)
        if k != 0:
            self.answers.sent(k, send_ns)
        self.kn.sample(k, Fn, send_ns)
        self.kn.applied(k, bool(applied.cmd_flags & CMD_KN_ACTIVE) or applied.kn > 0.0, applied_ns)
        x, y = forward_kinematics(model.arm, q1, q2)  # the true tool point (plant.tool_position) as sent
        sample = Sample(t, Fn, Ft, s_mm, surface_mm, *enc, x, y, fx, fy)
        self._close_prev(closing)
        self._account_closed()  # cycle k - 1's, before anything reads the monitor
        rtt = float(self.answers.rtt_us[0]) if k == 0 else math.nan  # filled in when the cycle closes
        self.rec.record(k, sample, data, applied, self.seq - 1, rtt, lateness_us)
        if not all(map(math.isfinite, (data.q1, data.q2, data.qd1, data.qd2))):
            self.end(StopKind.FAULT, f"non-finite joint state at t={data.t:.4f} s")
            return None
        if (trip := self.supervisor.check_force(data.fn_peak, data.t)).action is Action.TRIP:
            self._enter_safe_reaction(trip.reason)
        self.rec.log_cycle(k, sample, data, applied.kn, compute_us, lateness_us, self.mon)
        return compute_us

    def _act_on(self, decision) -> bool:
        """A supervisor's decision at the start of a cycle, other than RUN: the trip's safe reaction, or the stop
        request's interrupt; False when the loop must end."""
        if decision.action is Action.TRIP:
            self._enter_safe_reaction(decision.reason)
        elif decision.action is Action.INTERRUPT:
            self.interrupted()
        return not decision.ends

    def _periodic(self, k: int) -> None:
        """Heartbeat (and the systemd watchdog) every HEARTBEAT_PERIOD_S, a progress line on long runs."""
        now_s = self.now_s()
        if now_s < self.next_hb:
            return
        self.next_hb = now_s + HEARTBEAT_PERIOD_S
        self._send_heartbeat(STATUS_FAULT if self.fault else STATUS_RUNNING)
        self.watchdog.tick()
        if now_s >= self.next_progress:  # scenario time out of total, in the log and STATUS=
            self.next_progress = now_s + PROGRESS_PERIOD_S
            d, tl = self.data, self.model.timeline
            line = (f"t = {d.t:.1f} / {tl.total_s:.1f} s ({100.0 * k / self.n_cycles:.0f} %), pass "
                    f"{d.pass_index + 1}/{tl.passes}, {self.mon.misses} misses")
            log.info("%s", line)
            self.notifier.status(f"plant running: session {self.session}, {line}")

    # ---- the end of a session ------------------------------------------------------------------------------
    def send_final_heartbeat(self) -> None:
        self._send_heartbeat(STATUS_FAULT if self.exit_code not in (ExitCode.OK, ExitCode.INTERRUPTED)
                             else STATUS_STOPPING, final=True)

    # ---- outputs (plant_emulator.records) -----------------------------------------------------------
    def metrics(self) -> dict:
        timing = self.mon.summary()
        timing["kn_switch"] = self.kn.summary()
        timing["overrun_ticks"] = self.counts["overrun_ticks"]
        if self.parts is not None:
            timing["cycle_parts"] = self.parts.summary()
        # plant.warm_cycle: the warm-ups run (null when off); the cycles minus these met their code cold
        timing["warm_ups"] = self.warm_ups if self._warm_data is not None else None
        if self.warm_cycle_error is not None:  # plant.warm_cycle failed and was turned off (only then)
            timing["warm_cycle_error"] = self.warm_cycle_error
        return self.rec.metrics(self.data, self.run_figures(self.rec.n_rows * self.Ts), self.session, dict(
            hard_force_limit_N=self.supervisor.hard_force_limit_N, timing=timing, transport=self.transport_metrics(),
            commands=dict(self.counts), fault=self.fault, plant_kernel=self.model.kernel_name,
            rt=self.rt_report.as_dict() if self.rt_report else None,
            config=resolved_dict(self.cfg)))

    def session_number(self) -> int:
        """plant.serve: the number of this session's directory (session-000N/): the session running (or
        ending), or while the plant waits for a controller, the next one. The heartbeats announce it, so
        the controller that pairs writes its files into a session-000N/ of its own (controller.daemon)."""
        return self.session_dir_base + self.session + (0 if self.session_paired else 1)

    def session_dir(self) -> Path:
        """This session's outputs: the run directory, or with plant.serve its own session-0001/, ..."""
        if not self.cfg.plant.serve:
            return self.out
        return session_dir_path(self.out, self.session_number())

    def begin_records(self) -> None:
        self.rec.begin_stream(self.session_dir(), resolved_dict(self.cfg), self.data)  # streamed from now on

    def end_records(self) -> None:
        self.rec.end_stream()

    def write_outputs(self) -> None:
        self.rec.end_stream()
        if self.cfg.plant.serve and not self.session_paired:
            return  # a service stopped while waiting: no session to write (the last one is on disk)
        out = self.session_dir()
        out.mkdir(parents=True, exist_ok=True)
        if self.fault is not None or self.exit_code not in (ExitCode.OK, ExitCode.INTERRUPTED):
            path = self.rec.dump_recorder(out, self.fault or self.status)
            if path is not None:
                log.warning("flight recorder: %s", path)
        m = self.metrics()
        self.alive()  # progress: the outputs of a long session take a while to write
        self.rec.write(out, self.data, m, self.alive)


def existing_sessions(out: Path) -> int:
    """The highest N of the session-000N/ directories in `out` (0 when there are none)."""
    found = [int(p.name[len("session-"):]) for p in out.glob("session-*") if p.name[len("session-"):].isdigit()]
    return max(found, default=0)
