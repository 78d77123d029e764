"""control.registration.light_contact_integral_hold_N: once the part is registered, while the measured normal force
is in the given range (in contact, under the nominal's band: the sine's troughs) the position integral along n only
pushes in. Without it the integral unwinds in a trough, where the tool stands past its path from the stale J^T F
and the gears' spring-back, and the flat after the sine reads ~4 N low while the integral winds back in against
the joints' friction (tools/nominal_trace.py; docs/robust_control.md, "The nominal after the touch-off and after
the sine")."""

import pytest
from conftest import CONFIGS, NO_HANDOVER_BLEED

from controller.law import make_law
from grind.cli import main
from hil_core.config_load import load_config
from tools.nominal_trace import run, table

INDUSTRIAL = "case3_1khz_force_limit_industrial.yaml"
KEY = "control.registration.light_contact_integral_hold_N"
DT = 1e-3


def _law(hold="[10, 54]"):
    law = make_law(load_config(CONFIGS / INDUSTRIAL, [f"{KEY}={hold}"] if hold else []))
    law.registration.registered = True
    return law


def _step(law, Fn, e_n, e_t, i_n=1e-4, i_t=1e-5):
    """One integration of a normal error e_n and a tangential one e_t (m) with the measured force Fn: the
    integral's (normal, tangential) parts (m s) after it."""
    nx, ny = law.frame.nx, law.frame.ny
    law._ix, law._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx
    law._Fn_last = Fn
    law._position_integral(e_n * nx - e_t * ny, e_n * ny + e_t * nx, DT)
    return law._ix * nx + law._iy * ny, -law._ix * ny + law._iy * nx


def test_in_light_contact_the_normal_integral_only_pushes_in():
    law = _law()
    for Fn in (10.5, 30.0, 53.9):
        i_n, i_t = _step(law, Fn, -40e-6, 5e-6)  # the tool past its path: no unwinding along n
        assert i_n == pytest.approx(1e-4, rel=1e-12) and i_t == pytest.approx(1e-5 + 5e-6 * DT, rel=1e-12)
        i_n, _ = _step(law, Fn, 40e-6, 0.0)  # behind it: the push in grows as before
        assert i_n == pytest.approx(1e-4 + 40e-6 * DT, rel=1e-12)


@pytest.mark.parametrize("Fn", [0.0, 9.9, 54.1, 60.0, 140.0])
def test_outside_the_range_the_integral_is_as_before(Fn):
    law, off = _law(), _law(None)
    for e_n in (-40e-6, 40e-6):
        want = _step(off, Fn, e_n, 5e-6)
        assert want[0] == pytest.approx(1e-4 + e_n * DT, rel=1e-12)
        assert _step(law, Fn, e_n, 5e-6) == pytest.approx(want, rel=1e-12)


def test_before_the_part_is_registered_the_integral_is_as_before():
    law = _law()
    law.registration.registered = False  # the touch-off: it winds in and out as it needs
    assert _step(law, 30.0, -40e-6, 0.0)[0] == pytest.approx(1e-4 - 40e-6 * DT, rel=1e-12)


@pytest.mark.parametrize("value", ["[54, 10]", "[-1, 5]", "[10]"])
def test_bad_ranges_exit_2_naming_the_key(value, capsys):
    assert main(["sim", str(CONFIGS / INDUSTRIAL), "--set", f"{KEY}={value}"]) == 2
    assert KEY in capsys.readouterr().err


def test_the_flat_after_the_sine_comes_back_to_the_nominal():
    """The targets table's sine on the industrial preset (1 kHz, one cycle of delay): the integral held through the
    last trough, the flat after the sine reads within the band (without the key 55.6-56.0 N:
    tests/test_nominal_trace.py) and the sine's nominal is met with a margin. As measured, without the hand-over
    bleed (with it the flat after the sine reads 60.4-62.3 N)."""
    cfg, res, law = run("sine 0.3 mm", "industrial", [f"{KEY}=[10, 54]", *NO_HANDOVER_BLEED])
    rows = {r["s_mm"]: r for r in table(cfg, res, law)}
    for s in (25.0, 26.0, 27.0):
        assert 58.0 < rows[s]["Fn_N"] < 62.0
    assert rows[22.0]["integral_N"] == pytest.approx(rows[21.0]["integral_N"], abs=0.05)  # held in the trough
    assert 59.0 < res.metrics["fn_nominal_settled_N"] < 63.0
    assert res.metrics["contact_loss_ms"] == 0
