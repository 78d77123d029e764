"""CAN codec: DBC resolutions, round trips in both layouts, and every rejection reason."""

from __future__ import annotations

import math

import can
import pytest

from protocol.can_codec import COUNTER_MOD, CanCodec, CanEncodeError, layout_frames, load_dbc
from protocol.codec import DecodeError
from protocol.messages import (
    CMD_KN_ACTIVE,
    CMD_SAFE_STOP,
    FLAG_HELD_LAST,
    ROLE_CONTROLLER,
    ROLE_PLANT,
    STATUS_RUNNING,
    Heartbeat,
    JointState,
    TorqueCommand,
)

LAYOUTS = ("classic", "fd")


def state(seq: int, q=(0.1234567, -1.7654321), qdot=(0.5, -0.25), force=(60.37, -23.81), plant_t=None):
    return JointState(7, seq, seq * 1_000_000 if plant_t is None else plant_t, 5_000_000_000 + seq,
                      q, qdot, force, FLAG_HELD_LAST, 1)  # fmt: skip


def std_frame(arb_id: int, data, fd: bool) -> can.Message:
    return can.Message(arbitration_id=arb_id, data=bytes(data), is_fd=fd, is_extended_id=False)


def decode_all(rx: CanCodec, frames):
    out = [rx.decode(f) for f in frames]
    assert all(m is None for m in out[:-1]), "a message must appear only with its last frame"
    return out[-1]


def test_resolutions_meet_the_requirements():
    db = load_dbc()
    for name in ("JointStateQ", "JointStateFD"):
        m = db.get_message_by_name(name)
        q = m.get_signal_by_name("Q1")
        assert q.scale * 0.8 <= 1e-6  # tool tip at 0.8 m reach resolves 1 um or better
        assert q.maximum >= math.pi and q.minimum <= -math.pi
    for name in ("JointStateForce", "JointStateFD"):
        f = db.get_message_by_name(name).get_signal_by_name("Fx")
        assert f.scale <= 0.05 and f.maximum >= 2000 and f.minimum <= -2000
    for name in ("TorqueCmd", "TorqueCmdFD"):
        t = db.get_message_by_name(name).get_signal_by_name("Tau1")
        assert t.scale <= 0.001 and t.maximum >= 200.0  # the default tau_max_Nm fits
    for layout in LAYOUTS:
        for spec in layout_frames(layout):
            assert spec.is_fd == (layout == "fd")
            assert spec.length <= (64 if layout == "fd" else 8)
            sig = db.get_message_by_name(spec.name).get_signal_by_name("Counter")
            assert sig.length == 8


@pytest.mark.parametrize("layout", LAYOUTS)
def test_round_trip_all_messages(layout):
    plant, ctrl = CanCodec(layout), CanCodec(layout)
    hb = Heartbeat(7, 0, 123, ROLE_PLANT, STATUS_RUNNING, cycles=1000, misses=3, max_consecutive_misses=2,
                   success_rate=0.97)  # fmt: skip
    got_hb = decode_all(ctrl, plant.encode(hb))
    assert (got_hb.sender_id, got_hb.seq, got_hb.role, got_hb.status) == (7, 0, ROLE_PLANT, STATUS_RUNNING)
    assert (got_hb.cycles, got_hb.misses, got_hb.max_consecutive_misses) == (1000, 3, 2)
    assert got_hb.success_rate == pytest.approx(0.97, abs=0.0021)  # classic: 0.4 % steps

    js = state(5)
    frames = plant.encode(js)
    assert len(frames) == (3 if layout == "classic" else 1)
    got = decode_all(ctrl, frames)
    assert got.sender_id == 7  # attributed to the plant's heartbeat sender id
    assert got.seq == 5 and got.flags == FLAG_HELD_LAST and got.pass_index == 1
    assert got.plant_time_ns == js.plant_time_ns
    for a, b in zip(got.q, js.q, strict=True):
        assert abs(a - b) <= 0.5e-6 + 1e-12
    for a, b in zip(got.qdot, js.qdot, strict=True):
        assert abs(a - b) <= 0.5e-5 + 1e-12
    for a, b in zip(got.force_N, js.force_N, strict=True):
        assert abs(a - b) <= 0.005 + 1e-9
    if layout == "fd":
        assert got.send_time_ns == js.send_time_ns

    tc = TorqueCommand(9, 3, 5, 0, 1_700_000_123_456, (12.3456, -199.9991), 10.0, CMD_KN_ACTIVE | CMD_SAFE_STOP)
    got_tc = decode_all(plant, ctrl.encode(tc))
    # state_seq and its send time come back from the plant's own send log (8-bit counter echo)
    assert got_tc.state_seq == 5 and got_tc.state_send_time_ns == js.send_time_ns
    assert got_tc.seq == 3 and got_tc.flags == CMD_KN_ACTIVE | CMD_SAFE_STOP
    assert got_tc.tau[0] == pytest.approx(12.346, abs=1e-9) and got_tc.tau[1] == pytest.approx(-199.999, abs=1e-9)
    assert got_tc.kn == pytest.approx(10.0)
    if layout == "fd":
        assert got_tc.send_time_ns == tc.send_time_ns


