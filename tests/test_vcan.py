"""Real SocketCAN: two processes exchange state/command frames on vcan0 through CanTransport.

Needs a vcan0 interface (mtu 72): run inside the QEMU harness, e.g.
    tools/vcan_harness.sh pytest -m vcan tests/test_vcan.py -q
Inside TCG QEMU everything is ~30x slower, so the exchange runs at ~100 Hz for ~2 s; the same test runs
natively at the same rate on any Linux with vcan0.

Checked: the controller process receives every state the plant sent (minus deliberately skipped seqs,
counted as lost), answers each with a command; frames injected with a raw python-can bus (unknown id,
bad DLC, replayed frames, a wrong counter) are rejected and counted under their reasons; a
`candump -L vcan0` capture, decoded with the DBC (cantools), holds exactly the frames sent and the last
state values sent.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _has_vcan0() -> bool:
    try:
        return "vcan0" in [n for _, n in socket.if_nameindex()]
    except OSError:
        return False


pytestmark = [
    pytest.mark.vcan,
    pytest.mark.slow,
    pytest.mark.skipif(not _has_vcan0(), reason="no vcan0 here (kernel without CAN): run tools/vcan_harness.sh"),
]

RATE_HZ = 100.0
N_STATES = 200
SKIPPED = {50, 51, 52}  # seqs the plant never sends: the controller counts them as lost

_CONTROLLER = textwrap.dedent(
    """
    import json, sys, time
    from protocol.can_transport import CanConfig, CanTransport
    from protocol.transport import InboundFilterConfig
    from protocol.messages import *
    layout, t_max = sys.argv[1], float(sys.argv[2])
    ctrl = CanTransport("controller", CanConfig(interface="socketcan", channel="vcan0", layout=layout),
                        InboundFilterConfig(rx_queue_len=4096))
    print("READY", flush=True)
    n, last, seq, t_hb, t_end = 0, None, 0, 0.0, time.monotonic() + t_max
    while time.monotonic() < t_end:
        now = time.monotonic()
        if now >= t_hb:
            ctrl.send(Heartbeat(22, seq, time.monotonic_ns(), ROLE_CONTROLLER, STATUS_RUNNING))
            seq += 1
            t_hb = now + 0.1
        m = ctrl.recv(0.02)
        if type(m) is JointState:
            n += 1
            last = m
            ctrl.send(TorqueCommand(22, n, m.seq, m.send_time_ns, time.monotonic_ns(), (0.001 * m.seq, -1.0)))
            if m.flags & FLAG_DONE:
                break
    time.sleep(0.3)
    out = {"states": n, "last_seq": last and last.seq, "last_q": last and list(last.q),
           "last_force": last and list(last.force_N), "rejects": ctrl.rejects, "stats": ctrl.codec_stats}
    ctrl.close()
    print(json.dumps(out), flush=True)
    """
)


def _state(seq: int, done: bool = False):
    from protocol.messages import FLAG_DONE, JointState

    return JointState(11, seq, seq * 10_000_000, time.monotonic_ns(), (0.001 * seq, -0.5 + 0.0001 * seq),
                      (0.01, -0.02), (50.0 + 0.01 * seq, -20.0), FLAG_DONE if done else 0)  # fmt: skip


def _parse_candump(path: Path) -> list[tuple[int, bytes]]:
    """`candump -L` lines: (ts) vcan0 ID#DATA (classic) or ID##<flags>DATA (FD)."""
    frames = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) < 3:
            continue
        ident, _, rest = parts[2].partition("#")
        if rest.startswith("#"):
            rest = rest[2:]  # FD: one hex digit of flags (BRS/ESI) after "##"
        frames.append((int(ident, 16), bytes.fromhex(rest)))
    return frames


