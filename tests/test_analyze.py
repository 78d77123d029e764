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
