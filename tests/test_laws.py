"""The three control laws: targets of `force_limit` at the daemon's rate, `admittance` as the
industrial baseline, `paper` unchanged; the factory, the controller's contact model, the new metrics,
`grind sweep` and the analysis of the configured law. All offline, through the lockstep simulator.

Targets and tolerances as the issue states them; F_nmax = 150 N, the force-limited depth 0.49 mm.
"""

import csv
import subprocess
import sys

import pytest
from conftest import CONFIGS, ROOT, sim_metrics

from controller.law import AdmittanceLaw, ForceLimitLaw, HybridForceLaw, RobotState, make_law
from grind.analyze import analyze
from grind.cli import main
from hil_core.config_load import load_config
from hil_core.contact import ContactParams

F_NMAX = 150.0
LUMP = "paper_case3_lump_1mm.yaml"
STEP = "workpiece.features=[{kind: step, at_mm: 15, height_mm: 0.6, edge_mm: 0.2}]"


@pytest.fixture(scope="module")
def cut_depth_mm():
    cfg = load_config(str(CONFIGS / LUMP))
    return ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps).depth_for_force(F_NMAX)


def test_force_limited_depth_is_the_papers_half_millimetre(cut_depth_mm):
    assert cut_depth_mm == pytest.approx(0.49, abs=0.005)


def test_force_limit_config_holds_the_cap_on_the_1mm_lump_at_1khz(cut_depth_mm):
    m = sim_metrics("case3_1khz_force_limit.yaml", "scenario.passes=1")
    assert m["config"]["control"]["law"] == "force_limit"
    assert m["config"]["plant"]["command_delay_cycles"] == 1 and m["control_period_s"] == 0.001
    assert m["fn_max_N"] <= 1.02 * F_NMAX
    assert m["fn_feature_median_N"] == pytest.approx(F_NMAX, rel=0.01)
    assert m["feature_removed_mm"] == pytest.approx(cut_depth_mm, rel=0.03)
    assert m["gouge_max_mm"] <= 0.02
    assert m["contact_loss_ms"] == 0.0
    assert m["fn_overshoot_pct"] == pytest.approx((m["fn_max_N"] / F_NMAX - 1) * 100, abs=1e-4)


@pytest.mark.parametrize("width_mm", [5.0, 20.0])  # the controller's model 0.5x / 2x the plant's
def test_force_limit_with_a_wrong_contact_model(width_mm, cut_depth_mm):
    m = sim_metrics("case3_1khz_force_limit.yaml", "scenario.passes=1", f"control.contact_model.width_mm={width_mm}")
    assert m["config"]["grinding"]["width_mm"] == 10.0  # the plant keeps its own model
    assert m["fn_max_N"] <= 1.03 * F_NMAX
    assert m["feature_removed_mm"] == pytest.approx(cut_depth_mm, rel=0.04)
    assert m["gouge_max_mm"] <= 0.025


def test_force_limit_on_a_sharp_step_keeps_the_cap_and_the_contact():
    m = sim_metrics("case3_1khz_force_limit.yaml", "scenario.passes=1", STEP)
    assert m["fn_max_N"] <= 1.03 * F_NMAX
    assert m["contact_loss_ms"] == 0.0


def test_force_limit_with_two_cycles_of_delay():
    m = sim_metrics("case3_1khz_force_limit.yaml", "scenario.passes=1", "plant.command_delay_cycles=2")
    assert m["fn_max_N"] <= 1.05 * F_NMAX
    assert m["gouge_max_mm"] <= 0.05


def test_force_limit_never_engages_on_the_papers_cases_1_and_2():
    c1 = sim_metrics("paper_case1_pit.yaml", "control.law=force_limit")
    assert c1["kn_active_fraction"] == 0.0
    assert c1["fn_nominal_N"] == pytest.approx(60.0, abs=2.0) and c1["fn_feature_max_N"] == 0.0
    assert c1["fn_max_N"] < 62.0
    c2 = sim_metrics("paper_case2_lump_0p1mm.yaml", "control.law=force_limit")
    assert c2["kn_active_fraction"] == 0.0
    assert c2["fn_feature_median_N"] == pytest.approx(88.4, abs=3.0)
    assert c2["feature_remaining_mm"] == pytest.approx(0.0, abs=0.01)


