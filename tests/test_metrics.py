"""hil_core/metrics.py against cases whose answer is known by hand."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from hil_core.config_load import load_config
from hil_core.contact import ContactParams
from hil_core.metrics import cap_depth_mm, coefficient_drift_per_s, pass_metrics
from hil_core.scenario import Timeline
from hil_core.workpiece import Workpiece

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
LUMP = "paper_case3_lump_1mm.yaml"  # a 1 mm lump: the cap, not the path, bounds its cut


def depth_at_force(contact: ContactParams, F: float) -> float:
    """The depth S (mm) where the forward model gives F, A S + B sqrt(S) = F, by bisection (not the closed form
    the code uses)."""
    lo, hi = 0.0, 10.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if contact.A * mid + contact.B * math.sqrt(mid) < F:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def cut_at_a_force(cfg, F_N: float, drift_per_s: float):
    """One pass at the feed speed, the tool cutting everything that stands above the path down to the depth where the
    plant's force is F_N (its coefficients drifted by 1 + drift_per_s x t when the tool crosses the sample), never
    below the path: (rec, s_grid, before, after, t_grid: when the tool crosses each sample). At F_N = F_nmax: the
    lump's middle cut exactly to what the cap allows."""
    contact = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
    wp = Workpiece(cfg.workpiece, arrays=True)
    s_grid, before = wp.s_mm, wp.initial.copy()
    T, v = cfg.pass_duration_s, cfg.workpiece.feed_speed_mps * 1e3
    t = np.arange(0.0, T, cfg.control.period_s)
    s = v * t - cfg.workpiece.lead_mm
    t_grid = (s_grid + cfg.workpiece.lead_mm) / v
    h_d = -0.145  # the paper's path: 0.145 mm into the nominal surface
    depth = np.array([depth_at_force(contact, F_N / (1.0 + drift_per_s * tg)) for tg in t_grid])
    after = np.where(before > h_d, np.maximum(h_d, before - depth), before)
    n = len(t)
    rec = {"t": t, "pass_index": np.zeros(n, dtype=int), "s_mm": s, "Fn": np.full(n, 60.0),
           "Fn_peak": np.full(n, F_N), "kn": np.zeros(n), "error_normal_m": np.zeros(n)}
    return rec, s_grid, before, after, t_grid


def test_the_lump_cut_to_the_drifted_cap_is_all_the_cap_allows():
    """With the plant's coefficients drifting (-20 % over the run) the same F_nmax is a deeper cut as the pass goes on:
    a lump cut exactly to that depth is removed / allowed = 1; the undrifted depth (what the metric took before)
    would call it 1.15."""
    cfg = load_config(CONFIGS / LUMP, ["plant.process.coefficient_drift_pct=-20"])
    drift = coefficient_drift_per_s(cfg)
    assert drift == pytest.approx(-0.20 / cfg.pass_duration_s, rel=1e-12)
    rec, s_grid, before, after, _ = cut_at_a_force(cfg, cfg.control.F_nmax_N, drift)  # the cut to the cap
    m = pass_metrics(cfg, rec, 0, s_grid, before, after)
    assert m["feature_removed_vs_allowed"] == pytest.approx(1.0, abs=2e-3)
    # the same cut against the undrifted cap depth: more removed than that "allows"
    lo, hi, _ = cfg.workpiece.features[0].middle_mm()
    mg = (s_grid >= lo) & (s_grid <= hi)
    contact = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
    undrifted = (before[mg] - np.maximum(-0.145, before[mg] - contact.depth_for_force(cfg.control.F_nmax_N))).sum()
    assert (before[mg] - after[mg]).sum() / undrifted > 1.1


