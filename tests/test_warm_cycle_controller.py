"""control.warm_cycle: the live controller's cycle code (the state's decode, the law, the command's encode) run
once on scratch data before the next state is due. It must change nothing the controller does or sends: the same
commands on the wire, the same records on both sides, the same counts and seqs, the law's state untouched (it warms
a law of its own); and it must really run the decode, the law and the encode under the session key (or it warms
nothing). The daemon's loop: it listens until the warm-up is due, runs it only where the state is still far enough
off, and never turns a message that came into a lost one."""

from __future__ import annotations

import numpy as np
import pytest

import controller.cycle as cycle_mod
from controller.cycle import WARM_MIN_LEFT_NS
from controller.daemon import ControllerDaemon
from hil_core.config import ConfigError
from hil_core.config_load import config_from_dict, load_config
from protocol import codec
from protocol.messages import Heartbeat, Hello, JointState, TorqueCommand
from protocol.security import Authenticator
from tests.conftest import CONFIGS
from tests.lockstep_pair import NOWHERE, run_pair

AUTH = Authenticator(bytes(range(32)))
CYCLES = 300
# the paper law with state a second call on the same state would move (tau_hat's rate limit)
RATE_LIMITED = ["control.tau_hat_rate_limit_Nm_per_s=5", "control.hysteresis_N=5", "control.F_nmax_N=40"]


def _run(sets: list[str], warm: bool, monkeypatch) -> tuple:
    calls = {"decode": [], "encode": []}
    real_decode, real_encode = codec.decode, codec.encode_torque_command

    def decoding(*a, **kw):
        out = real_decode(*a, **kw)
        calls["decode"].append((a[1], out))
        return out

    def encoding(*a, **kw):
        out = real_encode(*a, **kw)
        calls["encode"].append(out)
        return out

    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml",
                      ["scenario.passes=1", f"control.warm_cycle={'true' if warm else 'false'}", *sets])
    warm_states = []

    def before_cycle(k, plant, controller):
        if warm:  # before the state of cycle k is sent: where the daemon's loop runs it
            monkeypatch.setattr(cycle_mod.codec, "decode", decoding)
            monkeypatch.setattr(cycle_mod.codec, "encode_torque_command", encoding)
            controller.warm_cycle()
            monkeypatch.setattr(cycle_mod.codec, "decode", real_decode)
            monkeypatch.setattr(cycle_mod.codec, "encode_torque_command", real_encode)
            if controller._warm_last is not None:
                warm_states.append(controller._warm_last[0].seq)

    tap: list[bytes] = []
    run = run_pair(cfg, cycles=CYCLES, auth=AUTH, before_cycle=before_cycle, tap=tap, done_phase=False)
    return run, tap, calls, warm_states


def _commands(run, tap) -> list:
    """The controller's written items decoded (its session's key), the handshake's Hellos left out."""
    key = run.controller.transport.session_auth
    out = []
    for raw in tap:
        m = codec.decode(raw, key, hello_auth=AUTH)
        if type(m) is not Hello:
            out.append(m)
    return out


def _law_state(law) -> dict:
    return {k: getattr(law, k) for k in ("active", "_tau_hat", "_retract", "_retract_origin", "_offset_m",
                                         "_offset_rate", "ki_state", "_integral", "_z_ref") if hasattr(law, k)}


@pytest.mark.parametrize("sets", [[], ["control.kernel=python"], RATE_LIMITED, ["control.law=force_limit"]],
                         ids=["paper_compiled", "paper_python", "paper_rate_limited", "force_limit"])