def test_classic_send_time_and_plant_time_unwrap():
    now = [1_000_000_000_000_000]
    plant, ctrl = CanCodec("classic"), CanCodec("classic", clock_ns=lambda: now[0])
    plant_rx = CanCodec("classic", clock_ns=lambda: now[0])
    tc = TorqueCommand(9, 1, 0, 0, now[0] - 1_234_000, (0.0, 0.0))
    # low 32 bits of microseconds, unwrapped against the receiver's clock
    assert decode_all(plant_rx, ctrl.encode(tc)).send_time_ns == now[0] - 1_234_000
    # plant time is sent modulo 6.5536 s in 0.1 ms steps; the receiver unwraps it across the wrap
    times = [6_553_000_000, 6_553_500_000, 6_554_100_000, 9_900_000_000]
    for seq, t in enumerate(times, start=1):
        got = decode_all(ctrl, plant.encode(state(seq, plant_t=t)))
        assert got.plant_time_ns == t
        assert got.send_time_ns == now[0]  # classic JointState carries no send time: receive time


@pytest.mark.parametrize("layout", LAYOUTS)
def test_seq_follows_counter_across_wrap_and_counts_loss(layout):
    tx, rx = CanCodec(layout), CanCodec(layout)
    seqs = [250, 251, 253, 255, 256, 257, 300]  # 252, 254 lost; 258..299 (42) lost > window: see below
    got = []
    for s in seqs[:-1]:
        got.append(decode_all(rx, tx.encode(state(s))).seq)
    assert got == seqs[:-1]
    assert rx.stats["lost"] == 2
    with pytest.raises(DecodeError) as e:  # jump of 43 > max_counter_gap 32
        decode_all(rx, tx.encode(state(300)))
    assert e.value.reason == "counter"


@pytest.mark.parametrize("layout", LAYOUTS)
def test_resync_after_consecutive_sets_outside_window(layout):
    tx, rx = CanCodec(layout, resync_after=3), CanCodec(layout, resync_after=3)
    decode_all(rx, tx.encode(state(10)))
    reasons = []
    for s in (100, 101, 102, 103):
        try:
            reasons.append(decode_all(rx, tx.encode(state(s))).seq)
        except DecodeError as exc:
            reasons.append(exc.reason)
    assert reasons == ["counter", "counter", 102, 103]
    assert rx.stats["resyncs"] == 1


@pytest.mark.parametrize("layout", LAYOUTS)
def test_duplicate_and_replay_rejected(layout):
    tx, rx = CanCodec(layout), CanCodec(layout)
    old = tx.encode(state(1))
    decode_all(rx, old)
    cur = tx.encode(state(2))
    decode_all(rx, cur)
    with pytest.raises(DecodeError) as e:  # exact duplicate of the last message
        rx.decode(cur[0])
    assert e.value.reason == "counter"
    if layout == "fd":
        with pytest.raises(DecodeError) as e:  # replay of an older one (counter behind)
            rx.decode(old[0])
        assert e.value.reason == "counter"
    assert decode_all(rx, tx.encode(state(3))).seq == 3  # the stream goes on


def test_classic_incoherent_set_rejected_and_reported():
    tx, side = CanCodec("classic"), []
    rx = CanCodec("classic", on_reject=lambda reason, detail: side.append(reason))
    decode_all(rx, tx.encode(state(1)))
    a, b = tx.encode(state(2)), tx.encode(state(3))
    assert rx.decode(a[0]) is None and rx.decode(a[1]) is None  # a[2] lost
    with pytest.raises(DecodeError) as e:  # the same frame twice within one set
        rx.decode(b[0]) or rx.decode(b[0])
    assert e.value.reason == "counter"
    assert rx.decode(b[1]) is None
    got = rx.decode(b[2])
    assert got.seq == 3 and side == ["counter", "counter"]  # set 2's two frames, discarded when set 3 completed
    assert rx.stats["incomplete_sets"] == 1 and rx.stats["lost"] == 1
    # a frame mixing two samples cannot produce a message: q of seq 4 with qdot/force of seq 5
    c, d = tx.encode(state(4, q=(0.1, 0.1))), tx.encode(state(5, q=(0.2, 0.2)))
    assert rx.decode(c[0]) is None and rx.decode(d[1]) is None and rx.decode(d[2]) is None
    assert rx.decode(d[0]).q == pytest.approx((0.2, 0.2))


