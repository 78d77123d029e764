"""Bad input on the wire against a running plant: a raw Zenoh publisher on the command key sends each
kind (wrong version, wrong length, NaN/inf, out-of-range torque, a replayed seq, a second controller's
sender id, a huge seq) while the real controller runs the scenario. Every one is rejected and counted in
plant_metrics.json, none is applied, the plant finishes the run, and the rejections are logged
rate-limited. The publisher signs them with the session's key (a holder of the run key who saw the
handshake: the nonces travel in clear, here read from the plant's log; the checks behind the MAC hold even
against it), and also sends commands without a tag, with another key, and with the run key itself (rejected
as "mac": outside the handshake the run key signs nothing).
"""

from __future__ import annotations

import math
import os
import re
import struct
import time
import zlib

import numpy as np
import pytest
import zenoh
from test_live import LOCKSTEP, assert_arm_safe, assert_is_the_simulator, make_pairs

from protocol import codec
from protocol.keys import rig_keys
from protocol.messages import TorqueCommand
from protocol.security import KEY_PATH_ENV, Authenticator, load_key
from protocol.zenoh_transport import ZenohConfig

MARK = 123.456  # torque value of every forged command: it must never show up among the applied torques
N_EACH = 5
REASONS = ("version", "length", "nonfinite", "range", "seq", "sender", "window", "mac", "state")


@pytest.fixture
def pairs(tmp_path):
    yield from make_pairs(tmp_path)


def session_key(plant_log: str) -> Authenticator:
    """The pair's session key, from the run key and the nonces of the plant's last session line."""
    nonces = re.findall(r"session key \d+ taken \(nonces plant ([0-9a-f]+), controller ([0-9a-f]+)\)", plant_log)
    assert nonces, "no session line in the plant's log"
    run_key = Authenticator(load_key(os.environ[KEY_PATH_ENV]))  # the run key of the pair (tests/conftest.py)
    return run_key.session(int(nonces[-1][0], 16), int(nonces[-1][1], 16))


def forged_payloads(controller_id: int, state_seq: int, auth: Authenticator) -> dict[str, list[bytes]]:
    """Each kind of bad command, N_EACH times, signed with `auth` (the session's key). They answer a state the
    plant sent (`state_seq`: states are public), so that each reaches the check it is made for; the "state"
    ones answer a state never sent."""
    other = Authenticator(bytes(32))
    run_key = Authenticator(load_key(os.environ[KEY_PATH_ENV]))
    tag = codec.TAG_BYTES

    def seal(body: bytes) -> bytes:  # CRC + tag over whatever the body is
        body = body + struct.pack("<I", zlib.crc32(body))
        return body + auth.tag(2, body, tag)

    def cmd(sender=controller_id, seq=2**40, tau=(MARK, -MARK), key=auth, answers=state_seq):
        return codec.encode(TorqueCommand(sender, seq, answers, 0, time.monotonic_ns(), tau, 0.0, 0), key)

    out: dict[str, list[bytes]] = {k: [] for k in REASONS}
    for i in range(N_EACH):
        good = cmd(seq=2**40 + i)
        wrong_version = bytearray(good[: -4 - tag])
        wrong_version[2] ^= 0x7F  # another protocol version (the tag flag kept), with a valid CRC and tag
        out["version"].append(seal(bytes(wrong_version)))
        out["length"].append(seal(good[: -4 - tag - 3 - i]))  # truncated body, CRC and tag over what is there
        out["nonfinite"].append(cmd(seq=2**40 + i, tau=(math.nan, 0.0) if i % 2 else (math.inf, MARK)))
        out["range"].append(cmd(seq=2**40 + i, tau=(1.0e4, MARK)))  # |tau| above transport.inbound.tau_max_Nm
        out["seq"].append(cmd(seq=i))  # a replay: seq long passed by the real controller
        out["sender"].append(cmd(sender=controller_id + 7, seq=i))  # a second controller
        out["window"].append(cmd(seq=2**63 + 2 * i))  # a huge seq: must lock nobody out
        out["mac"].append(cmd(seq=2**40 + i, key=(None, other, run_key)[i % 3]))
        out["state"].append(cmd(seq=2**41 + i, answers=10**12 + i))  # MAC-valid, answering no state sent
    return out


def test_bad_commands_are_rejected_counted_never_applied(pairs):
    pair = pairs(common=[*LOCKSTEP, "scenario.passes=20", "transport.lockstep_timeout_s=120"])
    pair.wait_running()
    pair.pause_controller()  # lockstep: the plant waits mid-run while the intruder connects, however slow
    zc = ZenohConfig(connect_endpoints=[f"tcp/127.0.0.1:{pair.port}"], connect_timeout_s=30.0)
    session = zenoh.open(zc.to_zenoh_config("controller"))
    try:
        keys = rig_keys(zc.prefix, zc.rig)
        seen: list[int] = []  # state seqs (the header is in clear: reading a seq needs no key)
        sub = session.declare_subscriber(keys.state,
                                         lambda s: seen.append(codec._HEAD.unpack_from(s.payload.to_bytes())[4]))
        pub = session.declare_publisher(keys.command)
        deadline = time.monotonic() + 10.0
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        assert pub.matching_status.matching
        pair.resume_controller()  # a few states, to answer one the plant really sent
        while not seen and time.monotonic() < deadline:
            time.sleep(0.001)
        pair.pause_controller()
        assert seen, "no state seen"
        sub.undeclare()
        payloads = forged_payloads(pair.cfg.transport.controller_sender_id, seen[-1], session_key(pair.plant.text()))
        for i in range(N_EACH):
            for items in payloads.values():
                pub.put(items[i])
            time.sleep(0.01)
        time.sleep(0.2)
        assert pair.plant.proc.poll() is None  # still running
    finally:
        pair.resume_controller()
        session.close()

    assert pair.wait() == (0, 0), pair.plant.text() + pair.controller.text()
    pm = pair.plant_metrics()
    assert pm["status"] == "ok"
    rejects = pm["transport"]["rejects"]
    for reason in REASONS:
        assert rejects.get(reason, 0) == N_EACH, (reason, rejects)
    # nothing forged got through the filter to the plant's own checks, nothing was applied
    assert pm["commands"]["future_state_seq"] == 0
    ts = assert_arm_safe(pair)
    for c in ("tau1", "tau2"):
        assert not np.any(np.isclose(np.abs(ts[c]), MARK, atol=1e-6))
    assert pm["timing"]["cycles"] == round(20 * pair.cfg.pass_duration_s / pair.cfg.control.period_s)
    assert_is_the_simulator(pm, pair.cfg, ts)  # nothing forged changed a thing
    # logged, rate-limited: at most a first line per reason plus one per second of run
    lines = [ln for ln in pair.plant.text().splitlines() if "rejected" in ln]
    assert 8 <= len(lines) <= 8 * 4
