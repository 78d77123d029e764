"""The controller as a live process: a thin imperative shell around controller.law.HybridForceLaw.

Clock `plant` (default): block on recv for the next JointState (drained to the newest if several are
queued; the skipped ones are misses), compute `law(state, period)` and send the TorqueCommand at once
(state_seq and the state's send time echoed, CMD_KN_ACTIVE when eq. 16's branch is on).
Clock `controller`: a FixedRateTimer (absolute deadlines, sleep then spin) wakes the loop; it drains to
the newest state, records its age and the wake-up lateness, and computes on it if it is new.

Either way the law never runs on a state older than safety.max_state_age_s (send_time_ns against
self.now_ns(): both processes on one host); such a state is a miss. Per cycle the deadline
monitor (hil_core.timing) records state_age_us, compute_us (receipt or wake-up -> command sent),
state_to_command_us (state sent -> command sent), period_us and, controller clock, lateness_us.

Safe stop (status and exit code 3): consecutive misses longer than timing.consecutive_miss_limit_s, a
measured Fn above the hard limit: `law.begin_retract` for safety.retract_time_s (commands flagged
CMD_SAFE_STOP), then a CMD_FINAL command. A plant state with FLAG_FAULT: the plant ignores commands
now, so the controller sends CMD_FINAL at once and stops. SIGTERM/SIGINT: the same retract, then
CMD_FINAL, exit 130. Peer lost (no state for plant.watchdog_s, or the plant announced it is
stopping): exit 4. Every run writes metrics.json (same keys as `grind sim` plus timing, transport),
timeseries.csv, and on a trip flight_recorder_controller.csv (last 2 s).

The controller has no access to the true workpiece: s_mm and the cut profile are estimated from its
own nominal model (estimate_cut): a part sample the tool point crossed is cut down to the tool.
"""

from __future__ import annotations

import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from controller.law import RobotState, make_law
from hil_core.config import Config, ConfigError, resolved_dict
from hil_core.flight_recorder import FlightRecorder
from hil_core.live import open_transport, spin_us_for
from hil_core.metrics import run_metrics
from hil_core.node import ExitCode, Node, StopKind, write_json_atomic
from hil_core.scenario import PartCoordinates, Timeline
from hil_core.scheduler import FixedRateTimer
from hil_core.sdnotify import SdNotifier
from hil_core.telemetry import GIL_SWITCH_INTERVAL_S, telemetry_report
from hil_core.timing import DeadlineMonitor
from hil_core.workpiece import Workpiece
from protocol.messages import (
    CMD_FINAL,
    CMD_KN_ACTIVE,
    CMD_SAFE_STOP,
    FLAG_DONE,
    FLAG_FAULT,
    FLAG_HELD_LAST,
    STATUS_FAULT,
    STATUS_OK,
    STATUS_RUNNING,
    STATUS_STOPPING,
    Heartbeat,
    JointState,
    TorqueCommand,
)

log = logging.getLogger("controller")

EXIT_OK, EXIT_FAULT, EXIT_PEER_LOST, EXIT_INTERRUPTED = (int(c) for c in (ExitCode.OK, ExitCode.FAULT,
                                                         ExitCode.PEER_LOST, ExitCode.INTERRUPTED))

TIMESERIES_COLUMNS = (
    "t", "pass_index", "q1", "q2", "qd1", "qd2", "x", "y", "s_mm", "Fn", "Fn_peak", "Fn_measured", "kn",
    "tau1", "tau2", "tau_p1", "tau_p2", "tau_bar1", "tau_bar2", "tau_hat1", "tau_hat2", "error_normal_m",
    "tool_height_mm", "state_seq", "state_age_us", "state_to_command_us", "plant_flags",
)
RECORDER_COLUMNS = (
    "t_s", "state_seq", "q1", "q2", "qd1", "qd2", "Fx", "Fy", "plant_flags", "state_age_us", "cmd_seq", "tau1",
    "tau2", "kn", "cmd_flags", "state_to_command_us",
)
HEARTBEAT_PERIOD_S = 0.1
FINAL_HEARTBEAT_WAIT_S = 0.5  # after the scenario: wait this long for the plant's final stats


