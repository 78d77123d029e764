"""The authenticated wire against a running pair: 20,000 fuzzed frames from a third Zenoh session (loopback, scouting
off) on the command and heartbeat keys, made from commands and heartbeats signed with the session's key (flips
behind a fixed CRC, random tags, truncation, random bytes, plain replays). Every one rejected and counted,
none applied, the run finishes ok and its physics is the offline simulation's exactly. The pair runs in
lockstep with the controller paused (SIGSTOP) during the fuzz: the plant waits for its command, so every
fuzzed frame arrives mid-run however slow this host is."""

from __future__ import annotations

import importlib.util
import random
import time

import numpy as np
import pytest
import zenoh
from conftest import ROOT, free_port
from test_live import LOCKSTEP, assert_arm_safe, assert_is_the_simulator, make_pairs
from test_wire_rejects import session_key

from protocol import codec
from protocol.keys import rig_keys
from protocol.messages import ROLE_CONTROLLER, STATUS_RUNNING, Heartbeat, TorqueCommand
from protocol.zenoh_transport import ZenohConfig

N_FRAMES = 20_000
MARK = 123.456

pytestmark = pytest.mark.slow


@pytest.fixture
def pairs(tmp_path):
    yield from make_pairs(tmp_path)


def _bench():
    spec = importlib.util.spec_from_file_location("bench_security", ROOT / "bench" / "bench_security.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fuzz_20000_frames_against_a_running_pair(pairs):
    pair = pairs(common=[*LOCKSTEP, "scenario.passes=20", "transport.lockstep_timeout_s=120"])
    pair.wait_running()
    pair.pause_controller()  # the plant waits mid-run while the intruder connects (however long that takes)
    ctrl_id = pair.cfg.transport.controller_sender_id
    auth = session_key(pair.plant.text())  # a holder of the run key who saw the handshake (its nonces)
    now = time.monotonic_ns()
    signed = [
        codec.encode(TorqueCommand(ctrl_id, 3, 3, 0, now, (MARK, -MARK), 0.0, 0), auth),  # replayed: seq passed
        codec.encode(Heartbeat(ctrl_id, 2, now, ROLE_CONTROLLER, STATUS_RUNNING, extra={"status": "ok"}), auth),
    ]
    frames = list(_bench().zenoh_frames(signed, random.Random(13), N_FRAMES))
    zc = ZenohConfig(connect_endpoints=[f"tcp/127.0.0.1:{pair.port}"], connect_timeout_s=30.0)
    keys = rig_keys(zc.prefix, zc.rig)
    session = zenoh.open(zc.to_zenoh_config("controller"))
    try:
        # BLOCK: on a loaded machine the default (DROP) loses a fifth of them on the way
        pubs = [session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (keys.command, keys.heartbeat_controller)]
        deadline = time.monotonic() + 10.0
        while not all(p.matching_status.matching for p in pubs) and time.monotonic() < deadline:
            time.sleep(0.01)
        # in bursts of 2000 with the controller paused (the plant receives them while it waits for its
        # command), the pair running a moment between them: mid-run, and no pause near Zenoh's lease
        for i, item in enumerate(frames):
            pubs[i % 2].put(item)
            if i % 2000 == 1999:
                assert pair.plant.proc.poll() is None, f"the run ended after {i + 1} fuzzed frames"
                pair.resume_controller()
                time.sleep(0.02)
                pair.pause_controller()
        time.sleep(0.2)  # the last ones through the plant's receive path
    finally:
        pair.resume_controller()
        session.close()
    assert pair.wait() == (0, 0), pair.plant.text() + pair.controller.text()
    pm, m = pair.plant_metrics(), pair.metrics()
    assert pm["status"] == "ok" and m["status"] == "ok"
    rejects = pm["transport"]["rejects"]
    # every fuzzed frame was rejected and counted, nothing else was rejected
    assert 0.99 * N_FRAMES <= sum(rejects.values()) <= N_FRAMES, rejects
    assert set(rejects) <= {"length", "crc", "version", "mac", "type", "seq", "key", "state"}, rejects
    assert pm["commands"]["future_state_seq"] == 0
    ts = assert_arm_safe(pair)
    for c in ("tau1", "tau2"):
        assert not np.any(np.isclose(np.abs(ts[c]), MARK, atol=1e-6))
    assert pm["timing"]["cycles"] == round(20 * pair.cfg.pass_duration_s / pair.cfg.control.period_s)
    # the physics of an unfuzzed run: the offline simulator's
    assert_is_the_simulator(pm, pair.cfg, ts)
    assert "forged" in pair.plant.text()  # the stop line names what happened


def test_a_recorded_live_session_replayed_into_the_next_one_drives_nothing_and_stops_nothing(pairs):
    """Two runs under the same run key (a service's): a third Zenoh session records every message of the first
    run (states, commands, heartbeats of both sides, on every key of the rig) and publishes all of it again,
    on the same keys, while the second run goes on. Each run has its own session key: every replayed message
    fails its MAC at the side it reaches, the second run finishes ok with the simulator's physics, and its
    session key never changed. Both runs in lockstep (the real wire, no deadline): the flood of replayed
    messages loads the host, and what is tested is what they drive, not how fast the host answers."""
    keys = rig_keys(ZenohConfig().prefix, ZenohConfig().rig)
    recorded: list[tuple[str, bytes]] = []

    def record(sample) -> None:
        recorded.append((str(sample.key_expr), sample.payload.to_bytes()))

    # peers route nothing: one spy the controller dials as well (the controller's messages), one that dials
    # the plant (the plant's)
    plant_port, spy_port = free_port(), free_port()
    spies = [zenoh.open(ZenohConfig(listen_endpoints=[f"tcp/127.0.0.1:{spy_port}"], connect_endpoints=[])
                        .to_zenoh_config("plant"))]
    try:
        spies[0].declare_subscriber(keys.all, record)
        first = pairs(common=[*LOCKSTEP, "scenario.passes=2"], name="first",
                      plant=[f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{plant_port}]"],
                      controller=[f"transport.zenoh.connect_endpoints=[tcp/127.0.0.1:{plant_port},"
                                  f"tcp/127.0.0.1:{spy_port}]"])  # fmt: skip
        assert first.plant.wait_notice("READY=1", 30.0), first.plant.text()
        spies.append(zenoh.open(ZenohConfig(connect_endpoints=[f"tcp/127.0.0.1:{plant_port}"],
                                            connect_timeout_s=10.0).to_zenoh_config("controller")))
        spies[1].declare_subscriber(keys.all, record)
        assert first.wait() == (0, 0), first.plant.text() + first.controller.text()
    finally:
        for spy in spies:
            spy.close()
    by_key = {k: sum(1 for kk, _ in recorded if kk == k) for k in (keys.state, keys.command)}
    assert min(by_key.values()) > 1000, by_key  # the run's states and commands, recorded

    # the replayer: dialled by the second controller, dialling the second plant (it reaches both)
    plant_port, spy_port = free_port(), free_port()
    session = zenoh.open(ZenohConfig(listen_endpoints=[f"tcp/127.0.0.1:{spy_port}"], connect_endpoints=[])
                         .to_zenoh_config("plant"))
    to_plant_session = None
    try:
        second = pairs(common=[*LOCKSTEP, "scenario.passes=10"], name="second",
                       plant=[f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{plant_port}]"],
                       controller=[f"transport.zenoh.connect_endpoints=[tcp/127.0.0.1:{plant_port},"
                                   f"tcp/127.0.0.1:{spy_port}]"])  # fmt: skip
        second.wait_ready()
        to_plant_session = zenoh.open(ZenohConfig(connect_endpoints=[f"tcp/127.0.0.1:{plant_port}"],
                                                  connect_timeout_s=10.0).to_zenoh_config("controller"))
        into_plant = {keys.command, keys.heartbeat_controller}
        pubs = {k: (to_plant_session if k in into_plant else session).declare_publisher(
                    k, congestion_control=zenoh.CongestionControl.BLOCK) for k in {k for k, _ in recorded}}
        deadline = time.monotonic() + 5.0
        while not all(p.matching_status.matching for p in pubs.values()) and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.3)  # inside the run
        for i, (k, payload) in enumerate(recorded):
            pubs[k].put(payload)
            if i % 200 == 199:
                time.sleep(0.005)
                assert second.plant.proc.poll() is None, f"the run ended after {i + 1} replayed messages"
    finally:
        for s in (to_plant_session, session):
            if s is not None:
                s.close()
    assert second.wait() == (0, 0), second.plant.text() + second.controller.text()
    pm, m = second.plant_metrics(), second.metrics()
    assert pm["status"] == "ok" and m["status"] == "ok"
    to_plant = sum(1 for k, _ in recorded if k in (keys.command, keys.heartbeat_controller))
    to_ctrl = sum(1 for k, _ in recorded if k in (keys.state, keys.heartbeat_plant))
    for side, n in ((pm, to_plant), (m, to_ctrl)):
        rejects = side["transport"]["rejects"]
        assert set(rejects) <= {"mac"}, rejects  # (the recorded Hellos, if any, are answered, not rejected)
        assert 0.95 * n <= rejects.get("mac", 0) <= n, (n, rejects)
    for log in (second.plant.text(), second.controller.text()):
        assert len([ln for ln in log.splitlines() if "session key" in ln and "taken" in ln]) == 1, log[-3000:]
    assert pm["commands"]["future_state_seq"] == 0
    assert_arm_safe(second)
    assert pm["timing"]["cycles"] == round(10 * second.cfg.pass_duration_s / second.cfg.control.period_s)
    assert_is_the_simulator(pm, second.cfg)  # nothing replayed changed a thing
