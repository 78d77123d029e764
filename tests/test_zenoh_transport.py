"""Zenoh transport on loopback: sessions in this process, free ports, scouting off."""

import json
import threading
import time
from pathlib import Path

import pytest
import zenoh
from conftest import free_port
from pydantic import ValidationError

from protocol.faults import FaultConfig
from protocol.keys import rig_keys
from protocol.messages import ROLE_CONTROLLER, ROLE_PLANT, Heartbeat, JointState, TorqueCommand
from protocol.transport import InboundFilterConfig
from protocol.zenoh_transport import ZenohConfig, ZenohTransport

REPO = Path(__file__).resolve().parents[1]
PLANT_ID, CTRL_ID, ROGUE_ID = 1, 2, 3




def recv_all(t, timeout_s=1.0, want=None):
    """Collect inbound messages until `want` of them arrived or nothing came for timeout_s."""
    out = []
    while want is None or len(out) < want:
        m = t.recv(timeout_s)
        if m is None:
            break
        out.append(m)
    return out


def wait_until(pred, timeout_s=3.0, drain=None):
    """pred() true within timeout_s; drain: a transport whose queue is emptied meanwhile (rx='pull' decodes,
    filters and counts a sample only when recv() takes it)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        while drain is not None and drain.recv(0.0) is not None:
            pass
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.fixture
def endpoint():
    return f"tcp/127.0.0.1:{free_port()}"


def open_pair(endpoint, closing, plant_cfg=None, ctrl_cfg=None, **plant_kw):
    plant = ZenohTransport("plant", plant_cfg or ZenohConfig(listen_endpoints=[endpoint]), **plant_kw)
    closing(plant)
    ctrl = ZenohTransport("controller", ctrl_cfg or ZenohConfig(connect_endpoints=[endpoint]))
    closing(ctrl)
    assert ctrl.wait_for_peer(5.0) and plant.wait_for_peer(5.0)
    return plant, ctrl


def open_rogue(endpoint, closing):
    """A second controller (sender ROGUE_ID) on the pair's endpoint, its heartbeat sent: the plant paired with
    CTRL_ID must reject everything it sends."""
    rogue = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint]))
    closing(rogue)
    assert rogue.wait_for_peer(5.0)
    rogue.send(Heartbeat(ROGUE_ID, 0, 0, ROLE_CONTROLLER, 1))
    return rogue


def handshake(plant, ctrl, ctrl_id=CTRL_ID):
    ctrl.send(Heartbeat(ctrl_id, 0, time.monotonic_ns(), ROLE_CONTROLLER, 1))
    plant.send(Heartbeat(PLANT_ID, 0, time.monotonic_ns(), ROLE_PLANT, 1))
    assert isinstance(plant.recv(3.0), Heartbeat)
    assert isinstance(ctrl.recv(3.0), Heartbeat)


def test_state_and_command_exchange(endpoint, closing):
    plant, ctrl = open_pair(endpoint, closing)
    handshake(plant, ctrl)
    for seq in range(1, 21):
        sent = JointState(PLANT_ID, seq, seq * 1000, time.monotonic_ns(), (0.1 * seq, -0.2), (0.0, 1.0), (5.0, -3.0))
        plant.send(sent)
        got = ctrl.recv(3.0)
        assert got == sent
        ctrl.send(TorqueCommand(CTRL_ID, seq, got.seq, got.send_time_ns, time.monotonic_ns(), (1.5, -seq * 0.5)))
        cmd = plant.recv(3.0)
        assert isinstance(cmd, TorqueCommand)
        assert cmd.state_seq == seq and cmd.state_send_time_ns == sent.send_time_ns and cmd.tau[1] == -seq * 0.5
    assert plant.sent == 21 and ctrl.received == 21
    assert ctrl.sent == 21 and plant.received == 21
    assert plant.rejects == {} and ctrl.rejects == {}
    assert ctrl.peer_id == PLANT_ID and plant.peer_id == CTRL_ID


def test_pull_receive_path_exchanges_filters_and_times_out(endpoint, closing):
    """transport.zenoh.rx = pull: the control key in a ring that recv() blocks in (caller's thread), heartbeats
    by callback. The same messages come out, a rogue sender is rejected and counted when its samples are
    taken, recv() returns at its timeout (a local wake sample) and at once when a heartbeat comes."""
    plant, ctrl = open_pair(endpoint, closing, plant_cfg=ZenohConfig(listen_endpoints=[endpoint], rx="pull"),
                            ctrl_cfg=ZenohConfig(connect_endpoints=[endpoint], rx="pull"))
    assert plant._pull is not None and ctrl._pull is not None
    handshake(plant, ctrl)
    for seq in range(1, 21):
        sent = JointState(PLANT_ID, seq, seq * 1000, time.monotonic_ns(), (0.1 * seq, -0.2), (0.0, 1.0), (5.0, -3.0))
        plant.send(sent)
        assert ctrl.recv(3.0) == sent
        ctrl.send(TorqueCommand(CTRL_ID, seq, seq, sent.send_time_ns, time.monotonic_ns(), (1.5, -seq * 0.5)))
        cmd = plant.recv(3.0)
        assert isinstance(cmd, TorqueCommand) and cmd.state_seq == seq
    assert plant.received == ctrl.received == 21 and plant.rejects == ctrl.rejects == {}
    rogue = open_rogue(endpoint, closing)
    for seq in range(1, 4):
        rogue.send(TorqueCommand(ROGUE_ID, seq, 0, 0, 0, (9.0, 9.0)))
    time.sleep(0.3)
    assert plant.recv(0.0) is None  # all rogue: taken, rejected, nothing returned
    assert plant.rejects == {"sender": 4}
    for timeout_s in (0.2, 0.05):
        t0 = time.monotonic()
        assert plant.recv(timeout_s) is None
        assert timeout_s - 0.01 <= time.monotonic() - t0 < timeout_s + 0.3
    threading.Timer(0.1, lambda: ctrl.send(Heartbeat(CTRL_ID, 1, 0, ROLE_CONTROLLER, 1))).start()
    t0 = time.monotonic()
    assert isinstance(plant.recv(5.0), Heartbeat)  # woken by the heartbeat, not by the 5 s deadline
    assert time.monotonic() - t0 < 1.0
    # an earlier call's deadline firing later does not end a later call early
    assert plant.recv(0.05) is None
    t0 = time.monotonic()
    assert plant.recv(0.3) is None
    assert time.monotonic() - t0 >= 0.29


def test_pull_warm_recv_keeps_the_order_and_drops_nothing(endpoint, closing):
    """warm_recv (the live plant's warm-up in the timer's spin) runs recv(0.0) once: the message it takes is the
    next recv()'s, returned first, the rest after it in their order; an empty ring holds nothing."""
    plant, ctrl = open_pair(endpoint, closing, plant_cfg=ZenohConfig(listen_endpoints=[endpoint], rx="pull"))
    handshake(plant, ctrl)
    time.sleep(0.1)
    assert plant.recv(0.0) is None  # the heartbeat's wake sample taken (and skipped): the ring is empty
    plant.warm_recv()
    assert plant._held is None and plant.recv(0.0) is None
    received = plant.received
    for seq in range(1, 4):
        ctrl.send(TorqueCommand(CTRL_ID, seq, seq, 0, time.monotonic_ns(), (1.5, -seq * 0.5)))
    assert wait_until(lambda: (plant.warm_recv(), plant._held)[1] is not None)  # no fixed sleep: a loaded host
    plant.warm_recv()  # one message held at most
    assert plant._held.state_seq == 1 and plant.received == received + 1
    got = [plant.recv(3.0) for _ in range(3)]
    assert [m.state_seq for m in got] == [1, 2, 3]
    assert plant.recv(0.0) is None and plant.received == received + 3 and plant.rejects == {}


def test_second_controller_rejected_and_counted(endpoint, closing):
    plant, ctrl = open_pair(endpoint, closing)
    handshake(plant, ctrl)
    rogue = open_rogue(endpoint, closing)
    for seq in range(1, 6):
        rogue.send(TorqueCommand(ROGUE_ID, seq, 0, 0, 0, (9.0, 9.0)))
        ctrl.send(TorqueCommand(CTRL_ID, seq, 0, 0, 0, (1.0, 1.0)))
    got = recv_all(plant, timeout_s=0.5, want=5)
    assert [(m.sender_id, m.seq) for m in got] == [(CTRL_ID, s) for s in range(1, 6)]
    assert wait_until(lambda: plant.rejects.get("sender") == 6, drain=plant)  # 1 heartbeat + 5 commands
    assert set(plant.rejects) == {"sender"}


def test_configured_peer_id_and_range_check(endpoint, closing):
    plant, ctrl = open_pair(
        endpoint, closing, filter_config=InboundFilterConfig(peer_sender_id=CTRL_ID, tau_max_Nm=10.0)
    )
    ctrl.send(TorqueCommand(CTRL_ID, 1, 0, 0, 0, (11.0, 0.0)))  # no heartbeat needed: peer configured
    ctrl.send(TorqueCommand(CTRL_ID, 2, 0, 0, 0, (10.0, -10.0)))
    (cmd,) = recv_all(plant, timeout_s=0.5, want=1)
    assert cmd.seq == 2
    assert plant.rejects == {"range": 1}


def test_corruption_on_the_wire_counted_as_crc(endpoint, closing):
    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint]))
    closing(plant)
    ctrl = ZenohTransport(
        "controller", ZenohConfig(connect_endpoints=[endpoint]), faults=FaultConfig(corrupt_pct=50.0, seed=1)
    )
    closing(ctrl)
    assert ctrl.wait_for_peer(5.0)
    ctrl.send(Heartbeat(CTRL_ID, 0, 0, ROLE_CONTROLLER, 1))  # may itself be corrupted
    for seq in range(1, 101):
        ctrl.send(TorqueCommand(CTRL_ID, seq, 0, 0, 0, (1.0, 1.0)))
        # one command a control period, as the controller sends them: the command publisher drops on
        # congestion (a late command is worthless), so a burst of 100 with no pause can lose some on a busy host
        time.sleep(0.001)
    corrupted = ctrl.fault_stats["corrupted"]
    assert 30 <= corrupted <= 70
    wait_until(lambda: sum(plant.rejects.values()) + plant.received == 101, timeout_s=10.0, drain=plant)
    # every frame that arrived is either taken or rejected and counted; the command publisher drops on congestion
    # (CongestionControl.DROP), which a starved host can still hit with 1 ms between sends: a few may not arrive
    lost = 101 - (sum(plant.rejects.values()) + plant.received)
    assert 0 <= lost <= 5, (lost, plant.rejects, plant.received)
    # A flipped byte almost always breaks the CRC; a flip in the CRC trailer breaks it too.
    assert plant.rejects.get("crc", 0) + plant.rejects.get("sender", 0) >= corrupted - lost
    assert plant.rejects.get("crc", 0) >= corrupted - 1 - lost


