"""The drives' torque scale (controller/torque_scale.py, `control.torque_scale`): the fit against the analytic
slope of a sliding joint's torque balance, its freezes, and a 1-D cap whose steady force is known in closed form
with and without the scale divided out."""

from __future__ import annotations

import math
import random

import pytest
from conftest import CONFIGS

from controller.law import make_law
from controller.torque_scale import TorqueScaleEstimate
from grind.cli import main
from hil_core.config_load import load_config

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
DT = 1e-3


def _feed(est, s_true, *, T=1.0, qd=0.01, Fn=100.0, c=-1.3, noise=0.0, seed=1):
    """A joint sliding one way at qd, its command ramping with the contact force (0 -> 40 Nm over T): the balance
    s u = y - c (c: friction + the gravity model's error, constant while it slides), y = h + J^T F as measured."""
    rng = random.Random(seed)
    for k in range(int(T / DT)):
        tau_law = 40.0 * k * DT / T + 5.0
        u, _ = est.command(tau_law, 0.0)
        y = s_true * u + c + rng.gauss(0.0, noise)
        est.update(Fn, qd, qd, y, 0.0)


@pytest.mark.parametrize("s_true", [0.95, 0.97, 1.03, 1.05])
def test_fit_converges_to_the_drives_scale(s_true):
    # exact data: the weighted least-squares slope of y on u is s_true; the estimate moves at most 0.2/s, so it is
    # there once |s_true - 1| / 0.2 (<= 0.25 s) has passed after the excitation threshold
    est = TorqueScaleEstimate(period_s=DT, rate_per_s=0.2, min_excitation_Nm=0.5, time_constant_s=1.0)
    _feed(est, s_true, T=1.0)
    assert est.scale[0] == pytest.approx(s_true, abs=1e-3)
    # with the F/T's noise (0.25 N rms x a 0.3 m lever: 0.075 Nm) within 0.3 %
    est = TorqueScaleEstimate(period_s=DT, rate_per_s=0.2)
    _feed(est, s_true, T=1.0, noise=0.075)
    assert est.scale[0] == pytest.approx(s_true, abs=3e-3)


def test_frozen_where_the_balance_says_nothing():
    # a sticking joint (qd = 0), no contact, a joint moving fast, and a steady force: the estimate stays at 1
    for kw in (dict(qd=0.0), dict(Fn=2.0), dict(qd=0.5)):
        est = TorqueScaleEstimate(period_s=DT, rate_per_s=0.2)
        _feed(est, 1.04, **kw)
        assert est.scale[0] == 1.0 and est.updates[0] == 0
    est = TorqueScaleEstimate(period_s=DT, rate_per_s=0.2, min_excitation_Nm=0.5)
    for _ in range(1000):  # a flat: the torque's spread 0.1 Nm (noise) under the 0.5 Nm threshold
        u, _ = est.command(20.0 + random.gauss(0.0, 0.1), 0.0)
        est.update(60.0, 0.01, 0.01, 1.04 * u, 0.0)
    assert est.scale[0] == 1.0
    # bounded: a fit of 1.3 is taken as 1 + max_error_pct
    est = TorqueScaleEstimate(period_s=DT, rate_per_s=1.0, max_error_pct=10.0)
    _feed(est, 1.3)
    assert est.scale[0] == pytest.approx(1.10)


def test_a_joint_that_turns_restarts_its_window():
    # sliding one way then the other the friction's sign flips (c -> -c): one fit over both would be biased, the
    # restarted window is not
    est = TorqueScaleEstimate(period_s=DT, rate_per_s=0.5, time_constant_s=1.0)
    _feed(est, 0.96, qd=0.01, c=-1.0, T=0.5)
    _feed(est, 0.96, qd=-0.01, c=+1.0, T=0.5)
    assert est.scale[0] == pytest.approx(0.96, abs=1e-3)


