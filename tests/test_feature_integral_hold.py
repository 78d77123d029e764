"""control.registration.feature_integral_hold_N: once the part is registered, while the measured normal force's 20 ms
mean stands more than this over the nominal and the path is in charge (a feature that raises the force: a lump) the
position integral along n only pushes in, for at most feature_integral_hold_max_s at a time. Without it the integral
unwinds across the 0.1 mm lump what the touch-off wound in, and the tool rises with the lump (docs/robust_control.md,
"The 0.1 mm lump's removal traced"); with it the touch-off's own excess over the band is held too, which is why it is
off (docs/robust_control.md, "The 0.1 mm lump: the gears' deflection and the integral's unwinding removed
together")."""

import pytest
from conftest import CONFIGS, NO_HANDOVER_BLEED

from controller.law import make_law
from grind.cli import main
from hil_core.config_load import load_config
from tools.nominal_trace import run

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
KEY = "control.registration.feature_integral_hold_N"
MAX = "control.registration.feature_integral_hold_max_s"
DT = 1e-3


def _law(over="6", max_s=None):
    sets = [f"{KEY}={over}"] if over else []
    if max_s is not None:
        sets.append(f"{MAX}={max_s}")
    law = make_law(load_config(CONFIGS / INDUSTRIAL, sets))
    law.registration.registered = True
    return law


def _step(law, Fn, e_n, e_t=0.0, i_n=None, i_t=None):
    """One integration of a normal error e_n and a tangential one e_t (m) with the measured force Fn (the integral
    set to (i_n, i_t) m s first unless None): the integral's (normal, tangential) parts after it."""
    nx, ny = law.frame.nx, law.frame.ny
    if i_n is not None:
        law._ix, law._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx
    law._Fn_last = Fn
    law._position_integral(e_n * nx - e_t * ny, e_n * ny + e_t * nx, DT)
    return law._ix * nx + law._iy * ny, -law._ix * ny + law._iy * nx


@pytest.mark.parametrize("Fn", [66.5, 80.0, 120.0])
def test_over_the_nominal_by_the_bound_the_normal_integral_only_pushes_in(Fn):
    law = _law()
    i_n, i_t = _step(law, Fn, -40e-6, 5e-6, 1e-4, 1e-5)  # the tool past its path: no unwinding along n
    assert i_n == pytest.approx(1e-4, rel=1e-12) and i_t == pytest.approx(1e-5 + 5e-6 * DT, rel=1e-12)
    i_n, _ = _step(law, Fn, 40e-6, 0.0, 1e-4, 1e-5)  # behind it: the push in grows as before
    assert i_n == pytest.approx(1e-4 + 40e-6 * DT, rel=1e-12)


@pytest.mark.parametrize("Fn", [20.0, 60.0, 65.9])
def test_under_the_bound_the_integral_is_as_before(Fn):
    law, off = _law(), _law(None)
    for e_n in (-40e-6, 40e-6):
        want = _step(off, Fn, e_n, 5e-6, 1e-4, 1e-5)
        assert _step(law, Fn, e_n, 5e-6, 1e-4, 1e-5) == pytest.approx(want, rel=1e-12)


def test_the_hold_ends_after_its_longest_and_waits_for_the_force_to_come_back():
    law = _law(max_s="0.2")
    i0 = 1e-4
    i_n = _step(law, 70.0, -40e-6, 0.0, i0, 0.0)[0]
    for _ in range(198):  # 0.199 s held
        i_n = _step(law, 70.0, -40e-6)[0]
    assert i_n == pytest.approx(i0, rel=1e-12)
    for _ in range(51):  # past 0.2 s (one step either way: the hold's clock sums dt): it unwinds as without the
        i_n = _step(law, 70.0, -40e-6)[0]  # key, though the force is still over the bound
    assert i0 - 40e-6 * DT * 51.5 < i_n < i0 - 40e-6 * DT * 49.5
    for _ in range(30):  # back at the nominal: the 20 ms mean falls under 66 N within ~10 ms
        i_n = _step(law, 60.0, 0.0)[0]
    held = i_n
    for _ in range(20):  # over again: a new hold (the mean is over the bound after ~10 ms, then no unwinding)
        i_n = _step(law, 75.0, -40e-6)[0]
    assert held - 40e-6 * DT * 20 < i_n < held
    last = i_n
    for _ in range(20):
        i_n = _step(law, 75.0, -40e-6)[0]
    assert i_n == pytest.approx(last, rel=1e-12)


def test_the_cap_in_charge_or_no_registration_is_as_before():
    law = _law()
    law._engaged = 1.0  # the limit in charge: its own rule (only a pull back), not the hold
    off = _law(None)
    off._engaged = 1.0
    assert _step(law, 140.0, -40e-6, 0.0, 1e-4, 0.0) == pytest.approx(_step(off, 140.0, -40e-6, 0.0, 1e-4, 0.0))
    law = _law()
    law.registration.registered = False  # the touch-off: it winds in and out as it needs
    assert _step(law, 70.0, -40e-6, 0.0, 1e-4, 0.0)[0] == pytest.approx(1e-4 - 40e-6 * DT, rel=1e-12)


@pytest.mark.parametrize("key,value", [(KEY, "-1"), (KEY, "abc"), (MAX, "0"), (MAX, "-0.5")])
def test_bad_values_exit_2_naming_the_key(key, value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"{key}={value}"]) == 2
    assert key in capsys.readouterr().err


def test_the_lump_keeps_more_of_its_cut():
    """The targets table's 0.1 mm lump on the industrial preset (1 kHz, one cycle of delay): removal 0.793 without
    the key, 0.866 with it at 6 N, its other targets kept. As measured, without the hand-over bleed (with it and its
    restore 0.809 without the key, 0.811 with it)."""
    _, off, _ = run("lump 0.1 mm", "industrial", NO_HANDOVER_BLEED)
    _, on, _ = run("lump 0.1 mm", "industrial", [f"{KEY}=6", *NO_HANDOVER_BLEED])
    assert on.metrics["feature_removed_vs_allowed"] > off.metrics["feature_removed_vs_allowed"] + 0.05
    assert 57.0 < on.metrics["fn_nominal_settled_N"] < 63.0
    assert on.metrics["contact_loss_ms"] == 0


@pytest.mark.xfail(strict=True, reason="the touch-off's excess over the band is held as a feature too: 0.866 at one "
                   "cycle (docs/robust_control.md, 'The 0.1 mm lump: the gears' deflection and the integral's "
                   "unwinding removed together')")
def test_the_lump_is_cut_flat():
    _, on, _ = run("lump 0.1 mm", "industrial", [f"{KEY}=6"])
    assert on.metrics["feature_removed_vs_allowed"] >= 0.95