def test_wait_for_peer_times_out_and_rigs_are_isolated(endpoint, closing):
    plant = ZenohTransport("plant", ZenohConfig(rig="rigA", listen_endpoints=[endpoint]))
    closing(plant)
    t0 = time.monotonic()
    assert not plant.wait_for_peer(0.2)
    assert time.monotonic() - t0 >= 0.15
    other = ZenohTransport("controller", ZenohConfig(rig="rigB", connect_endpoints=[endpoint]))
    closing(other)
    assert not other.wait_for_peer(0.5)  # connected, but to another rig's keys
    other.send(TorqueCommand(CTRL_ID, 1, 0, 0, 0, (1.0, 1.0)))
    assert plant.recv(0.3) is None
    same = ZenohTransport("controller", ZenohConfig(rig="rigA", connect_endpoints=[endpoint]))
    closing(same)
    assert same.wait_for_peer(5.0) and plant.wait_for_peer(5.0)


def test_connect_to_nothing_fails_fast():
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError):
        ZenohTransport(
            "controller",
            ZenohConfig(connect_endpoints=[f"tcp/127.0.0.1:{free_port()}"], connect_timeout_s=0.3),
        )
    assert time.monotonic() - t0 < 5.0


def test_session_config_scouting_always_off():
    cfg = ZenohConfig(json5_overrides={"transport/unicast/max_sessions": 4}).to_zenoh_config("plant")
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("transport/unicast/max_sessions")) == 4
    ctrl = ZenohConfig().to_zenoh_config("controller")
    assert json.loads(ctrl.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(ctrl.get_json("listen/endpoints")) == []
    with pytest.raises(ValidationError):
        ZenohConfig(json5_overrides={"scouting/multicast/enabled": True})
    with pytest.raises(ValidationError):
        ZenohConfig(rig="a/*")
    with pytest.raises(ValidationError):
        ZenohConfig(connect_endpoints=["127.0.0.1:7447"])
    for name in ("plant", "controller", "plant-tls", "plant-acl", "controller-acl"):
        path = REPO / "configs" / "zenoh" / f"{name}.json5"
        cfg = ZenohConfig(base_config_path=str(path)).to_zenoh_config("plant")
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


def test_keys():
    k = rig_keys("lab2/grind", "rig7")
    assert (k.state, k.command) == ("lab2/grind/rig7/state", "lab2/grind/rig7/command")
    assert k.heartbeat("plant") == "lab2/grind/rig7/heartbeat/plant"
    assert k.heartbeat("controller") == "lab2/grind/rig7/heartbeat/controller"
    for bad in (("", "r"), ("a/", "r"), ("a", "r/x"), ("a/**", "r"), ("a", "$r")):
        with pytest.raises(ValueError):
            rig_keys(*bad)


# ------------------------------------------------- access control (configs/zenoh/plant-acl.json5)


def acl_pair(tmp_path, endpoint, closing, acl: bool):
    creds = tmp_path / "creds.txt"
    creds.write_text("controller:pw-c\nobserver:pw-o\n")
    plant_cfg = ZenohConfig(
        base_config_path=str(REPO / "configs" / "zenoh" / ("plant-acl.json5" if acl else "plant.json5")),
        listen_endpoints=[endpoint],
        json5_overrides={"transport/auth/usrpwd": {"user": "plant", "password": "pw-p", "dictionary_file": str(creds)}},
    )
    plant = ZenohTransport("plant", plant_cfg)
    closing(plant)

    def controller(user, password):
        t = ZenohTransport(
            "controller",
            ZenohConfig(
                connect_endpoints=[endpoint],
                json5_overrides={"transport/auth/usrpwd": {"user": user, "password": password}},
            ),
        )
        closing(t)
        assert t.wait_for_peer(5.0)  # subscribing is allowed for everyone
        return t

    return plant, controller("controller", "pw-c"), controller("observer", "pw-o")


@pytest.mark.parametrize("acl", [True, False])
def test_acl_denies_second_publisher(tmp_path, endpoint, closing, acl):
    """With the ACL, the observer's puts on the command key never reach the plant, even when it forges
    the controller's sender_id (which the InboundFilter alone could not tell apart). Without the ACL
    (control case) the same forged commands do get through."""
    plant, ctrl, observer = acl_pair(tmp_path, endpoint, closing, acl)
    ctrl.send(Heartbeat(CTRL_ID, 0, 0, ROLE_CONTROLLER, 1))
    assert isinstance(plant.recv(3.0), Heartbeat)
    for seq in range(1, 6):
        ctrl.send(TorqueCommand(CTRL_ID, seq, 0, 0, 0, (1.0, 1.0)))
        observer.send(TorqueCommand(CTRL_ID, 1000 + seq, 0, 0, 0, (9.0, 9.0)))  # forged
    got = recv_all(plant, timeout_s=0.5)
    genuine = [m.seq for m in got if m.seq < 1000]
    forged = [m.seq for m in got if m.seq >= 1000]
    if acl:
        assert genuine == [1, 2, 3, 4, 5]
        assert forged == []
    else:
        assert forged  # the forged stream interleaves; seq filtering keeps only increasing ones
    # The plant's state still reaches the observer (observing is allowed).
    plant.send(Heartbeat(PLANT_ID, 0, 0, ROLE_PLANT, 1))
    assert isinstance(observer.recv(3.0), Heartbeat)


def test_pull_waker_goes_idle_when_told_after_its_call_returned_early():
    """A recv() answered before its deadline, then idle() (the plant's loop about to sleep): the waker thread
    stops sleeping towards that deadline at once (it does not wake there: for the live plant that is the next
    cycle's start) and fires nothing."""
    import time

    from protocol.zenoh_transport import _Waker

    fired = []
    w = _Waker(fired.append)
    try:
        gen = w.arm(time.monotonic() + 0.3)
        t0 = time.monotonic()
        while w._sleep_until is None and time.monotonic() - t0 < 2.0:  # the thread took the deadline
            time.sleep(0.001)
        assert w._sleep_until is not None
        w.disarm(gen)
        time.sleep(0.05)
        assert w._sleep_until is not None  # disarmed only: still asleep towards the deadline
        w.idle()
        t0 = time.monotonic()
        while w._sleep_until is not None and time.monotonic() - t0 < 2.0:
            time.sleep(0.001)
        assert w._sleep_until is None and time.monotonic() - t0 < 0.25  # idle well before the deadline
        time.sleep(0.4)
        assert fired == []
        gen = w.arm(time.monotonic() + 0.05)  # a call that times out still fires, once, with its generation
        time.sleep(0.3)
        assert fired == [gen]
    finally:
        w.close()


def test_send_state_is_send_of_the_joint_state(endpoint, closing):
    """Transport.send_state (the plant's per-cycle send, no JointState built) puts on the wire exactly what
    send(JointState(...)) puts there, under the session key, and the controller receives that message."""
    from protocol import codec
    from protocol.security import Authenticator

    auth = Authenticator(bytes(range(32)))
    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint]), auth=auth)
    closing(plant)
    ctrl = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint]), auth=auth)
    closing(ctrl)
    assert ctrl.wait_for_peer(5.0) and plant.wait_for_peer(5.0)
    plant.send_state(PLANT_ID, 1, 0, 1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)
    assert plant.unsent_no_session == 1 and plant.sent == 0  # no session key yet: nothing goes out
    nonces = (0x1234, 0x5678)
    plant.adopt_session(*nonces), ctrl.adopt_session(*nonces)
    handshake(plant, ctrl)
    written = []
    write = plant._write_control  # the publisher's put itself (no Python frame on the way)
    assert write == plant._control_pub.put
    plant._write_control = lambda payload: (written.append(payload), write(payload))
    for seq in range(1, 11):
        fields = (PLANT_ID, seq, seq * 1000, time.monotonic_ns(), 0.1 * seq, -0.2, 0.0, 1.0, 5.0, -3.0, 4, 1)
        plant.send_state(*fields)
        got = ctrl.recv(3.0)
        assert got == JointState(*fields[:4], fields[4:6], fields[6:8], fields[8:10], *fields[10:])
        assert written[-1] == codec.encode(got, plant.session_auth)
    assert plant.sent == 11 and ctrl.rejects == {}


