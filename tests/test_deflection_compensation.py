"""control.force_limit.deflection_compensation: the path moved into the part by a fraction of the gears' deflection
under the force a feature adds (n^T J K^-1 J^T (n + r t) x (Fn - F_nom)), which the motor-side encoders do not see
(docs/robust_control.md, "The gears' deflection on a lump, and the touch-off's transient")."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import CONFIGS, NO_HANDOVER_BLEED
from test_robust_laws import F_NOM, GEARS, INDUSTRIAL, industrial, run, target_met

from controller.law import RobotState, make_law
from grind.cli import main
from hil_core.arm import jacobian
from hil_core.config_load import load_config

KEY = "control.force_limit.deflection_compensation"
TOUCH = "control.registration.touch_integral_push_N"
# the 0.1 mm lump moved past the touch-off's transient: a 45 mm part, the lump centred at 30 mm (its rising flank at
# 25 mm, 17 mm after the lead-in's end), so the tool meets it in steady contact
LATE_LUMP = ["scenario.passes=1", "workpiece.length_mm=45",
             "workpiece.features=[{kind: lump, center_mm: 30.0, height_mm: 0.1, width_mm: 10.0, edge_mm: 3.0}]"]


def _law(gain, *extra):
    return make_law(load_config(CONFIGS / INDUSTRIAL, [GEARS, f"{KEY}={gain}", *extra]))


@pytest.mark.parametrize("gain", [0.5, 0.7, 1.0])
def test_advance_is_the_deflection_under_the_force_over_the_nominal(gain):
    """gain x n^T J K^-1 J^T (n + r t) x (Fn - F_nom) within 1e-12 m (J the model's Jacobian, K the identified gears,
    r the cut's measured Ft / Fn), none at or below the nominal, capped at deflection_max_excess_N of excess, none
    before the touch-off has registered the part."""
    law = _law(gain)
    reg, k, q1, q2 = law.registration, (85000.0, 28000.0), 0.4, 1.1
    t = law.timeline.total_s / 2
    assert law._deflection_advance(RobotState(t, q1, q2, 0.0, 0.0, 75.0, 26.25), 75.0) == 0.0  # not registered
    reg.registered = True
    for _ in range(2000):  # firm contact: the tangential proportion settles at 0.35 (the release's own estimate)
        law._release(RobotState(t, q1, q2, 0.0, 0.0, 60.0, 21.0), 60.0)
    r = law._ft_ratio
    assert r == pytest.approx(0.35, rel=1e-6)
    J = np.array(jacobian(law.arm, q1, q2)).reshape(2, 2)
    c_n = (J @ np.diag([1.0 / k[0], 1.0 / k[1]]) @ J.T @ np.array([1.0, r]))[0]  # n = (1, 0), t = (0, 1)
    assert c_n > 1e-6  # m/N: um per N, the size that matters on a 0.1 mm lump
    for Fn, excess in ((75.0, 15.0), (F_NOM + 5.0, 5.0), (F_NOM, 0.0), (40.0, 0.0), (130.0, 20.0)):
        got = law._deflection_advance(RobotState(t, q1, q2, 0.0, 0.0, Fn, r * Fn), Fn)
        assert got == pytest.approx(gain * c_n * excess, abs=1e-12), Fn
    law.deflection_max_excess_N = 40.0
    got = law._deflection_advance(RobotState(t, q1, q2, 0.0, 0.0, 130.0, r * 130.0), 130.0)
    assert got == pytest.approx(gain * c_n * 40.0, abs=1e-12)


def test_off_by_default_and_never_moves_the_path(monkeypatch):
    """Off by default: on the industrial configuration's 0.1 mm lump the path is never advanced, though the force
    passes the nominal by more than 10 N with the part registered (where the key, on, would advance it)."""
    import grind.sim as gs

    assert make_law(load_config(CONFIGS / INDUSTRIAL)).deflection_gain == 0.0
    seen, make = [], gs.make_law

    def recording(cfg):
        law = make(cfg)
        shift = law._shift

        def traced(s, dt, z, vz, zd, vzd, Fn):
            out = shift(s, dt, z, vz, zd, vzd, Fn)
            seen.append((law.advance_m, Fn, law.registration.registered))
            return out

        law._shift = traced
        return law

    monkeypatch.setattr(gs, "make_law", recording)
    industrial("lump 0.1 mm")
    assert seen and all(a == 0.0 for a, _, _ in seen)
    assert any(reg and Fn > F_NOM + 10.0 for _, Fn, reg in seen)


def test_lump_in_steady_contact_is_cut_flat_with_the_advance():
    """The 0.1 mm lump met in steady contact (past the touch-off's transient): without the key the gears' unseen
    deflection on the ~20 N it adds leaves it cut ~10 % short (0.894); with 0.7 of it, within 5 % (0.997), and the
    peak, nominal, contact and gouge targets stay met. As measured, without the hand-over bleed (with it the advance
    cuts 0.962 and gouges 0.052 mm)."""
    base = run(INDUSTRIAL, *LATE_LUMP, *NO_HANDOVER_BLEED).metrics
    assert not target_met(base, "removal", "lump 0.1 mm")
    assert base["feature_removed_vs_allowed"] < 0.92
    m = run(INDUSTRIAL, *LATE_LUMP, f"{KEY}=0.7", *NO_HANDOVER_BLEED).metrics
    for target in ("removal", "peak", "nominal", "contact", "gouge"):
        assert target_met(m, target, "lump 0.1 mm"), target


@pytest.mark.xfail(strict=True, reason="the target case's lump starts 2 mm after the touch-off's end: the position "
                   "integral wound up by the touch-off lets go while the lump passes (the tool 68 um past its path "
                   "before it, ~30 um behind on it); the advance takes the removal 0.758 -> 0.865 only")
def test_target_lump_removal_with_the_advance():
    assert target_met(industrial("lump 0.1 mm", f"{KEY}=0.7"), "removal", "lump 0.1 mm")


@pytest.mark.parametrize("overrides", [
    [f"{KEY}=-0.1"], [f"{KEY}=1.6"], [f"{KEY}=lots"],
    ["control.force_limit.deflection_max_excess_N=0"],
    ["control.force_limit.gear_stiffness_Nm_per_rad=null", f"{KEY}=0.7"],
    [f"{TOUCH}=0"], [f"{TOUCH}=-1"], [f"{TOUCH}=soft"],
])
def test_cli_names_the_bad_deflection_keys(overrides, capsys):
    args = ["sim", str(CONFIGS / INDUSTRIAL)]
    for o in overrides:
        args += ["--set", o]
    assert main(args) == 2
    err = capsys.readouterr().err
    name = overrides[-1].split("=")[0]
    assert name in err and len(err.strip().splitlines()) == 1



def test_touch_off_push_is_bounded_until_the_registration():
    """touch_integral_push_N: until the part is registered the integral's push along n (ki x its normal part, times
    the normal effective mass) stops at the bound under a constant error behind the path, its tangential part and a
    pull back are integrated as ever; once registered it integrates past the bound (ki dt x the error per cycle)."""
    from controller.law import _normal_mass

    cfg = load_config(CONFIGS / INDUSTRIAL, [f"{TOUCH}=1.5"])
    law, m_n, dt = make_law(cfg), _normal_mass(cfg), 1e-3
    assert law.touch_push_limit_mps2 == pytest.approx(1.5 / m_n, rel=1e-12)
    n_x, n_y = law.frame.nx, law.frame.ny
    e_n, e_t = 80e-6, 10e-6  # the tool 80 um behind its path along n, 10 um along the surface
    ex, ey = e_n * n_x - e_t * n_y, e_n * n_y + e_t * n_x
    for _ in range(2000):  # 2 s: unbounded, ki x 2 s x 80 um = 3.2 N-equivalent
        ax, ay = law._position_integral(ex, ey, dt)
    push_N = (ax * n_x + ay * n_y) * m_n
    assert push_N == pytest.approx(1.5, rel=1e-9)
    tang = -ax * n_y + ay * n_x
    assert tang == pytest.approx(law.ki * e_t * 2000 * dt, rel=1e-9)  # along the surface: as ever
    for _ in range(100):  # a pull back takes it under the bound at the integral's own rate
        ax, ay = law._position_integral(-ex, -ey, dt)
    assert (ax * n_x + ay * n_y) * m_n == pytest.approx(1.5 - law.ki * e_n * 100 * dt * m_n, rel=1e-9)
    law.registration.registered = True
    before = law._ix * n_x + law._iy * n_y
    for _ in range(500):  # (0.5 s: under position_integral_limit_N)
        ax, ay = law._position_integral(ex, ey, dt)
    assert (law._ix * n_x + law._iy * n_y) - before == pytest.approx(e_n * 500 * dt, rel=1e-9)
    assert (ax * n_x + ay * n_y) * m_n > 1.5


def test_touch_off_push_bound_off_by_default():
    law = make_law(load_config(CONFIGS / INDUSTRIAL))
    assert law.touch_push_limit_mps2 is None


# the combination that meets every target of the 0.1 mm lump on the industrial preset (docs/robust_control.md): the
# touch-off's push bounded, the advance, and no integral push at the cap (integral_push_limit_N high enough to bound
# nothing but the cap's "none of it pushes in")
# Measured with J^T F sent whole (control.torque_scale off): with the shipped 98 % the combination's removal reads
# 0.939 and the pit's nominal 62.6 N
WHOLE = "control.torque_scale.enabled=false"
LUMP_SET = [f"{TOUCH}=1.5", f"{KEY}=0.7", "control.force_limit.integral_push_limit_N=30", WHOLE]


def test_target_lump_met_with_the_bounded_touch_off_push_and_the_advance():
    """With the three keys the 0.1 mm lump meets its five targets (removal 0.975 against 0.758; the bounded push alone
    0.897), but by timing: the cut-short touch-off's integral carries the tool past its path just as the lump comes.
    The same lump in steady contact (at 30 mm) is cut short with them (0.898), where the advance alone meets it."""
    m = industrial("lump 0.1 mm", *LUMP_SET)
    for target in ("removal", "peak", "nominal", "contact", "gouge"):
        assert target_met(m, target, "lump 0.1 mm"), target
    assert not target_met(industrial("lump 0.1 mm", f"{TOUCH}=1.5", WHOLE), "removal", "lump 0.1 mm")
    late = run(INDUSTRIAL, *LATE_LUMP, *LUMP_SET).metrics
    assert not target_met(late, "removal", "lump 0.1 mm")


@pytest.mark.parametrize("case,target", [("pit 1 mm", "nominal"), ("step 0.6 mm", "peak")])
def test_the_lump_set_costs_the_pits_nominal_and_the_steps_peak(case, target):
    """What keeps the combination off: the pit's nominal (63.2 N) and the step's peak (1.031 F_nmax), met without it,
    are missed by a hair with it (the touch-off slower with the bounded push, p5 of the flats ~40 N)."""
    assert target_met(industrial(case, WHOLE), target, case)
    assert not target_met(industrial(case, *LUMP_SET), target, case)
