"""1 kHz FixedRateTimer wake-up lateness, with and without the real-time setup (hil_core.rt.apply_rt).

Each variant runs in its own child process (apply_rt cannot be undone: SCHED_FIFO, mlockall, gc frozen),
for --seconds at --rate-hz. Per tick the loop also does the per-cycle bookkeeping the daemons do, and
times it: one DeadlineMonitor.cycle() with 5 quantities and one FlightRecorder.append() of 12 columns.
Lateness is kept exactly (ns, preallocated array) and the percentiles computed afterwards.

    .venv/bin/python bench/bench_loop_jitter.py --seconds 10 --cpu 1 --out out/loop_jitter.json

Report the CPU placement with the numbers (platform-notes.md: cross-vCPU wake-ups dominate the tail).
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

from hil_core.flight_recorder import FlightRecorder  # noqa: E402
from hil_core.rt import RtConfig, apply_rt  # noqa: E402
from hil_core.scheduler import FixedRateTimer  # noqa: E402
from hil_core.timing import DeadlineMonitor  # noqa: E402

VARIANTS = ("plain", "rt")


def pct(a: np.ndarray) -> dict:
    if a.size == 0:
        return {}
    p50, p99, p999 = np.percentile(a, [50.0, 99.0, 99.9])
    return {"p50": round(float(p50), 2), "p99": round(float(p99), 2), "p999": round(float(p999), 2),
            "max": round(float(a.max()), 2), "mean": round(float(a.mean()), 3)}


def cpu_times() -> dict[str, list[int]]:
    """Per-CPU /proc/stat counters (USER_HZ ticks): steal shows the hypervisor taking our vCPU away."""
    out = {}
    with open("/proc/stat") as f:
        for line in f:
            if line.startswith("cpu") and line[3].isdigit():
                name, *vals = line.split()
                out[name] = [int(v) for v in vals]
    return out


def machine_load(before: dict[str, list[int]], after: dict[str, list[int]]) -> dict:
    """Share of each CPU that was busy (others' work included) and stolen, over the run, in percent."""
    res = {}
    for cpu, a in after.items():
        d = [x - y for x, y in zip(a, before[cpu], strict=True)]
        total = sum(d[:8]) or 1
        idle = d[3] + d[4]
        res[cpu] = {"busy_percent": round(100.0 * (total - idle - d[7]) / total, 1),
                    "steal_percent": round(100.0 * d[7] / total, 2)}
    return res


def run_variant(variant: str, seconds: float, rate_hz: float, spin_us: float, cpu: int | None) -> dict:
    rt_line = "rt: not applied"
    if variant == "rt":
        rt_line = apply_rt(RtConfig(cpu_affinity=[cpu] if cpu is not None else None)).line()
    elif cpu is not None:
        os.sched_setaffinity(0, [cpu])  # same placement as the rt variant, so only the rt items differ

    n = int(seconds * rate_hz)
    lateness_ns = np.empty(n, dtype=np.int64)
    monitor_ns = np.empty(n, dtype=np.int64)
    recorder_ns = np.empty(n, dtype=np.int64)
    monitor = DeadlineMonitor()
    recorder = FlightRecorder([f"c{i}" for i in range(11)] + ["t_s"], capacity_cycles=int(2 * rate_hz))
    timer = FixedRateTimer(1.0 / rate_hz, spin_us=spin_us)
    pc = time.perf_counter_ns
    stat0 = cpu_times()
    load0 = os.getloadavg()[0]
    cpu0 = os.times()
    wall0 = time.monotonic()
    for k in range(n):
        tick = timer.wait()
        lateness_ns[k] = tick.lateness_ns
        t0 = pc()
        monitor.cycle(lateness_us=tick.lateness_ns * 1e-3, compute_us=40.0, state_age_us=300.0, rtt_us=150.0,
                      period_us=1000.0, missed=tick.skipped > 0)
        t1 = pc()
        recorder.append((1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, k * 1e-3))
        t2 = pc()
        monitor_ns[k] = t1 - t0
        recorder_ns[k] = t2 - t1
    wall = time.monotonic() - wall0
    cpu1 = os.times()
    stat1 = cpu_times()
    busy = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
    return {
        "variant": variant,
        "rt": rt_line,
        "cpu_affinity": sorted(os.sched_getaffinity(0)),
        "ticks": n,
        "skipped_ticks": timer.skipped_total,
        # ticks whose wake-up came later than half a period: the floor for a pair's missed cycles
        "late_half_period": int((lateness_ns > 0.5e9 / rate_hz).sum()),
        "wall_s": round(wall, 3),
        "cpu_percent": round(100.0 * busy / wall, 1),
        "loadavg_1min_at_start": load0,
        "machine_load": machine_load(stat0, stat1),
        "lateness_us": pct(lateness_ns * 1e-3),
        "monitor_cycle_cost_us": pct(monitor_ns * 1e-3),
        "recorder_append_cost_us": pct(recorder_ns * 1e-3),
        "monitor_summary_line": monitor.summary_line(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="duration of each variant (s)")
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="loop rate (Hz)")
    ap.add_argument("--spin-us", type=float, default=200.0, help="spin before each deadline (us)")
    ap.add_argument("--cpu", type=int, default=None, help="pin the loop to this CPU in both variants")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma list of: plain, rt")
    ap.add_argument("--out", default=None, help="write the JSON result here")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)  # internal: run one variant
    args = ap.parse_args(argv)

    if args.child:
        res = run_variant(args.child, args.seconds, args.rate_hz, args.spin_us, args.cpu)
        print(json.dumps(res))
        return 0

    results = []
    for variant in args.variants.split(","):
        if variant not in VARIANTS:
            ap.error(f"unknown variant {variant!r}")
        cmd = [sys.executable, os.path.abspath(__file__), "--child", variant, "--seconds", str(args.seconds),
               "--rate-hz", str(args.rate_hz), "--spin-us", str(args.spin_us)]
        if args.cpu is not None:
            cmd += ["--cpu", str(args.cpu)]
        out = subprocess.run(cmd, capture_output=True, text=True, check=True)
        res = json.loads(out.stdout.strip().splitlines()[-1])
        results.append(res)
        lat = res["lateness_us"]
        print(f"{variant:6s} lateness us p50 {lat['p50']} p99 {lat['p99']} p99.9 {lat['p999']} "
              f"max {lat['max']}"
              f"  skipped {res['skipped_ticks']}  cpu {res['cpu_percent']}%  "
              f"monitor.cycle p50 {res['monitor_cycle_cost_us']['p50']} us  [{res['rt']}]  "
              f"load {res['loadavg_1min_at_start']:.2f} {res['machine_load']}")

    doc = {
        "bench": "loop_jitter",
        "host": platform.node(),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "cpus_online": os.cpu_count(),
        "seconds": args.seconds,
        "rate_hz": args.rate_hz,
        "spin_us": args.spin_us,
        "results": results,
    }
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(doc, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
