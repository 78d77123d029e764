"""Fuzz campaigns against the authenticated receive paths, and the cost of the MAC per message.

    .venv/bin/python bench/bench_security.py                     # 1,000,000 frames per transport (minutes)
    .venv/bin/python bench/bench_security.py --frames 20000      # what tests/test_security.py runs

Campaigns (in-process, no network): a receiver paired with its peer (one genuine heartbeat), having
accepted the valid messages once, gets N frames made from those authenticated messages (commands with a
marker torque, heartbeats, states) by random bytes, bit flips, bit flips behind a recomputed CRC (only
the MAC can tell), truncation / extension, random tags; for CAN random ids, random data of the right
length, flipped bytes, foreign ids. Zenoh: the whole Transport receive path (codec + InboundFilter +
queue); CAN: the CanCodec (reassembly, counter, MAC). Every frame must be rejected and counted, none may
come out as a message.

MAC cost: timeit of encode / decode with and without the tag (per message, microseconds, min of 25 repeats).
The last line of output is one JSON object with everything.
"""

from __future__ import annotations

import argparse
import json
import random
import struct
import sys
import time
import timeit
import zlib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import can  # noqa: E402

from protocol import codec  # noqa: E402
from protocol.can_codec import CanCodec  # noqa: E402
from protocol.codec import DecodeError  # noqa: E402
from protocol.loopback import LoopbackTransport  # noqa: E402
from protocol.messages import ROLE_CONTROLLER, STATUS_RUNNING, Heartbeat, JointState, TorqueCommand  # noqa: E402
from protocol.security import Authenticator, generate_key  # noqa: E402
from protocol.transport import InboundFilterConfig  # noqa: E402

CTRL_ID, PLANT_ID = 2, 1
MARK = 123.456


def _messages():
    cmd = TorqueCommand(CTRL_ID, 5, 5, 0, time.monotonic_ns(), (MARK, -MARK), 0.0, 0)
    hb = Heartbeat(CTRL_ID, 9, time.monotonic_ns(), ROLE_CONTROLLER, STATUS_RUNNING, extra={"status": "ok"})
    js = JointState(PLANT_ID, 3, 3_000_000, time.monotonic_ns(), (0.1, 0.2), (0.0, 0.1), (60.0, 1.0))
    return cmd, hb, js


def zenoh_frames(valid: list[bytes], rng: random.Random, n: int):
    tag = codec.TAG_BYTES
    for i in range(n):
        base = bytearray(rng.choice(valid))
        kind = i % 5
        if kind == 0:
            yield rng.randbytes(rng.randrange(0, 120))
        elif kind == 1:  # flip bytes
            for _ in range(rng.randrange(1, 4)):
                base[rng.randrange(len(base))] ^= rng.randrange(1, 256)
            yield bytes(base)
        elif kind == 2:  # flip, then fix the CRC: only the MAC can tell
            crc_at = len(base) - tag - 4
            base[rng.randrange(crc_at)] ^= rng.randrange(1, 256)
            base[crc_at : crc_at + 4] = struct.pack("<I", zlib.crc32(base[:crc_at]))
            yield bytes(base)
        elif kind == 3:  # truncate / extend
            yield bytes(base[: rng.randrange(len(base))]) if rng.random() < 0.5 else bytes(base) + b"\0" * 3
        else:  # a random tag
            yield bytes(base[:-tag]) + rng.randbytes(tag)


def zenoh_campaign(n: int, seed: int = 13, key: bytes | None = None) -> dict:
    auth = Authenticator(key or generate_key())
    rx = LoopbackTransport("plant", InboundFilterConfig(peer_sender_id=CTRL_ID), auth=auth)  # no peer
    auth = rx.adopt_session(1, 2)  # the messages of one session (protocol.session), as a handshake makes it
    rx._deliver(codec.encode(Heartbeat(CTRL_ID, 0, 0, ROLE_CONTROLLER, STATUS_RUNNING), auth))
    assert rx.recv(0) is not None
    valid = [codec.encode(m, auth) for m in _messages()]
    for item in valid:  # genuine and fresh: accepted once here, so the campaign's copies are replays
        rx._deliver(item)
    while rx.recv(0) is not None:
        pass
    before = dict(rx.rejects)  # (the state: a plant never receives one)
    t0 = time.perf_counter()
    errors = 0
    for item in zenoh_frames(valid, random.Random(seed), n):
        try:
            rx._deliver(item)
        except Exception:  # _deliver must never raise
            errors += 1
    dt = time.perf_counter() - t0
    applied = 0
    while rx.recv(0) is not None:
        applied += 1
    rejects = {k: v - before.get(k, 0) for k, v in rx.rejects.items() if v - before.get(k, 0)}
    return {"frames": n, "applied": applied, "exceptions": errors, "counted": sum(rejects.values()),
            "rejects": rejects, "us_per_frame": round(dt / n * 1e6, 2)}  # fmt: skip