def test_the_papers_law_at_1khz_gouges_and_undercuts():
    """What the issue starts from: the new metrics show the paper's switch at the daemon's rate."""
    m = sim_metrics(LUMP)
    assert m["config"]["control"]["law"] == "paper"
    assert m["gouge_max_mm"] > 0.1 and m["feature_removed_mm"] < 0.3
    assert m["fn_overshoot_pct"] > 5.0


def test_admittance_engages_above_the_cap_and_lets_go_below_it():
    m = sim_metrics(LUMP, "control.law=admittance")
    assert m["fn_feature_median_N"] == pytest.approx(F_NMAX, rel=0.02)  # the integral removes the offset
    assert m["fn_max_N"] > 1.05 * F_NMAX  # engaged only once above the cap: the flank overshoots
    c2 = sim_metrics("paper_case2_lump_0p1mm.yaml", "control.law=admittance")
    assert c2["kn_active_fraction"] == 0.0


def _cfg(*overrides):
    return load_config(str(CONFIGS / LUMP), list(overrides))


def _at_rest(law, Fx):
    from hil_core.arm import inverse_kinematics

    q1, q2 = inverse_kinematics(law.arm, 0.600145, 0.1, 1)
    return RobotState(0.0, q1, q2, 0.0, 0.0, Fx, 0.0)


def test_admittance_anti_windup_bounds_the_shift():
    law = make_law(_cfg("control.law=admittance", "control.admittance.max_shift_mm=0.5"))
    assert isinstance(law, AdmittanceLaw)
    out = None
    for _ in range(5000):
        out = law(_at_rest(law, 400.0), 1e-3)
    assert out.shift_normal_m == pytest.approx(-0.5e-3) and law.integral <= 0.5e-3
    # below the cap the integral winds back at once (no stored windup), then the law lets go
    n = 0
    while law.engaged and n < 1000:
        out = law(_at_rest(law, 60.0), 1e-3)
        n += 1
    assert not law.engaged and out.shift_normal_m == 0.0 and n < 200


def test_make_law_picks_the_configured_law_and_from_config_stays_the_paper():
    assert isinstance(make_law(_cfg()), HybridForceLaw)
    fl = make_law(_cfg("control.law=force_limit", "plant.command_delay_cycles=2", "control.period_s=0.0005"))
    assert isinstance(fl, ForceLimitLaw) and fl.delay == 2 and fl.period == 0.0005
    assert isinstance(HybridForceLaw.from_config(_cfg("control.law=force_limit")), HybridForceLaw)


def test_force_limit_bounds_the_reference_by_the_estimated_surface():
    law = make_law(_cfg("control.law=force_limit", "control.force_limit.blend_mm=0"))
    below = law(_at_rest(law, 60.0), 1e-3)
    assert below.kn == 0.0 and below.shift_normal_m == 0.0  # the path is in charge
    law = make_law(_cfg("control.law=force_limit", "control.force_limit.blend_mm=0"))
    # 200 N measured on the path: the surface is depth(200) behind the tool, the reference goes to depth(150)
    out = law(_at_rest(law, 200.0), 1e-3)
    cp = law.model
    assert out.kn == 1.0
    assert out.shift_normal_m == pytest.approx((cp.depth_for_force(150.0) - cp.depth_for_force(200.0)) * 1e-3)
    assert out.retracting is False and law.begin_retract(0.0, 0.005, 0.2) is None and law.retracting


