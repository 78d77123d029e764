"""The skeleton both live daemons share: one lifecycle, one stop reason, one place for exit codes.

A node is one side of the rig (the plant emulator or the controller). `Node.run()` is the lifecycle,
the same on both sides (ros2_control's configure -> activate -> update loop -> deactivate, in a few
lines):

    io threads FIFO -> open the transport -> real-time setup -> start line -> started()
    -> handshake() -> paired() -> begin_records() -> loop() -> finished()
       [-> rearm() -> handshake() ... for a service]
    finally: STOPPING to systemd, a final heartbeat, telemetry closed, end_records(), outputs written,
             transport closed, summary line

begin_records() starts streaming the session's time series to its files (hil_core.stream, a writer thread;
the loop only fills its table), end_records() appends the last rows and stops it; write_outputs() then
writes the complete files and the metrics. A run killed (kill -9) in between leaves its streamed files,
from which `grind report` recomputes the metrics.

`rearm()` is False by default (one run per process). A service node (the plant with plant.serve) ends
its session there (outputs, a fresh state) and returns True to wait for its next peer. systemd's
watchdog is fed with `alive()` by the node's own progress in every phase, never by the peer's messages:
only a node whose loop is stuck stops feeding it.

A subclass implements only its own steps: open / handshake / loop, the heartbeat's extra fields, its
metrics and its outputs. Everything about how a run ends lives here: `end(kind, detail)` records the
FIRST reason a run stops (later ones are consequences), typed as a StopKind whose exit code is fixed,
and `status` is the human text ("ok", "fault: ...", "peer lost: ...", "interrupted (SIGTERM)") that
the metrics files, the summary line and the heartbeats carry.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from enum import Enum, IntEnum
from pathlib import Path
from typing import Any, Callable

from hil_core.config import Config, ConfigError
from hil_core.live import MLOCK_NOTE, io_threads_fifo, process_limits, rt_config, transport_description
from hil_core.rt import RtError, RtReport, apply_rt
from hil_core.sdnotify import SdNotifier, Watchdog, watchdog_period_s
from hil_core.timing import DeadlineMonitor, missed_deadlines_note
from protocol.messages import Heartbeat, Role


class ExitCode(IntEnum):
    """Process exit codes of every grind command (2: a configuration error, before anything runs)."""

    OK = 0
    CONFIG = 2
    FAULT = 3
    PEER_LOST = 4
    INTERRUPTED = 130


class StopKind(Enum):
    """Why a run ended: (exit code, prefix of the status text)."""

    OK = (ExitCode.OK, "")
    FAULT = (ExitCode.FAULT, "fault: ")
    PEER_LOST = (ExitCode.PEER_LOST, "peer lost: ")
    ENDED_EARLY = (ExitCode.OK, "ended early: ")  # the peer announced its stop (CMD_FINAL) before the end
    INTERRUPTED = (ExitCode.INTERRUPTED, "interrupted ")

    @property
    def exit_code(self) -> ExitCode:
        return self.value[0]

    @property
    def prefix(self) -> str:
        return self.value[1]


@dataclass(frozen=True, slots=True)
class Stop:
    kind: StopKind
    detail: str = ""

    @property
    def status(self) -> str:
        return "ok" if self.kind is StopKind.OK else self.kind.prefix + self.detail

    @property
    def exit_code(self) -> int:
        return int(self.kind.exit_code)


RUNNING = Stop(StopKind.OK)


def csv_formats(columns: tuple[str, ...], seq_columns: tuple[str, ...]) -> list[str]:
    """np.savetxt formats: 9 significant digits, all of them for sequence numbers (a plant process's state
    seqs start at a random base up to 2**31: with 9 digits they would come out in steps of 10)."""
    return ["%.17g" if c in seq_columns else "%.9g" for c in columns]


def session_dir_path(out: Path, session: int) -> Path:
    """A serving plant's session N writes into out/session-000N/; the controller that paired with that
    session writes into its own out/session-000N/ (the same directory when both share `out`, as under systemd)."""
    return out / f"session-{session:04d}"


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write obj as indented JSON through a temporary file: a reader never sees half a file."""
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)


