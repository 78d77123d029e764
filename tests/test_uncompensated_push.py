"""control.force_limit.release_uncompensated_scale: at a detected fall (release_rate_N_per_s) the push the position
integral carries along n for the contact force J^T F leaves uncompensated ((1 - f) F_nom, f =
control.torque_scale.force_compensation_fraction) taken out of it at once (docs/robust_control.md, "The position
loop's push for the uncompensated share taken out at the near wall")."""

import numpy as np
import pytest
from conftest import CONFIGS, sim_refusal_err
from test_robust_laws import F_NMAX, F_NOM, INDUSTRIAL, RATE, industrial

from controller.law import ForceLimitLaw, RobotState, make_law
from controller.law_kernel import task_torque
from hil_core.arm import arm_terms, inverse_kinematics, jacobian, mass_matrix
from hil_core.config_load import load_config

KEY = "control.force_limit.release_uncompensated_scale"
Q1, Q2 = 0.3, 1.2


def _law(*overrides):
    law = make_law(load_config(CONFIGS / INDUSTRIAL, list(overrides)))
    law.registration.registered = True
    return law


def _lambda(law, q1, q2):
    """The nominal arm's task-space inertia J^-T M J^-1 at q (numpy)."""
    J = np.array(jacobian(law.arm, q1, q2)).reshape(2, 2)
    m11, m12, m22 = mass_matrix(law.arm, q2)
    Ji = np.linalg.inv(J)
    return Ji.T @ np.array([[m11, m12], [m12, m22]]) @ Ji


def _normal_push(law, q1, q2):
    """The normal force eq. 9 commands for the integral's acceleration term alone (numpy: n^T Lambda ki I)."""
    n = np.array([law.frame.nx, law.frame.ny])
    return float(n @ _lambda(law, q1, q2) @ (law.ki * np.array([law._ix, law._iy])))


def test_normal_stiffness_is_the_force_eq_9_commands_per_m_along_n():
    """kp n^T Lambda n: eq. 9's torque for a reference moved du along n (at rest), as a task force J^-T dtau,
    has the normal component k_n du; and Lambda from numpy's inverse gives the same."""
    law = _law()
    n = np.array([law.frame.nx, law.frame.ny])
    k_n = law.normal_stiffness_N_per_m(Q1, Q2)
    assert k_n == pytest.approx(law.kp * float(n @ _lambda(law, Q1, Q2) @ n), rel=1e-12)
    terms = arm_terms(law._arm_c, Q1, Q2, 0.0, 0.0)
    x, y = terms[0], terms[1]
    du = 1e-4
    t0 = np.array(task_torque(terms, (x, y, 0.0, 0.0, 0.0, 0.0), law.kp, law.kv))
    t1 = np.array(task_torque(terms, (x + n[0] * du, y + n[1] * du, 0.0, 0.0, 0.0, 0.0), law.kp, law.kv))
    J = np.array(jacobian(law.arm, Q1, Q2)).reshape(2, 2)
    F = np.linalg.solve(J.T, t1 - t0)
    assert float(n @ F) == pytest.approx(k_n * du, rel=1e-9)
    cfg = load_config(CONFIGS / INDUSTRIAL)
    d = cfg.control.desired
    q1, q2 = inverse_kinematics(law.arm, d.x_m, d.y_m, d.elbow)
    assert law.normal_stiffness_N_per_m(q1, q2) == pytest.approx(14.6e3, rel=0.01)  # at the working pose (1.46 kg)


