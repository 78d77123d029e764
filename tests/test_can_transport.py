"""CanTransport over python-can's in-process "virtual" bus, plus one udp_multicast run in a netns."""

from __future__ import annotations

import itertools
import json
import random
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest

from protocol.can_codec import CanCodec
from protocol.can_transport import CanConfig, CanTransport, corrupt_frame, only_loopback, open_bus
from protocol.faults import FaultConfig
from protocol.messages import ROLE_CONTROLLER, ROLE_PLANT, STATUS_RUNNING, Heartbeat, JointState, TorqueCommand
from protocol.transport import InboundFilterConfig

REPO = Path(__file__).resolve().parents[1]
_channels = itertools.count()


def cfg(layout: str, **kw) -> CanConfig:
    return CanConfig(interface="virtual", channel=f"test-can-{next(_channels)}", layout=layout, **kw)


def hb(sender: int, seq: int, role: int) -> Heartbeat:
    return Heartbeat(sender, seq, time.monotonic_ns(), role, STATUS_RUNNING)


def js(seq: int, q0: float = 0.1) -> JointState:
    return JointState(11, seq, seq * 1_000_000, time.monotonic_ns(), (q0, 0.2), (0.0, 0.1), (60.0, 1.0))


def recv_type(t: CanTransport, mtype, timeout_s: float = 2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = t.recv(0.05)
        if type(m) is mtype:
            return m
    return None


def paired_pair(config: CanConfig, **kw):
    plant = CanTransport("plant", config, **kw.get("plant", {}))
    ctrl = CanTransport("controller", config, **kw.get("controller", {}))
    plant.send(hb(11, 0, ROLE_PLANT))
    ctrl.send(hb(22, 0, ROLE_CONTROLLER))
    assert ctrl.wait_for_peer(2.0) and plant.wait_for_peer(2.0)
    return plant, ctrl


@pytest.mark.parametrize("layout", ["classic", "fd"])
def test_state_command_exchange(layout):
    plant, ctrl = paired_pair(cfg(layout))
    try:
        for seq in range(1, 21):
            plant.send(js(seq, q0=seq * 0.01))
            s = recv_type(ctrl, JointState)
            assert s is not None and s.seq == seq and s.sender_id == 11
            assert s.q[0] == pytest.approx(seq * 0.01, abs=1e-6)
            ctrl.send(TorqueCommand(22, seq, s.seq, s.send_time_ns, time.monotonic_ns(), (1.5, -2.5), 0.0, 0))
            c = recv_type(plant, TorqueCommand)
            assert c is not None and c.state_seq == seq and c.sender_id == 22 and c.tau == (1.5, -2.5)
        assert plant.rejects == {} and ctrl.rejects == {}
        with pytest.raises(TypeError):
            plant.send(TorqueCommand(11, 1, 0, 0, 0, (0.0, 0.0)))  # the plant does not send commands
    finally:
        plant.close()
        ctrl.close()


@pytest.mark.parametrize("layout", ["classic", "fd"])
def test_injected_bad_frames_are_rejected_and_counted(layout):
    config = cfg(layout)
    ctrl = CanTransport("controller", config)
    raw = can.Bus(interface="virtual", channel=config.channel)
    try:
        codec = CanCodec(layout)
        for f in codec.encode(JointState(11, 1, 0, 0, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))):
            raw.send(f)  # before pairing: attributed to no peer -> "sender"
        for f in codec.encode(hb(11, 0, ROLE_PLANT)):
            raw.send(f)
        assert ctrl.wait_for_peer(2.0)
        good = codec.encode(js(2))
        for f in good:
            raw.send(f)
        assert recv_type(ctrl, JointState).seq == 2
        first = good[0]
        raw.send(can.Message(arbitration_id=0x3FF, data=bytes(8), is_extended_id=False))  # unknown id
        raw.send(can.Message(arbitration_id=first.arbitration_id, data=bytes(first.data)[:5],
                             is_extended_id=False, is_fd=first.is_fd))  # dlc  # fmt: skip
        raw.send(first)  # replay of the last message's frame: counter
        for f in codec.encode(js(3)):
            raw.send(f)
        assert recv_type(ctrl, JointState).seq == 3
        expect = {"sender": 1, "unknown_id": 1, "dlc": 1, "counter": 1}
        deadline = time.monotonic() + 2.0
        while ctrl.rejects != expect and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ctrl.rejects == expect
    finally:
        raw.shutdown()
        ctrl.close()


def test_fault_injector_drops_and_corrupts_frames():
    faults = {"plant": {"faults": FaultConfig(drop_pct=20.0, corrupt_pct=20.0, seed=3)},
              "controller": {"filter_config": InboundFilterConfig(rx_queue_len=1024)}}
    plant, ctrl = paired_pair(cfg("classic"), **faults)
    try:
        got = []
        for seq in range(1, 201):
            plant.send(js(seq))
            time.sleep(0.0005)
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            m = ctrl.recv(0.1)
            if m is None and len(got) > 0:
                break
            if type(m) is JointState:
                got.append(m.seq)
        st = plant.fault_stats
        assert st["dropped"] > 10 and st["corrupted"] > 10
        assert got == sorted(got) and len(got) < 200 - st["dropped"]  # some corrupted ones were caught
        assert sum(ctrl.rejects.values()) >= 0.5 * st["corrupted"]
        assert set(ctrl.rejects) <= {"unknown_id", "dlc", "counter", "range"}
        assert ctrl.codec_stats["lost"] >= st["dropped"]
    finally:
        plant.close()
        ctrl.close()


