"""Does the machine stall periodically? A SCHED_FIFO sleeper on absolute deadlines (not a test).

One thread at SCHED_FIFO (root; SCHED_OTHER otherwise, said in the output) sleeps to a deadline every --period-us
for --seconds and records how late each wake-up is. For the wake-ups later than each threshold it gives their
count and how strongly their times line up with a period between 50 and 260 ms: the resultant length
|mean(exp(2 pi i t / P))| (1: every event at the same phase of P; ~1/sqrt(N): no alignment), its best P (a divisor
of a true period aligns as well: 50 ms for 100) and its value at 100 ms and 250 ms beside the chance level.
A process that nothing in this project shares: what it sees is the machine's (the hypervisor, interrupts, other
real-time processes), not the pair's. Its own 2 kHz wake-ups cost a few % of one CPU. bench/tailprobe/report.py
gives the same figure for the lost cycles of a probed pair.

    .venv/bin/python bench/stall_period.py --seconds 20 --out out/stall_period.json
    (two at once, one per CPU: --cpu 0 / --cpu 1; the same phase on both: the whole machine stalled; the
    per-CPU steal over the run is in "machine")
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import machine_counters  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hil_core.timing import periodicity  # noqa: E402  (one implementation: grind doctor's stall check uses it)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--period-us", type=float, default=500.0)
    ap.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority (the pair's loop threads: 80)")
    ap.add_argument("--cpu", type=int, default=None, help="pin the sleeper to this CPU")
    ap.add_argument("--out", help="write the result as JSON here")
    a = ap.parse_args()
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(a.priority))
        policy = f"SCHED_FIFO {a.priority}"
    except PermissionError:
        policy = "SCHED_OTHER (no permission for SCHED_FIFO)"
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})
    period_ns = int(a.period_us * 1e3)
    n = int(a.seconds * 1e9 / period_ns)
    late = np.zeros(n, dtype=np.int64)
    deadline = np.zeros(n, dtype=np.int64)
    load0 = os.getloadavg()
    counters = machine_counters.Leg().__enter__()
    t = time.monotonic_ns() + period_ns
    for i in range(n):
        d = t - time.monotonic_ns()
        if d > 0:
            time.sleep(d * 1e-9)
        late[i] = time.monotonic_ns() - t
        deadline[i] = t
        t += period_ns
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    counters.__exit__(None, None, None)
    out = {"bench": "stall_period", "policy": policy, "seconds": a.seconds, "period_us": a.period_us, "wakeups": n,
           "lateness_us": {k: round(float(np.percentile(late, p)) / 1e3, 1) for k, p in
                           (("p50", 50), ("p99", 99), ("p999", 99.9))} | {"max": round(float(late.max()) / 1e3, 1)},
           "cpu": a.cpu, "loadavg": [round(x, 2) for x in (*load0, *os.getloadavg())],
           "machine": {k: counters.result[k] for k in ("cpus", "steal_ms_per_s", "softirq_ms_per_s", "intr_per_s")}}
    for thr_us in (200, 500):
        out[f"late_over_{thr_us}us"] = periodicity(deadline[late > thr_us * 1e3] / 1e6)
    print(json.dumps(out, indent=1))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
