"""docs/shortfalls.md's claims, as runs: each target the industrial preset misses is missed as shipped, and the plant
change the page names meets it (tools/shortfalls.py, the targets table's cases). A change to the law or the plant
that meets a shortfall, or takes its "what it would take" away, fails here until the page says so."""

from functools import lru_cache

import pytest
from conftest import CONFIGS
from test_robust_laws import INDUSTRIAL_SHORTFALLS

from hil_core.config_load import load_config
from tools import law_table as lt
from tools import shortfalls as sf

BY_NAME = {s.name: s for s in sf.SHORTFALLS}
# the table's label for the step against tests/test_robust_laws.py's
ROBUST_TESTS_LABEL = {"sharp step 0.6 mm": "step 0.6 mm"}


@lru_cache(maxsize=None)
def missed(case: str, v: sf.Variant) -> tuple[str, ...]:
    r, _ = sf.run(case, v)
    assert r["status"] == "ok", r["status"]
    return tuple(r["missed"])


def test_the_page_covers_every_strict_xfail_of_the_preset():
    """The shortfalls explained are tests/test_robust_laws.py's INDUSTRIAL_SHORTFALLS, no more, no fewer."""
    explained = {(ROBUST_TESTS_LABEL.get(s.case, s.case), s.target) for s in sf.SHORTFALLS}
    assert explained == set(INDUSTRIAL_SHORTFALLS)


def test_as_shipped_is_the_law_tables_case():
    config, overrides = sf.case_overrides("sine 0.3 mm", sf.SHIPPED)
    _, name, ov = next(c for c in lt.TARGET_CASES if c[0] == "sine 0.3 mm")
    table = [*lt.REGULATED, *ov, *lt.preset_overrides("industrial"), *lt.robust_overrides("industrial", 0.8)]
    assert (config, overrides) == (name, table)


def test_a_changed_plant_is_identified_again():
    """Frictionless joints: no friction compensation; rigid gears: no gears' stiffness; 3x stiffer: 3x the table's."""
    def control(v):
        config, overrides = sf.case_overrides("lump 1 mm", v)
        return load_config(CONFIGS / config, overrides).control

    shipped = control(sf.SHIPPED)
    assert shipped.friction_compensation_Nm == pytest.approx((0.816, 0.384))  # 0.8 x the preset's 1.02 / 0.48 Nm
    assert control(sf.Variant("f", tuple(sf.FRICTION))).friction_compensation_Nm == (0.0, 0.0)
    assert control(sf.Variant("r", tuple(sf.RIGID_GEARS))).force_limit.gear_stiffness_Nm_per_rad is None
    stiff = control(sf.Variant("s", tuple(sf.STIFFER["gears 3x stiffer"]))).force_limit.gear_stiffness_Nm_per_rad
    assert stiff == pytest.approx(tuple(3 * k for k in shipped.force_limit.gear_stiffness_Nm_per_rad))
    spindle = control(sf.Variant("p", tuple(sf.SPINDLE)))
    assert spindle.model_dump() == shipped.model_dump()  # a change the controller does not identify leaves it alone


@pytest.mark.parametrize("name", list(BY_NAME))
def test_missed_as_shipped(name):
    s = BY_NAME[name]
    assert s.target in missed(s.case, sf.SHIPPED)


@pytest.mark.parametrize("name,variant", [(s.name, v) for s in sf.SHORTFALLS for v in s.variants],
                         ids=lambda x: x.label if isinstance(x, sf.Variant) else x)
def test_what_it_would_take_meets_it(name, variant):
    s = BY_NAME[name]
    assert s.target not in missed(s.case, variant)


@pytest.mark.parametrize("name,variant", [(s.name, v) for s in sf.SHORTFALLS for v in s.misses],
                         ids=lambda x: x.label if isinstance(x, sf.Variant) else x)
def test_what_is_not_enough_misses_it(name, variant):
    s = BY_NAME[name]
    assert s.target in missed(s.case, variant)


# (shortfall, which of its variants): the changes that cost none of the targets the case meets as shipped
KEEPS_THE_REST = [("lump_1mm_removal", 1), ("lump_0p1mm_removal", 0), ("step_removal", 0), ("sine_removal", 0)]


