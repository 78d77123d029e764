"""`grind report RUN_DIR`: metrics.json / plant_metrics.json (and plots.png) recomputed from the streamed
files of a live run that did not end cleanly (a process killed, the host lost).

Both daemons stream their time series while they run (hil_core.stream) and write their resolved config
when the run begins (config.json, plant_config.json); the plant also rewrites plant_profile.csv every
second. A side whose metrics file is missing did not end cleanly: its metrics are computed again from
those files with the code the daemon uses (controller.records.controller_metrics,
plant_emulator.records.plant_metrics), marked `"recomputed"` and with a status that says so. What only the
live process knew (transport counters, the deadline monitor's misses, the telemetry report, the kn switch
latencies) is not in the files and is left out; the timing quantiles come from the streamed columns.

A pass whose profile the plant never wrote (killed within a second of its start, or before the pass's
first snapshot) is estimated from the tool's track as the controller estimates it (estimate_cut): the
report says which. A serving plant's RUN_DIR holds session-0001/, ... (its files and its controllers'), and
unfinished-0001/, ... hold a killed controller's files that a later run in RUN_DIR moved aside: each is reported.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from controller import records as crec
from hil_core.config import Config, ConfigError
from hil_core.config_load import config_from_dict
from hil_core.node import write_json_atomic
from hil_core.stream import read_streamed_csv
from hil_core.workpiece import Workpiece
from plant_emulator import records as prec

TIMING_COLUMNS = {"controller": ("state_age_us", "state_to_command_us"), "plant": ("rtt_us", "lateness_us")}


def _config(path: Path) -> Config:
    try:
        return config_from_dict(json.loads(path.read_text()))
    except (OSError, ValueError) as e:
        raise ConfigError(str(path), f"cannot read the run's config: {e}") from None


def _series(path: Path, columns: tuple[str, ...]) -> tuple[np.ndarray, bool]:
    cols, rows, torn = read_streamed_csv(path)
    if cols != columns:
        raise ConfigError(str(path), f"unexpected columns {cols[:4]}... (not a {path.name} of this version)")
    return rows, torn


def _quantiles(rows: np.ndarray, columns: tuple[str, ...], names: tuple[str, ...]) -> dict:
    out = {}
    for name in names:
        v = rows[:, columns.index(name)]
        v = v[np.isfinite(v)]
        if len(v):
            p50, p99, p999 = np.percentile(v, [50, 99, 99.9])
            out[name] = {"n": int(len(v)), "p50": round(float(p50), 1), "p99": round(float(p99), 1),
                         "p999": round(float(p999), 1), "max": round(float(v.max()), 1)}
    return out


def _figures(cfg: Config, rows: np.ndarray, columns: tuple[str, ...], side: str, files: list[str], torn: bool,
             notes: list[str]) -> dict:
    Ts = cfg.control.period_s
    t = rows[:, 0]
    span = float(t[-1] - t[0] + Ts) if len(t) else 0.0
    t_last = float(t[-1]) if len(t) else None
    note = "did not end cleanly (metrics recomputed by grind report from the streamed files)"
    return dict(
        control_period_s=Ts, physics_rate_hz=cfg.plant.physics_rate_hz,
        command_delay_cycles=cfg.plant.command_delay_cycles, sim_time_s=round(span, 9), wall_time_s=None,
        realtime_factor=None, status=note, clock=cfg.transport.clock,
        timing={"cycles": int(len(rows)), "quantities": _quantiles(rows, columns, TIMING_COLUMNS[side])},
        recomputed={"by": "grind report", "from": files, "rows": int(len(rows)), "t_last_s": t_last,
                    "torn_last_line_dropped": torn, "notes": notes},
    )


def recompute_controller(run_dir: Path) -> dict:
    """metrics.json's keys from config.json + timeseries.csv (estimate_cut profiles, as the daemon)."""
    cfg = _config(run_dir / crec.CONFIG_FILE)
    rows, torn = _series(run_dir / crec.TIMESERIES_FILE, crec.TIMESERIES_COLUMNS)
    m = crec.controller_metrics(cfg, rows)
    m.update(_figures(cfg, rows, crec.TIMESERIES_COLUMNS, "controller",
                      [crec.CONFIG_FILE, crec.TIMESERIES_FILE], torn, []))
    if len(rows):  # the controller's span: first to last computed cycle (as ControllerRecords.span_s)
        m["sim_time_s"] = round(float(rows[-1, 0] - rows[0, 0] + cfg.control.period_s), 9)
    m["config"] = json.loads((run_dir / crec.CONFIG_FILE).read_text())
    return m


