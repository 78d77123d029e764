"""control.force_limit.spindle_cancel: the spindle's periodic force cancelled by an adaptive feedforward along n
at its known frequency, learnt by LMS (controller/spindle_cancel.py; docs/robust_control.md, "The spindle's ripple
cancelled by an adaptive feedforward")."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest
from conftest import CONFIGS
from test_robust_laws import INDUSTRIAL, industrial

from controller.law import make_law
from controller.spindle_cancel import SpindleCancel
from grind.cli import main
from hil_core.config_load import load_config

KEY = "control.force_limit.spindle_cancel"
F_HZ, TS = 95.5, 1e-3


def _run_on_a_delay(delay_cycles: int, path_gain: float, phase_error_deg: float, gain_per_s: float, T_s: float,
                    D: complex = 0.03 - 0.01j, F0: float = 100.0):
    """A plant that is a pure delay of delay_cycles and a gain: the measured force F0 (1 + Re(D e^{jwt})) plus
    path_gain x the command delay_cycles ago. The canceller is told the path's phase off by phase_error_deg.
    Returns (a function giving the residual's complex amplitude, relative, over [t0, t0 + 4 periods), the canceller,
    the true G)."""
    w = 2.0 * math.pi * F_HZ
    phase = math.degrees(w * delay_cycles * TS)
    sc = SpindleCancel(F_HZ, TS, 1, gain_per_s, (path_gain, 1.0), (phase + phase_error_deg, 0.0), 1.0, 2.0)
    n = int(round(T_s / TS))
    cmds = np.zeros(n)  # cycle k's command, in the measurement from cycle k + delay_cycles (>= 1) on
    t = np.arange(n) * TS
    F = np.empty(n)
    for k in range(n):
        F[k] = F0 * (1.0 + (D * cmath.exp(1j * w * t[k])).real)
        if k >= delay_cycles:
            F[k] += path_gain * cmds[k - delay_cycles]
        cmds[k] = sc.command(t[k], F[k], TS)

    def residual(t0: float) -> complex:
        m = (t >= t0 - 1e-12) & (t < t0 + 4.0 / F_HZ - 1e-12)
        return complex(2.0 * np.mean((F[m] / F0 - 1.0) * np.exp(-1j * w * t[m])))

    return residual, sc, path_gain * cmath.exp(-1j * w * delay_cycles * TS)


def _predicted_rate(sc: SpindleCancel, G: complex) -> float:
    """The averaged LMS's rate: gain x Re(G_eff / G_told), G_eff = G x the 10 Hz mean's high-pass at w (the mean is
    updated with the sample before the excursion is taken: HP = 1 - a / (1 - (1 - a) e^{-jwT}))."""
    a = sc.alpha_mean
    hp = 1.0 - a / (1.0 - (1.0 - a) * cmath.exp(-1j * sc.w * TS))
    return sc.gain * (G * hp * sc.inv_path[0]).real


@pytest.mark.parametrize("delay_cycles,phase_error_deg", [(3, 0.0), (3, 60.0), (5, -45.0)])
def test_cancels_a_sinusoid_through_a_pure_delay_at_the_rate_the_phase_error_predicts(delay_cycles, phase_error_deg):
    """Through a pure delay (3 or 5 ms: 103 or 172 deg at 95.5 Hz) and a gain of 0.3, the residual at w decays as
    exp(-gain cos(phase error) t) (the averaged LMS, with the 10 Hz mean's high-pass): from 0.05 to 0.15 s at 20/s
    within 15 % of the prediction; after 1 s the command has converged to -D / G (amplitude and phase within 2 %)."""
    D = 0.03 - 0.01j
    residual, sc, G = _run_on_a_delay(delay_cycles, 0.3, phase_error_deg, 20.0, 1.0, D)
    rate = _predicted_rate(sc, G)
    assert rate > 0.0
    ratio = abs(residual(0.15)) / abs(residual(0.05))
    assert ratio == pytest.approx(math.exp(-rate * 0.1), rel=0.15)
    assert abs(residual(0.15)) < 0.5 * abs(D)
    assert abs(residual(0.95)) < 0.02 * abs(D)
    want = -D / G
    assert abs(sc.U[0] - want) < 0.02 * abs(want)


def test_diverges_when_the_phase_is_told_more_than_90_deg_off():
    """The LMS's stability condition: with the phase told 120 deg off, Re(G / G_told) < 0 and the residual grows
    (to the command's bound) instead of decaying."""
    D = 0.03 - 0.01j
    residual, sc, G = _run_on_a_delay(3, 0.3, 120.0, 20.0, 0.5, D)
    assert _predicted_rate(sc, G) < 0.0
    assert abs(residual(0.45)) > 2.0 * abs(D)


def test_no_command_without_contact_and_held_there():
    sc = SpindleCancel(F_HZ, TS, 1, 20.0, (0.3, 1.0), (0.0, 0.0), 0.2, 2.0)
    sc.U = [0.05 + 0.0j]
    assert sc.command(0.01, 1.0, TS) == 0.0 and sc.U == [0.05 + 0.0j]
    assert sc.command(0.02, 60.0, TS, weight=0.2) != 0.0 and sc.U == [0.05 + 0.0j]  # weight < 1/2: held


def test_a_transient_beyond_the_excursion_bound_is_not_learnt():
    """excursion_max: a reading 20 % off its mean (a feature's edge) leaves U as it was, one 5 % off moves it by
    gain dt 2 e e^{-jwt} / G exactly."""
    sc = SpindleCancel(F_HZ, TS, 1, 20.0, (0.3, 1.0), (30.0, 0.0), 0.2, 2.0, excursion_max=0.1)
    sc.command(0.0, 60.0, TS)  # the mean starts at 60 N
    U0 = sc.U[0]
    sc.command(TS, 75.0, TS)  # 75 N: (75 - 60.9) / 60.9 = 23 % over the mean
    assert sc.U[0] == U0
    F_mean = sc.F_mean
    t = 2 * TS
    sc.command(t, 63.0, TS)
    m = F_mean + sc.alpha_mean * (63.0 - F_mean)
    e = (63.0 - m) / m
    assert 0.0 < e < 0.1
    want = U0 - 20.0 * TS * 2.0 * e * cmath.exp(-1j * sc.w * t) / (0.3 * cmath.exp(-1j * math.radians(30.0)))
    assert abs(sc.U[0] - want) < 1e-12


def test_off_by_default_and_the_keys_reach_the_law():
    assert make_law(load_config(CONFIGS / INDUSTRIAL)).spindle_cancel is None
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [f"{KEY}=true", f"{KEY}_harmonics=1", f"{KEY}_gain_per_s=5",
                                                      f"{KEY}_path_gain=[0.3, 0.04]", f"{KEY}_at_cap_only=true"]))
    sc = law.spindle_cancel
    assert sc.harmonics == 1 and sc.gain == 5.0 and law.spindle_cancel_at_cap_only
    assert sc.w == pytest.approx(2.0 * math.pi * 95.49, rel=1e-3)  # the wheel: 30 m/s over pi x 100 mm


