import logging
import math
import struct
import threading
import time
import zlib

import pytest

from protocol import codec
from protocol.faults import FaultConfig
from protocol.messages import (
    PROTOCOL_VERSION,
    ROLE_CONTROLLER,
    ROLE_PLANT,
    Heartbeat,
    JointState,
    TorqueCommand,
)
from protocol.transport import InboundFilter, InboundFilterConfig, Transport

CTRL_ID = 20
PLANT_ID = 10


def cmd(seq, sender=CTRL_ID, tau=(1.0, -1.0)):
    return TorqueCommand(sender, seq, seq, 0, 0, tau)


def hb(seq, sender=CTRL_ID, role=ROLE_CONTROLLER):
    return Heartbeat(sender, seq, 0, role, 0)


def state(seq, sender=PLANT_ID):
    return JointState(sender, seq, 0, 0, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))


class FakeClock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


# ---------------------------------------------------------------- InboundFilter alone


def test_pairs_on_first_heartbeat_and_rejects_before():
    f = InboundFilter("plant")
    assert f.check(cmd(1)) == "sender"  # nobody paired yet
    assert f.check(hb(0)) is None
    assert f.peer_id == CTRL_ID
    assert f.check(cmd(1)) is None
    assert f.rejects == {"sender": 1}
    assert f.accepted == 2


def test_second_controller_rejected():
    f = InboundFilter("plant")
    assert f.check(hb(0)) is None
    assert f.check(hb(0, sender=99)) == "sender"
    assert f.check(cmd(1, sender=99)) == "sender"
    assert f.check(cmd(1)) is None
    assert f.rejects == {"sender": 2}


def test_configured_peer_id_needs_no_heartbeat():
    f = InboundFilter("plant", InboundFilterConfig(peer_sender_id=CTRL_ID))
    assert f.check(cmd(1)) is None
    assert f.check(hb(3, sender=CTRL_ID + 1)) == "sender"  # a heartbeat does not re-pair
    assert f.peer_id == CTRL_ID


def test_wrong_message_type_or_role_for_this_side():
    plant = InboundFilter("plant")
    assert plant.check(state(1)) == "role"  # plant never receives JointState
    assert plant.check(hb(0, role=ROLE_PLANT)) == "role"  # a heartbeat claiming to be a plant
    ctrl = InboundFilter("controller")
    assert ctrl.check(cmd(1)) == "role"
    assert ctrl.check(hb(0, sender=PLANT_ID, role=ROLE_PLANT)) is None
    assert ctrl.check(state(1)) is None
    assert plant.rejects == {"role": 2} and ctrl.rejects == {"role": 1}


def test_stale_and_replayed_seq_per_type():
    f = InboundFilter("plant")
    f.check(hb(0))
    assert f.check(cmd(5)) is None
    assert f.check(cmd(5)) == "seq"  # duplicate / replay
    assert f.check(cmd(3)) == "seq"  # stale (reordered)
    assert f.check(cmd(6)) is None
    assert f.check(hb(1)) is None  # heartbeats have their own sequence
    assert f.check(hb(1)) == "seq"
    assert f.rejects == {"seq": 3}


def test_heartbeat_seq_zero_resets_after_peer_restart():
    f = InboundFilter("plant")
    f.check(hb(0))
    for s in range(1, 50):
        assert f.check(cmd(s)) is None
    assert f.check(cmd(1)) == "seq"
    assert f.check(hb(0)) is None  # restarted controller, same sender_id
    assert f.check(cmd(1)) is None
    assert f.rejects == {"seq": 1}


def test_out_of_range_and_nan_torque():
    f = InboundFilter("plant", InboundFilterConfig(tau_max_Nm=50.0))
    f.check(hb(0))
    assert f.check(cmd(1, tau=(50.0, -50.0))) is None  # the limit itself is allowed
    assert f.check(cmd(2, tau=(50.001, 0.0))) == "range"
    assert f.check(cmd(3, tau=(0.0, -1e9))) == "range"
    assert f.check(cmd(4, tau=(math.nan, 0.0))) == "range"
    # A rejected command does not advance the seq: seq 2 may still come (e.g. re-sent valid).
    assert f.check(cmd(2)) is None
    assert f.rejects == {"range": 3}


