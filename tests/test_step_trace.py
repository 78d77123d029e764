"""tools/step_trace.py: the industrial step's trace, and the figures docs/robust_control.md ("The sharp step traced")
reads from it: after the edge the limit is in charge for the rest of the pass and holds ~96 N against its 136 N, the
reference standing ~150 um ahead of the tool (the position loop's ~1.4 N push against the drives' torque-constant
error and friction)."""

import numpy as np
import pytest

from controller.law import _normal_mass
from tools.step_trace import run


def test_after_the_edge_the_cap_holds_well_under_its_limit():
    # J^T F sent whole (before control.torque_scale's 98 %, with which the nominal's flat reads 63.3 N, p95 67.1 N)
    cfg, res, law = run("industrial", ["control.torque_scale.enabled=false"])
    s, Fn = res.rec["s_mm"], res.rec["Fn"]
    after = (s >= 15.5) & (s <= cfg.workpiece.length_mm - 2.0)
    assert np.all(law["engaged"][after] > 0.95)  # the cap is in charge for the rest of the pass
    F_lim = np.median(law["F_lim"][after])
    held = np.median(Fn[after])
    assert 130.0 < F_lim < 143.0 and 85.0 < held < 105.0 and F_lim - held > 25.0
    # the position loop's push at the cap: m kp x (reference - tool), ~1.4 N for the last 10 mm
    late = (s >= 19.0) & (s <= cfg.workpiece.length_mm - 2.0)
    push_N = _normal_mass(cfg) * cfg.control.kp * np.median(law["zref_err"][late])
    assert push_N == pytest.approx(1.4, abs=0.3)
    # the nominal's window is the flat before the edge, and most of it is over the band
    m = res.metrics
    assert m["fn_nominal_settled_N"] > 63.0 and m["fn_nominal_settled_p95_N"] > 69.0
