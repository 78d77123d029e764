"""Offline lockstep simulator: `grind sim CONFIG [--out DIR]`.

Deterministic: the plant integrates at its fixed sub-step under a zero-order-hold torque per control
period, and the controller's command takes effect `plant.command_delay_cycles` periods after the
sample it was computed from (1 = one cycle of delay, as on real hardware). Same config, same output.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from controller.law import RobotState, make_law
from hil_core.config import Config, resolved_dict
from hil_core.metrics import run_metrics
from plant_emulator.drive import CommandMailbox
from plant_emulator.plant import PlantData, PlantModel, measure_force, step, tool_height_mm, tool_position

COLUMNS = (
    "t", "pass_index", "q1", "q2", "qd1", "qd2", "x", "y", "s_mm", "Fn", "Ft", "Fn_peak", "Fn_measured", "kn",
    "tau1", "tau2", "tau_p1", "tau_p2", "tau_bar1", "tau_bar2", "tau_hat1", "tau_hat2", "error_normal_m",
    "surface_mm", "tool_height_mm",
)


class SimResult:
    def __init__(self, cfg: Config, rec: dict, s_grid, initial, profiles, metrics: dict):
        self.cfg, self.rec, self.s_grid, self.initial, self.profiles, self.metrics = (
            cfg, rec, s_grid, initial, profiles, metrics)


def simulate(cfg: Config, progress: bool = False) -> SimResult:
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    law = make_law(cfg)
    Ts = cfg.control.period_s
    n_cycles = int(round(model.timeline.total_s / Ts))
    delay = cfg.plant.command_delay_cycles
    runaway = cfg.safety.runaway_position_error_m

    rows = []  # one tuple per cycle (a list append costs less than a numpy row assignment)
    profiles = []
    pass_start_profile = data.workpiece.profile("before")
    status = "ok"
    mailbox = CommandMailbox(delay)
    if model.kernel_note and progress:
        print(f"sim: {model.kernel_note}", file=sys.stderr, flush=True)
    wall0 = time.perf_counter()
    last_report = wall0
    k_pass = 0

    for k in range(n_cycles):
        if data.pass_index != k_pass:
            profiles.append((pass_start_profile, data.workpiece.profile("before")))
            pass_start_profile = data.workpiece.profile("before")
            k_pass = data.pass_index
        fx, fy = measure_force(model, data)
        state = RobotState(data.t, *data.encoders(model), fx, fy)
        out = law(state, Ts)
        # the live plant's delay line: cycle k applies the answer to state k - delay; before that one is
        # due, the drive holds the first command computed
        mailbox.post(k, (out.tau1, out.tau2), k)
        tau = mailbox.choose(k)[0]
        x, y = tool_position(model, data)
        t_sample = data.t
        fn_sample, ft_sample = data.Fn, data.Ft
        s_sample, hs_sample = data.s_mm, data.h_surface_mm
        step(model, data, tau[0], tau[1])
        rows.append((
            t_sample, data.pass_index, state.q1, state.q2, state.qd1, state.qd2, x, y, s_sample, fn_sample,
            ft_sample, data.fn_peak, out.Fn, out.kn, tau[0], tau[1], out.tau_p[0], out.tau_p[1], out.tau_bar[0],
            out.tau_bar[1], out.tau_hat[0], out.tau_hat[1], out.error_normal_m, hs_sample,
            tool_height_mm(model, x, y),
        ))
        if not (math.isfinite(data.q1) and math.isfinite(data.q2) and math.isfinite(data.qd1)
                and math.isfinite(data.qd2)):
            status = f"unstable: non-finite joint state at t={data.t:.4f} s"
            break
        if abs(out.error_normal_m) > runaway or math.hypot(x - out.x_d, y - out.y_d) > runaway:
            status = (f"unstable: tool {math.hypot(x - out.x_d, y - out.y_d) * 1e3:.1f} mm from the desired path "
                      f"at t={data.t:.4f} s (limit safety.runaway_position_error_m = {runaway} m)")
            break
        if progress and (k & 255) == 0:
            now = time.perf_counter()
            if now - last_report > 1.0:
                last_report = now
                print(f"sim: {data.t:.2f} / {model.timeline.total_s:.2f} s simulated "
                      f"({100.0 * k / n_cycles:.0f} %)", file=sys.stderr, flush=True)
    profiles.append((pass_start_profile, data.workpiece.profile("after")))

    rows = np.array(rows, dtype=np.float64).reshape(-1, len(COLUMNS))
    wall = time.perf_counter() - wall0
    rec = {c: rows[:, i] for i, c in enumerate(COLUMNS)}
    rec["pass_index"] = rec["pass_index"].astype(int)
    metrics = run_metrics(cfg, rec, data.workpiece.s_mm, profiles)
    metrics.update(
        control_period_s=Ts,
        physics_rate_hz=cfg.plant.physics_rate_hz,
        command_delay_cycles=delay,
        sim_time_s=round(float(len(rows) * Ts), 9),
        wall_time_s=round(wall, 3),
        realtime_factor=round(len(rows) * Ts / wall, 2) if wall > 0 else None,
        status=status,
        plant_kernel=model.kernel_name,
        config=resolved_dict(cfg),
    )
    return SimResult(cfg, rec, data.workpiece.s_mm, data.workpiece.initial, profiles, metrics)


def write_outputs(res: SimResult, out: Path, plots: bool = True) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(res.metrics, indent=2) + "\n")
    write_timeseries(out / "timeseries.csv", res.rec)
    if plots:
        from grind.plots import plot_run

        plot_run(res.cfg, res.rec, res.s_grid, res.initial, res.profiles, out / "plots.png")


def write_timeseries(path: Path, rec: dict) -> None:
    cols = [c for c in COLUMNS if c in rec]
    arr = np.column_stack([rec[c] for c in cols])
    # repr-exact floats keep the file byte-for-byte reproducible
    np.savetxt(path, arr, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")
