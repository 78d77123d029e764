"""Offline simulator speed: simulated seconds per wall second, for the ideal and the industrial plant with the
pure-Python and the compiled physics kernel, in ONE run (default config: case 3).

    .venv/bin/python bench/bench_sim.py [--config configs/paper_case3_lump_1mm.yaml] [--repeat 5]
        [--plants ideal,industrial] [--kernels python,compiled] [--cpu N] [--out out/bench/sim.json]

Each leg (plant preset x kernel) is first run once untimed (the compiled kernel loaded from its disk cache,
the imports done), then the legs are run round-robin `repeat` times in this process (optionally pinned to
one CPU), so a change in the machine's load hits every leg alike. Wall time is measured around simulate()
(plant model included, plots and files excluded). Reported per leg: median and best real-time factor; and
the ratios of the medians: industrial / ideal per kernel, compiled / python per plant; and from one extra
run per leg with the plant's step and the control law timed per call, where a cycle's time goes (us).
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

import grind.sim  # noqa: E402
from grind.sim import simulate  # noqa: E402
from hil_core.config_load import load_config  # noqa: E402


def breakdown(cfg) -> dict:
    """One more run with the plant's step and the law timed per call (perf_counter around each): where a
    control period's wall time goes, us per cycle."""
    acc = {"plant_step_us": 0.0, "law_us": 0.0}
    real_step, real_make_law = grind.sim.step, grind.sim.make_law

    def timed_step(*a, **k):
        t0 = time.perf_counter()
        real_step(*a, **k)
        acc["plant_step_us"] += time.perf_counter() - t0

    def timed_make_law(c):
        law = real_make_law(c)

        def timed_law(state, Ts):
            t0 = time.perf_counter()
            out = law(state, Ts)
            acc["law_us"] += time.perf_counter() - t0
            return out
        return timed_law

    grind.sim.step, grind.sim.make_law = timed_step, timed_make_law
    try:
        t0 = time.perf_counter()
        res = simulate(cfg)
        wall = time.perf_counter() - t0
    finally:
        grind.sim.step, grind.sim.make_law = real_step, real_make_law
    n = len(res.rec["t"])
    out = {k: round(v / n * 1e6, 2) for k, v in acc.items()}
    out["cycle_us"] = round(wall / n * 1e6, 2)
    out["rest_us"] = round(out["cycle_us"] - out["plant_step_us"] - out["law_us"], 2)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/paper_case3_lump_1mm.yaml")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--plants", default="ideal,industrial")
    ap.add_argument("--kernels", default="python,compiled")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--cpu", type=int, default=None)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})
    legs = [(p, k) for p in a.plants.split(",") for k in a.kernels.split(",")]
    cfgs = {leg: load_config(a.config, [*a.set, f"plant.preset={leg[0]}", f"plant.kernel={leg[1]}"]) for leg in legs}
    used = {}
    for leg in cfgs:  # untimed: imports, the compiled kernel's cache
        used[leg] = simulate(load_config(a.config, [*a.set, f"plant.preset={leg[0]}", f"plant.kernel={leg[1]}",
                                                    "scenario.pass_duration_s=0.05"])).metrics["plant_kernel"]
    factors = {leg: [] for leg in legs}
    sim_time = {}
    for _ in range(a.repeat):
        for leg, cfg in cfgs.items():
            t0 = time.perf_counter()
            res = simulate(cfg)
            wall = time.perf_counter() - t0
            factors[leg].append(res.metrics["sim_time_s"] / wall)
            sim_time[leg] = res.metrics["sim_time_s"]
    med = {leg: statistics.median(f) for leg, f in factors.items()}
    split = {leg: breakdown(cfg) for leg, cfg in cfgs.items()}
    r = {
        "config": a.config, "set": a.set, "physics_rate_hz": next(iter(cfgs.values())).plant.physics_rate_hz,
        "repeat": a.repeat, "cpu": a.cpu, "python": platform.python_version(), "machine": platform.machine(),
        "nproc": os.cpu_count(),
        "legs": {f"{p}/{k}": {"kernel_used": used[(p, k)], "sim_time_s": sim_time[(p, k)],
                              "realtime_factor_median": round(med[(p, k)], 2),
                              "realtime_factor_best": round(max(factors[(p, k)]), 2),
                              "per_cycle_us": split[(p, k)]} for p, k in legs},
        "ratios": {},
    }
    plants, kernels = a.plants.split(","), a.kernels.split(",")
    if "ideal" in plants and "industrial" in plants:
        for k in kernels:
            r["ratios"][f"industrial/ideal {k}"] = round(med[("industrial", k)] / med[("ideal", k)], 3)
    if "python" in kernels and "compiled" in kernels:
        for p in plants:
            r["ratios"][f"compiled/python {p}"] = round(med[(p, "compiled")] / med[(p, "python")], 2)
        if "ideal" in plants:
            for p in plants:
                r["ratios"][f"{p}/compiled vs ideal/python"] = round(med[(p, "compiled")] / med[("ideal", "python")], 2)
    print(json.dumps(r, indent=2))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(r, indent=2) + "\n")


if __name__ == "__main__":
    main()