def test_corrupt_frame_modes():
    rng = random.Random(1)
    f = CanCodec("fd").encode(js(1))[0]
    original = (f.arbitration_id, bytes(f.data))
    kinds = set()
    for _ in range(60):
        g = corrupt_frame(f, rng, 2)
        if g.arbitration_id != f.arbitration_id:
            kinds.add("id")
        elif len(g.data) != len(f.data):
            kinds.add("dlc")
        elif g.data != f.data:
            kinds.add("data")
    assert kinds == {"id", "dlc", "data"}
    assert (f.arbitration_id, bytes(f.data)) == original  # corrupt_frame returns a copy


def test_udp_multicast_refused_outside_a_loopback_only_namespace():
    if only_loopback():
        pytest.skip("this process already runs in a loopback-only namespace")
    with pytest.raises(RuntimeError, match="netns_run"):
        open_bus(CanConfig(interface="udp_multicast", layout="fd"))


_NETNS_SCRIPT = textwrap.dedent(
    """
    import json, time
    from protocol.can_transport import CanConfig, CanTransport
    from protocol.messages import *
    cfg = CanConfig(interface="udp_multicast", layout="fd")
    plant, ctrl = CanTransport("plant", cfg), CanTransport("controller", cfg)
    plant.send(Heartbeat(11, 0, time.monotonic_ns(), ROLE_PLANT, 1))
    ctrl.send(Heartbeat(22, 0, time.monotonic_ns(), ROLE_CONTROLLER, 1))
    ok = ctrl.wait_for_peer(3) and plant.wait_for_peer(3)
    seqs = []
    for seq in range(1, 51):
        plant.send(JointState(11, seq, 0, time.monotonic_ns(), (0.1, 0.2), (0.0, 0.0), (1.0, 2.0)))
        s = None
        t_end = time.monotonic() + 2
        while time.monotonic() < t_end:
            s = ctrl.recv(0.1)
            if type(s) is JointState:
                break
        ctrl.send(TorqueCommand(22, seq, s.seq, s.send_time_ns, time.monotonic_ns(), (1.0, 2.0)))
        while time.monotonic() < t_end:
            c = plant.recv(0.1)
            if type(c) is TorqueCommand:
                seqs.append(c.state_seq)
                break
    print(json.dumps({"paired": ok, "seqs": seqs, "own": plant.own_frames_dropped + ctrl.own_frames_dropped,
                      "rejects": [plant.rejects, ctrl.rejects]}))
    plant.close(); ctrl.close()
    """
)


def test_udp_multicast_in_netns():
    probe = subprocess.run(["unshare", "--net", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot create a network namespace here: {probe.stderr.decode().strip()}")
    r = subprocess.run(
        [str(REPO / "tools" / "netns_run.sh"), sys.executable, "-c", _NETNS_SCRIPT],
        cwd=REPO, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["paired"] is True
    assert out["seqs"] == list(range(1, 51))
    assert out["own"] >= 100  # each bus saw its own frames and dropped them
    assert out["rejects"] == [{}, {}]


@pytest.mark.parametrize("layout", ["classic", "fd"])
def test_send_state_and_send_command_over_can_are_send_of_the_messages(layout):
    """The live nodes' per-cycle sends (Transport.send_state / send_command) on CAN, whose wire items are frames,
    not the codec's bytes: they fall back to send() of the message, so the CAN codec, its MAC and the filter act
    as on send(); a role's wrong type is refused as by send()."""
    plant, ctrl = paired_pair(cfg(layout))
    try:
        for seq in range(1, 11):
            t_ns = time.monotonic_ns()
            plant.send_state(11, seq, seq * 1_000_000, t_ns, seq * 0.01, 0.2, 0.0, 0.1, 60.0, 1.0, 4, 1)
            s = recv_type(ctrl, JointState)
            assert s is not None and (s.sender_id, s.seq, s.plant_time_ns, s.flags, s.pass_index) == (
                11, seq, seq * 1_000_000, 4, 1)
            assert s.q[0] == pytest.approx(seq * 0.01, abs=1e-6) and s.force_N[0] == pytest.approx(60.0, abs=1e-3)
            ctrl.send_command(22, seq, s.seq, s.send_time_ns, time.monotonic_ns(), 1.5, -2.5, 0.0, 0)
            c = recv_type(plant, TorqueCommand)
            assert c is not None and c.state_seq == seq and c.sender_id == 22 and c.tau == (1.5, -2.5)
        assert plant.sent == ctrl.sent == 11  # the pairing heartbeat and ten each
        assert plant.rejects == {} and ctrl.rejects == {}
        with pytest.raises(TypeError):
            plant.send_command(11, 1, 0, 0, 0, 0.0, 0.0, 0.0, 0)  # the plant does not send commands
        with pytest.raises(TypeError):
            ctrl.send_state(22, 1, 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0)
    finally:
        plant.close()
        ctrl.close()
