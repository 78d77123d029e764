"""What the live controller records: the time series (timeseries.csv, the same columns every run), the
flight recorder (the last 2 s, dumped on a trip), the per-cycle telemetry row and its cost, and the
metrics of the run (the keys `grind sim` writes, from the controller's own view).

timeseries.csv is streamed while the run goes on (hil_core.stream: a writer thread appends the rows every
0.25 s; the loop only fills its preallocated table), and written whole at the end. config.json (the
resolved config) is written when the run begins, so `grind report` can recompute metrics.json from the
streamed rows of a run that did not end cleanly (controller_metrics, the same code the daemon uses).

Paired with a serving plant (plant.serve: its heartbeats announce the session's number), a run writes into
a session-000N/ of its own inside the output directory, N being the plant's session: a controller restarted
after a crash never replaces the crashed run's files (session_run_dir). Paired with a one-shot plant, or
over CAN (its heartbeats carry no extras, so no session number), the files go into the output directory
itself; a run that finds there the files of one that did not end (config.json and timeseries.csv, no
metrics.json: killed) moves them into unfinished-000K/ first (keep_unfinished), for `grind report`.

The controller has no access to the true workpiece: s_mm and the cut profile are estimated from its
own nominal model (estimate_cut): a part sample the tool point crossed is cut down to the tool.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from hil_core.config import Config
from hil_core.flight_recorder import FlightRecorder
from hil_core.metrics import run_metrics
from hil_core.node import csv_formats, session_dir_path, write_json_atomic
from hil_core.scenario import PartCoordinates
from hil_core.stream import TableStream, write_csv_atomic
from hil_core.workpiece import Workpiece

log = logging.getLogger("controller")

TIMESERIES_COLUMNS = (
    "t", "pass_index", "q1", "q2", "qd1", "qd2", "x", "y", "s_mm", "Fn", "Fn_peak", "Fn_measured", "kn",
    "tau1", "tau2", "tau_p1", "tau_p2", "tau_bar1", "tau_bar2", "tau_hat1", "tau_hat2", "error_normal_m",
    "tool_height_mm", "state_seq", "state_age_us", "state_to_command_us", "plant_flags",
)
# t exactly (repr: the shortest text that reads back as the same float; the metrics compare times against
# thresholds, so `grind report` must see the times the daemon saw), the rest at 9 significant digits
TIMESERIES_FORMATS = ["%r"] + csv_formats(TIMESERIES_COLUMNS, ("state_seq",))[1:]
CONFIG_FILE, METRICS_FILE, TIMESERIES_FILE, RECORDER_FILE = (
    "config.json", "metrics.json", "timeseries.csv", "flight_recorder_controller.csv")
RECORDER_COLUMNS = (
    "t_s", "state_seq", "q1", "q2", "qd1", "qd2", "Fx", "Fy", "plant_flags", "state_age_us", "cmd_seq", "tau1",
    "tau2", "kn", "cmd_flags", "state_to_command_us",
)


MAX_SESSION = 10**6 - 1  # a session number above this in a heartbeat is not a plant's: ignored


def plant_session(extra: dict) -> int | None:
    """The session number a serving plant's heartbeat announces (its `extra["session"]`), or None: a one-shot
    plant, a wire without heartbeat extras (classic CAN), or a value that is not a session number."""
    n = extra.get("session") if isinstance(extra, dict) else None
    return n if type(n) is int and 1 <= n <= MAX_SESSION else None


def session_run_dir(out: Path, session: int) -> Path:
    """Where a run paired with the plant's session N writes: out/session-000N/, or where that already holds a
    controller's run (a controller that paired with the same announced session and then died before the plant
    counted it), out/session-000N-2/, -3/, ...: an earlier run's files are never replaced."""
    base = session_dir_path(out, session)
    d, k = base, 1
    while (d / CONFIG_FILE).exists() or (d / TIMESERIES_FILE).exists():
        k += 1
        d = base.with_name(f"{base.name}-{k}")
    return d


UNFINISHED_DIR = "unfinished-{:04d}"
UNFINISHED_FILES = (CONFIG_FILE, TIMESERIES_FILE, RECORDER_FILE)


