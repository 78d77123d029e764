"""Authenticated commands, and a wire no single frame can break.

Each attack of the issue as an in-process test against the codecs, the filter and the transports
(Zenoh sessions on loopback with scouting off, python-can's in-process `virtual` bus):
  - a forged shadow controller (its own torques, the real sender id, seqs above the real controller's);
  - one forged CMD_FINAL; one command with seq 2**63; one CAN Restart heartbeat from a foreign node;
  - a TorqueCommand published on the heartbeat key; a heartbeat extra of 1e999;
plus the key file rules, and a bounded fuzz campaign per transport (bench/bench_security.py runs the
1,000,000-frame campaigns).
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import struct
import subprocess
import sys
import time
import zlib

import can
import numpy as np
import pytest
import zenoh
from conftest import CONFIGS, ROOT, free_port

from hil_core.config import ConfigError
from hil_core.config_load import load_config
from protocol import codec
from protocol.can_codec import CanCodec
from protocol.can_transport import CanConfig, CanTransport
from protocol.codec import AUTH_FLAG, DecodeError
from protocol.keys import rig_keys
from protocol.loopback import LoopbackTransport
from protocol.messages import (
    CMD_FINAL,
    CMD_SAFE_STOP,
    ROLE_CONTROLLER,
    ROLE_PLANT,
    STATUS_FAULT,
    STATUS_RUNNING,
    STATUS_STOPPING,
    Heartbeat,
    Hello,
    JointState,
    TorqueCommand,
)
from protocol.security import (
    Authenticator,
    KeyFileError,
    SecurityConfig,
    authenticator_for,
    load_key,
    write_key_file,
)
from protocol.transport import InboundFilter, InboundFilterConfig
from protocol.zenoh_transport import ZenohConfig, ZenohTransport

PLANT_ID, CTRL_ID = 1, 2
KEY = bytes(range(32))
AUTH = Authenticator(KEY)
OTHER = Authenticator(bytes(range(1, 33)))  # an attacker's key
MARK = 123.456  # the forged torque: it must never come out of a receiver
NONCE_PLANT, NONCE_CTRL = 0x1234, 0x5678  # a session of the rig key AUTH, for messages encoded by hand
_channels = itertools.count()


def cmd(seq, sender=CTRL_ID, tau=(1.0, -1.0), flags=0, state_seq=None):
    return TorqueCommand(sender, seq, seq if state_seq is None else state_seq, 0, time.monotonic_ns(), tau, 0.0,
                         flags)  # fmt: skip


def hb(seq, sender=CTRL_ID, role=ROLE_CONTROLLER, extra=None, status=STATUS_RUNNING):
    return Heartbeat(sender, seq, time.monotonic_ns(), role, status, extra=extra or {})


def state(seq, sender=PLANT_ID):
    return JointState(sender, seq, seq * 1_000_000, time.monotonic_ns(), (0.1, 0.2), (0.0, 0.1), (60.0, 1.0))


def reason_of(data, auth=AUTH, expect_type=None):
    with pytest.raises(DecodeError) as e:
        codec.decode(data, auth, expect_type)
    return e.value.reason


# ------------------------------------------------------------------------------------------ key file


def test_key_file_must_be_private(tmp_path):
    p = write_key_file(tmp_path / "k")
    assert oct(os.stat(p).st_mode & 0o777) == "0o600"
    key = load_key(p)
    assert len(key) == 32 and key != load_key(write_key_file(tmp_path / "k2"))  # fresh every time
    for mode in (0o644, 0o640, 0o604, 0o700):
        os.chmod(p, mode)
        with pytest.raises(KeyFileError, match="0600"):
            load_key(p)
    os.chmod(p, 0o400)
    assert load_key(p) == key
    link = tmp_path / "link"
    link.symlink_to(p)
    with pytest.raises(KeyFileError):
        load_key(link)  # no symlinks: the checked file is the read file
    bad = tmp_path / "bad"
    bad.write_text("not hex\n")
    os.chmod(bad, 0o600)
    with pytest.raises(KeyFileError, match="hex"):
        load_key(bad)
    with pytest.raises(FileExistsError):
        write_key_file(p)  # never overwrites
    assert authenticator_for(SecurityConfig(mode="off")) is None


def test_missing_key_refused(monkeypatch):
    monkeypatch.delenv("GRIND_KEY_PATH", raising=False)
    with pytest.raises(KeyFileError, match="no key"):
        authenticator_for(SecurityConfig())


def test_daemon_refuses_an_open_key_file_with_exit_2(tmp_path):
    p = write_key_file(tmp_path / "k")
    os.chmod(p, 0o644)
    from hil_core.live import authenticator

    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", [f"security.key_path={p}"])
    with pytest.raises(ConfigError) as e:
        authenticator(cfg)
    assert e.value.key == "security.key_path" and "0644" in str(e.value)
    r = subprocess.run([sys.executable, "-m", "grind.cli", "plant", str(CONFIGS / "case3_1khz_tuned.yaml"),
                        "--out", str(tmp_path / "out"), "--rerun", "off", "--set", f"security.key_path={p}",
                        "--set", f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)  # fmt: skip
    assert r.returncode == 2, r.stdout + r.stderr
    assert "security.key_path" in r.stderr and "0600" in r.stderr


def test_start_line_says_whether_messages_are_authenticated():
    from hil_core.live import transport_description

    on = load_config(CONFIGS / "case3_1khz_tuned.yaml")
    off = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["security.mode=off"])
    assert on.security.mode == "mac" and "security mac" in transport_description(on, "plant")
    assert "security OFF" in transport_description(off, "controller")


# ------------------------------------------------------------------------------------------ zenoh codec


def test_zenoh_codec_tags_and_verifies():
    for msg in (cmd(5), state(5), hb(5), hb(5, PLANT_ID, ROLE_PLANT, {"t_s": 1.5})):
        data = codec.encode(msg, AUTH)
        assert len(data) == len(codec.encode(msg)) + codec.TAG_BYTES and data[2] & AUTH_FLAG
        assert codec.decode(data, AUTH) == msg
        assert reason_of(codec.encode(msg)) == "mac"  # untagged into an authenticating receiver
        assert reason_of(codec.encode(msg, OTHER)) == "mac"  # another key
        assert reason_of(data, None) == "mac"  # tagged into a receiver with security off
        # any bit changed behind a valid CRC: the tag no longer verifies
        body = bytearray(data[: -codec.TAG_BYTES - 4])
        body[20] ^= 0x01
        forged = bytes(body) + struct.pack("<I", zlib.crc32(body)) + data[-codec.TAG_BYTES :]
        assert reason_of(forged) == "mac"


def test_direction_keys_do_not_cross():
    # a heartbeat the plant signed cannot be turned into the controller's: the role byte picks the key
    data = bytearray(codec.encode(hb(3, PLANT_ID, ROLE_PLANT), AUTH))
    data[codec._HB_ROLE_OFFSET] = ROLE_CONTROLLER
    crc_at = len(data) - codec.TAG_BYTES - 4
    data[crc_at : crc_at + 4] = struct.pack("<I", zlib.crc32(data[:crc_at]))
    assert reason_of(bytes(data)) == "mac"


def test_command_on_the_heartbeat_key_is_refused():
    data = codec.encode(cmd(7), AUTH)  # even with a valid tag (a key holder), the channel must match
    assert reason_of(data, expect_type=codec.MSG_HEARTBEAT) == "key"
    assert codec.decode(data, AUTH, codec.MSG_TORQUE_COMMAND).seq == 7


def test_heartbeat_extra_1e999_is_none_never_inf():
    body = codec.encode(hb(1))[:-4]
    raw = body + b'{"x":1e999,"y":-1e999,"z":[1e400],"ok":2.5}'
    hb_bytes = raw[:2] + bytes([raw[2] | AUTH_FLAG]) + raw[3:]
    hb_bytes += struct.pack("<I", zlib.crc32(hb_bytes))
    hb_bytes += AUTH.tag(ROLE_CONTROLLER, hb_bytes, codec.TAG_BYTES)
    got = codec.decode(hb_bytes, AUTH)
    assert got.extra == {"x": None, "y": None, "z": [None], "ok": 2.5}
    plain = raw + struct.pack("<I", zlib.crc32(raw))
    assert codec.decode(plain).extra["x"] is None  # security off too


# ------------------------------------------------------------------------------------------ filter


def test_one_huge_seq_locks_nobody_out():
    f = InboundFilter("plant", InboundFilterConfig(peer_sender_id=CTRL_ID))
    assert f.check(cmd(1)) is None
    assert f.check(cmd(2**63)) == "window"  # (unauthenticated, or corrupted behind a valid CRC)
    for s in range(2, 50):
        assert f.check(cmd(s)) is None  # the real controller goes on
    assert f.check(hb(2**62)) is None  # a heartbeat's first seq sets its own stream, not the commands'
    # a sender really back after a long gap is followed after resync_after consecutive seqs
    assert [f.check(cmd(10_000 + i)) for i in range(3)] == ["window", "window", None]
    assert f.resyncs == 1 and f.rejects["window"] == 3


def test_replayed_restart_heartbeat_changes_nothing_while_the_peer_is_alive():
    now = [0.0]
    f = InboundFilter("plant", InboundFilterConfig(peer_sender_id=CTRL_ID), clock=lambda: now[0],
                      restart_holdoff_s=0.5)  # fmt: skip
    assert f.check(hb(0)) is None and f.check(cmd(1)) is None and f.check(cmd(2)) is None
    now[0] = 0.1
    assert f.check(hb(0)) == "restart"  # captured seq-0 heartbeat replayed during the run
    assert f.check(cmd(1)) == "seq"  # so the replay window stays shut
    now[0] = 5.0  # the peer really was silent (it restarted): honoured
    assert f.check(hb(0)) is None and f.check(cmd(1)) is None


def test_a_controller_that_said_stopping_may_restart_at_once():
    """A service plant's next controller (seq 0 again) right after the last one's parting STOPPING heartbeat:
    honoured without the holdoff (refused, its handshake heartbeats were all rejected as "seq" and the pair
    never formed: tests/test_plant_serve.py on a fast machine). A replay during a live run stays refused."""
    now = [0.0]
    f = InboundFilter("plant", InboundFilterConfig(peer_sender_id=CTRL_ID), clock=lambda: now[0],
                      restart_holdoff_s=0.5)  # fmt: skip
    assert all(f.check(hb(s)) is None for s in range(30))
    now[0] = 0.05
    assert f.check(hb(0)) == "restart"  # alive: a replay
    assert f.check(hb(30, status=STATUS_STOPPING)) is None  # it leaves
    now[0] = 0.1
    assert f.check(hb(0)) is None and f.check(hb(1)) is None  # the next controller, at once
    now[0] = 0.2
    assert f.check(hb(0)) == "restart"  # and while that one is alive, the holdoff holds again


def test_a_controller_restarted_within_the_holdoff_is_taken_once_the_old_one_is_silent():
    """kill -9 of the controller and systemd's immediate restart: no STOPPING heartbeat, and the new process's
    seq-0 heartbeat comes within the holdoff. Refused then; taken once the old stream has been silent for the
    holdoff (the new stream goes on below the old seqs). Before: every later heartbeat was "seq" and the
    pair never formed (test_systemd_services: recovery 12 s, two controller restarts)."""
    now = [0.0]
    f = InboundFilter("plant", InboundFilterConfig(peer_sender_id=CTRL_ID), clock=lambda: now[0],
                      restart_holdoff_s=0.5)  # fmt: skip
    assert all(f.check(hb(s)) is None and f.check(cmd(s + 1)) is None for s in range(40))  # the old controller,
    # then killed at t = 0
    now[0] = 0.2
    assert f.check(hb(0)) == "restart"  # the new one, 0.2 s later: could be a replay
    now[0] = 0.3
    assert f.check(hb(1)) == "seq" and f.check(cmd(1)) == "seq"  # still within the holdoff
    now[0] = 0.6
    assert f.check(hb(2)) is None and f.check(cmd(2)) is None  # old stream silent 0.6 s: the new one is taken
    assert f.check(hb(3)) is None and f.check(hb(1)) == "seq"
    # while that one is alive, its own seq-0 heartbeat replayed is refused as before
    assert f.check(hb(0)) == "restart" and f.check(hb(4)) is None


def test_forged_final_and_safe_stop_never_reach_the_plant():
    plant = LoopbackTransport("plant", InboundFilterConfig(peer_sender_id=CTRL_ID), auth=AUTH)
    session = plant.adopt_session(NONCE_PLANT, NONCE_CTRL)  # as the handshake makes it
    plant._deliver(codec.encode(hb(0), session))
    plant._deliver(codec.encode(cmd(1), session))
    for flags in (CMD_FINAL, CMD_SAFE_STOP, CMD_FINAL | CMD_SAFE_STOP):
        plant._deliver(codec.encode(cmd(2, flags=flags, tau=(MARK, MARK)), OTHER))  # forged
        plant._deliver(codec.encode(cmd(3, flags=flags, tau=(MARK, MARK))))  # unauthenticated
    plant._deliver(codec.encode(hb(5, extra={"status": "forged"}), OTHER))
    got = [plant.recv(0) for _ in range(3)]
    assert [type(m).__name__ for m in got] == ["Heartbeat", "TorqueCommand", "NoneType"]
    assert plant.rejects == {"mac": 7}
    assert plant.filter.summary() == "rejected 7 forged messages (MAC)"


def test_plant_honours_final_only_for_a_state_it_sent(tmp_path):
    from plant_emulator.daemon import PlantDaemon

    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "workpiece.length_mm=16"])
    d = PlantDaemon(cfg, tmp_path)
    d.answers.prime_seq, d.answers.cycle_seq_base, d.k = 5, 5, 10  # states of cycles 1..10 were sent as seq 6..15
    d._on_message(cmd(40, flags=CMD_FINAL, state_seq=10**9), time.monotonic_ns())  # answers nothing sent
    d._on_message(cmd(41, flags=CMD_FINAL, state_seq=3), time.monotonic_ns())  # older than the run
    assert d.final_received is None
    d._on_message(cmd(42, flags=CMD_FINAL, state_seq=15), time.monotonic_ns())
    assert d.final_received is not None and d.final_received.seq == 42


# ------------------------------------------------------------------------------------------ zenoh, live


def _open_pair(closing, auth=AUTH):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    inbound = {"plant": CTRL_ID, "controller": PLANT_ID}
    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint]),
                           InboundFilterConfig(peer_sender_id=inbound["plant"], rx_queue_len=4096),
                           auth=auth)  # fmt: skip
    closing(plant)
    ctrl = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint]),
                          InboundFilterConfig(peer_sender_id=inbound["controller"], rx_queue_len=4096),
                          auth=auth)  # fmt: skip
    closing(ctrl)
    assert ctrl.wait_for_peer(5.0) and plant.wait_for_peer(5.0)
    assert ctrl.establish_session(CTRL_ID, 5.0) and plant.session_auth is not None  # (as the nodes' heartbeats do)
    return endpoint, plant, ctrl


def _rogue_publisher(endpoint, key):
    zc = ZenohConfig(connect_endpoints=[endpoint])
    session = zenoh.open(zc.to_zenoh_config("controller"))
    pub = session.declare_publisher(key, express=True, congestion_control=zenoh.CongestionControl.BLOCK)  # none lost
    deadline = time.monotonic() + 5.0
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.01)
    assert pub.matching_status.matching
    return session, pub


def _drain(t, timeout_s=0.3):
    out = []
    while (m := t.recv(timeout_s)) is not None:
        out.append(m)
    return out


def test_shadow_controller_on_zenoh_is_rejected_and_the_real_one_keeps_control(closing):
    endpoint, plant, ctrl = _open_pair(closing)
    keys = rig_keys("grind", "rig0")
    session, pub = _rogue_publisher(endpoint, keys.command)
    try:
        ctrl.send(hb(0))
        n = 200
        for i in range(1, n + 1):
            ctrl.send(cmd(i))
            # the shadow answers every state with its own torques, the real sender id, seq far above
            pub.put(codec.encode(cmd(10_000 + i, tau=(MARK, -MARK))))  # no key: no tag
            pub.put(codec.encode(cmd(20_000 + i, tau=(MARK, -MARK)), OTHER))  # a guessed key
            if i == n // 2:
                pub.put(codec.encode(cmd(2**63, flags=CMD_FINAL, tau=(MARK, MARK)), OTHER))  # one CMD_FINAL
            # one command a control period, as the controller sends them: its publisher drops on congestion
            # (a late command is worthless), so a burst of 600 puts with no pause can lose real ones
            time.sleep(0.001)
        got = _drain(plant)
    finally:
        session.close()
    cmds = [m for m in got if type(m) is TorqueCommand]
    assert [m.seq for m in cmds] == list(range(1, n + 1))  # every real command, none of the shadow's
    assert all(abs(m.tau[0]) != MARK and not m.flags & CMD_FINAL for m in cmds)
    assert plant.rejects == {"mac": 2 * n + 1}
    assert plant.filter.summary() == f"rejected {2 * n + 1} forged messages (MAC)"


def test_command_published_on_the_heartbeat_key_is_not_a_command(closing):
    endpoint, plant, ctrl = _open_pair(closing)
    session, pub = _rogue_publisher(endpoint, rig_keys("grind", "rig0").heartbeat_controller)
    try:
        ctrl.send(hb(0))
        pub.put(codec.encode(cmd(1, tau=(MARK, MARK)), plant.session_auth))  # even a key holder: wrong key
        ctrl.send(cmd(1))
        got = _drain(plant)
    finally:
        session.close()
    # (two keys: their relative order is not guaranteed)
    assert sorted((type(m).__name__, m.seq, getattr(m, "tau", None)) for m in got) == [
        ("Heartbeat", 0, None), ("TorqueCommand", 1, (1.0, -1.0))]
    assert plant.rejects == {"key": 1}


# ------------------------------------------------------------------------------------------ CAN


def can_cfg(layout):
    return CanConfig(interface="virtual", channel=f"test-sec-{next(_channels)}", layout=layout)


CAN_STATE_SEQ = 7  # the state the CAN tests' commands answer: a plant verifies a command against its own states


def can_cmd(seq, **kw):
    return cmd(seq, state_seq=CAN_STATE_SEQ, **kw)


def _can_pair(config, auth=AUTH, clock=time.monotonic):
    plant = CanTransport("plant", config, InboundFilterConfig(peer_sender_id=CTRL_ID, rx_queue_len=4096),
                         auth=auth, clock=clock)  # fmt: skip
    ctrl = CanTransport("controller", config, InboundFilterConfig(peer_sender_id=PLANT_ID, rx_queue_len=4096),
                        auth=auth, clock=clock)  # fmt: skip
    assert ctrl.establish_session(CTRL_ID)  # (as the nodes' heartbeats do; True at once with security off)
    plant.send(hb(0, PLANT_ID, ROLE_PLANT))
    ctrl.send(hb(0))
    assert ctrl.wait_for_peer(2.0) and plant.wait_for_peer(2.0)
    plant.send(state(CAN_STATE_SEQ))
    return plant, ctrl


def _commands_until(t, last_seq, timeout_s=5.0):
    """TorqueCommands received until one with seq last_seq (or timeout_s without it)."""
    out = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and not (out and out[-1].seq >= last_seq):
        m = t.recv(0.05)
        if type(m) is TorqueCommand:
            out.append(m)
    return out


@pytest.mark.parametrize("layout", ["classic", "fd"])
@pytest.mark.parametrize("mode", ["mac", "off"])
def test_can_restart_heartbeat_from_a_foreign_node_blocks_nothing(layout, mode):
    auth = AUTH if mode == "mac" else None
    config = can_cfg(layout)
    plant, ctrl = _can_pair(config, auth)
    raw = can.Bus(interface="virtual", channel=config.channel)
    try:
        for i in range(1, 101):
            ctrl.send(can_cmd(i))
        got = _commands_until(plant, 100)
        # one node on the bus sends a controller Restart heartbeat (its own sender id, or the real one
        # without the key): the codec refuses it before touching the command stream
        for frame in CanCodec(layout).encode(hb(0, sender=CTRL_ID + 5)):
            raw.send(frame)
        if auth is not None:
            for frame in CanCodec(layout, auth=OTHER).encode(hb(0, sender=CTRL_ID)):
                raw.send(frame)
        time.sleep(0.05)
        for i in range(101, 2101):
            ctrl.send(can_cmd(i))
            if i % 200 == 0 or i == 2100:
                got += _commands_until(plant, i)
    finally:
        raw.shutdown()
        plant.close()
        ctrl.close()
    assert [m.seq for m in got] == list(range(1, 2101))  # before: ~1,800 of 2,000 rejected as "seq"
    assert plant.codec.stats["restarts"] == 1  # the genuine one of the handshake only
    assert plant.rejects.get("sender", 0) >= 1 and plant.rejects.get("seq", 0) == 0
    if auth is not None:
        assert plant.rejects.get("mac", 0) >= 1


@pytest.mark.parametrize("layout", ["classic", "fd"])
def test_can_shadow_controller_and_replays_rejected(layout):
    config = can_cfg(layout)
    now = [0.0]
    plant, ctrl = _can_pair(config, clock=lambda: now[0])
    raw = can.Bus(interface="virtual", channel=config.channel)
    sniff = can.Bus(interface="virtual", channel=config.channel)
    try:
        captured = []
        for i in range(1, 51):
            ctrl.send(can_cmd(i))
            # the shadow: the controller's ids, counters ahead of the real ones, its own key
            for frame in CanCodec(layout, auth=OTHER).encode(can_cmd(i + 1, tau=(MARK, -MARK))):
                raw.send(frame)
        while (f := sniff.recv(0.2)) is not None:
            captured.append(f)
        for f in captured:  # and a replay of everything the real controller sent
            raw.send(f)
        ctrl.send(can_cmd(51, flags=CMD_FINAL))
        time.sleep(0.3)
        got = [m for m in _drain(plant, 0.2) if type(m) is TorqueCommand]
    finally:
        raw.shutdown()
        sniff.shutdown()
        plant.close()
        ctrl.close()
    assert [m.seq for m in got] == list(range(1, 52)) and got[-1].flags & CMD_FINAL
    assert all(abs(m.tau[0]) != MARK for m in got)
    assert plant.rejects.get("mac", 0) + plant.rejects.get("counter", 0) >= 50


@pytest.mark.parametrize("layout", ["classic", "fd"])
def test_can_frames_of_an_earlier_session_drive_nothing_in_a_later_one(layout):
    """Every frame of one CAN session recorded off the bus (the handshake, states, commands, heartbeats, the
    controller's parting STOPPING heartbeat), then replayed on the bus of the next session (new nodes, the
    same key): none of it is delivered, no key changes, and the real traffic goes on in full."""
    config = can_cfg(layout)
    sniff = can.Bus(interface="virtual", channel=config.channel)
    plant, ctrl = _can_pair(config)
    try:
        for i in range(1, 21):
            plant.send(state(CAN_STATE_SEQ + i))
            ctrl.send(can_cmd(i))
        assert [m.seq for m in _commands_until(plant, 20)] == list(range(1, 21))
        ctrl.send(hb(1, status=STATUS_STOPPING))
        time.sleep(0.1)
    finally:
        plant.close()
        ctrl.close()
    recorded = []
    while (f := sniff.recv(0.1)) is not None:
        recorded.append(f)
    sniff.shutdown()
    assert len(recorded) >= 40
    plant, ctrl = _can_pair(config)  # the next session
    raw = can.Bus(interface="virtual", channel=config.channel)
    try:
        _drain(plant, 0.1), _drain(ctrl, 0.1)
        for f in recorded:
            raw.send(f)
        time.sleep(0.3)
        replayed_in = _drain(plant, 0.1) + _drain(ctrl, 0.1)
        for i in range(1, 21):
            plant.send(state(CAN_STATE_SEQ + i))
            ctrl.send(can_cmd(i))
        got = _commands_until(plant, 20)
        states = [m for m in _drain(ctrl, 0.2) if type(m) is JointState]
    finally:
        raw.shutdown()
        plant.close()
        ctrl.close()
    assert replayed_in == []
    assert [m.seq for m in got] == list(range(1, 21)) and [m.seq for m in states] == list(range(8, 28))
    assert plant.handshake.sessions == 1 and ctrl.handshake.sessions == 1
    for t in (plant, ctrl):
        # (each node also hears the replayed frames of its own role: "role", "sender")
        assert t.rejects.get("mac", 0) >= 10 and set(t.rejects) <= {"mac", "counter", "role", "sender"}, t.rejects


def test_can_codec_mac_checked_before_stream_state():
    for layout in ("classic", "fd"):
        tx, rx = CanCodec(layout, auth=AUTH), CanCodec(layout, auth=AUTH, restart_holdoff_ns=10**9)
        rx_frames = []
        for s in range(0, 5):
            rx_frames.append(tx.encode(hb(s)))
        for frames in rx_frames:
            for f in frames:
                m = rx.decode(f, CTRL_ID)
        assert m.seq == 4
        # a replayed genuine Restart (seq 0) while the peer is alive: refused, streams untouched
        with pytest.raises(DecodeError) as e:
            for f in rx_frames[0]:
                rx.decode(f, CTRL_ID)
        assert e.value.reason == "restart" and rx.stats["restarts"] == 1  # only the first, genuine one
        got = None
        for f in tx.encode(hb(5)):
            got = rx.decode(f, CTRL_ID)
        assert got.seq == 5
        # a huge seq with a valid MAC alone does not move the window (resync needs a run of them)
        with pytest.raises(DecodeError) as e:
            for f in tx.encode(hb(5 + 100_000)):
                rx.decode(f, CTRL_ID)
        assert e.value.reason == "counter"
        for f in tx.encode(hb(6)):
            got = rx.decode(f, CTRL_ID)
        assert got.seq == 6
        # a forged Restart (no key) is refused by its MAC before it may reset any stream
        rx.restart_holdoff_ns = 0  # even where a genuine restart would be taken
        with pytest.raises(DecodeError) as e:
            for f in CanCodec(layout, auth=OTHER).encode(hb(0)):
                rx.decode(f, CTRL_ID)
        assert e.value.reason == "mac" and rx.stats["restarts"] == 1
        for f in tx.encode(hb(7)):
            got = rx.decode(f, CTRL_ID)
        assert got.seq == 7  # the stream went on from 6, not from a reset


def test_can_codec_restart_right_after_a_stopping_heartbeat_is_honoured():
    """The CAN side of test_a_controller_that_said_stopping_may_restart_at_once: the next controller's Restart
    (seq 0) straight after the last one's authenticated STOPPING heartbeat is taken; a replay while the new one
    is alive is still refused."""
    for layout in ("classic", "fd"):
        old, rx = CanCodec(layout, auth=AUTH), CanCodec(layout, auth=AUTH, restart_holdoff_ns=10**9)
        got = None
        for s in range(0, 5):
            for f in old.encode(hb(s)):
                got = rx.decode(f, CTRL_ID)
        for f in old.encode(hb(5, status=STATUS_STOPPING)):
            got = rx.decode(f, CTRL_ID)
        assert got.status == STATUS_STOPPING
        new = CanCodec(layout, auth=AUTH)  # the next controller process: its seqs start at 0 again
        first = new.encode(hb(0))
        for f in first:
            got = rx.decode(f, CTRL_ID)
        assert got is not None and got.seq == 0 and rx.stats["restarts"] == 2
        for f in new.encode(hb(1)):
            got = rx.decode(f, CTRL_ID)
        assert got.seq == 1
        with pytest.raises(DecodeError) as e:  # its own Restart replayed while it is alive
            for f in first:
                rx.decode(f, CTRL_ID)
        assert e.value.reason == "restart"


# ------------------------------------------------------------------------------------------ fuzz


def _bench():
    spec = importlib.util.spec_from_file_location("bench_security", ROOT / "bench" / "bench_security.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fuzz_zenoh_receive_path_20000():
    r = _bench().zenoh_campaign(20_000)
    assert r["applied"] == 0 and r["exceptions"] == 0  # nothing got through, nothing escaped
    assert r["counted"] == r["frames"], r  # every frame rejected and counted by reason
    assert set(r["rejects"]) <= {"length", "crc", "version", "mac", "type"}
    assert r["rejects"]["mac"] > 0.3 * r["frames"]  # the CRC-fixed flips and random tags: only the MAC


@pytest.mark.parametrize("layout", ["classic", "fd"])
def test_fuzz_can_receive_path_20000(layout):
    r = _bench().can_campaign(layout, 20_000)
    assert r["applied"] == 0 and r["exceptions"] == 0
    # every frame is rejected at once, or held in an incomplete set that is discarded and counted
    assert r["counted"] + r["held_in_incomplete_sets"] == r["frames"]
    assert r["incomplete_sets_discarded"] > 0 if layout == "classic" else r["held_in_incomplete_sets"] == 0
    assert r["rejects"].get("mac", 0) > 0
    assert r["restarts"] == 1 and r["resyncs"] == 0  # the genuine restart of the pairing only


def test_bench_script_runs_a_small_campaign():
    r = subprocess.run([sys.executable, "bench/bench_security.py", "--frames", "2000", "--mac-loops", "2000"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout.splitlines()[-1])
    assert out["zenoh"]["applied"] == 0 and out["can_fd"]["applied"] == 0 and out["can_classic"]["applied"] == 0
    assert 0 < out["mac_us"]["zenoh_encode_tag"] < 100


def test_controller_says_all_states_stale(tmp_path):
    """A 3 ms delay made every state stale: the status said "no state for 23 ms" after 951 states."""
    from controller.daemon import ControllerDaemon

    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "workpiece.length_mm=16",
                                                          "timing.consecutive_miss_limit_s=0.005"])  # fmt: skip
    d = ControllerDaemon(cfg, tmp_path)
    now = time.monotonic_ns()
    for i in range(12):
        st = JointState(PLANT_ID, i, i * 1_000_000, now - 3_100_000, (0.1, 0.2), (0.0, 0.0), (0.0, 0.0))
        d._process(st, now, None, None)
    assert d.gate.stale_states == 12
    assert "all 12 states since the last computed one stale (age 3.1 ms > 2 ms)" in d._why_no_state()
    assert d.safe_stop is not None and "consecutive misses" in d.safe_stop and "stale (age 3.1 ms" in d.safe_stop
    d._peer_lost()
    assert "stale (age 3.1 ms > 2 ms)" in d.status and d.status.startswith("peer lost")


# ------------------------------------------------------------------------------------------ replay across restarts


@pytest.mark.parametrize("random_base", [True, False], ids=["random_state_seq_base", "state_seq_0_every_time"])
def test_an_earlier_session_replayed_into_a_later_one_drives_nothing_and_stops_nothing(random_base):
    """A service's key outlives its processes: an intruder who recorded one session (MAC-valid under that key:
    states, commands, heartbeats, the handshake, and a parting STOPPING / FAULT heartbeat of each side) replays
    all of it into the next session, the commands each right after the plant's state (ahead of the real
    controller's answer), the states into the controller. Each session has its own key (protocol.session):
    nothing recorded verifies, so nothing is applied, no seq history is touched, no key changes, and the run
    goes on as if nothing came; even with a plant that starts its state seqs at 0 every time (the random base
    was the defence before per-session keys, and without it the same replay drove the arm)."""
    from tests.lockstep_pair import COL, run_pair

    base = None if random_base else 0
    sets = ["scenario.passes=1", "workpiece.length_mm=16"]
    ctrl_rec: list[bytes] = []
    plant_rec: list[bytes] = []
    # the recorded session: other gains, so its torques are told apart from the real controller's
    old_run = run_pair(load_config(CONFIGS / "case3_1khz_tuned.yaml", [*sets, "control.desired.x_m=0.6012"]),
                       cycles=150, auth=AUTH, state_seq_base=base, tap=ctrl_rec, plant_tap=plant_rec,
                       done_phase=False)  # fmt: skip
    old_run.controller._send_heartbeat(STATUS_STOPPING)  # each side's parting heartbeat, recorded too
    old_run.plant._send_heartbeat(STATUS_FAULT)
    old_key = old_run.controller.transport.session_auth
    decoded = [codec.decode(raw, old_key, hello_auth=AUTH) for raw in ctrl_rec]
    old_cmds = [raw for raw, m in zip(ctrl_rec, decoded, strict=True) if type(m) is TorqueCommand]
    old_tau = np.array([m.tau for m in decoded if type(m) is TorqueCommand])
    by_state = {m.state_seq: raw for raw, m in zip(ctrl_rec, decoded, strict=True) if type(m) is TorqueCommand}
    kinds = {type(codec.decode(raw, old_key, hello_auth=AUTH)).__name__ for raw in plant_rec}
    assert len(old_cmds) >= 145 and kinds == {"Hello", "Heartbeat", "JointState"}
    injected = {"plant": 0, "controller": 0}

    def replay(k, plant, controller):
        # into the plant: the recorded answer to the state it is about to send if there is one, else the
        # recorded controller traffic in its order; into the controller: the recorded plant traffic in its order
        raw = by_state.get(plant.seq, ctrl_rec[k] if k < len(ctrl_rec) else None)
        for items, t, side in (([raw] if raw else [], plant.transport, "plant"),
                               (plant_rec[k : k + 1], controller.transport, "controller")):
            for item in items:
                t._deliver(item)
                injected[side] += 1

    run = run_pair(load_config(CONFIGS / "case3_1khz_tuned.yaml", sets), cycles=150, auth=AUTH,
                   state_seq_base=base, before_cycle=replay, done_phase=False)  # fmt: skip
    for raw in ctrl_rec[150:]:  # the rest of the recording, the parting heartbeat included
        run.plant.transport._deliver(raw)
    for raw in plant_rec[150:]:
        run.controller.transport._deliver(raw)
    applied = run.rows[:, [COL["tau1"], COL["tau2"]]]
    hits = int(sum(np.abs(old_tau - tau).max(axis=1).min() < 1e-6 for tau in applied))
    assert hits == 0  # no cycle was driven by a recorded torque
    assert injected["plant"] >= 150 and injected["controller"] >= 150
    # every recorded message but the Hellos failed its MAC under the new session's key; the Hellos changed no key
    for t in (run.plant.transport, run.controller.transport):
        assert set(t.rejects) == {"mac"}, t.rejects
        assert t.handshake.sessions == 1 and t.handshake.nonces != old_run.plant.transport.handshake.nonces
    assert run.plant.transport.rejects["mac"] >= 145 and run.controller.transport.rejects["mac"] >= 145
    # and the run went on: every cycle answered, no trip, no stop
    assert run.plant.fault is None and run.plant.counts["commands_applied"] >= 148, run.plant.counts
    assert run.controller.running and run.controller.safe_stop is None
    assert run.plant.peer_gave_up is None


def test_a_plant_session_takes_no_message_of_another_session():
    """The derivation itself: a session's key differs from the rig key and from every other session's, in
    both nonces and both directions; nothing tagged under one verifies under another."""
    from protocol.security import derive_session_key

    keys = {derive_session_key(KEY, p, c) for p in (1, 2, 2**56 - 1) for c in (1, 2, 2**56 - 1)}
    assert len(keys) == 9 and KEY not in keys
    assert derive_session_key(KEY, 1, 2) != derive_session_key(bytes(range(1, 33)), 1, 2)
    s1, s2 = AUTH.session(1, 2), AUTH.session(2, 1)
    msg = codec.encode(cmd(5), s1)
    assert codec.decode(msg, s1) == cmd(5) or codec.decode(msg, s1).seq == 5
    for other in (s2, AUTH, AUTH.session(1, 3)):
        assert reason_of(msg, other) == "mac"
    with pytest.raises(ValueError):
        derive_session_key(KEY, 0, 1)  # 0 is "no nonce"
    # a receiver with sessions and none yet refuses everything but a Hello
    assert reason_of(msg, None) == "mac"  # (no sessions at all: a tagged message where none is expected)
    with pytest.raises(DecodeError) as e:
        codec.decode(msg, None, hello_auth=AUTH)
    assert e.value.reason == "session"


def _loopback_session(plant, ctrl):
    plant.peer, ctrl.peer = ctrl, plant
    ctrl.send(hb(0))  # the heartbeats carry the handshake; with a synchronous link it completes here
    assert plant.session_auth is not None and ctrl.session_auth is not None
    assert plant.handshake.nonces == ctrl.handshake.nonces


def test_a_restarted_controller_takes_over_at_once_and_the_old_session_is_dead():
    """systemd restarts a killed controller: the new process's first heartbeat carries its Hello, the plant
    answers with its pending nonce, and the new session begins without any holdoff (before per-session keys
    the new controller waited for restart_holdoff_s of silence). The dead controller's traffic, replayed,
    verifies nowhere; a replay of the old controller's Hello offers the pending nonce, which the live
    controller does not take (its plant is still talking), so no key changes."""
    now = [0.0]
    clock = lambda: now[0]  # noqa: E731
    plant = LoopbackTransport("plant", InboundFilterConfig(peer_sender_id=CTRL_ID), auth=AUTH, clock=clock)
    old = LoopbackTransport("controller", InboundFilterConfig(peer_sender_id=PLANT_ID), auth=AUTH, clock=clock)
    recorded = []
    write = old._write
    old._write = lambda item: (recorded.append(item), write(item))
    _loopback_session(plant, old)
    for i in range(1, 6):
        old.send(cmd(i))
    assert [m.seq for m in _drain_loopback(plant)] == [0, 1, 2, 3, 4, 5]
    # kill -9: nothing more from it. The new process, same sender id, seqs from 0, 0.1 s later
    now[0] = 0.1
    new = LoopbackTransport("controller", InboundFilterConfig(peer_sender_id=PLANT_ID), auth=AUTH, clock=clock)
    new.peer, plant.peer = plant, new
    new.send(hb(0))
    assert new.session_auth is not None and plant.handshake.sessions == 2
    new.send(cmd(1))
    assert [(type(m).__name__, m.seq) for m in _drain_loopback(plant)] == [("Heartbeat", 0), ("TorqueCommand", 1)]
    plant.send(hb(0, PLANT_ID, ROLE_PLANT))
    assert type(new.recv(0)) is Heartbeat
    for item in recorded:  # the dead session, replayed: its Hello re-offers, nothing else verifies
        plant._deliver(item)
    assert _drain_loopback(plant) == [] and plant.handshake.sessions == 2 and new.handshake.sessions == 1
    assert plant.rejects == {"mac": len(recorded) - 2}  # all but its two Hellos (its offer and its answer)
    new.send(cmd(2))
    assert [m.seq for m in _drain_loopback(plant)] == [2]


def test_a_serving_plant_rekeys_for_its_next_controller():
    """plant.serve: at the end of a session the plant sends its parting heartbeat and drops the key. The next
    controller pairs under a new key; the last session's traffic verifies in it no more. A controller still in
    session with a plant that is talking ignores a (replayed) offer; once the plant said STOPPING it answers."""
    plant = LoopbackTransport("plant", InboundFilterConfig(peer_sender_id=CTRL_ID), auth=AUTH)
    c1 = LoopbackTransport("controller", InboundFilterConfig(peer_sender_id=PLANT_ID), auth=AUTH)
    _loopback_session(plant, c1)
    recorded = []
    plant_write = plant._write
    plant._write = lambda item: (recorded.append(item), plant_write(item))
    plant.send(hb(0, PLANT_ID, ROLE_PLANT))
    plant.send(state(1))
    c1.send(cmd(1, state_seq=1))
    c1.send(hb(1, status=STATUS_STOPPING))  # the controller leaves
    plant.send(hb(1, PLANT_ID, ROLE_PLANT, status=STATUS_STOPPING))  # the plant's parting heartbeat
    first = plant.handshake.nonces
    plant.end_session()
    plant._write = plant_write
    assert plant.session_auth is None
    c2 = LoopbackTransport("controller", InboundFilterConfig(peer_sender_id=PLANT_ID), auth=AUTH)
    c2.peer, plant.peer = plant, c2
    c2.send(hb(0))  # the next controller, at once
    assert plant.handshake.nonces not in (None, first) and c2.handshake.nonces == plant.handshake.nonces
    _drain_loopback(plant)
    for item in recorded:
        c2._deliver(item)
    assert c2.recv(0) is None and set(c2.rejects) <= {"mac"}
    plant.send(hb(2, PLANT_ID, ROLE_PLANT))
    assert type(c2.recv(0)) is Heartbeat
    # c1 said STOPPING: it answers no offer any more (a serving plant's offer is not for it)
    offer = Hello(PLANT_ID, 99, ROLE_PLANT, plant.handshake.pending, 0)
    assert c1.handshake.on_hello(offer, CTRL_ID, True) == (None, None)
    # a controller in session whose plant is talking ignores offers; once the plant said STOPPING, it answers
    hs = c2.handshake
    assert hs.on_hello(offer, CTRL_ID, c2.filter.peer_quiet()) == (None, None)
    c2._deliver(codec.encode(hb(3, PLANT_ID, ROLE_PLANT, status=STATUS_STOPPING), c2.session_auth))
    reply, _ = hs.on_hello(offer, CTRL_ID, c2.filter.peer_quiet())
    assert reply is not None and reply.echo == offer.nonce and reply.nonce == hs.nonce


def _drain_loopback(t):
    out = []
    while (m := t.recv(0)) is not None:
        out.append(m)
    return out


@pytest.mark.parametrize("layout", ["classic", "fd"])
def test_can_command_recorded_from_an_earlier_plant_process_does_not_verify(layout):
    """A CAN command carries only its state's 8-bit counter; its MAC covers that state's full seq. Recorded
    answering state B1 + 5 of one plant process, it fails the MAC at the next process, whose state with the
    same counter is B2 + 5 (another random base), and is accepted where it belongs."""
    b1, b2 = 256 * 1000, 256 * 7000  # same low 8 bits: the counters of states b1 + 5 and b2 + 5 match
    ctrl = CanCodec(layout, auth=AUTH)
    frames = ctrl.encode(cmd(1, state_seq=b1 + 5))
    for base, ok in ((b1, True), (b2, False)):
        plant = CanCodec(layout, auth=AUTH)
        plant.encode(state(base + 5))  # the state this plant process sent (its log: counter -> full seq)
        got = None
        try:
            for f in frames:
                got = plant.decode(f, CTRL_ID)
        except DecodeError as e:
            assert not ok and e.reason == "mac"
            continue
        assert ok and type(got) is TorqueCommand and got.state_seq == b1 + 5


def test_a_long_serving_plant_starts_each_session_below_the_can_freshness_range(tmp_path):
    """A controller's CAN codec takes the first state's seq from its 32-bit freshness value: a plant whose seq
    has passed 2**31 (weeks of service) starts its next session at a new random base below 2**30."""
    from plant_emulator.daemon import PlantDaemon

    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "workpiece.length_mm=16"])
    d = PlantDaemon(cfg, tmp_path, state_seq_base=2**32 + 5)
    assert d.seq < 2**30 and d.session_first_seq == d.seq
    kept = PlantDaemon(cfg, tmp_path, state_seq_base=2**31 - 10)
    assert kept.seq == 2**31 - 10  # below the limit the seqs go on
    for layout in ("classic", "fd"):  # a fresh controller codec gets the full seq of either right
        for seq in (d.seq, kept.seq):
            tx, rx = CanCodec(layout, auth=AUTH), CanCodec(layout, auth=AUTH)
            got = None
            for f in tx.encode(state(seq)):
                got = rx.decode(f, PLANT_ID)
            assert got.seq == seq
