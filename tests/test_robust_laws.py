"""What the controller does about an imperfect sensor and an imperfectly calibrated arm and part
(controller/calibration.py): the tare off contact, the regulated nominal force (touch-off on the flat
lead-in + slow drift correction), force_limit with the sensor chain's delay, and `grind analyze`'s
figures for the sensor chain. All offline, through the lockstep simulator at 1 kHz with one cycle of
command delay.

Targets (for the regulated nominal, nominal_force_N = 60 N, tare on, force_limit): peak <= 1.03 F_nmax;
nominal within +-5 % of 60 N from 0.2 s after the first contact; no contact loss except over a pit;
gouge <= 0.05 mm; removed depth within 5 % of what the cap allows. Imperfections here: what the plant
had before its industrial preset (an F/T bias, noise behind a low-pass) and calibration errors made with
the controller's model (link lengths) or the desired point against the part (the surface a few tenths of
a mm away from where the path assumes it).
"""

import math

import numpy as np
import pytest
from conftest import CONFIGS, NO_HANDOVER_BLEED, sim_refusal_err

from controller.calibration import ForceTare
from controller.law import make_law, plant_sensor_delay_s
from grind.analyze import analyze, butterworth_phase_deg, discrete_loop, force_loop_margin, spectral_radius
from grind.cli import main
from grind.sim import simulate
from hil_core.arm import jacobian
from hil_core.config import ConfigError
from hil_core.config_load import load_config
from hil_core.contact import ContactParams
from hil_core.scenario import Timeline

F_NMAX = 150.0
F_NOM = 60.0
REGULATED = ["control.law=force_limit", "control.tare.enabled=true", f"control.nominal_force_N={F_NOM}"]
CASES = {
    "lump 1 mm": ("paper_case3_lump_1mm.yaml", []),
    "lump 0.1 mm": ("paper_case2_lump_0p1mm.yaml", []),
    "pit 1 mm": ("paper_case1_pit.yaml", []),
    "step 0.6 mm": ("paper_case3_lump_1mm.yaml",
                    ["workpiece.features=[{kind: step, at_mm: 15, height_mm: 0.6, edge_mm: 0.2}]"]),
    "sine 0.3 mm": ("paper_case3_lump_1mm.yaml",
                    ["workpiece.features=[{kind: sine, start_mm: 10, end_mm: 24, amplitude_mm: 0.3, "
                     "wavelength_mm: 7}]"]),
}
IMPERFECTIONS = {
    "F/T bias (1, 1) N": ["plant.sensor.bias_N=[1.0, 1.0]"],
    "noise 0.25 N behind 250 Hz": ["plant.sensor.noise_std_N=0.25", "plant.sensor.lowpass_hz=250"],
    "link lengths 0.1 %": ["control.nominal_arm={link_lengths_m: [0.4004, 0.3996]}"],
    "link lengths 0.2 %": ["control.nominal_arm={link_lengths_m: [0.4008, 0.3992]}"],
    "part 0.2 mm further": ["control.desired.x_m=0.599945"],  # the path 0.055 mm outside the part
    "part 0.4 mm nearer": ["control.desired.x_m=0.600545"],  # the path 0.545 mm into it
}


def run(name, *overrides):
    res = simulate(load_config(CONFIGS / name, list(overrides)))
    assert res.metrics["status"] == "ok"
    return res


# ---- tare ---------------------------------------------------------------------------------------------
def test_tare_averages_the_window_in_the_air_and_subtracts_it():
    cfg = load_config(CONFIGS / "paper_case3_lump_1mm.yaml", ["control.tare.enabled=true"])
    tl = Timeline.from_config(cfg)
    tare = ForceTare(tl, enabled=True, start_s=0.02, window_s=0.05, clearance_mm=0.5)
    rng = np.random.default_rng(1)
    T = 1e-3
    readings = []
    for k in range(200):
        fx, fy = 1.5 + rng.normal(0, 0.3), -0.7 + rng.normal(0, 0.3)
        readings.append((k * T, fx, fy))
        out = tare.apply(k * T, fx, fy)
    window = [(fx, fy) for t, fx, fy in readings if 0.02 <= t < 0.07 - 1e-12]
    assert len(window) == 50 and tare.history[0]["samples"] == 50
    assert tare.bias_N == pytest.approx(tuple(np.mean(window, axis=0)), abs=1e-12)
    assert out == pytest.approx((readings[-1][1] - tare.bias_N[0], readings[-1][2] - tare.bias_N[1]))
    assert tare.history[0]["spread_N"] == pytest.approx(0.3 * math.sqrt(2), rel=0.3)


def test_tare_closes_before_the_part_arrives():
    """The window may not reach the part: with a short lead it closes clearance_mm before the edge."""
    cfg = load_config(CONFIGS / "paper_case3_lump_1mm.yaml", ["workpiece.lead_mm=1.0"])
    tl = Timeline.from_config(cfg)
    tare = ForceTare(tl, enabled=True, start_s=0.0, window_s=0.5, clearance_mm=0.5)
    for k in range(100):
        tare.apply(k * 1e-3, 2.0, 0.0)
    # the desired point reaches s = -0.5 mm after 0.5 mm of the 1 mm lead at 20 mm/s: 25 samples
    assert tare.history[0]["samples"] == 25 and tare.bias_N == pytest.approx((2.0, 0.0))


def test_untared_bias_moves_the_nominal_force_and_the_tare_removes_it():
    bias = "plant.sensor.bias_N=[1.0, 1.0]"
    raw = run("case3_1khz_force_limit.yaml", "scenario.passes=1", bias).metrics
    tared = run("case3_1khz_force_limit.yaml", "scenario.passes=1", bias, "control.tare.enabled=true").metrics
    ideal = run("case3_1khz_force_limit.yaml", "scenario.passes=1").metrics
    assert raw["fn_nominal_N"] > ideal["fn_nominal_N"] + 10.0  # 1 N along n through kp: +0.1 mm of cut
    assert raw["fn_measured_off_contact_N"] == pytest.approx(1.0, abs=0.01)  # the bias, read in the air
    assert tared["fn_nominal_N"] == pytest.approx(ideal["fn_nominal_N"], abs=0.2)
    assert abs(tared["fn_measured_off_contact_N"]) < 0.01
    assert tared["calibration"]["tare"][0]["bias_N"] == pytest.approx([1.0, 1.0], abs=1e-6)


def test_tare_is_redone_every_pass():
    m = run("case3_1khz_force_limit.yaml", "control.tare.enabled=true").metrics
    assert [e["pass"] for e in m["calibration"]["tare"]] == [0, 1]


def test_tare_window_must_fit_in_the_approach():
    with pytest.raises(ConfigError) as e:
        load_config(CONFIGS / "paper_case3_lump_1mm.yaml", ["control.tare.enabled=true", "control.tare.window_s=0.2"])
    assert e.value.key == "control.tare.window_s"


def test_cli_names_the_bad_registration_keys(capsys):
    for overrides, key in ((["control.nominal_force_N=150"], "control.nominal_force_N"),
                           (["control.nominal_force_N=60", "control.registration.lead_in_mm=[0.5, 4]"],
                            "control.registration.lead_in_mm"),
                           (["control.registration.drift_band_N=-1"], "control.registration.drift_band_N"),
                           (["control.registration.contact_window_mm=0"], "control.registration.contact_window_mm"),
                           (["control.registration.handover_integral_fraction=1.5"],
                            "control.registration.handover_integral_fraction"),
                           (["control.registration.measured_stiffness=maybe"],
                            "control.registration.measured_stiffness"),
                           (["control.registration.late_search_mm=-0.1"], "control.registration.late_search_mm"),
                           (["control.registration.late_search_speed_mm_s=0"],
                            "control.registration.late_search_speed_mm_s"),
                           (["control.registration.late_window_mm=0"], "control.registration.late_window_mm")):
        args = ["sim", str(CONFIGS / "paper_case3_lump_1mm.yaml")]
        for o in overrides:
            args += ["--set", o]
        assert main(args) == 2
        assert key in capsys.readouterr().err


# ---- regulated nominal force -----------------------------------------------------------------------------
def test_position_defined_nominal_moves_with_calibration_the_regulated_one_does_not():
    far = "control.desired.x_m=0.599945"  # the part 0.2 mm further than the path assumes
    paper_nominal = run("case3_1khz_force_limit.yaml", "scenario.passes=1", far).metrics
    regulated = run("case3_1khz_force_limit.yaml", "scenario.passes=1", far, *REGULATED[1:]).metrics
    assert paper_nominal["fn_nominal_N"] < 5.0  # the path misses the flat: nothing ground there
    assert regulated["fn_nominal_settled_N"] == pytest.approx(F_NOM, rel=0.05)
    reg = regulated["calibration"]["registration"]
    assert reg["registered_offset_mm"] == pytest.approx(0.2, abs=0.03)  # the touch-off found the part


def assert_targets(m, case):
    assert m["fn_max_N"] <= 1.03 * F_NMAX
    assert m["fn_nominal_settled_N"] == pytest.approx(F_NOM, rel=0.05)
    assert m["gouge_max_mm"] <= 0.05
    assert m["touchdown_bounce_ms"] <= 5.0
    if case != "pit 1 mm":
        assert m["contact_loss_ms"] <= 1.0  # at most one cycle (noise where a sine's flank meets the path)
        assert m["feature_removed_vs_allowed"] >= 0.95 or case == "step 0.6 mm"  # the step: see below
        assert m["feature_removed_vs_allowed"] <= 1.05


# measured shortfall: behind a 250 Hz filter, 0.25 N rms of noise deepens the re-contact cut at the pit's
# far wall (0.038 mm without noise) to 0.05-0.06 mm, over the 0.05 mm target
SHORTFALLS = {("pit 1 mm", "noise 0.25 N behind 250 Hz"): "gouge 0.05-0.06 mm at the far wall of the pit"}


@pytest.mark.parametrize("imperfection", list(IMPERFECTIONS))
@pytest.mark.parametrize("case", list(CASES))
def test_regulated_nominal_targets(case, imperfection, request):
    if (case, imperfection) in SHORTFALLS:
        request.applymarker(pytest.mark.xfail(strict=True, reason=SHORTFALLS[(case, imperfection)]))
    name, ov = CASES[case]
    m = run(name, *REGULATED, *ov, *IMPERFECTIONS[imperfection]).metrics
    assert m["calibration"]["registration"]["touch_s"] is not None
    assert_targets(m, case)


def test_sharp_step_removal_falls_short_by_the_stale_contact_compensation():
    """The 2 mm after a sharp 0.6 mm step: the tool approaches the cap with the time constant of the stale
    J^T F's dashpot (grind analyze: ~57 ms), so it cuts ~82 % of what the cap allows there, not 95 %.
    Predicting J^T F from the tool's own motion (tool_motion_compensation) shortens it at the cost of peak."""
    name, ov = CASES["step 0.6 mm"]
    m = run(name, *REGULATED, *ov).metrics
    assert 0.75 < m["feature_removed_vs_allowed"] < 0.9
    a = analyze(load_config(CONFIGS / name, [*REGULATED, *ov]))
    assert a["stale_contact_compensation"]["approach_time_constant_s"] == pytest.approx(0.057, rel=0.05)
    m5 = run(name, *REGULATED, *ov, "control.force_limit.tool_motion_compensation=0.5").metrics
    assert m5["feature_removed_vs_allowed"] > m["feature_removed_vs_allowed"] + 0.05
    assert m5["fn_max_N"] <= 1.03 * F_NMAX


def test_the_drift_correction_leaves_a_lump_to_be_cut():
    """A fast constant-force loop would ride over the 0.1 mm lump; the registered path cuts it flat."""
    m = run("paper_case2_lump_0p1mm.yaml", *REGULATED).metrics
    assert m["feature_removed_vs_allowed"] >= 0.97  # down to the registered path
    assert m["fn_feature_median_N"] > 80.0  # the force rose on the lump, as in the paper's case 2
    reg = m["calibration"]["registration"]
    assert abs(reg["final_offset_mm"] - reg["registered_offset_mm"]) < 0.005


