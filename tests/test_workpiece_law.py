import math

import numpy as np
import pytest
from conftest import CONFIGS

from controller.law import HybridForceLaw, RobotState
from hil_core.arm import ArmParams, SurfaceFrame, inverse_kinematics, jacobian
from hil_core.config import WorkpieceConfig
from hil_core.config_load import config_from_dict, load_config
from hil_core.scenario import Timeline
from hil_core.workpiece import AIR_MM, Workpiece
from plant_emulator.plant import PlantData, PlantModel, step


def wp(features, **kw):
    return Workpiece(WorkpieceConfig(length_mm=20.0, features=features, **kw))


def at(w, s):
    return w.height_before(s)


def test_features_shape_the_profile():
    w = wp([{"kind": "lump", "center_mm": 10, "height_mm": 1.0, "width_mm": 6, "edge_mm": 2}])
    assert at(w, 10.0) == pytest.approx(1.0)
    assert at(w, 7.0) == pytest.approx(0.0, abs=1e-9) and at(w, 13.5) == pytest.approx(0.0, abs=1e-9)
    assert at(w, 8.0) == pytest.approx(0.5, abs=0.01)  # halfway up the raised-cosine flank
    p = wp([{"kind": "pit", "center_mm": 10, "depth_mm": 1.0, "width_mm": 4, "edge_mm": 0.0}])
    assert at(p, 10.0) == pytest.approx(-1.0) and at(p, 5.0) == 0.0
    st = wp([{"kind": "step", "at_mm": 10, "height_mm": -0.5, "edge_mm": 0.0}])
    assert at(st, 9.0) == 0.0 and at(st, 12.0) == -0.5
    r = wp([{"kind": "ramp", "start_mm": 5, "end_mm": 15, "height_mm": 0.2}])
    assert at(r, 10.0) == pytest.approx(0.1, abs=1e-3) and at(r, 16.0) == pytest.approx(0.2)
    sn = wp([{"kind": "sine", "start_mm": 4, "end_mm": 16, "amplitude_mm": 0.05, "wavelength_mm": 4}])
    assert at(sn, 5.0) == pytest.approx(0.05, abs=1e-4) and at(sn, 3.0) == 0.0


def test_edges_are_chamfered_and_outside_is_air():
    w = wp([], chamfer_mm=1.0, lead_mm=2.0)
    assert at(w, -1.0) == AIR_MM and at(w, 21.0) == AIR_MM
    assert at(w, 0.5) == pytest.approx(-0.5, abs=0.01)  # 45-degree chamfer
    assert at(w, 19.75) == pytest.approx(-0.75, abs=0.01)


def test_sampled_profile_from_file(tmp_path):
    f = tmp_path / "p.csv"
    f.write_text("s_mm,height_mm\n0,0\n10,0.3\n20,0\n")
    cfg = config_from_dict({"workpiece": {"length_mm": 20, "features": [{"kind": "file", "path": "p.csv"}]}},
                           base_dir=tmp_path)
    w = Workpiece(cfg.workpiece)
    assert at(w, 5.0) == pytest.approx(0.15, abs=1e-3)


def test_material_removal_persists_across_passes():
    """Drive the plant with the position law only: pass 1 cuts the lump to the tool path, pass 2 finds it flat."""
    cfg = load_config(str(CONFIGS / "paper_fig6_position_only.yaml"),
                              ["scenario.passes=2", "workpiece.length_mm=12", "workpiece.features.0.center_mm=6",
                               "workpiece.features.0.width_mm=4", "workpiece.features.0.edge_mm=1",
                               "workpiece.features.0.height_mm=0.1"])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    law = HybridForceLaw.from_config(cfg)
    n = int(round(model.timeline.total_s / cfg.control.period_s))
    peak = [0.0, 0.0]
    for _ in range(n):
        out = law(RobotState(data.t, data.q1, data.q2, data.qd1, data.qd2, data.Fx, data.Fy), 1e-3)
        step(model, data, out.tau1, out.tau2)
        if abs(data.s_mm - 6.0) < 0.5:
            peak[data.pass_index] = max(peak[data.pass_index], data.Fn)
    after = np.array(data.workpiece.after)
    mid = np.abs(data.workpiece.s_mm - 6.0) < 0.5
    assert np.all(after[mid] < -0.1)  # the lump top was cut down to the tool path (-0.145 mm)
    assert peak[0] == pytest.approx(88.4, abs=4.0)
    assert peak[1] < 20.0  # second pass: (almost) nothing left to cut there


def _law(**kw):
    cfg = load_config(str(CONFIGS / "paper_case3_lump_1mm.yaml"))
    args = dict(kp=1e4, kv=100.0, kn=10.0, F_nmax=150.0, F_nd=150.0)
    args.update(kw)
    return HybridForceLaw(ArmParams(), SurfaceFrame(), Timeline.from_config(cfg), **args)


