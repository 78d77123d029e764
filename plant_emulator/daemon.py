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

Misses and faults (issue 4 policies):
  - no command for a cycle: the last torque is held for ONE cycle (FLAG_HELD_LAST); from the second
    consecutive miss the plant applies its own hold (damped joint PD + gravity compensation,
    FLAG_SAFE_REACTION) until a command comes back;
  - no valid command for plant.watchdog_s of plant time (counted in cycles, so a stall of the plant
    itself is not blamed on the controller), the controller's CMD_FINAL before the scenario's end, or a
    true normal force above the hard limit (safety.hard_force_limit_N, default 2 x F_nmax): trip. The
    plant applies its safe reaction (joint hold + retract along -n by safety.retract_mm over
    safety.retract_time_s), sets FLAG_FAULT and ignores every command until re-armed. It keeps
    publishing for the retract time + 0.1 s, then dumps its flight recorder and ends the session: it
    exits, or with plant.serve (the systemd unit) writes the session's outputs, re-arms with a fresh
    emulator state and waits for the next controller (indefinitely, feeding systemd's watchdog);
  - a command is applied at most once (dedupe by state_seq); duplicates are counted.
Plant time is cycle count x period: a stalled plant does not jump its physics, it is late (lateness,
skipped ticks counted as overruns).

Outputs in the run directory: plant_metrics.json (hil_core.metrics.run_metrics of the TRUE records and
the real workpiece profiles, timing, transport counters, status), plant_timeseries.csv, plant_profile.csv
and, on a trip, flight_recorder_plant.csv (last 2 s).
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from hil_core.config import Config, ConfigError, resolved_dict
from hil_core.flight_recorder import FlightRecorder
from hil_core.live import open_transport, spin_us_for
from hil_core.metrics import run_metrics
from hil_core.node import RUNNING, ExitCode, Node, StopKind, write_json_atomic
from hil_core.scheduler import FixedRateTimer
from hil_core.sdnotify import SdNotifier
from hil_core.telemetry import GIL_SWITCH_INTERVAL_S, telemetry_report
from hil_core.timing import DeadlineMonitor
from plant_emulator.drive import CommandMailbox, KnSwitchLatency, MissPolicy, Post
from plant_emulator.hold import JointHold
from plant_emulator.plant import PlantData, PlantModel, measure_force, step, tool_height_mm, tool_position
from protocol.messages import (
    CMD_FINAL,
    CMD_KN_ACTIVE,
    CMD_SAFE_STOP,
    FLAG_DONE,
    FLAG_FAULT,
    FLAG_HELD_LAST,
    FLAG_SAFE_REACTION,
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

TIMESERIES_COLUMNS = (
    "t", "pass_index", "q1", "q2", "qd1", "qd2", "x", "y", "s_mm", "Fn", "Ft", "Fn_peak", "Fn_measured", "kn",
    "tau1", "tau2", "error_normal_m", "surface_mm", "tool_height_mm", "cmd_state_seq", "flags", "rtt_us",
    "lateness_us",
)
RECORDER_COLUMNS = (
    "t_s", "seq", "q1", "q2", "qd1", "qd2", "Fn", "Ft", "Fx_measured", "Fy_measured", "tau1", "tau2",
    "cmd_state_seq", "cmd_kn", "cmd_flags", "flags", "lateness_us",
)
RTT_COL = TIMESERIES_COLUMNS.index("rtt_us")
HEARTBEAT_PERIOD_S = 0.1
PROGRESS_PERIOD_S = 5.0  # a progress line (and sd_notify STATUS=) this often on long runs
PRIME_RESEND_S = 0.01  # re-send sample 0 this often until the controller answers
DONE_CYCLES = 50  # publish FLAG_DONE states at most this many cycles, waiting for CMD_FINAL
POST_TRIP_EXTRA_S = 0.1  # after a trip: publish for retract_time_s + this, then stop
KN_EVENT_TIMEOUT_S = 0.1  # a crossing not answered by kn within this counts as unanswered


class PlantDaemon(Node):
    """One run of the live plant. `run()` (hil_core.node) returns the exit code; outputs are written whatever
    happens."""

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
        self.F_nmax = cfg.control.F_nmax_N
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
        self.rows = np.full((self.n_cycles, len(TIMESERIES_COLUMNS)), np.nan)
        # per-cycle cost of the telemetry calls (ns), reported in plant_metrics.json["telemetry"]
        self.tel_ns = np.zeros(self.n_cycles if telemetry is not None else 0, dtype=np.int64)
        # across sessions (plant.serve): the sequence numbers go on (a new controller accepts any)
        self.seq = 0  # JointState seq (also counts priming re-sends)
        self.session = 0  # sessions begun (a controller paired); plant.serve runs one after the other
        self.session_paired = False  # this session got past the handshake: it has outputs to write
        self.last_session_status: str | None = None
        self._new_session()
        # telemetry geometry: arm 50 Hz, cut profile 10 Hz (the scalars go out every cycle)
        self.surface_every = max(1, int(round(0.1 / self.Ts)))
        self.arm_every = max(1, int(round(0.02 / self.Ts)))
        self.part = self._part_profile_slice()
        self.r_wheel = cfg.grinding.wheel_diameter_mm * 0.5e-3

    def _new_session(self) -> None:
        """The emulator's state for the next controller (plant.serve re-arms with it): a fresh part, the
        arm at its start pose, new monitors and counters. The transport, the RT setup and the sequence
        numbers stay."""
        cfg = self.cfg
        self.stop = RUNNING
        self.data = PlantData(self.model, cfg)
        self.mon = DeadlineMonitor(self.timing_cfg)
        self.recorder = FlightRecorder(RECORDER_COLUMNS, capacity_cycles=int(2.5 / self.Ts) + 10)
        self.rows.fill(np.nan)
        self.n_rows = 0
        self.tel_ns.fill(0)
        self.session_paired = False
        self.wall0 = time.perf_counter()
        self.wall_loop_s = 0.0
        # loop state
        self.cycle_seq_base = 0  # state seq of cycle k (k >= 1) = base + k
        self.prime_seq = -1  # seq of the sample-0 state the controller answered
        self.mailbox = CommandMailbox(self.delay, self.clock_mode)  # which command drives cycle k
        self.misses = MissPolicy()
        self.fresh_rtt_us: float | None = None  # controller clock: a new command arrived this cycle
        self.waiting_cycle = -1  # cycle whose answer the plant is waiting for
        self.last_closed_cycle = -1  # an answer arriving after its cycle closed is late, not a hit
        self.last_cmd_rx_cycle = 0  # watchdog: cycle in which the last valid command arrived
        self.last_peer_rx_ns = 0  # any valid message from the controller
        self.final_received: TorqueCommand | None = None
        self.send_ns = np.zeros(256, dtype=np.int64)  # ring: send time of the state of cycle k
        self.got_answer = bytearray(256)  # ring: answer of cycle k arrived before its cycle closed
        self.rtt_us = np.full(256, np.nan)
        self.tau = (0.0, 0.0)
        self.hold: JointHold | None = None
        self.fault: str | None = None
        self.fault_t = 0.0
        self.peer_gone = False
        self.watchdog_trip = False
        self.last_cmd: TorqueCommand | None = None
        self.k = 0
        # counters reported in plant_metrics.json
        self.counts = {"commands_applied": 0, "held_last": 0, "substitute_hold": 0, "safe_reaction": 0,
                       "late_commands": 0, "duplicate_answers": 0, "future_state_seq": 0,
                       "ignored_after_fault": 0, "overrun_ticks": 0}
        # kn switch latency (plant side): true Fn crosses F_nmax -> a CMD_KN_ACTIVE command is applied
        self.kn = KnSwitchLatency(self.F_nmax, cfg.control.hysteresis_N, KN_EVENT_TIMEOUT_S / self.Ts,
                                  self.kn_budget_us)
        self.profiles: list[tuple[np.ndarray, np.ndarray]] = []
        self.next_hb = self.next_progress = 0.0

    @property
    def exit_code(self) -> int:
        # a service (plant.serve) stopped on request ends cleanly, whatever its last session's status (that
        # is in plant_metrics.json): `systemctl stop` must not leave the unit failed
        if self.cfg.plant.serve and self.stop_requested is not None:
            return EXIT_INTERRUPTED
        return self.stop.exit_code

    # ---- messages -----------------------------------------------------------------------------
    def _cycle_of(self, state_seq: int) -> int | None:
        if state_seq == self.prime_seq:
            return 0
        if state_seq > self.cycle_seq_base and self.prime_seq >= 0:
            return state_seq - self.cycle_seq_base
        return None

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
        cycle = self._cycle_of(msg.state_seq)
        if cycle is None:
            self.counts[Post.UNKNOWN.value] += 1  # answers a priming state or something older
            return
        posted = self.mailbox.post(cycle, msg, self.k)
        if posted is not Post.FUTURE and msg.flags & CMD_FINAL:
            # honoured only here: authenticated (transport), from the peer, in the seq window, and answering a
            # state this plant did send (issue 13: a lone forged CMD_FINAL used to end the run)
            self.final_received = msg
        if posted is Post.FUTURE or posted is Post.DUPLICATE:
            self.counts[posted.value] += 1
            return
        i = cycle & 255
        if self.clock_mode == "controller":
            # a cycle is served when any new command arrived during it (the newest is applied next)
            if posted is Post.ACCEPTED:
                self.last_cmd_rx_cycle = self.k  # watchdog: fed only by a command that will be applied
                self.fresh_rtt_us = (rx_ns - int(self.send_ns[i])) * 1e-3 if cycle > self.k - 256 else math.nan
            return
        if not self.got_answer[i] and cycle > self.last_closed_cycle:
            self.got_answer[i] = 1
            self.rtt_us[i] = (rx_ns - int(self.send_ns[i])) * 1e-3
        elif self.last_closed_cycle - 250 < cycle <= self.last_closed_cycle and 0 < cycle < self.n_rows:
            # after its cycle closed: a miss for the monitor, but its round trip still goes into the time
            # series, or the column would hold only the answers faster than a period (censored percentiles)
            self.rows[cycle, RTT_COL] = (rx_ns - int(self.send_ns[i])) * 1e-3
        if posted is Post.LATE:
            self.counts["late_commands"] += 1  # the torque of the cycle it was due in is already chosen
            return
        self.last_cmd_rx_cycle = self.k  # watchdog: fed only by a command that can still be applied

    def _drain(self) -> None:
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

    def _prime(self) -> bool:
        """Publish sample 0 until the controller answers it (the loop then starts in step)."""
        deadline = self.now_s() + self.cfg.transport.ready_timeout_s
        fx, fy = measure_force(self.model, self.data)
        self.sample0 = (fx, fy)
        sent: dict[int, int] = {}
        next_send = next_hb = 0.0
        while self.stop_requested is None:
            now = self.now_s()
            self.alive()
            if now >= next_send:
                sent[self.seq] = self._send_state(0, fx, fy)
                next_send = now + PRIME_RESEND_S
            if now >= next_hb:
                self._send_heartbeat(STATUS_RUNNING)
                next_hb = now + HEARTBEAT_PERIOD_S
            msg = self.transport.recv(0.002)
            if type(msg) is TorqueCommand and msg.state_seq in sent:
                self.prime_seq = msg.state_seq
                self.cycle_seq_base = self.seq - 1
                self.mailbox.post(0, msg, 0)
                self.send_ns[0] = sent[msg.state_seq]
                self.got_answer[0] = 1
                self.rtt_us[0] = (self.now_ns() - sent[msg.state_seq]) * 1e-3
                self.fresh_rtt_us = self.rtt_us[0]
                self.last_peer_rx_ns = self.now_ns()
                return True
            if msg is not None:
                self.last_peer_rx_ns = self.now_ns()
            if now > deadline:
                self.end(StopKind.PEER_LOST, "the controller did not answer the first state within "
                         f"transport.ready_timeout_s = {self.cfg.transport.ready_timeout_s:g} s")
                return False
        return False

    # ---- the loop ---------------------------------------------------------------------------------
    def _trip(self, reason: str, peer_gone: bool = False) -> None:
        if self.fault is not None:
            return
        self.fault = reason
        self.fault_t = self.data.t
        self.peer_gone = peer_gone
        self.hold = JointHold(self.model, self.data, self.cfg.safety.retract_mm * 1e-3,
                              self.cfg.safety.retract_time_s, bandwidth_hz=self.hold_bw_hz)
        self.mailbox.clear()
        log.warning("trip at t=%.4f s: %s", self.data.t, reason)
        self._send_heartbeat(STATUS_FAULT)  # tells the controller why, before the faulted states arrive
        self.notifier.status(f"plant safe hold: session {self.session}, {reason}")

    def _choose_torque(self, k: int):
        """(tau, flags, kn of the applied command, its state_seq or -1, its flags)."""
        if self.fault is not None:
            self.counts["safe_reaction"] += 1
            return self.hold.torque(self.data), FLAG_FAULT | FLAG_SAFE_REACTION, 0.0, -1, 0
        cmd, startup = self.mailbox.choose(k)
        if startup:
            # before the first answer is due the drive holds the first command (as the simulator does)
            if cmd is not None:
                self.misses.hit()
                self.tau = cmd.tau
                return cmd.tau, 0, cmd.kn, -1, cmd.flags
        if cmd is not None:
            self.misses.hit()
            self.hold = None
            self.tau = cmd.tau
            self.counts["commands_applied"] += 1
            self.last_cmd = cmd
            return cmd.tau, 0, cmd.kn, cmd.state_seq, cmd.flags
        if self.misses.miss() == MissPolicy.HELD_LAST:
            self.counts["held_last"] += 1
            last = self.last_cmd
            return self.tau, FLAG_HELD_LAST, (last.kn if last else 0.0), -1, (last.flags if last else 0)
        if self.hold is None:
            d = self.data
            self.hold = JointHold(self.model, d, 0.0, 1.0, force_cap_N=math.hypot(d.meas_x, d.meas_y),
                                  bandwidth_hz=self.hold_bw_hz)
        self.counts["substitute_hold"] += 1
        self.tau = self.hold.torque(self.data)
        return self.tau, FLAG_SAFE_REACTION, 0.0, -1, 0

    def _close_cycle(self, j: int, lateness_us: float, compute_us: float, period_us: float | None) -> bool:
        i = j & 255
        self.last_closed_cycle = j
        vals = {"lateness_us": lateness_us, "compute_us": compute_us}
        if period_us is not None:
            vals["period_us"] = period_us
        if self.clock_mode == "controller":
            got = self.fresh_rtt_us is not None
            rtt = self.fresh_rtt_us
            self.fresh_rtt_us = None
        else:
            got = bool(self.got_answer[i])
            rtt = float(self.rtt_us[i])
            self.got_answer[i] = 0
        if got and math.isfinite(rtt):
            vals["rtt_us"] = rtt
            if j < self.n_rows:
                self.rows[j, RTT_COL] = rtt
        return self.mon.cycle(missed=not got and self.fault is None, **vals)

    def _loop(self) -> None:
        timer = FixedRateTimer(self.Ts, spin_us=spin_us_for(self.Ts))
        wp = self.data.workpiece
        self.pass_start_profile = wp.profile("before")
        self.k_pass = 0
        prev = None  # (lateness_us, compute_us, period_us) of the previous cycle, closed after its wait
        last_wake = None
        self.next_hb = self.now_s() + HEARTBEAT_PERIOD_S
        self.next_progress = self.now_s() + PROGRESS_PERIOD_S
        post_trip_s = self.cfg.safety.retract_time_s + POST_TRIP_EXTRA_S
        plant_clock = self.clock_mode == "plant"
        wall_loop0 = time.perf_counter()
        timer.start()
        for k in range(self.n_cycles):
            self.k = k
            tick = timer.wait()
            # systemd's watchdog: fed by every cycle the loop runs, whatever the controller does (a missing
            # controller is the command watchdog's business, a stuck plant loop is systemd's)
            self.watchdog.feed()
            wake_ns = tick.deadline_ns + tick.lateness_ns
            if tick.skipped:
                self.counts["overrun_ticks"] += tick.skipped
            self._drain()
            if prev is not None:
                self._close_cycle(k - 1, *prev)
            if not self._supervise(k, post_trip_s):
                break
            lateness_us = tick.lateness_ns * 1e-3
            compute_us = self._cycle(k, wake_ns, lateness_us)
            if compute_us is None:
                break
            prev = (lateness_us, compute_us, (wake_ns - last_wake) * 1e-3 if last_wake is not None else None)
            last_wake = wake_ns
            self._periodic(k)
            # wait for the answer to state k up to the next deadline itself: an answer due this cycle must be
            # in the queue before the next cycle chooses its torque. (Waiting only until the timer's spin
            # began lost every answer that came in the last spin_us: the spinning loop holds the GIL, so the
            # transport's receive callback could not queue it before the next cycle's drain.) Answered early,
            # the timer sleeps and spins to the deadline as usual; not answered, the next tick starts as soon
            # as the wait times out (a few tens of us late).
            if plant_clock and self.fault is None:
                self._await_answer(k, timer.deadline_ns(tick.index + 1))
        else:
            self.k = self.n_cycles
            if prev is not None:
                self._drain()
                self._close_cycle(self.n_cycles - 1, *prev)
            if self.fault is None:
                self._done_phase(timer)
        self.wall_loop_s = time.perf_counter() - wall_loop0
        self.profiles.append((self.pass_start_profile, wp.profile("after")))
        if self.fault is not None:
            if self.watchdog_trip:
                # at the end of the safe reaction: is the controller still alive (its heartbeats)?
                self.peer_gone = self.now_ns() - self.last_peer_rx_ns > 3 * HEARTBEAT_PERIOD_S * 1e9
            self.end(StopKind.PEER_LOST if self.peer_gone else StopKind.FAULT, self.fault)

    def _cycle(self, k: int, wake_ns: int, lateness_us: float) -> float | None:
        """Cycle k: the torque, sample k out, one period of physics, the records. Returns the compute time
        (wake-up to physics done), us, or None when the run must end (non-finite physics)."""
        model, data = self.model, self.data
        nx, ny = model.frame.nx, model.frame.ny
        wp = data.workpiece
        if data.pass_index != self.k_pass:
            self.profiles.append((self.pass_start_profile, wp.profile("before")))
            self.pass_start_profile = wp.profile("before")
            self.k_pass = data.pass_index
        tau, flags, kn, cmd_seq, cmd_flags = self._choose_torque(k)
        # sample k: sensor, state out
        if k == 0:
            fx, fy = self.sample0
            send_ns = int(self.send_ns[0])
        else:
            fx, fy = measure_force(model, data)
            send_ns = self._send_state(flags, fx, fy)
            self.send_ns[k & 255] = send_ns
        self.kn.sample(k, data.Fn, send_ns)
        self.kn.applied(k, bool(cmd_flags & CMD_KN_ACTIVE) or kn > 0.0, self.now_ns())
        x, y = tool_position(model, data)
        t_s, fn_s, ft_s, s_s, hs_s = data.t, data.Fn, data.Ft, data.s_mm, data.h_surface_mm
        q1, q2, qd1, qd2 = data.q1, data.q2, data.qd1, data.qd2

        step(model, data, tau[0], tau[1])
        compute_us = (self.now_ns() - wake_ns) * 1e-3

        xd, yd, _, _ = model.timeline.desired(t_s)
        rtt = float(self.rtt_us[0]) if k == 0 else math.nan  # filled in when the cycle closes
        self.rows[k] = (
            t_s, data.pass_index, q1, q2, qd1, qd2, x, y, s_s, fn_s, ft_s, data.fn_peak, fx * nx + fy * ny,
            kn, data.tau1, data.tau2, (xd - x) * nx + (yd - y) * ny, hs_s, tool_height_mm(model, x, y),
            cmd_seq, flags, rtt, lateness_us,
        )
        self.n_rows = k + 1
        self.recorder.append((t_s, self.seq - 1, q1, q2, qd1, qd2, fn_s, ft_s, fx, fy, data.tau1, data.tau2,
                              cmd_seq, kn, cmd_flags, flags, lateness_us))
        if not all(map(math.isfinite, (data.q1, data.q2, data.qd1, data.qd2))):
            self.end(StopKind.FAULT, f"non-finite joint state at t={data.t:.4f} s")
            return None
        if self.fault is None and data.fn_peak > self.hard_limit:
            self._trip(f"hard force limit: true Fn {data.fn_peak:.1f} N > {self.hard_limit:g} N at t={data.t:.4f} s")
        tel = self.tel
        if tel is not None:
            t_tel = time.perf_counter_ns()
            tel.log("plant", t_s, {
                "force/Fn": fn_s, "force/Ft": ft_s, "force/Fn_peak": data.fn_peak,
                "force/Fn_measured": fx * nx + fy * ny, "kn_applied": kn, "s_mm": s_s, "surface_mm": hs_s,
                "tool/x": x, "tool/y": y, "timing/compute_us": compute_us, "timing/lateness_us": lateness_us,
                # the deadline monitor as of the last closed cycle, beside controller/deadline/*
                "deadline/misses": self.mon.misses, "deadline/consecutive_misses": self.mon.consecutive_misses,
                "deadline/success_rate": self.mon.success_rate,
            })
            self._log_geometry(k, t_s, q1, x, y)
            self.tel_ns[k] = time.perf_counter_ns() - t_tel
        return compute_us

    def _supervise(self, k: int, post_trip_s: float) -> bool:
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
        return self.data.t - self.fault_t < post_trip_s

    def _log_geometry(self, k: int, t_s: float, q1: float, x: float, y: float) -> None:
        """Telemetry at low rate: the arm at 50 Hz (base, elbow, tool point; the wheel touches the part at the
        tool point, its centre stands back from it along -n), the cut profile at 10 Hz."""
        if k % self.arm_every == 0:
            nx, ny, r, l1 = self.model.frame.nx, self.model.frame.ny, self.r_wheel, self.model.arm.l1
            self.tel.log_arm(t_s, ((0.0, 0.0), (l1 * math.cos(q1), l1 * math.sin(q1)), (x, y)),
                             (x - nx * r, y - ny * r), r)
        if k % self.surface_every == 0:
            part, part_x_m = self.part
            self.tel.log_surface("after", part_x_m, self.data.workpiece.after[part], t_s)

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

    def _await_answer(self, k: int, deadline_ns: int) -> None:
        """Receive until the answer to state k (or the controller's final command) is in, or the deadline."""
        self.waiting_cycle = k
        recv = self.transport.recv
        while not self.mailbox.has_answer(k) and self.final_received is None:
            remaining = deadline_ns - self.now_ns()
            if remaining <= 0:
                return
            msg = recv(remaining * 1e-9)
            if msg is not None:
                self._on_message(msg, self.now_ns())

    def _done_phase(self, timer: FixedRateTimer) -> None:
        """Scenario over: publish FLAG_DONE states until the controller's CMD_FINAL (or DONE_CYCLES)."""
        fx, fy = measure_force(self.model, self.data)
        for i in range(DONE_CYCLES):
            timer.wait()
            self.alive()
            self.k = self.n_cycles + i  # the DONE state of this cycle may be answered (with CMD_FINAL)
            self._drain()
            if self.final_received is not None or self.stop_requested is not None:
                break
            self._send_state(FLAG_DONE, fx, fy)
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
        if self.tel is not None:
            self._log_static_telemetry()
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

    def _part_profile_slice(self) -> tuple[slice, np.ndarray]:
        """Profile samples on the part only (the air around it sits at AIR_MM = -1 m and would squash the
        plot), every 10th: (slice into the workpiece arrays, their s in m)."""
        wp = self.data.workpiece
        inside = np.nonzero((wp.s_mm >= 0.0) & (wp.s_mm <= self.cfg.workpiece.length_mm))[0]
        part = slice(int(inside[0]), int(inside[-1]) + 1, 10) if len(inside) else slice(0, len(wp.s_mm), 10)
        return part, wp.s_mm[part] * 1e-3

    def _log_static_telemetry(self) -> None:
        wp = self.data.workpiece
        part, x_m = self._part_profile_slice()
        self.tel.log_surface("before", x_m, wp.initial[part], None)
        # series colours as in hil_core/blueprint.py, but static on the data: they hold in any layout
        self.tel.log_series_style("plant/force/Fn", (150, 150, 150), "Fn (plant, true)")
        self.tel.log_series_style("plant/force/Fn_peak", (110, 110, 110), "Fn peak (plant, true)")

    # ---- outputs ------------------------------------------------------------------------------------
    def metrics(self) -> dict:
        cfg = self.cfg
        rows = self.rows[: self.n_rows]
        rec = {c: rows[:, i] for i, c in enumerate(TIMESERIES_COLUMNS)}
        rec["pass_index"] = rec["pass_index"].astype(int)
        wp = self.data.workpiece
        profiles = self.profiles or [(wp.profile("before"), wp.profile("after"))]
        m = run_metrics(cfg, rec, wp.s_mm, profiles)
        fn = rec["Fn"]
        timing = self.mon.summary()
        timing["kn_switch"] = self.kn.summary()
        timing["overrun_ticks"] = self.counts["overrun_ticks"]
        m.update(
            **self.run_figures(self.n_rows * self.Ts),
            session=self.session,
            fn_true_max_N=float(np.nanmax(fn)) if len(fn) else None,
            fn_peak_true_max_N=float(np.nanmax(rec["Fn_peak"])) if len(fn) else None,
            hard_force_limit_N=self.hard_limit,
            timing=timing,
            transport=self.transport_metrics(),
            commands=dict(self.counts),
            fault=self.fault,
            rt=self.rt_report.as_dict() if self.rt_report else None,
            config=resolved_dict(cfg),
            telemetry=telemetry_report(self.tel, self.tel_ns[: self.n_rows]),
        )
        return m

    def write_outputs(self) -> None:
        if self.cfg.plant.serve and not self.session_paired:
            return  # a service stopped while waiting: no session to write (the last one is on disk)
        self.out.mkdir(parents=True, exist_ok=True)
        if self.fault is not None or self.exit_code not in (EXIT_OK, EXIT_INTERRUPTED):
            if self.recorder.appended:
                path = self.recorder.dump(self.out / "flight_recorder_plant.csv", self.fault or self.status)
                log.warning("flight recorder: %s", path)
        m = self.metrics()
        self.alive()  # progress: the outputs of a long session take a while to write
        write_json_atomic(self.out / "plant_metrics.json", m)
        rows = self.rows[: self.n_rows]
        np.savetxt(self.out / "plant_timeseries.csv", rows, delimiter=",", header=",".join(TIMESERIES_COLUMNS),
                   comments="", fmt="%.9g")
        self.alive()
        wp = self.data.workpiece
        profiles = self.profiles or [(wp.profile("before"), wp.profile("after"))]
        cols = [wp.s_mm, wp.initial] + [a for _, a in profiles]
        names = ["s_mm", "initial_mm"] + [f"after_pass{i + 1}_mm" for i in range(len(profiles))]
        np.savetxt(self.out / "plant_profile.csv", np.column_stack(cols), delimiter=",", header=",".join(names),
                   comments="", fmt="%.6g")