# ---- force_limit and the sensor chain ------------------------------------------------------------------------
def test_force_limit_takes_the_sensor_delay_from_the_sensor_section():
    cfg = load_config(CONFIGS / "case3_1khz_force_limit.yaml", ["plant.sensor.lowpass_hz=250"])
    assert plant_sensor_delay_s(cfg) == pytest.approx(1.0 / (2 * math.pi * 250))
    assert make_law(cfg).sensor_delay_s == pytest.approx(1.0 / (2 * math.pi * 250))
    cfg = load_config(CONFIGS / "case3_1khz_force_limit.yaml", ["control.force_limit.sensor_delay_s=0.002"])
    assert make_law(cfg).sensor_delay_s == 0.002


# ---- grind analyze ------------------------------------------------------------------------------------------
def test_phase_margin_rule_is_90_deg_less_w_c_T():
    fl = force_loop_margin("pure delay", 100.0, 0.004, None, 1)
    assert fl["phase_margin_deg"] == pytest.approx(90.0 - math.degrees(0.4), abs=1e-9)


@pytest.mark.parametrize("order,lag", [(1, 45.0), (2, 90.0)])
def test_filter_lag_at_the_cut_off(order, lag):
    assert butterworth_phase_deg(2 * math.pi * 250.0, 250.0, order) == pytest.approx(lag, abs=1e-9)


def test_sensor_delay_in_the_discrete_loop_is_an_exact_delay():
    """A delayed force term equals the same loop with the delay in the command path when nothing else acts:
    u = k x_{k-1} with no command delay vs u = k x_k with one cycle of command delay."""
    m, k, T = 1.0, 400.0, 1e-3
    a = discrete_loop(m, k, 0.0, 0.0, 0.0, T, 0, sensor_delay=1)  # u = k_c x_{k-1}
    b = discrete_loop(m, k, 0.0, 0.0, 0.0, T, 1, sensor_delay=0)  # u_k = k_c x_k, applied a period later
    assert sorted(np.abs(np.linalg.eigvals(a))) == pytest.approx(sorted(np.abs(np.linalg.eigvals(b))), rel=1e-9)
    # the contact compensation J^T F as measured (kn = 0) is lost once the reading is 3 cycles old: its
    # staleness takes 0.5 k_c T^2 off the normal mass (grind analyze's stale_contact_compensation)
    r = [spectral_radius(discrete_loop(0.94, 3e5, 1e4, 100.0, 0.0, 1e-3, 1, sensor_delay=ds)) for ds in range(4)]
    assert r[0] < r[1] < r[2] < 1.0 < r[3]


def test_analyze_reports_the_sensor_chain_and_the_force_loops(capsys):
    ov = ["--set", "plant.sensor.lowpass_hz=250", "--set", "control.nominal_force_N=60"]
    assert main(["analyze", str(CONFIGS / "case3_1khz_force_limit.yaml"), *ov]) == 0
    out = capsys.readouterr().out
    assert "sensor chain" in out and "touch-off" in out and "phase margin" in out
    a = analyze(load_config(CONFIGS / "case3_1khz_force_limit.yaml",
                                    ["plant.sensor.lowpass_hz=250", "control.nominal_force_N=60"]))
    sc = a["sensor_chain"]
    assert sc["reading_age_s"] == pytest.approx(1.0 / (2 * math.pi * 250))
    touch = next(f for f in a["force_loops"] if f["loop"].startswith("touch-off"))
    assert touch["phase_margin_deg"] >= 45.0  # the default touch rate keeps the rule's margin
    model = ContactParams.from_config(load_config(CONFIGS / "case3_1khz_force_limit.yaml").grinding, 0.02)
    assert a["stale_contact_compensation"]["dashpot_Ns_per_m"] == pytest.approx(
        model.stiffness_N_per_m(0.145) * (1.5e-3 + sc["reading_age_s"]), rel=1e-6)


# ---- the same live ------------------------------------------------------------------------------------
def test_tare_and_registration_run_the_same_in_the_lockstep_pair():
    """The live daemons' code (controller.cycle, the plant daemon) on a fake clock: the tared, registered
    run on the industrial preset is the offline simulation, cycle for cycle, and registers the same offset."""
    from lockstep_pair import run_pair

    cfg = load_config(CONFIGS / "case3_1khz_force_limit.yaml",
                      ["scenario.passes=1", "plant.preset=industrial", *REGULATED[1:]])
    run = run_pair(cfg)
    sim = simulate(cfg)
    # to 1e-9 (the live pair's bound against grind sim): with the registration on, the two differ in the
    # last bits (3e-10 N, relative 2e-11, seen); the ideal plant's lockstep pair is bit-for-bit
    np.testing.assert_allclose(run.Fn, sim.rec["Fn"], rtol=1e-9, atol=1e-9)
    assert run.controller.law.calibration_summary() == sim.metrics["calibration"]
    assert sim.metrics["calibration"]["tare"][0]["bias_N"] == pytest.approx([1.0, -0.8], abs=0.1)


# ---- the industrial preset: force_limit with what a cell does about it ----------------------------------------
# configs/case3_1khz_force_limit_industrial.yaml: the preset, tare, the regulated 60 N, the joints' friction
# compensated from a model identified 20 % low, integral action in the position loop held at the cap, the
# surface velocity below the elastic mode, a cap margin for the spindle's force (docs/robust_control.md)
INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
# what tools/law_table.py --robust measures on the preset and the targets each case meets there; the rest
# are the shortfalls docs/robust_control.md explains
INDUSTRIAL_MET = {
    "lump 1 mm": ("peak", "nominal", "contact", "gouge"),
    "lump 0.1 mm": ("peak", "nominal", "contact", "gouge"),
    "pit 1 mm": ("peak", "nominal", "gouge"),
    "step 0.6 mm": ("peak", "nominal", "contact", "gouge"),
    "sine 0.3 mm": ("peak", "nominal", "contact"),
}


# J^T F sent whole (control.torque_scale off), for the tests below that measure a key's effect as it was measured
# before the configuration sent 98 % of it (docs/robust_control.md, "The contact force compensated short of all of
# it, re-measured")
WHOLE = "control.torque_scale.enabled=false"


def industrial(case, *overrides):
    """The case's feature on the industrial configuration, one pass."""
    name, ov = CASES[case]
    features = [o for o in ov if o.startswith("workpiece.features")]
    if name != "paper_case3_lump_1mm.yaml":  # the pit and the 0.1 mm lump: their own feature
        cfg = load_config(CONFIGS / name)
        features = ["workpiece.features=" + repr([f.model_dump(exclude_none=True) for f in cfg.workpiece.features])]
    return run(INDUSTRIAL, "scenario.passes=1", *features, *overrides).metrics


def target_met(m, target, case):
    if target == "peak":
        return m["fn_max_N"] <= 1.03 * F_NMAX
    if target == "nominal":
        return abs(m["fn_nominal_settled_N"] - F_NOM) <= 0.05 * F_NOM
    if target == "contact":
        return m["contact_loss_ms"] <= 1.0
    if target == "gouge":
        return m["gouge_max_mm"] <= 0.05
    return abs(m["feature_removed_vs_allowed"] - 1.0) <= 0.05


@pytest.mark.parametrize("case", list(INDUSTRIAL_MET))
def test_industrial_preset_targets_met(case):
    m = industrial(case)
    assert m["calibration"]["registration"]["touch_s"] is not None
    missed = [t for t in INDUSTRIAL_MET[case] if not target_met(m, t, case)]
    assert not missed, (missed, {k: m[k] for k in ("fn_max_N", "fn_nominal_settled_N", "contact_loss_ms",
                                                   "gouge_max_mm", "feature_removed_vs_allowed")})


# the targets each case misses on the preset (docs/robust_control.md, "Why the rest is missed"): strict xfail, so a
# change that meets one of them fails here until the tables say so
INDUSTRIAL_SHORTFALLS = {
    ("lump 1 mm", "removal"): "the cap holds 124-139 N, and with the plant's coefficients drifted ~10 % by then "
                              "the cap allows ~0.07 mm more than the undrifted model's 0.49 mm (0.836; the metric "
                              "took the undrifted depth until 2026-12-17 and read 0.958)",
    ("lump 0.1 mm", "removal"): "the position integral wound up by the touch-off lets go while the lump passes (the "
                                "tool 68 um past its path before it, 23 um behind on it), and the gears' unseen "
                                "deflection (~2 um/N) on the force the lump adds (docs/robust_control.md)",
    ("step 0.6 mm", "removal"): "the edge throws the tool back (the stale J^T F; cap_edge_prediction takes that "
                                "off: 0.60), and the cap then holds ~98 N against its 136 N limit (the drives' "
                                "torque-constant error against the position loop's stiffness at the cap)",
    ("sine 0.3 mm", "gouge"): "the tool yields ~3.3 um/N where the flanks pass the flat's level (~35 N): the gears' "
                              "unseen 2.0 um/N alone leave 0.059 mm, the motors' yield the rest; not a friction "
                              "reversal (docs/robust_control.md, \"The sine traced\")",
    ("sine 0.3 mm", "removal"): "the same yield on the crest (up to 0.17 mm left at 91 N): the gears alone leave 0.856",
}


@pytest.mark.parametrize("case,target", list(INDUSTRIAL_SHORTFALLS))
def test_industrial_preset_shortfalls(case, target, request):
    request.applymarker(pytest.mark.xfail(strict=True, reason=INDUSTRIAL_SHORTFALLS[(case, target)]))
    assert target_met(industrial(case), target, case)


def test_industrial_drift_correction_keeps_the_phase_margin():
    """The drift correction's time constant on the industrial configuration keeps the rule's 45 deg with the
    sensor chain's delay and the position loop's lag (0.1 s gave 44.1 deg)."""
    a = analyze(load_config(CONFIGS / INDUSTRIAL))
    drift = next(f for f in a["force_loops"] if f["loop"].startswith("drift"))
    assert drift["phase_margin_deg"] >= 45.0
    faster = analyze(load_config(CONFIGS / INDUSTRIAL, ["control.registration.drift_time_constant_s=0.1"]))
    assert next(f for f in faster["force_loops"] if f["loop"].startswith("drift"))["phase_margin_deg"] < 45.0


def test_industrial_case_is_the_law_tables_case():
    """The test's way to the cases is the table's (tools/law_table.py --robust): the same run."""
    from tools.law_table import REGULATED as TABLE_REGULATED
    from tools.law_table import preset_overrides, robust_overrides

    name, ov = CASES["lump 0.1 mm"]
    table = run(name, *TABLE_REGULATED, *ov, *preset_overrides("industrial"),
                *robust_overrides("industrial", 0.8)).metrics
    assert industrial("lump 0.1 mm")["fn_max_N"] == pytest.approx(table["fn_max_N"], rel=1e-9)


def test_industrial_configuration_is_the_law_tables_control():
    """What tools/law_table.py --robust puts on a case (ROBUST, the friction compensation, the gears) is the
    industrial configuration's control section, key for key (release_scale included)."""
    from tools.law_table import REGULATED as TABLE_REGULATED
    from tools.law_table import preset_overrides, robust_overrides

    table = load_config(CONFIGS / "paper_case1_pit.yaml", [*TABLE_REGULATED, *preset_overrides("industrial"),
                                                          *robust_overrides("industrial", 0.8)])
    shipped = load_config(CONFIGS / INDUSTRIAL)
    assert table.control.model_dump() == shipped.control.model_dump()
    assert shipped.control.force_limit.release_scale == 1.0


@pytest.mark.parametrize("off,fails", [
    (["control.force_limit.surface_velocity_hz=100"], "peak"),  # the limit follows the ~120 Hz elastic mode
    # the spindle's +5 % over the mean: the fixed margin and the one from the measured ripple (either holds it); with
    # the surface predicted across the reading's age the preset's lump holds 1.024 F_nmax without either (1.038
    # without that too): the margins are for the spread (test_ripple_margin_holds_the_cap_on_a_campaign_draw). With
    # J^T F sent at 98 % (control.torque_scale) it holds 1.007 without any of the three: here J^T F is sent whole
    (["control.force_limit.margin_N=0", "control.force_limit.ripple_margin_gain=0",
      "control.force_limit.horizon_includes_sensor_delay=false", "control.torque_scale.enabled=false"], "peak"),
    (["control.friction_compensation_Nm=[0, 0]"], "peak"),
    (["control.position_integral_rad_s=0"], "nominal"),  # friction's deadband holds the tool back
])
def test_each_measure_is_needed_on_the_industrial_lump(off, fails):
    assert target_met(industrial("lump 1 mm"), fails, "lump 1 mm")
    assert not target_met(industrial("lump 1 mm", *off), fails, "lump 1 mm")


