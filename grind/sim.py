"""Offline lockstep simulator: `grind sim CONFIG [--out DIR]`.

Deterministic: the plant integrates at its fixed sub-step under a zero-order-hold torque per control
period, and the controller's command takes effect `plant.command_delay_cycles` periods after the
sample it was computed from (1 = one cycle of delay, as on real hardware). Same config, same output.

The wire: over Zenoh the live pair carries float64 values, exactly what the simulator computes with. Over
CAN (transport.kind can) the state and the command cross as the DBC's scaled integers, so the simulator
passes them through the same codec (CanWire) and the controller clamps its torque as the live one does:
a live pair in lockstep (docs/lockstep.md) is then this simulation exactly, whichever the transport.
"""

from __future__ import annotations

import json
import math
import sys
import time
from itertools import chain
from pathlib import Path

import numpy as np

from controller.law import RobotState, make_law
from hil_core.arm import forward_kinematics
from hil_core.config import Config, resolved_dict
from hil_core.metrics import run_metrics
from plant_emulator.plant import PlantData, PlantModel, measure_force, step

COLUMNS = (
    "t", "pass_index", "q1", "q2", "qd1", "qd2", "x", "y", "s_mm", "Fn", "Ft", "Fn_peak", "Fn_measured", "kn",
    "tau1", "tau2", "tau_p1", "tau_p2", "tau_bar1", "tau_bar2", "tau_hat1", "tau_hat2", "error_normal_m",
    "surface_mm", "tool_height_mm",
)