def plant_profiles(cfg: Config, rows: np.ndarray, run_dir: Path, notes: list[str]):
    """(grid, initial, [(before, after) per pass]) from plant_profile.csv, each pass it lacks estimated."""
    cols = prec.TIMESERIES_COLUMNS
    pf = run_dir / prec.PROFILE_FILE
    if pf.exists():
        _, prof, _ = read_streamed_csv(pf)
        s_grid, initial, afters = prof[:, 0], prof[:, 1], [prof[:, i] for i in range(2, prof.shape[1])]
    else:
        wp = Workpiece(cfg.workpiece)
        s_grid, initial, afters = wp.s_mm, wp.initial, []
        notes.append(f"no {prec.PROFILE_FILE}: the plant stopped before its first profile snapshot")
    pass_index = rows[:, cols.index("pass_index")].astype(int)
    n_passes = int(pass_index.max()) + 1 if len(rows) else 1
    cur = run_dir / prec.PROFILE_CURRENT_FILE
    if cur.exists() and len(afters) < n_passes:  # the pass it was in: its cut up to the last snapshot
        names, prof, _ = read_streamed_csv(cur)
        if names[1] == f"after_pass{len(afters) + 1}_mm" and len(prof) == len(s_grid):
            afters.append(prof[:, 1])
    profiles, before = [], initial
    for k in range(n_passes):
        if k < len(afters):
            after = afters[k]
        else:
            sel = pass_index == k
            after = crec.estimate_cut(s_grid, before, rows[sel, cols.index("s_mm")],
                                      rows[sel, cols.index("tool_height_mm")])
            notes.append(f"pass {k + 1}: no profile written, estimated from the tool's track (estimate_cut)")
        profiles.append((before, after))
        before = after
    return s_grid, initial, profiles


def recompute_plant(run_dir: Path) -> dict:
    """plant_metrics.json's keys from plant_config.json + plant_timeseries.csv + plant_profile.csv."""
    cfg = _config(run_dir / prec.CONFIG_FILE)
    rows, torn = _series(run_dir / prec.TIMESERIES_FILE, prec.TIMESERIES_COLUMNS)
    notes: list[str] = []
    s_grid, _, profiles = plant_profiles(cfg, rows, run_dir, notes)
    m = prec.plant_metrics(cfg, rows, s_grid, profiles)
    files = [prec.CONFIG_FILE, prec.TIMESERIES_FILE] + [f for f in (prec.PROFILE_FILE, prec.PROFILE_CURRENT_FILE)
                                                       if (run_dir / f).exists()]
    m.update(_figures(cfg, rows, prec.TIMESERIES_COLUMNS, "plant", files, torn, notes))
    session = re.fullmatch(r"session-(\d+)", run_dir.name)
    m["session"] = int(session.group(1)) if session else 1
    m["hard_force_limit_N"] = cfg.hard_force_limit_N
    m["config"] = json.loads((run_dir / prec.CONFIG_FILE).read_text())
    return m


def plot_dir(run_dir: Path) -> Path | None:
    """plots.png from the plant's files (its truth), or the controller's where the plant left none."""
    from grind.plots import plot_run

    if (run_dir / prec.TIMESERIES_FILE).exists() and (run_dir / prec.CONFIG_FILE).exists():
        cfg = _config(run_dir / prec.CONFIG_FILE)
        rows, _ = _series(run_dir / prec.TIMESERIES_FILE, prec.TIMESERIES_COLUMNS)
        s_grid, initial, profiles = plant_profiles(cfg, rows, run_dir, [])
        columns = prec.TIMESERIES_COLUMNS
    elif (run_dir / crec.TIMESERIES_FILE).exists() and (run_dir / crec.CONFIG_FILE).exists():
        cfg = _config(run_dir / crec.CONFIG_FILE)
        rows, _ = _series(run_dir / crec.TIMESERIES_FILE, crec.TIMESERIES_COLUMNS)
        columns = crec.TIMESERIES_COLUMNS
        rec = {c: rows[:, i] for i, c in enumerate(columns)}
        rec["pass_index"] = rec["pass_index"].astype(int)
        s_grid, profiles = crec.estimated_profiles(cfg, rec)
        initial = profiles[0][0]
    else:
        return None
    rec = {c: rows[:, i] for i, c in enumerate(columns)}
    path = run_dir / "plots.png"
    plot_run(cfg, rec, s_grid, initial, profiles, path)
    return path


