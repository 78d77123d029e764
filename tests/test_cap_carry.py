"""The cap's regulation carried from one cap to the next (control.force_limit.cap_regulation_carry): on a 1-D toy
against the analytic fixed point, and on the industrial configuration with two features in one pass."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIGS

from controller.law import RobotState, _normal_mass, make_law
from hil_core.config_load import load_config

ROOT = Path(__file__).resolve().parent.parent
INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
# the regulation with a hold-off: the approach to each cap is left to the position loop for 0.15 s
REG = ["control.force_limit.cap_regulation_per_s=10", "control.force_limit.cap_regulation_after_s=0.15"]
CARRY = [*REG, "control.force_limit.cap_regulation_carry=1"]
K_N_PER_M, PUSH_N, KT_ERROR = 0.17e6, -0.5, -0.003  # the spring, what else pushes the tool, the drive's error
CAPS_S = ((0.0, 1.0), (1.3, 2.3))  # the path deep in the spring (the limit in charge) over these; shallow between


def _two_caps(overrides):
    """force_limit's cap alone along n on a linear spring (tests/test_robust_laws.py's toy): a tool of the normal mass
    under the law's position loop on the reference the cap returns and J^T F (the law's Fn_comp) through a drive off
    by KT_ERROR, with PUSH_N along n. The path is 1 mm into the spring over CAPS_S (the limit in charge) and at the
    nominal's depth (60 N, the path in charge: a flat) between. Returns (t, force, the law's correction, learnt) per
    cycle and the law."""
    cfg = load_config(CONFIGS / INDUSTRIAL, list(overrides))
    law, m = make_law(cfg), _normal_mass(cfg)
    law.sensor_delay_s, law.ripple_gain = 0.0, 0.0  # the limit fixed at F_nmax - margin_N
    T, sub, k = cfg.control.period_s, 20, K_N_PER_M
    z_s = 0.6
    z, v = z_s + 60.0 / k, 0.0
    cmd_prev = cmd = (0.0, 0.0)
    rows = []
    for i in range(int(round(CAPS_S[-1][1] / T))):
        t = i * T
        deep = any(a <= t < b for a, b in CAPS_S)
        zd = z_s + (3e-3 if deep else 60.0 / k)
        F = k * max(z - z_s, 0.0)
        dz, dv, da, w, F_comp = law._shift(RobotState(t, 0.3, 1.2, 0.0, 0.0, F, 0.0), T, z, v, zd, 0.0, F)
        law._engaged = w
        cmd_prev, cmd = cmd, (cfg.control.kp * (zd + dz - z) + cfg.control.kv * (dv - v) + da, F_comp)
        a_cmd, f_comp = cmd_prev if i > 0 else cmd
        for _ in range(sub):
            F = k * max(z - z_s, 0.0)
            v += (a_cmd + ((1.0 + KT_ERROR) * f_comp - F + PUSH_N) / m) * T / sub
            z += v * T / sub
        rows.append((t, k * max(z - z_s, 0.0), law.cap_correction_N, law.cap_learned_N))
    return np.array(rows), law, m


def _correction_at_the_limit(law, m):
    """The analytic correction that holds F_lim at rest: m kp (S(F_lim + c) - S(F_lim)) + kt F_lim + push = 0, with S
    the law's contact model's depth for a force (the reference is the surface estimate plus S(F_lim + c), the surface
    estimate the tool less S(F))."""
    S_mm = law.model.depth_for_force(law.F_lim) - (KT_ERROR * law.F_lim + PUSH_N) / (m * law.kp) * 1e3
    return law.model.forces(S_mm)[0] - law.F_lim


def _mean(rows, a, b):
    sel = (rows[:, 0] >= a) & (rows[:, 0] < b)
    return float(rows[sel, 1].mean())


def _fixed_point_without_correction(law, m):
    """The cap's force at rest with no correction: m kp (S(F_lim) - S(F)) + push + kt F = 0."""
    from scipy.optimize import brentq

    def S(F):
        return law.model.depth_for_force(F) * 1e-3

    return brentq(lambda F: m * law.kp * (S(law.F_lim) - S(F)) + PUSH_N + KT_ERROR * F, 1.0, law.F_lim)


def test_the_first_cap_learns_the_analytic_correction_and_the_second_starts_from_it():
    """The first cap regulates itself to F_lim, and the correction it settled to, learnt when the path takes over
    (the path's bound takes the correction itself to 0 on the flat), is the analytic one within 1 %. The second cap:
    without the carry its approach (the regulation's 0.15 s hold-off) settles at the analytic fixed point of the
    uncorrected cap, ~0.83 F_lim; with the carry the correction is the learnt one from the entry, and the mean force
    is within 1 % of F_lim from 0.15 s after the entry on."""
    rows, law, m = _two_caps(CARRY)
    c_star = _correction_at_the_limit(law, m)
    assert 5.0 < c_star < law.cap_reg_push_N  # the toy needs a correction within the bound
    assert _mean(rows, 0.7, 1.0) == pytest.approx(law.F_lim, rel=0.01)
    flat = rows[(rows[:, 0] >= 1.05) & (rows[:, 0] < CAPS_S[1][0])]
    assert np.all(flat[:, 2] == 0.0)
    assert flat[-1, 3] == pytest.approx(c_star, rel=0.01)
    a = CAPS_S[1][0]
    assert _mean(rows, a + 0.15, a + 0.3) == pytest.approx(law.F_lim, rel=0.01)
    assert rows[(rows[:, 0] >= a + 0.01) & (rows[:, 0] < a + 0.15), 2].min() >= flat[-1, 3] - 1e-9
    plain, law_plain, _ = _two_caps(REG)
    F_fixed = _fixed_point_without_correction(law_plain, m)
    assert F_fixed < 0.9 * law_plain.F_lim
    assert _mean(plain, a + 0.12, a + 0.15) == pytest.approx(F_fixed, rel=0.03)
    assert _mean(plain, a + 0.15, a + 0.3) < 0.97 * law_plain.F_lim
    # both settle at the limit in the end
    assert _mean(plain, 2.1, 2.3) == pytest.approx(law.F_lim, rel=0.01)
    assert _mean(rows, 2.1, 2.3) == pytest.approx(law.F_lim, rel=0.01)


