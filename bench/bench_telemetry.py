"""Cost of the controller's per-cycle telemetry calls, telemetry off vs save.

Each cycle makes the log() calls a controller makes (15 scalars) in one of two layouts:
  split : 8 calls, one per channel (controller/force, controller/tau_p, ..., controller/timing)
  single: 1 call on channel "controller" with 15 keys ("force/Fn_measured", "tau_p/0", ...)
The loop runs at --rate-hz (sleep to an absolute deadline; 0 = back-to-back) so the background
sender competes for the GIL as it would in the daemon; the wake-up lateness of the loop is reported
too, since a sender holding the GIL shows up there rather than in the call cost.

    python bench/bench_telemetry.py --cycles 10000 --rate-hz 1000 --out bench_telemetry.json
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil_core.telemetry import Telemetry, TelemetryConfig  # noqa: E402


def percentiles_us(ns: np.ndarray) -> dict[str, float]:
    us = ns / 1e3
    return {
        "p50": round(float(np.percentile(us, 50)), 2),
        "p99": round(float(np.percentile(us, 99)), 2),
        "p99.9": round(float(np.percentile(us, 99.9)), 2),
        "max": round(float(us.max()), 2),
        "mean": round(float(us.mean()), 3),
    }


def make_cycle(tel: Telemetry, layout: str):
    log = tel.log
    if layout == "split":
        def cycle(t: float, i: int) -> None:
            x = 1e-3 * i
            log("controller/force", t, {"Fn_measured": 60.0 + x, "F_nmax": 150.0})
            log("controller", t, {"kn": 1.0 + x})
            log("controller/error", t, {"normal_mm": 0.01 * x})
            log("controller/tool", t, {"desired_x": x, "actual_x": x + 1e-4})
            log("controller/tau_p", t, (x, -x))
            log("controller/tau_bar", t, (2 * x, -2 * x))
            log("controller/tau_hat", t, (3 * x, -3 * x))
            log("controller/timing", t, {"compute_us": 40.0, "lateness_us": 5.0, "state_age_us": 90.0})
    else:
        def cycle(t: float, i: int) -> None:
            x = 1e-3 * i
            log("controller", t, {
                "force/Fn_measured": 60.0 + x, "force/F_nmax": 150.0, "kn": 1.0 + x,
                "error/normal_mm": 0.01 * x, "tool/desired_x": x, "tool/actual_x": x + 1e-4,
                "tau_p/0": x, "tau_p/1": -x, "tau_bar/0": 2 * x, "tau_bar/1": -2 * x,
                "tau_hat/0": 3 * x, "tau_hat/1": -3 * x,
                "timing/compute_us": 40.0, "timing/lateness_us": 5.0, "timing/state_age_us": 90.0,
            })
    return cycle


def run(sink: str, layout: str, cycles: int, rate_hz: float, queue_cycles: int, out_dir: Path) -> dict:
    cfg = TelemetryConfig(sink=sink, path=str(out_dir / f"bench_{sink}_{layout}_{{process}}.rrd"),
                          recording_id=f"bench-{sink}-{layout}", queue_cycles=queue_cycles)
    tel = Telemetry(cfg, "controller")
    if sink != "off":
        tel.wait_ready(30.0)
    cycle = make_cycle(tel, layout)
    cost_ns = np.zeros(cycles, dtype=np.int64)
    late_ns = np.zeros(cycles, dtype=np.int64)
    period_ns = int(1e9 / rate_hz) if rate_hz > 0 else 0
    perf = time.perf_counter_ns
    gc.collect()
    gc.freeze()  # as the daemon's loop would: keep collector pauses out of the figures
    gc.disable()
    overruns = 0
    cpu0 = time.process_time()
    t_start = time.monotonic_ns()
    deadline = t_start
    try:
        for i in range(cycles):
            if period_ns:
                deadline += period_ns
                delay = deadline - time.monotonic_ns()
                if delay > 0:
                    time.sleep(delay / 1e9)
                now = time.monotonic_ns()
                late_ns[i] = now - deadline
                if now - deadline > period_ns:
                    overruns += 1
                    deadline = now  # skip missed periods rather than running a burst to catch up
            t0 = perf()
            cycle(i * 1e-3, i)
            cost_ns[i] = perf() - t0
    finally:
        gc.enable()
        gc.unfreeze()
    wall_s = (time.monotonic_ns() - t_start) / 1e9
    cpu_percent = 100.0 * (time.process_time() - cpu0) / wall_s
    t0 = time.monotonic()
    tel.close()
    close_s = time.monotonic() - t0
    stats = tel.stats()
    result = {
        "sink": sink, "layout": layout, "cycles": cycles, "rate_hz": rate_hz, "wall_s": round(wall_s, 2),
        "cycle_cost_us": percentiles_us(cost_ns),
        "rows_sent": stats.total_rows_sent, "drops": stats.total_drops, "sink_errors": stats.sink_errors,
        "close_s": round(close_s, 3), "process_cpu_percent": round(cpu_percent, 1),
    }
    if period_ns:
        result["wake_lateness_us"] = percentiles_us(late_ns)
        result["overruns"] = overruns
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=10_000)
    ap.add_argument("--rate-hz", type=float, default=1000.0, help="0 = back-to-back")
    ap.add_argument("--queue-cycles", type=int, default=4096, help="TelemetryConfig.queue_cycles")
    ap.add_argument("--sinks", default="off,save")
    ap.add_argument("--layouts", default="split,single")
    ap.add_argument("--cpu", type=int, default=None, help="pin the process to this CPU (default: unpinned)")
    ap.add_argument("--switch-interval-s", type=float, default=None,
                    help="sys.setswitchinterval (GIL hand-over period; CPython default 0.005)")
    ap.add_argument("--out", type=Path, default=None, help="write JSON here")
    args = ap.parse_args()
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    if args.switch_interval_s is not None:
        sys.setswitchinterval(args.switch_interval_s)
    with tempfile.TemporaryDirectory(prefix="bench_telemetry_") as tmp:
        results = [run(sink, layout, args.cycles, args.rate_hz, args.queue_cycles, Path(tmp))
                   for layout in args.layouts.split(",") for sink in args.sinks.split(",")]
    report = {
        "bench": "telemetry",
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "affinity": sorted(os.sched_getaffinity(0)), "kernel": platform.release(),
                    "switch_interval_s": sys.getswitchinterval()},
        "results": results,
    }
    text = json.dumps(report, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
