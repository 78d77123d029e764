"""Where one control period of `grind sim` goes: grind/sim.py's loop, copied here with a timer between its
parts, and the fixed costs of a simulate() call around it (us per cycle, best of `repeat` runs).

    .venv/bin/python bench/bench_sim_cycle.py [--config configs/paper_case3_lump_1mm.yaml] [--repeat 7]
        [--set KEY=VALUE] [--cpu N] [--profile] [--out out/bench/sim_cycle.json]

Parts of a cycle: `sense` (the plant's force reading and encoders, the RobotState), `law` (the control law's
call), `true_tool` (the true tool point, the law's outputs read), `delay` (the command's delay line), `step`
(the plant's step: its Python wrapper and the physics kernel), `record` (the row's tuple), `checks` (the
stop conditions). The timer's own cost (a perf_counter_ns pair, measured here) is taken off each part. The
copy's records are checked against simulate()'s (the same values, or the bench says so and stops), so it
times the loop as it stands; the CAN wire (transport.kind can) is not copied. `--profile`: cProfile's
top functions of one simulate() as well.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import os
import pstats
import sys
import time
from itertools import chain
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.law import RobotState, make_law  # noqa: E402
from grind.sim import simulate  # noqa: E402
from hil_core.arm import forward_kinematics  # noqa: E402
from hil_core.config_load import load_config  # noqa: E402
from hil_core.metrics import run_metrics  # noqa: E402
from plant_emulator.plant import PlantData, PlantModel, measure_force, step  # noqa: E402

PARTS = ("sense", "law", "true_tool", "delay", "step", "record", "checks")


def timed_loop(cfg):
    """grind/sim.py's loop (wire off, no progress line) with perf_counter_ns between its parts: (ns per part
    summed over the run, the rows)."""
    pc = time.perf_counter_ns
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    law = make_law(cfg)
    Ts = cfg.control.period_s
    n_cycles = int(round(model.timeline.total_s / Ts))
    delay = cfg.plant.command_delay_cycles
    runaway = cfg.safety.runaway_position_error_m
    rows, commands, acc = [], [], [0] * len(PARTS)
    encoders, arm, isfinite, hypot = data.encoders, model.arm, math.isfinite, math.hypot
    for k in range(n_cycles):
        t0 = pc()
        fx, fy = measure_force(model, data)
        t_sample = data.t
        state = RobotState(t_sample, *encoders(model), fx, fy)
        t1 = pc()
        out = law(state, Ts)
        t2 = pc()
        tau_cmd, kn = (out.tau1, out.tau2), out.kn
        x, y = forward_kinematics(arm, data.q1, data.q2)
        fn_measured, error_normal_m = out.Fn, out.error_normal_m
        t3 = pc()
        commands.append(tau_cmd)
        tau = commands[k - delay] if k >= delay else commands[0]
        fn_sample, ft_sample = data.Fn, data.Ft
        s_sample, hs_sample = data.s_mm, data.h_surface_mm
        t4 = pc()
        step(model, data, tau[0], tau[1])
        t5 = pc()
        tau_p, tau_bar, tau_hat = out.tau_p, out.tau_bar, out.tau_hat
        rows.append((
            t_sample, data.pass_index, state.q1, state.q2, state.qd1, state.qd2, x, y, s_sample, fn_sample,
            ft_sample, data.fn_peak, fn_measured, kn, tau[0], tau[1], tau_p[0], tau_p[1], tau_bar[0],
            tau_bar[1], tau_hat[0], tau_hat[1], error_normal_m, hs_sample,
        ))
        t6 = pc()
        stop = not (isfinite(data.q1) and isfinite(data.q2) and isfinite(data.qd1) and isfinite(data.qd2))
        stop = stop or abs(out.error_normal_m) > runaway or hypot(x - out.x_d, y - out.y_d) > runaway
        t7 = pc()
        for i, (a, b) in enumerate(((t0, t1), (t1, t2), (t2, t3), (t3, t4), (t4, t5), (t5, t6), (t6, t7))):
            acc[i] += b - a
        if stop:
            break
    return acc, rows


def best_ms(fn, repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/paper_case3_lump_1mm.yaml")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--cpu", type=int, default=None)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    if a.cpu is not None:
        os.sched_setaffinity(0, {a.cpu})
    cfg = load_config(a.config, a.set) if a.set else load_config(a.config)
    if cfg.transport.kind == "can":
        raise SystemExit("bench_sim_cycle: the CAN wire is not copied here (transport.kind can)")
    load0 = os.getloadavg()[0]
    ref = simulate(cfg)  # also the imports and the compiled kernels' first calls
    acc, rows = timed_loop(cfg)
    got = np.array(rows, dtype=np.float64)
    for i, c in enumerate(("t", "pass_index", "q1", "q2", "qd1", "qd2", "x", "y", "s_mm", "Fn")):
        if not np.array_equal(got[:, i], ref.rec[c]):
            raise SystemExit(f"bench_sim_cycle: the copied loop's {c} differs from grind/sim.py's: update the copy")
    n = len(rows)
    ov = min(-(time.perf_counter_ns() - time.perf_counter_ns()) for _ in range(20000))  # a timer pair, ns
    runs = [timed_loop(cfg)[0] for _ in range(a.repeat)]
    parts = {p: round(max(min(r[i] for r in runs) / n - ov, 0.0) / 1e3, 3) for i, p in enumerate(PARTS)}
    total_ms = best_ms(lambda: simulate(cfg), a.repeat)
    m = PlantModel.from_config(cfg)
    fixed = {
        "PlantModel.from_config": best_ms(lambda: PlantModel.from_config(cfg), a.repeat),
        "PlantData": best_ms(lambda: PlantData(m, cfg), a.repeat),
        "make_law": best_ms(lambda: make_law(cfg), a.repeat),
        "run_metrics": best_ms(lambda: run_metrics(cfg, ref.rec, ref.s_grid, ref.profiles), a.repeat),
        "records_to_array": best_ms(lambda: np.fromiter(chain.from_iterable(rows), np.float64), a.repeat),
    }
    out = {"config": a.config, "set": a.set, "cycles": n, "repeat": a.repeat, "cpu": a.cpu,
           "load_1min": round(load0, 2),
           "timer_pair_ns": ov, "cycle_parts_us": parts, "cycle_parts_sum_us": round(sum(parts.values()), 3),
           "simulate_us_per_cycle": round(total_ms * 1e3 / n, 3),
           "fixed_ms": {k: round(v, 3) for k, v in fixed.items()},
           "law_kernel": getattr(make_law(cfg), "kernel_name", None), "plant_kernel": ref.metrics["plant_kernel"]}
    if a.profile:
        pr = cProfile.Profile()
        pr.enable()
        simulate(cfg)
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats("tottime").print_stats(15)
        out["profile_top"] = [line for line in s.getvalue().splitlines() if line.strip()][-16:]
    print(json.dumps(out, indent=2))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
