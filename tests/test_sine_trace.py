"""tools/sine_trace.py: the sine traced on the industrial preset (docs/robust_control.md, "The sine traced").

The quasi-static cut against what it must give analytically (a rigid tool held at the flat's level cuts the sine
flat; a tool that yields C per N meets the level's crossing at the depth g = C (F_nom - Fn(g))), the trace as the
simulator's own run, and the trace's reading of the miss: the gouge at the flanks, not at the crests or troughs.
"""

import numpy as np
import pytest
from scipy.optimize import brentq

from grind.sim import simulate
from hil_core.contact import ContactParams
from tools.sine_trace import case_config, quasi_static_cut, traced_simulate


@pytest.fixture(scope="module")
def traced():
    cfg = case_config("industrial", ["control.torque_scale.enabled=false"])  # J^T F sent whole, as traced
    res, tr = traced_simulate(cfg)
    return cfg, res, tr


def _t_of_s(res):
    s, t = res.rec["s_mm"], res.rec["t"]
    order = np.argsort(s, kind="stable")
    return lambda x: np.interp(x, s[order], t[order])


def test_a_rigid_tool_held_at_the_level_cuts_the_sine_flat(traced):
    """C = 0, no coefficient drift: everything above the level is cut to it, nothing below (no gouge), and all that
    the cap allows over the middle half is removed (the sine's 0.3 mm crest over a 0.17 mm level stays under the
    depth at F_nmax)."""
    cfg, res, _ = traced
    q = quasi_static_cut(cfg, res.s_grid, res.initial, _t_of_s(res), 0.0, drift=False)
    assert q["gouge_mm"] == pytest.approx(0.0, abs=1e-9)
    assert q["removal"] == pytest.approx(1.0, abs=1e-9)
    assert q["F_max_N"] < cfg.control.F_nmax_N


def test_a_yielding_tool_meets_the_levels_crossing_at_the_fixed_point(traced):
    """C = 2 um/N, no drift: where the sine passes the flat's level the tool stands g below it with
    g = C (F_nom - Fn(g)), Fn the plant's contact model at depth g (solved here by bisection, independently); the
    gouge is that g to within the profile's sampling (the flank falls ~0.27 um per 1 um sample there)."""
    cfg, res, _ = traced
    C = 2.0e-3  # mm/N
    plant = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
    g = brentq(lambda x: x - C * (60.0 - plant.forces(x)[0]), 1e-6, 0.2)
    q = quasi_static_cut(cfg, res.s_grid, res.initial, _t_of_s(res), 2.0, drift=False)
    assert q["gouge_mm"] == pytest.approx(g, abs=1e-3)
    assert 0.05 < g < 0.07  # the gears' compliance alone misses the 0.05 mm target


def test_the_trace_is_the_simulators_run(traced):
    """Wrapping the law and the plant's step to record them changes nothing: the same metrics as simulate."""
    cfg, res, tr = traced
    plain = simulate(case_config("industrial", ["control.torque_scale.enabled=false"])).metrics
    for k in ("fn_max_N", "fn_nominal_settled_N", "gouge_max_mm", "feature_removed_vs_allowed"):
        assert res.metrics[k] == pytest.approx(plain[k], rel=1e-12), k
    assert len(tr["th1"]) == len(res.rec["t"])


def test_the_sine_is_gouged_where_its_flanks_pass_the_flats_level(traced):
    """The deepest cut below the flat's level lies within 0.3 mm of a point where the sine passes that level (a
    flank), not at a crest or a trough; and joint 1's motor stands still through most of the sine (no friction
    reversal sets it)."""
    cfg, res, tr = traced
    s_grid, before, after = res.s_grid, res.initial, res.profiles[0][1]
    h_d = res.metrics["path_height_mm"]
    w = cfg.workpiece
    face = (s_grid > w.chamfer_mm) & (s_grid < w.length_mm - w.chamfer_mm)
    depth = np.where(((before - after) > 1e-4) & (before > h_d) & face, h_d - after, -np.inf)
    assert depth.max() == pytest.approx(res.metrics["gouge_max_mm"], abs=1e-6)  # the metric's gouge
    s_worst = s_grid[int(np.argmax(depth))]
    f = cfg.workpiece.features[0]
    u = np.arcsin(h_d / f.amplitude_mm) / (2 * np.pi)
    crossings = [f.start_mm + f.wavelength_mm * (k + d) for k in (0, 1) for d in (0.5 - u, 1.0 + u)]
    assert min(abs(s_worst - c) for c in crossings) < 0.3, (s_worst, crossings)
    s = res.rec["s_mm"]
    on = (s > f.start_mm) & (s < f.end_mm)
    assert np.mean(np.abs(tr["thd1"][on]) < 1e-4) > 0.8