@pytest.mark.parametrize("fraction,scale,push_N,expected_N", [
    (0.96, 1.0, 5.0, 5.0 - 0.04 * F_NOM),  # all of (1 - f) F_nom
    (0.96, 0.5, 5.0, 5.0 - 0.02 * F_NOM),  # that fraction of it
    (0.96, 1.0, 1.0, 0.0),  # at most all of the push in: not past none
    (0.96, 1.0, -1.0, -1.0),  # a pull-back is left alone
    (1.0, 1.0, 5.0, 5.0),  # nothing left uncompensated
])
def test_fall_takes_the_uncompensated_push_out_of_the_integral(fraction, scale, push_N, expected_N):
    law = _law(RATE, f"control.torque_scale.force_compensation_fraction={fraction}", f"{KEY}={scale}")
    n = np.array([law.frame.nx, law.frame.ny])
    lam = _lambda(law, Q1, Q2)
    t = np.array([-n[1], n[0]])
    # an integral with a tangential part too, scaled so its normal push is push_N
    v = n + 0.3 * t
    c = push_N / float(n @ lam @ (law.ki * v))
    law._ix, law._iy = c * v
    assert _normal_push(law, Q1, Q2) == pytest.approx(push_N, rel=1e-12)
    law._take_uncompensated_push(RobotState(1.0, Q1, Q2, 0.0, 0.0, 0.0, 0.0))
    assert _normal_push(law, Q1, Q2) == pytest.approx(expected_N, abs=1e-9)
    assert law.integral_normal_push_N(Q1, Q2) == pytest.approx(expected_N, abs=1e-9)


def test_the_push_is_taken_at_a_falls_first_cycle_only(monkeypatch):
    """Taken where a fall starts (the cycle _surface_falls turns true), not again while it lasts; again at the next."""
    law = _law(RATE, "control.torque_scale.force_compensation_fraction=0.96", f"{KEY}=1")
    taken = []
    monkeypatch.setattr(ForceLimitLaw, "_take_uncompensated_push", lambda self, s: taken.append(s.t))
    falls = [False, True, True, False, True]
    it = iter(falls)
    monkeypatch.setattr(ForceLimitLaw, "_surface_falls", lambda self, t, Fn, dt, w: next(it))
    for k in range(len(falls)):
        law._shift(RobotState(1.0 + k * law.period, Q1, Q2, 0.0, 0.0, 40.0, 14.0), law.period, 0.6, 0.0, 0.6001, 0.0,
                   40.0)
    assert taken == pytest.approx([1.0 + law.period, 1.0 + 4 * law.period])


def test_off_by_default_and_the_preset_as_it_was():
    """Default 0: the shipped configuration takes nothing out (its pit as before)."""
    law = _law()
    assert law.release_uncompensated_scale == 0.0


@pytest.mark.xfail(strict=True, reason="measured 0.066 mm with the key as without it: the push is ~2.4 N against "
               "the ~50 N J^T F and the gears' ~60 N, and in the ~6 ms the wall takes it moves the motors ~2 um; the "
               "near wall's gouge at f = 0.96 is the fall's detection dropping out for 4 cycles mid-wall (the reading "
               "falls at 3-4 kN/s, under the 4.5 kN/s threshold) and the flat cut 6 um lower before it "
               "(docs/robust_control.md)")
def test_uncompensated_push_taken_out_meets_the_pits_gouge_at_96_percent():
    m = industrial("pit 1 mm", "control.torque_scale.force_compensation_fraction=0.96", f"{KEY}=1")
    assert m["fn_max_N"] <= 1.03 * F_NMAX
    assert m["gouge_max_mm"] <= 0.05


@pytest.mark.parametrize("overrides,key", [
    ([RATE, f"{KEY}=-0.1"], KEY),
    ([RATE, f"{KEY}=1.5"], KEY),
    ([RATE, f"{KEY}=half"], KEY),
    # inert without what it acts on: refused, not silently ignored
    (["control.force_limit.release_rate_N_per_s=null", f"{KEY}=1"], KEY),
    ([RATE, "control.position_integral_rad_s=0", f"{KEY}=1"], KEY),
])
def test_cli_names_the_bad_uncompensated_keys(overrides, key, capsys):
    err = sim_refusal_err(CONFIGS / INDUSTRIAL, overrides, capsys)
    assert key in err and len(err.strip().splitlines()) == 1