def test_pull_warm_recv_drops_what_it_held_at_a_session_change(endpoint, closing):
    """A command warm_recv took under one session key is not handed on after the key changes or is dropped
    (a serving plant's end_session between two controllers, a re-key): refused and counted as "session"; the
    next command under the new key comes through."""
    from protocol.security import Authenticator

    auth = Authenticator(bytes(range(32)))
    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], rx="pull"), auth=auth)
    closing(plant)
    ctrl = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint]), auth=auth)
    closing(ctrl)
    assert ctrl.wait_for_peer(5.0) and plant.wait_for_peer(5.0)
    plant.adopt_session(0x1234, 0x5678), ctrl.adopt_session(0x1234, 0x5678)
    handshake(plant, ctrl)
    time.sleep(0.1)
    while plant.recv(0.0) is not None:
        pass
    ctrl.send(TorqueCommand(CTRL_ID, 1, 1, 0, time.monotonic_ns(), (1.5, -0.5)))
    assert wait_until(lambda: (plant.warm_recv(), plant._held)[1] is not None)
    assert plant._held.state_seq == 1
    plant.end_session()
    assert plant.recv(0.0) is None and plant._held is None and plant.rejects.get("session") == 1
    # under a new key: a held command is dropped at the change, the next one received
    plant.adopt_session(0x9abc, 0xdef0), ctrl.adopt_session(0x9abc, 0xdef0)
    handshake(plant, ctrl)
    ctrl.send(TorqueCommand(CTRL_ID, 2, 2, 0, time.monotonic_ns(), (1.5, -0.5)))
    assert wait_until(lambda: (plant.warm_recv(), plant._held)[1] is not None)
    plant.adopt_session(0x1111, 0x2222)
    assert plant.recv(0.0) is None and plant.rejects.get("session") == 2