def test_warm_cycle_changes_nothing_the_controller_sends_or_records(sets, monkeypatch):
    plain, plain_tap, _, _ = _run(sets, False, monkeypatch)
    warm, warm_tap, calls, warm_states = _run(sets, True, monkeypatch)
    c = warm.controller
    # it ran before every cycle, on the last state computed on (before cycle 0: the priming's sample 0)
    assert c.warms == len(warm_states) == CYCLES and plain.controller.warms == 0
    assert warm_states == [0, *range(CYCLES - 1)]
    assert plain.controller._warm_law is None and c._warm_law is not None and c._warm_law is not c.law
    # what it decoded and sealed: a state of this session, under the session key; a command of this session
    key = c.transport.session_auth
    assert key is not None and len(calls["decode"]) == len(calls["encode"]) == c.warms
    assert all(k is key and type(m) is JointState for k, m in calls["decode"])
    assert type(codec.decode(calls["encode"][-1], key, hello_auth=AUTH)) is TorqueCommand
    # nothing went out: every item written the same (each run has its own session nonces, so its own tags)
    assert len(warm_tap) == len(plain_tap)
    assert _commands(warm, warm_tap) == _commands(plain, plain_tap)
    assert c.transport.sent == plain.controller.transport.sent and c.cmd_seq == plain.controller.cmd_seq
    # every record, both sides, bit for bit; the counts; the law's own state
    np.testing.assert_array_equal(warm.rows, plain.rows)
    cr, pr = c.rec, plain.controller.rec
    assert cr.n_rows == pr.n_rows > 0
    np.testing.assert_array_equal(cr.rows[: cr.n_rows], pr.rows[: pr.n_rows])
    assert warm.counts == plain.counts
    assert _law_state(c.law) == _law_state(plain.controller.law) != {}
    assert c.mon.summary() == plain.controller.mon.summary()


class _Wire:
    """A transport that returns what it is given for each recv() and moves the clock by the wait."""

    def __init__(self, clock, msgs):
        self.clock, self.msgs, self.waits = clock, list(msgs), []

    def recv(self, timeout_s=0.0):
        self.waits.append(timeout_s)
        msg = self.msgs.pop(0) if self.msgs else None
        if msg is None:
            self.clock.ns += int(round(timeout_s * 1e9))
        return msg


class _Clock:
    ns = 0

    def __call__(self):
        return self.ns


def _daemon(lead_us: float = 250.0):
    clock = _Clock()
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", [f"control.warm_lead_us={lead_us}"])
    d = ControllerDaemon(cfg, NOWHERE, clock_ns=clock)
    ran = []
    d.warm_cycle = lambda: ran.append(clock.ns)
    return d, clock, ran


def test_listen_then_warm_waits_until_due_and_warms_once():
    d, clock, ran = _daemon()
    clock.ns = 1_000_000
    d.warm_due_ns = 1_400_000  # a period after the state's send, less the lead
    d.transport = _Wire(clock, [None])
    assert d._listen_then_warm() is None
    assert d.transport.waits == [pytest.approx(400e-6)] and ran == [1_400_000] and d.warm_due_ns == 0


def test_listen_then_warm_returns_what_came_and_keeps_the_warm_up_for_a_heartbeat():
    d, clock, ran = _daemon()
    clock.ns = 1_000_000
    d.warm_due_ns = 1_400_000
    hb = Heartbeat(1, 0, 0, 1, 0)
    d.transport = _Wire(clock, [hb])
    assert d._listen_then_warm() is hb and ran == [] and d.warm_due_ns == 1_400_000


def test_listen_then_warm_skips_a_warm_up_too_close_to_the_state():
    d, clock, ran = _daemon(lead_us=250.0)  # 1 kHz: the state is due 250 us after the warm-up's time

    class LateWake(_Wire):  # the wait's wake-up comes late by `late_ns`
        def recv(self, timeout_s=0.0):
            out = super().recv(timeout_s)
            self.clock.ns += self.late_ns
            return out

    d.transport = LateWake(clock, [])
    for late_ns, warms in ((250_000 - WARM_MIN_LEFT_NS, True), (250_000 - WARM_MIN_LEFT_NS + 1, False)):
        ran.clear()
        clock.ns, d.warm_due_ns, d.transport.late_ns = 1_000_000, 1_400_000, late_ns
        assert d._listen_then_warm() is None and d.warm_due_ns == 0
        assert ran == ([1_400_000 + late_ns] if warms else [])


