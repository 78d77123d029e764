"""force_limit's cap gain with the depth predicted to when the command acts (control.force_limit.cap_gain_prediction,
with cap_gain; controller/law.py ForceLimitLaw._cap_predicted_depth_m): a Smith predictor on the cap's depth error.

With cap_gain G the limit's reference is moved by (G - 1) x (the depth at the cap - the depth). The depth the reading
says is the tool's a sensor chain's age ago, and the command acts (delay + 1/2) periods from now: through that age the
gain feeds back a stale position. The prediction adds the tool's own motion over both from the encoders (fresh): the
measured depth + (z - z_then) + vz (delay + 1/2) T. At rest it is the measured depth, so the fixed point is cap_gain's.
Off by default (docs/robust_control.md, "A delay-aware cap gain").
"""

import pytest
from conftest import CONFIGS, NO_HANDOVER_BLEED

from controller.law import RobotState, make_law, plant_sensor_delay_s
from grind.cli import main
from grind.sim import simulate
from hil_core.config_load import load_config

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
STEP = "workpiece.features=[{kind: step, at_mm: 15, height_mm: 0.6, edge_mm: 0.2}]"
KEY = "control.force_limit.cap_gain_prediction"
F_NMAX = 150.0


def _approach(law, dt, n, v, z_s, Ts):
    """The tool moving along n at v into a still surface at z_s, the reading the law's contact model's force at the
    depth the tool had Ts ago, the path 2 mm past the tool (the limit in charge); the last cycle's (z, zd, t, shift)."""
    z0 = z_s + 0.3e-3
    out = None
    for i in range(n):
        t = 1.0 + i * dt
        z, z_then = z0 + v * (t - 1.0), z0 + v * (t - 1.0 - Ts)
        F = law.model.forces((z_then - z_s) * 1e3)[0]
        zd = z + 2e-3
        out = (z, zd, t, law._shift(RobotState(t, 0.3, 1.2, 0.0, 0.0, F, 0.0), dt, z, v, zd, 0.0, F))
    return out


@pytest.mark.parametrize("delay", [1, 2])
def test_the_predicted_depth_is_the_depth_when_the_command_acts(delay):
    """A tool approaching a still surface at constant speed: the predicted depth is exactly the depth it will have
    (delay + 1/2) periods from now, though the reading is the sensor chain's age old; and the model's force at that
    depth is the force then. The limit's reference is cap_gain's with that depth in the error, to the nanometre."""
    overrides = ["scenario.passes=1", "control.force_limit.cap_gain=2.5", f"plant.command_delay_cycles={delay}"]
    cfg = load_config(CONFIGS / INDUSTRIAL, [*overrides, f"{KEY}=1"])
    law, plain = make_law(cfg), make_law(load_config(CONFIGS / INDUSTRIAL, overrides))
    Ts = plant_sensor_delay_s(cfg)
    assert law.sensor_delay_s == pytest.approx(Ts) and Ts > 1e-3  # 1.9 ms: a reading older than a period
    dt, v, z_s = cfg.control.period_s, 5e-3, 0.6  # 5 mm/s into the part
    for lw in (law, plain):
        lw.ripple_gain = 0.0  # the limit fixed at F_nmax - margin_N
    z, zd, t, out = _approach(law, dt, 60, v, z_s, Ts)
    _, _, _, out_plain = _approach(plain, dt, 60, v, z_s, Ts)
    assert out[3] == pytest.approx(1.0) and law.zs == pytest.approx(z_s, abs=1e-12)  # the surface estimate exact
    S_m = law.model.depth_for_force(law.model.forces((z - v * Ts - z_s) * 1e3)[0]) * 1e-3
    S_when_acting = z + v * (delay + 0.5) * dt - z_s
    S_pred = law._cap_predicted_depth_m(S_m, z, z - v * Ts, v, dt)
    assert S_pred == pytest.approx(S_when_acting, rel=1e-9)
    assert law.model.forces(S_pred * 1e3)[0] == pytest.approx(law.model.forces(S_when_acting * 1e3)[0], rel=1e-9)
    assert S_pred - S_m == pytest.approx(v * (Ts + (delay + 0.5) * dt), rel=1e-9)  # the whole age, predicted
    # the shift differs from cap_gain's alone by (G - 1) x (S_m - S_pred): the limit acts on the predicted depth
    assert out[0] - out_plain[0] == pytest.approx(-1.5 * (S_pred - S_m), rel=1e-6, abs=1e-12)