def _cap_1d(s_true, est=None, *, T=1.5, v_surf=0.0, fc=0.0, F_lim0=150.0, F_lim1=150.0, ramp_s=1.0, m=5.0,
            kp=1e4, kv=100.0, k_c=1.25e6, sub=10):
    """The cap in 1-D: a tool of mass m on a contact spring k_c whose surface moves at v_surf (< 0: advancing, the
    tool sliding back against Coulomb friction fc); the reference at the surface estimated from the measured force
    plus F_lim / k_c, the measured force compensated (J^T F with J = 1); the drive delivers s_true x the command."""
    z = v = 0.0
    zs = -F_lim0 / k_c
    out = []
    for k in range(int(T / DT)):
        t = k * DT
        F = k_c * max(z - zs, 0.0)
        F_lim = F_lim0 + (F_lim1 - F_lim0) * min(t / ramp_s, 1.0)
        z_ref = (z - F / k_c) + F_lim / k_c
        u = m * (kp * (z_ref - z) + kv * (v_surf - v)) + F
        if est is not None:
            est.update(F, v, 0.0, F, 0.0)
            u, _ = est.command(u, 0.0)
        h = DT / sub
        for _ in range(sub):
            F = k_c * max(z - zs, 0.0)
            f = -fc * math.copysign(1.0, v) if v != 0.0 else 0.0
            v += (s_true * u - F + f) / m * h
            z += v * h
            zs += v_surf * h
        out.append((t, F, F_lim, est.scale[0] if est is not None else 1.0))
    return out


def test_cap_steady_force_with_and_without_the_scale():
    # at the cap the contact force is compensated, so the position loop alone holds the depth: s (m kp (F_lim - F) /
    # k_c + F) = F, i.e. F = s g F_lim / (1 - s + s g) with g = m kp / k_c (0.04 here: a push of 1 N is 25 N). A
    # drive 3 % weak holds the cap at 0.564 F_lim, one 3 % strong at 3.68 F_lim; past s = 1 / (1 - g) (+4.2 %)
    # there is no fixed point at all. With the scale divided out the cap holds F_lim.
    g = 5.0 * 1e4 / 1.25e6
    for s in (0.97, 1.03):
        F_end = _cap_1d(s)[-1][1]
        assert F_end == pytest.approx(s * g * 150.0 / (1.0 - s + s * g), rel=1e-3)
        known = TorqueScaleEstimate(period_s=DT, initial_scale=(s, 1.0), adapt=False)
        assert _cap_1d(s, known)[-1][1] == pytest.approx(150.0, rel=1e-4)
    assert _cap_1d(1.0 / (1.0 - g) + 0.01, T=1.0)[-1][1] > 1e4  # runs away


def _cap_1d_fraction(s_true, f, *, T=1.5, m=5.0, kp=1e4, kv=100.0, k_c=1.25e6, F_lim=150.0):
    """_cap_1d with the scale known and J^T F sent as f x the measured force, through the law's own estimate class."""
    est = TorqueScaleEstimate(period_s=DT, initial_scale=(s_true, 1.0), adapt=False, force_compensation_fraction=f)
    z = v = 0.0
    zs = -F_lim / k_c
    for _ in range(int(T / DT)):
        F = k_c * max(z - zs, 0.0)
        u = m * (kp * (F_lim - F) / k_c - kv * v) + est.force_compensation_fraction * F
        u, _ = est.command(u, 0.0)
        for _ in range(10):
            F = k_c * max(z - zs, 0.0)
            v += (s_true * u - F) / m * (DT / 10)
            z += v * (DT / 10)
    return F


def test_a_fraction_of_the_force_compensated_gives_the_cap_a_fixed_point():
    # with the scale divided out and J^T F sent at f: g (F_lim - F) + f F = F, F = g F_lim / (1 - f + g): f = 0.96
    # holds 0.5 F_lim in this frictionless 1-D (g = 0.04), whatever the drive's error; f = 1 holds F_lim
    g = 5.0 * 1e4 / 1.25e6
    for s in (0.95, 1.05):
        assert _cap_1d_fraction(s, 0.96) == pytest.approx(g * 150.0 / (1.0 - 0.96 + g), rel=1e-3)
        assert _cap_1d_fraction(s, 1.0) == pytest.approx(150.0, rel=1e-4)


