"""`grind sim --rerun save PATH | connect URL`: an offline run into Rerun, on the same entities and the
same blueprint as the live processes (plant/... ground truth, controller/... what the law saw and did),
so an offline and a live recording open side by side in one viewer layout.

Offline there is no real-time loop to protect: the whole run is sent as columns after it finishes.
"""

from __future__ import annotations

import numpy as np

from hil_core.workpiece import AIR_MM


def log_sim(res, rerun: list[str], default_path: str) -> str:
    """Send a SimResult to the sink named by `rerun` (as the daemons' --rerun); returns where it went."""
    import rerun as rr

    from hil_core.blueprint import grind_blueprint
    from hil_core.telemetry import APPLICATION_ID, TIMELINE, new_recording_id

    mode, rest = rerun[0], rerun[1:]
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=new_recording_id())
    bp = grind_blueprint()
    if mode == "save":
        where = rest[0] if rest else default_path
        rec.save(where, default_blueprint=bp)
    else:
        where = rest[0] if rest else "rerun+http://127.0.0.1:9876/proxy"
        rec.connect_grpc(where, default_blueprint=bp)
    r = res.rec
    t = np.asarray(r["t"], dtype=np.float64)
    F_nmax = res.cfg.control.F_nmax_N
    series = {
        "plant/force/Fn": r["Fn"], "plant/force/Ft": r["Ft"], "plant/force/Fn_peak": r["Fn_peak"],
        "plant/tool/x": r["x"], "plant/tool/y": r["y"], "plant/s_mm": r["s_mm"], "plant/surface_mm": r["surface_mm"],
        "controller/force/Fn_measured": r["Fn_measured"], "controller/force/F_nmax": np.full_like(t, F_nmax),
        "controller/kn": r["kn"], "controller/error/normal_mm": r["error_normal_m"] * 1e3,
        "controller/tool/actual_x": r["x"],
        "controller/tau_p/0": r["tau_p1"], "controller/tau_p/1": r["tau_p2"],
        "controller/tau_bar/0": r["tau_bar1"], "controller/tau_bar/1": r["tau_bar2"],
        "controller/tau_hat/0": r["tau_hat1"], "controller/tau_hat/1": r["tau_hat2"],
    }
    index = [rr.TimeColumn(TIMELINE, duration=t)]
    for path, v in series.items():
        rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=np.asarray(v, dtype=np.float64)))
    solid = res.initial > AIR_MM + 1.0
    s_mm = res.s_grid[solid]
    rec.log("plant/surface/before", rr.LineStrips2D([np.stack([s_mm, -res.initial[solid]], axis=1)], radii=-1.0),
            static=True)
    for k, (_, after) in enumerate(res.profiles):
        rec.set_time(TIMELINE, duration=float(t[-1]) if k == len(res.profiles) - 1 else
                     (k + 1) * res.cfg.pass_duration_s)
        rec.log("plant/surface/after", rr.LineStrips2D([np.stack([s_mm, -after[solid]], axis=1)], radii=-1.0))
    rec.flush()
    rec.disconnect()
    return where
