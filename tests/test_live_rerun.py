"""Rerun telemetry of a live run, read back with the SDK (no viewer).

`grind up` runs the shortened case 3 of test_live.py (1.1 s at 1 kHz, a 1 mm lump) as two processes; each
saves its own .rrd and the launcher merges them into DIR/recording.rrd. The merged file must hold ONE
recording (one id) with the entities of both processes on the plant_time timeline, and the series in it
must be the ones the metrics were computed from:

  - the controller's measured normal force: its peak is metrics.json fn_max_N and its median over the
    middle half of the lump (selected by the controller's own s_mm series) is fn_feature_median_N;
  - the plant's true force: the peak of Fn_peak is plant_metrics.json fn_max_N, the median of Fn over the
    middle half of the lump (the plant's s_mm) is its fn_feature_median_N.

Tolerance: the logged values are the very floats the metrics come from and nothing may be dropped (the
test asserts 0 drops), so only metrics.json's rounding (1e-6 N) separates them; the bounds (0.01 N for
the peak, 0.05 N for the median) leave room for the one start-up sample the controller re-answers (the
CSV keeps the newest answer, telemetry both), and are far below what a wrong channel, a wrong timeline,
or a lost second of data would give (the force varies by ~100 N over the run). The run is in lockstep
(docs/lockstep.md): the records are what is tested, not the deadlines, so a stall of this VM changes nothing.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from test_live import CONFIG, LOCKSTEP, SHORT, free_port

from hil_core.blueprint import SURFACE_HEIGHT_SCALE, blueprint_entities
from hil_core.config_load import load_config
from hil_core.telemetry import TIMELINE, read_rrd_entities, read_rrd_scalars, read_rrd_timelines

PEAK_TOL_N = 0.01
MEDIAN_TOL_N = 0.05

PLANT_SCALARS = ("plant/force/Fn", "plant/force/Ft", "plant/force/Fn_peak", "plant/force/Fn_measured",
                 "plant/s_mm", "plant/tool/x", "plant/tool/y", "plant/kn_applied", "plant/timing/compute_us",
                 "plant/deadline/misses", "plant/deadline/consecutive_misses", "plant/deadline/success_rate")
CONTROLLER_SCALARS = (
    "controller/force/Fn_measured", "controller/force/F_nmax", "controller/kn", "controller/error/normal_mm",
    "controller/tool/desired_x", "controller/tool/actual_x", "controller/s_mm",
    "controller/tau_p/0", "controller/tau_p/1", "controller/tau_bar/0", "controller/tau_bar/1",
    "controller/tau_hat/0", "controller/tau_hat/1", "controller/timing/compute_us",
    "controller/timing/state_to_command_us", "controller/timing/state_age_us", "controller/deadline/misses",
    "controller/deadline/consecutive_misses", "controller/deadline/success_rate",
)
GEOMETRY = ("plant/arm/links", "plant/arm/joints", "plant/arm/wheel", "plant/surface/before",
            "plant/surface/after")


def middle_median(cfg, t_s: np.ndarray, fn: np.ndarray, s_t: np.ndarray, s_mm: np.ndarray) -> float:
    """Median of fn over the middle half of the first feature, s taken from the series (s_t, s_mm)."""
    lo, hi, _ = cfg.workpiece.features[0].middle_mm()
    assert np.array_equal(t_s, s_t), "force and s_mm were logged in one row: same time stamps"
    sel = (s_mm >= lo) & (s_mm <= hi)
    assert sel.sum() > 50, sel.sum()
    return float(np.median(fn[sel]))


def last_strip(path, entity: str) -> tuple[float, np.ndarray]:
    """(plant time, points) of the newest line strip logged at `entity`."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    best_t, best = -1.0, None
    for ch in RrdReader(str(path)).stream():
        if str(ch.entity_path).lstrip("/") != entity or TIMELINE not in ch.timeline_names:
            continue
        b = ch.to_record_batch()
        t_ns = b.column(TIMELINE).cast(pa.int64()).to_pylist()
        strips = b.column("LineStrips2D:strips").to_pylist()
        for t, s in zip(t_ns, strips, strict=True):
            if s and t * 1e-9 > best_t:
                best_t, best = t * 1e-9, np.asarray(s[0], dtype=np.float64)
    assert best is not None, entity
    return best_t, best


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("live_rerun") / "run"
    sets = [*SHORT, *LOCKSTEP, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]
    argv = [sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(out)]
    for s in sets:
        argv += ["--set", s]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=180, env=dict(os.environ))
    assert r.returncode == 0, r.stdout + r.stderr
    return out, load_config(CONFIG, sets)


