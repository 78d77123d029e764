"""The controller's decisions per received message, in one class the live daemon and the lockstep tests
share: the state gate (controller.gate), the law (controller.law), the command out, the deadline monitor,
the records (controller.records), the safe stop (retract, then CMD_FINAL) and the hard force limit.

ControllerCycle never blocks on the wire, except _await_plant_reason (a bounded number of 10 ms polls
for the plant's reason when a faulted state came) and reads only the node's clock (self.now_ns), so
tests/lockstep_pair.py runs it on a fake clock: after the handshake (`gate.begin(now)`), hand each
received message to `on_message(msg)`. controller.daemon.ControllerDaemon adds the process around it:
open, handshake, the loops of both clock modes, the lifecycle and the outputs.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path

from controller.gate import MAX_MISSES_PER_STATE, StateGate
from controller.law import RobotState, make_law
from controller.records import ControllerRecords
from hil_core.config import Config, resolved_dict
from hil_core.node import Node, StopKind
from hil_core.scenario import Timeline
from hil_core.sdnotify import SdNotifier
from hil_core.timing import DeadlineMonitor
from protocol import codec
from protocol.messages import (
    CMD_FINAL,
    CMD_KN_ACTIVE,
    CMD_SAFE_STOP,
    FLAG_DONE,
    FLAG_FAULT,
    FLAG_HELD_LAST,
    HEARTBEAT_PERIOD_S,
    STATUS_FAULT,
    STATUS_OK,
    STATUS_RUNNING,
    STATUS_STOPPING,
    Heartbeat,
    JointState,
)

log = logging.getLogger("controller")

WARM_MIN_LEFT_NS = 50_000  # control.warm_cycle: the warm-up (cold ~30-40 us here) starts at least this long before
# the next state is due



def controller_monitor(cfg: Config) -> DeadlineMonitor:
    """The deadline monitor with the controller's budgets (the plant's quantities taken out)."""
    Ts, mode = cfg.control.period_s, cfg.transport.clock
    budgets = dict(cfg.timing.budgets_us)
    budgets.pop("kn_switch_us", None)  # measured on the plant side
    budgets.pop("rtt_us", None)  # the plant's (state sent -> command received there)
    if mode != "controller":
        budgets.pop("lateness_us", None)  # no timer of our own: we wake on the state
    # plant clock: the command must be out before the plant's next cycle starts; controller clock: the
    # state waits for our tick (up to a period) on top of that
    budgets.setdefault("state_to_command_us", Ts * 1e6 * (2 if mode == "controller" else 1))
    if cfg.transport.paced_by_command:
        budgets = {}  # lockstep: the quantities are recorded, none makes a cycle a miss
    return DeadlineMonitor(cfg.timing.model_copy(update={"budgets_us": budgets}))


class ControllerCycle(Node):
    """The controller's per-message decisions and state (see the module docstring)."""

    ROLE = "controller"
    log = log

    def __init__(self, cfg: Config, out_dir: Path, telemetry=None, notifier: SdNotifier | None = None,
                 clock_ns=time.monotonic_ns):
        super().__init__(cfg, out_dir, telemetry, notifier, clock_ns)
        self.law = make_law(cfg)
        self.timeline = Timeline.from_config(cfg)
        self.hard_limit = cfg.hard_force_limit_N
        self.tau_max = min(cfg.nominal_arm().tau_max_Nm, cfg.transport.inbound.tau_max_Nm)
        self.mon = controller_monitor(cfg)
        t = cfg.transport
        if t.paced_by_command:  # lockstep: no state is too old; the plant is lost after lockstep_timeout_s
            max_age_s, peer_lost_s = math.inf, t.lockstep_timeout_s
        else:
            max_age_s, peer_lost_s = cfg.safety.max_state_age_s, cfg.plant.watchdog_s
        self.gate = StateGate(max_age_ns=int(min(max_age_s, 1e9) * 1e9), peer_lost_ns=int(peer_lost_s * 1e9),
                              first_wait_ns=int(t.ready_timeout_s * 1e9))
        self.rec = ControllerRecords(cfg, int(round(self.timeline.total_s / self.Ts)), telemetry is not None)
        self.cmd_seq = 0
        self.pending_state: JointState | None = None  # a state that ended the handshake
        self.prev_rx_ns: int | None = None
        self.next_hb_s = 0.0
        self.plant_final: dict | None = None
        self.plant_status_text = ""
        self.safe_stop: str | None = None  # reason of a safe stop in progress
        self.safe_stop_t = 0.0
        self.safe_stop_kind = StopKind.FAULT
        self.done = False
        self.counts = {"commands_sent": 0, "plant_held_last": 0, "fault_states": 0}
        # control.warm_cycle: a law of its own for warm_cycle() (the law is stateful: the warm-up never calls
        # self.law), the last state computed on and its command, and the scratch frame (made once per key)
        self._warm_law = make_law(cfg) if cfg.control.warm_cycle else None
        self._warm_last: tuple | None = None  # (JointState, RobotState, torque, kn, flags) of the last command
        self._warm_frame: tuple | None = None  # (the key it is sealed with, the frame)
        self.warm_due_ns = 0  # when the daemon's loop runs warm_cycle() (0: not due); set by each command
        # ... that long after the state's send time: a period on (the next state's), less control.warm_lead_us
        # (at most half a period)
        period_ns = int(round(self.Ts * 1e9))
        lead_ns = min(int(round(cfg.control.warm_lead_us * 1e3)), period_ns // 2)
        self._warm_at_ns = period_ns - lead_ns
        # a warm-up that would start later than WARM_MIN_LEFT_US before the state is due is skipped (it could still
        # run when the state comes, and delay its answer)
        self._warm_slack_ns = max(0, lead_ns - WARM_MIN_LEFT_NS)
        self.warms = 0  # warm-ups run
        self.warm_cycle_error: str | None = None  # the warm-up's failure this run (it is then off)

    # ---- records (controller.records: timeseries.csv streamed from here on) -------------------------
    def begin_records(self) -> None:
        self.rec.begin_stream(self.out, resolved_dict(self.cfg))

    def end_records(self) -> None:
        self.rec.end_stream()

    # ---- messaging --------------------------------------------------------------------------------
    def _send_heartbeat(self, status: int, extra: dict | None = None) -> None:
        self.send_heartbeat(status, extra or {"status": self.safe_stop or self.status})

    def _heartbeat_due(self) -> None:
        """The periodic heartbeat (and systemd's watchdog ping) from inside the loop. Until the first state
        it still says STATUS_OK (ready, waiting for the stream): a serving plant pairs only on that, and the
        handshake's own OK heartbeats can all be lost to its restart holdoff (a controller restarted by
        systemd right after kill -9: it waited 10 s for states that never came, tests/test_systemd_services)."""
        now = self.now_s()
        if now >= self.next_hb_s:
            self.next_hb_s = now + HEARTBEAT_PERIOD_S
            status = STATUS_RUNNING if self.gate.started else STATUS_OK
            self._send_heartbeat(STATUS_FAULT if self.safe_stop else status)
            self.watchdog.tick()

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

    # ---- one step (plant clock; the lockstep tests call it directly) ----------------------------------
    def on_message(self, msg) -> bool:
        """A received message: heartbeats are noted; a state is drained to the newest queued one, gated and
        answered. True when the run is over."""
        if type(msg) is Heartbeat:
            self._on_heartbeat(msg)
            return False
        if type(msg) is not JointState:
            return False
        st, skipped = self._drain_newest(msg)
        rx_ns = self.now_ns()
        missed = self.gate.take(st.seq, skipped, rx_ns, by_seq=True)
        if missed is None:
            return False
        for _ in range(min(max(missed, 0), MAX_MISSES_PER_STATE)):
            self.mon.cycle(missed=True)  # states never answered: lost on the way, or passed over
        period_us = (rx_ns - self.prev_rx_ns) * 1e-3 if self.prev_rx_ns is not None else None
        self.prev_rx_ns = rx_ns
        return self._process(st, rx_ns, None, period_us)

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

    def _process(self, st: JointState, rx_ns: int, lateness_us: float | None, period_us: float | None) -> bool:
        """Answer one new state (or count it a miss when stale). True when the run is over."""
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
        vals = {"state_age_us": (rx_ns - st.send_time_ns) * 1e-3}
        if lateness_us is not None:
            vals["lateness_us"] = lateness_us
        if period_us is not None:
            vals["period_us"] = period_us
        if not self.gate.fresh(st.send_time_ns, rx_ns):
            self.mon.cycle(missed=True, **vals)  # never compute on an old state: the plant holds / substitutes
            return self._check_trip(t)
        return self._compute(st, t, rx_ns, vals)

    def _compute(self, st: JointState, t: float, rx_ns: int, vals: dict) -> bool:
        """The law on a fresh state, the command out, the records; the safe-stop and hard-limit checks."""
        fx, fy = st.force_N
        s = RobotState(t, st.q[0], st.q[1], st.qdot[0], st.qdot[1], fx, fy)
        out = self.law(s, self.Ts)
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
        age_us = vals["state_age_us"]
        send_ns = self._send(st, tau, out.kn, flags, age_us)
        if self._warm_law is not None:
            self._warm_last = (st, s, tau, out.kn, flags)
            self.warm_due_ns = st.send_time_ns + self._warm_at_ns
        vals["compute_us"] = compute_us = (send_ns - rx_ns) * 1e-3
        vals["state_to_command_us"] = s2c_us = (send_ns - st.send_time_ns) * 1e-3
        self.mon.cycle(**vals)
        s_mm = self.rec.computed(st, t, out, tau, age_us, s2c_us)
        if self.tel is not None:
            self.rec.log_telemetry(self.tel, st, t, out, s_mm, age_us, s2c_us, compute_us, self.mon, self.law.F_nmax)
        if final:
            kind = self.safe_stop_kind
            # an interrupted stop's reason already reads "interrupted (SIGTERM)"
            self.end(kind, self.safe_stop[len(kind.prefix):] if kind is StopKind.INTERRUPTED else self.safe_stop)
            return True
        if out.Fn > self.hard_limit and self.safe_stop is None:
            self._begin_safe_stop(f"hard force limit: measured Fn {out.Fn:.1f} N > {self.hard_limit:g} N "
                                  f"at t={t:.4f} s", t)
        return self._check_trip(t)

    def warm_cycle(self) -> None:
        """Before the next state is due (control.warm_cycle; the daemon's loop calls it): the native code the
        next cycle reaches first, run once on scratch data, so that the cycle after the wake-up does not meet it
        cold: the last state's frame (re-sealed once per session key) decoded and its tag checked as the
        transport does, the law of its own (never self.law: the law is stateful) on the last state, and the last
        command encoded and sealed under the same key, thrown away (the decode and the encode only where the
        wire carries codec bytes: not on CAN). Changes nothing of the cycle's: no state of the law, no record,
        no count, no seq, nothing written. It only saves time: an exception in it is logged once and turns it off
        for the rest of the run; it never leaves here (it would end the live run mid-cut)."""
        last = self._warm_last
        if last is None or self._warm_law is None or self.warm_cycle_error is not None:
            return
        try:
            self._warm_up(*last)
        except Exception as exc:
            self.warm_cycle_error = f"{type(exc).__name__}: {exc}"
            log.warning("control.warm_cycle: the warm-up failed (%s); off for the rest of this run",
                        self.warm_cycle_error)

    def _warm_up(self, st: JointState, s: RobotState, tau, kn: float, flags: int) -> None:
        t = self.transport
        self._warm_law(s, self.Ts)
        self.warms += 1
        if t._control_item is None:  # a wire that is not codec bytes (CAN): its own frames, not warmed here
            return
        auth = t.data_auth
        frame = self._warm_frame
        if frame is None or frame[0] is not auth:
            q, qd, f = st.q, st.qdot, st.force_N
            frame = self._warm_frame = (auth, codec.encode_joint_state(
                st.sender_id, st.seq, st.plant_time_ns, st.send_time_ns, q[0], q[1], qd[0], qd[1], f[0], f[1],
                st.flags, st.pass_index, auth))
        codec.decode(frame[1], auth, codec.MSG_JOINT_STATE, t.hello_auth)
        codec.encode_torque_command(self.sender_id, self.cmd_seq, st.seq, st.send_time_ns, self.now_ns(), tau[0],
                                    tau[1], kn, flags, auth)

    def _check_trip(self, t: float) -> bool:
        if self.safe_stop is None and self.mon.trip_due(self.Ts):
            self._begin_safe_stop(f"{self.mon.consecutive_misses} consecutive misses "
                                  f"(> timing.consecutive_miss_limit_s = {self.cfg.timing.consecutive_miss_limit_s:g}"
                                  f" s) at t={t:.4f} s{self._why_no_state()}", t)
        return False

    def _why_no_state(self) -> str:
        """What the transport and the age check saw meanwhile, for a status line ("" if nothing)."""
        why = [self.gate.stale_text()] if self.gate.stale_run else []
        summary = self.transport.filter.summary() if self.transport is not None else ""
        if summary:
            why.append(f"transport {summary}")
        return f": {'; '.join(why)}" if why else ""

    def _send(self, st: JointState, tau, kn: float, flags: int, age_us: float = math.nan) -> int:
        now = self.now_ns()
        seq = self.cmd_seq
        self.cmd_seq += 1
        # send(TorqueCommand(...)) without the message object (protocol.transport.Transport.send_command)
        self.transport.send_command(self.sender_id, seq, st.seq, st.send_time_ns, now, tau[0], tau[1], kn, flags)
        self.counts["commands_sent"] += 1
        self.rec.sent(st, seq, tau, kn, flags, age_us, now)
        return now

    def _recv_heartbeats(self, until, timeout_s: float, poll_s: float = 0.01) -> None:
        """Receive (heartbeats only matter here) until until(), at most timeout_s / poll_s waits of poll_s
        (counted, not clocked: an injected clock that stands still cannot make it spin forever)."""
        for _ in range(max(1, int(round(timeout_s / poll_s)))):
            if until():
                return
            self.alive()
            msg = self.transport.recv(poll_s)
            if type(msg) is Heartbeat:
                self._on_heartbeat(msg)

    def _await_plant_reason(self, timeout_s: float = 0.1) -> None:
        """The plant announces its trip on a heartbeat, which a faulted state can overtake (lower priority)."""
        self._recv_heartbeats(lambda: self.plant_status_text not in ("", "ok"), timeout_s)