def test_pull_heartbeat_wakes_a_blocked_recv_only_when_its_deadline_is_far(endpoint, closing):
    """rx='pull': a heartbeat's callback queues it and puts the wake sample only when the recv() blocked in the
    ring has more than transport.zenoh.heartbeat_wake_slack_ms left (or no deadline, or none is blocked); a call
    near its deadline returns by itself. Then, live: a recv() blocked for long is woken by a heartbeat at once,
    and short recv()s lose none of them, in order."""
    from protocol import codec
    from protocol import zenoh_transport as zt

    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], heartbeat_wake_slack_ms=2.0))
    closing(plant)
    ctrl = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint]))
    closing(ctrl)
    assert ctrl.wait_for_peer(5.0) and plant.wait_for_peer(5.0)

    class Sample:  # what the callback reads of a zenoh.Sample
        class payload:
            to_bytes = staticmethod(lambda: b"hb")

    wakes, items = [], []
    real_wake, real_deliver = plant._wake, plant._deliver
    plant._wake, plant._deliver = wakes.append, items.append
    try:
        for until, woken in ((time.monotonic() + 0.5 * plant._hb_wake_slack_s, False),
                             (time.monotonic() + 0.5, True), (zt._FOREVER, True)):
            plant._blocked_until = until
            wakes.clear()
            plant._on_heartbeat(Sample)
            assert wakes == ([-1] if woken else []), until
        # decoded, filtered and queued in every case, as the heartbeat key's types
        assert items == [((codec.MSG_HEARTBEAT, codec.MSG_HELLO), b"hb")] * 3
    finally:
        plant._wake, plant._deliver = real_wake, real_deliver
        plant._blocked_until = zt._FOREVER

    got = []
    t = threading.Thread(target=lambda: got.append((plant.recv(5.0), time.monotonic())))
    t.start()
    time.sleep(0.2)
    t_sent = time.monotonic()
    ctrl.send(Heartbeat(CTRL_ID, 0, 0, ROLE_CONTROLLER, 1))
    t.join(6.0)
    assert isinstance(got[0][0], Heartbeat) and got[0][1] - t_sent < 2.0  # woken, not at the 5 s deadline

    seqs = []
    stop = threading.Event()

    def short_recvs():  # the live plant's wait for the answer: deadlines well within the slack
        while not stop.is_set():
            m = plant.recv(0.001)
            if type(m) is Heartbeat:
                seqs.append(m.seq)

    t = threading.Thread(target=short_recvs)
    t.start()
    for seq in range(1, 21):
        ctrl.send(Heartbeat(CTRL_ID, seq, 0, ROLE_CONTROLLER, 1))
        time.sleep(0.01)
    assert wait_until(lambda: len(seqs) >= 20, 5.0)
    stop.set()
    t.join(5.0)
    assert seqs == list(range(1, 21))