def test_cap_adapts_online_on_a_rising_limit():
    # the limit rising 60 -> 150 N over 1 s (a feature's flank) while the surface advances 4 mm/s and the tool
    # slides back against 2 N of friction: the fit, in closed loop, within 1 % of the drive's scale after 1.5 s, and
    # the cap then within the analytic F_lim + fc / g (the friction's push, 50 N) of what that leaves
    g = 5.0 * 1e4 / 1.25e6
    for s in (0.97, 1.03):
        est = TorqueScaleEstimate(period_s=DT, rate_per_s=0.2)
        out = _cap_1d(s, est, T=2.0, v_surf=-0.004, fc=2.0, F_lim0=60.0, F_lim1=150.0)
        assert est.scale[0] == pytest.approx(s, rel=0.01)
        r = s / est.scale[0]  # what is left of the scale
        F_fix = (r * g * 150.0 + 2.0) / (1.0 - r + r * g)  # the fixed point with the friction's push
        assert out[-1][1] == pytest.approx(F_fix, rel=0.02)


def test_the_law_divides_its_torques_by_the_estimate():
    over = ["control.torque_scale.enabled=true", "control.torque_scale.adapt=false",
            "control.torque_scale.initial_scale=[1.03, 0.97]", "control.torque_scale.force_compensation_fraction=1"]
    cfg = load_config(CONFIGS / INDUSTRIAL, over)
    plain, scaled = make_law(load_config(CONFIGS / INDUSTRIAL, ["control.torque_scale.enabled=false"])), make_law(cfg)
    assert plain.torque_scale is None and scaled.torque_scale is not None
    from controller.law import RobotState
    st = RobotState(0.1, 0.3, 1.2, 0.0, 0.0, 0.0, 0.0)
    a, b = plain(st, 1e-3), scaled(st, 1e-3)
    assert b.tau1 == pytest.approx(a.tau1 / 1.03, rel=1e-12) and b.tau2 == pytest.approx(a.tau2 / 0.97, rel=1e-12)
    assert scaled.calibration_summary()["torque_scale"]["scale"] == [1.03, 0.97]


@pytest.mark.parametrize("key,value", [("time_constant_s", "0"), ("initial_scale", "[1.0, 3.0]"),
                                       ("max_error_pct", "80"), ("min_speed_radps", "-1"),
                                       ("force_compensation_fraction", "1.2")])
