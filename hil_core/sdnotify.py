"""Minimal sd_notify(3) client (no dependency) and a loop-fed systemd watchdog.

Protocol: one datagram of newline-separated KEY=VALUE lines to the AF_UNIX socket named by NOTIFY_SOCKET
(a filesystem path, or an abstract socket written with a leading '@'). Without NOTIFY_SOCKET (not under
systemd) every call is a cheap no-op returning False. Send errors are counted and logged (rate-limited),
never raised: the daemons must not die because systemd went away.

WATCHDOG=1 and STATUS= are sent without blocking (MSG_DONTWAIT): they come from the control loop, and a
receiver that does not read (PID 1 busy; net.unix.max_dgram_qlen is 10 here) would otherwise stall the
loop in sendto. Such a datagram is dropped and counted; the next ping follows within half the watchdog
period. READY=1 and STOPPING=1, sent once outside the loop, wait for room.

Watchdog: the control loop calls `feed(healthy)` each cycle; `tick()` (from the loop, or from the helper
thread started by `start_thread()`) sends WATCHDOG=1 at most every `period_s`, and only if at least one
healthy feed arrived since the previous ping and no unhealthy feed came after it. A stuck loop stops
feeding, so systemd's WatchdogSec expires and it restarts the service.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Mapping

log = logging.getLogger("hil_core.sdnotify")


def _address(notify_socket: str) -> str:
    # '@name' is the abstract namespace: the kernel address starts with a NUL byte
    return "\0" + notify_socket[1:] if notify_socket.startswith("@") else notify_socket


class SdNotifier:
    def __init__(self, notify_socket: str | None = None, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        self.notify_socket = notify_socket if notify_socket is not None else env.get("NOTIFY_SOCKET", "")
        self._sock: socket.socket | None = None
        self.sent = 0
        self.errors = 0
        self._last_error_log_s = -1e9

    @property
    def enabled(self) -> bool:
        return bool(self.notify_socket)

    def notify(self, *assignments: str, block: bool = False) -> bool:
        """Send 'KEY=VALUE' lines in one datagram. True if sent; False if disabled or failed (a full
        receiver queue fails at once unless block)."""
        if not self.enabled:
            return False
        payload = "\n".join(assignments).encode("utf-8", "replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(payload, 0 if block else socket.MSG_DONTWAIT, _address(self.notify_socket))
        except OSError as exc:
            self.errors += 1
            now = time.monotonic()
            if now - self._last_error_log_s > 10.0:  # rate-limited: at most one line per 10 s
                self._last_error_log_s = now
                log.warning("sd_notify to %r failed (%d errors so far): %s", self.notify_socket, self.errors,
                            exc)
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *([_status_line(status)] if status else []), block=True)

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *([_status_line(status)] if status else []), block=True)

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(_status_line(text))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def _status_line(text: str) -> str:
    # a newline would end the STATUS assignment and start a bogus one
    return "STATUS=" + " ".join(text.splitlines())


def watchdog_period_s(env: Mapping[str, str] | None = None) -> float | None:
    """Ping interval for systemd's watchdog: half of WATCHDOG_USEC, as sd_watchdog_enabled(3) advises.

    None when the watchdog is off: no or invalid WATCHDOG_USEC, or WATCHDOG_PID names another process.
    """
    env = os.environ if env is None else env
    usec = env.get("WATCHDOG_USEC", "")
    pid = env.get("WATCHDOG_PID", "")
    if pid:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        value = int(usec)
    except ValueError:
        return None
    if value <= 0:
        return None
    return value / 2 / 1e6


class Watchdog:
    """Sends WATCHDOG=1 only while the loop keeps reporting healthy progress."""

    def __init__(self, notifier: SdNotifier, period_s: float | None,
                 clock: Callable[[], float] = time.monotonic):
        self.notifier = notifier
        self.period_s = period_s  # None: watchdog off, tick() never pings
        self._clock = clock
        self._healthy_feeds = 0  # healthy feeds since the last ping; an unhealthy feed resets it
        self._last_ping_s: float | None = None
        self.pings = 0
        self.withheld = 0  # ping due but no healthy progress: deliberately not sent
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    @property
    def enabled(self) -> bool:
        return self.period_s is not None and self.notifier.enabled

    def feed(self, healthy: bool = True) -> None:
        """Called by the loop once per cycle (cheap: one integer update)."""
        if healthy:
            self._healthy_feeds += 1
        else:
            self._healthy_feeds = 0

    def tick(self, now_s: float | None = None) -> bool:
        """Ping if due and the loop made healthy progress since the last ping. Returns True if pinged."""
        if self.period_s is None:
            return False
        now = self._clock() if now_s is None else now_s
        if self._last_ping_s is not None and now - self._last_ping_s < self.period_s:
            return False
        if self._healthy_feeds <= 0:
            self.withheld += 1
            return False
        self._healthy_feeds = 0
        self._last_ping_s = now
        if self.notifier.watchdog():
            self.pings += 1
            return True
        return False

    def start_thread(self) -> None:
        """Run tick() on a daemon thread, so the real-time loop only has to feed()."""
        if self.period_s is None or self._thread is not None:
            return
        self._stop.clear()
        interval = min(self.period_s / 4.0, 0.25)

        def run() -> None:
            while not self._stop.wait(interval):
                self.tick()

        self._thread = threading.Thread(target=run, name="sd-watchdog", daemon=True)
        self._thread.start()

    def stop_thread(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._thread = None