class CanWire:
    """What the live pair's CAN codec makes of a state and a command (the DBC's scaling and ranges; the
    MAC changes no value and is left out). The plant's codec encodes the state and decodes the command,
    the controller's the reverse, with sequence numbers one per cycle as in a clean live run."""

    def __init__(self, cfg: Config):
        from protocol.can_codec import CanCodec

        layout = cfg.transport.can.layout
        self.plant, self.controller = CanCodec(layout), CanCodec(layout)
        self.plant_id, self.controller_id = cfg.transport.plant_sender_id, cfg.transport.controller_sender_id
        self.tau_max = min(cfg.nominal_arm().tau_max_Nm, cfg.transport.inbound.tau_max_Nm)

    @staticmethod
    def _through(frames, codec, sender_id: int):
        msg = None
        for f in frames:
            msg = codec.decode(f, data_sender_id=sender_id) or msg
        return msg

    def state(self, k: int, state: RobotState, pass_index: int) -> RobotState:
        from protocol.messages import JointState

        st = JointState(self.plant_id, k, int(round(state.t * 1e9)), 0, (state.q1, state.q2), (state.qd1, state.qd2),
                        (state.Fx, state.Fy), 0, pass_index)
        st = self._through(self.plant.encode(st), self.controller, self.plant_id)
        t = st.plant_time_ns * 1e-9  # as the live controller reads it
        return RobotState(t, st.q[0], st.q[1], st.qdot[0], st.qdot[1], st.force_N[0], st.force_N[1])

    def command(self, k: int, tau: tuple[float, float], kn: float) -> tuple[tuple[float, float], float]:
        from protocol.messages import CMD_KN_ACTIVE, TorqueCommand

        tm = self.tau_max
        tau = (min(max(tau[0], -tm), tm), min(max(tau[1], -tm), tm))
        cmd = TorqueCommand(self.controller_id, k, k, 0, 0, tau, kn, CMD_KN_ACTIVE if kn > 0.0 else 0)
        cmd = self._through(self.controller.encode(cmd), self.plant, self.controller_id)
        return cmd.tau, cmd.kn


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

    rows = []  # one tuple per cycle (a list append costs less than a numpy row assignment or array.extend)
    profiles = []
    pass_start_profile = data.workpiece.profile("before")
    status = "ok"
    # the live plant's delay line (plant_emulator.drive.CommandMailbox, plant clock): cycle k applies the
    # answer to state k - delay; before that one is due, the drive holds the answer to state 0. Every
    # state is answered in its own cycle here, so the mailbox reduces to a list indexed by cycle.
    commands = []
    wire = CanWire(cfg) if cfg.transport.kind == "can" else None
    nx, ny = model.frame.nx, model.frame.ny
    # what the loop calls, looked up once (module globals: bench/bench_sim.py times them by replacing them)
    plant_step, encoders, isfinite, hypot = step, data.encoders, math.isfinite, math.hypot
    desired = model.timeline.desired
    arm = model.arm
    total_s = model.timeline.total_s
    wall0 = time.perf_counter()
    last_report = wall0
    k_pass = 0

    for k in range(n_cycles):
        if data.pass_index != k_pass:
            profiles.append((pass_start_profile, data.workpiece.profile("before")))
            pass_start_profile = data.workpiece.profile("before")
            k_pass = data.pass_index
        fx, fy = measure_force(model, data)
        t_sample = data.t
        # the law's time as the live controller reads it off the wire (the plant's time in whole ns): the law's
        # windows (the touch-off's, the hand-over bleed's) then end on the same cycle offline and live
        state = RobotState(round(t_sample * 1e9) * 1e-9, *encoders(model), fx, fy)
        out = law(state if wire is None else wire.state(k, state, data.pass_index), Ts)
        tau_cmd, kn = (out.tau1, out.tau2), out.kn
        x, y = forward_kinematics(arm, data.q1, data.q2)
        fn_measured, error_normal_m = out.Fn, out.error_normal_m
        if wire is not None:
            tau_cmd, kn = wire.command(k, tau_cmd, kn)
            # the plant's records: the force as measured before the wire, the error of the true position
            xd, yd, _, _ = desired(t_sample)
            fn_measured, error_normal_m = fx * nx + fy * ny, (xd - x) * nx + (yd - y) * ny
        commands.append(tau_cmd)
        tau = commands[k - delay] if k >= delay else commands[0]
        fn_sample, ft_sample = data.Fn, data.Ft
        s_sample, hs_sample = data.s_mm, data.h_surface_mm
        plant_step(model, data, tau[0], tau[1])
        tau_p, tau_bar, tau_hat = out.tau_p, out.tau_bar, out.tau_hat
        rows.append((
            t_sample, data.pass_index, state.q1, state.q2, state.qd1, state.qd2, x, y, s_sample, fn_sample,
            ft_sample, data.fn_peak, fn_measured, kn, tau[0], tau[1], tau_p[0], tau_p[1], tau_bar[0],
            tau_bar[1], tau_hat[0], tau_hat[1], error_normal_m, hs_sample,
        ))
        if not (isfinite(data.q1) and isfinite(data.q2) and isfinite(data.qd1) and isfinite(data.qd2)):
            status = f"unstable: non-finite joint state at t={data.t:.4f} s"
            break
        if abs(out.error_normal_m) > runaway or hypot(x - out.x_d, y - out.y_d) > runaway:
            status = (f"unstable: tool {hypot(x - out.x_d, y - out.y_d) * 1e3:.1f} mm from the desired path "
                      f"at t={data.t:.4f} s (limit safety.runaway_position_error_m = {runaway} m)")
            break
        if progress and (k & 255) == 0:
            now = time.perf_counter()
            if now - last_report > 1.0:
                last_report = now
                print(f"sim: {data.t:.2f} / {total_s:.2f} s simulated "
                      f"({100.0 * k / n_cycles:.0f} %)", file=sys.stderr, flush=True)
    profiles.append((pass_start_profile, data.workpiece.profile("after")))
    touch_off = getattr(law, "touch_off", None)
    if touch_off is not None and touch_off.fault is not None and status == "ok":
        status = f"fault: {touch_off.fault}"

    # one pass over the floats (np.array of a list of tuples first works out the nesting: 1.4x the time)
    n_rows, n_cols = len(rows), len(COLUMNS) - 1
    rows = np.fromiter(chain.from_iterable(rows), dtype=np.float64, count=n_rows * n_cols).reshape(n_rows, n_cols)
    rec = {c: rows[:, i] for i, c in enumerate(COLUMNS[:-1])}
    # the tool's height over the true surface, from the true tool point: the same expression per element
    rec["tool_height_mm"] = model.part.height_mm(rec["x"], rec["y"])
    wall = time.perf_counter() - wall0
    rec["pass_index"] = rec["pass_index"].astype(int)
    metrics = run_metrics(cfg, rec, data.workpiece.s_mm, profiles)
    metrics.update(
        control_period_s=Ts,
        physics_rate_hz=cfg.plant.physics_rate_hz,
        command_delay_cycles=delay,
        sim_time_s=round(float(n_rows * Ts), 9),
        wall_time_s=round(wall, 3),
        realtime_factor=round(n_rows * Ts / wall, 2) if wall > 0 else None,
        status=status,
        calibration=law.calibration_summary(),
        plant_kernel=model.kernel_name,
        law_kernel=getattr(law, "kernel_name", "python"),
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