def keep_unfinished(out: Path) -> Path | None:
    """The files of a run in `out` that did not end (its config.json and streamed timeseries.csv, but no
    metrics.json) moved into out/unfinished-000K/ (the next free K), so that the run beginning there does not
    replace them; the directory, or None when there was nothing to keep. A run that ended (metrics.json, the
    daemon's or grind report's) is replaced, as always."""
    if not ((out / CONFIG_FILE).exists() and (out / TIMESERIES_FILE).exists()) or (out / METRICS_FILE).exists():
        return None
    k = 1
    while (out / UNFINISHED_DIR.format(k)).exists():
        k += 1
    keep = out / UNFINISHED_DIR.format(k)
    keep.mkdir()
    for name in UNFINISHED_FILES:
        if (out / name).exists():
            (out / name).replace(keep / name)
    return keep


def estimate_cut(s_grid: np.ndarray, before: np.ndarray, s_mm: np.ndarray, tool_height_mm: np.ndarray) -> np.ndarray:
    """The profile after a pass, estimated from the tool's track: every grid sample inside the scanned
    range is cut down to the tool height there (linear interpolation between recorded cycles)."""
    after = np.array(before, dtype=float)
    ok = np.isfinite(s_mm) & np.isfinite(tool_height_mm)
    s, h = s_mm[ok], tool_height_mm[ok]
    if len(s) < 2:
        return after
    order = np.argsort(s, kind="stable")
    s, h = s[order], h[order]
    inside = (s_grid >= s[0]) & (s_grid <= s[-1])
    after[inside] = np.minimum(after[inside], np.interp(s_grid[inside], s, h))
    return after


def estimated_profiles(cfg: Config, rec: dict) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    """(grid, [(before, after) per pass]) estimated from the tool's track (estimate_cut), pass by pass."""
    wp = Workpiece(cfg.workpiece)
    before = wp.initial.copy()
    out = []
    n_passes = int(rec["pass_index"].max()) + 1 if len(rec["pass_index"]) else 1
    for k in range(n_passes):
        sel = rec["pass_index"] == k
        after = estimate_cut(wp.s_mm, before, rec["s_mm"][sel], rec["tool_height_mm"][sel])
        out.append((before, after))
        before = after
    return wp.s_mm, out


def controller_metrics(cfg: Config, rows: np.ndarray) -> dict:
    """hil_core.metrics.run_metrics of timeseries rows (TIMESERIES_COLUMNS) and the estimated profiles."""
    rec = {c: rows[:, i] for i, c in enumerate(TIMESERIES_COLUMNS)}
    rec["pass_index"] = rec["pass_index"].astype(int)
    s_grid, profiles = estimated_profiles(cfg, rec)
    return run_metrics(cfg, rec, s_grid, profiles)