def test_bad_values_exit_2_naming_the_key(key, value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"control.torque_scale.{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert f"control.torque_scale.{key}" in err and len(err.strip().splitlines()) == 1


# draw 129 of the shipped campaign's 1 mm lump (configs/campaigns/industrial_force_limit.yaml, force_limit): drives
# -1.0 / +4.8 %, so the delivered J^T F along n is +5.8 % over the measured force; the shipped configuration peaks at
# 1.179 F_nmax there (nominal 78.5 N, gouge 0.151 mm)
DRAW_129 = [
    "plant.preset=industrial", "scenario.passes=1", "plant.sensor.noise_std_N=0.20791266712895365",
    "plant.sensor.lowpass_hz=211.668929245828", "plant.sensor.latency_s=0.002",
    "plant.drive.bandwidth_hz=1940.975886491145", "plant.calibration.surface_offset_mm=-0.22492757471288313",
    "plant.calibration.surface_tilt_deg=0.03964971984384574",
    "plant.process.coefficient_drift_pct=-10.830010576968021", "plant.command_delay_cycles=1",
    "plant.sensor.bias_N=[0.5370358135059848, -0.19607960944793662]",
    "plant.drive.torque_constant_error_pct=[-0.994816578556712, 4.817736543423051]",
    "plant.joints.coulomb_Nm=[1.0726144470772279, 0.45184380864202667]",
    "plant.calibration.link_length_error_mm=[0.0408209375333425, 0.13251397277774835]",
    "plant.process.spindle_vibration_pct=[4.5034755339518115, 2.0]",
    "control.nominal_arm={link_masses_kg: [2.228163801219695, 1.9540596704642665]}", "plant.sensor.seed=2081082887"]


def test_identified_drives_and_a_fraction_hold_a_lost_campaign_draw():
    from grind.sim import simulate

    def run(*extra):
        m = simulate(load_config(CONFIGS / INDUSTRIAL, [*DRAW_129, *extra])).metrics
        return m["fn_max_N"] / 150.0, m["gouge_max_mm"], m["fn_nominal_settled_N"]

    known = ["control.torque_scale.enabled=true", "control.torque_scale.adapt=false",
             "control.torque_scale.initial_scale=[0.9901, 1.0482]",
             "control.torque_scale.force_compensation_fraction=1"]
    peak, gouge, nominal = run("control.torque_scale.enabled=false")
    assert peak > 1.15 and gouge > 0.1  # as the campaign found it
    peak, gouge, nominal = run(*known)  # the drives' scale divided out: the cap held, the gouge still 0.11 mm
    assert peak <= 1.03 and gouge > 0.05
    peak, gouge, nominal = run(*known, "control.torque_scale.force_compensation_fraction=0.96")
    assert peak <= 0.9 and abs(nominal - 60.0) <= 3.0 and gouge < 0.06


# draw 81 of the campaign's pit (two cycles of delay, 2 ms of latency, drives +3.0 / -3.3 %): before
# control.force_limit.release_rate_N_per_s, f = 0.96 lost contact there for 295 ms and peaked at 2.34 F_nmax
DRAW_81_PIT = [
    "plant.preset=industrial", "scenario.passes=1",
    "workpiece.features=[{kind: pit, center_mm: 15.0, depth_mm: 1.0, width_mm: 5.0, edge_mm: 0.5}]",
    "plant.sensor.noise_std_N=0.3363995105838021", "plant.sensor.lowpass_hz=187.92902565129262",
    "plant.sensor.latency_s=0.002", "plant.drive.bandwidth_hz=1458.0737412522624",
    "plant.calibration.surface_offset_mm=-0.17197334491704933",
    "plant.calibration.surface_tilt_deg=-0.14531159800582275",
    "plant.process.coefficient_drift_pct=-26.89285076183907", "plant.command_delay_cycles=2",
    "plant.sensor.bias_N=[-0.7344576658007637, -0.1090676541346391]",
    "plant.drive.torque_constant_error_pct=[3.0319591408167597, -3.344514015518506]",
    "plant.joints.coulomb_Nm=[1.1102628793655407, 0.48599406190669114]",
    "plant.calibration.link_length_error_mm=[0.001963686323838812, -0.36435780895068437]",
    "plant.process.spindle_vibration_pct=[2.938557862138494, 2.0]",
    "control.nominal_arm={link_masses_kg: [2.036070672204671, 2.1399980105989513]}", "plant.sensor.seed=79318956"]


def test_shipped_fraction_holds_the_pit_draw_it_once_lost():
    from grind.sim import simulate

    shipped = load_config(CONFIGS / INDUSTRIAL)
    assert shipped.control.torque_scale.enabled and not shipped.control.torque_scale.adapt
    assert shipped.control.torque_scale.initial_scale == (1.0, 1.0)  # nothing identified
    assert shipped.control.torque_scale.force_compensation_fraction == 0.98
    for f in (0.96, 0.98):  # the shipped value and the one that once lost this draw: in contact but for the drop
        m = simulate(load_config(CONFIGS / INDUSTRIAL, [*DRAW_81_PIT,
                                                        f"control.torque_scale.force_compensation_fraction={f}"])).metrics
        assert m["fn_max_N"] <= 0.6 * 150.0 and m["contact_loss_ms"] <= 20.0, (f, m["fn_max_N"], m["contact_loss_ms"])
