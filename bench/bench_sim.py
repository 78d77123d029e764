"""Offline simulator speed: simulated seconds per wall second for a config (default: case 3).

    .venv/bin/python bench/bench_sim.py [--config configs/paper_case3_lump_1mm.yaml] [--repeat 5]
        [--cpu N] [--out out/bench/sim.json]

Runs the lockstep simulation `repeat` times in this process (optionally pinned to one CPU) and reports
the median and best real-time factor (wall time measured around simulate(), plots and files excluded).
"""

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from grind.sim import simulate  # noqa: E402
from hil_core.config_load import load_config  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/paper_case3_lump_1mm.yaml")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--cpu", type=int, default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})
    cfg = load_config(a.config)
    factors = []
    for _ in range(a.repeat):
        t0 = time.perf_counter()
        res = simulate(cfg)
        wall = time.perf_counter() - t0
        factors.append(res.metrics["sim_time_s"] / wall)
    r = {
        "config": a.config, "physics_rate_hz": cfg.plant.physics_rate_hz, "control_rate_hz": 1 / cfg.control.period_s,
        "sim_time_s": res.metrics["sim_time_s"], "repeat": a.repeat, "cpu": a.cpu,
        "realtime_factor_median": round(statistics.median(factors), 2), "realtime_factor_best": round(max(factors), 2),
        "python": platform.python_version(), "machine": platform.machine(),
    }
    print(json.dumps(r, indent=2))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(r, indent=2) + "\n")


if __name__ == "__main__":
    main()