def test_horizon_includes_the_reading_age_and_lowers_the_flank_overshoot():
    """The surface estimate is as old as the force reading: predicted across the command delay and the extra
    cycles, and with horizon_includes_sensor_delay across the sensor chain's age as well. On the preset's 1 mm lump
    the advancing flank then runs less over the limit (measured: 147.7 N against 150.1 N at the peak)."""
    on = make_law(load_config(CONFIGS / INDUSTRIAL))
    off = make_law(load_config(CONFIGS / INDUSTRIAL, ["control.force_limit.horizon_includes_sensor_delay=false"]))
    T = 1e-3
    assert off.horizon_s == pytest.approx((1 + 1.0) * T, rel=1e-12)
    assert on.horizon_s == pytest.approx((1 + 1.0) * T + on.sensor_delay_s, rel=1e-12)
    assert on.sensor_delay_s > 1.5e-3  # the preset's 1 ms latency, the 250 Hz Butterworth's group delay
    peak_on = industrial("lump 1 mm")["fn_max_N"]
    peak_off = industrial("lump 1 mm", "control.force_limit.horizon_includes_sensor_delay=false")["fn_max_N"]
    assert peak_on < peak_off - 1.0


def test_integral_push_limit_bounds_the_push_in_not_the_pull_back():
    """integral_push_limit_N: along n the position integral pushes in with at most that force (on the normal
    mass), pulls back with up to position_integral_limit_N, and at the cap (the limit fully in charge) does not push
    in at all; along the surface it keeps position_integral_limit_N."""
    from controller.law import _normal_mass

    cfg = load_config(CONFIGS / INDUSTRIAL, ["control.force_limit.integral_push_limit_N=1.5"])
    law, m_n, dt = make_law(cfg), _normal_mass(cfg), 1e-3
    nx, ny = law.frame.nx, law.frame.ny
    for _ in range(2000):  # the tool 1 mm short of its reference along n and along the surface
        ax, ay = law._position_integral(1e-3 * nx - 1e-3 * ny, 1e-3 * ny + 1e-3 * nx, dt)
    a_n, a_t = ax * nx + ay * ny, -ax * ny + ay * nx
    assert a_n * m_n == pytest.approx(1.5, rel=1e-9)
    assert a_t * m_n == pytest.approx(cfg.control.position_integral_limit_N, rel=1e-9)
    for _ in range(20000):  # past it: the pull back goes to the full limit
        ax, ay = law._position_integral(-1e-3 * nx, -1e-3 * ny, dt)
    assert (ax * nx + ay * ny) * m_n == pytest.approx(-cfg.control.position_integral_limit_N, rel=1e-9)
    for _ in range(20000):
        law._position_integral(1e-3 * nx, 1e-3 * ny, dt)
    law._engaged = 1.0  # the cap in charge: the push is let go at once
    ax, ay = law._position_integral(0.0, 0.0, dt)
    assert ax * nx + ay * ny == pytest.approx(0.0, abs=1e-12)
    off = make_law(load_config(CONFIGS / INDUSTRIAL))  # null: the box of position_integral_limit_N as before
    assert off.integral_push_limit_mps2 is None


def test_integral_push_limit_lets_the_tool_stay_on_its_path():
    """Measured, not shipped (docs/robust_control.md): with the push limited to 1.5 N the touch-off's approach no
    longer winds the integral up to push the tool ~65 um past its path, so the preset's 0.1 mm lump is cut deeper
    (removal 0.76 -> 0.86) and the step's nominal from 5.7 N over to 3.0 N under (65.7 -> 57.0 N); the cost is the
    1 mm lump's peak over the campaign's spread (held in 53 of 100 draws against 75)."""
    push = ["control.force_limit.integral_push_limit_N=1.5", WHOLE]  # at 98 %: removal 0.793 -> 0.765
    base, limited = industrial("lump 0.1 mm", WHOLE), industrial("lump 0.1 mm", *push)
    assert limited["feature_removed_vs_allowed"] > base["feature_removed_vs_allowed"] + 0.05
    assert limited["gouge_max_mm"] < base["gouge_max_mm"]
    step, step_limited = industrial("step 0.6 mm", WHOLE), industrial("step 0.6 mm", *push)
    assert abs(step_limited["fn_nominal_settled_N"] - F_NOM) < abs(step["fn_nominal_settled_N"] - F_NOM) - 2.0


def test_cap_gain_scales_the_limits_depth_error():
    """cap_gain: the limit's reference moved by (gain - 1) x (depth at the cap - measured depth), nothing else: the
    same state gives the gain-1 law's shift plus exactly that once the limit is in charge."""
    from controller.law import RobotState

    base = make_law(load_config(CONFIGS / INDUSTRIAL))
    hi = make_law(load_config(CONFIGS / INDUSTRIAL, ["control.force_limit.cap_gain=2.5"]))
    st = RobotState(1.0, 0.3, 1.2, 0.0, 0.0, 120.0, 0.0)  # 120 N along n = (1, 0): under the limit
    z, zd = 0.6, 0.6 + 2e-3  # the path 2 mm into the part: the limit is in charge
    for law in (base, hi):
        law.sensor_delay_s = 0.0  # the surface from this state's tool position
        out = law._shift(st, 1e-3, z, 0.0, zd, 0.0, 120.0)
        assert out[3] == 1.0
    d_base = base._shift(st, 1e-3, z, 0.0, zd, 0.0, 120.0)[0]
    d_hi = hi._shift(st, 1e-3, z, 0.0, zd, 0.0, 120.0)[0]
    S_m = base.model.depth_for_force(120.0) * 1e-3
    assert d_hi - d_base == pytest.approx(1.5 * (base.depth_cap_m - S_m), rel=1e-9, abs=1e-12)
    assert d_hi > d_base  # under the cap: in further


def test_cap_gain_speeds_the_approach_to_the_cap_after_the_step():
    """Measured, not shipped (docs/robust_control.md): at the cap the stale J^T F's dashpot sets the approach
    (analyze: 117 ms on the preset); twice the stiffness there cuts the step's removal shortfall (0.49 -> 0.62 of
    what the cap allows) with the peak held; over the campaign's spread it costs the 1 mm lump's peak (69 of 100
    draws against 75) and at three times the step goes unstable at two cycles of delay."""
    base = industrial("step 0.6 mm")
    hi = industrial("step 0.6 mm", "control.force_limit.cap_gain=2")
    assert hi["feature_removed_vs_allowed"] > base["feature_removed_vs_allowed"] + 0.08
    assert hi["fn_max_N"] <= 1.03 * F_NMAX and hi["contact_loss_ms"] == 0.0


# ---- the cap's own regulation (cap_regulation_per_s) ---------------------------------------------------------------
CAP_REG = ["control.force_limit.cap_regulation_per_s=10", "control.force_limit.cap_regulation_push_N=40"]


def _cap_on_a_spring(overrides, k_N_per_m, push_N, kt_error, t_end_s=2.0):
    """force_limit's cap alone along n on a linear spring (F = k x the tool's depth past the surface, at 0.6 m), the
    path 1 mm into it, one cycle of command delay, the reading fresh: the tool a mass m_n under the law's position
    loop (kp, kv on the reference the cap returns) and J^T F (the law's Fn_comp) through a drive whose torque constant
    is off by kt_error, plus a constant push_N along n (the held integral, friction left over). The measured force's
    mean over the last 0.3 s, and the law."""
    from controller.law import RobotState, _normal_mass

    cfg = load_config(CONFIGS / INDUSTRIAL, list(overrides))
    law, m = make_law(cfg), _normal_mass(cfg)
    law.sensor_delay_s, law.ripple_gain = 0.0, 0.0  # the limit fixed at F_nmax - margin_N
    assert (law.frame.nx, law.frame.ny) == (1.0, 0.0)
    T, sub = cfg.control.period_s, 20
    z_s, zd = 0.6, 0.6 + 1e-3
    z, v = z_s + 60.0 / k_N_per_m, 0.0  # at rest at 60 N
    cmd_prev = cmd = 0.0
    forces = []
    n = int(round(t_end_s / T))
    for i in range(n):
        F = k_N_per_m * max(z - z_s, 0.0)
        dz, dv, da, w, F_comp = law._shift(RobotState(i * T, 0.3, 1.2, 0.0, 0.0, F, 0.0), T, z, v, zd, 0.0, F)
        law._engaged = w
        # the command: the acceleration of the position loop on the shifted reference, and J^T F as a force
        cmd_prev, cmd = cmd, (cfg.control.kp * (zd + dz - z) + cfg.control.kv * (dv - v) + da, F_comp)
        a_cmd, f_comp = cmd_prev if i > 0 else cmd  # one cycle of command delay
        for _ in range(sub):
            F = k_N_per_m * max(z - z_s, 0.0)
            v += (a_cmd + ((1.0 + kt_error) * f_comp - F + push_N) / m) * T / sub
            z += v * T / sub
        if i * T >= t_end_s - 0.3:
            forces.append(k_N_per_m * max(z - z_s, 0.0))
    return float(np.mean(forces)), law, m


@pytest.mark.parametrize("k_N_per_m", [0.17e6, 0.5e6])
@pytest.mark.parametrize("push_N,kt_error", [(-1.0, 0.0), (0.0, -0.005), (-0.3, -0.005)])
def test_cap_regulation_settles_at_the_limit_on_a_spring(k_N_per_m, push_N, kt_error):
    """At the cap the contact force is compensated by J^T F, so the position loop alone holds the depth: the analytic
    fixed point without the regulation is m kp (S(F_lim) - S(F)) + push + kt_error x F = 0 (S the law's contact model's
    depth for a force, whatever the spring), 10-40 N under the limit for 1 N of push or 0.5 % of torque constant
    (k_c / (m kp) ~ 25). With cap_regulation_per_s the mean force settles at F_lim = F_nmax - margin_N within 1 %."""
    from scipy.optimize import brentq

    F_off, law, m = _cap_on_a_spring([], k_N_per_m, push_N, kt_error)
    kp, F_lim = law.kp, law.F_lim
    assert F_lim == pytest.approx(F_NMAX - 7.5)

    def S(F):
        return law.model.depth_for_force(F) * 1e-3

    F_fixed = brentq(lambda F: m * kp * (S(F_lim) - S(F)) + push_N + kt_error * F, 1.0, F_lim)
    assert F_off == pytest.approx(F_fixed, rel=0.01)  # the toy is the analytic loop
    assert F_off < 0.93 * F_lim  # the cap alone holds too little
    F_on, law_on, _ = _cap_on_a_spring(CAP_REG, k_N_per_m, push_N, kt_error)
    assert F_on == pytest.approx(F_lim, rel=0.01)
    assert 0.0 < law_on.cap_correction_N < 40.0  # within its bound, not held there


def test_cap_regulation_is_bounded_and_one_sided():
    """The correction stops at cap_regulation_push_N (a cap that needs more holds what that gives), and with
    cap_regulation_pull_N 0 a push that holds the tool past the limit is not taken back by it (the position
    integral's pull back is for that); with a pull bound it settles there too."""
    F_lim = F_NMAX - 7.5
    F_small, law, _ = _cap_on_a_spring([*CAP_REG[:1], "control.force_limit.cap_regulation_push_N=5"], 0.17e6, -1.0, 0.0)
    assert law.cap_correction_N == pytest.approx(5.0) and F_small < 0.97 * F_lim
    F_over, law, _ = _cap_on_a_spring(CAP_REG, 0.17e6, 0.4, 0.0)
    assert law.cap_correction_N == 0.0 and F_over > 1.03 * F_lim
    F_pulled, law, _ = _cap_on_a_spring([*CAP_REG, "control.force_limit.cap_regulation_pull_N=20"], 0.17e6, 0.4, 0.0)
    assert F_pulled == pytest.approx(F_lim, rel=0.01) and law.cap_correction_N < 0.0