def estimate_cut(s_grid: np.ndarray, before: np.ndarray, s_mm: np.ndarray, tool_height_mm: np.ndarray) -> np.ndarray:
    """The profile after a pass, estimated from the tool's track: every grid sample inside the scanned
    range is cut down to the tool height there (linear interpolation between recorded cycles)."""
    after = np.array(before, dtype=float)
    ok = np.isfinite(s_mm) & np.isfinite(tool_height_mm)
    s, h = s_mm[ok], tool_height_mm[ok]
    if len(s) < 2:
        return after
    order = np.argsort(s, kind="stable")
    s, h = s[order], h[order]
    inside = (s_grid >= s[0]) & (s_grid <= s[-1])
    after[inside] = np.minimum(after[inside], np.interp(s_grid[inside], s, h))
    return after


class ControllerDaemon(Node):
    """One run of the live controller. `run()` (hil_core.node) returns the exit code; outputs are written
    whatever happens."""

    ROLE = "controller"
    log = log

    def __init__(self, cfg: Config, out_dir: Path, telemetry=None, notifier: SdNotifier | None = None,
                 clock_ns=time.monotonic_ns):
        super().__init__(cfg, out_dir, telemetry, notifier, clock_ns)
        self.law = make_law(cfg)
        self.arm = cfg.nominal_arm().params()
        self.timeline = Timeline.from_config(cfg)
        self.max_age_ns = int(cfg.safety.max_state_age_s * 1e9)
        self.peer_lost_ns = int(cfg.plant.watchdog_s * 1e9)
        self.hard_limit = cfg.hard_force_limit_N
        self.tau_max = min(cfg.nominal_arm().tau_max_Nm, cfg.transport.inbound.tau_max_Nm)
        budgets = dict(cfg.timing.budgets_us)
        budgets.pop("kn_switch_us", None)  # measured on the plant side
        budgets.pop("rtt_us", None)  # the plant's (state sent -> command received there)
        if self.clock_mode == "plant":
            budgets.pop("lateness_us", None)  # no timer of our own: we wake on the state
        # plant clock: the command must be out before the plant's next cycle starts; controller clock: the
        # state waits for our tick (up to a period) on top of that
        budgets.setdefault("state_to_command_us", self.Ts * 1e6 * (1 if self.clock_mode == "plant" else 2))
        tcfg = cfg.timing.model_copy(update={"budgets_us": budgets})
        self.mon = DeadlineMonitor(tcfg)
        self.recorder = FlightRecorder(RECORDER_COLUMNS, capacity_cycles=int(2.5 / self.Ts) + 10)
        n_cycles = int(round(self.timeline.total_s / self.Ts))
        self.rows = np.full((n_cycles + 16, len(TIMESERIES_COLUMNS)), np.nan)
        self.n_rows = 0
        self.rows_dropped = 0
        # per-cycle cost of the telemetry call (ns), reported in metrics.json["telemetry"]
        self.tel_ns = np.zeros(len(self.rows) if telemetry is not None else 0, dtype=np.int64)
        self.n_tel = 0
        self.last_row_t_ns = -1
        self.part = PartCoordinates.from_config(cfg)  # s_mm and tool height from the nominal model
        self.cmd_seq = 0
        self.last_state_seq: int | None = None
        self.last_state_rx_ns = 0
        self.last_rx_ns = 0
        self.plant_final: dict | None = None
        self.plant_status_text = ""
        self.safe_stop: str | None = None  # reason of a safe stop in progress
        self.safe_stop_t = 0.0
        self.safe_stop_kind = StopKind.FAULT
        self.done = False
        self.counts = {"commands_sent": 0, "stale_states": 0, "skipped_states": 0, "plant_held_last": 0,
                       "fault_states": 0}
        self.stale_run = 0  # consecutive states too old to compute on (issue 13: say so in the status)
        self.stale_age_us = 0.0  # age of the latest of them
        self.t_first = None
        self.t_last = 0.0

    # ---- messaging --------------------------------------------------------------------------------
    def _send_heartbeat(self, status: int, extra: dict | None = None) -> None:
        self.send_heartbeat(status, extra or {"status": self.safe_stop or self.status})

    def _on_heartbeat(self, hb: Heartbeat) -> None:
        extra = hb.extra or {}
        if extra.get("status"):
            self.plant_status_text = str(extra["status"])
        if extra.get("final"):
            self.plant_final = extra
        elif (self.done and self.plant_final is None and hb.status == STATUS_STOPPING
              and not self.transport.carries_heartbeat_extras):
            # a wire without heartbeat extras (classic CAN): the plant's STOPPING after the end is its final one
            self.plant_final = {}
        if hb.status == STATUS_STOPPING and not self.done and self.safe_stop is None:
            self.end(StopKind.PEER_LOST, f"the plant is stopping ({self.plant_status_text or 'no reason given'})")

    def _begin_safe_stop(self, reason: str, t: float, kind: StopKind = StopKind.FAULT) -> None:
        if self.safe_stop is not None:
            return
        self.safe_stop = reason
        self.safe_stop_t = t
        self.safe_stop_kind = kind
        self.law.begin_retract(t, self.cfg.safety.retract_mm * 1e-3, self.cfg.safety.retract_time_s)
        log.warning("safe stop at t=%.4f s: %s", t, reason)

    # ---- one state ----------------------------------------------------------------------------------
    def _process(self, st: JointState, rx_ns: int, lateness_us: float | None, period_us: float | None) -> bool:
        """Compute and send the answer to one state. Returns True when the run is over."""
        t = st.plant_time_ns * 1e-9
        if st.flags & FLAG_DONE:
            self._send(st, (0.0, 0.0), 0.0, CMD_FINAL)
            self.done = True
            return True
        if st.flags & FLAG_FAULT:
            self.counts["fault_states"] += 1
            self._send(st, (0.0, 0.0), 0.0, CMD_FINAL | CMD_SAFE_STOP)
            self._await_plant_reason()
            self.end(StopKind.FAULT, f"the plant tripped ({self.plant_status_text or 'FLAG_FAULT'})")
            return True
        if st.flags & FLAG_HELD_LAST:
            self.counts["plant_held_last"] += 1
        if self.stop_requested is not None and self.safe_stop is None:
            self._begin_safe_stop(f"interrupted ({self.stop_requested})", t, StopKind.INTERRUPTED)
        age_ns = rx_ns - st.send_time_ns
        vals = {"state_age_us": age_ns * 1e-3}
        if lateness_us is not None:
            vals["lateness_us"] = lateness_us
        if period_us is not None:
            vals["period_us"] = period_us
        if age_ns > self.max_age_ns:
            # never compute on an old state: a miss, the plant holds / substitutes
            self.counts["stale_states"] += 1
            self.stale_run += 1
            self.stale_age_us = age_ns * 1e-3
            self.mon.cycle(missed=True, **vals)
            return self._check_trip(t)
        self.stale_run = 0
        fx, fy = st.force_N
        out = self.law(RobotState(t, st.q[0], st.q[1], st.qdot[0], st.qdot[1], fx, fy), self.Ts)
        flags = CMD_KN_ACTIVE if out.kn > 0.0 else 0
        final = False
        if self.safe_stop is not None:
            flags |= CMD_SAFE_STOP
            if t - self.safe_stop_t >= self.cfg.safety.retract_time_s:
                flags |= CMD_FINAL
                final = True
        tm = self.tau_max
        tau = (min(max(out.tau1, -tm), tm), min(max(out.tau2, -tm), tm))
        if not (math.isfinite(tau[0]) and math.isfinite(tau[1])):
            # the law never should; if it does, stop rather than send garbage (the plant would reject it)
            self._send(st, (0.0, 0.0), 0.0, CMD_FINAL | CMD_SAFE_STOP)
            self.end(StopKind.FAULT, f"non-finite torque from the law at t={t:.4f} s")
            return True
        send_ns = self._send(st, tau, out.kn, flags, vals["state_age_us"])
        vals["compute_us"] = (send_ns - rx_ns) * 1e-3
        s2c_us = (send_ns - st.send_time_ns) * 1e-3
        vals["state_to_command_us"] = s2c_us
        self.mon.cycle(**vals)
        self._record(st, t, out, tau, vals["state_age_us"], s2c_us, flags, vals["compute_us"])
        if final:
            kind = self.safe_stop_kind
            # an interrupted stop's reason already reads "interrupted (SIGTERM)"
            self.end(kind, self.safe_stop[len(kind.prefix):] if kind is StopKind.INTERRUPTED else self.safe_stop)
            return True
        if out.Fn > self.hard_limit and self.safe_stop is None:
            self._begin_safe_stop(f"hard force limit: measured Fn {out.Fn:.1f} N > {self.hard_limit:g} N "
                                  f"at t={t:.4f} s", t)
        return self._check_trip(t)

    def _check_trip(self, t: float) -> bool:
        if self.safe_stop is None and self.mon.trip_due(self.Ts):
            self._begin_safe_stop(f"{self.mon.consecutive_misses} consecutive misses "
                                  f"(> timing.consecutive_miss_limit_s = {self.cfg.timing.consecutive_miss_limit_s:g}"
                                  f" s) at t={t:.4f} s{self._why_no_state()}", t)
        return False

    def _why_no_state(self) -> str:
        """What the transport and the age check saw meanwhile, for a status line ("" if nothing)."""
        why = []
        if self.stale_run:
            why.append(f"all {self.stale_run} states since the last computed one stale (age "
                       f"{self.stale_age_us * 1e-3:.1f} ms > {self.max_age_ns * 1e-6:g} ms)")
        summary = self.transport.filter.summary() if self.transport is not None else ""
        if summary:
            why.append(f"transport {summary}")
        return f": {'; '.join(why)}" if why else ""

    def _send(self, st: JointState, tau, kn: float, flags: int, age_us: float = math.nan) -> int:
        now = self.now_ns()
        cmd = TorqueCommand(self.cfg.transport.controller_sender_id, self.cmd_seq, st.seq, st.send_time_ns, now,
                            tau, kn, flags)
        self.cmd_seq += 1
        self.transport.send(cmd)
        self.counts["commands_sent"] += 1
        self.recorder.append((st.plant_time_ns * 1e-9, st.seq, st.q[0], st.q[1], st.qdot[0], st.qdot[1],
                              st.force_N[0], st.force_N[1], st.flags, age_us, cmd.seq, tau[0], tau[1], kn, flags,
                              (now - st.send_time_ns) * 1e-3))
        return now

    def _record(self, st: JointState, t: float, out, tau, age_us: float, s2c_us: float, flags: int,
                compute_us: float = math.nan) -> None:
        x, y = out.x, out.y
        s_mm, h_tool = self.part.s_mm(x, y, t), self.part.height_mm(x, y)
        row = (t, st.pass_index, st.q[0], st.q[1], st.qdot[0], st.qdot[1], x, y, s_mm, out.Fn, out.Fn, out.Fn,
               out.kn, tau[0], tau[1], out.tau_p[0], out.tau_p[1], out.tau_bar[0], out.tau_bar[1], out.tau_hat[0],
               out.tau_hat[1], out.error_normal_m, h_tool, st.seq, age_us, s2c_us, st.flags)
        if st.plant_time_ns == self.last_row_t_ns and self.n_rows:
            self.rows[self.n_rows - 1] = row  # a re-sent sample (start-up): keep the newest answer
        elif self.n_rows < len(self.rows):
            self.rows[self.n_rows] = row
            self.n_rows += 1
        else:
            self.rows_dropped += 1
        self.last_row_t_ns = st.plant_time_ns
        if self.t_first is None:
            self.t_first = t
        self.t_last = t
        tel = self.tel
        if tel is not None:
            # after the command went out, one call (one queue entry) per cycle; the sender thread makes the
            # columns. The deadline monitor's figures are this cycle's (it was recorded before).
            m = self.mon
            t_tel = time.perf_counter_ns()
            tel.log("controller", t, {
                "force/Fn_measured": out.Fn, "force/Fx_measured": st.force_N[0], "force/Fy_measured": st.force_N[1],
                "force/F_nmax": self.law.F_nmax, "kn": out.kn,
                "error/normal_mm": out.error_normal_m * 1e3, "s_mm": s_mm,
                "tool/desired_x": out.x_d, "tool/actual_x": x, "tool/desired_y": out.y_d, "tool/actual_y": y,
                "tau_p/0": out.tau_p[0], "tau_p/1": out.tau_p[1], "tau_bar/0": out.tau_bar[0],
                "tau_bar/1": out.tau_bar[1], "tau_hat/0": out.tau_hat[0], "tau_hat/1": out.tau_hat[1],
                "timing/state_age_us": age_us, "timing/state_to_command_us": s2c_us,
                "timing/compute_us": compute_us, "deadline/misses": m.misses,
                "deadline/consecutive_misses": m.consecutive_misses, "deadline/success_rate": m.success_rate,
            })
            dt_ns = time.perf_counter_ns() - t_tel
            if self.n_tel < len(self.tel_ns):
                self.tel_ns[self.n_tel] = dt_ns
                self.n_tel += 1

    # ---- start-up -----------------------------------------------------------------------------------
    def open(self) -> bool:
        """Open the transport, retrying until ready_timeout_s (the plant may not listen yet)."""
        deadline = self.now_s() + self.cfg.transport.ready_timeout_s
        last_err = None
        self.notifier.status(f"controller connecting to the plant: {self.cfg.scenario.name}")
        while self.stop_requested is None:
            self.alive()
            try:
                self.transport = open_transport(self.cfg, "controller")
                return True
            except ConfigError:
                raise
            except Exception as e:  # zenoh: the plant's endpoint is not listening yet
                last_err = e
            if self.now_s() > deadline:
                break
            time.sleep(0.2)
        if self.stop_requested is not None:
            self.interrupted()
        else:
            self.end(StopKind.PEER_LOST, f"cannot reach the plant within transport.ready_timeout_s = "
                     f"{self.cfg.transport.ready_timeout_s:g} s ({last_err})")
        return False

    def handshake(self) -> bool:
        """Our command publisher matched, then heartbeats until the plant's heartbeat arrives."""
        deadline = self.now_s() + self.cfg.transport.ready_timeout_s
        self.notifier.status(f"controller handshake with the plant: {self.cfg.scenario.name}")
        while self.stop_requested is None and not self.transport.wait_for_peer(0.05):
            self.alive()
            if self.now_s() > deadline:
                self.end(StopKind.PEER_LOST, "the plant's command subscriber did not appear within "
                         f"transport.ready_timeout_s = {self.cfg.transport.ready_timeout_s:g} s")
                return False
        next_hb = 0.0
        while self.stop_requested is None:
            now = self.now_s()
            self.alive()
            if now >= next_hb:
                self._send_heartbeat(STATUS_OK)
                next_hb = now + 0.05
            msg = self.transport.recv(0.02)
            # A plant still ending its previous session (safe hold, FAULT states, its parting STOPPING
            # heartbeat) is not ready for us: a service plant (plant.serve) re-arms within a moment
            if type(msg) is Heartbeat and msg.status in (STATUS_STOPPING, STATUS_FAULT):
                msg = None
            elif type(msg) is JointState and msg.flags & FLAG_FAULT:
                msg = None
            if type(msg) is Heartbeat:
                self._on_heartbeat(msg)
                self.last_state_rx_ns = self.now_ns()  # the peer-lost clock starts now
                return True
            if type(msg) is JointState:  # its heartbeat was lost but it is publishing: good enough
                self.pending_state = msg
                self.last_state_rx_ns = self.now_ns()
                return True
            if now > deadline:
                self.end(StopKind.PEER_LOST, "no plant heartbeat within transport.ready_timeout_s = "
                         f"{self.cfg.transport.ready_timeout_s:g} s")
                return False
        self.interrupted()
        return False

    # ---- loops --------------------------------------------------------------------------------------
    def _drain_newest(self, first=None):
        """(newest JointState among first + the queue, number of states passed over)."""
        newest = first
        skipped = 0
        recv = self.transport.recv
        while True:
            msg = recv(0.0)
            if msg is None:
                return newest, skipped
            if type(msg) is JointState:
                if newest is not None:
                    skipped += 1
                newest = msg
            elif type(msg) is Heartbeat:
                self._on_heartbeat(msg)

    def _loop_plant_clock(self) -> None:
        recv = self.transport.recv
        first_wait_ns = int(self.cfg.transport.ready_timeout_s * 1e9)
        next_hb = self.now_s() + HEARTBEAT_PERIOD_S
        prev_rx = None
        pending = getattr(self, "pending_state", None)
        grace_s = 2.0 * self.Ts + 0.001
        while True:
            # systemd's watchdog: fed by every pass of the loop (it waits at most HEARTBEAT_PERIOD_S per
            # pass), states or not: a missing plant is the peer-lost check's business, a stuck loop systemd's
            self.watchdog.feed()
            if not self.running:
                return
            if pending is not None:
                msg, pending = pending, None
            else:
                limit = self.peer_lost_ns if self.last_state_seq is not None else first_wait_ns
                remaining = self.last_state_rx_ns + limit - self.now_ns()
                # always listen a little before judging: after a stall of this process (or of the whole
                # VM) the queue or the next cycle's state shows whether the plant is still there
                msg = recv(min(max(remaining * 1e-9, grace_s), HEARTBEAT_PERIOD_S))
                if msg is None and remaining <= 0:
                    self._peer_lost()
                    return
            now = self.now_s()
            if now >= next_hb:
                next_hb = now + HEARTBEAT_PERIOD_S
                self._send_heartbeat(STATUS_FAULT if self.safe_stop else STATUS_RUNNING)
                self.watchdog.tick()
            if msg is None:
                if self.stop_requested is not None and self.last_state_seq is None:
                    self.interrupted()
                    return
                continue
            if type(msg) is Heartbeat:
                self._on_heartbeat(msg)
                continue
            if type(msg) is not JointState:
                continue
            st, skipped = self._drain_newest(msg)
            rx_ns = self.now_ns()
            self.last_state_rx_ns = rx_ns
            # states never answered (lost on the way, or passed over because we were late) are misses
            gap = skipped if self.last_state_seq is None else st.seq - self.last_state_seq - 1
            self.counts["skipped_states"] += max(gap, 0)
            for _ in range(min(max(gap, 0), 10_000)):
                self.mon.cycle(missed=True)
            self.last_state_seq = st.seq
            period_us = (rx_ns - prev_rx) * 1e-3 if prev_rx is not None else None
            prev_rx = rx_ns
            if self._process(st, rx_ns, None, period_us):
                return

    def _loop_controller_clock(self) -> None:
        timer = FixedRateTimer(self.Ts, spin_us=spin_us_for(self.Ts))
        first_wait_ns = int(self.cfg.transport.ready_timeout_s * 1e9)
        next_hb = self.now_s() + HEARTBEAT_PERIOD_S
        pending = getattr(self, "pending_state", None)
        last_wake = None
        empty_overdue = 0
        phased = False
        timer.start()
        while self.running:
            tick = timer.wait()
            self.watchdog.feed()  # every tick of the loop, states or not (see _loop_plant_clock)
            wake_ns = tick.deadline_ns + tick.lateness_ns
            lateness_us = tick.lateness_ns * 1e-3
            period_us = (wake_ns - last_wake) * 1e-3 if last_wake is not None else None
            last_wake = wake_ns
            st, skipped = self._drain_newest(pending)
            pending = None
            now = self.now_s()
            if now >= next_hb:
                next_hb = now + HEARTBEAT_PERIOD_S
                self._send_heartbeat(STATUS_FAULT if self.safe_stop else STATUS_RUNNING)
                self.watchdog.tick()
            if not self.running:
                return
            if st is not None and self.last_state_seq is not None and st.seq <= self.last_state_seq:
                st = None
            if st is None:
                started = self.last_state_seq is not None
                limit = self.peer_lost_ns if started else first_wait_ns
                overdue = self.now_ns() - self.last_state_rx_ns > limit
                # two empty ticks past the limit: one late tick after a stall of our own is not a verdict
                empty_overdue = empty_overdue + 1 if overdue else 0
                if empty_overdue >= 2:
                    self._peer_lost()
                    return
                if started:
                    # no new state this tick: a miss (the plant holds its last torque for one cycle)
                    self.mon.cycle(missed=True, lateness_us=lateness_us)
                    self._check_trip(self.t_last)
                elif self.stop_requested is not None:
                    self.interrupted()
                    return
                continue
            empty_overdue = 0
            self.counts["skipped_states"] += skipped
            self.last_state_rx_ns = self.now_ns()
            self.last_state_seq = st.seq
            if self._process(st, wake_ns, lateness_us, period_us):
                return
            if not phased and st.plant_time_ns > 0:
                # The plant's loop runs (its start-up re-sends sample 0, t = 0). Two clocks of one period
                # but arbitrary phase: a state arriving near our tick, or our command arriving near the
                # plant's cycle start, makes jitter turn some cycles into two updates and the next into
                # none. Lock the phase once so both margins are equal: with transit d each way and compute
                # c, tick = arrival + (period - 2 d - c) / 2 (at least a tenth of a period).
                phased = True
                pending = self._next_state(3.0 * self.Ts)
                if pending is not None:
                    rx = self.now_ns()
                    d = rx - pending.send_time_ns
                    margin = (timer.period_ns - 2 * d - 50_000) // 2
                    timer.start(rx + min(max(margin, timer.period_ns // 10), timer.period_ns // 2))

    def _next_state(self, timeout_s: float) -> JointState | None:
        """Block until the next JointState (heartbeats handled on the way), or None after timeout_s."""
        deadline = self.now_s() + timeout_s
        while True:
            remaining = deadline - self.now_s()
            if remaining <= 0.0:
                return None
            msg = self.transport.recv(remaining)
            if type(msg) is JointState:
                return msg
            if type(msg) is Heartbeat:
                self._on_heartbeat(msg)

    def _peer_lost(self) -> None:
        waited = (self.now_ns() - self.last_state_rx_ns) * 1e-6
        if self.last_state_seq is None:
            self.end(StopKind.PEER_LOST, f"no state from the plant within {waited:.0f} ms of the handshake"
                     f"{self._why_no_state()}")
        else:
            self.end(StopKind.PEER_LOST, f"no state from the plant for {waited:.0f} ms (plant.watchdog_s = "
                     f"{self.cfg.plant.watchdog_s:g} s) after t={self.t_last:.4f} s{self._why_no_state()}")

    def _await_plant_reason(self, timeout_s: float = 0.1) -> None:
        """The plant announces its trip on a heartbeat, which a faulted state can overtake (lower priority)."""
        deadline = self.now_s() + timeout_s
        while self.plant_status_text in ("", "ok") and self.now_s() < deadline:
            msg = self.transport.recv(0.01)
            if type(msg) is Heartbeat:
                self._on_heartbeat(msg)

    def _wait_plant_final(self) -> None:
        deadline = self.now_s() + FINAL_HEARTBEAT_WAIT_S
        while self.plant_final is None and self.now_s() < deadline:
            self.alive()
            msg = self.transport.recv(0.02)
            if type(msg) is Heartbeat:
                self._on_heartbeat(msg)

    # ---- lifecycle (hil_core.node.Node.run) ---------------------------------------------------------
    def start_head(self) -> str:
        return f"start {self.cfg.scenario.name} at {1.0 / self.Ts:g} Hz"

    def started(self) -> None:
        if self.tel is not None:
            # series colours as in hil_core/blueprint.py, but static on the data: any layout shows them
            self.tel.log_series_style("controller/force/F_nmax", (230, 60, 60), "F_nmax", 2.5)
            self.tel.log_series_style("controller/force/Fn_measured", (70, 130, 230), "Fn measured")
            self.tel.log_series_style("controller/kn", (255, 0, 255), "kn", 3.0)
            # the sender shares the GIL: hand it back within ~0.2 ms, not CPython's 5 ms
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            # the sender's start (import, SDK warm-up) holds the GIL for a while: not in the loop
            self.tel.wait_ready(self.cfg.transport.ready_timeout_s)

    def paired(self) -> None:
        self.notifier.ready(f"controller running: {self.cfg.scenario.name}")

    def loop(self) -> None:
        if self.clock_mode == "plant":
            self._loop_plant_clock()
        else:
            self._loop_controller_clock()

    def finished(self) -> None:
        if self.done:
            self._wait_plant_final()

    def send_final_heartbeat(self) -> None:
        self._send_heartbeat(STATUS_STOPPING, {"status": self.status, "final": True})

    def summary_line(self) -> str:
        s = self.mon.summary()
        q = s["quantities"].get("state_to_command_us", {})
        p999 = q.get("p999")
        return (f"stop, {s['cycles']} cycles, {s['misses']} misses "
                f"(max run {s['max_consecutive_misses']}), state->command p99.9 "
                f"{p999 if p999 is not None else '-'} us, status {self.status}{self.rejects_note()}")

    # ---- outputs --------------------------------------------------------------------------------------
    def profiles(self, rec: dict) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
        wp = Workpiece(self.cfg.workpiece)
        before = wp.initial.copy()
        out = []
        n_passes = int(rec["pass_index"].max()) + 1 if len(rec["pass_index"]) else 1
        for k in range(n_passes):
            sel = rec["pass_index"] == k
            after = estimate_cut(wp.s_mm, before, rec["s_mm"][sel], rec["tool_height_mm"][sel])
            out.append((before, after))
            before = after
        return wp.s_mm, out

    def metrics(self) -> dict:
        cfg = self.cfg
        rows = self.rows[: self.n_rows]
        rec = {c: rows[:, i] for i, c in enumerate(TIMESERIES_COLUMNS)}
        rec["pass_index"] = rec["pass_index"].astype(int)
        s_grid, profiles = self.profiles(rec)
        m = run_metrics(cfg, rec, s_grid, profiles)
        timing = self.mon.summary()
        timing["kn_switch"] = (self.plant_final or {}).get("kn_switch")
        span = (self.t_last - self.t_first + self.Ts) if self.t_first is not None else 0.0
        m.update(
            **self.run_figures(span),
            timing=timing,
            transport=self.transport_metrics(),
            commands=dict(self.counts, rows_dropped=self.rows_dropped),
            plant_status=self.plant_status_text or None,
            rt=self.rt_report.as_dict() if self.rt_report else None,
            config=resolved_dict(cfg),
            telemetry=telemetry_report(self.tel, self.tel_ns[: self.n_tel]),
        )
        return m

    def write_outputs(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        if self.exit_code not in (EXIT_OK, EXIT_INTERRUPTED) and self.recorder.appended:
            path = self.recorder.dump(self.out / "flight_recorder_controller.csv", self.status)
            log.warning("flight recorder: %s", path)
        m = self.metrics()
        self.alive()  # progress: the outputs of a long run take a while to write
        write_json_atomic(self.out / "metrics.json", m)
        np.savetxt(self.out / "timeseries.csv", self.rows[: self.n_rows], delimiter=",",
                   header=",".join(TIMESERIES_COLUMNS), comments="", fmt="%.9g")

