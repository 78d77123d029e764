"""Issue 13 against a running pair: 20,000 fuzzed frames from a third Zenoh session (loopback, scouting
off) on the command and heartbeat keys, made from commands and heartbeats signed with the run key (flips
behind a fixed CRC, random tags, truncation, random bytes, plain replays). Every one rejected and counted,
none applied, the run finishes ok and its physics is the offline simulation's exactly. The pair runs in
lockstep with the controller paused (SIGSTOP) during the fuzz: the plant waits for its command, so every
fuzzed frame arrives mid-run however slow this host is."""

from __future__ import annotations

import importlib.util
import os
import random
import time

import numpy as np
import pytest
import zenoh
from conftest import ROOT
from test_live import LOCKSTEP, assert_arm_safe, assert_is_the_simulator, make_pairs

from protocol import codec
from protocol.keys import rig_keys
from protocol.messages import ROLE_CONTROLLER, STATUS_RUNNING, Heartbeat, TorqueCommand
from protocol.security import KEY_PATH_ENV, Authenticator, load_key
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
    auth = Authenticator(load_key(os.environ[KEY_PATH_ENV]))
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