@pytest.mark.parametrize("layout", ["fd", "classic"])
def test_two_processes_on_vcan0(layout, tmp_path):
    import can

    from protocol.can_codec import CanCodec, load_dbc
    from protocol.can_transport import CanConfig, CanTransport
    from protocol.messages import ROLE_PLANT, STATUS_RUNNING, Heartbeat, TorqueCommand
    from protocol.transport import InboundFilterConfig

    dump_path = tmp_path / "candump.log"
    dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=dump_path.open("w"), stderr=subprocess.PIPE)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    ctrl = subprocess.Popen([sys.executable, "-c", _CONTROLLER, layout, "90"], cwd=REPO, text=True, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    try:
        assert ctrl.stdout.readline().strip() == "READY", ctrl.stderr.read()
        plant = CanTransport("plant", CanConfig(interface="socketcan", channel="vcan0", layout=layout),
                             InboundFilterConfig(rx_queue_len=4096))
        raw = can.Bus(interface="socketcan", channel="vcan0", fd=True)
        forger = CanCodec(layout)  # encodes frames exactly like the plant's codec
        sent_frames: list[tuple[int, bytes]] = []
        injected: list[tuple[int, bytes]] = []

        def inject(frame):
            raw.send(frame)
            injected.append((frame.arbitration_id, bytes(frame.data)))

        commands = []
        # Pair first: heartbeats until the controller's heartbeat is accepted.
        hb_seq = 0
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            plant.send(Heartbeat(11, hb_seq, time.monotonic_ns(), ROLE_PLANT, STATUS_RUNNING))
            hb_seq += 1
            if plant.wait_for_peer(0.1) and hb_seq >= 3:  # a few, so the controller pairs as well
                break
        assert plant.wait_for_peer(0.0), "no controller heartbeat"
        period = 1.0 / RATE_HZ
        t_next = time.monotonic()
        replay_frames = []
        for seq in range(1, N_STATES + 1):
            if seq in SKIPPED:
                continue
            msg = _state(seq, done=seq == N_STATES)
            plant.send(msg)
            frames = forger.encode(msg)
            sent_frames += [(f.arbitration_id, bytes(f.data)) for f in frames]
            if seq == 100:
                replay_frames = frames
                for f in frames:  # replay: every frame repeats the last accepted counter
                    inject(f)
            if seq == 120:  # unknown id, bad DLC, and a counter far outside the window
                inject(can.Message(arbitration_id=0x3FF, data=bytes(8), is_extended_id=False))
                inject(can.Message(arbitration_id=frames[0].arbitration_id, data=bytes(frames[0].data)[:3],
                                   is_extended_id=False, is_fd=frames[0].is_fd))  # fmt: skip
                inject(CanCodec(layout).encode(_state(seq + 100))[0])
            m = plant.recv(0.0)
            while m is not None:
                if type(m) is TorqueCommand:
                    commands.append(m)
                m = plant.recv(0.0)
            t_next += period
            time.sleep(max(0.0, t_next - time.monotonic()))
        out_line, err = ctrl.communicate(timeout=120)
        t_end = time.monotonic() + 5
        while time.monotonic() < t_end:
            m = plant.recv(0.1)
            if m is None:
                break
            if type(m) is TorqueCommand:
                commands.append(m)
        plant.close()
        raw.shutdown()
    finally:
        if ctrl.poll() is None:
            ctrl.kill()
        time.sleep(0.5)
        dump.send_signal(signal.SIGINT)
        dump.wait(timeout=10)

    assert ctrl.returncode == 0, err
    res = json.loads(out_line.strip().splitlines()[-1])
    n_sent = N_STATES - len(SKIPPED)
    assert res["states"] == n_sent, res
    assert res["last_seq"] == N_STATES
    last = _state(N_STATES)
    assert res["last_q"] == pytest.approx(list(last.q), abs=1e-6)
    assert res["last_force"] == pytest.approx(list(last.force_N), abs=0.01)
    assert res["stats"]["lost"] == len(SKIPPED)
    expect = {"counter": len(replay_frames) + 1, "unknown_id": 1, "dlc": 1}
    assert res["rejects"] == expect
    # every state got its command back; the plant rebuilt state_seq from the 8-bit counter echo
    assert [c.state_seq for c in commands] == [s for s in range(1, N_STATES + 1) if s not in SKIPPED]

    # candump capture decoded with the DBC: exactly the frames sent (plant, injected) plus the
    # controller's commands and heartbeats; last state values as sent.
    captured = _parse_candump(dump_path)
    db = load_dbc()
    state_ids = {f.frame_id for f in CanCodec(layout)._groups["state"]}
    cmd_ids = {f.frame_id for f in CanCodec(layout)._groups["command"]}
    cap_states = [(i, d) for i, d in captured if i in state_ids]
    sent_states = [(i, d) for i, d in sent_frames + injected if i in state_ids]
    assert sorted(cap_states) == sorted(sent_states)
    assert sum(1 for i, _ in captured if i in cmd_ids) == len(cmd_ids) * n_sent
    assert (0x3FF, bytes(8)) in captured
    whole = [(i, d) for i, d in cap_states if len(d) == db.get_message_by_frame_id(i).length]
    last_frames = [(i, d) for i, d in whole if db.get_message_by_frame_id(i).decode(d)["Counter"] == N_STATES % 256]
    values: dict = {}
    for i, d in last_frames:
        values.update(db.get_message_by_frame_id(i).decode(d))
    assert values["Q1"] == pytest.approx(last.q[0], abs=1e-6) and values["Fx"] == pytest.approx(last.force_N[0])
