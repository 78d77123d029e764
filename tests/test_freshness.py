"""The wire's freshness rules (protocol.freshness): the sequence window and the restart holdoff, specified once
here, and the three receivers that apply them (the inbound filter, the CAN codec with and without MACs) shown to
give the same verdicts for the same sequences."""

from __future__ import annotations

import pytest

from protocol.can_codec import CanCodec
from protocol.codec import DecodeError
from protocol.freshness import RestartGuard, SeqWindow
from protocol.messages import JointState, Role, TorqueCommand
from protocol.security import Authenticator
from protocol.transport import InboundFilter, InboundFilterConfig

AUTH = Authenticator(bytes(range(32)))
CTRL_ID = 2


# ------------------------------------------------------------------------------------------ SeqWindow


def test_first_seq_is_taken_then_only_strictly_greater_ones():
    w = SeqWindow(window=10, resync_after=3)
    assert w.admit(500) is None and w.last == 500  # any first seq
    assert w.admit(500) == "seq" and w.admit(499) == "seq" and w.admit(0) == "seq"
    assert w.admit(501) is None and w.skipped == 0
    assert w.admit(505) is None and w.skipped == 3  # three lost in between
    assert w.last == 505


def test_window_edge_and_a_run_beyond_it_resyncs():
    w = SeqWindow(window=10, resync_after=3)
    w.admit(100)
    assert w.admit(110) is None  # exactly the window: in
    assert w.admit(121) == "window"  # 11 ahead: out
    assert w.last == 110  # a refused seq changes nothing the real sender is checked against
    assert w.admit(111) is None  # the real sender goes on
    # a run: only resync_after consecutive seqs beyond the window are followed
    assert [w.admit(s) for s in (1000, 1001)] == ["window", "window"]
    assert w.admit(1002) is None and w.resynced and w.last == 1002
    # a broken run starts over
    assert [w.admit(s) for s in (5000, 5001, 6000, 6001)] == ["window"] * 4
    assert w.admit(6002) is None and w.resynced


def test_interleaved_outliers_never_make_a_run():
    w = SeqWindow(window=10, resync_after=2)
    w.admit(1)
    for i in range(2, 50):
        assert w.admit(10_000 + 7 * i) == "window"  # each one alone, never consecutive
        assert w.admit(i) is None
    assert w.last == 49


def test_reset_forgets_or_restarts_the_stream():
    w = SeqWindow(window=10, resync_after=3)
    w.admit(50)
    w.reset()
    assert w.last is None and w.admit(3) is None
    w.reset(0)  # a restart at seq 0 (a CAN Restart heartbeat)
    assert w.admit(0) == "seq" and w.admit(1) is None


@pytest.mark.parametrize("bits", [8, 32])
def test_next_above_rebuilds_a_truncated_seq(bits):
    mod = 1 << bits
    w = SeqWindow(window=1000, resync_after=3)
    assert w.next_above(17, bits) == 17  # first message: the truncated value itself
    w.admit(5 * mod + 250)
    assert w.next_above((5 * mod + 251) % mod, bits) == 5 * mod + 251
    assert w.next_above((5 * mod + 250 + 10) % mod, bits) == 5 * mod + 260  # across the wrap for bits = 8
    assert w.next_above((5 * mod + 250) % mod, bits) == 6 * mod + 250  # the same low bits: a whole lap later


# ------------------------------------------------------------------------------------------ RestartGuard


def test_restart_is_honoured_only_after_the_holdoff_of_silence():
    now = [0.0]
    g = RestartGuard(0.5, lambda: now[0])
    assert g.quiet("peer")  # nothing on record
    g.valid("peer")
    now[0] = 0.49
    assert not g.quiet("peer") and g.since_last_ok("peer") == pytest.approx(0.49)
    now[0] = 0.5
    assert g.quiet("peer")
    g.valid("peer")
    assert not g.quiet("peer") and g.quiet("another peer")


def test_a_peer_that_said_it_leaves_may_restart_at_once():
    now = [0.0]
    g = RestartGuard(10.0, lambda: now[0])
    g.valid(1)
    assert not g.quiet(1)
    g.valid(1, leaving=True)
    assert g.quiet(1)
    g.valid(1)
    g.forget(1)
    assert g.quiet(1)


def test_no_holdoff_honours_every_restart():
    g = RestartGuard(None, lambda: 0.0)
    g.valid(1)
    assert g.quiet(1)


# ------------------------------------------------------------------------------------------ one rule, three receivers

# (seq, accepted?) with window 10 and resync_after 3: a start, a duplicate, a stale one, the window's edge, one
# outlier, a run of three beyond the window (followed), and the old seqs after it
SEQUENCE = [(100, True), (100, False), (99, False), (110, True), (200, False), (111, True), (112, True),
            (500, False), (501, False), (502, True), (503, True), (112, False), (513, True), (524, False)]


def _filter_verdicts():
    f = InboundFilter("plant", InboundFilterConfig(peer_sender_id=CTRL_ID, seq_window=10, resync_after=3))
    return [f.check(TorqueCommand(CTRL_ID, seq, 0, 0, 0, (0.0, 0.0))) is None for seq, _ in SEQUENCE]


def _can_verdicts(auth):
    tx = CanCodec("fd", auth=auth)
    rx = CanCodec("fd", auth=auth, seq_window=10, resync_after=3, max_counter_gap=10)
    rx.encode(JointState(1, 7, 0, 0, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0)))  # the state the commands answer
    out = []
    for seq, _ in SEQUENCE:
        try:
            (frame,) = tx.encode(TorqueCommand(CTRL_ID, seq, 7, 0, 0, (0.0, 0.0)))
            out.append(rx.decode(frame, CTRL_ID) is not None)
        except DecodeError as e:
            assert e.reason == "counter"
            out.append(False)
    return out


def test_the_filter_and_the_can_codec_apply_the_same_window():
    expected = [ok for _, ok in SEQUENCE]
    assert _filter_verdicts() == expected
    assert _can_verdicts(AUTH) == expected  # on the full seq rebuilt from its 32-bit freshness value
    # without MACs the codec sees only the 8-bit counter: the same verdicts while every jump is below 128
    assert _can_verdicts(None)[:7] == expected[:7]


def test_role_enum_is_the_wire_number_and_the_config_name():
    assert Role.PLANT == 1 and Role.CONTROLLER == 2
    assert Role.of("plant") is Role.PLANT and Role.of(2) is Role.CONTROLLER and Role.of(Role.PLANT) is Role.PLANT
    assert Role.PLANT.peer is Role.CONTROLLER and Role.CONTROLLER.label == "controller"
    with pytest.raises(ValueError):
        Role.of("observer")
    with pytest.raises(ValueError):
        InboundFilter("observer")