@pytest.mark.parametrize("layout", LAYOUTS)
def test_unknown_id_dlc_and_range(layout):
    tx, rx = CanCodec(layout), CanCodec(layout)
    good = tx.encode(state(1))[0]
    cases = {
        "unknown_id": std_frame(0x555, good.data, good.is_fd),
        "dlc": std_frame(good.arbitration_id, bytes(good.data)[:-1], good.is_fd),
    }
    ext = can.Message(arbitration_id=good.arbitration_id, data=bytes(good.data), is_extended_id=True)
    for reason, frame in [*cases.items(), ("unknown_id", ext)]:
        with pytest.raises(DecodeError) as e:
            rx.decode(frame)
        assert e.value.reason == reason
    # a force of 3 kN is representable in the 20-bit field but outside the DBC range [-2000|2000]
    db = load_dbc()
    name = "JointStateForce" if layout == "classic" else "JointStateFD"
    msg = db.get_message_by_name(name)
    values = {s.name: 0 for s in msg.signals}
    values.update(Counter=2, Fx=3000.0)
    bad = std_frame(msg.frame_id, msg.encode(values, strict=False), msg.is_fd)
    with pytest.raises(DecodeError) as e:
        rx.decode(bad)
    assert e.value.reason == "range"
    # a heartbeat on the plant's id claiming the controller role is out of its DBC range too
    hb = db.get_message_by_name("HeartbeatPlant" if layout == "classic" else "HeartbeatPlantFD")
    values = {s.name: 0 for s in hb.signals}
    values.update(Role=ROLE_CONTROLLER, SuccessRate=1.0)
    with pytest.raises(DecodeError) as e:
        rx.decode(std_frame(hb.frame_id, hb.encode(values, strict=False), hb.is_fd))
    assert e.value.reason == "range"


@pytest.mark.parametrize("layout", LAYOUTS)
def test_encode_refuses_nan_and_out_of_range(layout):
    tx = CanCodec(layout)
    with pytest.raises(CanEncodeError) as e:
        tx.encode(TorqueCommand(1, 1, 0, 0, 0, (math.nan, 0.0)))
    assert e.value.reason == "nonfinite"
    with pytest.raises(CanEncodeError) as e:
        tx.encode(TorqueCommand(1, 1, 0, 0, 0, (2500.0, 0.0)))
    assert e.value.reason == "range"
    with pytest.raises(CanEncodeError) as e:
        tx.encode(state(1, force=(2100.0, 0.0)))
    assert e.value.reason == "range"
    with pytest.raises(CanEncodeError):
        tx.encode(TorqueCommand(1, 1, 0, 0, 0, (0.0, 0.0), flags=1 << 7))
    # statistics saturate instead of failing: a heartbeat is never lost to a big count
    frames = tx.encode(Heartbeat(1, 5, 0, ROLE_CONTROLLER, 0, cycles=2**70, misses=2**40))
    assert decode_all(CanCodec(layout), frames).cycles > 0


@pytest.mark.parametrize("layout", LAYOUTS)
def test_restart_heartbeat_resets_the_peer_streams(layout):
    tx, rx = CanCodec(layout), CanCodec(layout)
    for s in (0, 1):
        decode_all(rx, tx.encode(Heartbeat(7, s, 0, ROLE_PLANT, 1)))
    decode_all(rx, tx.encode(state(200)))
    # the plant restarts: seq 0 again, far outside the counter window of the old stream
    tx2 = CanCodec(layout)
    assert decode_all(rx, tx2.encode(Heartbeat(8, 0, 0, ROLE_PLANT, 1))).seq == 0
    got = decode_all(rx, tx2.encode(state(1)))
    assert got.seq == 1 and got.sender_id == 8
    assert rx.stats["restarts"] == 2


def test_counter_is_seq_mod_256():
    tx = CanCodec("fd")
    for seq in (0, 255, 256, 1000):
        assert tx.encode(state(seq))[0].data[0] == seq % COUNTER_MOD
