"""The controller as a live process: a thin imperative shell around controller.law (the law), controller.gate
(which state it computes on) and controller.records (what it writes).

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
timeseries.csv, and on a trip flight_recorder_controller.csv (last 2 s); paired with a serving plant, into
the session-000N/ of the plant's session that its heartbeats announce (controller.records.session_run_dir).

In one process (tests/lockstep_pair.py): after the handshake (`gate.begin(now)`), hand every received
message to `on_message(msg)` (plant clock); it never blocks and reads only the injected clock.
"""

from __future__ import annotations

import sys
import time

from controller.cycle import HEARTBEAT_PERIOD_S, ControllerCycle, log
from controller.gate import phase_lock_start_ns
from controller.records import plant_session, session_run_dir
from hil_core.config import ConfigError, resolved_dict
from hil_core.live import open_transport, spin_us_for
from hil_core.node import ExitCode, StopKind, write_json_atomic
from hil_core.scheduler import FixedRateTimer
from hil_core.telemetry import GIL_SWITCH_INTERVAL_S, telemetry_report
from protocol.messages import (
    FLAG_FAULT,
    STATUS_FAULT,
    STATUS_OK,
    STATUS_STOPPING,
    Heartbeat,
    JointState,
)

FINAL_HEARTBEAT_WAIT_S = 0.5  # after the scenario: wait this long for the plant's final stats


