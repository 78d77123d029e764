"""Round trip JointState -> TorqueCommand between two processes over ZenohTransport (not a test).

The parent process plays the plant: it sends a JointState, blocks in recv() for the TorqueCommand that
echoes state_send_time_ns, and records now - state_send_time_ns. A child process plays the controller:
recv() the state, send() the command straight back. Both go through the full transport path (codec,
InboundFilter, inbound queue, Zenoh callback thread -> recv() wake-up), i.e. what the daemons see.

Variants: both processes unpinned, and both pinned to one CPU (os.sched_setaffinity). On a small VM
the unpinned tail is mostly cross-CPU wake-up cost; report CPU placement with every figure.

    .venv/bin/python bench/bench_zenoh_rtt.py --cycles 20000 --out out/zenoh_rtt.json
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from protocol.messages import ROLE_CONTROLLER, ROLE_PLANT, Heartbeat, JointState, TorqueCommand  # noqa: E402
from protocol.zenoh_transport import ZenohConfig, ZenohTransport  # noqa: E402

PLANT_ID, CTRL_ID = 1, 2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_controller(endpoint: str, cpu: int | None, rx: str = "pull") -> None:
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    t = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint], connect_timeout_s=10.0, rx=rx))
    try:
        if not t.wait_for_peer(10.0):
            sys.exit("controller: no plant")
        t.send(Heartbeat(CTRL_ID, 0, time.monotonic_ns(), ROLE_CONTROLLER, 1))
        gc.disable()
        seq = 0
        while True:
            msg = t.recv(5.0)
            if msg is None:
                break  # plant gone quiet: done
            if type(msg) is not JointState:
                continue
            if msg.flags:  # FLAG_FAULT used as "stop" by this benchmark
                break
            seq += 1
            t.send(TorqueCommand(CTRL_ID, seq, msg.seq, msg.send_time_ns, time.monotonic_ns(), (0.5, -0.5)))
    finally:
        t.close()


def run_variant(cycles: int, warmup: int, cpu: int | None, period_s: float = 0.0, rx: str = "pull") -> dict:
    """period_s > 0: one exchange per period (sleep to an absolute deadline), as the rig runs."""
    import numpy as np

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    else:
        os.sched_setaffinity(0, ALL_CPUS)
    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], rx=rx))
    args = [sys.executable, __file__, "--role", "controller", "--endpoint", endpoint, "--rx", rx]
    if cpu is not None:
        args += ["--cpu", str(cpu)]
    child = subprocess.Popen(args)
    try:
        if not plant.wait_for_peer(20.0):
            raise RuntimeError("controller did not subscribe")
        plant.send(Heartbeat(PLANT_ID, 0, time.monotonic_ns(), ROLE_PLANT, 1))
        hb = plant.recv(10.0)
        if not isinstance(hb, Heartbeat):
            raise RuntimeError(f"no controller heartbeat: {hb!r}")
        rtt_ns = np.empty(cycles, dtype=np.int64)
        lost = 0
        n = 0
        gc.disable()
        t_start = time.monotonic()
        t_next = t_start
        for seq in range(1, warmup + cycles + 1):
            if period_s > 0.0:
                t_next += period_s
                pause = t_next - time.monotonic()
                if pause > 0.0:
                    time.sleep(pause)
            t0 = time.monotonic_ns()
            plant.send(JointState(PLANT_ID, seq, seq, t0, (0.1, 0.2), (0.0, 0.0), (1.0, 2.0)))
            while True:
                cmd = plant.recv(0.2)
                if cmd is None:
                    lost += 1
                    if lost > 100:
                        raise RuntimeError(f"more than 100 round trips lost; controller rejects? {plant.rejects}")
                    break
                if type(cmd) is TorqueCommand and cmd.state_seq == seq:
                    if seq > warmup:
                        rtt_ns[n] = time.monotonic_ns() - cmd.state_send_time_ns
                        n += 1
                    break
        wall_s = time.monotonic() - t_start
        gc.enable()
        plant.send(JointState(PLANT_ID, warmup + cycles + 1, 0, 0, (0, 0), (0, 0), (0, 0), flags=1))
        us = rtt_ns[:n] / 1000.0
        return {
            "placement": "both pinned to CPU %d" % cpu if cpu is not None else "unpinned (%d CPUs)" % len(ALL_CPUS),
            "cycles": cycles,
            "measured": int(n),
            "lost": lost,
            "wall_s": round(wall_s, 3),
            "p50_us": round(float(np.percentile(us, 50)), 1),
            "p99_us": round(float(np.percentile(us, 99)), 1),
            "p99_9_us": round(float(np.percentile(us, 99.9)), 1),
            "max_us": round(float(us.max()), 1),
            "mean_us": round(float(us.mean()), 1),
            "rejects": dict(plant.rejects),
        }
    finally:
        child.wait(timeout=30)
        plant.close()


ALL_CPUS = os.sched_getaffinity(0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=20000, help="measured round trips per variant")
    ap.add_argument("--warmup", type=int, default=500, help="round trips discarded first")
    ap.add_argument("--cpu", type=int, default=None, help="CPU for the pinned variant (default: lowest)")
    ap.add_argument("--out", type=Path, default=None, help="JSON output path")
    ap.add_argument("--variants", default="unpinned,pinned", help="comma list: unpinned, pinned")
    ap.add_argument("--period-ms", type=float, default=0.0, help="pace: one exchange per period (0: back to back)")
    ap.add_argument("--role", choices=["plant", "controller"], default="plant", help=argparse.SUPPRESS)
    ap.add_argument("--endpoint", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--rx", choices=["callback", "pull"], default="pull", help="transport.zenoh.rx of both sides")
    args = ap.parse_args()

    if args.role == "controller":
        run_controller(args.endpoint, args.cpu, args.rx)
        return
    cpu = args.cpu if args.cpu is not None else min(ALL_CPUS)
    results = {
        "what": "JointState->TorqueCommand round trip over ZenohTransport (tcp loopback), two processes",
        "host": platform.node(),
        "cpus": len(ALL_CPUS),
        "python": platform.python_version(),
        "variants": {},
    }
    for v in args.variants.split(","):
        results["variants"][v] = run_variant(args.cycles, args.warmup, cpu if v == "pinned" else None,
                                             args.period_ms * 1e-3, args.rx)
        print(v, json.dumps(results["variants"][v]), flush=True)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