def test_cap_regulation_keeps_out_of_the_paths_way_and_resets_without_contact():
    """The correction never puts the limit's reference as deep as the path (less the blend), which would hand the
    tool to the path with the correction still in; without contact it is 0."""
    from controller.law import RobotState

    law = make_law(load_config(CONFIGS / INDUSTRIAL, CAP_REG))
    law.sensor_delay_s = 0.0
    z, zd = 0.6, 0.6 + 0.5e-3  # the path 0.5 mm past the tool
    st = RobotState(1.0, 0.3, 1.2, 0.0, 0.0, 60.0, 0.0)
    for _ in range(3000):  # the force held at 60 N under the cap: the correction would grow without end
        law._engaged = 1.0
        law._shift(st, 1e-3, z, 0.0, zd, 0.0, 60.0)
    zs = z - law.model.depth_for_force(60.0) * 1e-3
    F_path = law.model.forces((zd - law.blend - zs) * 1e3)[0]
    assert law.cap_correction_N == pytest.approx(min(40.0, F_path - law.F_lim), rel=1e-6)
    assert law.zs + law.depth_cap_m <= zd - law.blend + 1e-12
    law._shift(RobotState(1.1, 0.3, 1.2, 0.0, 0.0, 0.0, 0.0), 1e-3, z, 0.0, zd, 0.0, 0.0)
    assert law.cap_correction_N == 0.0
    off = make_law(load_config(CONFIGS / INDUSTRIAL))
    assert off.cap_reg_rate == 0.0 and off.cap_correction_N == 0.0


def test_cap_regulation_waits_out_the_approach_and_gives_back_faster():
    """cap_regulation_after_s: nothing is wound in for the first after_s the limit is in charge (the approach to the
    cap), then it builds at cap_regulation_per_s; cap_regulation_back_per_s: a mean force over the limit takes it
    back at that rate, exactly (the mean held at a constant force: rate x error per second)."""
    from controller.law import RobotState

    law = make_law(load_config(CONFIGS / INDUSTRIAL, [*CAP_REG, "control.force_limit.cap_regulation_after_s=0.1",
                                                      "control.force_limit.cap_regulation_back_per_s=50"]))
    law.sensor_delay_s, law.ripple_gain = 0.0, 0.0
    z, zd, dt = 0.6, 0.6 + 2e-3, 1e-3

    def cycle(i, F):
        law._engaged = 1.0
        law._shift(RobotState(i * dt, 0.3, 1.2, 0.0, 0.0, F, 0.0), dt, z, 0.0, zd, 0.0, F)

    F_under = law.F_lim - 10.0
    for i in range(100):  # the first 0.1 s under the cap: held at 0 (the mean starts at the reading: no transient)
        cycle(i, F_under)
        assert law.cap_correction_N == 0.0
    for i in range(100, 200):  # then 10/s x 10 N for ~0.1 s
        cycle(i, F_under)
    assert law.cap_correction_N == pytest.approx(10.0 * 10.0 * 0.1, rel=0.02)
    c0 = law.cap_correction_N
    law._F_cap_mean = law._F_cap_mean2 = law.F_lim + 4.0  # the mean 4 N over: back at 50/s
    law.cap_reg_alpha = 0.0  # the mean held there
    cycle(200, law.F_lim + 4.0)
    assert law.cap_correction_N == pytest.approx(c0 - 50.0 * 4.0 * dt, rel=1e-9)


HANDOVER = ["control.registration.measured_stiffness=true", "control.registration.handover_integral_fraction=0",
            WHOLE]  # at 98 %: the lump's removal 0.692 -> 0.718 with the cap's regulation
# the cap's regulation as measured with the hand-over (docs/robust_control.md, "The cap's own regulation")
CAP_REG_MEASURED = ["control.force_limit.cap_regulation_per_s=20", "control.force_limit.cap_regulation_back_per_s=100",
                    "control.force_limit.cap_regulation_after_s=0.05", "control.force_limit.integral_push_limit_N=3"]


def test_cap_regulation_gives_the_lump_its_cut_back_with_the_handover():
    """Measured, not shipped (docs/robust_control.md): with the touch-off's hand-over the step's nominal is met but the
    1 mm lump's cap holds 110-124 N and removes 0.735 of what it allows (0.840 shipped); with the cap regulating itself
    (and the integral's push at the cap let go, integral_push_limit_N) it removes 0.853 at <= 1.03 F_nmax, and the
    step's nominal stays met. (Within 5 % it is not: the mean is held at F_nmax less the ripple margin, and the part's
    drifted contact allows more depth than that force cuts.)"""
    keys = industrial("lump 1 mm", *HANDOVER)
    lump = industrial("lump 1 mm", *HANDOVER, *CAP_REG_MEASURED)
    assert lump["feature_removed_vs_allowed"] > keys["feature_removed_vs_allowed"] + 0.08
    assert all(target_met(lump, t, "lump 1 mm") for t in ("peak", "nominal", "gouge", "contact")), lump
    step = industrial("step 0.6 mm", *HANDOVER, *CAP_REG_MEASURED)
    assert all(target_met(step, t, "step 0.6 mm") for t in ("peak", "nominal", "gouge", "contact"))


def test_ripple_margin_is_the_rms_of_the_force_about_its_mean():
    """The law's ripple estimate on a steady sinusoidal force F0 (1 + a sin 2 pi f t): the rms a / sqrt(2) of the
    excursion about the 10 Hz mean (which passes |1 - H| of it, H its first-order response at f), and the limit
    placed gain x that x F_nmax under F_nmax."""
    law = make_law(load_config(CONFIGS / INDUSTRIAL))
    dt, F0, a, f = 1e-3, 60.0, 0.08, 95.0
    for k in range(3000):
        law._ripple_margin(F0 * (1.0 + a * math.sin(2 * math.pi * f * k * dt)), dt)
    fc = 10.0  # the mean's cut-off; the discrete first-order filter's response at f
    alpha = 1.0 - math.exp(-2 * math.pi * fc * dt)
    z = complex(math.cos(2 * math.pi * f * dt), math.sin(2 * math.pi * f * dt))
    h = alpha / (1.0 - (1.0 - alpha) / z)
    assert law.ripple_rel == pytest.approx(abs(1.0 - h) * a / math.sqrt(2.0), rel=0.02)
    margin = law.ripple_gain * law.ripple_rel * F_NMAX
    assert margin > law.margin_N
    assert law.depth_cap_m == pytest.approx(law.model.depth_for_force(F_NMAX - margin) * 1e-3, rel=1e-12)
    quiet = make_law(load_config(CONFIGS / INDUSTRIAL))
    for _ in range(3000):  # no ripple: the fixed margin stands
        quiet._ripple_margin(F0, dt)
    assert quiet.depth_cap_m == pytest.approx(quiet.model.depth_for_force(F_NMAX - quiet.margin_N) * 1e-3, rel=1e-12)


def _ripple_law(*overrides):
    return make_law(load_config(CONFIGS / INDUSTRIAL, ["control.force_limit.ripple_periodic=true", *overrides]))


def _mean_passes(f_hz, dt=1e-3, fc=10.0):
    """|1 - H| at f: how much of a sinusoid the excursion about the law's 10 Hz mean (first-order) keeps."""
    alpha = 1.0 - math.exp(-2 * math.pi * fc * dt)
    z = complex(math.cos(2 * math.pi * f_hz * dt), math.sin(2 * math.pi * f_hz * dt))
    return abs(1.0 - alpha / (1.0 - (1.0 - alpha) / z))


def test_periodic_ripple_is_the_spindle_components_rms():
    """ripple_periodic: on a steady force F0 (1 + a1 sin w t + a2 sin 2 w t), w the spindle's, the ripple is the rms
    of the two components about the 10 Hz mean, sqrt((|1 - H1| a1)^2 + (|1 - H2| a2)^2) / sqrt(2), as the plain
    estimate gives; a component at another frequency (30 Hz) is not ripple, where the plain estimate counts it."""
    from controller.law import spindle_hz

    f_s = spindle_hz(load_config(CONFIGS / INDUSTRIAL))
    dt, F0, a1, a2 = 1e-3, 60.0, 0.03, 0.02
    law, plain = _ripple_law(), make_law(load_config(CONFIGS / INDUSTRIAL))
    assert law.ripple_spindle_hz == pytest.approx(f_s) and law.ripple_harmonics == 2
    for k in range(3000):
        t = k * dt
        F = F0 * (1.0 + a1 * math.sin(2 * math.pi * f_s * t) + a2 * math.sin(4 * math.pi * f_s * t))
        law._ripple_margin(F, dt, t)
        plain._ripple_margin(F, dt, t)
    expected = math.hypot(_mean_passes(f_s) * a1, _mean_passes(2 * f_s) * a2) / math.sqrt(2.0)
    assert law.ripple_rel == pytest.approx(expected, rel=0.02)
    assert plain.ripple_rel == pytest.approx(expected, rel=0.02)
    other, plain = _ripple_law(), make_law(load_config(CONFIGS / INDUSTRIAL))
    for k in range(3000):
        F = F0 * (1.0 + 0.05 * math.sin(2 * math.pi * 30.0 * k * dt))
        other._ripple_margin(F, dt, k * dt)
        plain._ripple_margin(F, dt, k * dt)
    assert plain.ripple_rel == pytest.approx(_mean_passes(30.0) * 0.05 / math.sqrt(2.0), rel=0.02)
    assert other.ripple_rel < 0.02 * plain.ripple_rel


def test_periodic_ripple_does_not_read_a_flank_as_ripple():
    """The 1 mm lump's rising flank as the law sees it before the cap engages: the force 70 -> 110 N over 40 ms,
    steady by the law's test (the 10 Hz mean within 20 % of the 2 Hz one). The plain estimate reads the rise as
    ripple (on the preset: 1.85 -> 5.96 % rms, the margin 7.5 -> 11.2 N); the periodic one stays at the spindle's."""
    from controller.law import spindle_hz

    f_s = spindle_hz(load_config(CONFIGS / INDUSTRIAL))
    dt, a = 1e-3, 0.03
    law, plain = _ripple_law(), make_law(load_config(CONFIGS / INDUSTRIAL))

    def force(t):
        rise = 40.0 * min(max((t - 2.0) / 0.04, 0.0), 1.0)  # the flank, from t = 2 s
        return (70.0 + rise) * (1.0 + a * math.sin(2 * math.pi * f_s * t))

    for k in range(2000):  # the flat before it
        law._ripple_margin(force(k * dt), dt, k * dt)
        plain._ripple_margin(force(k * dt), dt, k * dt)
    before, plain_before = law.ripple_rel, plain.ripple_rel
    assert before == pytest.approx(_mean_passes(f_s) * a / math.sqrt(2.0), rel=0.02)
    for k in range(2000, 2040):
        law._ripple_margin(force(k * dt), dt, k * dt)
        plain._ripple_margin(force(k * dt), dt, k * dt)
    assert plain.ripple_rel > 1.5 * plain_before  # the plain estimate counts the flank
    assert law.ripple_rel == pytest.approx(before, rel=0.05)


def test_periodic_ripple_harmonics_stay_below_nyquist():
    """At 1 kHz the spindle's 95.5 Hz has its first 5 harmonics below the 500 Hz Nyquist; at 400 Hz control 2; at
    150 Hz none (the reading cannot show the spindle's force: the periodic ripple reads 0, margin_N stands)."""
    from controller.law import _harmonics_below_nyquist

    assert _harmonics_below_nyquist(95.5, 4, 1e-3) == 4
    assert _harmonics_below_nyquist(95.5, 4, 1.0 / 400.0) == 2  # 191 Hz < 200 Hz < 286.5 Hz
    assert _harmonics_below_nyquist(95.5, 2, 1.0 / 150.0) == 0


def test_periodic_ripple_gives_the_lump_more_of_its_cut():
    """On the preset (one pass) the plain ripple estimate reads the 1 mm lump's own flank as ripple and places the
    limit 11.2 N under F_nmax; the periodic one leaves it at the fixed 7.5 N: more of the cut (0.840 -> 0.864 in the
    targets table), the peak still within 1.03 F_nmax (docs/robust_control.md, "Where the 1 mm lump's cut is lost")."""
    plain = industrial("lump 1 mm")
    periodic = industrial("lump 1 mm", "control.force_limit.ripple_periodic=true")
    assert periodic["feature_removed_vs_allowed"] > plain["feature_removed_vs_allowed"] + 0.015
    assert all(target_met(periodic, t, "lump 1 mm") for t in ("peak", "nominal", "contact", "gouge")), periodic