def test_one_recording_with_both_processes(live_run):
    out, _ = live_run
    rrd = out / "recording.rrd"
    from rerun.chunk import RrdReader

    recordings = RrdReader(str(rrd)).recordings()
    assert len(recordings) == 1, recordings
    rec_id = recordings[0].recording_id
    m = json.loads((out / "metrics.json").read_text())
    pm = json.loads((out / "plant_metrics.json").read_text())
    # both processes logged under the id the launcher gave them
    assert m["telemetry"]["recording_id"] == pm["telemetry"]["recording_id"] == rec_id
    assert RrdReader(str(rrd)).blueprints(), "the plant sends the viewer layout"
    entities = read_rrd_entities(rrd)
    missing = set(PLANT_SCALARS + CONTROLLER_SCALARS + GEOMETRY) - entities
    assert not missing, sorted(missing)
    missing = blueprint_entities(live=True) - entities  # no view of the live layout is empty
    assert not missing, sorted(missing)

    # nothing dropped, and the rows the processes say they sent are the rows in the file
    sc = read_rrd_scalars(rrd)
    for name, metrics, channel, entity in (("controller", m, "controller", "controller/kn"),
                                           ("plant", pm, "plant", "plant/force/Fn")):
        tel = metrics["telemetry"]
        assert tel["sink"] == "save" and tel["drops"] == 0 and tel["sink_errors"] == 0, (name, tel)
        assert tel["rows_sent_by_channel"][channel] == len(sc[entity][0]), name
        assert tel["call_us"]["count"] > 0.8 * metrics["timing"]["cycles"] and tel["call_us"]["p50"] > 0, tel
    assert pm["telemetry"]["rows_sent_by_channel"]["plant"] == pm["timing"]["cycles"]  # one row per cycle
    # geometry decimated: the arm at 50 Hz, the cut profile at 10 Hz (1.1 s run)
    assert 40 <= pm["telemetry"]["rows_sent_by_channel"]["plant/arm"] <= 70
    assert 8 <= pm["telemetry"]["rows_sent_by_channel"]["plant/surface/after"] <= 15


def test_both_deadline_monitors_and_no_placeholders(live_run):
    """plant/deadline/* beside controller/deadline/*, each ending at its process's final miss count; the
    surface height under the tool has no -1000 mm "air" samples (they are left out, not drawn)."""
    out, _ = live_run
    sc = read_rrd_scalars(out / "recording.rrd")
    for side, file in (("controller", "metrics.json"), ("plant", "plant_metrics.json")):
        timing = json.loads((out / file).read_text())["timing"]
        t, misses = sc[f"{side}/deadline/misses"]
        assert len(t) > 0.8 * timing["cycles"], side
        assert np.all(np.diff(misses) >= 0), side  # a running count
        # logged before the last cycle(s) closed: at most a few short of the final count
        assert timing["misses"] - 5 <= misses[-1] <= timing["misses"], (side, misses[-1], timing["misses"])
        _, rate = sc[f"{side}/deadline/success_rate"]
        assert np.all((rate >= 0.0) & (rate <= 1.0)), side
    _, h = sc["plant/surface_mm"]
    assert len(h) > 100 and h.min() > -100.0, h.min()


def test_one_timeline_plant_time(live_run):
    """The controller logs each state at the plant time it carries: at equal time stamps its measured
    force is the plant's sensor sample (the same float over the wire)."""
    out, cfg = live_run
    assert read_rrd_timelines(out / "recording.rrd") == {TIMELINE}  # no log_time beside plant_time
    sc = read_rrd_scalars(out / "recording.rrd")
    tc, fc = sc["controller/force/Fn_measured"]
    tp, fp = sc["plant/force/Fn_measured"]
    total_s = cfg.pass_duration_s
    for t in (tc, tp):
        assert t[0] == pytest.approx(0.0, abs=1e-9) and t[-1] == pytest.approx(total_s, abs=0.01)
    common, ic, ip = np.intersect1d(tc, tp, return_indices=True)
    assert len(common) > 0.9 * len(tp)
    np.testing.assert_allclose(fc[ic], fp[ip], rtol=1e-9, atol=1e-9)
    assert fp.max() > 100.0  # there is a force to compare (the lump pushes it to the cap)


def test_normal_force_series_match_the_metrics(live_run):
    out, cfg = live_run
    sc = read_rrd_scalars(out / "recording.rrd")
    m = json.loads((out / "metrics.json").read_text())
    pm = json.loads((out / "plant_metrics.json").read_text())

    # controller: measured Fn
    t, fn = sc["controller/force/Fn_measured"]
    assert float(fn.max()) == pytest.approx(m["fn_max_N"], abs=PEAK_TOL_N)
    med = middle_median(cfg, t, fn, *sc["controller/s_mm"])
    assert med == pytest.approx(m["fn_feature_median_N"], abs=MEDIAN_TOL_N)

    # plant: true Fn (peak over the physics sub-steps, median of the per-cycle samples)
    _, peak = sc["plant/force/Fn_peak"]
    assert float(peak.max()) == pytest.approx(pm["fn_max_N"], abs=PEAK_TOL_N)
    t, fn = sc["plant/force/Fn"]
    med = middle_median(cfg, t, fn, *sc["plant/s_mm"])
    assert med == pytest.approx(pm["fn_feature_median_N"], abs=MEDIAN_TOL_N)
    # and the run is the capped case 3, not a trivial series: the median sits near F_nmax
    assert med == pytest.approx(cfg.control.F_nmax_N, rel=0.1)


def test_logged_cut_profile_is_the_plants(live_run):
    """The newest plant/surface/after strip (the part, every 10th sample, mm; y negated for the 2D view)
    is the profile the plant wrote to plant_profile.csv after the pass (the tool has left the part)."""
    out, cfg = live_run
    t_last, pts = last_strip(out / "recording.rrd", "plant/surface/after")
    assert t_last > 0.9 * cfg.pass_duration_s
    prof = np.genfromtxt(out / "plant_profile.csv", delimiter=",", names=True)
    s_mm, height = pts[:, 0], -pts[:, 1] / SURFACE_HEIGHT_SCALE  # drawn taller in the 2D view
    assert s_mm.min() >= -1e-3 and s_mm.max() <= cfg.workpiece.length_mm + 1e-3  # the part only, no air
    expected = np.interp(s_mm, prof["s_mm"], prof["after_pass1_mm"])
    np.testing.assert_allclose(height, expected, atol=1e-3)  # float32 in the file
    initial = np.interp(s_mm, prof["s_mm"], prof["initial_mm"])
    assert (initial - height).max() > 0.3  # the lump was really cut, and the strip shows it