def test_contact_model_is_a_partial_override_of_the_plants():
    cfg = _cfg("control.contact_model.width_mm=5", "control.contact_model.lambda=0.2")
    cm = cfg.contact_model()
    assert cm.width_mm == 5.0 and cm.lambda_ == 0.2 and cm.k1_N_per_mm2 == cfg.grinding.k1_N_per_mm2
    assert cfg.grinding.width_mm == 10.0
    assert _cfg().contact_model() == _cfg().grinding
    assert main(["sim", str(CONFIGS / LUMP), "--set", "control.contact_model.width=5", "--quiet"]) == 2


@pytest.mark.parametrize("module", ["controller.law", "hil_core.config", "plant_emulator.drive"])
def test_importing_the_core_does_not_import_transports_or_telemetry(module):  # zenoh, python-can, rerun
    code = (f"import sys, {module}; bad = [m for m in ('zenoh', 'hdrh', 'rerun', 'can') if m in sys.modules]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_analyze_reports_the_loop_at_the_cap_for_each_law():
    fl = analyze(_cfg("control.law=force_limit"))["limit_loop"]
    assert fl["stable"] and fl["stiffness_ratio"] == pytest.approx(1.0)
    soft = analyze(_cfg("control.law=force_limit", "control.contact_model.width_mm=5"))["limit_loop"]
    assert soft["stiffness_ratio"] > 1.5 and soft["stable"]
    assert analyze(_cfg("control.law=admittance"))["limit_loop"]["stable"]
    assert "limit_loop" not in analyze(_cfg())


def test_sweep_runs_a_grid_in_parallel_and_writes_csv_and_png(tmp_path, capsys):
    short = ["--set", "workpiece.length_mm=12", "--set", "workpiece.features.0.center_mm=6",
             "--set", "workpiece.features.0.width_mm=4", "--set", "workpiece.features.0.edge_mm=1"]
    rc = main(["sweep", str(CONFIGS / LUMP), *short, "--vary", "control.law=paper,force_limit",
               "--vary", "control.kn=1,10", "--out", str(tmp_path), "--jobs", "2", "--metric", "fn_max_N"])
    assert rc == 0
    rows = list(csv.DictReader(open(tmp_path / "sweep.csv")))
    assert len(rows) == 4 and {r["control.law"] for r in rows} == {"paper", "force_limit"}
    assert all(r["status"] == "ok" for r in rows)
    fl = [float(r["fn_max_N"]) for r in rows if r["control.law"] == "force_limit"]
    assert max(fl) <= 1.03 * F_NMAX  # kn is not the force limit's: both rows alike
    assert (tmp_path / "sweep.png").stat().st_size > 10_000
    assert "4/4" in capsys.readouterr().err
    assert main(["sweep", str(CONFIGS / LUMP), "--vary", "control.kx=1,2", "--out", str(tmp_path)]) == 2


def test_smooth_min_is_the_min_outside_its_band_and_smooth_inside():
    from controller.law import _smooth_min

    assert _smooth_min(1.0, 2.0, 0.1) == (1.0, 0.0) and _smooth_min(2.0, 1.0, 0.1) == (1.0, 1.0)
    v, w = _smooth_min(1.0, 1.0, 0.1)
    assert v == pytest.approx(1.0 - 0.025) and w == 0.5
    assert _smooth_min(1.0, 1.0999, 0.1)[0] == pytest.approx(1.0, abs=1e-7)  # C0 at the band's edge
    assert _smooth_min(1.0, 1.05, 0.0) == (1.0, 0.0)  # width 0: a hard min


def test_analyze_cli_prints_the_configured_laws_loop(capsys):
    assert main(["analyze", str(CONFIGS / "case3_1khz_force_limit.yaml")]) == 0
    out = capsys.readouterr().out
    assert "control.law: force_limit" in out and "at the cap" in out and "-> stable" in out


def test_sweep_map_says_why_a_cell_is_empty():
    from grind.sweep import cell_label

    assert cell_label({"status": "unstable: tool 60.0 mm from the desired path"}) == "unstable"
    assert cell_label({"status": "error: RuntimeError: boom"}) == "error"  # a crashed run is not "unstable"
    assert cell_label({"status": "ok", "fn_feature_std_N": None}) == "n/a"
