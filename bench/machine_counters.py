"""What the machine did during one bench leg: /proc/stat and getrusage deltas (not a test).

Used by bench_rt_path.py so that a round whose pair lost a burst of cycles can be checked against what the
machine was doing meanwhile, leg by leg:

- per CPU, the hypervisor's steal, the hard and soft interrupt time (/proc/stat, in ms over the leg, and per
  second of the leg so that legs of different lengths compare), and the machine's interrupts and context
  switches (the `intr` and `ctxt` lines);
- the context switches of the bench process and of the leg's children (getrusage RUSAGE_SELF and
  RUSAGE_CHILDREN: the children a leg starts are waited for before it ends, so their counts are in the delta;
  voluntary = a wait, involuntary = preempted);
- the worst 100 ms window of steal and softirq over the leg (summed over the CPUs), from a sampler process
  started once per bench run (MachineSampler): a separate process, so that it takes no GIL from the bench's own
  legs (the floor leg's ping runs in the bench process). /proc/stat counts in USER_HZ ticks (10 ms here): a
  window's figure is a multiple of 10 ms, a burst shorter than a tick shows as one tick or none.

The irq column is 0 on a kernel built without IRQ time accounting (this VM): then only softirq and the
interrupt counts say anything about interrupts.

For a pair leg, MachineSampler.attribute() places each lost cycle in time (the plant's loop start, seen by
bench_live from its STATUS=, + k periods) and says how many fell in a 100 ms window with steal or next to one,
and how many of the burst windows (>= BURST_EVENTS lost cycles) had steal or more softirq than the leg's median.
"""

from __future__ import annotations

import bisect
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

CLK_TCK = os.sysconf("SC_CLK_TCK")
# /proc/stat's cpuN fields: user nice system idle iowait irq softirq steal guest guest_nice
_IRQ, _SOFTIRQ, _STEAL = 5, 6, 7
WINDOW_S = 0.1
BURST_EVENTS = 10  # a burst: this many lost cycles in one 100 ms window (5 % of them at 2 kHz)


def read_stat() -> dict:
    """Per CPU (irq, softirq, steal) in ticks, and the machine's intr and ctxt totals."""
    cpus, out = {}, {}
    for line in Path("/proc/stat").read_text().splitlines():
        name, *vals = line.split()
        if name.startswith("cpu") and name != "cpu":
            v = [int(x) for x in vals]
            cpus[name] = (v[_IRQ], v[_SOFTIRQ], v[_STEAL])
        elif name in ("intr", "ctxt"):
            out[name] = int(vals[0])
    out["cpus"] = cpus
    return out


def _rusage() -> tuple[int, int, int, int]:
    s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return s.ru_nvcsw, s.ru_nivcsw, c.ru_nvcsw, c.ru_nivcsw


class Leg:
    """with Leg() as leg: ... ; leg.result (after the block): the deltas over the block (see the module)."""

    def __enter__(self):
        self.t0 = time.monotonic()
        self.stat0, self.ru0 = read_stat(), _rusage()
        return self

    def __exit__(self, *exc):
        stat1, ru1, t1 = read_stat(), _rusage(), time.monotonic()
        self.t1 = t1
        wall = t1 - self.t0
        ms = 1e3 / CLK_TCK
        cpus = {}
        for name, (irq1, soft1, steal1) in stat1["cpus"].items():
            irq0, soft0, steal0 = self.stat0["cpus"].get(name, (irq1, soft1, steal1))
            cpus[name] = {"steal_ms": round((steal1 - steal0) * ms), "irq_ms": round((irq1 - irq0) * ms),
                          "softirq_ms": round((soft1 - soft0) * ms)}
        tot = {k: sum(c[k] for c in cpus.values()) for k in ("steal_ms", "irq_ms", "softirq_ms")}
        self.result = {
            "wall_s": round(wall, 2), "cpus": cpus,
            **{f"{k}_per_s": round(v / wall, 1) for k, v in tot.items()},
            "intr_per_s": round((stat1["intr"] - self.stat0["intr"]) / wall),
            "ctxt_per_s": round((stat1["ctxt"] - self.stat0["ctxt"]) / wall),
            "self_csw": {"voluntary": ru1[0] - self.ru0[0], "involuntary": ru1[1] - self.ru0[1]},
            "children_csw": {"voluntary": ru1[2] - self.ru0[2], "involuntary": ru1[3] - self.ru0[3]},
        }
        return False