def can_campaign(layout: str, n: int, seed: int = 13, key: bytes | None = None) -> dict:
    auth = Authenticator(key or generate_key())
    rng = random.Random(seed)
    rx, tx = CanCodec(layout, auth=auth), CanCodec(layout, auth=auth)
    incomplete = []
    rx.on_reject = lambda reason, detail: incomplete.append(reason)
    for f in tx.encode(Heartbeat(CTRL_ID, 0, 0, ROLE_CONTROLLER, STATUS_RUNNING)):
        rx.decode(f, CTRL_ID)
    cmd, hb, js = _messages()
    rx.encode(JointState(PLANT_ID, cmd.state_seq, 0, 0, (0.1, 0.2), (0.0, 0.1), (60.0, 1.0)))  # what cmd answers
    valid = tx.encode(cmd) + tx.encode(hb) + CanCodec(layout, auth=auth).encode(js)
    for f in valid:  # genuine and fresh: accepted once here, so the campaign's copies are replays
        rx.decode(f, CTRL_ID)
    ids = sorted(rx.frame_ids())
    rejects: dict[str, int] = {}
    applied = errors = pending = 0
    t0 = time.perf_counter()
    for i in range(n):
        base = rng.choice(valid)
        data = bytearray(base.data)
        kind = i % 4
        arb = base.arbitration_id
        if kind == 0:
            data[rng.randrange(len(data))] ^= rng.randrange(1, 256)
        elif kind == 1:
            arb, data = rng.choice(ids), bytearray(rng.randbytes(len(data)))
        elif kind == 2:
            arb = rng.choice(ids)
        else:
            arb = rng.randrange(0x800)
        frame = can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=False, is_fd=base.is_fd, check=False)
        try:
            if rx.decode(frame, CTRL_ID) is not None:
                applied += 1
            else:
                pending += 1  # stored in an incomplete set: counted when that set is discarded
        except DecodeError as e:
            rejects[e.reason] = rejects.get(e.reason, 0) + 1
        except Exception:
            errors += 1
    dt = time.perf_counter() - t0
    return {"frames": n, "applied": applied, "exceptions": errors, "counted": sum(rejects.values()),
            "held_in_incomplete_sets": pending, "incomplete_sets_discarded": len(incomplete),
            "rejects": rejects, "restarts": rx.stats["restarts"], "resyncs": rx.stats["resyncs"],
            "us_per_frame": round(dt / n * 1e6, 2)}  # fmt: skip


def _best_us(stmt, number: int) -> float:
    # min over many short repeats: robust to preemption on a shared machine
    return round(min(timeit.repeat(stmt, number=max(1, number // 25), repeat=25)) / max(1, number // 25) * 1e6, 3)


def mac_cost(loops: int) -> dict:
    auth = Authenticator(generate_key())
    cmd, hb, js = _messages()
    plain, tagged = codec.encode(cmd), codec.encode(cmd, auth)
    fd_tx, fd_auth_tx = CanCodec("fd"), CanCodec("fd", auth=auth)
    fd_rx = CanCodec("fd", auth=auth)
    fd_rx.encode(js)  # the state the commands answer (a plant verifies a command against its own states)
    seq = iter(range(1, 10**9))

    def fd_decode():  # a fresh seq every call: a realistic, accepted stream
        s = next(seq)
        for f in fd_auth_tx.encode(TorqueCommand(CTRL_ID, s, js.seq, 0, 0, (1.0, 2.0), 0.0, 0)):
            fd_rx.decode(f, CTRL_ID)

    out = {
        "blake2s_8B_tag_72B": _best_us(lambda: auth.tag(ROLE_CONTROLLER, plain), loops),
        "zenoh_encode_plain": _best_us(lambda: codec.encode(cmd), loops),
        "zenoh_encode_tag": _best_us(lambda: codec.encode(cmd, auth), loops),
        "zenoh_decode_plain": _best_us(lambda: codec.decode(plain), loops),
        "zenoh_decode_verify": _best_us(lambda: codec.decode(tagged, auth), loops),
        "can_fd_encode_plain": _best_us(lambda: fd_tx.encode(cmd), loops // 4),
        "can_fd_encode_tag": _best_us(lambda: fd_auth_tx.encode(cmd), loops // 4),
        "can_fd_encode_decode_verify": _best_us(fd_decode, loops // 4),
    }
    out["zenoh_tag_extra"] = round(out["zenoh_encode_tag"] - out["zenoh_encode_plain"], 3)
    out["zenoh_verify_extra"] = round(out["zenoh_decode_verify"] - out["zenoh_decode_plain"], 3)
    out["can_fd_tag_extra"] = round(out["can_fd_encode_tag"] - out["can_fd_encode_plain"], 3)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000, help="frames per transport campaign")
    ap.add_argument("--mac-loops", type=int, default=200_000, help="timeit loops per MAC figure")
    ap.add_argument("--seed", type=int, default=13)
    a = ap.parse_args(argv)
    res = {"zenoh": zenoh_campaign(a.frames, a.seed)}
    print(f"zenoh: {res['zenoh']}", file=sys.stderr)
    for layout in ("fd", "classic"):
        res[f"can_{layout}"] = can_campaign(layout, a.frames, a.seed)
        print(f"can {layout}: {res[f'can_{layout}']}", file=sys.stderr)
    res["mac_us"] = mac_cost(a.mac_loops)
    print(f"MAC cost per message (us, min of 25 repeats): {res['mac_us']}", file=sys.stderr)
    ok = all(res[k]["applied"] == 0 and res[k]["exceptions"] == 0 for k in ("zenoh", "can_fd", "can_classic"))
    print(json.dumps(res))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
