"""`grind sim --rerun save PATH | connect URL`: an offline run into Rerun, on the same entities, styles
and scene as the live processes (plant/... ground truth, controller/... what the law saw and did) and
the offline layout (hil_core.blueprint with live=False: no Timing or Deadline view, nothing is timed
offline), so an offline and a live recording open side by side in one viewer layout.

Offline there is no real-time loop to protect: the whole run is sent as columns after it finishes,
through the same RerunSink the live telemetry process uses (one timeline, plant_time).
"""

from __future__ import annotations

import math

import numpy as np

from hil_core.workpiece import AIR_MM

ARM_RATE_HZ = 50.0  # as the live plant logs its arm


def log_sim(res, rerun: list[str], default_path: str) -> str:
    """Send a SimResult to the sink named by `rerun` (as the daemons' --rerun); returns where it went."""
    from hil_core.blueprint import grind_blueprint, scene_params
    from hil_core.scenario import Timeline
    from hil_core.telemetry import APPLICATION_ID, new_recording_id
    from hil_core.telemetry.sender import RerunSink

    mode, rest = rerun[0], rerun[1:]
    sink = RerunSink(APPLICATION_ID, new_recording_id(), process="sim")
    bp = grind_blueprint(live=False)
    if mode == "save":
        where = rest[0] if rest else default_path
        sink.open_save(where, bp)
    else:
        where = rest[0] if rest else "rerun+http://127.0.0.1:9876/proxy"
        sink.open_connect(where, bp)
    cfg = res.cfg
    r = res.rec
    t = np.asarray(r["t"], dtype=np.float64)
    tl = Timeline.from_config(cfg)
    desired = np.array([tl.desired(float(ti))[:2] for ti in t]).reshape(-1, 2)
    plant = {
        "force/Fn": r["Fn"], "force/Ft": r["Ft"], "force/Fn_peak": r["Fn_peak"], "force/Fn_measured": r["Fn_measured"],
        "kn_applied": r["kn"], "tool/x": r["x"], "tool/y": r["y"], "s_mm": r["s_mm"], "surface_mm": r["surface_mm"],
    }
    controller = {
        "force/Fn_measured": r["Fn_measured"], "force/F_nmax": np.full_like(t, cfg.control.F_nmax_N),
        "kn": r["kn"], "error/normal_mm": r["error_normal_m"] * 1e3, "s_mm": r["s_mm"],
        "tool/desired_x": desired[:, 0], "tool/actual_x": r["x"], "tool/desired_y": desired[:, 1],
        "tool/actual_y": r["y"],
        "tau_p/0": r["tau_p1"], "tau_p/1": r["tau_p2"], "tau_bar/0": r["tau_bar1"], "tau_bar/1": r["tau_bar2"],
        "tau_hat/0": r["tau_hat1"], "tau_hat/1": r["tau_hat2"],
    }
    for channel, series in (("plant", plant), ("controller", controller)):
        names = list(series)
        sink.scalars(channel, names, t, np.column_stack([np.asarray(series[n], dtype=np.float64) for n in names]))

    sink.scene(scene_params(cfg))
    # the arm at the live plant's rate: base, elbow, tool point, the wheel behind the tool point along -n
    f = cfg.workpiece.surface.frame()
    l1 = cfg.arm.link_lengths_m[0]
    r_wheel = cfg.grinding.wheel_diameter_mm * 0.5e-3
    every = max(1, int(round(1.0 / (ARM_RATE_HZ * cfg.control.period_s))))
    for k in range(0, len(t), every):
        q1, x, y = float(r["q1"][k]), float(r["x"][k]), float(r["y"][k])
        joints = np.array([[0.0, 0.0], [l1 * math.cos(q1), l1 * math.sin(q1)], [x, y]])
        wheel = (np.array([x - f.nx * r_wheel, y - f.ny * r_wheel]), np.array([r_wheel, r_wheel]))
        sink.arm(float(t[k]), joints, wheel)
    # the part's profile (no air, every 10th sample as live): before static, after each pass at its end
    solid = np.nonzero(res.initial > AIR_MM + 1.0)[0]
    part = slice(int(solid[0]), int(solid[-1]) + 1, 10) if solid.size else slice(0, len(res.s_grid), 10)
    x_m = res.s_grid[part] * 1e-3
    sink.surface("before", None, x_m, res.initial[part])
    for k, (_, after) in enumerate(res.profiles):
        t_k = float(t[-1]) if k == len(res.profiles) - 1 else (k + 1) * cfg.pass_duration_s
        sink.surface("after", t_k, x_m, after[part])
    sink.close()
    return where
