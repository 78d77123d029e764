"""What the live plant's Python costs when it runs as the live loop runs it: right after the timer's sleep and
spin, against the same call in a hot loop (not a test).

The live cycle starts after a sleep (an hrtimer wake-up) and a spin to the deadline. On this VM the code and
data the cycle touches are then not in the CPU's caches any more, and each piece costs several times its
hot-loop figure. Per piece here: the median of --n calls, each made right after time.sleep(--sleep-us) and
a spin of --spin-us (as hil_core.scheduler.FixedRateTimer does), against the mean of a hot loop; alternated
over --rounds rounds, medians reported. Optionally at SCHED_FIFO 80 and holding /dev/cpu_dma_latency = 0
(--rt, root: what the live daemons hold with configs/case3_1khz_tuned.yaml).

Pieces: an empty Python call; a NamedTuple built by its own __new__ and by tuple.__new__ (the timer's Tick);
the plant's state sent through the loopback transport (MAC on, session key) as send(JointState(...)) and as
send_state(...); the physics kernel's call with n = 0 (its arguments only) and n = 20 (a 1 kHz period); the
kernel's 16 outputs read by ndarray.tolist() and by struct.unpack_from on a held memoryview; try_recv() on an
empty Zenoh RingChannel and the plant's drain on one (ZenohTransport rx=pull recv(0.0); its warmed column
with warm_recv(), what plant.warm_cycle runs); the state's encoding alone (encode_joint_state, session key; and
the encoder of that key send_state keeps, codec.joint_state_encoder), and an alternative to it the plant does
not use: the frame held in a buffer, one numba call writing its send time, flags and CRC32, then
the keyed BLAKE2s tag (compiled_seal: byte-for-byte the codec's, checked at start).

Each piece three ways: the mean of a hot loop; right after the sleep and spin; and right after the sleep and
spin with the piece called once at the spin's start ("warmed in the spin": what plant.warm_cycle does for the
cycle's encoding and kernel call).

The controller's side ('ctl:' pieces): a JointState frame decoded and its tag checked, the configured law on a
state (a law of its own), the command encoded and sealed, send_command through the loopback transport, and the
first three in a row (what control.warm_cycle runs). A fourth column: warmed, then asleep --resleep-us before the
call (the controller blocks in its receive between the warm-up and the state).

    .venv/bin/python bench/bench_cold_calls.py --rounds 3 --rt
    .venv/bin/python bench/bench_cold_calls.py --rounds 3 --n 300 --only ctl: --rt --spin-us 0 --resleep-us 300
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import struct
import sys
import time
from pathlib import Path
from typing import NamedTuple

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

_clock = time.monotonic_ns


class _Tick(NamedTuple):
    index: int
    deadline_ns: int
    lateness_ns: int
    skipped: int


def after_spin_us(fn, n: int, sleep_s: float, spin_ns: int, warm: bool = False, resleep_s: float = 0.0) -> float:
    """Median time of fn() right after a sleep and a spin, us (warm: fn() also called once at the spin's start,
    as plant.warm_cycle runs the cycle's code in the timer's spin; resleep_s > 0: after that call a second sleep
    of this long before the spin, as the controller warms and then blocks in its receive until the state)."""
    out = []
    for _ in range(n):
        time.sleep(sleep_s)
        deadline = _clock() + spin_ns
        if warm:
            getattr(fn, "warm", fn)()  # a piece's own warm-up where it has one (the pull ring's warm_recv)
            if resleep_s > 0.0:
                time.sleep(resleep_s)
                deadline = _clock() + spin_ns
        now = _clock()
        while now < deadline:
            now = _clock()
        t0 = _clock()
        fn()
        out.append(_clock() - t0)
    return statistics.median(out) * 1e-3


def hot_us(fn, n: int = 5000) -> float:
    t0 = _clock()
    for _ in range(n):
        fn()
    return (_clock() - t0) / n * 1e-3


def pieces(config: str = "configs/case3_1khz_tuned.yaml") -> dict:
    import zenoh

    from hil_core.config_load import load_config
    from plant_emulator.plant import PlantData, PlantModel
    from protocol.codec import encode_joint_state, joint_state_encoder
    from protocol.loopback import LoopbackTransport
    from protocol.messages import JointState
    from protocol.security import Authenticator

    cfg = load_config(str(REPO / config), [])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    wp, kernel = data.workpiece, model.kernel
    t = LoopbackTransport("plant", auth=Authenticator(bytes(range(32))))
    t.adopt_session(5, 6)
    unpack = struct.Struct(f"={len(data.s)}d").unpack_from
    view = memoryview(data.s) if model.kernel_name == "compiled" else None
    zc = zenoh.Config()
    for k, v in (("mode", '"peer"'), ("scouting/multicast/enabled", "false"), ("scouting/gossip/enabled", "false"),
                 ("listen/endpoints", "[]")):
        zc.insert_json5(k, v)
    session = zenoh.open(zc)
    ring = session.declare_subscriber("bench/cold", zenoh.handlers.RingChannel(64))
    pull = pull_transport()
    new = tuple.__new__

    seal = compiled_seal(t)
    encoder = joint_state_encoder(t.session_auth)

    def kernel_call(n):
        if data.X is not None:  # compiled: the state arrays packed in one (kernel.plant_period_packed)
            return lambda: kernel(n, 1.0, 2.0, 0.0, 0.0, data.q1, data.q2, data.qd1, data.qd2, data.k, -1, data.s_mm,
                                  model.params, data.X, wp.before, wp.after)
        return lambda: kernel(n, 1.0, 2.0, 0.0, 0.0, data.q1, data.q2, data.qd1, data.qd2, data.k, -1, data.s_mm,
                              model.params, data.s, wp.before, wp.after, data.ds, data.js, data.ss, data.noise,
                              data.ps)

    p = {
        "empty call": lambda: None,
        "NamedTuple(...)": lambda: _Tick(1, 2, 3, 0),
        "tuple.__new__(NamedTuple, ...)": lambda: new(_Tick, (1, 2, 3, 0)),
        "send(JointState(...)), MAC": lambda: t.send(JointState(7, 1, 10**9, 5, (0.1, 0.2), (0.3, 0.4), (1.0, 2.0),
                                                                 0, 1)),
        "send_state(...), MAC": lambda: t.send_state(7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 0, 1),
        f"kernel call, n=0 ({model.kernel_name})": kernel_call(0),
        f"kernel call, n=20 ({model.kernel_name})": kernel_call(20),
        "kernel outputs: tolist()": (lambda: data.s.tolist()) if view is not None else None,
        "kernel outputs: unpack_from(view)": (lambda: unpack(view)) if view is not None else None,
        "zenoh try_recv(), empty ring": ring.try_recv,
        "ZenohTransport rx=pull recv(0.0), empty ring (warmed: warm_recv)": pull,
        "encode_joint_state(...), MAC": lambda: encode_joint_state(7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 0, 1,
                                                                     t.session_auth),
        "joint_state_encoder(key)(...), MAC (send_state's)": lambda: encoder(7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0,
                                                                             2.0, 0, 1),
        "compiled seal (send time, flags, CRC) + MAC": seal,
    }
    p.update(controller_pieces(cfg))
    return {k: v for k, v in p.items() if v is not None}, (session, pull)


def pull_transport():
    """The plant's drain on an empty ring: recv(0.0) of a ZenohTransport with rx=pull (a controller's transport
    paired with it on a loopback port), as the live plant's cycle calls it; its `warm` is warm_recv(), what
    plant.warm_cycle runs in the spin."""
    import socket

    from protocol.zenoh_transport import ZenohConfig, ZenohTransport

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    plant = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], rx="pull"))
    ctrl = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint]))
    assert ctrl.wait_for_peer(5.0) and plant.wait_for_peer(5.0)
    time.sleep(0.2)
    while plant.recv(0.0) is not None:
        pass

    def recv():
        return plant.recv(0.0)

    recv.warm = plant.warm_recv
    recv.transports = (plant, ctrl)  # held open while the bench runs
    return recv


def controller_pieces(cfg) -> dict:
    """The controller's side of a cycle (what it runs between a state's receipt and its command's put): the
    state's frame decoded and its tag checked (codec.decode, session key), the law on a state (a law of its
    own, the configured one), the command encoded and sealed (encode_torque_command), send_command through the
    loopback transport, and the three in a row (decode, law, encode: what control.warm_cycle can warm)."""
    from controller.law import RobotState, make_law
    from protocol import codec
    from protocol.loopback import LoopbackTransport
    from protocol.security import Authenticator

    key = bytes(range(32))
    plant = LoopbackTransport("plant", auth=Authenticator(key))
    plant.adopt_session(5, 6)
    ctl = LoopbackTransport("controller", auth=Authenticator(key))
    ctl.adopt_session(5, 6)
    frame = codec.encode_joint_state(7, 1, 10**9, 5, 0.5, 1.2, 0.01, -0.02, 120.0, 3.0, 0, 1, plant.session_auth)
    auth = ctl.session_auth
    codec.decode(frame, auth, codec.MSG_JOINT_STATE)  # checks the frame's tag once (raises if the keys differ)
    law = make_law(cfg)
    Ts = cfg.control.period_s
    state = RobotState(1.0, 0.5, 1.2, 0.01, -0.02, 120.0, 3.0)

    def encode():
        return codec.encode_torque_command(3, 9, 7, 5, 6, 1.5, -2.5, 0.75, 1, auth)

    def decode():
        return codec.decode(frame, auth, codec.MSG_JOINT_STATE)

    def law_call():
        return law(state, Ts)

    def all_three():
        decode()
        law_call()
        encode()

    return {
        "ctl: decode(JointState), MAC": decode,
        f"ctl: law(state) ({cfg.control.law}, {getattr(law, 'kernel_name', 'python')})": law_call,
        "ctl: encode_torque_command(...), MAC": encode,
        "ctl: send_command(...), MAC, loopback": lambda: ctl.send_command(3, 9, 7, 5, 6, 1.5, -2.5, 0.75, 1),
        "ctl: decode + law + encode": all_three,
    }


def compiled_seal(t):
    """The alternative to encode_joint_state measured here (not used by the plant): the state's frame held in a
    buffer, and per send one numba call that writes the send time and flags into it and its CRC32 (a table
    CRC), then hashlib's keyed BLAKE2s tag over it as the codec makes it. Checked against the codec's bytes."""
    import numba
    import numpy as np

    from protocol import codec
    from protocol.messages import ROLE_PLANT

    n_body = codec._JS.size
    buf = bytearray(n_body + 4)
    codec._JS.pack_into(buf, 0, codec.MAGIC, codec._VERSION_AUTH, codec.MSG_JOINT_STATE, 7, 1, 10**9, 5, 0.1, 0.2,
                        0.3, 0.4, 1.0, 2.0, 0, 1)
    table = np.zeros(256, np.uint32)
    for i in range(256):
        c = i
        for _ in range(8):
            c = (0xEDB88320 ^ (c >> 1)) if c & 1 else c >> 1
        table[i] = c

    @numba.njit
    def seal(b, table, send_ns, flags, n):
        for i in range(8):
            b[24 + i] = (send_ns >> (8 * i)) & 0xFF
        for i in range(4):
            b[80 + i] = (flags >> (8 * i)) & 0xFF
        c = np.uint32(0xFFFFFFFF)
        for i in range(n):
            c = table[(c ^ b[i]) & 0xFF] ^ (c >> 8)
        c ^= np.uint32(0xFFFFFFFF)
        for i in range(4):
            b[n + i] = (c >> (8 * i)) & 0xFF

    arr = np.frombuffer(buf, dtype=np.uint8)
    proto = t.session_auth.prototype(ROLE_PLANT, codec.TAG_BYTES)

    def sealed() -> bytes:
        seal(arr, table, 5, 0, n_body)
        h = proto.copy()
        h.update(buf)
        return bytes(buf) + h.digest()

    want = codec.encode_joint_state(7, 1, 10**9, 5, 0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 0, 1, t.session_auth)
    assert sealed() == want, "the compiled seal's bytes differ from the codec's"
    return sealed


def hold_rt() -> str:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(80))
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(fd, struct.pack("i", 0))  # held while the process lives
        return "SCHED_FIFO 80, cpu_dma_latency 0"
    except OSError as exc:
        return f"rt not held: {exc}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--n", type=int, default=400, help="calls after a spin per piece and round")
    ap.add_argument("--sleep-us", type=float, default=700.0)
    ap.add_argument("--spin-us", type=float, default=200.0)
    ap.add_argument("--resleep-us", type=float, default=50.0,
                    help="the last column: after the warm-up a second sleep of this long (then the spin)")
    ap.add_argument("--rt", action="store_true", help="SCHED_FIFO 80 and /dev/cpu_dma_latency 0 (root)")
    ap.add_argument("--only", default="", help="only the pieces whose name starts with this (e.g. 'ctl:')")
    ap.add_argument("--config", default="configs/case3_1khz_tuned.yaml", help="the config of the plant and the law")
    ap.add_argument("--out", help="write the figures as JSON here")
    a = ap.parse_args()
    rt = hold_rt() if a.rt else "normal priority"
    p, (_session, pull) = pieces(a.config)
    p = {k: v for k, v in p.items() if k.startswith(a.only)}
    load0 = os.getloadavg()[0]
    rounds = {name: {"hot": [], "after_spin": [], "warmed_in_spin": [], "warmed_then_slept": []} for name in p}
    for _ in range(a.rounds):
        for name, fn in p.items():
            rounds[name]["hot"].append(hot_us(fn))
            rounds[name]["after_spin"].append(after_spin_us(fn, a.n, a.sleep_us * 1e-6, int(a.spin_us * 1e3)))
            rounds[name]["warmed_in_spin"].append(after_spin_us(fn, a.n, a.sleep_us * 1e-6, int(a.spin_us * 1e3),
                                                                warm=True))
            rounds[name]["warmed_then_slept"].append(after_spin_us(fn, a.n, a.sleep_us * 1e-6, int(a.spin_us * 1e3),
                                                                   warm=True, resleep_s=a.resleep_us * 1e-6))
    res = {"rt": rt, "load_1min": [round(load0, 2), round(os.getloadavg()[0], 2)], "rounds": a.rounds, "n": a.n,
           "pieces_us": {name: {k: round(statistics.median(v), 2) for k, v in r.items()} for name, r in rounds.items()}}
    for name, r in res["pieces_us"].items():
        print(f"{name:44s} hot {r['hot']:6.2f} us   after sleep + spin {r['after_spin']:6.2f} us   warmed in the "
              f"spin {r['warmed_in_spin']:6.2f} us   warmed, slept {a.resleep_us:g} us "
              f"{r['warmed_then_slept']:6.2f} us")
    print(f"({rt}; load {res['load_1min']})")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1))
    for t in pull.transports:  # (left open, the Zenoh sessions hold up the interpreter's exit)
        t.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