def test_surface_notch_removes_the_spindle_from_the_surface_estimate_only():
    """surface_notch_spindle: the force the surface estimate is taken from passes notches at the spindle's frequency
    and its 2nd harmonic (gain < 1e-3 there, ~1 at 5 Hz), its group delay sum 1 / (q 2 pi h f) is added to the age
    of the tool position paired with it (exact on a ramp), and J^T F keeps the unfiltered reading."""
    from controller.law import ForceFilter, spindle_hz

    cfg = load_config(CONFIGS / INDUSTRIAL, ["control.force_limit.surface_notch_spindle=true"])
    f_s, fl = spindle_hz(cfg), cfg.control.force_limit
    for h in (1, 2):
        assert _steady_gain(ForceFilter.spindle_notch(fl, 1e-3, f_s), h * f_s) < 1e-3
    assert _steady_gain(ForceFilter.spindle_notch(fl, 1e-3, f_s), 5.0) == pytest.approx(1.0, abs=0.02)
    law = make_law(cfg)
    delay = sum(1.0 / (fl.notch_q * 2 * math.pi * h * f_s) for h in (1, 2))
    assert law.surface_filter_delay_s == pytest.approx(delay, rel=1e-12)
    assert law.sensor_delay_s == pytest.approx(make_law(load_config(CONFIGS / INDUSTRIAL)).sensor_delay_s, rel=1e-12)
    age = law.sensor_delay_s + delay
    for k in range(20):  # the tool on a ramp z = 1e-3 t: the position paired with the force is age old
        z_then = law._z_at(k * 1e-3, 1e-3 * k * 1e-3)
    assert z_then == pytest.approx(1e-3 * (19e-3 - age), abs=1e-12)
    # the force the law compensates (J^T F) is the reading itself: the ripple passes
    assert law.force_filter is None


def test_surface_notch_gives_the_lump_more_of_its_cut():
    """On the preset the limit follows the spindle's ripple through the surface estimate, and the one-sided surface
    velocity (only an advancing surface is predicted) rectifies it: the mean force at the cap sits lower. With the
    estimate notched the 1 mm lump's mean over its middle is ~4 N higher, its removal 0.840 -> 0.872 in the targets
    table, the peak within 1.03 F_nmax (docs/robust_control.md, "Where the 1 mm lump's cut is lost")."""
    plain = industrial("lump 1 mm")
    notched = industrial("lump 1 mm", "control.force_limit.surface_notch_spindle=true")
    assert notched["feature_removed_vs_allowed"] > plain["feature_removed_vs_allowed"] + 0.015
    assert notched["fn_feature_median_N"] > plain["fn_feature_median_N"] + 2.0
    assert all(target_met(notched, t, "lump 1 mm") for t in ("peak", "nominal", "contact", "gouge")), notched


def test_surface_notch_keeps_the_reading_where_its_ringing_leaves_contact():
    """A campaign draw's pit (two cycles of delay, 2 ms of latency): at the pit's edge the notched force rings below
    the contact threshold while the reading is above it; the surface is then taken from the reading (the run used to
    divide by a zero depth there)."""
    m = industrial("pit 1 mm", "control.force_limit.surface_notch_spindle=true", "plant.command_delay_cycles=2",
                   "plant.sensor.latency_s=0.002", "plant.drive.torque_constant_error_pct=[4.56, -4.68]",
                   "plant.calibration.link_length_error_mm=[-0.42, -0.47]", "plant.sensor.seed=1468114303",
                   "plant.calibration.surface_offset_mm=0.128", "plant.process.coefficient_drift_pct=-10.5")
    assert m["fn_max_N"] <= 1.03 * F_NMAX


def test_ripple_margin_holds_the_cap_on_a_campaign_draw():
    """A draw of the campaign's spread: two cycles of delay, torque constants -5 / +5 %, 2 ms of sensor latency.
    The arm's mode amplifies the spindle's force more than the fixed margin allows for; the margin from the
    measured ripple holds the 1 mm lump under the cap."""
    draw = ["plant.command_delay_cycles=2", "plant.drive.torque_constant_error_pct=[-5, 5]",
            "plant.sensor.latency_s=0.002", WHOLE]  # at 98 % the fixed margin alone holds it too
    assert target_met(industrial("lump 1 mm", *draw), "peak", "lump 1 mm")
    fixed = industrial("lump 1 mm", *draw, "control.force_limit.ripple_margin_gain=0")
    assert not target_met(fixed, "peak", "lump 1 mm")


def test_the_measures_hold_the_cap_at_two_cycles_of_delay():
    """At two cycles of command delay the plain force_limit on the industrial preset loses the elastic mode
    (a surface velocity filtered at 100 Hz follows it); with the measures the 1 mm lump stays under the cap."""
    m = industrial("lump 1 mm", "plant.command_delay_cycles=2")
    assert m["fn_max_N"] <= 1.03 * F_NMAX and m["contact_loss_ms"] == 0.0
    name, _ = CASES["lump 1 mm"]
    plain = run(name, "control.law=force_limit", "control.tare.enabled=true", "plant.preset=industrial",
                "plant.command_delay_cycles=2").metrics
    assert plain["fn_max_N"] > 2.0 * F_NMAX


def test_the_paper_gains_alone_miss_the_industrial_targets():
    """Without the measures (tare and the regulated nominal only) the nominal is far off: what friction's
    deadband does with the paper's 9.4 kN/m position loop (grind analyze)."""
    name, _ = CASES["lump 1 mm"]
    m = run(name, *REGULATED, "plant.preset=industrial").metrics
    assert m["fn_nominal_settled_N"] < 0.8 * F_NOM
    a = analyze(load_config(CONFIGS / name, [*REGULATED, "plant.preset=industrial"]))
    assert a["plant_limits"]["friction"]["position_deadband_mm"] == pytest.approx(0.226, abs=0.005)


