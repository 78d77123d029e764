import numpy as np
import pytest
from conftest import CONFIGS

from grind.analyze import analyze, discrete_loop, largest_stable_kn, spectral_radius
from grind.cli import main
from hil_core.config_load import load_config


def test_reports_the_design_notes_quantities():
    a = analyze(load_config(str(CONFIGS / "paper_case3_lump_1mm.yaml")))
    assert a["effective_normal_mass_kg"] == pytest.approx(0.94, abs=0.01)
    b = a["branches"]["nominal_cut"]
    assert b["contact_stiffness_N_per_m"] == pytest.approx(3e5, rel=0.03)
    assert b["kn_on"]["continuous_omega_rad_s"] == pytest.approx(1800, rel=0.03)
    assert b["kn_on"]["continuous_damping_ratio"] == pytest.approx(0.03, abs=0.005)
    # the paper's kn = 10 is an unstable branch at 1 kHz with one cycle of delay; kn = 0 is fine
    assert not b["kn_on"]["stable"] and b["kn_off"]["stable"]
    assert 0.5 < b["largest_stable_kn"] < 3.0


def test_faster_control_admits_a_larger_kn():
    m, k, kp, kv = 0.94, 3e5, 1e4, 100.0
    slow = largest_stable_kn(m, k, kp, kv, 1e-3, 1)
    fast = largest_stable_kn(m, k, kp, kv, 1e-4, 1)
    assert fast > 2 * slow
    assert largest_stable_kn(m, k, kp, kv, 1e-3, 0) > slow  # removing the delay helps too


def test_discretisation_matches_simulated_free_response():
    """No control, no delay: the sampled loop must equal the exact mass-spring solution."""
    m, k, T = 1.0, 400.0, 1e-3
    A = discrete_loop(m, k, 0.0, 0.0, 1.0, T, 0)  # kn = 1 cancels the tau_bar term: u = -0 x
    x = np.array([1e-3, 0.0])
    for _ in range(100):
        x = A @ x
    assert x[0] == pytest.approx(1e-3 * np.cos(20.0 * 0.1), rel=1e-9)
    assert spectral_radius(A) == pytest.approx(1.0, abs=1e-9)


def test_cli_prints_a_report(capsys):
    assert main(["analyze", str(CONFIGS / "case3_1khz_tuned.yaml")]) == 0
    out = capsys.readouterr().out
    assert "largest stable kn" in out and "stable" in out


def test_the_loops_phase_margin_is_the_analytic_one_for_a_mass_under_pd():
    """A unit mass under u = -(kp x + kv v), kp 1e4, kv 100, sampled at 1 kHz: continuous L = (kv s + kp) / s^2 crosses
    1 at w^2 = (kv^2 + sqrt(kv^4 + 4 kp^2)) / 2 (127.2 rad/s) with atan(kv w / kp) = 51.83 deg; the hold takes w T / 2
    more and each period of command delay w T (48.2 and 40.9 deg)."""
    import math

    from grind.analyze import loop_phase_margin_deg

    kp, kv, T = 1e4, 100.0, 1e-3
    w = math.sqrt((kv * kv + math.sqrt(kv ** 4 + 4.0 * kp * kp)) / 2.0)
    pm = math.degrees(math.atan(kv * w / kp))
    assert w == pytest.approx(127.2, abs=0.1) and pm == pytest.approx(51.83, abs=0.01)
    for delay, lag in ((0, 0.5), (1, 1.5)):
        got = loop_phase_margin_deg(1.0, 0.0, T, delay, 0, Kx=-kp, Kv=-kv, Kxs=0.0)
        assert got == pytest.approx(pm - math.degrees(lag * w * T), abs=0.2)


@pytest.mark.parametrize("delay", [1, 2])
def test_the_cap_gains_prediction_gives_back_the_phase_the_readings_age_takes(delay):
    """force_limit at the cap with cap_gain 3: through the reading's age the gain costs phase; with the depth predicted
    (cap_gain_prediction 1) the margin is the gain-1 loop's within ~2 deg, and the gain with 45 deg is larger."""
    def cap(*o):
        a = analyze(load_config(CONFIGS / "case3_1khz_force_limit_industrial.yaml",
                                [f"plant.command_delay_cycles={delay}", *o]))
        return a["limit_loop"]["cap_loop"][f"delay_{delay}"]

    plain, gained = cap(), cap("control.force_limit.cap_gain=3")
    predicted = cap("control.force_limit.cap_gain=3", "control.force_limit.cap_gain_prediction=1")
    assert gained["phase_margin_deg"] < plain["phase_margin_deg"] - 4.0
    assert predicted["phase_margin_deg"] > gained["phase_margin_deg"] + 3.0
    assert predicted["phase_margin_deg"] == pytest.approx(plain["phase_margin_deg"], abs=2.0)
    assert predicted["largest_cap_gain_45deg"] > 1.5 * predicted["largest_cap_gain_45deg_unpredicted"]
