"""force_limit's prediction of J^T F at the cap from the surface's advance (control.force_limit.cap_edge_prediction,
cap_edge_deadband_mm_s; controller/law.py ForceLimitLaw._edge_predicted_force).

At the cap the contact force is compensated by J^T F from a reading that is the sensor chain's age old, and the
command acts (delay + 1/2) periods after it. A surface advancing into the tool at v raises the depth by v x that age
before the reading shows it, so the stale J^T F under-compensates the rise by k_c v T. At a sharp step's edge (0.6 mm
in 10 ms) that throws the tool back past the limit: the force falls to the flat's level and comes back at the stale
J^T F's ~0.1 s (docs/robust_control.md, "The sharp step traced"). The prediction takes the advance beyond a deadband.
Off by default and in the industrial configuration: over the campaign's draws the step at two cycles of delay then goes
into an oscillation at the cap that the slow approach otherwise keeps it from (docs/robust_control.md).
"""

import math

import pytest
from conftest import CONFIGS, NO_HANDOVER_BLEED

from controller.law import make_law, plant_sensor_delay_s
from grind.cli import main
from grind.sim import simulate
from hil_core.config_load import load_config

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
STEP = "workpiece.features=[{kind: step, at_mm: 15, height_mm: 0.6, edge_mm: 0.2}]"
KEY = "control.force_limit.cap_edge_prediction"
F_NMAX = 150.0


def _law(*overrides):
    cfg = load_config(CONFIGS / INDUSTRIAL, ["scenario.passes=1", *overrides])
    return cfg, make_law(cfg)


def test_the_predicted_force_is_the_contact_models_at_the_depth_the_advance_adds():
    """Fn x F(S + f (|v| - v0) age) / F(S), age = the reading's age + (delay + 1/2) periods; for a small advance that
    is Fn + k_c(S) x the depth added (the stale J^T F's shortfall at the edge)."""
    cfg, law = _law(f"{KEY}=1.0", "control.force_limit.cap_edge_deadband_mm_s=10")
    dt = cfg.control.period_s
    age = (cfg.plant.command_delay_cycles + 0.5) * dt + plant_sensor_delay_s(cfg)
    assert law.sensor_delay_s == pytest.approx(plant_sensor_delay_s(cfg))
    m = law.model
    S_m = m.depth_for_force(100.0) * 1e-3  # m
    law.vs = -0.040  # the surface advancing at 40 mm/s (a 0.6 mm edge in 15 ms)
    added_m = (0.040 - 0.010) * age
    F = m.forces((S_m + added_m) * 1e3)[0]
    assert law._edge_predicted_force(100.0, S_m, dt) == pytest.approx(F, rel=1e-12)
    # A S + B sqrt(S) by hand, and the linearisation k_c x the depth added
    S_mm = (S_m + added_m) * 1e3
    assert F == pytest.approx(m.A * S_mm + m.B * math.sqrt(S_mm), rel=1e-12)
    assert F - 100.0 == pytest.approx(m.stiffness_N_per_m(S_m * 1e3) * added_m, rel=0.05)
    # the reading scales it: the same depth with a reading 10 % over the model's force
    assert law._edge_predicted_force(110.0, S_m, dt) == pytest.approx(1.1 * F, rel=1e-12)


@pytest.mark.parametrize("vs", [-0.009, -0.002, 0.0, 0.02])
def test_no_prediction_within_the_deadband_or_for_a_receding_surface(vs):
    cfg, law = _law(f"{KEY}=1.0", "control.force_limit.cap_edge_deadband_mm_s=10")
    S_m = law.model.depth_for_force(100.0) * 1e-3
    law.vs = vs
    assert law._edge_predicted_force(100.0, S_m, cfg.control.period_s) == 100.0


def test_off_by_default_and_the_fraction_scales_the_depth_added():
    cfg, law = _law()
    assert law.edge_prediction == 0.0 and law.edge_deadband_mps == pytest.approx(0.01)
    _, half = _law(f"{KEY}=0.5", "control.force_limit.cap_edge_deadband_mm_s=0")
    _, full = _law(f"{KEY}=1.0", "control.force_limit.cap_edge_deadband_mm_s=0")
    S_m = half.model.depth_for_force(100.0) * 1e-3
    half.vs = full.vs = -0.02
    dF_half = half._edge_predicted_force(100.0, S_m, 1e-3) - 100.0
    dF_full = full._edge_predicted_force(100.0, S_m, 1e-3) - 100.0
    assert 0.0 < dF_half < dF_full
    assert dF_half == pytest.approx(0.5 * dF_full, rel=0.02)  # nearly linear over a few um


def _metrics(*overrides):
    res = simulate(load_config(CONFIGS / INDUSTRIAL, ["scenario.passes=1", *overrides]))
    assert res.metrics["status"] == "ok"
    return res.metrics


def test_on_the_industrial_step_the_edge_no_longer_throws_the_tool_back():
    """The sharp 0.6 mm step on the industrial configuration: without the prediction the force falls back to ~60 N
    after the edge and the 2 mm after it are cut to 0.43 of what the cap allows; with it the force goes straight to
    the level the cap holds (~100 N) and the cut is ~0.60. The peak is the edge's own (unchanged), the 1 mm lump's
    stays within 1.03 F_nmax (its flank is slower than the deadband). The removal target (0.95) is still missed:
    the cap holds ~100 N against its 136 N limit (the drives' torque-constant error on J^T F against the position
    loop's stiffness), a strict xfail in test_robust_laws.py. As measured, without the hand-over bleed (whose restore
    gives the edge the touch-off's push back: 0.496 without the prediction)."""
    off = _metrics(STEP, *NO_HANDOVER_BLEED)
    on = _metrics(STEP, f"{KEY}=1.0", *NO_HANDOVER_BLEED)
    assert off["feature_removed_vs_allowed"] < 0.47
    assert on["feature_removed_vs_allowed"] > off["feature_removed_vs_allowed"] + 0.12
    assert on["fn_max_N"] <= 1.03 * F_NMAX
    assert on["contact_loss_ms"] == 0.0 and on["gouge_max_mm"] <= 0.05
    lump = _metrics(f"{KEY}=1.0")
    assert lump["fn_max_N"] <= 1.03 * F_NMAX


@pytest.mark.parametrize("key,value", [("cap_edge_prediction", "-0.1"), ("cap_edge_prediction", "2"),
                                       ("cap_edge_prediction", "lots"), ("cap_edge_deadband_mm_s", "-1"),
                                       ("cap_edge_deadband_mm_s", "5000")])
def test_cli_names_the_bad_edge_keys(key, value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"control.force_limit.{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert f"control.force_limit.{key}" in err and len(err.strip().splitlines()) == 1