def test_at_rest_the_prediction_changes_nothing():
    """A tool at rest (z = z_then, no velocity): the predicted depth is the measured one, the shift cap_gain's."""
    overrides = ["scenario.passes=1", "control.force_limit.cap_gain=3"]
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [*overrides, f"{KEY}=1"]))
    plain = make_law(load_config(CONFIGS / INDUSTRIAL, overrides))
    st = RobotState(1.0, 0.3, 1.2, 0.0, 0.0, 120.0, 0.0)
    for _ in range(10):
        a = law._shift(st, 1e-3, 0.6, 0.0, 0.602, 0.0, 120.0)
        b = plain._shift(st, 1e-3, 0.6, 0.0, 0.602, 0.0, 120.0)
    assert a == pytest.approx(b, rel=1e-12, abs=1e-15)
    off = make_law(load_config(CONFIGS / INDUSTRIAL))
    assert off.cap_gain_prediction == 0.0


@pytest.mark.parametrize("bound_mm_s,predicted_mm_s", [(0.0, 0.0), (20.0, 8.0), (5.0, 5.0)])
def test_an_advancing_surface_is_predicted_up_to_cap_gain_surface_mm_s(bound_mm_s, predicted_mm_s):
    """The tool still, the surface advancing into it at 8 mm/s (a lump's flank): with cap_gain_surface_mm_s the
    predicted depth is the depth the surface's advance (up to that speed) gives when the command acts, S_m + v (age +
    (delay + 1/2) T), exactly; with 0 the measured depth (the tool does not move)."""
    overrides = ["scenario.passes=1", "control.force_limit.cap_gain=2.5", f"{KEY}=1"]
    key = "control.force_limit.cap_gain_surface_mm_s"
    cfg = load_config(CONFIGS / INDUSTRIAL, [*overrides, f"{key}={bound_mm_s}"])
    law = make_law(cfg)
    law.ripple_gain = 0.0
    Ts, dt, v_s, z = plant_sensor_delay_s(cfg), cfg.control.period_s, 8e-3, 0.6
    # the surface at z - depth: the depth grows at v_s (an advancing surface: z_s falls, the estimate's vs < 0)
    for i in range(400):  # the surface-velocity filter settled to the advance
        t = 1.0 + i * dt
        depth_then = 0.2e-3 + v_s * (t - 1.0 - Ts)
        F = law.model.forces(depth_then * 1e3)[0]
        law._shift(RobotState(t, 0.3, 1.2, 0.0, 0.0, F, 0.0), dt, z, 0.0, z + 2e-3, 0.0, F)
    assert law.vs == pytest.approx(-v_s, rel=1e-6)
    S_m = depth_then
    S_pred = law._cap_predicted_depth_m(S_m, z, z, 0.0, dt)
    age = Ts + (cfg.plant.command_delay_cycles + 0.5) * dt
    assert S_pred == pytest.approx(S_m + predicted_mm_s * 1e-3 * age, rel=1e-6)