@pytest.mark.parametrize("name,i", KEEPS_THE_REST)
def test_the_change_costs_no_other_target(name, i):
    """Where the page says so, the change meets its target and loses none the case meets as shipped."""
    s = BY_NAME[name]
    assert set(missed(s.case, s.variants[i])) <= set(missed(s.case, sf.SHIPPED)) - {s.target}


def test_the_1mm_lumps_removal_alone_costs_the_peak():
    """Without the spindle the cut comes back and the cap's mean goes over 1.03 F_nmax: the window is that narrow."""
    s = BY_NAME["lump_1mm_removal"]
    assert missed(s.case, s.variants[0]) == ("peak",)


@pytest.mark.parametrize("name", ["lump_0p1mm_removal", "step_removal", "sine_gouge"])
def test_no_single_element_made_ideal_meets_it(name):
    """The page's "no single element": each of the preset's elements at its ideal value, one at a time."""
    s = BY_NAME[name]
    met = [e for e, ov in sf.ELEMENTS.items() if s.target not in missed(s.case, sf.Variant(e, tuple(ov)))]
    assert not met


def test_the_page_shows_every_figure_and_links_every_section():
    """docs/shortfalls.md: each shortfall's figure (committed, < 150 kB) and its section of docs/robust_control.md."""
    import re

    docs = lt.ROOT / "docs"
    page = (docs / "shortfalls.md").read_text()
    headings = [re.sub(r"[^a-z0-9 _-]", "", h.lstrip("#").strip().lower()).replace(" ", "-")
                for h in (docs / "robust_control.md").read_text().splitlines() if h.startswith("#")]
    for s in sf.SHORTFALLS:
        figure = docs / "runs" / "shortfalls" / f"{s.name}.png"
        assert f"(runs/shortfalls/{s.name}.png)" in page and figure.stat().st_size < 150_000, s.name
        assert s.section in headings and f"robust_control.md#{s.section}" in page, s.section


def test_analyze_gives_the_gears_deflection_at_the_tool():
    """`grind analyze`'s gears line: n^T J K^-1 J^T (n + r t), checked against the arm's geometry (joint i turns the
    tool about its own axis: per rad the tool moves perpendicular to the lever from that axis, by its length); none
    for rigid joints. On the preset, the ~2 um/N tools/sine_trace.py fits."""
    import math

    from grind.analyze import analyze
    from hil_core.arm import forward_kinematics, inverse_kinematics
    from hil_core.contact import ContactParams

    name = "case3_1khz_force_limit_industrial.yaml"
    assert 1.9 <= analyze(load_config(CONFIGS / name))["plant_limits"]["gears"]["tool_compliance_um_per_N"] <= 2.2
    assert "gears" not in analyze(load_config(CONFIGS / name, sf.RIGID_GEARS))["plant_limits"]
    for stiff in ((85000.0, 28000.0), (20000.0, 90000.0)):
        cfg = load_config(CONFIGS / name, [f"plant.joints.stiffness_Nm_per_rad=[{stiff[0]}, {stiff[1]}]"])
        a = analyze(cfg)
        g = a["plant_limits"]["gears"]
        arm, c, fr = cfg.nominal_arm().params(), cfg.control, cfg.workpiece.surface.frame()
        q1, q2 = inverse_kinematics(arm, c.desired.x_m, c.desired.y_m, c.desired.elbow)
        x, y = forward_kinematics(arm, q1, q2)
        Fn, Ft = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps).forces(a["nominal_depth_mm"])
        r = cfg.grinding.tangential_sign * Ft / Fn
        expected = 0.0
        for (ax, ay), k in zip(((0.0, 0.0), (arm.l1 * math.cos(q1), arm.l1 * math.sin(q1))), stiff, strict=True):
            vx, vy = -(y - ay), x - ax  # the tool's velocity per rad of this joint (its axis at ax, ay)
            vn, vt = vx * fr.nx + vy * fr.ny, -vx * fr.ny + vy * fr.nx
            expected += vn * (vn + r * vt) / k
        assert g["tool_compliance_um_per_N"] == pytest.approx(expected * 1e6, rel=1e-9)
        assert g["deflection_at_F_nmax_mm"] == pytest.approx(expected * 1e3 * c.F_nmax_N, rel=1e-9)