def test_pull_heartbeat_wake_slack_zero_wakes_every_time(endpoint):
    """heartbeat_wake_slack_ms: 0 (the default) is the old path (every heartbeat wakes the blocked recv()); out of
    range is refused by the config."""
    from protocol import zenoh_transport as zt

    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], heartbeat_wake_slack_ms=0.0))
    try:
        wakes = []
        plant._wake, plant._deliver = wakes.append, lambda item: None
        plant._blocked_until = time.monotonic() + 0.0005
        plant._on_heartbeat(None)  # no payload: rejected as "length", and still no crash
        assert wakes == [] and plant.filter.rejects.get("length") == 1
        plant._blocked_until = time.monotonic() + 0.0005
        plant._on_heartbeat(type("S", (), {"payload": type("P", (), {"to_bytes": staticmethod(lambda: b"x")})}))
        assert wakes == [-1]
        plant._blocked_until = zt._FOREVER
    finally:
        plant.close()
    with pytest.raises(ValidationError, match="heartbeat_wake_slack_ms"):
        ZenohConfig(heartbeat_wake_slack_ms=11.0)


def test_pull_held_heartbeats_are_decoded_only_when_taken_in_order(endpoint, closing):
    """hold_heartbeats(True) (the live plant's timed loop): the heartbeat callback keeps the samples' bytes, decodes
    and wakes nothing; take_heartbeats() decodes, filters and queues them in the caller's thread, oldest first (a
    rogue sender's rejected and counted then); hold_heartbeats(False) takes what is held and the callback decodes
    and wakes again."""
    plant, ctrl = open_pair(endpoint, closing, plant_cfg=ZenohConfig(listen_endpoints=[endpoint], rx="pull"))
    handshake(plant, ctrl)
    rogue = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint]))
    closing(rogue)
    assert rogue.wait_for_peer(5.0)
    time.sleep(0.1)
    while plant.recv(0.0) is not None:
        pass
    samples0, received0 = plant.heartbeat_samples, plant.received
    plant.hold_heartbeats(True)
    for seq in range(1, 6):
        ctrl.send(Heartbeat(CTRL_ID, seq, 0, ROLE_CONTROLLER, 1))
    rogue.send(Heartbeat(ROGUE_ID, 1, 0, ROLE_CONTROLLER, 1))
    assert wait_until(lambda: plant.heartbeat_samples == samples0 + 6)
    # nothing decoded or queued yet: no recv() returns them, none is woken by them
    assert plant.received == received0 and plant.rejects == {} and len(plant._heartbeat_raw) == 6
    t0 = time.monotonic()
    assert plant.recv(0.2) is None and time.monotonic() - t0 >= 0.19
    threading.Timer(0.05, lambda: ctrl.send(Heartbeat(CTRL_ID, 6, 0, ROLE_CONTROLLER, 1))).start()
    t0 = time.monotonic()
    assert plant.recv(0.3) is None and time.monotonic() - t0 >= 0.29  # a held heartbeat wakes no recv()
    assert plant.take_heartbeats() == 7 and plant.heartbeats_taken == 7
    assert plant.rejects == {"sender": 1}  # the rogue's, counted when taken
    assert [m.seq for m in recv_all(plant, 0.05)] == [1, 2, 3, 4, 5, 6]
    assert plant.take_heartbeats() == 0
    # held again, then released: what is held comes out at once, later ones by callback (and wake a recv())
    ctrl.send(Heartbeat(CTRL_ID, 7, 0, ROLE_CONTROLLER, 1))
    assert wait_until(lambda: len(plant._heartbeat_raw) == 1)
    plant.hold_heartbeats(False)
    assert not plant._heartbeat_raw and [m.seq for m in recv_all(plant, 0.05)] == [7]
    threading.Timer(0.1, lambda: ctrl.send(Heartbeat(CTRL_ID, 8, 0, ROLE_CONTROLLER, 1))).start()
    t0 = time.monotonic()
    msg = plant.recv(5.0)
    assert isinstance(msg, Heartbeat) and msg.seq == 8 and time.monotonic() - t0 < 2.0
    assert plant.backend_metrics() == {"heartbeat_samples": plant.heartbeat_samples, "heartbeats_taken_in_loop": 8}
    # a sample kept just as the hold ended is taken by the next recv()
    plant._heartbeat_raw.append(codec_heartbeat(CTRL_ID, 9))
    assert plant.recv(0.0).seq == 9


