"""The plant emulator as a live process: a thin imperative shell around plant_emulator.plant.

Clock `plant` (default): the emulator's drive cycle is the clock. Cycle k (period control.period_s, on
hil_core.scheduler's FixedRateTimer):

    drain the inbound queue  ->  pick the torque for this cycle: the command answering the state of cycle
    k - plant.command_delay_cycles (as the offline simulator does)  ->  send JointState k (sensor model)
    ->  step the physics one period  ->  wait (recv with a timeout) for the command answering state k
    until the next cycle's deadline.

Start-up: READY=1 (sd_notify) as soon as the transport listens (the systemd units start the controller
after it); then the handshake (each side's control-path publisher matched and a Heartbeat from the
peer); then the plant "primes" the loop: it publishes sample 0 (re-sent every 10 ms with a new seq until
answered) and waits for the first command, then starts its timer. Cycle 0 applies that first command,
exactly as the simulator applies the first computed command before the delayed ones arrive.

Clock `controller`: the plant still runs its fixed-rate physics and publishes each cycle; at each cycle
start it applies the newest valid command received (no waiting).

Misses and faults (issue 4 policies; the torque of each case in plant_emulator.torque):
  - no command for a cycle: the last torque is held for ONE cycle, then the plant's own hold;
  - no valid command for plant.watchdog_s of plant time (counted in cycles, so a stall of the plant
    itself is not blamed on the controller), the controller's CMD_FINAL before the scenario's end, or a
    true normal force above the hard limit (safety.hard_force_limit_N, default 2 x F_nmax): trip. The
    plant applies its safe reaction (joint hold + retract), sets FLAG_FAULT and ignores every command
    until re-armed. It keeps publishing for the retract time + 0.1 s, then dumps its flight recorder and
    ends the session: it exits, or with plant.serve (the systemd unit) writes the session's outputs,
    re-arms with a fresh emulator state and waits for the next controller (indefinitely, feeding
    systemd's watchdog);
  - a command is applied at most once (dedupe by state_seq); duplicates are counted.
Plant time is cycle count x period: a stalled plant does not jump its physics, it is late (lateness,
skipped ticks counted as overruns). Outputs: plant_emulator.records.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

from hil_core.config import Config, ConfigError, resolved_dict
from hil_core.live import open_transport, spin_us_for
from hil_core.node import RUNNING, ExitCode, Node, StopKind
from hil_core.scheduler import FixedRateTimer
from hil_core.sdnotify import SdNotifier
from hil_core.telemetry import GIL_SWITCH_INTERVAL_S
from hil_core.timing import DeadlineMonitor
from plant_emulator.drive import AnswerLedger, KnSwitchLatency, Post
from plant_emulator.plant import PlantData, PlantModel, measure_force, step
from plant_emulator.records import PlantRecords, Sample
from plant_emulator.torque import DriveTorque
from protocol.messages import (
    CMD_FINAL,
    CMD_KN_ACTIVE,
    CMD_SAFE_STOP,
    FLAG_DONE,
    STATUS_FAULT,
    STATUS_OK,
    STATUS_RUNNING,
    STATUS_STOPPING,
    Heartbeat,
    JointState,
    TorqueCommand,
)

log = logging.getLogger("plant")

EXIT_OK, EXIT_FAULT, EXIT_PEER_LOST, EXIT_INTERRUPTED = (int(c) for c in (ExitCode.OK, ExitCode.FAULT,
                                                         ExitCode.PEER_LOST, ExitCode.INTERRUPTED))

HEARTBEAT_PERIOD_S = 0.1
PROGRESS_PERIOD_S = 5.0  # a progress line (and sd_notify STATUS=) this often on long runs
PRIME_RESEND_S = 0.01  # re-send sample 0 this often until the controller answers
DONE_CYCLES = 50  # publish FLAG_DONE states at most this many cycles, waiting for CMD_FINAL
POST_TRIP_EXTRA_S = 0.1  # after a trip: publish for retract_time_s + this, then stop
KN_EVENT_TIMEOUT_S = 0.1  # a crossing not answered by kn within this counts as unanswered
COUNTS = ("commands_applied", "held_last", "substitute_hold", "safe_reaction", "late_commands",
          "duplicate_answers", "future_state_seq", "ignored_after_fault", "overrun_ticks")


class PlantDaemon(Node):
    """One run of the live plant. `run()` (hil_core.node) returns the exit code; outputs are written whatever
    happens.

    The steps never block and read only the node's clock (`clock_ns`, self.now_ns()), so a test can drive
    the real daemon on a fake clock, in lockstep with a controller, through protocol/loopback.py's pair
    (set `transport` to the plant's end instead of calling open()):

        d.prime_send()                      # publish sample 0 (again: a new seq each call)
        run the controller; d.prime_poll()  # True once the controller answered sample 0 (else re-send)
        d.begin_loop()
        for k in range(d.n_cycles):         # the clock at k * period
            if not d.tick(k, k * period_ns, 0.0):  # drain, close k - 1, supervise, cycle k, heartbeat
                break                       # tripped and its safe reaction over, stopped, or non-finite
            run the controller
            d.drain()                       # its answer to state k, within cycle k (what the live plant's
                                            # _await_answer receives; without it tick(k + 1) drains it, and
                                            # the watchdog counts it one cycle later)
        d.end_loop(completed)               # completed: no break; closes the last cycle, the profiles,
                                            # the trip's stop reason (d.status / d.exit_code)
        if completed and d.fault is None:   # optional: the DONE states until the controller's CMD_FINAL
            for i in range(DONE_CYCLES):
                if not d.done_tick(i): break
                run the controller
        d.write_outputs()

    Live (`loop()`): `_prime()` is prime_send / prime_poll on a 10 ms re-send with heartbeats; `_loop()` is
    a FixedRateTimer around begin_loop, tick per timer tick (plant clock: then `_await_answer` until the next
    deadline), end_loop and the blocking `_done_phase`.
    """

    ROLE = "plant"
    log = log

    def __init__(self, cfg: Config, out_dir: Path, telemetry=None, notifier: SdNotifier | None = None,
                 clock_ns=time.monotonic_ns):
        if cfg.plant.command_delay_cycles < 1:
            raise ConfigError("plant.command_delay_cycles",
                              "a live plant needs >= 1 (the command computed from state k arrives during "
                              "cycle k and can be applied at cycle k+1 at the earliest)")
        super().__init__(cfg, out_dir, telemetry, notifier, clock_ns)
        self.period_ns = int(round(self.Ts * 1e9))
        self.model = PlantModel.from_config(cfg)
        self.n_cycles = int(round(self.model.timeline.total_s / self.Ts))
        self.delay = cfg.plant.command_delay_cycles
        self.hard_limit = cfg.hard_force_limit_N
        self.watchdog_cycles = max(1, int(math.ceil(cfg.plant.watchdog_s / self.Ts - 1e-9)))
        # The hold's torque is computed once per control cycle (zero-order hold), so its discrete-time
        # stability depends on bandwidth x period: keep 10 Hz at 1 kHz, and the same product at slower
        # rates (the ~100 Hz runs inside the QEMU vcan harness: 10 Hz there pushed the tool into the part).
        self.hold_bw_hz = min(10.0, 0.01 / self.Ts)
        budgets = dict(cfg.timing.budgets_us)
        for name in ("state_age_us", "state_to_command_us"):  # the controller's quantities
            budgets.pop(name, None)
        # plant clock: the answer to the crossing sample is applied `delay` cycles later, one held cycle
        # allowed; controller clock: the command waits for our next cycle start on top
        self.kn_budget_us = budgets.pop("kn_switch_us", (self.delay + (1 if self.clock_mode == "plant" else 2))
                                        * self.Ts * 1e6)
        self.timing_cfg = cfg.timing.model_copy(update={"budgets_us": budgets})
        self.rec = PlantRecords(cfg, self.model, self.n_cycles, telemetry)
        # across sessions (plant.serve): the sequence numbers go on (a new controller accepts any)
        self.seq = 0  # JointState seq (also counts priming re-sends)
        self.session = 0  # sessions begun (a controller paired); plant.serve runs one after the other
        self.last_session_status: str | None = None
        self._new_session()

    def _new_session(self) -> None:
        """The emulator's state for the next controller (plant.serve re-arms with it): a fresh part, the
        arm at its start pose, new records, monitors and counters. The transport, the RT setup and the
        sequence numbers stay."""
        self.stop = RUNNING
        self.session_paired = False  # this session got past the handshake: it has outputs to write
        self.wall0, self.wall_loop_s = time.perf_counter(), 0.0
        self.data = PlantData(self.model, self.cfg)
        self.mon = DeadlineMonitor(self.timing_cfg)
        self.rec.reset()
        self.counts = dict.fromkeys(COUNTS, 0)  # reported in plant_metrics.json["commands"]
        self.drive = DriveTorque(self.cfg, self.model, self.hold_bw_hz, self.counts)  # the torque of cycle k
        self.answers = AnswerLedger(self.clock_mode)  # state seq -> cycle, round trips, hits
        self.kn = KnSwitchLatency(self.cfg.control.F_nmax_N, self.cfg.control.hysteresis_N,
                                  KN_EVENT_TIMEOUT_S / self.Ts, self.kn_budget_us)
        self.sample0: tuple[float, float] | None = None  # the sensor's report in the priming state
        self.prime_sent: dict[int, int] = {}  # priming states: seq -> send time
        self.k = 0  # the cycle running (or, after the scenario, the DONE state's)
        self.last_cmd_rx_cycle = 0  # watchdog: cycle in which the last valid command arrived
        self.last_peer_rx_ns = 0  # any valid message from the controller
        self.final_received: TorqueCommand | None = None
        self.fault: str | None = None
        self.fault_t = 0.0
        self.peer_gone = self.watchdog_trip = False
        self.next_hb = self.next_progress = 0.0

    @property
    def exit_code(self) -> int:
        # a service (plant.serve) stopped on request ends cleanly, whatever its last session's status (that
        # is in plant_metrics.json): `systemctl stop` must not leave the unit failed
        if self.cfg.plant.serve and self.stop_requested is not None:
            return EXIT_INTERRUPTED
        return self.stop.exit_code

    # ---- messages -----------------------------------------------------------------------------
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
            # state this plant did send (issue 13: a lone forged CMD_FINAL used to end the run)
            self.final_received = msg
        if posted is Post.FUTURE or posted is Post.DUPLICATE:
            self.counts[posted.value] += 1
            return
        if self.clock_mode == "controller":
            # a cycle is served when any new command arrived during it (the newest is applied next)
            if posted is Post.ACCEPTED:
                self.last_cmd_rx_cycle = self.k  # watchdog: fed only by a command that will be applied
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
        self.last_cmd_rx_cycle = self.k  # watchdog: fed only by a command that can still be applied

    def drain(self) -> None:
        """Receive everything queued now (no wait)."""
        recv = self.transport.recv
        while True:
            msg = recv(0.0)
            if msg is None:
                return
            self._on_message(msg, self.now_ns())

    def _send_heartbeat(self, status: int, final: bool = False) -> None:
        extra = {"t_s": round(self.data.t, 6), "status": self.fault or self.status,
                 "kn_switch_events": len(self.kn.latency_us), "final": final}
        if self.kn.latency_us:
            extra["kn_switch_max_us"] = round(max(self.kn.latency_us), 1)
        if final:
            extra["kn_switch"] = self.kn.summary()
        self.send_heartbeat(status, extra)

    def _send_state(self, flags: int, fx: float, fy: float) -> int:
        d = self.data
        now = self.now_ns()
        self.transport.send(JointState(
            self.cfg.transport.plant_sender_id, self.seq, int(round(d.t * 1e9)), now, (d.q1, d.q2),
            (d.qd1, d.qd2), (fx, fy), flags, d.pass_index))
        self.seq += 1
        return now

    # ---- start-up -------------------------------------------------------------------------------
    def _waiting_text(self, waited_s: float | None = None) -> str:
        text = f"plant waiting for a controller (session {self.session + 1} next"
        if waited_s is not None:
            text += f", waited {waited_s:.0f} s"
        if self.last_session_status is not None:
            text += f"; session {self.session}: {self.last_session_status}"
        return text + ")"

    def handshake(self) -> bool:
        """Heartbeats until the controller's heartbeat arrived and our state publisher matched.

        plant.serve: no deadline, the plant waits for a controller indefinitely (STATUS= says so, its
        loop feeds the watchdog), and pairs only with a controller in its own handshake (a STATUS_OK
        heartbeat), not with the parting heartbeats of the previous session's controller."""
        serve = self.cfg.plant.serve
        t0 = self.now_s()
        deadline = t0 + self.cfg.transport.ready_timeout_s
        next_status = t0 + PROGRESS_PERIOD_S
        got_peer = False
        next_hb = 0.0
        while self.stop_requested is None:
            now = self.now_s()
            self.alive()
            if now >= next_hb:
                self._send_heartbeat(STATUS_OK)
                next_hb = now + 0.05
            if serve and now >= next_status:
                next_status = now + PROGRESS_PERIOD_S
                self.notifier.status(self._waiting_text(now - t0))
            msg = self.transport.recv(0.02)
            if type(msg) is Heartbeat and (not serve or msg.status == STATUS_OK):
                got_peer = True
                self.last_peer_rx_ns = self.now_ns()
            if got_peer and self.transport.wait_for_peer(0.0):
                return True
            if not serve and now > deadline:
                self.end(StopKind.PEER_LOST, "no controller within transport.ready_timeout_s = "
                         f"{self.cfg.transport.ready_timeout_s:g} s")
                return False
        return False

    def prime_send(self) -> None:
        """Publish sample 0, the state the loop starts from (each call a re-send with a new seq)."""
        if self.sample0 is None:
            self.sample0 = measure_force(self.model, self.data)
        self.prime_sent[self.seq] = self._send_state(0, *self.sample0)

    def prime_poll(self, timeout_s: float = 0.0) -> bool:
        """Drain the inbound queue (the first receive may wait timeout_s): True once the controller answered
        one of the priming states (that command drives cycle 0; the messages after it stay queued)."""
        recv = self.transport.recv
        msg = recv(timeout_s)
        while msg is not None:
            rx_ns = self.last_peer_rx_ns = self.now_ns()
            if type(msg) is TorqueCommand and msg.state_seq in self.prime_sent:
                self.answers.primed(msg.state_seq, self.seq, self.prime_sent[msg.state_seq], rx_ns)
                self.drive.mailbox.post(0, msg, 0)
                return True
            msg = recv(0.0)
        return False

    def _prime(self) -> bool:
        """Publish sample 0 until the controller answers it (the loop then starts in step)."""
        deadline = self.now_s() + self.cfg.transport.ready_timeout_s
        next_send = next_hb = 0.0
        while self.stop_requested is None:
            now = self.now_s()
            self.alive()
            if now >= next_send:
                self.prime_send()
                next_send = now + PRIME_RESEND_S
            if now >= next_hb:
                self._send_heartbeat(STATUS_RUNNING)
                next_hb = now + HEARTBEAT_PERIOD_S
            if self.prime_poll(0.002):
                return True
            if now > deadline:
                self.end(StopKind.PEER_LOST, "the controller did not answer the first state within "
                         f"transport.ready_timeout_s = {self.cfg.transport.ready_timeout_s:g} s")
                return False
        return False

    # ---- the loop's steps (never blocking, on the node's clock) ------------------------------------------
    def begin_loop(self) -> None:
        """After priming, before cycle 0."""
        self.rec.begin_passes(self.data)
        self.prev: tuple | None = None  # (lateness_us, compute_us, period_us) of the previous cycle
        self.last_wake: int | None = None
        self.next_hb = self.now_s() + HEARTBEAT_PERIOD_S
        self.next_progress = self.now_s() + PROGRESS_PERIOD_S
        self.post_trip_s = self.cfg.safety.retract_time_s + POST_TRIP_EXTRA_S

    def tick(self, k: int, wake_ns: int, lateness_us: float, skipped: int = 0) -> bool:
        """Cycle k, woken at wake_ns (lateness_us after its deadline, `skipped` ticks overrun): drain, close
        cycle k - 1, supervise, the cycle itself, heartbeat/progress. False when the loop must end."""
        self.k = k
        # systemd's watchdog: fed by every cycle the loop runs, whatever the controller does (a missing
        # controller is the command watchdog's business, a stuck plant loop is systemd's)
        self.watchdog.feed()
        if skipped:
            self.counts["overrun_ticks"] += skipped
        self.drain()
        if self.prev is not None:
            self._close_cycle(k - 1, *self.prev)
        if not self._supervise(k):
            return False
        compute_us = self._cycle(k, wake_ns, lateness_us)
        if compute_us is None:
            return False
        self.prev = (lateness_us, compute_us, (wake_ns - self.last_wake) * 1e-3 if self.last_wake is not None
                     else None)
        self.last_wake = wake_ns
        self._periodic(k)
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
        if self.fault is not None:
            if self.watchdog_trip:
                # at the end of the safe reaction: is the controller still alive (its heartbeats)?
                self.peer_gone = self.now_ns() - self.last_peer_rx_ns > 3 * HEARTBEAT_PERIOD_S * 1e9
            self.end(StopKind.PEER_LOST if self.peer_gone else StopKind.FAULT, self.fault)

    def done_tick(self, i: int) -> bool:
        """The scenario is over: DONE state i (of at most DONE_CYCLES), unless the controller's CMD_FINAL is in
        (or a stop was requested): then False."""
        if i == 0:
            self.done_f = measure_force(self.model, self.data)
        self.k = self.n_cycles + i  # the DONE state of this cycle may be answered (with CMD_FINAL)
        self.drain()
        if self.final_received is not None or self.stop_requested is not None:
            return False
        self._send_state(FLAG_DONE, *self.done_f)
        return True

    def _trip(self, reason: str, peer_gone: bool = False) -> None:
        if self.fault is not None:
            return
        self.fault = reason
        self.fault_t = self.data.t
        self.peer_gone = peer_gone
        self.drive.trip(self.data)
        log.warning("trip at t=%.4f s: %s", self.data.t, reason)
        self._send_heartbeat(STATUS_FAULT)  # tells the controller why, before the faulted states arrive
        self.notifier.status(f"plant safe hold: session {self.session}, {reason}")

    def _close_cycle(self, j: int, lateness_us: float, compute_us: float, period_us: float | None) -> bool:
        got, rtt = self.answers.close(j)
        vals = {"lateness_us": lateness_us, "compute_us": compute_us}
        if period_us is not None:
            vals["period_us"] = period_us
        if got and math.isfinite(rtt):
            vals["rtt_us"] = rtt
            if j < self.rec.n_rows:
                self.rec.set_rtt(j, rtt)
        return self.mon.cycle(missed=not got and self.fault is None, **vals)

    def _cycle(self, k: int, wake_ns: int, lateness_us: float) -> float | None:
        """Cycle k: the torque, sample k out, one period of physics, the records. Returns the compute time
        (wake-up to physics done), us, or None when the run must end (non-finite physics)."""
        model, data = self.model, self.data
        self.rec.track_pass(data)
        tau, applied = self.drive.choose(k, data)
        if k == 0:  # sample 0 went out while priming
            fx, fy = self.sample0
            send_ns = self.answers.send_time(0)
        else:
            fx, fy = measure_force(model, data)
            send_ns = self._send_state(applied.flags, fx, fy)
            self.answers.sent(k, send_ns)
        self.kn.sample(k, data.Fn, send_ns)
        self.kn.applied(k, bool(applied.cmd_flags & CMD_KN_ACTIVE) or applied.kn > 0.0, self.now_ns())
        sample = Sample.of(model, data, fx, fy)
        step(model, data, tau[0], tau[1])
        compute_us = (self.now_ns() - wake_ns) * 1e-3
        rtt = float(self.answers.rtt_us[0]) if k == 0 else math.nan  # filled in when the cycle closes
        self.rec.record(k, sample, data, applied, self.seq - 1, rtt, lateness_us)
        if not all(map(math.isfinite, (data.q1, data.q2, data.qd1, data.qd2))):
            self.end(StopKind.FAULT, f"non-finite joint state at t={data.t:.4f} s")
            return None
        if self.fault is None and data.fn_peak > self.hard_limit:
            self._trip(f"hard force limit: true Fn {data.fn_peak:.1f} N > {self.hard_limit:g} N at t={data.t:.4f} s")
        self.rec.log_cycle(k, sample, data, applied.kn, compute_us, lateness_us, self.mon)
        return compute_us

    def _supervise(self, k: int) -> bool:
        """Stop request, the controller's CMD_FINAL, the command watchdog; False when the loop must end."""
        if self.stop_requested is not None:
            if self.fault is None:
                self.interrupted()
            return False
        if self.fault is None:
            if self.final_received is not None:
                self._trip(f"controller stopped before the end (CMD_FINAL"
                           f"{'|CMD_SAFE_STOP' if self.final_received.flags & CMD_SAFE_STOP else ''} "
                           f"at t={self.data.t:.4f} s)", peer_gone=True)
            elif k - self.last_cmd_rx_cycle >= self.watchdog_cycles:
                why = self.transport.filter.summary()  # issue 13: "rejected N forged messages (MAC)"
                self._trip(f"watchdog: no valid command for {(k - self.last_cmd_rx_cycle) * self.Ts * 1e3:.0f}"
                           f" ms (plant.watchdog_s = {self.cfg.plant.watchdog_s:g} s)" + (f"; {why}" if why else ""))
                self.watchdog_trip = True
            return True
        return self.data.t - self.fault_t < self.post_trip_s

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

    # ---- the live loop (blocking, on the FixedRateTimer) ------------------------------------------------
    def _loop(self) -> None:
        timer = FixedRateTimer(self.Ts, spin_us=spin_us_for(self.Ts))
        self.begin_loop()
        plant_clock = self.clock_mode == "plant"
        wall_loop0 = time.perf_counter()
        timer.start()
        completed = True
        for k in range(self.n_cycles):
            tick = timer.wait()
            if not self.tick(k, tick.deadline_ns + tick.lateness_ns, tick.lateness_ns * 1e-3, tick.skipped):
                completed = False
                break
            # wait for the answer to state k up to the next deadline itself: an answer due this cycle must be
            # in the queue before the next cycle chooses its torque. (Waiting only until the timer's spin
            # began lost every answer that came in the last spin_us: the spinning loop holds the GIL, so the
            # transport's receive callback could not queue it before the next cycle's drain.) Answered early,
            # the timer sleeps and spins to the deadline as usual; not answered, the next tick starts as soon
            # as the wait times out (a few tens of us late).
            if plant_clock and self.fault is None:
                self._await_answer(k, timer.deadline_ns(tick.index + 1))
        self.end_loop(completed)
        if completed and self.fault is None:
            self._done_phase(timer)
        self.wall_loop_s = time.perf_counter() - wall_loop0

    def _await_answer(self, k: int, deadline_ns: int) -> None:
        """Receive until the answer to state k (or the controller's final command) is in, or the deadline."""
        recv = self.transport.recv
        while not self.drive.mailbox.has_answer(k) and self.final_received is None:
            remaining = deadline_ns - self.now_ns()
            if remaining <= 0:
                return
            msg = recv(remaining * 1e-9)
            if msg is not None:
                self._on_message(msg, self.now_ns())

    def _done_phase(self, timer: FixedRateTimer) -> None:
        """Scenario over: publish FLAG_DONE states until the controller's CMD_FINAL (or DONE_CYCLES)."""
        for i in range(DONE_CYCLES):
            timer.wait()
            self.alive()
            if not self.done_tick(i):
                break
        if self.final_received is None and self.stop_requested is None:
            log.warning("no CMD_FINAL from the controller after the scenario's end")

    # ---- lifecycle (hil_core.node.Node.run) ---------------------------------------------------------
    def start_head(self) -> str:
        return f"start {self.cfg.scenario.name}, {self.n_cycles} cycles at {1.0 / self.Ts:g} Hz"

    def summary_line(self) -> str:
        s = self.mon.summary()
        q = s["quantities"].get("rtt_us", {})
        p999 = q.get("p999")
        return (f"stop, {s['cycles']} cycles, {s['misses']} misses (max run {s['max_consecutive_misses']}), "
                f"rtt p99.9 {p999 if p999 is not None else '-'} us, status {self.status}{self.rejects_note()}")

    def open(self) -> bool:
        try:
            self.transport = open_transport(self.cfg, "plant")
        except ConfigError:
            raise
        except Exception as e:
            self.end(StopKind.FAULT, f"cannot open the {self.cfg.transport.kind} transport: {e}")
            return False
        return True

    def started(self) -> None:
        self.rec.log_static_telemetry(self.data)
        # READY once listening: under systemd the controller unit (After=grind-plant) starts only then,
        # so waiting for the controller first would deadlock the two units
        self.notifier.ready(self._waiting_text())

    def paired(self) -> None:
        self.session += 1
        self.session_paired = True
        self.notifier.status(f"plant pairing: session {self.session}, {self.cfg.scenario.name}")
        if self.tel is not None and self.session == 1:
            # the sender shares the GIL: hand it back within ~0.2 ms, not CPython's 5 ms
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            # the sender's start (import, SDK warm-up) holds the GIL for a while: not in the loop
            self.tel.wait_ready(self.cfg.transport.ready_timeout_s)

    def loop(self) -> None:
        if self._prime():
            self.notifier.status(f"plant running: session {self.session}, {self.cfg.scenario.name}")
            self._loop()

    def finished(self) -> None:
        if self.stop_requested is not None:
            self.interrupted()

    def rearm(self) -> bool:
        """plant.serve, after a session (run to its end, tripped, or its controller gone; the safe hold is
        over): the final heartbeat to a controller that may still listen, the session's outputs, then a
        fresh emulator that waits for the next controller. Without plant.serve, or once stopped: False."""
        if not self.cfg.plant.serve or self.stop_requested is not None:
            return False
        if self.session_paired:
            self.send_final_heartbeat()
            self.alive()
            self.write_outputs()
            log.info("session %d: %s", self.session, self.summary_line())
            self.last_session_status = self.status
        self._new_session()
        self.alive()
        self.notifier.status(self._waiting_text())
        log.info("re-armed: waiting for the next controller (session %d)", self.session + 1)
        return True

    def send_final_heartbeat(self) -> None:
        self._send_heartbeat(STATUS_FAULT if self.exit_code not in (EXIT_OK, EXIT_INTERRUPTED)
                             else STATUS_STOPPING, final=True)

    # ---- outputs (plant_emulator.records) -----------------------------------------------------------
    def metrics(self) -> dict:
        timing = self.mon.summary()
        timing["kn_switch"] = self.kn.summary()
        timing["overrun_ticks"] = self.counts["overrun_ticks"]
        return self.rec.metrics(self.data, self.run_figures(self.rec.n_rows * self.Ts), self.session, dict(
            hard_force_limit_N=self.hard_limit, timing=timing, transport=self.transport_metrics(),
            commands=dict(self.counts), fault=self.fault, rt=self.rt_report.as_dict() if self.rt_report else None,
            config=resolved_dict(self.cfg)))

    def write_outputs(self) -> None:
        if self.cfg.plant.serve and not self.session_paired:
            return  # a service stopped while waiting: no session to write (the last one is on disk)
        self.out.mkdir(parents=True, exist_ok=True)
        if self.fault is not None or self.exit_code not in (EXIT_OK, EXIT_INTERRUPTED):
            path = self.rec.dump_recorder(self.out, self.fault or self.status)
            if path is not None:
                log.warning("flight recorder: %s", path)
        m = self.metrics()
        self.alive()  # progress: the outputs of a long session take a while to write
        self.rec.write(self.out, self.data, m, self.alive)
