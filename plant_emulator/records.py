"""What the live plant records of a session, and writes: the per-cycle table, the flight recorder, the
telemetry of each cycle (and its cost), the workpiece profiles per pass, plant_metrics.json and the CSVs.

Outputs in the run directory: plant_metrics.json (hil_core.metrics.run_metrics of the TRUE records and
the real workpiece profiles, timing, transport counters, status), plant_timeseries.csv, plant_profile.csv
and, on a trip, flight_recorder_plant.csv (last 2 s).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hil_core.config import Config
from hil_core.flight_recorder import FlightRecorder
from hil_core.metrics import run_metrics
from hil_core.node import csv_formats, write_json_atomic
from hil_core.telemetry import telemetry_report
from plant_emulator.plant import PlantData, PlantModel, tool_height_mm, tool_position
from plant_emulator.torque import Applied

TIMESERIES_COLUMNS = (
    "t", "pass_index", "q1", "q2", "qd1", "qd2", "x", "y", "s_mm", "Fn", "Ft", "Fn_peak", "Fn_measured", "kn",
    "tau1", "tau2", "error_normal_m", "surface_mm", "tool_height_mm", "cmd_state_seq", "flags", "rtt_us",
    "lateness_us",
)
RECORDER_COLUMNS = (
    "t_s", "seq", "q1", "q2", "qd1", "qd2", "Fn", "Ft", "Fx_measured", "Fy_measured", "tau1", "tau2",
    "cmd_state_seq", "cmd_kn", "cmd_flags", "flags", "lateness_us",
)
RTT_COL = TIMESERIES_COLUMNS.index("rtt_us")


class Sample(NamedTuple):
    """The plant's state as sent in cycle k (before its physics step: the joints as the encoders read them,
    the true tool point) and the sensor's report of it."""

    t: float
    Fn: float
    Ft: float
    s_mm: float
    surface_mm: float
    q1: float
    q2: float
    qd1: float
    qd2: float
    x: float
    y: float
    fx: float
    fy: float

    @classmethod
    def of(cls, model: PlantModel, data: PlantData, fx: float, fy: float) -> Sample:
        x, y = tool_position(model, data)
        return cls(data.t, data.Fn, data.Ft, data.s_mm, data.h_surface_mm, *data.encoders(model), x, y, fx, fy)