def test_carry_fraction_gain_and_the_floor_let_go_over_the_limit():
    """cap_regulation_carry scales the floor; cap_regulation_carry_gain averages the learnt value over caps
    (learnt += gain x (settled - learnt), exactly); a mean force over the limit lets the floor go for the rest of that
    cap (the back rate takes the correction under it); it is kept over a loss of contact."""
    rows, law, m = _two_caps([*REG, "control.force_limit.cap_regulation_carry=0.5",
                              "control.force_limit.cap_regulation_carry_gain=0.25"])
    c_star = _correction_at_the_limit(law, m)
    learnt_1 = rows[(rows[:, 0] >= 1.05) & (rows[:, 0] < 1.3)][-1, 3]
    assert learnt_1 == pytest.approx(0.25 * c_star, rel=0.03)
    a = CAPS_S[1][0]
    second = rows[(rows[:, 0] >= a + 0.02) & (rows[:, 0] < a + 0.15)]  # the floor within the hold-off
    assert np.all(second[:, 2] >= 0.5 * learnt_1 - 1e-9)
    # the next cap's end: gain x (what it settled to - learnt) more
    c2 = law._cap_settled_N  # the last cycle's, the limit in charge at the run's end
    assert c2 == pytest.approx(rows[-1, 2], rel=1e-12) and c2 == pytest.approx(c_star, rel=0.02)
    law._cap_learn()
    assert law.cap_learned_N == pytest.approx(learnt_1 + 0.25 * (c2 - learnt_1), rel=1e-9)
    # over the limit: the floor is let go
    law._cap_settled_N, law.cap_learned_N, law.cap_correction_N = None, 30.0, 30.0
    law._cap_since, law._t_prev = 0.0, 1.0
    law._F_cap_mean = law._F_cap_mean2 = law.F_lim + 5.0
    law.cap_reg_alpha = 0.0  # the mean held there
    law.zs, law._engaged = 0.6, 1.0
    law._cap_regulation(law.F_lim + 5.0, 1e-3, 0.6 + 1e-3)
    assert law._cap_carried
    assert law.cap_correction_N == pytest.approx(30.0 - law.cap_reg_back_rate * 5.0 * 1e-3, rel=1e-9)
    settled = law._cap_settled_N  # that cycle's correction, the limit in charge
    assert settled == pytest.approx(law.cap_correction_N, rel=1e-12)
    law.zs = None  # no contact: the correction goes, what this cap settled to is learnt (and kept)
    law._cap_regulation(0.0, 1e-3, 0.6)
    assert law.cap_correction_N == 0.0
    assert law.cap_learned_N == pytest.approx(30.0 + 0.25 * (settled - 30.0), rel=1e-12)


def test_a_correction_learnt_on_an_earlier_part_serves_the_first_cap():
    """cap_regulation_learned_N: the carried value at the run's start (an earlier part's): the first cap then holds
    F_lim from 0.15 s after its entry, as the second one does with the carry; without it that window sits lower."""
    _, law, m = _two_caps(REG)
    c_star = _correction_at_the_limit(law, m)
    given, _, _ = _two_caps([*CARRY, f"control.force_limit.cap_regulation_learned_N={c_star:.3f}"])
    plain, _, _ = _two_caps(REG)
    assert _mean(given, 0.15, 0.3) == pytest.approx(law.F_lim, rel=0.01)
    assert _mean(plain, 0.15, 0.3) < 0.97 * law.F_lim


def test_off_by_default_and_bad_values_exit_2_naming_the_key(tmp_path):
    law = make_law(load_config(CONFIGS / INDUSTRIAL))
    assert law.cap_carry == 0.0 and law.cap_learned_N == 0.0
    for key, value in (("cap_regulation_carry", "-0.1"), ("cap_regulation_carry", "2"),
                       ("cap_regulation_carry_gain", "0"), ("cap_regulation_carry_gain", "1.5"),
                       ("cap_regulation_learned_N", "-1")):
        r = subprocess.run([sys.executable, "-m", "grind.cli", "sim", str(CONFIGS / INDUSTRIAL), "--set",
                            f"control.force_limit.{key}={value}", "--out", str(tmp_path / "o")],
                           capture_output=True, text=True, cwd=ROOT)
        assert r.returncode == 2, (key, value, r.stderr)
        assert key in r.stderr, r.stderr