# ---- the law's own force filter (force_limit.force_lowpass_hz, notch_spindle) ------------------------------------
def _steady_gain(flt, f_hz, fs=1000.0, n=4000):
    out = [flt(math.sin(2 * math.pi * f_hz * k / fs), 0.0)[0] for k in range(n)]
    return float(np.max(np.abs(out[n // 2:])))


@pytest.mark.parametrize("order,fc", [(1, 40.0), (2, 40.0), (2, 250.0)])
def test_force_filter_low_pass_is_3_db_down_at_its_cut_off(order, fc):
    from controller.law import ForceFilter, ForceLimitConfig

    f = ForceLimitConfig(force_lowpass_hz=fc, force_lowpass_order=order)
    if order == 2:  # the bilinear Butterworth, pre-warped: exactly 1/sqrt(2) at fc
        assert _steady_gain(ForceFilter.from_config(f, 1e-3, None), fc) == pytest.approx(2 ** -0.5, rel=2e-3)
    else:  # exponential smoothing: |alpha / (1 - (1 - alpha) e^-jw)|
        a = 1.0 - math.exp(-2 * math.pi * fc / 1000.0)
        w = 2 * math.pi * fc / 1000.0
        g = a / abs(1.0 - (1.0 - a) * complex(math.cos(w), -math.sin(w)))
        assert _steady_gain(ForceFilter.from_config(f, 1e-3, None), fc) == pytest.approx(g, rel=2e-3)
    flt = ForceFilter.from_config(f, 1e-3, None)
    assert [flt(7.0, -3.0) for _ in range(3)] == [pytest.approx((7.0, -3.0))] * 3  # starts at rest, DC gain 1
    assert flt.delay_s == pytest.approx((1.0 if order == 1 else math.sqrt(2.0)) / (2 * math.pi * fc))


def test_force_filter_notch_removes_the_spindle_frequency_and_its_harmonic():
    from controller.law import ForceFilter, ForceLimitConfig, spindle_hz

    cfg = load_config(CONFIGS / INDUSTRIAL)
    f_s = spindle_hz(cfg)
    assert f_s == pytest.approx(cfg.grinding.wheel_speed_mps / (math.pi * cfg.grinding.wheel_diameter_mm * 1e-3))
    f = ForceLimitConfig(notch_spindle=True, notch_harmonics=2, notch_q=2.0)
    for h in (1, 2):
        assert _steady_gain(ForceFilter.from_config(f, 1e-3, f_s), h * f_s) < 1e-3
    assert _steady_gain(ForceFilter.from_config(f, 1e-3, f_s), 5.0) == pytest.approx(1.0, abs=0.02)
    law = make_law(load_config(CONFIGS / INDUSTRIAL, ["control.force_limit.notch_spindle=true"]))
    assert law.force_filter is not None and law.sensor_delay_s > make_law(cfg).sensor_delay_s


GEARS = "control.force_limit.gear_stiffness_Nm_per_rad=[85000, 28000]"  # the preset's gears, as identified
FULL = "control.force_limit.release_scale=1"  # all of the deflection (what the configuration ships)
PART = "control.force_limit.release_scale=0.3"  # the fraction that keeps the harsh pit's contact
NO_GEARS = "control.force_limit.gear_stiffness_Nm_per_rad=null"


def test_release_pulls_the_path_back_by_the_deflection_at_the_nominal():
    """gear_stiffness_Nm_per_rad: once the part is registered and the tool has been loaded in this pass, the path is
    pulled back along n by n^T J K^-1 J^T (n + r t) x the nominal force (r the cut's measured Ft / Fn), all of it at
    0 N, half at half of release_below_N, none above it; none in a pass's approach or before the registration."""
    from controller.law import RobotState

    law = make_law(load_config(CONFIGS / INDUSTRIAL, [GEARS, FULL]))
    reg, k = law.registration, (85000.0, 28000.0)
    q1, q2 = 0.3, 1.2
    t_pass = law.timeline.total_s / 2  # the second pass's start (of two): one pass throughout
    loaded = RobotState(t_pass, q1, q2, 0.0, 0.0, 60.0, 21.0)  # n = (1, 0): Fn 60 N, Ft 21 N along t = (0, 1)
    assert law._release(loaded, 60.0) == 0.0 and law._release_pass is None  # not registered yet
    reg.registered = True
    assert law._release(RobotState(t_pass, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0) == 0.0  # not loaded in this pass
    for _ in range(2000):  # firm contact: the tangential proportion settles at 21 / 60
        assert law._release(loaded, 60.0) == 0.0
    J = np.array(jacobian(law.arm, q1, q2)).reshape(2, 2)
    C = J @ np.diag([1.0 / k[0], 1.0 / k[1]]) @ J.T  # the gears' compliance at the tool
    expected = -(C @ np.array([1.0, 21.0 / 60.0]))[0] * F_NOM
    assert expected < -50e-6  # ~0.1 mm: the size of a cut
    free = RobotState(t_pass, q1, q2, 0.0, 0.0, 0.0, 0.0)
    assert law._release(free, 0.0) == pytest.approx(expected, rel=1e-6)
    half = 0.5 * law.release_below_N
    assert law._release(RobotState(t_pass, q1, q2, 0.0, 0.0, half, 0.0), half) == pytest.approx(0.5 * expected,
                                                                                               rel=1e-6)
    assert law._release(RobotState(t_pass, q1, q2, 0.0, 0.0, 30.0, 0.0), 30.0) == 0.0
    off = make_law(load_config(CONFIGS / INDUSTRIAL, [NO_GEARS]))
    assert off.gear_compliance is None  # null: the path as registered


@pytest.mark.parametrize("scale", [0.0, 0.25, 0.35, 0.5, 1.0])
def test_release_scale_pulls_the_path_back_by_that_fraction(scale):
    """release_scale: the pull-back is scale x n^T J K^-1 J^T (n + r t) x the nominal force (the analytic
    compliance at the tool, r the cut's measured Ft / Fn), within 1e-9 m at 0 N, half of it at half of
    release_below_N, none above it."""
    from controller.law import RobotState

    law = make_law(load_config(CONFIGS / INDUSTRIAL, [GEARS, f"control.force_limit.release_scale={scale}"]))
    assert law.release_scale == scale
    law.registration.registered = True
    k, q1, q2 = (85000.0, 28000.0), 0.4, 1.1
    t_pass = law.timeline.total_s / 2
    for _ in range(2000):  # firm contact, Ft / Fn = 0.35
        assert law._release(RobotState(t_pass, q1, q2, 0.0, 0.0, 60.0, 21.0), 60.0) == 0.0
    r = law._ft_ratio
    assert r == pytest.approx(0.35, rel=1e-6)
    J = np.array(jacobian(law.arm, q1, q2)).reshape(2, 2)
    C = J @ np.diag([1.0 / k[0], 1.0 / k[1]]) @ J.T
    full = -(C @ np.array([1.0, r]))[0] * F_NOM  # n = (1, 0), t = (0, 1)
    assert full < -50e-6
    assert law._release(RobotState(t_pass, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0) == pytest.approx(scale * full, abs=1e-9)
    half = 0.5 * law.release_below_N
    assert law._release(RobotState(t_pass, q1, q2, 0.0, 0.0, half, 0.0), half) == pytest.approx(
        0.5 * scale * full, abs=1e-9)
    assert law._release(RobotState(t_pass, q1, q2, 0.0, 0.0, 30.0, 0.0), 30.0) == 0.0


def test_release_is_off_in_the_next_pass_until_the_tool_is_loaded_there():
    """The configuration's two passes: loaded in the first, the path is pulled back when the force goes there; in
    the second pass's approach (no force yet) it is not, though the first pass was loaded; once the tool is loaded
    in the second pass a loss of force is a release again."""
    from controller.law import RobotState

    law = make_law(load_config(CONFIGS / INDUSTRIAL, [GEARS, FULL]))
    tl = law.timeline
    assert tl.passes == 2
    law.registration.registered = True
    q1, q2 = 0.3, 1.2
    t0, t1 = 0.5 * tl.pass_duration_s, 1.5 * tl.pass_duration_s  # within pass 0, within pass 1
    assert tl.phase(t0)[0] == 0 and tl.phase(t1)[0] == 1
    assert law._release(RobotState(t0, q1, q2, 0.0, 0.0, 60.0, 21.0), 60.0) == 0.0  # loaded in pass 0
    released = law._release(RobotState(t0, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0)
    assert released < -50e-6
    assert law._release(RobotState(t1, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0) == 0.0  # pass 1's approach
    assert law._release(RobotState(t1, q1, q2, 0.0, 0.0, 5.0, 0.0), 5.0) == 0.0  # touching, not yet loaded
    assert law._release(RobotState(t1, q1, q2, 0.0, 0.0, 60.0, 21.0), 60.0) == 0.0  # loaded in pass 1
    assert law._release(RobotState(t1, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0) == pytest.approx(released, rel=1e-3)


def test_release_keeps_the_tool_off_the_pits_far_wall():
    """Over the pit the force goes and the tool, relieved of the gears' deflection (~2.2 um/N at the nominal),
    stands ~0.1 mm below the level the flat was cut to when the far wall comes back; with all of the pull-back it
    meets the wall at that level. Measured on the preset (docs/robust_control.md): the far wall's cut 0.095 -> under
    0.03 mm below the flat with all of it (shipped), ~0.06 mm with 0.3 of it; the pit's gouge is the near wall's
    either way (0.068 / 0.071 mm, the release faster than the reading). The near wall's own measure
    (release_rate_N_per_s) is off here: test_surface_falling_meets_the_pits_gouge is its. Measured without
    light_contact_integral_hold_N too (with it, all of the pull-back the same; with 0.3 of it the far wall 0.066 mm,
    the gouge 0.070 mm), and without the hand-over bleed (with it the near wall's 0.062 against 0.058 mm)."""
    def wall_gouges(*ov):
        res = run(INDUSTRIAL, "scenario.passes=1", "workpiece.features=[{kind: pit, center_mm: 15.0, depth_mm: 1.0, "
                  "width_mm: 5.0, edge_mm: 0.5}]", "control.force_limit.release_rate_N_per_s=null",
                  "control.registration.light_contact_integral_hold_N=null", *NO_HANDOVER_BLEED, *ov)
        before, after = res.profiles[0]
        h = res.metrics["path_height_mm"]
        far = (res.s_grid > 17.0) & (res.s_grid < 17.6) & (before > h)
        return float(np.max(h - after[far])), res.metrics

    base, m_base = wall_gouges(NO_GEARS)
    full, m_full = wall_gouges(GEARS, FULL)
    shipped, m_shipped = wall_gouges(PART)
    assert base > 0.07 and full < 0.03
    assert full + 0.03 < shipped < base - 0.02  # 0.3 of the pull-back: part of the way
    assert m_full["gouge_max_mm"] < m_base["gouge_max_mm"] - 0.01
    # the near wall's either way (0.068 / 0.071 mm; the drift rate, carried only in contact, stops a few ms apart)
    assert m_shipped["gouge_max_mm"] == pytest.approx(m_full["gouge_max_mm"], abs=0.004)
    assert m_shipped["gouge_max_mm"] > shipped + 0.005
    for m in (m_full, m_shipped):
        assert abs(m["fn_nominal_settled_N"] - F_NOM) <= 0.05 * F_NOM


def _harsh_pit(*extra):
    from tools.law_table import REGULATED as TABLE_REGULATED
    from tools.law_table import preset_overrides, robust_overrides

    ov = [*TABLE_REGULATED, *preset_overrides("industrial_harsh"), *robust_overrides("industrial_harsh", 0.8)]
    return simulate(load_config(CONFIGS / "paper_case1_pit.yaml", [*ov, *extra])).metrics


def test_part_of_the_pull_back_keeps_the_contact_on_the_harsh_pit():
    """tools/law_table.py --robust's pit 1 mm on the harsh preset: all of the deflection meets the far wall at the
    flat's level, where the light contact after the pit rings to 0 N (15 ms lost); 0.3 of it keeps the contact
    the plain law keeps, and still pulls the far wall back."""
    without, full, part = _harsh_pit(NO_GEARS), _harsh_pit(FULL), _harsh_pit(PART)
    assert without["contact_loss_ms"] == 0.0
    assert full["contact_loss_ms"] > 5.0
    assert part["contact_loss_ms"] <= without["contact_loss_ms"]
    assert part["gouge_max_mm"] < without["gouge_max_mm"] - 0.01


@pytest.mark.xfail(strict=True, reason="the shipped configuration pulls back all of the deflection (release_scale 1):"
                   " 14 ms of contact lost on the harsh pit (10 with release_ramp_s, which costs the cap at two"
                   " cycles); 0.3 keeps it but lets 5 of the campaign's 200 pits go over the cap"
                   " (docs/robust_control.md, \"The pull-back's size\", \"The near wall in figures\")")
def test_release_does_not_lose_contact_on_the_harsh_pit():
    """The pull-back must not cost contact where the plain law keeps it, as shipped (the gears' stiffness as
    identified)."""
    shipped = _harsh_pit()
    assert shipped["contact_loss_ms"] <= _harsh_pit(NO_GEARS)["contact_loss_ms"]


def test_release_leaves_the_lump_as_it_was():
    """On the 1 mm lump the force never falls under release_below_N on the part's face: the targets' figures are the
    same with the key as without."""
    base, released = industrial("lump 1 mm", NO_GEARS), industrial("lump 1 mm", GEARS)
    for key in ("fn_max_N", "fn_nominal_settled_N", "gouge_max_mm", "feature_removed_vs_allowed"):
        assert released[key] == pytest.approx(base[key], rel=1e-6), key


@pytest.mark.parametrize("overrides,key", [
    (["control.force_limit.gear_stiffness_Nm_per_rad=[0, 28000]"], "control.force_limit.gear_stiffness_Nm_per_rad"),
    (["control.force_limit.gear_stiffness_Nm_per_rad=[85000]"], "control.force_limit.gear_stiffness_Nm_per_rad"),
    ([GEARS, "control.force_limit.release_below_N=0"], "control.force_limit.release_below_N"),
    ([GEARS, "control.force_limit.release_below_N=60"], "control.force_limit.release_below_N"),
    ([GEARS, "control.nominal_force_N=null"], "control.force_limit.gear_stiffness_Nm_per_rad"),
    ([GEARS, "control.force_limit.release_scale=-0.1"], "control.force_limit.release_scale"),
    ([GEARS, "control.force_limit.release_scale=1.5"], "control.force_limit.release_scale"),
    ([GEARS, "control.force_limit.release_scale=half"], "control.force_limit.release_scale"),
])
def test_cli_names_the_bad_release_keys(overrides, key, capsys):
    err = sim_refusal_err(CONFIGS / INDUSTRIAL, overrides, capsys)
    assert key in err and len(err.strip().splitlines()) == 1


# ---- the surface dropping away under a loaded tool (release_rate_N_per_s) ------------------------------------
RATE = "control.force_limit.release_rate_N_per_s=4500"  # what the industrial configuration ships
NO_RATE = "control.force_limit.release_rate_N_per_s=null"


def _falls_on_a_ramp(law, rate_N_per_s, F0=60.0, n_settle=400, n_ramp=40):
    """law._surface_falls over n_settle cycles at F0, then a ramp at rate_N_per_s (N/s, < 0: falling)."""
    dt = law.period
    law.zs = 0.0  # in contact (the surface estimate is known)
    t0 = getattr(law, "_test_t", 0.0)
    for k in range(n_settle):
        assert not law._surface_falls(t0 + k * dt, F0, dt, 0.0)
    t0 += (n_settle - 1) * dt  # the last settled reading's time: the ramp's readings follow one period apart
    out = [law._surface_falls(t0 + k * dt, F0 + rate_N_per_s * dt * k, dt, 0.0) for k in range(1, n_ramp + 1)]
    law._test_t = t0 + (n_ramp + 1) * dt
    return out


@pytest.mark.parametrize("rate", [-6000.0, -9000.0])
def test_surface_falls_when_the_force_falls_fast_from_the_nominal(rate):
    """release_rate_N_per_s: on a ramp down from the nominal the rate low-passed at release_rate_lowpass_hz (first
    order, a = 1 - exp(-2 pi f T)) is rate (1 - (1 - a)^k) after k readings, and the 20 Hz mean before reading k lags
    the ramp by |rate| T (1 - b) / b (1 - (1 - b)^(k-1)); the surface falls exactly where the closed forms are past
    all three thresholds (rate, release_rate_below_N under the nominal, release_rate_drop_N under the mean)."""
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [RATE]))
    law.registration.registered = True
    T = law.period
    a = 1.0 - math.exp(-2.0 * math.pi * 400.0 * T)
    b = 1.0 - math.exp(-2.0 * math.pi * 20.0 * T)
    got = _falls_on_a_ramp(law, rate)
    expected = []
    for k in range(1, len(got) + 1):
        r = rate * (1.0 - (1.0 - a) ** k)
        F = F_NOM + rate * T * k
        mean_before = F_NOM + rate * T * ((k - 1) - (1.0 - b) / b * (1.0 - (1.0 - b) ** (k - 1)))
        expected.append(-r > 4500.0 and F < F_NOM - 2.0 and mean_before - F > 5.0)
    assert got == expected
    assert any(got)


def test_surface_does_not_fall_slowly_from_the_cap_or_before_the_registration():
    """Not on a fall slower than the threshold (the sine's flanks, the spindle's ripple: under 2.2 kN/s on the
    preset), not on a fast fall from the cap that stays over the nominal, not before the touch-off registered the
    part, not with the limit in charge."""
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [RATE]))
    law.registration.registered = True
    assert not any(_falls_on_a_ramp(law, -3000.0, n_ramp=19))  # 60 -> 3 N at 3 kN/s
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [RATE]))
    law.registration.registered = True
    assert not any(_falls_on_a_ramp(law, -10000.0, F0=150.0, n_ramp=8))  # 150 -> 70 N: over the nominal
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [RATE]))
    assert not any(_falls_on_a_ramp(law, -9000.0))  # not registered
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [RATE]))
    law.registration.registered = True
    law.zs, dt = 0.0, law.period
    for k in range(400):
        law._surface_falls(k * dt, F_NOM, dt, 1.0)
    assert not any(law._surface_falls((400 + k) * dt, F_NOM - 9000.0 * dt * k, dt, 1.0)
                   for k in range(1, 40))  # the cap's