class ControllerDaemon(ControllerCycle):
    """One run of the live controller. `run()` (hil_core.node) returns the exit code; outputs are written
    whatever happens."""

    plant_session: int | None = None  # the serving plant's session this run paired with (None: a one-shot plant)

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
        timeout_s = self.cfg.transport.ready_timeout_s
        deadline = self.now_s() + timeout_s
        self.notifier.status(f"controller handshake with the plant: {self.cfg.scenario.name}")
        while self.stop_requested is None and not self.transport.wait_for_peer(0.05):
            self.alive()
            if self.now_s() > deadline:
                self.end(StopKind.PEER_LOST, "the plant's command subscriber did not appear within "
                         f"transport.ready_timeout_s = {timeout_s:g} s")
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
            if type(msg) in (Heartbeat, JointState):
                if type(msg) is Heartbeat:
                    self._on_heartbeat(msg)
                    self._take_session(msg)
                else:  # its heartbeat was lost but it is publishing: good enough
                    self.pending_state = msg
                    self._await_session_heartbeat()
                self.gate.begin(self.now_ns())  # the peer-lost clock starts now
                return True
            if now > deadline:
                self.end(StopKind.PEER_LOST, f"no plant heartbeat within transport.ready_timeout_s = {timeout_s:g} s")
                return False
        self.interrupted()
        return False

    def _take_session(self, hb: Heartbeat) -> None:
        """A serving plant announces the session we pair with: this run's files go into a session-000N/ of
        its own (controller.records.session_run_dir), beside the plant's when both share the directory."""
        n = plant_session(hb.extra)
        if n is not None:
            self.plant_session = n
            self.out = session_run_dir(self.out, n)
            log.info("paired with the plant's session %d: outputs in %s", n, self.out)

    def _await_session_heartbeat(self) -> None:
        """The handshake ended on a state (a plant that paired on our heartbeat before we heard its own): its
        next heartbeat (sent with its first states, then every HEARTBEAT_PERIOD_S) says whether it serves
        sessions and which one, before any file is written. The newest state is kept for the loop."""
        if not self.transport.carries_heartbeat_extras:
            return
        deadline = self.now_s() + 2.0 * HEARTBEAT_PERIOD_S + 0.05
        while self.stop_requested is None and self.now_s() < deadline:
            self.alive()
            msg = self.transport.recv(0.01)
            if type(msg) is JointState:
                self.pending_state = msg
            elif type(msg) is Heartbeat:
                self._on_heartbeat(msg)
                self._take_session(msg)
                return

    # ---- loops --------------------------------------------------------------------------------------
    def _loop_plant_clock(self) -> None:
        """Wake on each state; listen at most a heartbeat period per pass, and a little past the peer-lost
        limit before judging (after a stall of this process, or of the whole VM, the queue or the next
        cycle's state shows whether the plant is still there)."""
        grace_s = 2.0 * self.Ts + 0.001
        self.next_hb_s = self.now_s() + HEARTBEAT_PERIOD_S
        # control.warm_cycle: where states come at a rate (not lockstep), listen until the warm-up is due, run it,
        # then listen on
        warm = self._warm_law is not None and not self.cfg.transport.paced_by_command
        while True:
            # systemd's watchdog: fed by every pass of the loop, states or not: a missing plant is the
            # peer-lost check's business, a stuck loop systemd's
            self.watchdog.feed()
            if not self.running:
                return
            msg, self.pending_state = self.pending_state, None
            if msg is None and warm and self.warm_due_ns:
                msg = self._listen_then_warm()
            if msg is None:
                remaining_s = self.gate.remaining_ns(self.now_ns()) * 1e-9
                msg = self.transport.recv(min(max(remaining_s, grace_s), HEARTBEAT_PERIOD_S))
                if msg is None and remaining_s <= 0:
                    self._peer_lost()
                    return
            self._heartbeat_due()
            if msg is None:
                if self.stop_requested is not None and not self.gate.started:
                    self.interrupted()
                    return
                continue
            if self.on_message(msg):
                return

    def _listen_then_warm(self):
        """control.warm_cycle, plant clock: receive until the warm-up is due (a period after the last state's
        send time, less control.warm_lead_us); nothing came: run warm_cycle() if the next state is still at
        least WARM_MIN_LEFT_NS away, then return None (the loop listens on as usual). A message that came
        first is returned (a heartbeat leaves the warm-up due). Called when the warm-up's time has already
        passed (the last cycle ended late): no warm-up this cycle."""
        due = self.warm_due_ns
        now = self.now_ns()
        if now >= due:  # the last cycle ended after the warm-up's time: no room for it (a short period, a late
            self.warm_due_ns = 0  # state); warming now would only take CPU from the transport's threads
            return None
        msg = self.transport.recv((due - now) * 1e-9)
        if msg is not None:
            return msg
        self.warm_due_ns = 0
        if self.now_ns() <= due + self._warm_slack_ns:  # the wait's wake-up may come late
            self.warm_cycle()
        return None

    def _loop_controller_clock(self) -> None:
        timer = FixedRateTimer(self.Ts, spin_us=spin_us_for(self.Ts))
        self.next_hb_s = self.now_s() + HEARTBEAT_PERIOD_S
        last_wake = None
        empty_overdue = 0
        phased = False
        timer.start()
        # control.warm_cycle: in the timer's spin before each tick (FixedRateTimer.wait's before_spin)
        warm = self.warm_cycle if self._warm_law is not None else None
        while self.running:
            tick = timer.wait(warm)
            self.watchdog.feed()  # every tick of the loop, states or not (see _loop_plant_clock)
            wake_ns = tick.deadline_ns + tick.lateness_ns
            lateness_us = tick.lateness_ns * 1e-3
            period_us = (wake_ns - last_wake) * 1e-3 if last_wake is not None else None
            last_wake = wake_ns
            st, skipped = self._drain_newest(self.pending_state)
            self.pending_state = None
            self._heartbeat_due()
            if not self.running:
                return
            now_ns = self.now_ns()
            if st is None or self.gate.take(st.seq, skipped, now_ns, by_seq=False) is None:
                # two empty ticks past the limit: one late tick after a stall of our own is not a verdict
                empty_overdue = empty_overdue + 1 if self.gate.remaining_ns(now_ns) < 0 else 0
                if empty_overdue >= 2:
                    self._peer_lost()
                    return
                if self.gate.started:
                    # no new state this tick: a miss (the plant holds its last torque for one cycle)
                    self.mon.cycle(missed=True, lateness_us=lateness_us)
                    self._check_trip(self.rec.t_last)
                elif self.stop_requested is not None:
                    self.interrupted()
                    return
                continue
            empty_overdue = 0
            if self._process(st, wake_ns, lateness_us, period_us):
                return
            if not phased and st.plant_time_ns > 0:
                # the plant's loop runs (its start-up re-sends sample 0, t = 0): lock the phase once
                phased = True
                self.pending_state = self._next_state(3.0 * self.Ts)
                if self.pending_state is not None:
                    rx = self.now_ns()
                    timer.start(phase_lock_start_ns(rx, rx - self.pending_state.send_time_ns, timer.period_ns))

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
        waited = (self.now_ns() - self.gate.last_rx_ns) * 1e-6
        if not self.gate.started:
            self.end(StopKind.PEER_LOST, f"no state from the plant within {waited:.0f} ms of the handshake"
                     f"{self._why_no_state()}")
        else:
            t = self.cfg.transport
            limit = (f"transport.lockstep_timeout_s = {t.lockstep_timeout_s:g} s" if t.paced_by_command
                     else f"plant.watchdog_s = {self.cfg.plant.watchdog_s:g} s")
            self.end(StopKind.PEER_LOST, f"no state from the plant for {waited:.0f} ms ({limit}) after "
                     f"t={self.rec.t_last:.4f} s{self._why_no_state()}")

    # ---- lifecycle (hil_core.node.Node.run) ---------------------------------------------------------
    def start_head(self) -> str:
        from controller.law_kernel import kernel_line

        return f"start {self.cfg.scenario.name} at {1.0 / self.Ts:g} Hz, {kernel_line(self.law)}"

    def started(self) -> None:
        if self.tel is not None:
            # the sender shares the GIL: hand it back within ~0.2 ms, not CPython's 5 ms
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
            # the sender's start (import, SDK warm-up) holds the GIL for a while: not in the loop
            self.tel.wait_ready(self.cfg.transport.ready_timeout_s)

    def paired(self) -> None:
        self.notifier.ready(f"controller running: {self.cfg.scenario.name}")

    def loop(self) -> None:
        if self.clock_mode != "controller":  # plant clock and lockstep: woken by each state
            self._loop_plant_clock()
        else:
            self._loop_controller_clock()

    def finished(self) -> None:
        if self.done:
            self._recv_heartbeats(lambda: self.plant_final is not None, FINAL_HEARTBEAT_WAIT_S)

    def send_final_heartbeat(self) -> None:
        self._send_heartbeat(STATUS_STOPPING, {"status": self.status, "final": True})

    def summary_line(self) -> str:
        s = self.mon.summary()
        p999 = s["quantities"].get("state_to_command_us", {}).get("p999")
        return (f"stop, {s['cycles']} cycles, {s['misses']} misses "
                f"(max run {s['max_consecutive_misses']}), state->command p99.9 "
                f"{p999 if p999 is not None else '-'} us, status {self.status}{self.rejects_note()}")

    # ---- outputs --------------------------------------------------------------------------------------
    def metrics(self) -> dict:
        m = self.rec.run_metrics()
        timing = self.mon.summary()
        timing["kn_switch"] = (self.plant_final or {}).get("kn_switch")
        g, c = self.gate, self.counts
        m.update(
            **self.run_figures(self.rec.span_s),
            timing=timing,
            transport=self.transport_metrics(),
            commands={"commands_sent": c["commands_sent"], "stale_states": g.stale_states,
                      "skipped_states": g.skipped_states, "plant_held_last": c["plant_held_last"],
                      "fault_states": c["fault_states"], "rows_dropped": self.rec.rows_dropped},
            plant_status=self.plant_status_text or None,
            plant_session=self.plant_session,
            calibration=self.law.calibration_summary(),
            law_kernel=getattr(self.law, "kernel_name", "python"),
            warm_ups=self.warms if self._warm_law is not None else None,  # control.warm_cycle: warm-ups run
            warm_cycle_error=self.warm_cycle_error,  # why the warm-up was turned off (None: it was not)
            rt=self.rt_report.as_dict() if self.rt_report else None,
            config=resolved_dict(self.cfg),
            telemetry=telemetry_report(self.tel, self.rec.tel_ns[: self.rec.n_tel]),
        )
        return m

    def write_outputs(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        if self.exit_code not in (ExitCode.OK, ExitCode.INTERRUPTED):
            path = self.rec.dump_recorder(self.out, self.status)
            if path is not None:
                log.warning("flight recorder: %s", path)
        m = self.metrics()
        self.alive()  # progress: the outputs of a long run take a while to write
        write_json_atomic(self.out / "metrics.json", m)
        self.rec.write_timeseries(self.out)