def codec_heartbeat(sender_id: int, seq: int) -> bytes:
    from protocol import codec

    return codec.encode(Heartbeat(sender_id, seq, 0, ROLE_CONTROLLER, 1), None)


def test_pull_held_heartbeats_keep_the_handshake(endpoint, closing):
    """The session handshake's Hellos travel on the heartbeat key: held, the plant answers a controller's Hello only
    when it takes its heartbeats (in the live plant's loop thread), and the session is made as without the hold;
    heartbeats under the new key are then accepted."""
    from protocol.security import Authenticator

    auth = Authenticator(bytes(range(32)))
    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], rx="pull"), auth=auth)
    closing(plant)
    ctrl = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint], rx="pull"), auth=auth)
    closing(ctrl)
    assert ctrl.wait_for_peer(5.0) and plant.wait_for_peer(5.0)
    plant.hold_heartbeats(True)
    made = []
    t = threading.Thread(target=lambda: made.append(ctrl.establish_session(CTRL_ID, timeout_s=5.0)))
    t.start()
    assert wait_until(lambda: len(plant._heartbeat_raw) >= 2)
    assert plant.session_auth is None and ctrl.session_auth is None  # not answered while held
    assert wait_until(lambda: (plant.take_heartbeats(), ctrl.recv(0.0), ctrl.session_auth)[2] is not None, 5.0)
    t.join(6.0)
    assert made == [True] and plant.session_auth is not None
    assert plant.handshake.nonces == ctrl.handshake.nonces
    ctrl.send(Heartbeat(CTRL_ID, 1, 0, ROLE_CONTROLLER, 1))
    # what is held may still begin with a Hello the controller re-sent before the session was made: take and
    # receive until the heartbeat has come through (or the wait ends)
    got = []

    def heartbeat_came():
        plant.take_heartbeats()
        got.extend(m for m in recv_all(plant, 0.01) if isinstance(m, Heartbeat))
        return bool(got)

    assert wait_until(heartbeat_came, 5.0)
    assert [m.seq for m in got] == [1] and plant.rejects.get("mac", 0) == 0


