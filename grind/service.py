"""One daemon started the way systemd starts a Type=notify service, for `grind up`, the tests and the benches.

The child gets its own NOTIFY_SOCKET (a datagram socket we bind), its stdout + stderr go to a log file,
and it runs in its own session (a signal to it never reaches us, ^C in a terminal reaches only the
launcher, which forwards it). The notices it sends (READY=1, STATUS=..., WATCHDOG=1, STOPPING=1) are
collected by `poll_notify()` / `wait_notice()`; `reap()` collects the exit code with the child's rusage
(os.wait4), for the CPU figures of the benches.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path


class ServiceProcess:
    def __init__(self, role: str, argv: Sequence[str], log_path: Path, notify_path: Path, *,
                 cwd: Path | None = None, env: dict[str, str] | None = None,
                 preexec_fn: Callable[[], None] | None = None):
        self.role = role
        self.sock_path = Path(notify_path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(self.sock_path))
        self.sock.setblocking(False)
        self.notices: list[str] = []
        self.ready = False
        self.status = ""  # the last STATUS= text
        self.log_path = Path(log_path)
        self.log = open(self.log_path, "w")
        full_env = dict(os.environ if env is None else env, NOTIFY_SOCKET=str(self.sock_path),
                        PYTHONUNBUFFERED="1", RERUN_ANALYTICS="0")
        self.t_start = time.monotonic()
        self.proc = subprocess.Popen(list(argv), cwd=cwd, env=full_env, stdout=self.log, stderr=subprocess.STDOUT,
                                     preexec_fn=preexec_fn, start_new_session=True)
        self.pid = self.proc.pid
        self.exit_code: int | None = None
        self.rusage = None
        self.t_exit: float | None = None

    # ---- notices ------------------------------------------------------------------------------------
    def poll_notify(self) -> None:
        """Read every notice queued so far (never blocks)."""
        while True:
            try:
                msg = self.sock.recv(4096).decode(errors="replace")
            except (BlockingIOError, OSError):
                return
            for line in msg.splitlines():
                self.notices.append(line)
                if line == "READY=1":
                    self.ready = True
                elif line.startswith("STATUS="):
                    self.status = line[7:]

    def wait_notice(self, line: str, timeout_s: float = 30.0) -> bool:
        """Until the child has sent `line` (True), or exited without it / timeout_s passed (False)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll_notify()
            if line in self.notices:
                return True
            if self.proc.poll() is not None:  # exited: whatever it sent is queued by now
                self.poll_notify()
                return line in self.notices
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)

    # ---- process ------------------------------------------------------------------------------------
    def signal(self, sig: int) -> None:
        if self.exit_code is None and self.proc.returncode is None:
            try:
                os.kill(self.pid, sig)
            except ProcessLookupError:
                pass

    def terminate(self) -> None:
        self.signal(signal.SIGTERM)

    def reap(self, block: bool = False) -> bool:
        """os.wait4 the child (exit code and rusage); True once it has exited."""
        if self.exit_code is not None:
            return True
        if self.proc.returncode is not None:  # someone else (Popen.wait) reaped it
            self.exit_code, self.t_exit = self.proc.returncode, time.monotonic()
            return True
        pid, status, ru = os.wait4(self.pid, 0 if block else os.WNOHANG)
        if pid == 0:
            return False
        self.exit_code = os.waitstatus_to_exitcode(status)
        self.proc.returncode = self.exit_code  # reaped here: Popen must not wait again
        self.rusage = ru
        self.t_exit = time.monotonic()
        return True

    def wait(self, timeout_s: float) -> int:
        """The exit code; kill -9 and raise subprocess.TimeoutExpired after timeout_s."""
        deadline = time.monotonic() + timeout_s
        while not self.reap():
            if time.monotonic() > deadline:
                self.signal(signal.SIGKILL)
                self.reap(block=True)
                raise subprocess.TimeoutExpired(self.proc.args, timeout_s)
            time.sleep(0.01)
        return self.exit_code

    def text(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.log_path.read_text(errors="replace")

    def log_tail(self, n: int = 6) -> str:
        return "\n".join(self.text().splitlines()[-n:])

    def close(self) -> None:
        """Kill the child if it still runs; close the log and the notify socket."""
        if not self.reap():
            self.signal(signal.SIGKILL)
            self.reap(block=True)
        self.log.close()
        self.sock.close()