def test_rejection_logging_is_rate_limited(caplog):
    clock = FakeClock()
    f = InboundFilter("plant", clock=clock)
    with caplog.at_level(logging.WARNING, logger="protocol.transport"):
        for _ in range(500):
            f.check(cmd(1))  # "sender": not paired
        clock.t += 0.5
        f.check(cmd(1))
        clock.t += 0.6  # 1.1 s after the first line
        f.check(cmd(1))
        f.reject("crc")
    lines = [r.getMessage() for r in caplog.records]
    sender_lines = [m for m in lines if "(sender)" in m]
    assert len(sender_lines) == 2
    assert "rejected 1 " in sender_lines[0]
    assert "rejected 501 " in sender_lines[1] and "502 in total" in sender_lines[1]
    assert len([m for m in lines if "(crc)" in m]) == 1
    assert f.rejects == {"sender": 502, "crc": 1}


def test_filter_never_raises_on_junk():
    f = InboundFilter("controller")
    for junk in (None, 3, "x", object(), b"\0" * 10):
        assert f.check(junk) == "role"


def test_bad_role_name():
    with pytest.raises(ValueError):
        InboundFilter("robot")


# ---------------------------------------------------------------- Transport base over an in-memory link


class MemoryTransport(Transport):
    """Byte-level in-process backend: _write hands the bytes to the peer's receive path."""

    def __init__(self, role, **kw):
        super().__init__(role, **kw)
        self.peer: MemoryTransport | None = None
        self.wire: list[bytes] = []

    def _encode(self, msg):
        return codec.encode(msg)

    def _decode(self, item):
        return codec.decode(item)

    def _write(self, item):
        self.wire.append(item)
        if self.peer is not None:
            self.peer._deliver(item)

    def _close_backend(self):
        self.peer = None


def pair(**plant_kw):
    plant = MemoryTransport("plant", **plant_kw)
    ctrl = MemoryTransport("controller")
    plant.peer, ctrl.peer = ctrl, plant
    return plant, ctrl


