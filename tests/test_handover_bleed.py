"""control.registration.handover_integral_bleed_per_s and drift_backoff_max_mm_s. The touch-off hands over with the
position integral pushing ~3 N into the part (wound in against the joints' friction while the tool lagged the slow
approach); once the approach stops nothing takes it back but the integral's own unwinding, and the tool stands past
its path, the force 64-66 N for ~0.25 s: the sharp step, whose nominal window is all that flat, read 63.3 N. The
bleed lets that push go at a rate set by the force's excess over the nominal for a short window after the hand-over;
the back-off bound keeps the drift correction from taking the 0.1 mm lump's top (now inside the drift band) for drift
(docs/robust_control.md, "The touch-off's excess let go")."""

import pytest
from conftest import CONFIGS

from controller.law import make_law
from grind.cli import main
from hil_core.config_load import load_config
from tools.nominal_trace import run

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
BLEED = "control.registration.handover_integral_bleed_per_s"
BAND = "control.registration.handover_integral_bleed_band_N"
BACKOFF = "control.registration.drift_backoff_max_mm_s"
RESTORE = "control.registration.handover_integral_bleed_restore_s"
OFF = [f"{BLEED}=null", f"{BACKOFF}=null"]
# the two keys as they were measured (docs/robust_control.md, "The touch-off's excess let go"), the bleed alone: the
# shipped configuration gives what it lets go back at a feature (tests/test_bleed_restore.py)
ON = [f"{BLEED}=5", f"{BACKOFF}=0.06", f"{RESTORE}=null"]
DT = 1e-3
STEP = "sharp step 0.6 mm"


def _law(*overrides):
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [*ON, *overrides]))
    law.registration.registered = True
    law._t_last = 0.0
    law._hand_over()  # the touch-off ends at t = 0
    return law


def _push_after_one_cycle(law, mean_force_N, t=0.05, push_N=3.0, i_t=1e-5, engaged=0.0):
    """The integral's push along n (N) and its tangential part (m s) after one cycle with no position error, the
    registration's 20 ms mean force at mean_force_N, t s after the hand-over."""
    nx, ny = law.frame.nx, law.frame.ny
    i_n = push_N / (law.normal_mass_kg * law.ki)
    law._ix, law._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx
    law.registration._Fn_avg = mean_force_N
    law._t_last, law._engaged = t, engaged
    law._position_integral(0.0, 0.0, DT)
    return (law._ix * nx + law._iy * ny) * law.normal_mass_kg * law.ki, -law._ix * ny + law._iy * nx


def test_the_keys_bleed_at_5_per_s_for_0p12_s_from_1_to_6_N_over_as_shipped():
    for law in (_law(), make_law(load_config(CONFIGS / INDUSTRIAL, []))):
        assert (law.bleed_per_s, law.bleed_s, law.bleed_band_N) == (5.0, 0.12, (1.0, 6.0))
        assert law.registration.drift_backoff_max == pytest.approx(0.06e-3, rel=1e-12)
    off = make_law(load_config(CONFIGS / INDUSTRIAL, OFF))
    assert off.bleed_per_s is None and off.registration.drift_backoff_max is None


@pytest.mark.parametrize("mean_force_N", [61.5, 63.0, 65.9])
def test_the_push_is_let_go_at_the_rate_times_the_excess(mean_force_N):
    """Per cycle the push falls by bleed_per_s x (Fn - (nominal + 1 N)) x dt, exactly; the tangential part stays."""
    law = _law()
    push, i_t = _push_after_one_cycle(law, mean_force_N)
    assert push == pytest.approx(3.0 - 5.0 * (mean_force_N - 61.0) * DT, rel=1e-12)
    assert i_t == pytest.approx(1e-5, rel=1e-12)


def test_over_0p1_s_at_65_N_the_push_falls_by_2_N_and_never_past_zero():
    law = _law()
    push = 3.0
    for k in range(100):  # 20 N/s for 0.1 s
        push, _ = _push_after_one_cycle(law, 65.0, t=0.01 + k * DT, push_N=push)
    assert push == pytest.approx(1.0, rel=1e-9)
    push, _ = _push_after_one_cycle(law, 65.0, push_N=0.01)
    assert push == 0.0


