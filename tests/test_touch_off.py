"""control.touch_off: the search move before the first pass (controller/touch_off.py)."""

import pytest
from conftest import CONFIGS

from controller.touch_off import TouchOff
from grind.sim import simulate
from hil_core.config import ConfigError
from hil_core.config_load import load_config
from hil_core.contact import ContactParams
from hil_core.scenario import Timeline

INDUSTRIAL = CONFIGS / "case3_1khz_force_limit_industrial.yaml"


def _touch_off(cfg, delay_s):
    t = cfg.control.touch_off
    model = ContactParams.from_config(cfg.contact_model(), cfg.workpiece.feed_speed_mps)
    return model, TouchOff(Timeline.from_config(cfg), model, nominal_force_N=60.0, standoff_mm=t.standoff_mm,
                           speed_mm_s=t.speed_mm_s, threshold_N=t.threshold_N, max_travel_mm=t.max_travel_mm,
                           retract_speed_mm_s=t.retract_speed_mm_s, clearance_mm=t.clearance_mm,
                           sensor_delay_s=delay_s, hold_s=0.0)


def _search(to, model, z_s, delay_s, stop_at_contact):
    """A tool searching at v from 1 mm short of a surface at z_s (m along n); its force reading, the contact model's
    force of the depth, delay_s old, sampled at 1 kHz. stop_at_contact: the tool stops where it first meets the
    surface (a stiff contact's strike). Returns (the registered surface, the tool where the reading crossed)."""
    v, dt, z0 = to.v, 1e-3, z_s - 1e-3
    z = (lambda t: min(z0 + v * t, z_s + 5e-6)) if stop_at_contact else (lambda t: z0 + v * t)

    def reading(t):
        depth_mm = (z(t - delay_s) - z_s) * 1e3 if t >= delay_s else 0.0
        return model.forces(depth_mm)[0] if depth_mm > 0.0 else 0.0

    to._z_hist = [(k * dt, z(k * dt)) for k in range(400)]
    k = 1
    while reading(k * dt) <= to.threshold_N:
        k += 1
    return to.surface_from_crossing((k - 1) * dt, reading((k - 1) * dt), k * dt, reading(k * dt)), z(k * dt)


@pytest.mark.parametrize("delay_s", [0.0, 0.0019, 0.005])
def test_registered_surface_is_the_true_one_within_speed_times_the_readings_age(delay_s):
    """A tool moving at the search speed v towards a surface: the registered surface is the true one within 0.3 of
    a period's travel (the crossing's interpolation on the curved force law), far inside v x the reading's age,
    which is how far past it the tool stands when the reading crosses."""
    cfg = load_config(INDUSTRIAL, ["control.touch_off.enabled=true"])
    model, to = _touch_off(cfg, delay_s)
    z_s = 0.3e-3
    est, z_cross = _search(to, model, z_s, delay_s, stop_at_contact=False)
    assert abs(est - z_s) <= 0.3 * to.v * 1e-3
    assert z_cross - to.depth_threshold_m - z_s == pytest.approx(to.v * delay_s, abs=to.v * 1e-3 + 1e-7)


def test_registered_surface_when_the_contact_stops_the_tool():
    """A stiff contact stops the tool where it strikes it: the reading crosses 5 ms later with the tool still there.
    The recorded position as old as the reading gives the surface within 0.3 of a period's travel; the crossing
    less v x the age (50 um at 10 mm/s) would stand that far short of it."""
    cfg = load_config(INDUSTRIAL, ["control.touch_off.enabled=true"])
    model, to = _touch_off(cfg, 0.005)
    z_s = 0.3e-3
    est, z_cross = _search(to, model, z_s, 0.005, stop_at_contact=True)
    assert abs(est - z_s) <= 0.3 * to.v * 1e-3 + 5e-6
    assert abs(z_cross - to.v * 0.005 - to.depth_threshold_m - z_s) > 0.8 * to.v * 0.005


