"""A variant registered in one place (here, in the test) is validated with the config and dispatched to,
with no other edit: workpiece features, transports, faults. Plus the registry's own rules."""

import math
from typing import Literal

import numpy as np
import pytest
from pydantic import Field

from hil_core.config import ConfigError, resolved_dict
from hil_core.config_load import config_from_dict
from hil_core.features import FEATURES, WorkpieceFeature
from hil_core.live import open_transport, transport_description
from hil_core.metrics import pass_metrics
from hil_core.transports import TRANSPORTS
from hil_core.workpiece import Workpiece
from protocol.faults import FAULTS, FaultConfig, FaultInjector
from protocol.registry import Registry, Section, UnknownVariant


def _error(data) -> str:
    with pytest.raises(ConfigError) as e:
        config_from_dict(data)
    return str(e.value)


# ---- a workpiece feature ---------------------------------------------------------------------------


class GrooveFeature(WorkpieceFeature):
    """A V-shaped groove: depth_mm at center_mm, falling linearly to 0 at +-half_width_mm."""

    kind: Literal["groove"]
    center_mm: float = Field(ge=-1e4, le=1e4)
    depth_mm: float = Field(gt=0.0, le=50.0)
    half_width_mm: float = Field(1.0, gt=0.0, le=1e3)

    def profile_mm(self, s):
        return -self.depth_mm * np.clip(1.0 - np.abs(s - self.center_mm) / self.half_width_mm, 0.0, None)

    def extent_mm(self):
        return self.center_mm - self.half_width_mm, self.center_mm + self.half_width_mm

    def check(self):
        return [("half_width_mm", "the groove must lie on the part")] if self.center_mm < self.half_width_mm else []


@pytest.fixture
def groove():
    FEATURES.register("groove", section=GrooveFeature)
    yield
    FEATURES.unregister("groove")


def test_a_registered_feature_is_validated_and_drawn(groove):
    wp = {"length_mm": 20.0, "chamfer_mm": 1.0, "features": [{"kind": "groove", "center_mm": 10.0, "depth_mm": 0.2}]}
    cfg = config_from_dict({"workpiece": wp})
    f = cfg.workpiece.features[0]
    assert isinstance(f, GrooveFeature)
    assert resolved_dict(cfg)["workpiece"]["features"][0] == {"kind": "groove", "center_mm": 10.0,
                                                              "depth_mm": 0.2, "half_width_mm": 1.0}
    w = Workpiece(cfg.workpiece)
    # the profile is the feature's: -0.2 mm at the centre, half of it 0.5 mm away, 0 beyond 1 mm
    assert w.height_before(10.0) == pytest.approx(-0.2, abs=1e-9)
    assert w.height_before(10.5) == pytest.approx(-0.1, abs=1e-9)
    assert w.height_before(12.0) == pytest.approx(0.0, abs=1e-12)
    # its keys are checked like a built-in feature's, and its own cross-key check names the key
    assert _error({"workpiece": {**wp, "features": [{"kind": "groove", "center_mm": 10.0}]}}) == (
        "workpiece.features.0.depth_mm: required key is missing")
    assert _error({"workpiece": {**wp, "features": [{"kind": "groove", "center_mm": 10.0, "depth_mm": 0.2,
                                                     "width_mm": 3}]}}) == "workpiece.features.0.width_mm: unknown key"
    assert _error({"workpiece": {**wp, "features": [{"kind": "groove", "center_mm": 0.5, "depth_mm": 0.2}]}}) == (
        "workpiece.features.0.half_width_mm: the groove must lie on the part")


def test_a_registered_feature_steers_the_metrics(groove):
    """The flat-surface statistics leave the feature's extent (plus 1 mm) out: with 100 N over the
    groove's +-5 mm and 500 N elsewhere, fn_nominal_N is 500 (it would be 100, the median over the
    whole face, if the extent were ignored); what the feature does not define stays None."""
    cfg = config_from_dict({"workpiece": {"length_mm": 20.0, "features": [
        {"kind": "groove", "center_mm": 10.0, "depth_mm": 0.2, "half_width_mm": 4.0}]}})
    n = 2000
    t = np.linspace(0.0, cfg.pass_duration_s, n)
    s = np.linspace(-3.0, 23.0, n)
    fn = np.where(np.abs(s - 10.0) < 5.0, 100.0, 500.0)
    rec = {"t": t, "pass_index": np.zeros(n, int), "s_mm": s, "Fn": fn, "Fn_peak": fn,
           "kn": np.zeros(n), "error_normal_m": np.zeros(n)}
    grid = Workpiece(cfg.workpiece).s_mm
    prof = np.zeros_like(grid)
    m = pass_metrics(cfg, rec, 0, grid, prof, prof)
    assert m["fn_nominal_N"] == 500.0
    assert m["feature_height_mm"] is None and m["fn_feature_median_N"] is None