# what docs/robust_control.md measured (tools/spindle_path.py on the 1 mm lump, the industrial configuration)
MEASURED = [f"{KEY}=true", f"{KEY}_harmonics=1", f"{KEY}_path_gain=[0.3, 0.04]",
            f"{KEY}_path_phase_deg=[-105, -135]", f"{KEY}_gain_per_s=5", f"{KEY}_at_cap_only=true"]


def test_lump_cut_deeper_at_the_cap_with_the_ripple_cancelled():
    """On the industrial configuration's 1 mm lump, the cancellation at the cap takes the removal from 0.82 to
    0.88-0.90 with the peak still under 1.03 F_nmax (not the 0.95 target: the cap's mean still sags along the top)."""
    base = industrial("lump 1 mm")
    m = industrial("lump 1 mm", *MEASURED)
    assert m["feature_removed_vs_allowed"] > base["feature_removed_vs_allowed"] + 0.04
    assert m["fn_max_N"] <= 1.03 * 150.0


@pytest.mark.parametrize("key,value", [
    ("spindle_cancel", "maybe"), ("spindle_cancel_gain_per_s", "0"), ("spindle_cancel_harmonics", "3"),
    ("spindle_cancel_path_gain", "[0, 1]"), ("spindle_cancel_path_phase_deg", "[1000, 0]"),
    ("spindle_cancel_max_pct", "0"), ("spindle_cancel_excursion_max_pct", "0"), ("spindle_cancel_frequency_hz", "-1"),
    ("spindle_cancel_at_cap_only", "x"),
])
def test_cli_names_the_bad_spindle_cancel_keys(key, value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"control.force_limit.{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert key in err and len(err.strip().splitlines()) == 1