def test_listen_then_warm_skips_the_warm_up_when_the_last_cycle_ended_after_its_time():
    d, clock, ran = _daemon()
    d.transport = _Wire(clock, [])
    clock.ns, d.warm_due_ns = 1_400_000, 1_400_000
    assert d._listen_then_warm() is None and ran == [] and d.warm_due_ns == 0 and d.transport.waits == []


def test_warm_lead_is_at_most_half_a_period():
    d, _, _ = _daemon(lead_us=900.0)
    assert d._warm_at_ns == 500_000  # 1 kHz: half a period
    d, _, _ = _daemon(lead_us=250.0)
    assert d._warm_at_ns == 750_000


def test_warm_cycle_before_any_state_does_nothing():
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["control.warm_cycle=true"])
    d = ControllerDaemon(cfg, NOWHERE)
    d.warm_cycle()  # no transport yet, nothing computed: nothing to warm, nothing raised
    assert d.warms == 0


def test_warm_cycle_on_a_wire_without_codec_bytes_runs_the_law_only(monkeypatch):
    run = run_pair(load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "control.warm_cycle=true"]),
                   cycles=20, auth=AUTH, done_phase=False)
    c = run.controller
    law_calls = []
    real = c._warm_law
    c._warm_law = lambda s, dt: law_calls.append(s) or real(s, dt)
    monkeypatch.setattr(type(c.transport), "_control_item", None)  # as CanTransport: no codec bytes on the wire
    monkeypatch.setattr(cycle_mod.codec, "decode", lambda *a, **kw: pytest.fail("decoded a codec frame"))
    monkeypatch.setattr(cycle_mod.codec, "encode_torque_command", lambda *a, **kw: pytest.fail("encoded"))
    c.warm_cycle()
    assert c.warms == 1 and law_calls == [c._warm_last[1]]


def test_a_warm_up_that_fails_is_logged_once_turned_off_and_changes_nothing(monkeypatch, caplog):
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "control.warm_cycle=true"])
    plain = run_pair(cfg, cycles=50, auth=AUTH, done_phase=False)
    calls = []

    def broken(*a, **kw):
        calls.append(1)
        raise ValueError("TorqueCommand: field out of range")

    monkeypatch.setattr(cycle_mod.codec, "encode_torque_command", broken)
    run = run_pair(cfg, cycles=50, auth=AUTH, done_phase=False,
                   before_cycle=lambda k, plant, controller: controller.warm_cycle())
    c = run.controller
    assert calls == [1] and c.warm_cycle_error == "ValueError: TorqueCommand: field out of range"
    assert sum("control.warm_cycle: the warm-up failed" in r.getMessage() for r in caplog.records) == 1
    assert c.cmd_seq == plain.controller.cmd_seq == 50 and run.counts == plain.counts  # it computed on
    np.testing.assert_array_equal(run.rows, plain.rows)
    assert c.metrics()["warm_cycle_error"] == c.warm_cycle_error and c.metrics()["warm_ups"] == 1


def test_warm_cycle_is_off_by_default():
    d = ControllerDaemon(load_config(CONFIGS / "case3_1khz_tuned.yaml", []), NOWHERE)
    assert d._warm_law is None
    d._warm_last = ("any",)
    d.warm_cycle()
    assert d.warms == 0


@pytest.mark.parametrize("key,value", [("warm_cycle", "sometimes"), ("warm_lead_us", 1.0),
                                       ("warm_lead_us", 1e9)])
def test_warm_cycle_keys_are_validated(key, value):
    with pytest.raises(ConfigError, match=f"control.{key}"):
        config_from_dict({"control": {key: value}})