def _sample(payload: bytes):
    """What Zenoh hands the heartbeat callback: a sample whose payload gives these bytes."""
    return type("S", (), {"payload": type("P", (), {"to_bytes": staticmethod(lambda: payload)})})


def test_pull_full_hold_decodes_its_oldest_sample_instead_of_dropping_it(endpoint, closing):
    """A hold that fills up (rx_queue_len samples not taken: here a burst of forged heartbeats within one cycle)
    decodes its oldest sample on the callback's thread rather than dropping it undecoded: the controller's FAULT
    heartbeat before the burst still reaches recv(), and every forged sample is rejected as what it is ("mac"),
    counted and logged as such, not as an overflow."""
    from protocol import codec
    from protocol.messages import STATUS_FAULT
    from protocol.security import Authenticator

    rig = Authenticator(bytes(range(32)))
    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], rx="pull"),
                           InboundFilterConfig(rx_queue_len=4), auth=rig)
    closing(plant)
    session = plant.adopt_session(11, 22)
    forger = Authenticator(bytes(32))  # not the session's key
    plant.hold_heartbeats(True)
    plant._on_heartbeat(_sample(codec.encode(Heartbeat(CTRL_ID, 1, 0, ROLE_CONTROLLER, STATUS_FAULT), session)))
    for seq in range(2, 12):
        plant._on_heartbeat(_sample(codec.encode(Heartbeat(CTRL_ID, seq, 0, ROLE_CONTROLLER, 1), forger)))
    plant.take_heartbeats()
    got = recv_all(plant, 0.0)
    assert [(m.seq, m.status) for m in got] == [(1, STATUS_FAULT)]
    assert plant.rejects == {"mac": 10}


