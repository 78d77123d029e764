"""The registration's drift rate carried across a feature (control.registration.drift_rate_mm_s,
drift_rate_time_constant_s, drift_rate_max_mm_s; controller/calibration.py).

After the touch-off the drift correction moves the path by the depth error over drift_time_constant_s, but only
while the force is within drift_band_N of the nominal. On a drift that is a ramp (the wheel's wear, the grinding
coefficients' drift) a first-order correction lags by the ramp's rate x its time constant, exactly; a feature of
duration T, where it waits, adds rate x T to that lag. With an estimate of the rate the offset goes on moving there,
and the lag after the feature is the one before it.
"""

import math

import pytest
from conftest import CONFIGS

from controller.calibration import NominalForceRegistration
from grind.cli import main
from hil_core.config_load import load_config
from hil_core.contact import ContactParams
from hil_core.scenario import Timeline

F_NOM = 60.0
REGULATED = ["control.law=force_limit", "control.tare.enabled=true", f"control.nominal_force_N={F_NOM}",
             "scenario.passes=2"]  # two passes: 3.6 s of timeline, registered throughout once past the touch-off
DT = 1e-3
TAU = 0.12  # the industrial configuration's drift_time_constant_s


def _registered(**keys):
    """A registration past its touch-off, its offset at 0: (registration, contact model)."""
    cfg = load_config(CONFIGS / "paper_case3_lump_1mm.yaml", REGULATED)
    model = ContactParams.from_config(cfg.contact_model(), cfg.workpiece.feed_speed_mps)
    r = cfg.control.registration
    reg = NominalForceRegistration(Timeline.from_config(cfg), model, nominal_force_N=F_NOM, lead_in_mm=r.lead_in_mm,
                                   standoff_mm=r.standoff_mm, search_speed_mm_s=r.search_speed_mm_s,
                                   touch_rate_hz=r.touch_rate_hz, drift_time_constant_s=TAU,
                                   drift_band_N=r.drift_band_N, max_offset_mm=r.max_offset_mm, **keys)
    reg.registered, reg.registered_offset_m, reg.touch_s = True, 0.0, 0.0
    return reg, model


def _wear_ramp(rate_mps, gap, **keys):
    """The wheel's surface receding at rate_mps (a wear ramp: the depth is the offset less rate x t, so the
    controller's contact model inverts the force exactly). From t = 0.6 s the correction acts in steady state (the
    depth error rate x TAU, where the discrete first-order loop stands still too), then over gap = (t0, t1) the
    force is out of its band (a feature). Returns the depth errors (m) just before the gap and just after it, and
    the registration."""
    reg, model = _registered(**keys)
    depth_nom = model.depth_for_force(F_NOM) * 1e-3
    t0, t1 = gap
    t = 0.6
    reg.offset_m = depth_nom - rate_mps * TAU + rate_mps * t  # the steady state: error rate x TAU
    before = after = None
    while t < t1 + 0.5 * DT:
        depth = reg.offset_m - rate_mps * t
        Fn = model.forces(depth * 1e3)[0]
        if t0 <= t < t1:
            Fn = 0.0  # over the feature (a pit): the correction waits
        if before is None and t >= t0 - 0.5 * DT:
            before = depth_nom - depth
        reg.update(t, DT, Fn, True, 0.0)
        t += DT
    after = depth_nom - (reg.offset_m - rate_mps * t)
    return before, after, reg


def test_a_wear_ramp_is_followed_with_the_first_order_lag_and_a_feature_adds_rate_times_its_length():
    """Without an estimate: the steady lag is rate x TAU, and 0.4 s out of the band add rate x 0.4 s."""
    r = 30e-6
    before, after, _ = _wear_ramp(r, (1.2, 1.6))
    assert before == pytest.approx(r * TAU, rel=1e-6)
    assert after == pytest.approx(r * (TAU + 0.4), rel=1e-3)


def test_the_identified_rate_carries_the_ramp_across_the_feature():
    """drift_rate_mm_s equal to the ramp's rate: the depth error after the feature is the one before it."""
    r = 30e-6
    before, after, reg = _wear_ramp(r, (1.2, 1.6), drift_rate_mm_s=r * 1e3)
    assert before == pytest.approx(r * TAU, rel=1e-6)
    assert after == pytest.approx(r * TAU, rel=1e-6)
    assert reg.summary()["drift_rate_mm_s"] == pytest.approx(r * 1e3, rel=1e-9)
    # a rate identified 20 % low leaves 20 % of the feature's rate x T
    _, low, _ = _wear_ramp(r, (1.2, 1.6), drift_rate_mm_s=0.8 * r * 1e3)
    assert low == pytest.approx(r * TAU + 0.2 * r * 0.4, rel=1e-3)