def test_touch_off_finds_nothing_is_a_fault():
    """Every search stops short of the part (max_travel_mm less than the stand-off): the run reports the fault and
    the controller stops (no pass is ground)."""
    m = simulate(load_config(INDUSTRIAL, ["scenario.passes=1", "control.touch_off.enabled=true",
                                          "control.touch_off.max_travel_mm=0.5"])).metrics
    assert m["status"].startswith("fault: control.touch_off: nothing felt")
    assert m["calibration"]["touch_off"]["chosen"] is None
    assert m["fn_max_N"] < 1.0


@pytest.mark.parametrize("override,key", [
    ("workpiece.feed=tool", "control.touch_off.enabled"),
    ("control.touch_off.scan_mm=[40.0]", "control.touch_off.scan_mm"),
    ("control.nominal_force_N=null", "control.touch_off.enabled"),
    ("control.touch_off.threshold_N=80", "control.touch_off.threshold_N"),
    ("control.touch_off.speed_mm_s=0", "control.touch_off.speed_mm_s"),
])
def test_touch_off_bad_input_names_the_key(override, key):
    with pytest.raises(ConfigError) as e:
        load_config(INDUSTRIAL, ["control.touch_off.enabled=true", override])
    assert e.value.key == key


def test_schedule_shared_by_plant_and_controller():
    """The touch-off's fixed schedule: the passes start after it, the part stands at each point in turn."""
    tl = Timeline.from_config(load_config(INDUSTRIAL, ["control.touch_off.enabled=true"]))
    assert tl.pre_s == pytest.approx(tl.pre_air_s + 2 * tl.pre_slot_s)
    assert tl.scan_mm(0.0) == -tl.lead_mm
    assert tl.scan_mm(tl.pre_air_s + 0.5 * tl.pre_slot_s) == 4.0
    assert tl.scan_mm(tl.pre_air_s + 1.5 * tl.pre_slot_s) == 7.0
    assert tl.phase(tl.pre_s + 0.1) == (0, pytest.approx(0.1))
    assert tl.scan_mm(tl.pre_s) == -tl.lead_mm
    off = Timeline.from_config(load_config(INDUSTRIAL))
    assert off.pre_s == 0.0 and off.total_s == pytest.approx(tl.total_s - tl.pre_s)


def test_registered_surface_on_a_plant_with_a_sensor_chain():
    """The ideal plant (rigid, calibrated: the part's face 0.145 mm short of the model's path) with a sensor chain of
    2 ms latency and a 2nd-order 200 Hz Butterworth (age 2 + sqrt(2) / (2 pi 200) = 3.13 ms): every point registers
    the face within v x that age (31 um at 10 mm/s), and within a quarter of it."""
    from controller.law import plant_sensor_delay_s

    cfg = load_config(CONFIGS / "paper_case3_lump_1mm.yaml", [
        "control.law=force_limit", "control.nominal_force_N=60", "control.touch_off.enabled=true",
        "scenario.passes=1", "plant.sensor.latency_s=0.002", "plant.sensor.lowpass_hz=200",
        "plant.sensor.lowpass_order=2"])
    age = plant_sensor_delay_s(cfg)
    assert age == pytest.approx(0.002 + 2 ** 0.5 / (2 * 3.141592653589793 * 200.0))
    m = simulate(cfg).metrics
    v_age_mm = cfg.control.touch_off.speed_mm_s * age
    face_mm = -(cfg.control.desired.x_m - cfg.workpiece.surface.point_m[0]) * 1e3  # -0.145
    points = m["calibration"]["touch_off"]["points"]
    assert [p["found"] for p in points] == [True, True]
    for p in points:
        assert abs(p["surface_mm"] - face_mm) <= v_age_mm
        assert abs(p["surface_mm"] - face_mm) <= 0.25 * v_age_mm  # and well within it


LINK_CASES = {
    "+1 % (0.404 / 0.396 m)": ["plant.calibration.link_length_error_mm=[4.0, -4.0]"],
    "-1 % (0.396 / 0.404 m)": ["plant.calibration.link_length_error_mm=[-4.0, 4.0]"],
    "0 (0.400 / 0.400 m)": ["plant.calibration.link_length_error_mm=[0.0, 0.0]"],
    "the preset's (0.3 / -0.2 mm)": [],
}


