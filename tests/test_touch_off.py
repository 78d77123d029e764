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


@pytest.mark.parametrize("delay_s", [0.0, 0.0019, 0.005])
def test_registered_surface_is_the_true_one_within_speed_times_the_readings_age(delay_s):
    """A tool moving at the search speed v towards a surface at z_s, its force reading (the contact model's force
    of the depth) delta old, sampled at 1 kHz: the surface registered from the two samples around the threshold
    is z_s within 5 % of v x delta and 0.3 of a period's travel (the interpolation on the curved force law),
    where the crossing itself is v x delta (and up to a period's travel) past it."""
    cfg = load_config(INDUSTRIAL, ["control.touch_off.enabled=true"])
    model, to = _touch_off(cfg, delay_s)
    v, z_s, dt = to.v, 0.3e-3, 1e-3
    z0 = z_s - 1e-3

    def reading(t):
        depth_mm = max(z0 + v * (t - delay_s) - z_s, 0.0) * 1e3
        return model.forces(depth_mm)[0] if depth_mm > 0.0 else 0.0

    k = 1
    while reading(k * dt) <= to.threshold_N:
        k += 1
    z_prev, z_now = z0 + v * (k - 1) * dt, z0 + v * k * dt
    est = to.surface_from_crossing(z_prev, reading((k - 1) * dt), z_now, reading(k * dt))
    raw = z_now - to.depth_threshold_m  # the crossing sample's position, nothing taken off but the depth
    assert abs(est - z_s) <= 0.05 * v * delay_s + 0.3 * v * dt
    assert raw - z_s == pytest.approx(v * delay_s, abs=v * dt + 1e-6)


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
