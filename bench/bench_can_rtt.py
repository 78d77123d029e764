"""State -> command round trip between two processes over CAN frames (CanTransport, full path).

The plant side (this process) sends a JointState every 1/--rate s; the controller side (a child process)
answers each with a TorqueCommand; the plant measures RTT = receive time - state_send_time_ns (rebuilt
from the 8-bit counter echo, same host). Percentiles (p50, p99, p99.9, max) in microseconds.

Default interface udp_multicast, which may only run in a loopback-only network namespace: the script
re-executes itself under tools/netns_run.sh when needed. Inside the QEMU vcan harness use
--interface socketcan (real kernel CAN path, ~30x slower machine):

    .venv/bin/python bench/bench_can_rtt.py --seconds 10 --layout fd --out out/can_rtt.json
    tools/vcan_harness.sh .venv/bin/python bench/bench_can_rtt.py --interface socketcan --rate 100 --seconds 5

Also reports the codec's encode / decode cost per message (cantools), both layouts.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from protocol.can_codec import CanCodec  # noqa: E402
from protocol.can_transport import CanConfig, CanTransport, only_loopback  # noqa: E402
from protocol.messages import (  # noqa: E402
    FLAG_DONE,
    ROLE_CONTROLLER,
    ROLE_PLANT,
    STATUS_RUNNING,
    Heartbeat,
    JointState,
    TorqueCommand,
)
from protocol.transport import InboundFilterConfig  # noqa: E402


def pct_us(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"n": 0}
    p50, p99, p999 = np.percentile(a, [50.0, 99.0, 99.9])
    return {"n": int(a.size), "p50": round(float(p50), 1), "p99": round(float(p99), 1),
            "p999": round(float(p999), 1), "max": round(float(a.max()), 1)}  # fmt: skip


def codec_cost(n: int = 3000) -> dict:
    """Median-of-3 encode and decode time per message, us (JointState, TorqueCommand)."""
    out = {}
    for layout in ("classic", "fd"):
        res = {}
        for name in ("JointState", "TorqueCommand"):
            enc_t, dec_t = [], []
            for _ in range(3):
                tx, rx = CanCodec(layout), CanCodec(layout)
                if name == "JointState":
                    msgs = [JointState(1, i, i * 1000, i, (0.1, -0.2), (0.3, 0.4), (60.0, -20.0)) for i in range(n)]
                else:
                    msgs = [TorqueCommand(1, i, i, 0, i, (1.5, -2.5), 10.0, 1) for i in range(n)]
                t0 = time.perf_counter()
                frames = [tx.encode(m) for m in msgs]
                enc_t.append((time.perf_counter() - t0) / n * 1e6)
                t0 = time.perf_counter()
                for fs in frames:
                    for f in fs:
                        rx.decode(f)
                dec_t.append((time.perf_counter() - t0) / n * 1e6)
            res[name] = {"encode_us": round(sorted(enc_t)[1], 2), "decode_us": round(sorted(dec_t)[1], 2),
                         "frames": len(frames[0])}  # fmt: skip
        out[layout] = res
    return out


def controller(args) -> int:
    cfg = CanConfig(interface=args.interface, channel=args.channel, layout=args.layout)
    ctrl = CanTransport("controller", cfg, InboundFilterConfig(rx_queue_len=65536))
    print("READY", flush=True)
    hb_seq, t_hb, n = 0, 0.0, 0
    t_end = time.monotonic() + args.seconds + 60.0
    while time.monotonic() < t_end:
        now = time.monotonic()
        if now >= t_hb:
            ctrl.send(Heartbeat(22, hb_seq, time.monotonic_ns(), ROLE_CONTROLLER, STATUS_RUNNING))
            hb_seq, t_hb = hb_seq + 1, now + 0.1
        m = ctrl.recv(0.01)
        if type(m) is JointState:
            n += 1
            ctrl.send(TorqueCommand(22, n, m.seq, m.send_time_ns, time.monotonic_ns(), (1.0, -1.0), 0.0, 0))
            if m.flags & FLAG_DONE:
                break
    time.sleep(0.2)
    print(json.dumps({"answered": n, "rejects": ctrl.rejects}), flush=True)
    ctrl.close()
    return 0


def plant(args) -> dict:
    child = subprocess.Popen(
        [sys.executable, os.path.abspath(__file__), "--role", "controller", "--interface", args.interface,
         "--channel", args.channel, "--layout", args.layout, "--seconds", str(args.seconds)],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert child.stdout.readline().strip() == "READY"
    cfg = CanConfig(interface=args.interface, channel=args.channel, layout=args.layout)
    p = CanTransport("plant", cfg, InboundFilterConfig(rx_queue_len=65536))
    hb_seq = 0
    while True:  # pair both ways
        p.send(Heartbeat(11, hb_seq, time.monotonic_ns(), ROLE_PLANT, STATUS_RUNNING))
        hb_seq += 1
        if p.wait_for_peer(0.1) and hb_seq >= 3:
            break
    n = int(args.seconds * args.rate)
    rtt = np.full(n, np.nan)
    period_ns = int(1e9 / args.rate)
    warmup = int(args.rate * 0.5)
    t_next = time.monotonic_ns()
    for seq in range(1, n + 1):
        p.send(JointState(11, seq, seq * period_ns, time.monotonic_ns(), (0.1, 0.2), (0.0, 0.0), (60.0, 1.0),
                          FLAG_DONE if seq == n else 0))  # fmt: skip
        # Wait for this state's command (or the next period); RTT taken at the moment recv returns it.
        t_next += period_ns
        while True:
            left = (t_next - time.monotonic_ns()) / 1e9
            m = p.recv(max(0.0, left))
            if m is None:
                break
            if type(m) is TorqueCommand:
                rtt[m.state_seq - 1] = (time.monotonic_ns() - m.state_send_time_ns) / 1e3
        if time.monotonic_ns() > t_next:
            t_next = time.monotonic_ns()  # overran: do not burst to catch up
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        m = p.recv(0.1)
        if type(m) is TorqueCommand:
            rtt[m.state_seq - 1] = (time.monotonic_ns() - m.state_send_time_ns) / 1e3
    out_line = child.communicate(timeout=60)[0].strip().splitlines()[-1]
    p.close()
    got = rtt[warmup:]
    return {
        "interface": args.interface, "layout": args.layout, "rate_hz": args.rate, "seconds": args.seconds,
        "states": n, "answered": int(np.count_nonzero(~np.isnan(rtt))), "warmup_discarded": warmup,
        "rtt_us": pct_us(got[~np.isnan(got)]), "plant_rejects": p.rejects, "controller": json.loads(out_line),
    }  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=("plant", "controller"), default="plant")
    ap.add_argument("--interface", choices=("udp_multicast", "socketcan"), default="udp_multicast")
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument("--layout", choices=("classic", "fd", "both"), default="both")
    ap.add_argument("--rate", type=float, default=1000.0, help="state rate, Hz")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--cpu", type=int, default=None, help="pin this process (and the child) to one CPU")
    ap.add_argument("--out", default=None, help="write the JSON result here")
    args = ap.parse_args(argv)
    if args.role == "controller":
        return controller(args)
    if args.interface == "udp_multicast" and not only_loopback():
        netns = os.path.join(REPO, "tools", "netns_run.sh")
        return subprocess.call([netns, sys.executable, os.path.abspath(__file__), *sys.argv[1:]])
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    result = {
        "machine": {"node": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "affinity": sorted(os.sched_getaffinity(0))},
        "codec_cost": codec_cost(),
        "runs": [],
    }  # fmt: skip
    for layout in ("classic", "fd") if args.layout == "both" else (args.layout,):
        args.layout = layout
        result["runs"].append(plant(args))
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