def test_the_cap_depth_is_where_the_drifted_force_is_f_nmax():
    """cap_depth_mm: the depth where the plant's force (1 + d t)(A S + B sqrt S) is F_nmax, at each time."""
    cfg = load_config(CONFIGS / LUMP, ["plant.process.coefficient_drift_pct=-20"])
    contact = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
    d = coefficient_drift_per_s(cfg)
    ts = np.array([0.0, 0.5, 1.0, 1.5])
    depth = cap_depth_mm(cfg, contact, ts)
    for tt, S in zip(ts, depth, strict=True):
        assert (1.0 + d * tt) * (contact.A * S + contact.B * math.sqrt(S)) == pytest.approx(cfg.control.F_nmax_N,
                                                                                           rel=1e-9)
    assert depth[-1] > depth[0] + 0.05  # -17 % at 1.5 s: ~0.07 mm deeper at the cap


def test_the_drift_is_the_plants():
    """The metric's drift rate is the one the plant's process element applies (plant_emulator/elements/process.py)."""
    from plant_emulator.elements import process

    cfg = load_config(CONFIGS / LUMP, ["plant.process.coefficient_drift_pct=-20", "scenario.passes=2"])
    p = process.params(cfg.plant.process, cfg.grinding, Timeline.from_config(cfg).total_s)
    assert coefficient_drift_per_s(cfg) == pytest.approx(p[process.DRIFT_PER_S], rel=1e-12)


def test_without_drift_the_cap_depth_is_the_contact_models():
    cfg = load_config(CONFIGS / LUMP)
    assert coefficient_drift_per_s(cfg) == 0.0
    rec, s_grid, before, after, _ = cut_at_a_force(cfg, cfg.control.F_nmax_N, 0.0)
    assert pass_metrics(cfg, rec, 0, s_grid, before, after)["feature_removed_vs_allowed"] == pytest.approx(1.0,
                                                                                                          abs=2e-3)


STEP = "workpiece.features=[{kind: step, at_mm: 15, height_mm: 0.6, edge_mm: 0.2}]"


@pytest.mark.parametrize("F_N", [150.0, 136.0, 98.0])
def test_a_step_held_at_a_force_is_removed_as_that_forces_depth_over_the_caps(F_N):
    """A sharp 0.6 mm step: after the edge the surface stays 0.745 mm above the paper's path, more than the cap's
    depth (~0.5 mm), so the cap bounds the cut over the whole higher level. A tool holding F from the edge on cuts
    S(F) there; what the cap allows is S(F_nmax), both in the plant's drifted model at the time the tool crosses the
    sample. So removed / allowed over the metric's 2 mm after the edge is sum S(F) / sum S(F_nmax), by bisection on
    the forward model here (150 N: 1; the industrial step's limit of 136 N: ~0.88; the ~98 N it holds: ~0.58)."""
    cfg = load_config(CONFIGS / LUMP, [STEP, "plant.process.coefficient_drift_pct=-20"])
    drift = coefficient_drift_per_s(cfg)
    rec, s_grid, before, after, t_grid = cut_at_a_force(cfg, F_N, drift)
    f = cfg.workpiece.features[0]
    lo, hi, _ = f.middle_mm()
    assert (lo, hi) == (15.2, 17.2)  # the edge spans 14.9-15.1 mm: the window starts 0.1 mm after its top
    mg = (s_grid >= lo) & (s_grid <= hi)
    assert np.all(before[mg] == pytest.approx(0.6))  # the higher level, whole
    contact = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
    expected = sum(depth_at_force(contact, F_N / (1.0 + drift * tg)) for tg in t_grid[mg]) / sum(
        depth_at_force(contact, cfg.control.F_nmax_N / (1.0 + drift * tg)) for tg in t_grid[mg])
    m = pass_metrics(cfg, rec, 0, s_grid, before, after)
    assert m["feature_removed_vs_allowed"] == pytest.approx(expected, rel=2e-3)
    if F_N == 150.0:
        assert expected == pytest.approx(1.0)
    if F_N == 136.0:  # the limit the industrial configuration places (its ripple margin): 0.95 is out of reach
        assert 0.85 < expected < 0.92
