"""What the live plant records of a session, and writes: the per-cycle table, the flight recorder, the
telemetry of each cycle (and its cost), the workpiece profiles per pass, plant_metrics.json and the CSVs.

Outputs in the run directory (a serving plant: one directory per session, session-0001/ ...):
plant_metrics.json (hil_core.metrics.run_metrics of the TRUE records and the real workpiece profiles,
timing, transport counters, status), plant_timeseries.csv, plant_profile.csv, plant_config.json (the
resolved config) and, on a trip, flight_recorder_plant.csv (last 2 s).

While a session runs, plant_timeseries.csv is streamed (hil_core.stream: a writer thread appends the rows
every 0.25 s, holding back the last 0.1 s whose round trips may still come in); plant_profile.csv gets
each pass as it ends, and plant_profile_current.csv the current pass's profile so far, every second (the
same thread), so a plant killed at any moment leaves files `grind report` recomputes plant_metrics.json
from. At the session's end they are written whole from memory (the current-pass file removed).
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
from hil_core.stream import TableStream, copy_list, write_csv_atomic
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
# t exactly (repr: the shortest text that reads back as the same float; the metrics compare times against
# thresholds, so `grind report` must see the times the daemon saw), the rest at 9 significant digits
TIMESERIES_FORMATS = ["%r"] + csv_formats(TIMESERIES_COLUMNS, ("cmd_state_seq",))[1:]
CONFIG_FILE, METRICS_FILE, TIMESERIES_FILE, PROFILE_FILE, RECORDER_FILE = (
    "plant_config.json", "plant_metrics.json", "plant_timeseries.csv", "plant_profile.csv",
    "flight_recorder_plant.csv")
PROFILE_CURRENT_FILE = "plant_profile_current.csv"  # while a session runs: the current pass's profile so far
PROFILE_EVERY_FLUSHES = 4  # the streamed profile: every 4th flush of the time series (1 s)
ROWS_HELD_BACK_S = 0.1  # streamed rows lag this much: a cycle's round trip is filled in when it closes


def write_profile(out: Path, s_mm: np.ndarray, initial: np.ndarray, afters: list[np.ndarray],
                  write_csv=write_csv_atomic) -> None:
    """plant_profile.csv: s_mm, initial_mm, after_pass1_mm ... (atomically; write_csv: a stream's, while it runs)."""
    names = ["s_mm", "initial_mm"] + [f"after_pass{i + 1}_mm" for i in range(len(afters))]
    write_csv(out / PROFILE_FILE, names, ["%.6g"] * len(names), np.column_stack([s_mm, initial, *afters]))


def plant_metrics(cfg: Config, rows: np.ndarray, s_grid: np.ndarray,
                  profiles: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """run_metrics of the true rows (TIMESERIES_COLUMNS) and the real profiles, with the true force maxima."""
    rec = {c: rows[:, i] for i, c in enumerate(TIMESERIES_COLUMNS)}
    rec["pass_index"] = rec["pass_index"].astype(int)
    m = run_metrics(cfg, rec, s_grid, profiles)
    fn = rec["Fn"]
    m.update(fn_true_max_N=float(np.nanmax(fn)) if len(fn) else None,
             fn_peak_true_max_N=float(np.nanmax(rec["Fn_peak"])) if len(fn) else None)
    return m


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
        self.stream: TableStream | None = None
        self.profile_snapshots = 0  # plant_profile.csv written by the stream (every second)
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
            after = data.workpiece.profile("before")  # one copy per pass: the next pass starts from it
            self.profiles.append((self.pass_start_profile, after))
            self.pass_start_profile = after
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

    # ---- streamed outputs (hil_core.stream) ----------------------------------------------------------------
    def begin_stream(self, out: Path, config: dict, data: PlantData) -> None:
        """The session begins: plant_config.json, the stale outputs of an earlier run in `out` removed (their
        metrics would say this one ended), the time series streamed and the profile snapshotted from now on."""
        out.mkdir(parents=True, exist_ok=True)
        for name in (METRICS_FILE, RECORDER_FILE, PROFILE_FILE, PROFILE_CURRENT_FILE):
            (out / name).unlink(missing_ok=True)
        write_json_atomic(out / CONFIG_FILE, config)
        wp = data.workpiece
        write_profile(out, wp.s_mm, wp.initial, [])  # s_mm, initial_mm: the passes are added as they end
        flushes, passes_written = [0], [0]

        def profile_snapshot(final: bool) -> None:
            """plant_profile.csv again when a pass has ended (the finished passes: formatted once per pass), and
            every second the current pass's profile so far in plant_profile_current.csv (read from the loop's
            workpiece in short slices)."""
            flushes[0] += 1
            done = [a for _, a in list(self.profiles)]
            stream = self.stream  # its writer (rt.stream_writer): a child process, not the loop's GIL
            write_csv = stream.write_csv if stream is not None else write_csv_atomic
            if len(done) > passes_written[0]:
                write_profile(out, wp.s_mm, wp.initial, done, write_csv)
                passes_written[0] = len(done)
            if flushes[0] % PROFILE_EVERY_FLUSHES and not final:
                return
            if len(done) <= data.pass_index:
                name = f"after_pass{len(done) + 1}_mm"
                write_csv(out / PROFILE_CURRENT_FILE, ("s_mm", name), ("%.6g", "%.6g"),
                          np.column_stack([wp.s_mm, copy_list(data.workpiece.after)]))
            self.profile_snapshots += 1

        hold = max(2, int(round(ROWS_HELD_BACK_S / self.cfg.control.period_s)))
        self.stream = TableStream(out / TIMESERIES_FILE, TIMESERIES_COLUMNS, TIMESERIES_FORMATS, self,
                                  hold_back=hold, jobs=[profile_snapshot], writer=self.cfg.rt.stream_writer).start()

    def end_stream(self) -> None:
        if self.stream is not None:
            self.stream.stop()
            self.stream = None

    # ---- outputs ----------------------------------------------------------------------------------------
    def metrics(self, data: PlantData, figures: dict, session: int, node: dict) -> dict:
        """run_metrics of the true records and the real profiles, the run's figures (Node.run_figures), the
        true force maxima, the node's own keys (`node`, in their order), the telemetry report."""
        m = plant_metrics(self.cfg, self.rows[: self.n_rows], data.workpiece.s_mm, self.session_profiles(data))
        m.update(**figures, session=session, **node, telemetry=telemetry_report(self.tel, self.tel_ns[: self.n_rows]))
        return m

    def dump_recorder(self, out: Path, reason: str) -> Path | None:
        if not self.recorder.appended:
            return None
        return self.recorder.dump(out / RECORDER_FILE, reason)

    def write(self, out: Path, data: PlantData, metrics: dict, alive) -> None:
        """plant_metrics.json, plant_timeseries.csv, plant_profile.csv (the whole files, replacing the
        streamed ones); alive() between the long steps."""
        self.end_stream()
        write_json_atomic(out / METRICS_FILE, metrics)
        write_csv_atomic(out / TIMESERIES_FILE, TIMESERIES_COLUMNS, TIMESERIES_FORMATS, self.rows[: self.n_rows])
        alive()
        wp = data.workpiece
        write_profile(out, wp.s_mm, wp.initial, [a for _, a in self.session_profiles(data)])
        (out / PROFILE_CURRENT_FILE).unlink(missing_ok=True)  # every pass is in plant_profile.csv now
