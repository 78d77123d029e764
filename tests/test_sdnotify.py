"""hil_core.sdnotify against a NOTIFY_SOCKET the test binds itself (no systemd needed)."""

from __future__ import annotations

import os
import socket
import time
import uuid

import pytest

from hil_core.sdnotify import SdNotifier, Watchdog, watchdog_period_s


@pytest.fixture
def notify_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield path, sock
    sock.close()


def drain(sock: socket.socket, timeout_s: float = 0.05) -> list[bytes]:
    got = []
    sock.settimeout(timeout_s)
    try:
        while True:
            got.append(sock.recv(4096))
    except (TimeoutError, socket.timeout):
        return got


def test_ready_status_stopping_on_a_path_socket(notify_socket):
    path, sock = notify_socket
    n = SdNotifier(env={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready("listening on tcp/127.0.0.1:7450")
    assert sock.recv(4096) == b"READY=1\nSTATUS=listening on tcp/127.0.0.1:7450"
    assert n.status("line one\nWATCHDOG=1")  # a newline must not smuggle in a second assignment
    assert sock.recv(4096) == b"STATUS=line one WATCHDOG=1"
    assert n.watchdog() and sock.recv(4096) == b"WATCHDOG=1"
    assert n.stopping() and sock.recv(4096) == b"STOPPING=1"
    assert n.sent == 4 and n.errors == 0
    n.close()


def test_abstract_socket():
    name = f"grind-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        n = SdNotifier(env={"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert sock.recv(4096) == b"READY=1"
    finally:
        sock.close()


def test_without_systemd_everything_is_a_no_op():
    n = SdNotifier(env={})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.sent == 0 and n.errors == 0


def test_send_failure_is_counted_not_raised(tmp_path):
    n = SdNotifier(env={"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock")})
    assert n.ready() is False
    assert n.watchdog() is False
    assert n.errors == 2 and n.sent == 0


def test_watchdog_period_from_environment():
    assert watchdog_period_s({"WATCHDOG_USEC": "2000000"}) == 1.0
    assert watchdog_period_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}) == 1.0
    assert watchdog_period_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert watchdog_period_s({}) is None
    assert watchdog_period_s({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_period_s({"WATCHDOG_USEC": "0"}) is None


def test_watchdog_pings_only_after_healthy_progress(notify_socket):
    path, sock = notify_socket
    t = [100.0]
    wd = Watchdog(SdNotifier(env={"NOTIFY_SOCKET": path}), period_s=0.5, clock=lambda: t[0])
    assert wd.enabled

    assert not wd.tick()  # nothing fed yet: a loop that never started must not keep the service alive
    wd.feed(True)
    assert wd.tick()
    assert sock.recv(4096) == b"WATCHDOG=1"

    wd.feed(True)
    t[0] += 0.2
    assert not wd.tick()  # fed, but not due yet (rate limit)
    t[0] += 0.4
    assert wd.tick()  # due and fed

    t[0] += 1.0
    assert not wd.tick()  # due, but the loop is stuck: no feed since the last ping
    wd.feed(True)
    wd.feed(False)  # it reported a problem after its last healthy cycle
    assert not wd.tick()
    wd.feed(True)
    assert wd.tick()
    assert wd.pings == 3 and wd.withheld == 3
    assert drain(sock) == [b"WATCHDOG=1", b"WATCHDOG=1"]


def test_watchdog_thread_stops_pinging_when_the_loop_stops_feeding(notify_socket):
    path, sock = notify_socket
    wd = Watchdog(SdNotifier(env={"NOTIFY_SOCKET": path}), period_s=0.04)
    wd.start_thread()
    try:
        end = time.monotonic() + 0.4
        while time.monotonic() < end:  # a healthy "loop"
            wd.feed(True)
            time.sleep(0.002)
        fed_pings = drain(sock)
        assert len(fed_pings) >= 3
        time.sleep(0.1)  # let a ping in flight arrive, then the loop is "stuck"
        drain(sock)
        time.sleep(0.3)
        assert drain(sock) == []
    finally:
        wd.stop_thread()


def test_watchdog_off_without_period():
    wd = Watchdog(SdNotifier(env={}), period_s=None)
    wd.feed(True)
    assert not wd.enabled and not wd.tick()


def test_watchdog_and_status_never_block_on_a_receiver_that_does_not_read(notify_socket):
    # the control loop sends these: a full receiver queue (net.unix.max_dgram_qlen, 10 here) must drop
    # them, not stall the loop in sendto
    path, sock = notify_socket
    n = SdNotifier(env={"NOTIFY_SOCKET": path})
    t0 = time.monotonic()
    for _ in range(2000):
        n.watchdog()
        n.status("running")
    assert time.monotonic() - t0 < 1.0
    assert n.errors > 0 and n.sent >= 1
    got = drain(sock)
    assert got and all(g in (b"WATCHDOG=1", b"STATUS=running") for g in got)
    assert n.ready("again") and sock.recv(4096) == b"READY=1\nSTATUS=again"  # room again: sent