def test_an_unknown_feature_kind_names_the_key_and_lists_the_registered_ones():
    msg = _error({"workpiece": {"features": [{"kind": "groove", "center_mm": 1.0}]}})
    assert msg.startswith("workpiece.features.0.kind: unknown workpiece feature 'groove' (registered: lump, pit")


# ---- a transport -----------------------------------------------------------------------------------


class LoopbackPipeConfig(Section):
    buffer_frames: int = Field(64, ge=1, le=4096)


@pytest.fixture
def pipe_transport():
    opened = []

    def open_pipe(cfg, role, inbound, faults, **security):
        opened.append((role, cfg.transport.pipe.buffer_frames, inbound.peer_sender_id, faults, sorted(security)))
        return "a pipe transport"

    TRANSPORTS.register("pipe", section=LoopbackPipeConfig, factory=open_pipe,
                        describe=lambda cfg, role: f"pipe x{cfg.transport.pipe.buffer_frames}")
    yield opened
    TRANSPORTS.unregister("pipe")


def test_a_registered_transport_is_validated_opened_and_described(pipe_transport):
    base = {"security": {"mode": "off"}}
    cfg = config_from_dict({**base, "transport": {"kind": "pipe", "pipe": {"buffer_frames": 8},
                                                  "faults": {"drop_pct": 1.0}}})
    assert cfg.transport.pipe.buffer_frames == 8
    assert resolved_dict(cfg)["transport"]["pipe"] == {"buffer_frames": 8}
    assert open_transport(cfg, "plant") == "a pipe transport"
    role, frames, peer, faults, security = pipe_transport[0]
    assert (role, frames, peer, faults.drop_pct, security) == ("plant", 8, 2, 1.0, ["auth", "restart_holdoff_s"])
    assert transport_description(cfg, "plant").startswith("pipe x8, security OFF")
    # its section is validated whichever transport is chosen, errors naming the key
    assert _error({"transport": {"pipe": {"buffer_frames": 0}}}).startswith("transport.pipe.buffer_frames: ")
    assert _error({"transport": {"pipe": {"frames": 1}}}) == "transport.pipe.frames: unknown key"


def test_an_unknown_transport_names_the_key():
    assert _error({"transport": {"kind": "pipe"}}) == (
        "transport.kind: unknown transport 'pipe' (registered: zenoh, can) (got 'pipe')")
    assert _error({"transport": {"pipe": {}}}) == "transport.pipe: unknown key"


def test_node_metrics_put_the_backend_figures_under_the_transport_name():
    from hil_core.node import Node

    class Backend:
        sent, received, rejects, fault_stats = 3, 4, {}, None

        def backend_metrics(self):
            return {"frames": 7}

    node = Node.__new__(Node)
    node.cfg = config_from_dict({"transport": {"kind": "can"}})
    node.transport = Backend()
    m = node.transport_metrics()
    assert m["kind"] == "can" and m["can"] == {"frames": 7} and "zenoh" not in m


# ---- a fault ---------------------------------------------------------------------------------------


class TruncateFault(Section):
    truncate_pct: float = Field(0.0, ge=0.0, le=100.0)


def _truncate(inj, copies, now):
    if inj.chance(inj.config.truncate_pct):
        inj.stats["truncated"] += 1
        return [c[:1] for c in copies]
    return copies


@pytest.fixture
def truncate():
    FAULTS.register("truncate", section=TruncateFault, factory=_truncate, stat="truncated",
                    active=lambda c: c.truncate_pct > 0)
    yield
    FAULTS.unregister("truncate")