SAMPLER_CODE = f"""
import sys, time
p = open('/proc/stat', 'rb')
out = open(sys.argv[1], 'w', buffering=1)
nxt = time.monotonic()
while True:
    p.seek(0)
    tot = [0, 0]
    for line in p.read().split(b'\\n'):
        if line.startswith(b'cpu') and not line.startswith(b'cpu '):
            v = line.split()
            tot[0] += int(v[{_SOFTIRQ + 1}]); tot[1] += int(v[{_STEAL + 1}])
    out.write(f'{{time.monotonic():.4f}} {{tot[0]}} {{tot[1]}}\\n')
    nxt += {WINDOW_S}
    time.sleep(max(0.0, nxt - time.monotonic()))
"""


class MachineSampler:
    """One process for the whole bench run that stamps the machine's summed softirq and steal ticks every
    100 ms into a file; worst(t0, t1): the largest 100 ms increase of each within a leg's span, in ms."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.proc = subprocess.Popen([sys.executable, "-c", SAMPLER_CODE, str(self.path)])

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait()

    def windows(self, t0: float, t1: float) -> list[tuple[float, float, float, float]]:
        """The sampler's windows within [t0, t1]: (start, end, softirq_ms, steal_ms), summed over the CPUs."""
        rows = []
        for line in self.path.read_text().splitlines():
            parts = line.split()
            if len(parts) == 3:
                t = float(parts[0])
                if t0 <= t <= t1:
                    rows.append((t, int(parts[1]), int(parts[2])))
        ms = 1e3 / CLK_TCK
        return [(a[0], b[0], (b[1] - a[1]) * ms, (b[2] - a[2]) * ms) for a, b in zip(rows, rows[1:], strict=False)]

    def worst(self, t0: float, t1: float) -> dict:
        w = self.windows(t0, t1)
        return {"windows": len(w), "worst_100ms_steal_ms": round(max((x[3] for x in w), default=0.0)),
                "worst_100ms_softirq_ms": round(max((x[2] for x in w), default=0.0)),
                "windows_with_steal": sum(1 for x in w if x[3] > 0)}

    def attribute(self, t0: float, t1: float, event_times: list[float]) -> dict:
        """Where the events (the pair's lost cycles, placed in time) fell among the windows of [t0, t1]: how many
        in a window with steal, or next to one (the events' placement is good to ~20 ms: the loop's start is
        seen by a 20 ms poll), the burst windows (>= BURST_EVENTS events) and how many of them had steal or
        softirq above the leg's median window."""
        w = self.windows(t0, t1)
        if not w:
            return {"windows": 0}
        counts = [0] * len(w)
        starts = [x[0] for x in w]
        for t in event_times:
            i = bisect.bisect_right(starts, t) - 1
            if 0 <= i < len(w) and t < w[i][1]:
                counts[i] += 1
        steal = [x[3] > 0 for x in w]
        near = [any(steal[max(0, i - 1):i + 2]) for i in range(len(w))]
        soft = sorted(x[2] for x in w)
        soft_median = soft[len(soft) // 2]
        bursts = [i for i, c in enumerate(counts) if c >= BURST_EVENTS]
        return {
            "windows": len(w), "windows_with_steal": sum(steal), "events": sum(counts),
            "events_in_steal_windows": sum(c for c, s in zip(counts, steal, strict=True) if s),
            "events_next_to_steal": sum(c for c, s in zip(counts, near, strict=True) if s),
            "burst_windows": len(bursts), "burst_windows_with_steal": sum(steal[i] for i in bursts),
            "burst_windows_next_to_steal": sum(near[i] for i in bursts),
            "burst_windows_softirq_over_median": sum(w[i][2] > soft_median for i in bursts),
            "events_in_bursts": sum(counts[i] for i in bursts),
            "burst_at_s": [round(w[i][0] - t0, 2) for i in bursts][:20],
        }