def _state(Fx=0.0, Fy=0.0):
    q1, q2 = inverse_kinematics(ArmParams(), 0.600145, 0.1, 1)
    return RobotState(0.0, q1, q2, 0.0, 0.0, Fx, Fy)


def test_law_terms_follow_eqs_9_to_11():
    law = _law()
    s = _state(Fx=100.0, Fy=40.0)
    out = law(s, 1e-3)
    J = jacobian(ArmParams(), s.q1, s.q2)
    assert out.tau_bar == pytest.approx((J[0] * 100 + J[2] * 40, J[1] * 100 + J[3] * 40))  # eq. 10: J^T F
    assert out.kn == 0.0 and out.tau_hat == (0.0, 0.0)  # eq. 16: below F_nmax
    assert out.error_normal_m == pytest.approx(0.0, abs=1e-12)
    out = law(_state(Fx=160.0), 1e-3)
    assert out.kn == 10.0
    # eq. 11: tau_hat = -kn J1^T (Fn - Fnd), J1 = normal row = first row for n = +x
    assert out.tau_hat == pytest.approx((-10 * J[0] * 10.0, -10 * J[1] * 10.0))
    assert out.tau1 == pytest.approx(out.tau_p[0] + out.tau_bar[0] + out.tau_hat[0])


def test_tau_p_is_gravity_compensation_at_rest_on_path():
    from hil_core.arm import bias_forces

    s = _state()
    out = _law()(s, 1e-3)
    assert out.tau_p == pytest.approx(bias_forces(ArmParams(), s.q1, s.q2, 0.0, 0.0), abs=1e-9)


def test_switch_hysteresis_and_rate_limit():
    law = _law(hysteresis_N=5.0)
    assert law(_state(Fx=151.0), 1e-3).kn == 10.0
    assert law(_state(Fx=146.0), 1e-3).kn == 10.0  # still inside the band
    assert law(_state(Fx=144.0), 1e-3).kn == 0.0
    assert law(_state(Fx=149.0), 1e-3).kn == 0.0  # must exceed F_nmax again
    paper = _law()
    assert paper(_state(Fx=151.0), 1e-3).kn == 10.0 and paper(_state(Fx=149.9), 1e-3).kn == 0.0
    limited = _law(tau_hat_rate_limit=100.0)  # N m / s -> 0.1 N m per 1 ms cycle
    o1 = limited(_state(Fx=300.0), 1e-3)
    assert max(abs(o1.tau_hat[0]), abs(o1.tau_hat[1])) == pytest.approx(0.1)
    o2 = limited(_state(Fx=300.0), 1e-3)
    assert max(abs(o2.tau_hat[0]), abs(o2.tau_hat[1])) == pytest.approx(0.2)


def test_retract_moves_the_desired_point_back_along_the_normal_smoothly():
    law = _law()
    law.begin_retract(0.0, 0.005, 0.2)
    s = _state()
    xs = [law(RobotState(t, s.q1, s.q2, 0.0, 0.0, 200.0, 0.0), 1e-3).x_d for t in (0.0, 0.1, 0.2, 0.5)]
    assert xs[0] == pytest.approx(0.600145) and xs[1] == pytest.approx(0.600145 - 0.0025)
    assert xs[2] == pytest.approx(0.600145 - 0.005) and xs[3] == xs[2]
    assert law(_state(Fx=300.0), 1e-3).kn == 0.0  # force feedback off while retracting


def test_model_mismatch_is_a_scenario():
    cfg = load_config(str(CONFIGS / "paper_case2_lump_0p1mm.yaml"),
                              ["control.nominal_arm.link_masses_kg=[2.2, 1.8]"])
    assert HybridForceLaw.from_config(cfg).arm.m1 == pytest.approx(2.2)
    assert PlantModel.from_config(cfg).arm.m1 == pytest.approx(2.0)
    from grind.sim import simulate

    m = simulate(cfg).metrics
    exact = simulate(load_config(str(CONFIGS / "paper_case2_lump_0p1mm.yaml"))).metrics
    assert m["status"] == "ok"
    # a wrong nominal mass leaves a gravity-compensation error the position loop fights with kp: the
    # tool sits off the path and the cut (and so the force) differs from the matched run
    assert abs(m["fn_nominal_N"] - exact["fn_nominal_N"]) > 2.0


def test_tool_feed_mode_scans_a_fixed_part():
    from grind.sim import simulate

    cfg = load_config(str(CONFIGS / "paper_case2_lump_0p1mm.yaml"),
                              ["workpiece.feed=tool", "workpiece.length_mm=12", "workpiece.features.0.center_mm=6",
                               "workpiece.features.0.width_mm=4", "workpiece.features.0.edge_mm=1"])
    m = simulate(cfg).metrics
    assert m["status"] == "ok"
    assert m["fn_nominal_N"] == pytest.approx(60.0, abs=3.0)
    assert m["fn_feature_median_N"] == pytest.approx(88.0, abs=6.0)
    assert math.isclose(m["feature_remaining_mm"], 0.0, abs_tol=0.02)