class Node:
    """One live daemon. Subclasses set ROLE and implement open / handshake / loop / metrics / write_outputs."""

    ROLE = ""  # "plant" or "controller"
    log = logging.getLogger("node")

    def __init__(self, cfg: Config, out_dir: Path, telemetry=None, notifier: SdNotifier | None = None,
                 clock_ns: Callable[[], int] = time.monotonic_ns):
        self.cfg = cfg
        # the one clock of the node's decisions (message times, ages, deadlines, heartbeats): monotonic ns;
        # the lockstep tests inject a fake one (tests/lockstep_pair.py)
        self.now_ns = clock_ns
        self.out = Path(out_dir)
        self.tel = telemetry
        self.notifier = notifier or SdNotifier()
        self.watchdog = Watchdog(self.notifier, watchdog_period_s())
        self.stop_requested: str | None = None  # set by the signal handler (grind.live_cli)
        self.Ts = cfg.control.period_s
        self.clock_mode = cfg.transport.clock
        self.transport = None
        self.io_threads = "io threads inherited"
        self.rt_report: RtReport | None = None
        self.stop = RUNNING
        self.hb_seq = 0
        self.mon: DeadlineMonitor | None = None  # the subclass builds it with its own budgets
        self.wall0 = time.perf_counter()
        self.wall_loop_s = 0.0
        t = cfg.transport
        self.sender_id = t.plant_sender_id if self.ROLE == "plant" else t.controller_sender_id

    # ---- how a run ends ---------------------------------------------------------------------------
    @property
    def status(self) -> str:
        return self.stop.status

    @property
    def exit_code(self) -> int:
        return self.stop.exit_code

    @property
    def running(self) -> bool:
        return self.stop is RUNNING

    def end(self, kind: StopKind, detail: str) -> None:
        """Record why the run stops; the first reason wins (what follows it is a consequence)."""
        if self.stop is RUNNING:
            self.stop = Stop(kind, detail)

    def interrupted(self) -> None:
        self.end(StopKind.INTERRUPTED, f"({self.stop_requested})")

    def now_s(self) -> float:
        return self.now_ns() * 1e-9

    def alive(self) -> None:
        """The node made progress (any phase: waiting, handshake, run, safe stop, outputs): feed systemd's
        watchdog and ping it when due. A loop calling feed() per cycle ticks it at its own pace."""
        self.watchdog.feed()
        self.watchdog.tick()

    # ---- messaging ----------------------------------------------------------------------------------
    def send_heartbeat(self, status: int, extra: dict) -> None:
        """A heartbeat with this side's deadline-monitor figures; a broken transport never stops the caller."""
        m = self.mon
        hb = Heartbeat(self.sender_id, self.hb_seq, self.now_ns(),
                       Role.of(self.ROLE), status,
                       cycles=m.cycles, misses=m.misses, max_consecutive_misses=m.max_consecutive_misses,
                       success_rate=m.success_rate, extra=extra)
        self.hb_seq += 1
        try:
            self.transport.send(hb)
        except Exception as e:  # closed or broken: the run's own safe stop must go on
            self.log.debug("heartbeat send failed: %s", e)

    # ---- lifecycle ----------------------------------------------------------------------------------
    def open(self) -> bool:
        raise NotImplementedError

    def started(self) -> None:
        """After the start line (transport open, rt applied)."""

    def handshake(self) -> bool:
        raise NotImplementedError

    def paired(self) -> None:
        """After a successful handshake, before the loop."""

    def begin_records(self) -> None:
        """After paired(), before the loop: start streaming this session's records."""

    def end_records(self) -> None:
        """Before write_outputs(): the streamed records complete, their writer stopped (idempotent)."""

    def loop(self) -> None:
        raise NotImplementedError

    def finished(self) -> None:
        """After the loop (or after a failed handshake)."""

    def rearm(self) -> bool:
        """After finished(): True to wait for the next peer (a service node, its session ended), False to
        stop (the default: one run)."""
        return False

    def send_final_heartbeat(self) -> None:
        raise NotImplementedError

    def write_outputs(self) -> None:
        raise NotImplementedError

    def summary_line(self) -> str:
        raise NotImplementedError

    def rejects_note(self) -> str:
        """What the inbound rejections mean, for the summary line ("; transport rejected 7 forged messages
        (MAC)"), or "" when nothing was rejected (a status that says what happened)."""
        why = self.transport.filter.summary() if self.transport is not None else ""
        return f"; transport {why}" if why else ""

    def start_head(self) -> str:
        """The subclass's part of the start line, before the transport."""
        raise NotImplementedError

    def start_line(self) -> str:
        rt = self.rt_report.line() if self.rt_report else "rt: not applied"
        return (f"{self.start_head()}, transport {transport_description(self.cfg, self.ROLE)}, "
                f"clock {self.clock_text()}, {rt}, {self.io_threads}, {process_limits()}"
                + (MLOCK_NOTE if self.tel is not None and self.cfg.rt.mlockall else ""))

    def clock_text(self) -> str:
        """The clock mode for the start line; lockstep says plainly that no deadline applies."""
        t = self.cfg.transport
        if not t.paced_by_command:
            return self.clock_mode
        return (f"{self.clock_mode} (DEADLINES OFF: paced by command, not real time; no watchdog trip or miss "
                f"from slowness, no state-age limit; peer lost after transport.lockstep_timeout_s = "
                f"{t.lockstep_timeout_s:g} s without a message; authentication and inbound checks unchanged)")

    def _apply_rt(self) -> bool:
        try:
            self.rt_report = apply_rt(rt_config(self.cfg.rt, self.tel is not None))
        except RtError as e:
            self.rt_report = e.report
            self.log.error("%s", self.start_line())
            self.end(StopKind.FAULT, f"rt.strict: {e}")
            return False
        return True

    def run(self) -> int:
        """The whole lifecycle; returns the exit code. Outputs are written whatever happens once the transport
        is open; a config problem found while opening it (a ConfigError: the key file) propagates, the caller
        prints its one line and exits 2, and nothing is written: no run began."""
        refused = False
        try:
            self.io_threads = io_threads_fifo(self.cfg.rt)
            try:
                opened = self.open()
            except ConfigError:
                refused = True
                raise
            if not opened or not self._apply_rt():
                return self.exit_code
            self.log.info("%s", self.start_line())
            self.started()
            while True:
                if self.handshake():
                    self.paired()
                    self.begin_records()
                    wall_loop0 = time.perf_counter()
                    self.loop()
                    if not self.wall_loop_s:  # a subclass may time its steady loop alone (the plant: no priming)
                        self.wall_loop_s = time.perf_counter() - wall_loop0
                self.finished()
                if not self.rearm():
                    break
            return self.exit_code
        finally:
            self.notifier.stopping(f"{self.ROLE}: {'config error' if refused else self.status}")
            if self.transport is not None:
                self.send_final_heartbeat()
            if self.tel is not None:
                self.tel.close()  # before the outputs: the metrics report the final rows sent / drops
            try:
                if not refused:
                    self.end_records()
                    self.write_outputs()
            finally:
                if self.transport is not None:
                    self.transport.close()
                if not refused:
                    note = (missed_deadlines_note(self.status, self.mon.cycles, self.mon.misses, self.Ts)
                            if self.mon else "")
                    self.log.info("%s", self.summary_line() + (f"; {note}" if note else ""))

    # ---- outputs ------------------------------------------------------------------------------------
    def transport_metrics(self) -> dict:
        t = self.transport
        return {
            "kind": self.cfg.transport.kind,
            "sent": t.sent if t else 0,
            "received": t.received if t else 0,
            "rejects": dict(t.rejects) if t else {},
            "faults": t.fault_stats if t else None,
            # the backend's own figures (frames, bus errors), under the transport's name
            self.cfg.transport.kind: t.backend_metrics() if t else None,
        }

    def run_figures(self, sim_time_s: float) -> dict:
        """The metrics keys both sides report the same way."""
        cfg = self.cfg
        return dict(
            control_period_s=self.Ts,
            physics_rate_hz=cfg.plant.physics_rate_hz,
            command_delay_cycles=cfg.plant.command_delay_cycles,
            sim_time_s=round(float(sim_time_s), 9),
            wall_time_s=round(time.perf_counter() - self.wall0, 3),
            realtime_factor=round(sim_time_s / self.wall_loop_s, 3) if self.wall_loop_s > 0 else None,
            status=self.status,
            clock=self.clock_mode,
        )