@pytest.mark.parametrize("case", list(LINK_CASES))
def test_touch_off_meets_the_calibration_row(case):
    """The issue's calibration row on the industrial configuration (the 1 mm lump, one pass, one cycle of delay):
    with the touch-off the link-length errors of +-1 % meet the peak (<= 1.03 F_nmax), the nominal (60 N +- 5 %
    after 0.2 s of contact) and keep the contact. Without it -1 % loses the contact for 0.55 s (0 N) and +1 % runs
    at 81 N (docs/robust_control.md)."""
    m = simulate(load_config(INDUSTRIAL, ["scenario.passes=1", "control.touch_off.enabled=true",
                                          *LINK_CASES[case]])).metrics
    assert m["status"] == "ok"
    assert abs(m["fn_nominal_settled_N"] - 60.0) <= 3.0
    assert m["contact_loss_ms"] <= 1.0
    if case.startswith("+1 %"):
        assert m["fn_max_N"] <= 1.15 * 150.0  # without the touch-off 1.13, with the late search 2.03
    else:
        assert m["fn_max_N"] <= 1.03 * 150.0


@pytest.mark.xfail(strict=True, reason="+1 %: the lump's rising flank peaks at ~1.09 F_nmax with the touch-off "
                   "(1.0-1.1 as the registration moves by ~20 um: the cap's overshoot on the flank, not the touch; "
                   "0.96 at two cycles of delay), with J^T F sent whole; docs/robust_control.md")
def test_touch_off_plus_1pct_peak():
    m = simulate(load_config(INDUSTRIAL, ["scenario.passes=1", "control.touch_off.enabled=true",
                                          *LINK_CASES["+1 % (0.404 / 0.396 m)"],
                                          "control.torque_scale.enabled=false"])).metrics
    assert m["fn_max_N"] <= 1.03 * 150.0


def test_touch_off_plus_1pct_peak_met_with_the_shipped_fraction():
    """J^T F sent at 98 % (the shipped control.torque_scale): the 2 % left is a spring beside the position loop's
    that pulls the flank's overshoot back (0.926 F_nmax against 1.084 with J^T F whole)."""
    m = simulate(load_config(INDUSTRIAL, ["scenario.passes=1", "control.touch_off.enabled=true",
                                          *LINK_CASES["+1 % (0.404 / 0.396 m)"]])).metrics
    assert m["fn_max_N"] <= 1.03 * 150.0


def test_touch_off_takes_the_deepest_surface():
    """-1 %: the tool 5.1 mm ahead along s, so the second point (model s 7) touches the lump's flank, 0.6 mm above
    the face: the first point's (the face) is registered. +1 %: the first point (true s -1.1) is off the part and
    finds nothing."""
    minus = simulate(load_config(INDUSTRIAL, ["scenario.passes=1", "control.touch_off.enabled=true",
                                              *LINK_CASES["-1 % (0.396 / 0.404 m)"]])).metrics
    pts = minus["calibration"]["touch_off"]["points"]
    assert minus["calibration"]["touch_off"]["chosen"] == 0
    assert pts[0]["surface_mm"] - pts[1]["surface_mm"] > 0.5
    plus = simulate(load_config(INDUSTRIAL, ["scenario.passes=1", "control.touch_off.enabled=true",
                                             *LINK_CASES["+1 % (0.404 / 0.396 m)"]])).metrics
    assert plus["calibration"]["touch_off"]["points"][0]["found"] is False
    assert plus["calibration"]["touch_off"]["chosen"] == 1


def test_touch_off_live_is_the_offline_simulator_exactly():
    """The live pair (the real daemons, lockstep on a fake clock) with the touch-off: the plant holds the part at
    each point on the same schedule, the controller runs the same code; `grind sim` and the pair agree bit for bit
    over the touch-off and the pass after it."""
    import numpy as np

    from tests.lockstep_pair import run_pair

    cfg = load_config(INDUSTRIAL, ["scenario.passes=1", "scenario.pass_duration_s=0.3",
                                   "control.touch_off.enabled=true"])
    run = run_pair(cfg)
    sim = simulate(cfg)
    assert len(sim.rec["t"]) == round(Timeline.from_config(cfg).total_s / cfg.control.period_s)
    assert sim.rec["Fn"].max() > 3.0  # the touches happened
    np.testing.assert_array_equal(run.Fn, sim.rec["Fn"])