def test_surface_falls_only_once_loaded_at_the_nominal_again():
    """Armed once the 20 Hz mean has been within release_rate_drop_N of the nominal for 0.15 s, disarmed by a loss of
    contact: the light contact's chatter after a pit (0-25 N at ~140 Hz) is not a release, however fast it falls;
    back at the nominal it is armed again."""
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [RATE]))
    law.registration.registered = True
    dt = law.period
    assert any(_falls_on_a_ramp(law, -9000.0))  # from the nominal: a release
    t0 = law._test_t
    law.zs = None  # the contact lost (over the pit)
    assert not law._surface_falls(t0, 0.0, dt, 0.0)
    law.zs = 0.0  # the chatter after the far wall: 25 N falling to 5 N at 6.7 kN/s, up again, over and over
    chatter = [(25.0, 18.3, 11.7, 5.0, 11.7, 18.3)[k % 6] for k in range(600)]
    assert not any(law._surface_falls(t0 + (k + 1) * dt, F, dt, 0.0) for k, F in enumerate(chatter))
    law._fall_band_since = 0.0  # (were it armed, the chatter's falls would pass the other thresholds)
    assert any(law._surface_falls(t0 + (601 + k) * dt, F, dt, 0.0) for k, F in enumerate(chatter[:12]))
    law._test_t = t0 + 700 * dt
    assert any(_falls_on_a_ramp(law, -9000.0))  # loaded at the nominal again: armed


@pytest.mark.parametrize("fraction", [1.0, 0.5])
def test_surface_falling_leaves_that_fraction_of_j_t_f_out(fraction, monkeypatch):
    """While the surface falls the force J^T F compensates is (1 - release_rate_fraction) x what it is otherwise."""
    from controller.law import ForceLimitLaw, RobotState

    def shift(falls):
        frac = f"control.force_limit.release_rate_fraction={fraction}"
        law = make_law(load_config(CONFIGS / INDUSTRIAL, [RATE, frac]))
        monkeypatch.setattr(ForceLimitLaw, "_surface_falls", lambda self, t, Fn, dt, w: falls)
        s = RobotState(1.0, 0.3, 1.2, 0.0, 0.0, 40.0, 14.0)
        return law._shift(s, law.period, 0.6, 0.0, 0.6001, 0.0, 40.0)
    on, off = shift(True), shift(False)
    assert off[4] > 30.0
    assert on[4] == pytest.approx((1.0 - fraction) * off[4], rel=1e-12)
    assert on[:4] == off[:4]


def test_surface_falling_meets_the_pits_gouge():
    """The pit 1 mm on the industrial configuration: at the near wall the force goes in ~7 ms, faster than the
    reading (3.4 ms old); the stale J^T F pushes the motors ~40 um in while the gears unwind the tool ~56 um
    (docs/robust_control.md, "The near wall in figures"). With J^T F left out while the force falls (4.5 kN/s,
    under the nominal) the wound gears pull the motors back: the gouge 0.068 -> 0.041 mm (<= 0.05), the nominal
    within 5 %."""
    base, m = industrial("pit 1 mm", NO_RATE), industrial("pit 1 mm", RATE)
    assert base["gouge_max_mm"] > 0.05
    assert m["gouge_max_mm"] <= 0.05
    assert abs(m["fn_nominal_settled_N"] - F_NOM) <= 0.05 * F_NOM
    assert m["fn_max_N"] <= 1.03 * F_NMAX


def test_surface_falling_leaves_the_lump_as_it_was():
    """On the 1 mm lump the force never falls fast under the nominal on the part's face: the same figures."""
    base, on = industrial("lump 1 mm", NO_RATE), industrial("lump 1 mm", RATE)
    for key in ("fn_max_N", "fn_nominal_settled_N", "gouge_max_mm", "feature_removed_vs_allowed", "contact_loss_ms"):
        assert on[key] == pytest.approx(base[key], rel=1e-9), key


@pytest.mark.parametrize("overrides,key", [
    (["control.force_limit.release_rate_N_per_s=0"], "control.force_limit.release_rate_N_per_s"),
    (["control.force_limit.release_rate_N_per_s=fast"], "control.force_limit.release_rate_N_per_s"),
    ([RATE, "control.nominal_force_N=null", "control.force_limit.gear_stiffness_Nm_per_rad=null"],
     "control.force_limit.release_rate_N_per_s"),
    ([RATE, "control.force_limit.release_rate_lowpass_hz=0"], "control.force_limit.release_rate_lowpass_hz"),
    ([RATE, "control.force_limit.release_rate_below_N=-1"], "control.force_limit.release_rate_below_N"),
    ([RATE, "control.force_limit.release_rate_drop_N=-1"], "control.force_limit.release_rate_drop_N"),
    ([RATE, "control.force_limit.release_rate_fraction=0"], "control.force_limit.release_rate_fraction"),
    ([RATE, "control.force_limit.release_rate_fraction=1.5"], "control.force_limit.release_rate_fraction"),
    (["control.force_limit.release_ramp_s=0"], "control.force_limit.release_ramp_s"),
    (["control.force_limit.release_ramp_s=20"], "control.force_limit.release_ramp_s"),
    # inert without what they act on: refused, not silently ignored
    (["control.force_limit.release_ramp_s=0.02", "control.force_limit.gear_stiffness_Nm_per_rad=null"],
     "control.force_limit.release_ramp_s"),
    (["control.registration.touch_integral_push_N=5", "control.position_integral_rad_s=0"],
     "control.registration.touch_integral_push_N"),
    (["control.force_limit.ripple_periodic=true", "control.force_limit.ripple_margin_gain=0"],
     "control.force_limit.ripple_periodic"),
])
def test_cli_names_the_bad_falling_keys(overrides, key, capsys):
    err = sim_refusal_err(CONFIGS / INDUSTRIAL, overrides, capsys)
    assert key in err and len(err.strip().splitlines()) == 1


# ---- the pull-back scaled by how long the force has been light (release_ramp_s) -------------------------------
RAMP = "control.force_limit.release_ramp_s=0.02"


