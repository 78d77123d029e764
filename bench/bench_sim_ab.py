"""`grind sim`'s speed, this tree against another one (the commit before a change), alternated in short child
processes so that the machine's load hits both alike.

    mkdir -p /tmp/old && git archive cb47840 | tar -x -C /tmp/old      # the tree to compare against
    .venv/bin/python bench/bench_sim_ab.py --base /tmp/old [--config configs/paper_case3_lump_1mm.yaml]
        [--rounds 6] [--repeat 3] [--cpu 1] [--set plant.kernel=compiled] [--out out/bench/sim_ab.json]

Per round: one child process per tree (base first), each runs the config once untimed (imports, the compiled
kernel's cache) and then `repeat` times timed around simulate(). Two real-time factors per run: simulated
seconds per wall second, and per CPU second of the process (time.process_time: on a shared machine the
wall time also counts the time the process waited for its CPU, the CPU time does not). Reported: per round
the medians of both trees and their ratio (this / base), and the ratio of the two best runs' CPU figures
(ratio_best_cpu: the runs the load disturbed least); over the rounds the median and range of the ratios.
`--set` applies to this tree only (the base may not know the key), `--base-set` to the base.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

CHILD = r"""
import json, os, sys, time
tree, config, repeat, sets = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:]
sys.path.insert(0, tree)
os.chdir(tree)
try:
    from hil_core.config_load import load_config
except ImportError:  # an older tree
    from grind.cli import load_with_overrides as load_config
from grind.sim import simulate
cfg = load_config(config, sets) if sets else load_config(config)
simulate(cfg)
wall, cpu = [], []
for _ in range(repeat):
    w0, c0 = time.perf_counter(), time.process_time()
    res = simulate(cfg)
    w, c = time.perf_counter() - w0, time.process_time() - c0
    wall.append(res.metrics["sim_time_s"] / w)
    cpu.append(res.metrics["sim_time_s"] / c)
print(json.dumps({"wall": wall, "cpu": cpu, "kernel": res.metrics.get("plant_kernel", "loop")}))
"""


def child(tree: Path, config: str, repeat: int, sets: list[str], cpu: int | None) -> dict:
    cmd = [sys.executable, "-c", CHILD, str(tree), config, str(repeat), *sets]
    pin = (lambda: os.sched_setaffinity(0, {cpu})) if cpu is not None else None
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, preexec_fn=pin)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True, help="the other tree (e.g. a `git archive` of the commit before)")
    ap.add_argument("--config", default="configs/paper_case3_lump_1mm.yaml", help="relative to each tree")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--cpu", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--base-set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    base = Path(a.base).resolve()
    rounds = []
    for _ in range(a.rounds):
        load0 = os.getloadavg()[0]
        b = child(base, a.config, a.repeat, a.base_set, a.cpu)
        t = child(REPO, a.config, a.repeat, a.set, a.cpu)
        r = {"load_1min": round(load0, 2), "kernel": t["kernel"]}
        for kind in ("wall", "cpu"):
            mb, mt = statistics.median(b[kind]), statistics.median(t[kind])
            r[f"base_{kind}"], r[f"this_{kind}"], r[f"ratio_{kind}"] = round(mb, 2), round(mt, 2), round(mt / mb, 2)
        # the best run of each (the one the machine's load disturbed least)
        r["ratio_best_cpu"] = round(max(t["cpu"]) / max(b["cpu"]), 2)
        rounds.append(r)
        print(json.dumps(r), file=sys.stderr, flush=True)
    summary = {}
    for kind in ("wall", "cpu", "best_cpu"):
        ratios = [r[f"ratio_{kind}"] for r in rounds]
        summary[f"ratio_{kind}_median"] = round(statistics.median(ratios), 2)
        summary[f"ratio_{kind}_range"] = [min(ratios), max(ratios)]
    out = {"base": str(base), "config": a.config, "set": a.set, "base_set": a.base_set, "repeat": a.repeat,
           "cpu": a.cpu, "nproc": os.cpu_count(), "rounds": rounds, "summary": summary}
    print(json.dumps(out, indent=2))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