def test_a_registered_fault_is_configured_enabled_and_applied(truncate):
    assert not FaultConfig().enabled
    fc = FaultConfig(truncate_pct=100.0)
    assert fc.enabled and fc.active_faults() == ["truncate"] and not fc.needs_timer
    inj = FaultInjector(fc)
    assert inj.submit(b"abcd") == [b"a"] and inj.stats["truncated"] == 1
    # 30 % of 4000 items (binomial sd ~ 29)
    inj = FaultInjector(FaultConfig(truncate_pct=30.0, seed=3))
    short = sum(inj.submit(b"abcd")[0] == b"a" for _ in range(4000))
    assert short == inj.stats["truncated"] and 1080 <= short <= 1320
    # in the config, under transport.faults, like the built-in faults
    cfg = config_from_dict({"transport": {"faults": {"truncate_pct": 5}}})
    assert cfg.transport.faults.truncate_pct == 5.0 and cfg.transport.faults.enabled
    assert _error({"transport": {"faults": {"truncate_pct": 101}}}).startswith("transport.faults.truncate_pct: ")


def test_without_the_registration_the_fault_key_is_unknown():
    assert _error({"transport": {"faults": {"truncate_pct": 5}}}) == "transport.faults.truncate_pct: unknown key"


# ---- the registry itself ---------------------------------------------------------------------------


def test_registry_rules():
    reg = Registry("gadget")
    reg.register("a", section=LoopbackPipeConfig, factory=lambda: 1, label="A")
    with pytest.raises(ValueError, match="registered already"):
        reg.register("a")
    with pytest.raises(ValueError, match="identifier"):
        reg.register("not a name")
    with pytest.raises(UnknownVariant, match=r"unknown gadget 'b' \(registered: a\)"):
        reg.get("b")
    v = reg.get("a")
    assert v.hook("label") == "A" and v.hook("missing", math.pi) == math.pi and v.keys() == ["buffer_frames"]
    assert reg.names() == ("a",) and "a" in reg and [x.name for x in reg] == ["a"]
    model = reg.sections_model()
    assert model().a.buffer_frames == 64
    reg.register("b", section=TruncateFault)
    assert set(reg.sections_model().model_fields) == {"a", "b"}  # rebuilt with the new variant


# ---- a control law ---------------------------------------------------------------------------------


class HoldConfig(Section):
    shift_mm: float = Field(0.5, ge=0.0, le=10.0)


@pytest.fixture
def hold_law():
    from controller.law import ShiftedReferenceLaw
    from hil_core.laws import LAWS

    class HoldLaw(ShiftedReferenceLaw):
        """Tracks the path moved back by a constant shift_mm."""

        def _shift(self, s, dt, z, vz, zd, vzd, Fn):
            return -self.shift_m, 0.0, 0.0, 1.0, Fn

    def make(cfg):
        from hil_core.scenario import Timeline

        c = cfg.control
        law = HoldLaw(cfg.nominal_arm().params(), cfg.workpiece.surface.frame(), Timeline.from_config(cfg),
                      kp=c.kp, kv=c.kv, F_nmax=c.F_nmax_N, F_nd=cfg.F_nd_N)
        law.shift_m = c.hold.shift_mm * 1e-3
        return law

    LAWS.register("hold", section=HoldConfig, factory=make, plot_label="held back")
    yield
    LAWS.unregister("hold")


def test_a_registered_law_is_validated_built_and_run(hold_law):
    from controller.law import RobotState, make_law
    from grind.analyze import analyze, format_report

    cfg = config_from_dict({"control": {"law": "hold", "hold": {"shift_mm": 2.0}}})
    assert cfg.control.hold.shift_mm == 2.0 and resolved_dict(cfg)["control"]["hold"] == {"shift_mm": 2.0}
    law = make_law(cfg)
    assert type(law).__name__ == "HoldLaw"
    # one cycle at rest on the desired point: the reference it tracks is 2 mm back along -n
    from hil_core.arm import inverse_kinematics

    d = cfg.control.desired
    q1, q2 = inverse_kinematics(cfg.arm.params(), d.x_m, d.y_m, d.elbow)
    out = law(RobotState(0.0, q1, q2, 0.0, 0.0, 0.0, 0.0), cfg.control.period_s)
    assert out.shift_normal_m == pytest.approx(-2e-3)
    # grind analyze says it has no analysis of this law rather than passing the paper's off as one
    assert "control.law: hold (the kn branches above are the paper's; this law registers no analysis)" in (
        format_report(analyze(cfg)))
    assert _error({"control": {"hold": {"shift_mm": 20}}}).startswith("control.hold.shift_mm: ")
    assert _error({"control": {"hold": {"shift": 1}}}) == "control.hold.shift: unknown key"


def test_an_unknown_law_names_the_key():
    assert _error({"control": {"law": "hold"}}) == (
        "control.law: unknown control law 'hold' (registered: paper, admittance, force_limit) (got 'hold')")