def test_release_ramp_scales_the_pull_back_by_the_time_light():
    """release_ramp_s: the pull-back is the unramped one x (time under release_below_N this time) / release_ramp_s,
    at most 1; a force back over release_below_N starts the time afresh."""
    from controller.law import RobotState

    law = make_law(load_config(CONFIGS / INDUSTRIAL, [GEARS, FULL, RAMP]))
    ref = make_law(load_config(CONFIGS / INDUSTRIAL, [GEARS, FULL]))
    q1, q2 = 0.3, 1.2
    t0 = 0.3
    for lw in (law, ref):
        lw.registration.registered = True
        for k in range(2000):
            lw._release(RobotState(t0 - 2.0 + k * 1e-3, q1, q2, 0.0, 0.0, 60.0, 21.0), 60.0)
    full = ref._release(RobotState(t0, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0)
    assert full < -50e-6
    for dt_light, frac in ((0.0, 0.0), (0.005, 0.25), (0.01, 0.5), (0.02, 1.0), (0.1, 1.0)):
        got = law._release(RobotState(t0 + dt_light, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0)
        assert got == pytest.approx(frac * full, abs=1e-12), dt_light
    assert law._release(RobotState(t0 + 0.2, q1, q2, 0.0, 0.0, 30.0, 10.5), 30.0) == 0.0  # back in contact
    assert law._release(RobotState(t0 + 0.201, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0) == 0.0  # afresh
    half = law._release(RobotState(t0 + 0.211, q1, q2, 0.0, 0.0, 0.0, 0.0), 0.0)
    assert half == pytest.approx(0.5 * full, rel=1e-6)


def test_release_ramp_keeps_the_far_wall_and_shortens_the_harsh_pits_loss():
    """Over the pit (~0.2 s light) the ramped pull-back is all of it before the far wall: the industrial pit's far
    wall is met at the flat's level as without the ramp; on the harsh preset the light contact's dips after the
    pit pull back little, and the contact lost falls (15 -> 10 ms measured; not to 0: the far wall's impact leaves
    the motors ~70 um behind the pulled-back path in the friction deadband and the tool chatters on the surface,
    docs/robust_control.md)."""
    assert _harsh_pit(RAMP)["contact_loss_ms"] < _harsh_pit()["contact_loss_ms"]
    res = run(INDUSTRIAL, "scenario.passes=1", "workpiece.features=[{kind: pit, center_mm: 15.0, depth_mm: 1.0, "
              "width_mm: 5.0, edge_mm: 0.5}]", RAMP)
    before, after = res.profiles[0]
    h = res.metrics["path_height_mm"]
    far = (res.s_grid > 17.0) & (res.s_grid < 17.6) & (before > h)
    assert float(np.max(h - after[far])) < 0.03  # the far wall as with all of it at once


@pytest.mark.parametrize("key,value", [("force_lowpass_hz", "0"), ("force_lowpass_order", "3"), ("notch_q", "0"),
                                       ("notch_harmonics", "9"), ("notch_hz", "-5"), ("ripple_margin_gain", "-1"),
                                       ("ripple_decay_s", "0"), ("integral_push_limit_N", "0"),
                                       ("integral_push_limit_N", "-1.5"), ("horizon_includes_sensor_delay", "maybe"),
                                       ("cap_gain", "0.5"), ("cap_gain", "11"), ("cap_regulation_per_s", "-1"),
                                       ("cap_regulation_per_s", "101"), ("cap_regulation_lowpass_hz", "0"),
                                       ("cap_regulation_push_N", "-5"), ("cap_regulation_pull_N", "-1"),
                                       ("cap_regulation_after_s", "-0.1"), ("cap_regulation_back_per_s", "-1"),
                                       ("ripple_periodic", "maybe"), ("ripple_harmonics", "0"),
                                       ("ripple_harmonics", "5"), ("surface_notch_spindle", "maybe")])
def test_cli_names_the_bad_force_filter_keys(key, value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"control.force_limit.{key}={value}"]) == 2
    err = capsys.readouterr().err
    assert f"control.force_limit.{key}" in err and len(err.strip().splitlines()) == 1


# ---- link lengths 1 %: the touch-off window in the part's true s ------------------------------------------
LINKS_1PCT = "plant.calibration.link_length_error_mm=[4.0, -4.0]"  # true links 0.404 / 0.396 m


def test_link_lengths_1pct_touch_off_window_from_the_first_contact():
    """True links 0.404 / 0.396 m against the model's 0.4 / 0.4: at the (fixed) desired point the tool is
    0.854 mm deeper and 5.124 mm behind along s, so the fixed window (model s 1.5-8 mm) is true s -3.6-2.9 mm:
    the search runs in the air, the part's edge strikes the deep tool, the window closes before the touch-off
    settles and the offset is left 0.13 mm short (76 N), outside the drift band. Measured from the first
    contact, the window covers the true flat: the nominal and the peak are met again (the gouge is not: the
    edge strike cuts the leading 5 mm deeper than the flat, docs/robust_control.md)."""
    before = industrial("lump 1 mm", LINKS_1PCT)
    assert not target_met(before, "nominal", "lump 1 mm")
    assert not target_met(before, "peak", "lump 1 mm")
    after = industrial("lump 1 mm", LINKS_1PCT, "control.registration.contact_window_mm=6.5")
    assert target_met(after, "nominal", "lump 1 mm")
    assert target_met(after, "peak", "lump 1 mm")
    assert target_met(after, "contact", "lump 1 mm")
    # the part was felt where it really is: its edge, 5.1 mm later along the model's s than the model puts it
    assert after["calibration"]["registration"]["touch_scan_mm"] == pytest.approx(5.124, abs=0.5)
    assert after["calibration"]["registration"]["edge_found"]


def test_contact_window_keeps_the_fixed_window_after_a_touch_on_the_face():
    """The tool 2.6 mm ahead along s (links 0.398 / 0.402 m): the search starts over the face and touches it at
    the search's pace; that says nothing about where the part is along s, so the window stays the fixed one
    (a window from that contact would reach onto the lump: 0 N nominal after it)."""
    ov = ("plant.calibration.link_length_error_mm=[-2.0, 2.0]", WHOLE)  # at 98 %: 64.5 N, missed
    fixed = industrial("lump 1 mm", *ov)
    m = industrial("lump 1 mm", *ov, "control.registration.contact_window_mm=6.5")
    assert not m["calibration"]["registration"]["edge_found"]
    assert m["calibration"]["registration"]["registered_offset_mm"] == fixed["calibration"]["registration"][
        "registered_offset_mm"]
    assert target_met(m, "nominal", "lump 1 mm")


LINKS_MINUS_1PCT = "plant.calibration.link_length_error_mm=[-4.0, 4.0]"  # true links 0.396 / 0.404 m
LATE_SEARCH = "control.registration.late_search_mm=0"
LUMP_FLANK_MM = (10.0, 13.0)  # the 1 mm lump's rising flank in the part's true s (centre 15, width 10, edge 3)


def _tool_offset_mm(link_error_mm):
    """(along n, along s) of the true arm's tool point from where the model puts it, mm, at the model's inverse
    kinematics of the desired point: closed-form two-link kinematics (n = +x into the part, s = +y)."""
    cfg = load_config(CONFIGS / INDUSTRIAL)
    x, y = cfg.control.desired.x_m, cfg.control.desired.y_m
    m = cfg.nominal_arm().params()
    q2 = math.acos((x * x + y * y - m.l1 ** 2 - m.l2 ** 2) / (2.0 * m.l1 * m.l2))  # elbow 1
    q1 = math.atan2(y, x) - math.atan2(m.l2 * math.sin(q2), m.l1 + m.l2 * math.cos(q2))
    l1, l2 = m.l1 + link_error_mm[0] * 1e-3, m.l2 + link_error_mm[1] * 1e-3
    x_true, y_true = l1 * math.cos(q1) + l2 * math.cos(q1 + q2), l1 * math.sin(q1) + l2 * math.sin(q1 + q2)
    return (x_true - x) * 1e3, (y_true - y) * 1e3


def _true_touch_s_mm(m, link_error_mm):
    """Where on the part (its true s) the touch-off first felt it: the model's s at the touch plus the arm's error."""
    cfg = load_config(CONFIGS / INDUSTRIAL)
    return Timeline.from_config(cfg).scan_mm(m["calibration"]["registration"]["touch_s"]) + _tool_offset_mm(
        link_error_mm)[1]


def test_link_length_errors_offset_the_tool_as_the_forward_kinematics_say():
    """docs/robust_control.md's table: 1 % and 0.5 % link errors of opposite sign on the two links move the tool
    0.854 / 0.427 mm along n and 5.124 / 2.562 mm along s, the sign with the error's."""
    for err, (dn, ds) in (((4.0, -4.0), (0.854, -5.124)), ((2.0, -2.0), (0.427, -2.562)),
                          ((-2.0, 2.0), (-0.427, 2.562)), ((-4.0, 4.0), (-0.854, 5.124))):
        assert _tool_offset_mm(err) == pytest.approx((dn, ds), abs=1e-3)


def test_late_search_registers_on_the_flat_before_the_lump_at_minus_1pct():
    """True links 0.396 / 0.404 m: the tool is 5.1 mm ahead along s and 0.854 mm short along n. The search at
    5 mm/s from the lead-in's start (true s 6.6 mm) needs 1.35 mm of normal travel, 5.4 mm of part: it first
    feels the lump's rising flank, the window registers the lump's top as the flat and behind the lump the
    contact is lost. With the late search (faster once past the model's face line, the window ended 1 mm after
    the late touch) the touch is on the flat before the lump and the nominal and the contact are met."""
    err = (-4.0, 4.0)
    before = industrial("lump 1 mm", LINKS_MINUS_1PCT)
    assert LUMP_FLANK_MM[0] < _true_touch_s_mm(before, err) < LUMP_FLANK_MM[1]
    assert not target_met(before, "nominal", "lump 1 mm")
    assert not target_met(before, "contact", "lump 1 mm")
    after = industrial("lump 1 mm", LINKS_MINUS_1PCT, LATE_SEARCH)
    assert after["calibration"]["registration"]["late_touch"]
    assert 1.0 < _true_touch_s_mm(after, err) < LUMP_FLANK_MM[0]  # past the chamfer, before the flank
    # the flat registered: the offset covers the arm's 0.854 mm plus the nominal's depth
    assert after["calibration"]["registration"]["registered_offset_mm"] > -_tool_offset_mm(err)[0]
    for target in ("nominal", "contact", "peak", "gouge"):
        assert target_met(after, target, "lump 1 mm"), target


def test_late_search_costs_the_tool_behind_sign_at_plus_1pct():
    """True links 0.404 / 0.396 m: the tool 5.1 mm behind along s, 0.854 mm deep. The search runs in the air and
    is late there too (nothing along n tells the two signs apart before a touch); faster, it stands deeper
    inside the face's line when the part's edge arrives: the edge strike peaks at ~2 F_nmax (docs). The first
    touch is the part's edge either way."""
    err = (4.0, -4.0)
    base = industrial("lump 1 mm", LINKS_1PCT)
    late = industrial("lump 1 mm", LINKS_1PCT, LATE_SEARCH)
    for m in (base, late):
        assert -0.5 < _true_touch_s_mm(m, err) < 1.0  # the leading chamfer
    assert late["calibration"]["registration"]["late_touch"]
    assert late["fn_max_N"] > 1.5 * F_NMAX > base["fn_max_N"]


@pytest.mark.parametrize("case", list(CASES))
def test_late_search_leaves_the_preset_cases_bit_for_bit(case):
    """On the industrial preset (0.3 / -0.2 mm link errors: 0.13 mm along n) every search touches before the
    model's face line: the late search never acts and every metric is the fixed window's."""
    base, late = industrial(case), industrial(case, LATE_SEARCH)
    assert late["calibration"]["registration"].pop("late_touch") is False
    for key in set(base) | set(late):
        if key not in ("config", "realtime_factor", "wall_time_s"):
            assert late.get(key) == base.get(key), key


# ---- the touch-off's hand-over ------------------------------------------------------------------------
def _touch_off_on_a_spring(k_N_per_m, lag_m, **keys):
    """NominalForceRegistration on a linear spring (force = k x the tool's depth past z0 = 0.1 mm), the tool
    standing lag_m behind its path throughout: the touch-off, slowed to 15/s so the lead-in cuts it short, and
    its last correction. Returns (registration, the tool's depth at the registered offset once back on it)."""
    from controller.calibration import NominalForceRegistration

    cfg = load_config(CONFIGS / "paper_case3_lump_1mm.yaml", REGULATED)
    tl = Timeline.from_config(cfg)
    model = ContactParams.from_config(cfg.contact_model(), cfg.workpiece.feed_speed_mps)
    r = cfg.control.registration
    reg = NominalForceRegistration(tl, model, nominal_force_N=F_NOM, lead_in_mm=r.lead_in_mm, standoff_mm=r.standoff_mm,
                                   search_speed_mm_s=r.search_speed_mm_s, touch_rate_hz=15.0,
                                   drift_time_constant_s=r.drift_time_constant_s, drift_band_N=r.drift_band_N,
                                   max_offset_mm=r.max_offset_mm, **keys)
    z0, dt, t, Fn = 1e-4, 1e-3, 0.0, 0.0
    while not reg.registered or reg._pending_m != 0.0:
        reg.update(t, dt, Fn, True, lag_m)
        Fn = k_N_per_m * max(reg.offset_m - lag_m - z0, 0.0)
        t += dt
    assert reg._settled_s < reg.settle_s  # cut short by the lead-in's end, not settled
    return reg, reg.registered_offset_m - z0


def test_measured_stiffness_ends_the_touch_off_at_the_nominal_on_any_spring():
    """measured_stiffness: the touch-off's last correction through the stiffness it measured on the way in (the
    mean force over the mean tool position) and the tool back on its path, so on a linear spring the registered
    path cuts at the nominal whatever the spring and the lag (the analytic answer: k x depth = F_nom). The contact
    model's local slope (~0.29 N/um at 60 N here) and the tool where it stands miss it."""
    for k, lag in ((0.17e6, 0.0), (0.17e6, -40e-6), (0.5e6, 30e-6)):
        reg, depth = _touch_off_on_a_spring(k, lag, measured_stiffness=True)
        assert reg.touch_s is not None and reg.stiffness_N_per_m == pytest.approx(k, rel=0.02)
        assert k * depth == pytest.approx(F_NOM, rel=0.01), (k, lag)
        assert reg.summary()["stiffness_N_per_um"] == pytest.approx(k * 1e-6, rel=0.02)
        _, depth_model = _touch_off_on_a_spring(k, lag)
        assert abs(k * depth_model - F_NOM) > 0.02 * F_NOM, (k, lag)  # without it: off by more than 2 %


def test_handover_scales_the_integrals_push_in_and_keeps_its_pull_back():
    """handover_integral_fraction: at the touch-off's end the normal integral's push into the part is scaled by
    the fraction; a pull back, and the integral along the surface, stay as they were."""
    law = make_law(load_config(CONFIGS / INDUSTRIAL, ["control.registration.handover_integral_fraction=0.25"]))
    nx, ny = law.frame.nx, law.frame.ny
    for i_n, i_t, want in ((2e-4, 3e-5, 0.5e-4), (-2e-4, 3e-5, -2e-4)):
        law._ix, law._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx
        law._hand_over()
        assert law._ix * nx + law._iy * ny == pytest.approx(want, rel=1e-12)
        assert -law._ix * ny + law._iy * nx == pytest.approx(i_t, rel=1e-12)
    off = make_law(load_config(CONFIGS / INDUSTRIAL))  # null: kept
    off._ix, off._iy = 2e-4 * nx, 2e-4 * ny
    off._hand_over()
    assert off._ix * nx + off._iy * ny == pytest.approx(2e-4, rel=1e-12)


def test_handover_happens_once_when_the_touch_off_ends():
    """In a run the hand-over acts once, in the cycle the registration ends the touch-off (the industrial
    configuration's 1 mm lump): the integral had wound a push in against friction; with the fraction 0 it is let go."""
    cfg = load_config(CONFIGS / INDUSTRIAL, ["scenario.passes=1", "control.registration.handover_integral_fraction=0"])
    law = make_law(cfg)
    calls, orig = [], law._hand_over

    def counted():
        nx, ny = law.frame.nx, law.frame.ny
        calls.append((law.registration.registered, law._ix * nx + law._iy * ny))
        orig()
        calls[-1] += (law._ix * nx + law._iy * ny,)

    law._hand_over = counted
    import grind.sim as sim

    real = sim.make_law
    sim.make_law = lambda _cfg: law
    try:
        assert sim.simulate(cfg).metrics["status"] == "ok"
    finally:
        sim.make_law = real
    from controller.law import _normal_mass

    assert len(calls) == 1
    registered, before, after = calls[0]
    push_N = before * law.ki * _normal_mass(cfg)
    assert registered and push_N > 1.0 and after == 0.0  # ~2.5 N wound in against friction; let go


def test_law_table_robust_overrides_of_a_rigid_jointed_preset(tmp_path, monkeypatch):
    """tools/law_table.py --robust on a preset whose joints say `stiffness_Nm_per_rad: null` (rigid joints, as the
    plant's config allows): friction compensation, and no gear stiffness to pull the path back by."""
    import tools.law_table as law_table

    (tmp_path / "configs" / "plants").mkdir(parents=True)
    (tmp_path / "configs" / "plants" / "rigid.yaml").write_text(
        "plant:\n  joints:\n    coulomb_Nm: [2.0, 1.0]\n    stiffness_Nm_per_rad: null\n")
    monkeypatch.setattr(law_table, "ROOT", tmp_path)
    out = law_table.robust_overrides("rigid", 0.8)
    assert "control.friction_compensation_Nm=[1.6, 0.8]" in out
    assert not any("gear_stiffness" in o for o in out)


def test_surface_falls_rate_is_over_the_states_time_gap():
    """A live run may skip a state: the force's rate is its change over the states' time gap, not over the control
    period (a fall of 6 N over two periods is 3 kN/s, under the threshold, not 6 kN/s)."""
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [RATE]))
    law.registration.registered = True
    law.zs, dt = 0.0, law.period
    for k in range(400):
        law._surface_falls(k * dt, F_NOM, dt, 0.0)
    a = law.release_rate_alpha
    law._surface_falls(401 * dt, F_NOM - 6.0, dt, 0.0)  # the state at 400 dt skipped
    assert law.fall_rate_N_per_s == pytest.approx(a * -3000.0, rel=1e-9)
