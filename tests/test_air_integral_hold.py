"""control.registration.air_integral_hold: until the touch-off first feels the part the position integral along n
is held (along the surface it integrates as before); from the first contact on it is wound in as without the key.
Measured and kept off (docs/robust_control.md, "The touch-off's integral wound only in contact"): the tool then lags
the search further, meets the part later, and the integral winds the same push in contact instead."""

import pytest
from conftest import CONFIGS

from controller.law import make_law
from grind.cli import main
from hil_core.config_load import load_config
from tools.nominal_trace import run

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
KEY = "control.registration.air_integral_hold"
DT = 1e-3


def _law(hold: bool):
    return make_law(load_config(CONFIGS / INDUSTRIAL, [f"{KEY}={str(hold).lower()}"]))


def _step(law, e_n, e_t, i_n=1e-4, i_t=1e-5):
    """One integration of a normal error e_n and a tangential one e_t (m): the integral's (normal, tangential)
    parts (m s) after it."""
    nx, ny = law.frame.nx, law.frame.ny
    law._ix, law._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx
    law._position_integral(e_n * nx - e_t * ny, e_n * ny + e_t * nx, DT)
    return law._ix * nx + law._iy * ny, -law._ix * ny + law._iy * nx


def test_in_the_air_only_the_tangential_part_is_integrated():
    law = _law(True)
    assert law.registration.touch_s is None and not law.registration.registered
    for e_n in (-40e-6, 60e-6):
        i_n, i_t = _step(law, e_n, 5e-6)
        assert i_n == pytest.approx(1e-4, rel=1e-12)  # held along n
        assert i_t == pytest.approx(1e-5 + 5e-6 * DT, rel=1e-12)  # e dt along the surface


@pytest.mark.parametrize("state", ["touched", "registered"])
def test_from_the_first_contact_on_it_integrates_as_without_the_key(state):
    law, off = _law(True), _law(False)
    for lw in (law, off):
        if state == "touched":
            lw.registration.touch_s = 0.3
        else:
            lw.registration.registered = True
    for e_n in (-40e-6, 60e-6):
        want = _step(off, e_n, 5e-6)
        assert want[0] == pytest.approx(1e-4 + e_n * DT, rel=1e-12)
        assert _step(law, e_n, 5e-6) == pytest.approx(want, rel=1e-12)


def test_off_the_air_approach_winds_the_integral_in():
    law = _law(False)
    assert _step(law, 60e-6, 0.0)[0] == pytest.approx(1e-4 + 60e-6 * DT, rel=1e-12)


@pytest.mark.parametrize("value", ["maybe", "[1]", "2"])
def test_bad_values_exit_2_naming_the_key(value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"{KEY}={value}"]) == 2
    assert KEY in capsys.readouterr().err


def test_integral_zero_at_first_contact_and_the_push_wound_in_contact_instead():
    """The targets table's step (industrial, 1 kHz, one cycle): with the key the integral meets the part at 0 (the
    key's analytic effect) and the first contact comes later, but the touch-off winds it to the same push in
    contact (within 0.2 N of the ~3 N without the key), so the step's nominal stays missed."""
    on, off = {}, {}
    for d, extra in ((on, [f"{KEY}=true"]), (off, [])):
        cfg, res, law = run("sharp step 0.6 mm", "industrial", extra)
        Fn, s = res.rec["Fn"], res.rec["s_mm"]
        n = min(len(Fn), len(law["integral"]))
        from controller.law import _normal_mass
        i_n = law["integral"][:n] * _normal_mass(cfg)
        k_touch = int((Fn[:n] > 3.0).argmax())
        d.update(at_touch=i_n[k_touch], peak=i_n[: int((s[:n] > 10.0).argmax())].max(), res=res)
    assert abs(on["at_touch"]) < 1e-9 and off["at_touch"] > 0.8
    assert on["res"].metrics["first_contact_s"] > off["res"].metrics["first_contact_s"]
    assert on["peak"] == pytest.approx(off["peak"], abs=0.2) and on["peak"] > 2.5


@pytest.mark.xfail(strict=True, reason="the push is wound in contact instead: the step's nominal stays ~66 N")
def test_the_steps_nominal_is_met_with_the_key():
    _, res, _ = run("sharp step 0.6 mm", "industrial", [f"{KEY}=true"])
    assert 57.0 <= res.metrics["fn_nominal_settled_N"] <= 63.0