def test_a_receding_surface_takes_the_gains_push_in_away():
    """cap_gain_recede_mm_s: while the estimated surface recedes faster than it the gain's push in (the depth under
    the cap's) is dropped: the shift is the plain limit's; a depth over the cap's is still pulled back by it."""
    base = ["scenario.passes=1", "control.force_limit.cap_gain=3", f"{KEY}=1"]
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [*base, "control.force_limit.cap_gain_recede_mm_s=5"]))
    plain = make_law(load_config(CONFIGS / INDUSTRIAL, ["scenario.passes=1"]))
    st = RobotState(1.0, 0.3, 1.2, 0.0, 0.0, 120.0, 0.0)  # under the cap
    for lw in (law, plain):
        lw.sensor_delay_s = 0.0
        lw._shift(st, 1e-3, 0.6, 0.0, 0.602, 0.0, 120.0)
        lw.vs = 30e-3  # receding at 30 mm/s
    a = law._shift(RobotState(1.001, 0.3, 1.2, 0.0, 0.0, 120.0, 0.0), 1e-3, 0.6, 0.0, 0.602, 0.0, 120.0)
    for lw in (law, plain):
        lw.vs = 30e-3
    b = plain._shift(RobotState(1.001, 0.3, 1.2, 0.0, 0.0, 120.0, 0.0), 1e-3, 0.6, 0.0, 0.602, 0.0, 120.0)
    assert a[0] == pytest.approx(b[0], rel=1e-9, abs=1e-12)
    # over the cap (160 N): pulled back by (G - 1) x the excess depth even while receding
    S_over = law.model.depth_for_force(160.0) * 1e-3
    law.vs = 30e-3
    over = law._shift(RobotState(1.002, 0.3, 1.2, 0.0, 0.0, 160.0, 0.0), 1e-3, 0.6, 0.0, 0.602, 0.0, 160.0)
    z_lim_plain = law.zs + min(law.vs, 0.0) * law.horizon_s + law.depth_cap_m
    assert over[0] + 0.602 == pytest.approx(z_lim_plain + 2.0 * (law.depth_cap_m - S_over), abs=2e-6)


def test_the_integral_at_the_cap_takes_one_over_the_gain_of_the_error():
    """With the predicted cap gain the position integral's pull-back at the cap integrates 1 / cap_gain of the normal
    error (the error there is the gain times the depth error: as wound as the gain-1 cap would wind it)."""
    law = make_law(load_config(CONFIGS / INDUSTRIAL, ["control.force_limit.cap_gain=4", f"{KEY}=1"]))
    plain = make_law(load_config(CONFIGS / INDUSTRIAL, ["control.force_limit.cap_gain=4"]))
    assert law._cap_integral_scale() == pytest.approx(0.25) and plain._cap_integral_scale() == 1.0
    for lw in (law, plain):
        lw._engaged, lw._ix, lw._iy = 1.0, 0.0, 0.0
        lw._position_integral(-1e-4, 0.0, 1e-3)  # 100 um past the reference along n = (1, 0) for a cycle
    assert law._ix == pytest.approx(0.25 * plain._ix, rel=1e-12) and plain._ix == pytest.approx(-1e-7)


def _step(*overrides):
    cfg = load_config(CONFIGS / INDUSTRIAL, ["scenario.passes=1", STEP, *overrides])
    return simulate(cfg).metrics


def test_the_prediction_keeps_the_step_stable_at_two_cycles_with_three_times_the_cap_gain():
    """Measured (docs/robust_control.md): cap_gain 3 alone sends the sharp step into a limit cycle at the cap at two
    cycles of delay (~1.2 F_nmax, ~0.5 s of contact lost); with the depth predicted it holds the cap and cuts ~0.65
    of what the cap allows against 0.41 without the gain. As measured, without the hand-over bleed (with it, shipped:
    the gain alone 1.04 F_nmax and 479 ms of contact lost, with the prediction 0.97 F_nmax, none lost, 0.654 cut)."""
    two = "plant.command_delay_cycles=2", *NO_HANDOVER_BLEED
    base = _step(*two)
    unpredicted = _step(*two, "control.force_limit.cap_gain=3")
    predicted = _step(*two, "control.force_limit.cap_gain=3", f"{KEY}=1")
    assert unpredicted["fn_max_N"] > 1.1 * F_NMAX and unpredicted["contact_loss_ms"] > 100.0
    assert predicted["fn_max_N"] <= 1.03 * F_NMAX and predicted["contact_loss_ms"] == 0.0
    assert predicted["gouge_max_mm"] <= 0.05
    assert predicted["feature_removed_vs_allowed"] > base["feature_removed_vs_allowed"] + 0.15


@pytest.mark.parametrize("key,value", [(KEY, "-0.1"), (KEY, "1.6"), (KEY, "abc"),
                                       ("control.force_limit.cap_gain_recede_mm_s", "-1"),
                                       ("control.force_limit.cap_gain_surface_mm_s", "-2")])
def test_bad_values_exit_2_naming_the_key(key, value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert key in err and len(err.strip().splitlines()) == 1
