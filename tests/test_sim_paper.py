"""The paper's reported results (Fazeli & Sadigh, Figs. 3-6), reproduced by the offline simulator.

Tolerances are stated per assertion. The paper's simulation is continuous-time; at the daemon's 1 kHz
with one cycle of command delay the kn = 10 branch is unstable (see test_analyze.py) and the switch
chatters, so case 3 is asserted twice: with the law running at 20 kHz (the paper's numbers) and at
1 kHz (what a real daemon gets, bounds from the honest behaviour), plus the retuned 1 kHz config.
"""

import json

import pytest
from conftest import CONFIGS, sim_metrics

from grind.sim import simulate, write_outputs
from hil_core.config_load import load_config


@pytest.fixture(scope="module")
def case1():
    return sim_metrics("paper_case1_pit.yaml")


@pytest.fixture(scope="module")
def case2():
    return sim_metrics("paper_case2_lump_0p1mm.yaml")


@pytest.fixture(scope="module")
def case3_fast():
    return sim_metrics("paper_case3_two_passes.yaml", "control.period_s=0.00005")


@pytest.fixture(scope="module")
def case3_1khz():
    return sim_metrics("paper_case3_lump_1mm.yaml")


def test_case1_pit_60N_then_0_then_60N_kn_never_active(case1):
    assert case1["fn_nominal_N"] == pytest.approx(60.0, abs=2.0)
    assert case1["fn_feature_max_N"] == 0.0  # no contact over the middle of the pit
    assert case1["fn_max_N"] < 62.0  # never more than the flat-surface force
    assert case1["kn_active_fraction"] == 0.0
    assert case1["feature_removed_mm"] == 0.0


def test_case1_force_returns_to_nominal_after_the_pit(tmp_path):
    res = simulate(load_config(str(CONFIGS / "paper_case1_pit.yaml")))
    s, fn = res.rec["s_mm"], res.rec["Fn"]
    after = fn[(s > 22.0) & (s < 27.0)]  # the exit wall (s = 17.5 mm) pushes the tool back; it recovers
    assert after.min() == pytest.approx(60.4, abs=2.0) and after.max() == pytest.approx(60.4, abs=2.0)


def test_case2_small_lump_60_to_90N_removed_kn_inactive(case2):
    assert case2["fn_nominal_N"] == pytest.approx(60.0, abs=2.0)
    assert case2["fn_feature_median_N"] == pytest.approx(88.4, abs=3.0)  # paper: ~90 N
    assert case2["kn_active_fraction"] == 0.0
    assert case2["feature_remaining_mm"] == pytest.approx(0.0, abs=0.01)  # lump completely removed


def test_case3_paper_numbers_with_the_law_near_continuous_time(case3_fast):
    p1, p2 = case3_fast["passes"]
    # capped at 150 N: ripple and overshoot within 5 N
    assert p1["fn_max_N"] < 155.0
    assert p1["fn_feature_median_N"] == pytest.approx(150.0, abs=5.0)
    assert p1["kn_active_fraction"] > 0.02
    # "only ~0.5 mm of the lump removed in the first pass"
    assert p1["feature_removed_mm"] == pytest.approx(0.49, abs=0.05)
    # the second pass grinds what the first left, also capped
    assert p2["fn_max_N"] < 156.0
    assert p2["feature_removed_mm"] == pytest.approx(0.45, abs=0.07)
    assert p2["feature_remaining_mm"] < 0.3 < p1["feature_remaining_mm"]


def test_case3_at_1khz_caps_the_force_but_chatters(case3_1khz):
    m = case3_1khz
    assert m["fn_max_N"] < 165.0  # the cap holds up to the ripple (about 6 % overshoot)
    assert m["fn_feature_std_N"] > 10.0  # the switch chatters at this rate
    assert 0.1 < m["feature_removed_mm"] < 0.45  # so it removes less than the paper's 0.5 mm


def test_case3_retuned_for_1khz_holds_the_cap_and_cuts_half_a_millimetre():
    m = sim_metrics("case3_1khz_tuned.yaml")
    p1, p2 = m["passes"]
    assert p1["fn_max_N"] < 162.0 and p1["fn_feature_std_N"] < 2.0
    assert p1["feature_removed_mm"] == pytest.approx(0.5, abs=0.05)
    assert p2["fn_max_N"] < 162.0 and p2["feature_removed_mm"] > 0.4


def test_fig6_position_only_300N_lump_removed_in_one_pass():
    m = sim_metrics("paper_fig6_position_only.yaml")
    assert m["fn_feature_median_N"] == pytest.approx(298.0, abs=10.0)
    assert m["kn_active_fraction"] == 0.0
    assert m["feature_remaining_mm"] == pytest.approx(0.0, abs=0.02)


def test_same_config_same_outputs_byte_for_byte(tmp_path):
    cfg = load_config(str(CONFIGS / "paper_case3_lump_1mm.yaml"), ["workpiece.length_mm=12",
                                                                           "workpiece.features.0.center_mm=6"])
    outs = []
    for i in range(2):
        d = tmp_path / str(i)
        write_outputs(simulate(cfg), d, plots=False)
        m = json.loads((d / "metrics.json").read_text())
        m.pop("wall_time_s")
        m.pop("realtime_factor")
        outs.append((json.dumps(m, sort_keys=True), (d / "timeseries.csv").read_bytes()))
    assert outs[0] == outs[1]


def test_outputs_have_the_documented_keys_and_columns(tmp_path):
    cfg = load_config(str(CONFIGS / "paper_case2_lump_0p1mm.yaml"), ["workpiece.length_mm=12",
                                                                             "workpiece.features.0.center_mm=6"])
    write_outputs(simulate(cfg), tmp_path)
    m = json.loads((tmp_path / "metrics.json").read_text())
    for k in ("fn_nominal_N", "fn_max_N", "fn_feature_median_N", "fn_feature_min_N", "feature_height_mm",
              "feature_removed_mm", "kn_active_fraction", "position_error_max_mm", "control_period_s",
              "sim_time_s", "wall_time_s", "status", "config", "passes"):
        assert k in m, k
    assert m["config"]["control"]["kn"] == 10.0 and m["config"]["workpiece"]["length_mm"] == 12.0
    header = (tmp_path / "timeseries.csv").read_text().splitlines()[0].split(",")
    for c in ("t", "q1", "q2", "qd1", "qd2", "x", "y", "Fn", "Ft", "kn", "tau1", "tau2", "surface_mm"):
        assert c in header
    assert (tmp_path / "plots.png").stat().st_size > 20_000