def test_the_learnt_rate_is_the_ramps_and_carries_it():
    """drift_rate_time_constant_s: from 0, the estimate follows the correction's own rate (on the ramp, the ramp's
    rate: the first-order average reaches it within exp(-0.6 s / 0.1 s)), and then carries it across the feature."""
    r = 30e-6
    before, after, reg = _wear_ramp(r, (1.2, 1.6), drift_rate_mm_s=0.0, drift_rate_time_constant_s=0.1)
    assert reg.drift_rate_mps == pytest.approx(r, rel=math.exp(-0.6 / 0.1))  # held over the feature as learnt
    assert reg.drift_rate_mps < r
    assert before == pytest.approx(r * TAU, rel=1e-6)
    assert after == pytest.approx(r * TAU + (r - reg.drift_rate_mps) * 0.4, rel=1e-6)
    # learnt from a ramp twice as fast as the bound: the estimate stays at the bound
    _, _, fast = _wear_ramp(2 * r, (1.2, 1.6), drift_rate_mm_s=0.0, drift_rate_time_constant_s=0.1,
                            drift_rate_max_mm_s=r * 1e3)
    assert fast.drift_rate_mps == pytest.approx(r, rel=1e-12)


def test_a_coefficient_ramp_loses_its_drift_over_a_feature_only_without_the_rate():
    """The grinding coefficients drifting linearly, as the plant's process element does (force x (1 + d t)): with
    the path standing still over a feature the force after it is the one before x (1 + d t1) / (1 + d t0), exactly;
    with the rate the contact model gives for that drift (d/dt of the depth for F_nom / (1 + d t)) it comes back
    at the force it had before it: the first-order correction's lag, TAU x the force's drift rate at a fixed depth
    below the nominal."""
    d = -0.2 / 1.8  # the industrial preset's -20 % over a 1.8 s pass
    t0, t1 = 1.0, 1.5

    def run(**keys):
        reg, model = _registered(**keys)

        def depth_for(tt):  # m, the depth that gives the nominal under the drift at tt
            return model.depth_for_force(F_NOM / (1.0 + d * tt)) * 1e-3

        t = 0.6
        reg.offset_m = depth_for(t)
        F = {}
        while t < t1 + 0.5 * DT:
            Fn = (1.0 + d * t) * model.forces(reg.offset_m * 1e3)[0]
            for key, tk in (("before", t0), ("after", t1)):
                if key not in F and t >= tk - 0.5 * DT:
                    F[key] = Fn
            reg.update(t, DT, 0.0 if t0 <= t < t1 else Fn, True, 0.0)
            t += DT
        return F, depth_for

    F, depth_for = run()
    assert F["after"] == pytest.approx(F["before"] * (1.0 + d * t1) / (1.0 + d * t0), rel=1e-9)
    assert F["before"] - F["after"] > 3.0  # ~3.7 N lost over the 0.5 s
    rate_mm_s = (depth_for(t1) - depth_for(t0)) / (t1 - t0) * 1e3  # the contact model's rate for this drift
    F, _ = run(drift_rate_mm_s=rate_mm_s)
    lag_N = TAU * F_NOM * -d / (1.0 + d * t0)  # TAU x the force's own drift rate at a fixed depth
    assert F["before"] == pytest.approx(F_NOM - lag_N, rel=0.15 * lag_N / F_NOM)  # (the contact's curvature)
    assert abs(F["after"] - F["before"]) < 0.1 * lag_N


def test_a_zero_rate_without_learning_is_the_correction_as_before():
    """drift_rate_mm_s: 0 and no learning carries a rate of 0: the run is the one with the key off."""
    off = load_config(CONFIGS / "case3_1khz_force_limit_industrial.yaml",
                      ["scenario.passes=1", "control.registration.drift_rate_mm_s=null"])
    zero = load_config(CONFIGS / "case3_1khz_force_limit_industrial.yaml",
                       ["scenario.passes=1", "control.registration.drift_rate_mm_s=0"])
    from grind.sim import simulate

    a, b = simulate(off).metrics, simulate(zero).metrics
    for k in ("fn_max_N", "fn_nominal_settled_N", "gouge_max_mm", "feature_removed_vs_allowed"):
        assert a[k] == b[k], k
    assert "drift_rate_mm_s" not in a["calibration"]["registration"]
    assert b["calibration"]["registration"]["drift_rate_mm_s"] == 0.0


