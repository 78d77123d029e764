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

The cycle itself, the miss and fault policies and the lockstep steps: plant_emulator.node (PlantNode). On
a trip the session ends after the safe reaction: the plant exits, or with plant.serve (the systemd unit)
writes the session's outputs, re-arms with a fresh emulator state and waits for the next controller
(indefinitely, feeding systemd's watchdog). Outputs: plant_emulator.records.
"""

from __future__ import annotations

import gc
import logging
import sys
import time

from hil_core.config import ConfigError
from hil_core.live import open_transport, spin_us_for
from hil_core.node import ExitCode, StopKind
from hil_core.scheduler import FixedRateTimer
from hil_core.telemetry import GIL_SWITCH_INTERVAL_S
from hil_core.telemetry.memtrace import release_free_memory
from plant_emulator.node import DONE_CYCLES, HEARTBEAT_PERIOD_S, PROGRESS_PERIOD_S, PlantNode
from plant_emulator.supervisor import Action
from protocol.messages import STATUS_OK, STATUS_RUNNING, Heartbeat

log = logging.getLogger("plant")

PRIME_RESEND_S = 0.01  # re-send sample 0 this often until the controller answers
# lockstep: the same, as rarely as the DONE state's re-send (a re-send the controller answers too costs the
# law one extra call on sample 0, so a busy host must not trigger it: the wire delivers every message)
PRIME_RESEND_LOCKSTEP_FRACTION = 1 / 50


class PlantDaemon(PlantNode):
    """One run of the live plant. `run()` (hil_core.node) returns the exit code; outputs are written whatever
    happens. The steps are PlantNode's: a lockstep test drives a PlantDaemon through them, on an injected
    clock_ns and a loopback transport, in the order PlantNode's docstring gives. Here: the blocking phases
    around them (the handshake; `_prime()`, i.e. prime_send / prime_poll on a 10 ms re-send with heartbeats;
    `_loop()`, i.e. a FixedRateTimer around begin_loop, tick per timer tick -- plant clock: then
    `_await_answer` until the next deadline --, end_loop and `_done_phase`) and the lifecycle hooks."""

    @property
    def exit_code(self) -> int:
        # a service (plant.serve) stopped on request ends cleanly, whatever its last session's status (that
        # is in plant_metrics.json): `systemctl stop` must not leave the unit failed
        if self.cfg.plant.serve and self.stop_requested is not None:
            return int(ExitCode.INTERRUPTED)
        return self.stop.exit_code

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
        t = self.cfg.transport
        resend_s = t.lockstep_timeout_s * PRIME_RESEND_LOCKSTEP_FRACTION if t.paced_by_command else PRIME_RESEND_S
        next_send = next_hb = 0.0
        while self.stop_requested is None:
            now = self.now_s()
            self.alive()
            if now >= next_send:
                self.prime_send()
                next_send = now + resend_s
            if now >= next_hb:
                self._send_heartbeat(STATUS_RUNNING)
                next_hb = now + HEARTBEAT_PERIOD_S
            if self.prime_poll(0.002):
                return True
            if self.peer_gave_up is not None:
                self.end(StopKind.PEER_LOST, "the controller gave up before answering the first state: "
                         f"{self.peer_gave_up}")
                return False
            if now > deadline:
                self.end(StopKind.PEER_LOST, "the controller did not answer the first state within "
                         f"transport.ready_timeout_s = {self.cfg.transport.ready_timeout_s:g} s")
                return False
        return False

    # ---- the live loop (blocking, on the FixedRateTimer) ------------------------------------------------
    def _loop(self) -> None:
        # the one place that chooses the pace: a FixedRateTimer (plant and controller clocks), or none
        # (lockstep: the next cycle starts as soon as the answer to this one's state is in)
        paced = self.cfg.transport.paced_by_command
        timer = None if paced else FixedRateTimer(self.Ts, spin_us=spin_us_for(self.Ts))
        self.begin_loop()
        plant_clock = self.clock_mode == "plant"
        wall_loop0 = time.perf_counter()
        if timer is not None:
            timer.start()
        completed = True
        # plant.warm_cycle: the cycle's encoding and kernel call run once on scratch data in the timer's spin,
        # so that the cycle after the deadline does not meet them cold after the sleep
        warm = self.warm_cycle if self.cfg.plant.warm_cycle else None
        # on the timer, the controller's heartbeats (and Hellos) are decoded in this thread after each cycle's
        # state is out and its answer waited for (take_heartbeats), not on the transport's receive thread, where
        # their decode held the GIL while the cycle waited for the answer; they reach _on_message (the peer's
        # liveness) at the next cycle's drain, at most a period later. Lockstep (no timer) decodes as before.
        hold = timer is not None
        if hold:
            self.transport.hold_heartbeats(True)
        try:
            for k in range(self.n_cycles):
                if timer is None:
                    ok = self.tick(k, self.now_ns(), 0.0)
                else:
                    # the Tick unpacked in one step (index, deadline_ns, lateness_ns, skipped), not four attribute
                    # reads
                    index, deadline_ns, lateness_ns, skipped = timer.wait(warm)
                    ok = self.tick(k, deadline_ns + lateness_ns, lateness_ns * 1e-3, skipped)
                if not ok:
                    completed = False
                    break
                waited = False
                if self.fault is None:
                    if timer is None:
                        self._await_answer_paced(k)
                    elif plant_clock:
                        # wait for the answer to state k up to the next deadline itself: an answer due this cycle
                        # must be in the queue before the next cycle chooses its torque. (Waiting only until the
                        # timer's spin began lost every answer that came in the last spin_us: the spinning loop
                        # holds the GIL, so the transport's receive callback could not queue it before the next
                        # cycle's drain.) Answered early, the timer sleeps and spins to the deadline as usual; not
                        # answered, the next tick starts as soon as the wait times out (a few tens of us late).
                        self._await_answer(k, timer.deadline_ns(index + 1))
                        waited = True
                if hold:
                    self.transport.take_heartbeats()  # the cycle's slack: its state sent, its answer in
                if waited:
                    self.transport.idle()  # the timer sleeps next: the transport's threads may run now
        finally:
            if hold:
                self.transport.hold_heartbeats(False)  # what is held is taken: end_loop's drain sees it
        self.end_loop(completed)
        if completed and self.fault is None:
            self._done_phase(timer)
        self.wall_loop_s = time.perf_counter() - wall_loop0

    def _await_answer_paced(self, k: int) -> None:
        """Lockstep: receive until the answer to state k (or the controller's final command) is in, however
        long it takes, up to transport.lockstep_timeout_s: then the controller is lost (the command
        watchdog's trip and safe reaction, its reason naming the limit). A stop request ends the wait."""
        timeout_ns = int(self.cfg.transport.lockstep_timeout_s * 1e9)
        recv = self.transport.recv
        t0 = self.now_ns()
        while (not self.drive.mailbox.has_answer(k) and self.final_received is None
               and self.stop_requested is None):
            waited_ns = self.now_ns() - t0
            decision = self.supervisor.check_wait(k, waited_ns, self.data.t)
            if decision.action is not Action.RUN:
                if decision.action is Action.TRIP:
                    self._enter_safe_reaction(decision.reason)
                return
            msg = recv(min((timeout_ns - waited_ns) * 1e-9, HEARTBEAT_PERIOD_S))
            if msg is not None:
                self._on_message(msg, self.now_ns())
            else:
                self.alive()  # waiting for the peer is progress (systemd's watchdog); heartbeats go on
                self._periodic(k)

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

    def _done_phase(self, timer: FixedRateTimer | None) -> None:
        """Scenario over: publish FLAG_DONE states until the controller's CMD_FINAL (or DONE_CYCLES), one per
        cycle; lockstep (no timer): one per transport.lockstep_timeout_s / DONE_CYCLES unless answered."""
        wait_ns = int(self.cfg.transport.lockstep_timeout_s * 1e9 / DONE_CYCLES)
        for i in range(DONE_CYCLES):
            if timer is not None:
                timer.wait()
            self.alive()
            if not self.done_tick(i):
                break
            if timer is None:
                deadline = self.now_ns() + wait_ns
                while self.final_received is None and (remaining := deadline - self.now_ns()) > 0:
                    msg = self.transport.recv(min(remaining * 1e-9, HEARTBEAT_PERIOD_S))
                    if msg is not None:
                        self._on_message(msg, self.now_ns())
        if self.final_received is None and self.stop_requested is None:
            log.warning("no CMD_FINAL from the controller after the scenario's end")

    # ---- lifecycle (hil_core.node.Node.run) ---------------------------------------------------------
    def start_head(self) -> str:
        from plant_emulator.plant import kernel_line

        return (f"start {self.cfg.scenario.name}, {self.n_cycles} cycles at {1.0 / self.Ts:g} Hz, "
                f"{kernel_line(self.model)}")

    def summary_line(self) -> str:
        s = self.mon.summary()
        q = s["quantities"].get("rtt_us", {})
        p999 = q.get("p999")
        return (f"stop, {s['cycles']} cycles, {s['misses']} misses (max run {s['max_consecutive_misses']}), "
                f"rtt p99.9 {p999 if p999 is not None else '-'} us, status {self.status}{self.rejects_note()}")

    def open(self) -> bool:
        try:
            self.use_transport(open_transport(self.cfg, "plant"))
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
        self.transport.end_session()  # a new session key for the next controller: nothing of this one verifies
        self._new_session()
        # the collector is off in a live daemon (rt.gc_freeze): free what the finished session left in
        # reference cycles (hdrhistogram's histograms and encoders, ~140 KB each, 8 per session), or a
        # service keeps every session's
        gc.collect()
        release_free_memory()  # and the heap pages those tables held go back to the kernel (glibc keeps them)
        self.alive()
        self.notifier.status(self._waiting_text())
        log.info("re-armed: waiting for the next controller (session %d)", self.session + 1)
        return True