def reseal(data: bytes) -> bytes:
    body = data[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


def test_transport_counts_every_bad_kind():
    plant, ctrl = pair(filter_config=InboundFilterConfig(tau_max_Nm=100.0))
    ctrl.send(hb(0))
    ctrl.send(cmd(1))
    good = codec.encode(cmd(2))
    bad_version = bytearray(good)
    bad_version[2] = PROTOCOL_VERSION + 1
    corrupted = bytearray(good)
    corrupted[25] ^= 0xFF
    for item in (
        reseal(bytes(bad_version)),  # version
        good[:12],  # length (shorter than header + CRC)
        bytes(corrupted),  # crc
        codec.encode(cmd(2, tau=(math.inf, 0.0))),  # nonfinite
        codec.encode(cmd(2, tau=(150.0, 0.0))),  # range
        codec.encode(cmd(1)),  # seq (replay)
        codec.encode(cmd(3, sender=CTRL_ID + 1)),  # sender (second controller)
        codec.encode(state(1)),  # role
    ):
        plant._deliver(item)
    ctrl.send(cmd(2))
    got = []
    while (m := plant.recv(0)) is not None:
        got.append((type(m).__name__, m.seq))
    assert got == [("Heartbeat", 0), ("TorqueCommand", 1), ("TorqueCommand", 2)]
    assert plant.rejects == {
        "version": 1, "length": 1, "crc": 1, "nonfinite": 1, "range": 1, "seq": 1, "sender": 1, "role": 1,
    }  # fmt: skip
    assert plant.received == 3 and ctrl.sent == 3


def test_recv_timeout_poll_and_blocking_wakeup():
    plant, ctrl = pair()
    assert plant.recv(0) is None
    t0 = time.monotonic()
    assert plant.recv(0.05) is None
    assert time.monotonic() - t0 >= 0.04
    timer = threading.Timer(0.05, lambda: ctrl.send(hb(0)))
    timer.start()
    msg = plant.recv(5.0)
    timer.join()
    assert isinstance(msg, Heartbeat)


def test_queue_overflow_drops_oldest_and_counts():
    plant, ctrl = pair(filter_config=InboundFilterConfig(rx_queue_len=4))
    ctrl.send(hb(0))
    for s in range(1, 10):
        ctrl.send(cmd(s))
    seqs = [m.seq for m in iter(lambda: plant.recv(0), None)]
    assert seqs == [6, 7, 8, 9]
    assert plant.rejects == {"overflow": 6}
    assert plant.received == 10


def test_send_after_close_raises():
    _, ctrl = pair()
    ctrl.close()
    with pytest.raises(RuntimeError):
        ctrl.send(hb(0))


def test_faults_off_costs_nothing_and_faults_on_are_applied():
    plant, ctrl = pair(faults=FaultConfig())
    assert plant.fault_stats is None  # all-zero config: no injector at all
    clock = FakeClock()
    plant, ctrl = pair(faults=FaultConfig(drop_pct=50.0, seed=3), clock=clock)
    for s in range(1, 201):
        plant.send(state(s))
    stats = plant.fault_stats
    assert stats["submitted"] == 200 and stats["dropped"] + stats["written"] == 200
    assert len(plant.wire) == stats["written"]
    assert 70 <= stats["dropped"] <= 130
    plant.close()


def test_delayed_items_are_written_by_the_pump():
    plant, ctrl = pair(faults=FaultConfig(delay_s=0.03))
    t0 = time.monotonic()
    plant.send(hb(0, sender=PLANT_ID, role=ROLE_PLANT))
    assert ctrl.recv(0) is None and plant.wire == []  # held back, not lost
    msg = ctrl.recv(2.0)
    elapsed = time.monotonic() - t0
    plant.close()
    assert isinstance(msg, Heartbeat)
    assert elapsed >= 0.025
    assert plant.fault_stats["delayed"] == 1 and len(plant.wire) == 1


def test_send_state_with_faults_goes_through_the_injector():
    """With fault injection on, send_state is send(JointState): the injector sees (and here drops) every state;
    without faults the same states arrive, equal to the messages send() would have carried."""
    from protocol.loopback import loopback_pair

    fields = (1, 5, 1000, 2000, 0.1, 0.2, 0.3, 0.4, 5.0, -3.0, 0, 2)
    msg = JointState(*fields[:4], fields[4:6], fields[6:8], fields[8:10], *fields[10:])
    plant, ctrl = loopback_pair(plant_faults=FaultConfig(drop_pct=100.0, seed=1),
                                controller_filter=InboundFilterConfig(peer_sender_id=1))
    plant.send_state(*fields)
    assert plant.fault_stats["dropped"] == 1 and ctrl.recv(0.0) is None
    plant, ctrl = loopback_pair(controller_filter=InboundFilterConfig(peer_sender_id=1))
    plant.send_state(*fields)
    assert ctrl.recv(0.0) == msg and plant.sent == 1


def test_send_command_is_send_of_the_torque_command():
    """send_command: the controller's command from its fields arrives as the TorqueCommand send() would carry;
    with faults on it goes through the injector."""
    from protocol.loopback import loopback_pair

    fields = (2, 9, 5, 2000, 3000, 1.5, -2.5, 0.001, 1)
    msg = TorqueCommand(*fields[:5], fields[5:7], *fields[7:])
    plant, ctrl = loopback_pair(plant_filter=InboundFilterConfig(peer_sender_id=2),
                                controller_faults=FaultConfig(drop_pct=100.0, seed=1))
    ctrl.send_command(*fields)
    assert ctrl.fault_stats["dropped"] == 1
    plant, ctrl = loopback_pair(plant_filter=InboundFilterConfig(peer_sender_id=2))
    plant.filter.answers_state = lambda seq: True
    ctrl.send_command(*fields)
    assert plant.recv(0.0) == msg and ctrl.sent == 1


def test_send_state_and_send_command_on_a_closed_transport_raise_as_send():
    """A closed transport refuses the live nodes' per-cycle sends as send() does (RuntimeError), writes nothing and
    counts nothing, on the backends whose fast path encodes the fields directly (loopback here, Zenoh)."""
    from protocol.loopback import loopback_pair

    plant, ctrl = loopback_pair(plant_filter=InboundFilterConfig(peer_sender_id=2),
                                controller_filter=InboundFilterConfig(peer_sender_id=1))
    plant.close()
    ctrl.close()
    written = []
    plant._write = ctrl._write = written.append
    with pytest.raises(RuntimeError):
        plant.send_state(1, 5, 1000, 2000, 0.1, 0.2, 0.3, 0.4, 5.0, -3.0, 0, 2)
    with pytest.raises(RuntimeError):
        ctrl.send_command(2, 9, 5, 2000, 3000, 1.5, -2.5, 0.001, 1)
    assert written == [] and plant.sent == ctrl.sent == 0