@pytest.mark.parametrize("override,key", [
    ("control.registration.drift_rate_mm_s=2", "control.registration.drift_rate_mm_s"),
    ("control.registration.drift_rate_mm_s=0.08", "control.registration.drift_rate_mm_s"),  # over the bound
    ("control.registration.drift_rate_time_constant_s=0", "control.registration.drift_rate_time_constant_s"),
    ("control.registration.drift_rate_max_mm_s=-1", "control.registration.drift_rate_max_mm_s"),
    ("control.registration.drift_rate_mm_s=fast", "control.registration.drift_rate_mm_s"),
])
def test_bad_drift_rate_keys_exit_2_naming_the_key(override, key, capsys):
    args = ["sim", str(CONFIGS / "paper_case3_lump_1mm.yaml"), "--set", "control.nominal_force_N=60", "--set",
            override]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert key in err and len(err.strip().splitlines()) == 1, err


def test_the_sines_nominal_is_met_with_the_rate_and_missed_without():
    """The industrial configuration's sine (one pass, offline): the flats on either side of it are out of the drift
    band, so without the rate the drift accumulates over it (54.2 N); with the shipped 0.024 mm/s it reads 57.2 N.
    Measured without light_contact_integral_hold_N, which brings the flat after the sine back to the nominal (with
    it: 61.1 N with the rate, 58.8 N without, both met; tests/test_light_contact_hold.py). J^T F sent whole
    (control.torque_scale off): with the shipped 98 % it reads 55.9 / 53.9 N without the hold, 61.0 N with it."""
    from test_robust_laws import industrial, target_met

    off = ["control.registration.light_contact_integral_hold_N=null", "control.torque_scale.enabled=false"]
    with_rate = industrial("sine 0.3 mm", *off)
    without = industrial("sine 0.3 mm", *off, "control.registration.drift_rate_mm_s=null")
    assert target_met(with_rate, "nominal", "sine 0.3 mm") and not target_met(without, "nominal", "sine 0.3 mm")
    assert with_rate["fn_nominal_settled_N"] - without["fn_nominal_settled_N"] > 2.0
    held = industrial("sine 0.3 mm")
    assert target_met(held, "nominal", "sine 0.3 mm") and held["fn_nominal_settled_N"] > 60.0
    assert with_rate["calibration"]["registration"]["drift_rate_mm_s"] == 0.024


def _carried(Fn_steps, **keys):
    """The offset's change (m) over each (force N, duration s) interval of Fn_steps, the correction waiting
    throughout (every force out of drift_band_N), drift_rate_mm_s = 0.024."""
    reg, _ = _registered(drift_rate_mm_s=0.024, **keys)
    out, t = [], 1.0
    for Fn, duration in Fn_steps:
        start = reg.offset_m
        for _ in range(round(duration / DT)):
            reg.update(t, DT, Fn, True, 0.0)
            t += DT
        out.append(reg.offset_m - start)
    return out


def test_drift_rate_contact_fraction_carries_the_rate_only_in_contact():
    """drift_rate_contact_fraction = 0.5: no offset change over 0.2 s without contact (a pit, the air), and
    exactly rate x time over 0.3 s in contact above the band (a lump) and 0.1 s under it but above 30 N; the key
    off: the rate over all of it."""
    steps = [(0.0, 0.2), (F_NOM + 20.0, 0.3), (0.4 * F_NOM, 0.1), (0.6 * F_NOM, 0.1)]
    gated = _carried(steps, drift_rate_contact_fraction=0.5)
    assert gated[0] == 0.0  # out of contact: stands still
    assert gated[1] == pytest.approx(0.024e-3 * 0.3, rel=1e-9)  # in contact: the rate x the time
    assert gated[2] == 0.0  # 24 N, under half the nominal
    assert gated[3] == pytest.approx(0.024e-3 * 0.1, rel=1e-9)
    assert _carried(steps) == pytest.approx([0.024e-3 * d for _, d in steps], rel=1e-9)


def test_drift_rate_contact_fraction_reaches_the_built_law():
    """The key from the config onto the law make_law builds (the simulator's and the live controller's), null by
    default."""
    from controller.law import make_law

    def built(*extra):
        cfg = load_config(CONFIGS / "paper_case3_lump_1mm.yaml", [*REGULATED, *extra])
        return make_law(cfg).registration.drift_rate_contact_N

    assert built() is None
    assert built("control.registration.drift_rate_contact_fraction=0.25") == pytest.approx(0.25 * F_NOM)


@pytest.mark.parametrize("value", ["0", "1.5", "fast"])
def test_bad_drift_rate_contact_fraction_exits_2_naming_the_key(value, capsys):
    args = ["sim", str(CONFIGS / "paper_case3_lump_1mm.yaml"), "--set", "control.nominal_force_N=60", "--set",
            f"control.registration.drift_rate_contact_fraction={value}"]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "control.registration.drift_rate_contact_fraction" in err and len(err.strip().splitlines()) == 1, err