@pytest.mark.parametrize("case", ["under the band", "over the band", "after the window", "the cap in charge",
                                  "a pull back", "before the hand-over", "key off"])
def test_outside_its_window_the_integral_is_as_without_it(case):
    law = _law() if case != "key off" else _law(*OFF)
    kw = {"under the band": dict(mean_force_N=60.9), "over the band": dict(mean_force_N=66.1),
          "after the window": dict(mean_force_N=64.0, t=0.121),
          "the cap in charge": dict(mean_force_N=64.0, engaged=1.0),
          "a pull back": dict(mean_force_N=64.0, push_N=-1.0), "before the hand-over": dict(mean_force_N=64.0),
          "key off": dict(mean_force_N=64.0)}[case]
    if case == "before the hand-over":
        law._handover_t = None
    push, _ = _push_after_one_cycle(law, **kw)
    assert push == pytest.approx(kw.get("push_N", 3.0), rel=1e-12)


def _offset_rate(reg, Fn):
    reg._pending_m = 0.0
    reg.update(1.0, DT, Fn, True, 0.0)
    return reg.rate_mps


def test_the_drift_correction_backs_off_at_most_the_bound_and_moves_in_as_before():
    """The drift correction's rate is the depth error over its time constant; backing off (the force over the nominal)
    it is bounded at 0.06 mm/s, into the part (the force under it) it is as without the bound."""
    on, off = _law().registration, _law(*OFF).registration
    for Fn in (63.5, 65.5):
        want = off._depth_error_m(Fn) / off.tau_drift
        assert want < -0.06e-3  # the unbounded correction would back off faster
        assert _offset_rate(off, Fn) == pytest.approx(want, rel=1e-9)
        assert _offset_rate(on, Fn) == pytest.approx(-0.06e-3, rel=1e-9)
    for Fn in (55.0, 59.0):
        assert _offset_rate(on, Fn) == pytest.approx(_offset_rate(off, Fn), rel=1e-12)
        assert _offset_rate(on, Fn) > 0.0


@pytest.mark.parametrize("key,value", [(BLEED, "-1"), (BLEED, "0"), (BAND, "[6, 1]"), (BAND, "[-1, 6]"),
                                       ("control.registration.handover_integral_bleed_s", "0"), (BACKOFF, "0")])
def test_bad_values_exit_2_naming_the_key(key, value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"{key}={value}"]) == 2
    assert key in capsys.readouterr().err


def test_the_steps_nominal_is_met_with_the_bleed_and_missed_without():
    """The targets table's sharp step on the industrial preset (1 kHz, one cycle of delay): the flat before the edge,
    0.2 s after the first contact, is the touch-off's end. Without the two keys it reads 63.3 N (the band's 63 N
    missed), the push +2.1 N at 10 mm; with them 60.8 N, the push let go to under 1 N by 10 mm."""
    _, res_off, law_off = run(STEP, "industrial", OFF)
    cfg, res, law = run(STEP, "industrial", ON)
    assert res_off.metrics["fn_nominal_settled_N"] > 63.0
    assert 60.0 < res.metrics["fn_nominal_settled_N"] < 62.0
    from tools.nominal_trace import table

    on_rows = {r["s_mm"]: r for r in table(cfg, res, law)}
    off_rows = {r["s_mm"]: r for r in table(cfg, res_off, law_off)}
    assert off_rows[10.0]["integral_N"] > 1.8 and on_rows[10.0]["integral_N"] < 1.0
    # the force over the nominal for 2 mm (64-65 N at 8-9 mm), not 4 (64-66 N at 8-11 mm); then the tool, freed,
    # comes back across the joints' friction and the flat reads 55-57 N at 12-14 mm (58.5-62 N without): the median
    # is met by the two balancing, not by a flat at 60 N
    assert [s for s in range(8, 15) if on_rows[float(s)]["Fn_N"] > 63.5] == [8, 9]
    assert [s for s in range(8, 15) if off_rows[float(s)]["Fn_N"] > 63.5] == [8, 9, 10, 11]
    assert all(54.0 < on_rows[float(s)]["Fn_N"] < 58.0 for s in (12, 13, 14))