class PlantRecords:
    """One session's records (plant.serve resets them for the next controller). Telemetry is optional
    (None: nothing logged, no cost array)."""

    def __init__(self, cfg: Config, model: PlantModel, n_cycles: int, telemetry=None):
        self.cfg, self.model, self.tel = cfg, model, telemetry
        Ts = cfg.control.period_s
        self.rows = np.full((n_cycles, len(TIMESERIES_COLUMNS)), np.nan)
        # per-cycle cost of the telemetry calls (ns), reported in plant_metrics.json["telemetry"]
        self.tel_ns = np.zeros(n_cycles if telemetry is not None else 0, dtype=np.int64)
        self.recorder_cycles = int(2.5 / Ts) + 10
        # telemetry geometry: arm 50 Hz, cut profile 10 Hz (the scalars go out every cycle)
        self.surface_every = max(1, int(round(0.1 / Ts)))
        self.arm_every = max(1, int(round(0.02 / Ts)))
        self.r_wheel = cfg.grinding.wheel_diameter_mm * 0.5e-3
        self.part: tuple[slice, np.ndarray] | None = None
        self.pass_start_profile: np.ndarray | None = None
        self.k_pass = 0
        self.reset()

    def reset(self) -> None:
        """A new session: empty table, recorder and telemetry costs, no profiles yet."""
        self.recorder = FlightRecorder(RECORDER_COLUMNS, capacity_cycles=self.recorder_cycles)
        self.rows.fill(np.nan)
        self.n_rows = 0
        self.tel_ns.fill(0)
        self.profiles: list[tuple[np.ndarray, np.ndarray]] = []

    # ---- the workpiece, pass by pass ----------------------------------------------------------------
    def begin_passes(self, data: PlantData) -> None:
        self.pass_start_profile = data.workpiece.profile("before")
        self.k_pass = 0

    def track_pass(self, data: PlantData) -> None:
        """A new pass began: the profile before and after the one that ended."""
        if data.pass_index != self.k_pass:
            wp = data.workpiece
            self.profiles.append((self.pass_start_profile, wp.profile("before")))
            self.pass_start_profile = wp.profile("before")
            self.k_pass = data.pass_index

    def end_passes(self, data: PlantData) -> None:
        self.profiles.append((self.pass_start_profile, data.workpiece.profile("after")))

    def session_profiles(self, data: PlantData) -> list[tuple[np.ndarray, np.ndarray]]:
        wp = data.workpiece
        return self.profiles or [(wp.profile("before"), wp.profile("after"))]

    # ---- one cycle --------------------------------------------------------------------------------------
    def record(self, k: int, s: Sample, data: PlantData, a: Applied, seq: int, rtt: float,
               lateness_us: float) -> None:
        """Cycle k's row (the state as sent, the physics after its step) and its flight recorder line."""
        model = self.model
        nx, ny = model.frame.nx, model.frame.ny
        xd, yd, _, _ = model.timeline.desired(s.t)
        self.rows[k] = (
            s.t, data.pass_index, s.q1, s.q2, s.qd1, s.qd2, s.x, s.y, s.s_mm, s.Fn, s.Ft, data.fn_peak,
            s.fx * nx + s.fy * ny, a.kn, data.tau1, data.tau2, (xd - s.x) * nx + (yd - s.y) * ny, s.surface_mm,
            tool_height_mm(model, s.x, s.y), a.cmd_seq, a.flags, rtt, lateness_us,
        )
        self.n_rows = k + 1
        self.recorder.append((s.t, seq, s.q1, s.q2, s.qd1, s.qd2, s.Fn, s.Ft, s.fx, s.fy, data.tau1, data.tau2,
                              a.cmd_seq, a.kn, a.cmd_flags, a.flags, lateness_us))

    def set_rtt(self, k: int, rtt_us: float) -> None:
        self.rows[k, RTT_COL] = rtt_us

    def log_cycle(self, k: int, s: Sample, data: PlantData, kn: float, compute_us: float, lateness_us: float,
                  mon) -> None:
        """Cycle k's telemetry (when a sink is set), its cost in tel_ns (wall time: what it costs the loop)."""
        tel = self.tel
        if tel is None:
            return
        nx, ny = self.model.frame.nx, self.model.frame.ny
        t_tel = time.perf_counter_ns()
        tel.log("plant", s.t, {
            "force/Fn": s.Fn, "force/Ft": s.Ft, "force/Fn_peak": data.fn_peak,
            "force/Fn_measured": s.fx * nx + s.fy * ny, "kn_applied": kn, "s_mm": s.s_mm, "surface_mm": s.surface_mm,
            "tool/x": s.x, "tool/y": s.y, "timing/compute_us": compute_us, "timing/lateness_us": lateness_us,
            # the deadline monitor as of the last closed cycle, beside controller/deadline/*
            "deadline/misses": mon.misses, "deadline/consecutive_misses": mon.consecutive_misses,
            "deadline/success_rate": mon.success_rate,
        })
        self._log_geometry(k, s, data)
        self.tel_ns[k] = time.perf_counter_ns() - t_tel

    def _log_geometry(self, k: int, s: Sample, data: PlantData) -> None:
        """Telemetry at low rate: the arm at 50 Hz (base, elbow, tool point; the wheel touches the part at the
        tool point, its centre stands back from it along -n), the cut profile at 10 Hz."""
        x, y = s.x, s.y
        if k % self.arm_every == 0:
            nx, ny, r, l1 = self.model.frame.nx, self.model.frame.ny, self.r_wheel, self.model.arm.l1
            self.tel.log_arm(s.t, ((0.0, 0.0), (l1 * math.cos(s.q1), l1 * math.sin(s.q1)), (x, y)),
                             (x - nx * r, y - ny * r), r)
        if k % self.surface_every == 0:
            part, part_x_m = self.part_profile_slice(data)
            self.tel.log_surface("after", part_x_m, data.workpiece.after[part], s.t)

    def part_profile_slice(self, data: PlantData) -> tuple[slice, np.ndarray]:
        """Profile samples on the part only (the air around it sits at AIR_MM = -1 m and would squash the
        plot), every 10th: (slice into the workpiece arrays, their s in m). The same for every session."""
        if self.part is None:
            wp = data.workpiece
            inside = np.nonzero((wp.s_mm >= 0.0) & (wp.s_mm <= self.cfg.workpiece.length_mm))[0]
            part = slice(int(inside[0]), int(inside[-1]) + 1, 10) if len(inside) else slice(0, len(wp.s_mm), 10)
            self.part = part, wp.s_mm[part] * 1e-3
        return self.part

    def log_static_telemetry(self, data: PlantData) -> None:
        if self.tel is None:
            return
        wp = data.workpiece
        part, x_m = self.part_profile_slice(data)
        self.tel.log_surface("before", x_m, wp.initial[part], None)
        # series colours as in hil_core/blueprint.py, but static on the data: they hold in any layout
        self.tel.log_series_style("plant/force/Fn", (150, 150, 150), "Fn (plant, true)")
        self.tel.log_series_style("plant/force/Fn_peak", (110, 110, 110), "Fn peak (plant, true)")

    # ---- outputs ----------------------------------------------------------------------------------------
    def metrics(self, data: PlantData, figures: dict, session: int, node: dict) -> dict:
        """run_metrics of the true records and the real profiles, the run's figures (Node.run_figures), the
        true force maxima, the node's own keys (`node`, in their order), the telemetry report."""
        rows = self.rows[: self.n_rows]
        rec = {c: rows[:, i] for i, c in enumerate(TIMESERIES_COLUMNS)}
        rec["pass_index"] = rec["pass_index"].astype(int)
        m = run_metrics(self.cfg, rec, data.workpiece.s_mm, self.session_profiles(data))
        fn = rec["Fn"]
        m.update(**figures, session=session,
                 fn_true_max_N=float(np.nanmax(fn)) if len(fn) else None,
                 fn_peak_true_max_N=float(np.nanmax(rec["Fn_peak"])) if len(fn) else None,
                 **node, telemetry=telemetry_report(self.tel, self.tel_ns[: self.n_rows]))
        return m

    def dump_recorder(self, out: Path, reason: str) -> Path | None:
        if not self.recorder.appended:
            return None
        return self.recorder.dump(out / "flight_recorder_plant.csv", reason)

    def write(self, out: Path, data: PlantData, metrics: dict, alive) -> None:
        """plant_metrics.json, plant_timeseries.csv, plant_profile.csv; alive() between the long steps."""
        write_json_atomic(out / "plant_metrics.json", metrics)
        rows = self.rows[: self.n_rows]
        np.savetxt(out / "plant_timeseries.csv", rows, delimiter=",", header=",".join(TIMESERIES_COLUMNS),
                   comments="", fmt=csv_formats(TIMESERIES_COLUMNS, ("cmd_state_seq",)))
        alive()
        wp = data.workpiece
        profiles = self.session_profiles(data)
        cols = [wp.s_mm, wp.initial] + [a for _, a in profiles]
        names = ["s_mm", "initial_mm"] + [f"after_pass{i + 1}_mm" for i in range(len(profiles))]
        np.savetxt(out / "plant_profile.csv", np.column_stack(cols), delimiter=",", header=",".join(names),
                   comments="", fmt="%.6g")