SIDES = (("controller", crec.TIMESERIES_FILE, crec.CONFIG_FILE, crec.METRICS_FILE, recompute_controller),
         ("plant", prec.TIMESERIES_FILE, prec.CONFIG_FILE, prec.METRICS_FILE, recompute_plant))


def run_dirs(run_dir: Path) -> list[Path]:
    """RUN_DIR, its session directories (a serving plant's and its controllers') and the unfinished-000K/ a
    controller moved an earlier run's files into (controller.records.keep_unfinished), in order."""
    return [run_dir] + sorted(p for pattern in ("session-*", "unfinished-*") for p in run_dir.glob(pattern)
                              if p.is_dir())


def recompute_missing(run_dir: Path, plots: bool = True) -> list[str]:
    """For every directory of the run and every side that streamed files but wrote no metrics: recompute
    and write them (and plots.png). One line per side found, saying what was done."""
    lines = []
    for d in run_dirs(run_dir):
        recomputed = False
        for side, series, config, metrics, recompute in SIDES:
            if not (d / series).exists():
                continue
            if (d / metrics).exists():
                earlier = (_read(d / metrics) or {}).get("recomputed")
                if isinstance(earlier, dict):  # written here (or by grind up) before, not by the daemon
                    lines.append(f"{d}: {side}: did not end cleanly, {metrics} was recomputed before from the "
                                 f"streamed files ({earlier.get('rows')} rows): left as it is")
                elif side == "controller" and _offline(_read(d / metrics)):
                    lines.append(f"{d}: an offline run (grind sim): {metrics} is its own, nothing to recompute")
                else:
                    lines.append(f"{d}: {side}: ended cleanly, {metrics} is the daemon's own")
                continue
            if not (d / config).exists():
                lines.append(f"{d}: {side}: {series} without {config} (an older version's run): not recomputed")
                continue
            m = recompute(d)
            write_json_atomic(d / metrics, m)
            recomputed = True
            extra = "; ".join(m["recomputed"]["notes"])
            lines.append(f"{d}: {side}: {metrics} RECOMPUTED from the streamed files ({m['recomputed']['rows']} "
                         f"rows, up to t = {m['recomputed']['t_last_s'] or 0:.3f} s"
                         + (", a torn last line dropped" if m["recomputed"]["torn_last_line_dropped"] else "")
                         + ")" + (f"; {extra}" if extra else ""))
        if recomputed and plots:
            try:
                p = plot_dir(d)
                if p is not None:
                    lines.append(f"{d}: plots.png redrawn from the streamed files")
            except Exception as e:  # a plot must not hide the metrics
                lines.append(f"{d}: no plot: {e}")
    return lines


def cmd_report(args) -> int:
    from grind.launcher import format_summary, summary_rows

    run_dir = Path(args.run_dir)
    if not run_dir.is_dir():
        raise ConfigError("RUN_DIR", f"{run_dir} is not a directory")
    lines = recompute_missing(run_dir, plots=not args.no_plots)
    if not lines:
        raise ConfigError("RUN_DIR", f"{run_dir} holds no live run's files ({crec.TIMESERIES_FILE}, "
                          f"{prec.TIMESERIES_FILE}, or session-*/, unfinished-*/)")
    for line in lines:
        print(line)
    for d in run_dirs(run_dir):
        m = _read(d / crec.METRICS_FILE)
        p = _read(d / prec.METRICS_FILE)
        if m is not None or p is not None:
            print(f"\n{d}:")
            print(format_summary(summary_rows(m or {}, p)))
    return 0


def _offline(m: dict | None) -> bool:
    """metrics.json written by grind sim: the same file names as a live controller's, but no daemon ran (a
    daemon's metrics always hold its timing and transport)."""
    return isinstance(m, dict) and "status" in m and "timing" not in m and "transport" not in m


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def register(sub) -> None:
    sp = sub.add_parser("report", help="recompute metrics.json / plant_metrics.json and plots.png of a live run "
                        "that did not end cleanly, from its streamed files")
    sp.add_argument("run_dir", metavar="RUN_DIR", help="the run's output directory (and every "
                    "session-*/, unfinished-*/ in it)")
    sp.add_argument("--no-plots", action="store_true")
    sp.set_defaults(func=cmd_report)