class ControllerRecords:
    """The rows of one run (preallocated for the scenario), the flight recorder, the telemetry cost."""

    def __init__(self, cfg: Config, n_cycles: int, telemetry_on: bool):
        self.cfg = cfg
        self.rows = np.full((n_cycles + 16, len(TIMESERIES_COLUMNS)), np.nan)
        self.n_rows = 0
        self.rows_dropped = 0
        self.last_row_t_ns = -1
        # per-cycle cost of the telemetry call (ns), reported in metrics.json["telemetry"]
        # (np.full, not np.zeros: every page touched now, so the process's RSS does not grow as the run fills it)
        self.tel_ns = np.full(len(self.rows) if telemetry_on else 0, 0, dtype=np.int64)
        self.n_tel = 0
        self.recorder = FlightRecorder(RECORDER_COLUMNS, capacity_cycles=int(2.5 / cfg.control.period_s) + 10)
        self.part = PartCoordinates.from_config(cfg)  # s_mm and tool height from the nominal model
        self.t_first: float | None = None
        self.t_last = 0.0
        self.stream: TableStream | None = None

    def sent(self, st, cmd_seq: int, tau, kn: float, flags: int, age_us: float, send_ns: int) -> None:
        """A command went out (the flight recorder's row)."""
        self.recorder.append((st.plant_time_ns * 1e-9, st.seq, st.q[0], st.q[1], st.qdot[0], st.qdot[1],
                              st.force_N[0], st.force_N[1], st.flags, age_us, cmd_seq, tau[0], tau[1], kn, flags,
                              (send_ns - st.send_time_ns) * 1e-3))

    def computed(self, st, t: float, out, tau, age_us: float, s2c_us: float) -> float:
        """The time-series row of a computed cycle; returns its s_mm (for the telemetry row)."""
        x, y = out.x, out.y
        s_mm, h_tool = self.part.s_mm(x, y, t), self.part.height_mm(x, y)
        row = (t, st.pass_index, st.q[0], st.q[1], st.qdot[0], st.qdot[1], x, y, s_mm, out.Fn, out.Fn, out.Fn,
               out.kn, tau[0], tau[1], out.tau_p[0], out.tau_p[1], out.tau_bar[0], out.tau_bar[1], out.tau_hat[0],
               out.tau_hat[1], out.error_normal_m, h_tool, st.seq, age_us, s2c_us, st.flags)
        if st.plant_time_ns == self.last_row_t_ns and self.n_rows:
            self.rows[self.n_rows - 1] = row  # a re-sent sample (start-up): keep the newest answer
        elif self.n_rows < len(self.rows):
            self.rows[self.n_rows] = row
            self.n_rows += 1
        else:
            self.rows_dropped += 1
        self.last_row_t_ns = st.plant_time_ns
        if self.t_first is None:
            self.t_first = t
        self.t_last = t
        return s_mm

    def log_telemetry(self, tel, st, t: float, out, s_mm: float, age_us: float, s2c_us: float, compute_us: float,
                      mon, F_nmax: float) -> None:
        """After the command went out, one call (one ring row) per cycle; the telemetry process makes the
        columns. The deadline monitor's figures are this cycle's (it was recorded before)."""
        t_tel = time.perf_counter_ns()
        tel.log("controller", t, {
            "force/Fn_measured": out.Fn, "force/Fx_measured": st.force_N[0], "force/Fy_measured": st.force_N[1],
            "force/F_nmax": F_nmax, "kn": out.kn,
            "error/normal_mm": out.error_normal_m * 1e3, "s_mm": s_mm,
            "tool/desired_x": out.x_d, "tool/actual_x": out.x, "tool/desired_y": out.y_d, "tool/actual_y": out.y,
            "tau_p/0": out.tau_p[0], "tau_p/1": out.tau_p[1], "tau_bar/0": out.tau_bar[0],
            "tau_bar/1": out.tau_bar[1], "tau_hat/0": out.tau_hat[0], "tau_hat/1": out.tau_hat[1],
            "timing/state_age_us": age_us, "timing/state_to_command_us": s2c_us,
            "timing/compute_us": compute_us, "deadline/misses": mon.misses,
            "deadline/consecutive_misses": mon.consecutive_misses, "deadline/success_rate": mon.success_rate,
        })
        if self.n_tel < len(self.tel_ns):
            self.tel_ns[self.n_tel] = time.perf_counter_ns() - t_tel
            self.n_tel += 1

    @property
    def span_s(self) -> float:
        """Plant time covered by the computed cycles."""
        Ts = self.cfg.control.period_s
        return (self.t_last - self.t_first + Ts) if self.t_first is not None else 0.0

    def run_metrics(self) -> dict:
        return controller_metrics(self.cfg, self.rows[: self.n_rows])

    def begin_stream(self, out: Path, config: dict) -> Path | None:
        """The run begins: the files of an earlier run in `out` that did not end moved aside (keep_unfinished:
        the directory, returned), config.json, the stale outputs of an earlier run that ended removed (their
        metrics would say this run ended), timeseries.csv streamed from now on. The newest row is held back:
        a re-sent start-up sample overwrites it."""
        out.mkdir(parents=True, exist_ok=True)
        kept = keep_unfinished(out)
        if kept is not None:
            log.warning("the files of an earlier run that did not end moved to %s (grind report %s)", kept, out)
        for name in (METRICS_FILE, RECORDER_FILE):
            (out / name).unlink(missing_ok=True)
        write_json_atomic(out / CONFIG_FILE, config)
        self.stream = TableStream(out / TIMESERIES_FILE, TIMESERIES_COLUMNS, TIMESERIES_FORMATS, self,
                                  hold_back=1, writer=self.cfg.rt.stream_writer).start()
        return kept

    def end_stream(self) -> None:
        if self.stream is not None:
            self.stream.stop()

    def write_timeseries(self, out: Path) -> None:
        """The whole file from memory, atomically (replaces the streamed one)."""
        self.end_stream()
        write_csv_atomic(out / TIMESERIES_FILE, TIMESERIES_COLUMNS, TIMESERIES_FORMATS, self.rows[: self.n_rows])

    def dump_recorder(self, out: Path, status: str) -> Path | None:
        return self.recorder.dump(out / RECORDER_FILE, status) if self.recorder.appended else None


__all__ = ["ControllerRecords", "RECORDER_COLUMNS", "TIMESERIES_COLUMNS", "controller_metrics", "estimate_cut",
           "keep_unfinished", "plant_session", "session_run_dir"]
