"""An intruder on a running CAN pair's bus (python-can udp_multicast, inside the pair's network namespace):
it has no key, so it sniffs the real frames and sends N frames made from them: a byte flipped, random data
on a real id, a verbatim replay, random data on a random id. Used by tests/test_can_live.py.

    python tests/can_fuzzer.py --layout fd --frames 20000 --out fuzz.json
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from protocol.can_codec import CanCodec  # noqa: E402
from protocol.can_config import CanConfig  # noqa: E402
from protocol.can_transport import open_bus  # noqa: E402
from protocol.messages import ROLE_CONTROLLER, ROLE_PLANT  # noqa: E402
from protocol.security import Authenticator  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--layout", choices=("classic", "fd"), required=True)
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--wait-s", type=float, default=60.0, help="for the frames of both nodes")
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--spread-s", type=float, default=2.0, help="send the frames over this long (at least)")
    args = ap.parse_args()
    rng = random.Random(args.seed)
    bus = open_bus(CanConfig(interface="udp_multicast", layout=args.layout))
    try:
        # wait for the loop itself (frames of both nodes: the plant's heartbeats alone come before the
        # controller has opened its bus, which would then miss the first fuzzed frames)
        roles = [CanCodec(args.layout, auth=Authenticator(bytes(32))).tx_ids(r) for r in (ROLE_PLANT, ROLE_CONTROLLER)]
        deadline = time.monotonic() + args.wait_s
        sniffed: list[can.Message] = []
        while not all(ids & {f.arbitration_id for f in sniffed} for ids in roles) and time.monotonic() < deadline:
            if (f := bus.recv(0.1)) is not None:
                sniffed.append(f)
        t_sniff = time.monotonic() + 0.3  # the pair is running: a moment of its traffic
        while time.monotonic() < t_sniff:
            if (f := bus.recv(0.01)) is not None:
                sniffed.append(f)
        if not all(ids & {f.arbitration_id for f in sniffed} for ids in roles):
            print(f"no traffic of both nodes on the bus within {args.wait_s:g} s", file=sys.stderr)
            return 1
        ids = sorted({f.arbitration_id for f in sniffed})
        sent = {"flip": 0, "random_data": 0, "replay": 0, "random_id": 0}
        by_id: dict[int, int] = {}
        t0 = time.monotonic()
        for i in range(args.frames):
            base = rng.choice(sniffed)
            data, arb, kind = bytearray(base.data), base.arbitration_id, ("flip", "random_data", "replay",
                                                                          "random_id")[i % 4]
            if kind == "flip":
                data[rng.randrange(len(data))] ^= rng.randrange(1, 256)
            elif kind == "random_data":
                arb, data = rng.choice(ids), bytearray(rng.randbytes(len(data)))
            elif kind == "random_id":
                arb, data = rng.randrange(0x800), bytearray(rng.randbytes(len(data)))
            bus.send(can.Message(arbitration_id=arb, data=bytes(data), is_extended_id=False, is_fd=base.is_fd,
                                 bitrate_switch=base.is_fd, check=False))
            sent[kind] += 1
            by_id[arb] = by_id.get(arb, 0) + 1
            # spread over --spread-s rather than one burst; paced by the clock, not by sleeps of 1 ms (which
            # on a loaded host last 10-30 ms each and once stretched the fuzz past the end of the run)
            ahead = t0 + (i + 1) * args.spread_s / args.frames - time.monotonic()
            if ahead > 0.001:
                time.sleep(ahead)
        seconds = time.monotonic() - t0
        # after the last frame: the ids the pair still sends on (both nodes alive, so both read every frame
        # sent before: a frame sent after a node closed its bus would be unaccountable at that node). Our
        # own frames come back to us too (udp_multicast): those queued so far are read and dropped first.
        while bus.recv(0.0) is not None:
            pass
        # until both nodes were heard (a loaded host can stall one for a moment), at most 3 s
        after: set[int] = set()
        t_after = time.monotonic() + 3.0
        while time.monotonic() < t_after and not all(ids & after for ids in roles):
            if (f := bus.recv(0.01)) is not None:
                after.add(f.arbitration_id)
        args.out.write_text(json.dumps({"frames": args.frames, "sent": sent, "by_id": by_id, "sniffed": len(sniffed),
                                        "ids": ids, "ids_after": sorted(after & set(ids)),
                                        "seconds": round(seconds, 2)}))
    finally:
        bus.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
