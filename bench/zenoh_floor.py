"""The raw Zenoh-Python round trip between two processes: no project code, the floor for the live pair.

Each ping carries its own tag (a sequence number and its send time); the pinger waits for the reply
that carries the SAME tag. (../shared/tools/zenoh_pingpong.py does not: its handshake leaves one reply
in flight, so from then on every recv() returns the previous ping's reply, already waiting in the
queue, and it reports the cost of put() + a ready recv(), ~30 us, not a round trip. Measured here:
1500 of 1500 replies mismatched, their true age ~640 us at 0.5 ms pacing.)

Delivery styles on the echo side: pull (a FifoChannel handler, the loop blocks in recv()), callback
(the echo answers inside the subscriber callback), queue (callback -> deque + Condition -> loop
thread, the hand-off a daemon with callbacks makes), poll (the loop spins on try_recv(), no blocking).
Placement: unpinned, both processes on one CPU, or one CPU each.

    .venv/bin/python bench/zenoh_floor.py --n 3000 --styles pull,callback --placements unpinned,same
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import struct
import subprocess
import sys
import threading
import time

import zenoh

_TAG = struct.Struct("<qq")  # seq, send time ns
PAD = b"x" * 48  # 64-byte payloads, about a JointState


def session_config(listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps([connect]))
        c.insert_json5("connect/timeout_ms", "5000")
    return c


def _pin(cpu: int | None) -> None:
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})


def echo(endpoint: str, style: str, cpu: int | None) -> None:
    _pin(cpu)
    s = zenoh.open(session_config(connect=endpoint))
    pub = s.declare_publisher("floor/pong", express=True)
    if style == "callback":
        s.declare_subscriber("floor/ping", lambda smp: pub.put(smp.payload.to_bytes()))
        while True:
            time.sleep(1.0)
    if style == "queue":  # callback -> deque + Condition -> the loop thread answers (a daemon's hand-off)
        q: collections.deque = collections.deque()
        cv = threading.Condition()

        def on_sample(smp) -> None:
            b = smp.payload.to_bytes()
            with cv:
                q.append(b)
                cv.notify()

        s.declare_subscriber("floor/ping", on_sample)
        while True:
            with cv:
                while not q:
                    cv.wait(1.0)
                b = q.popleft()
            pub.put(b)
    sub = s.declare_subscriber("floor/ping", zenoh.handlers.FifoChannel(64))
    if style == "poll":
        while True:
            r = sub.try_recv()
            if r is not None:
                pub.put(r.payload.to_bytes())
    while True:
        pub.put(sub.recv().payload.to_bytes())


def ping(endpoint: str, style: str, n: int, period_s: float, cpus: tuple[int | None, int | None]) -> dict:
    """n tagged round trips, one every period_s (sleep to an absolute deadline). Percentiles in us."""
    _pin(cpus[0])
    s = zenoh.open(session_config(listen=endpoint))
    sub = s.declare_subscriber("floor/pong", zenoh.handlers.FifoChannel(256))
    pub = s.declare_publisher("floor/ping", express=True)
    args = [sys.executable, os.path.abspath(__file__), "--echo", endpoint, style]
    if cpus[1] is not None:
        args += ["--cpu", str(cpus[1])]
    child = subprocess.Popen(args)
    try:
        seq = 0
        deadline = time.monotonic() + 15.0
        ok = False
        while time.monotonic() < deadline and not ok:  # until the echo answers a ping of its own
            seq += 1
            pub.put(_TAG.pack(seq, 0) + PAD)
            t_wait = time.monotonic() + 0.02
            while time.monotonic() < t_wait:
                r = sub.try_recv()
                if r is not None and _TAG.unpack_from(r.payload.to_bytes())[0] == seq:
                    ok = True
                    break
                time.sleep(0.001)
        if not ok:
            raise RuntimeError("echo never answered")
        time.sleep(0.05)
        while sub.try_recv() is not None:
            pass
        lat = []
        stale = 0
        t_next = time.monotonic() + period_s
        for _ in range(n):
            seq += 1
            t0 = time.monotonic_ns()
            pub.put(_TAG.pack(seq, t0) + PAD)
            while True:
                got, _t = _TAG.unpack_from(sub.recv().payload.to_bytes())
                if got == seq:
                    break
                stale += 1
            lat.append((time.monotonic_ns() - t0) / 1e3)
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            t_next += period_s
        lat.sort()
        q = lambda p: round(lat[min(len(lat) - 1, int(p * len(lat)))], 1)  # noqa: E731
        over = 0.9 * period_s * 1e6  # an answer later than this misses a cycle whose state left at the tick
        return {"style": style, "n": n, "p50_us": q(0.5), "p99_us": q(0.99), "p999_us": q(0.999),
                "max_us": round(lat[-1], 1), "stale_replies": stale,
                "over_0p9_period": sum(1 for x in lat if x > over)}
    finally:
        child.kill()
        child.wait()
        s.close()


PLACEMENTS = {"unpinned": (None, None), "same": (0, 0), "split": (0, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3000)
    ap.add_argument("--period-ms", type=float, default=1.0)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--styles", default="pull,callback")
    ap.add_argument("--placements", default="unpinned,same")
    ap.add_argument("--port", type=int, default=17950)
    ap.add_argument("--echo", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--cpu", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo:
        echo(a.echo[0], a.echo[1], a.cpu)
        return
    port = a.port
    for _ in range(a.rounds):
        for pl in a.placements.split(","):
            for st in a.styles.split(","):
                port += 1
                r = ping(f"tcp/127.0.0.1:{port}", st, a.n, a.period_ms * 1e-3, PLACEMENTS[pl])
                print(json.dumps({"placement": pl, **r}), flush=True)


if __name__ == "__main__":
    main()
