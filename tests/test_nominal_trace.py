"""tools/nominal_trace.py: the figures docs/robust_control.md ("The nominal after the touch-off and after the sine")
reads from it. The touch-off hands over with the position integral pushing in ~2.5 N, wound in while the tool
followed the approach (already ~1 N in the air at the search's 5 mm/s), and the tool then stands past its path; the
flat after the sine reads low with the tool behind its path while the integral builds up again, and it does so on a
plant without coefficient drift and with no drift rate carried as well: the drift is not what sets it."""

import pytest

from tools.nominal_trace import run, table

SINE = "sine 0.3 mm"


# as it was before light_contact_integral_hold_N (tests/test_light_contact_hold.py)
OFF = "control.registration.light_contact_integral_hold_N=null"
# and with J^T F sent whole (before control.torque_scale's 98 %: the tool 34 um past its path at 8 mm, not 50)
WHOLE = "control.torque_scale.enabled=false"


def _rows(extra=()):
    cfg, res, law = run(SINE, "industrial", [OFF, WHOLE, *extra])
    return res.metrics, {r["s_mm"]: r for r in table(cfg, res, law)}


def _after_flat(rows):
    return [rows[s] for s in (25.0, 26.0, 27.0)]


@pytest.mark.parametrize("extra", [(), ("plant.process.coefficient_drift_pct=0",
                                        "control.registration.drift_rate_mm_s=null")],
                         ids=["as shipped", "no coefficient drift, no drift rate"])
def test_the_flat_after_the_sine_is_low_with_the_tool_behind_its_path(extra):
    m, rows = _rows(extra)
    # the touch-off's end: the integral pushes in, the tool stands past its path, the force over the band
    assert rows[1.0]["Fn_N"] < 1.0 and rows[1.0]["integral_N"] > 0.8  # in the air, following the search
    assert rows[7.0]["integral_N"] > 2.0 and rows[8.0]["error_um"] < -50.0 and rows[8.0]["Fn_N"] > 66.0
    for r in _after_flat(rows):
        assert 54.0 < r["Fn_N"] < 57.0  # under the band's 57 N
        assert r["error_um"] > 10.0  # the tool behind its path
        assert r["integral_N"] < 1.0
    assert rows[27.0]["integral_N"] > rows[25.0]["integral_N"] + 0.3  # building up again
    assert m["fn_nominal_settled_N"] == pytest.approx(57.25, abs=0.3)
