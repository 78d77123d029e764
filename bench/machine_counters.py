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
"""

from __future__ import annotations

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

    def worst(self, t0: float, t1: float) -> dict:
        rows = []
        for line in self.path.read_text().splitlines():
            parts = line.split()
            if len(parts) == 3:
                t = float(parts[0])
                if t0 <= t <= t1:
                    rows.append((t, int(parts[1]), int(parts[2])))
        ms = 1e3 / CLK_TCK
        soft = [(b[1] - a[1]) * ms for a, b in zip(rows, rows[1:], strict=False)]
        steal = [(b[2] - a[2]) * ms for a, b in zip(rows, rows[1:], strict=False)]
        return {"windows": len(soft), "worst_100ms_steal_ms": round(max(steal, default=0.0)),
                "worst_100ms_softirq_ms": round(max(soft, default=0.0)),
                "windows_with_steal": sum(1 for x in steal if x > 0)}