def test_pull_a_sample_kept_just_as_the_hold_ends_is_taken_with_it(endpoint, closing):
    """The callback preempted between its look at the hold and its keeping of the bytes while the loop ends the
    hold: the sample is taken with the hold's end (under the session it came in), not left for a later recv(),
    which after the serving plant's end_session() would count the controller's genuine heartbeat as forged."""
    from collections import deque

    from protocol import codec
    from protocol.security import Authenticator

    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], rx="pull"),
                           auth=Authenticator(bytes(range(32))))
    closing(plant)
    session = plant.adopt_session(11, 22)
    plant.hold_heartbeats(True)
    in_append, released = threading.Event(), threading.Event()

    class Preempted(deque):
        def append(self, item):
            in_append.set()
            released.wait(0.5)
            super().append(item)

    plant._heartbeat_raw = Preempted(maxlen=plant._heartbeat_raw.maxlen)
    payload = codec.encode(Heartbeat(CTRL_ID, 1, 0, ROLE_CONTROLLER, 1), session)
    callback = threading.Thread(target=plant._on_heartbeat, args=(_sample(payload),))
    callback.start()
    assert in_append.wait(5.0)
    plant.hold_heartbeats(False)  # the loop's end
    released.set()
    callback.join(5.0)
    assert not plant._heartbeat_raw
    plant.end_session()  # plant.serve's rearm
    assert [m.seq for m in recv_all(plant, 0.0)] == [1] and plant.rejects == {}
