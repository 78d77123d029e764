"""CAN signal mapping: the frames of each layout (protocol/grinding.dbc) and each message's fields onto their
signals and back. cantools does all the bit packing; nothing here keeps per-stream state beyond what a field
needs to be rebuilt from a truncated signal (the classic plant time, the command's send time).

Kinds of stream and the frames of one message, in send order (`groups`):
    state       classic JointStateQ, JointStateQdot, JointStateForce        fd JointStateFD
    command     classic TorqueCmd, TorqueCmdAux                              fd TorqueCmdFD
    hb_plant    classic HeartbeatPlant, HeartbeatStatsPlant                  fd HeartbeatPlantFD
    hb_controller (the same for the controller)
With `mac` each classic group gets its authenticator frame last (JointStateAuth, TorqueCmdAuth,
HeartbeatAuth<Role>); FD frames carry their Mac signal in any case. With `mac` there are also the session
handshake's Hellos (protocol.session), sent only while pairing:
    hello_plant classic HelloPlant, HelloEchoPlant, HelloAuthPlant           fd HelloPlantFD
    hello_controller (the same for the controller)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import can
import cantools
from cantools.database.errors import EncodeError as _CantoolsEncodeError

from protocol.codec import DecodeError
from protocol.messages import (
    CMD_FINAL,
    CMD_KN_ACTIVE,
    CMD_SAFE_STOP,
    Heartbeat,
    Hello,
    JointState,
    Role,
    TorqueCommand,
)

Layout = Literal["classic", "fd"]
LAYOUTS: tuple[str, ...] = ("classic", "fd")
DBC_PATH = Path(__file__).with_name("grinding.dbc")

COUNTER_BITS = 8
COUNTER_MOD = 1 << COUNTER_BITS
FRESHNESS_BITS = 32  # freshness bits on the wire: Counter (8) + FreshnessHigh (24)
_CMD_FLAGS = CMD_KN_ACTIVE | CMD_SAFE_STOP | CMD_FINAL
PLANT_TIME_CLASSIC_NS = 100_000  # classic PlantTime step: 0.1 ms
PLANT_TIME_CLASSIC_MOD = 1 << 16
_US32 = 1 << 32

# Stream kind -> frame (DBC message) names per layout. Frame order = send order.
_GROUPS: dict[str, dict[str, tuple[str, ...]]] = {
    "classic": {
        "state": ("JointStateQ", "JointStateQdot", "JointStateForce"),
        "command": ("TorqueCmd", "TorqueCmdAux"),
        "hb_plant": ("HeartbeatPlant", "HeartbeatStatsPlant"),
        "hb_controller": ("HeartbeatController", "HeartbeatStatsController"),
    },
    "fd": {
        "state": ("JointStateFD",),
        "command": ("TorqueCmdFD",),
        "hb_plant": ("HeartbeatPlantFD",),
        "hb_controller": ("HeartbeatControllerFD",),
    },
}
# The session handshake (authenticated links only): Hello frames per layout.
_HELLO_GROUPS: dict[str, dict[str, tuple[str, ...]]] = {
    "classic": {"hello_plant": ("HelloPlant", "HelloEchoPlant", "HelloAuthPlant"),
                "hello_controller": ("HelloController", "HelloEchoController", "HelloAuthController")},
    "fd": {"hello_plant": ("HelloPlantFD",), "hello_controller": ("HelloControllerFD",)},
}  # fmt: skip
# Classic only: the authenticator frame appended to each group when messages are authenticated.
_AUTH_FRAMES = {"state": "JointStateAuth", "command": "TorqueCmdAuth", "hb_plant": "HeartbeatAuthPlant",
                "hb_controller": "HeartbeatAuthController"}  # fmt: skip
HB_KIND = {Role.PLANT: "hb_plant", Role.CONTROLLER: "hb_controller"}
HEARTBEAT_KINDS = ("hb_plant", "hb_controller")
HELLO_KIND = {Role.PLANT: "hello_plant", Role.CONTROLLER: "hello_controller"}
HELLO_KINDS = ("hello_plant", "hello_controller")
# The role whose node transmits each stream.
STREAM_SENDER_ROLE = {"state": Role.PLANT, "command": Role.CONTROLLER,
                      "hb_plant": Role.PLANT, "hb_controller": Role.CONTROLLER,
                      "hello_plant": Role.PLANT, "hello_controller": Role.CONTROLLER}  # fmt: skip


class CanEncodeError(ValueError):
    """A message that cannot be put on CAN (value outside the DBC range, NaN). `reason`: range|nonfinite."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


_db_cache: cantools.database.can.Database | None = None


def load_dbc() -> cantools.database.can.Database:
    """The project DBC (parsed once per process)."""
    global _db_cache
    if _db_cache is None:
        _db_cache = cantools.database.load_file(str(DBC_PATH), strict=True)
    return _db_cache


@dataclass(frozen=True, slots=True)
class FrameSpec:
    name: str
    frame_id: int
    length: int  # data bytes
    is_fd: bool
    kind: str  # stream kind: state | command | hb_plant | hb_controller


def group_names(layout: str, mac: bool, handshake: bool = False) -> dict[str, tuple[str, ...]]:
    """Stream kind -> its frames' names; mac: the classic authenticator frames; handshake: the Hello groups."""
    if layout not in _GROUPS:
        raise ValueError(f"layout must be one of {LAYOUTS}, not {layout!r}")
    groups = _GROUPS[layout]
    if mac and layout == "classic":
        groups = {kind: names + (_AUTH_FRAMES[kind],) for kind, names in groups.items()}
    if handshake:
        groups = {**groups, **_HELLO_GROUPS[layout]}
    return groups


def layout_frames(layout: Layout, mac: bool = False, handshake: bool = False) -> list[FrameSpec]:
    """Every frame of a layout, in stream order (state, command, heartbeats). Used by can_budget too.
    mac: with the classic authenticator frames (FD frames carry their MAC in any case); handshake: with the
    session handshake's Hello frames (sent only while pairing: not part of the periodic traffic)."""
    db = load_dbc()
    out = []
    for kind, names in group_names(layout, mac, handshake).items():
        for name in names:
            m = db.get_message_by_name(name)
            out.append(FrameSpec(name, m.frame_id, m.length, bool(m.is_fd), kind))
    return out


class Frame:
    """One DBC message plus precomputed range limits (half a step of tolerance for float scaling)."""

    __slots__ = ("msg", "name", "frame_id", "length", "is_fd", "kind", "index", "limits", "mac_off", "mac_len",
                 "id_bytes")  # fmt: skip

    def __init__(self, msg, kind: str, index: int):
        self.msg = msg
        self.name = msg.name
        self.frame_id = msg.frame_id
        self.length = msg.length
        self.is_fd = bool(msg.is_fd)
        self.kind = kind
        self.index = index
        self.limits = [
            (s.name, s.minimum - abs(s.scale) / 2, s.maximum + abs(s.scale) / 2)
            for s in msg.signals
            if s.minimum is not None and s.maximum is not None
        ]
        # The Mac signal (byte aligned, little endian): its bytes are the tag, the bytes before it are MAC'd.
        mac = next((s for s in msg.signals if s.name == "Mac"), None)
        self.mac_off = None if mac is None else mac.start // 8
        self.mac_len = None if mac is None else mac.length // 8
        self.id_bytes = self.frame_id.to_bytes(2, "little")


def _finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise CanEncodeError("nonfinite", f"{name}={v}")


class SignalMap:
    """The frames of one layout and the mapping of message fields onto their signals. Stateless."""

    def __init__(self, layout: Layout, mac: bool):
        db = load_dbc()
        self.layout = layout
        self.is_fd = layout == "fd"
        self.groups: dict[str, list[Frame]] = {}
        self.by_id: dict[int, Frame] = {}
        for kind, names in group_names(layout, mac, handshake=mac).items():
            frames = [Frame(db.get_message_by_name(n), kind, i) for i, n in enumerate(names)]
            self.groups[kind] = frames
            for f in frames:
                self.by_id[f.frame_id] = f

    # ---- message -> signals -> frame data ----------------------------------------------------------
    def signals(self, msg, counter: int) -> tuple[str, dict]:
        """(stream kind, every signal value of the message's frames); Counter = counter, Mac = 0."""
        mtype = type(msg)
        if mtype is JointState:
            kind, values = "state", self._state_signals(msg, counter)
        elif mtype is TorqueCommand:
            kind, values = "command", self._command_signals(msg, counter)
        elif mtype is Heartbeat:
            kind = HB_KIND.get(msg.role)
            if kind is None:
                raise CanEncodeError("range", f"Heartbeat.role {msg.role}")
            values = self._heartbeat_signals(msg, counter)
        elif mtype is Hello:
            kind = HELLO_KIND.get(msg.role)
            if kind is None or kind not in self.groups:
                raise CanEncodeError("range", f"Hello.role {msg.role} (or no handshake without mac)")
            values = {"Counter": counter, "Nonce": msg.nonce, "Echo": msg.echo}
        else:
            raise TypeError(f"cannot encode {mtype.__name__}")
        values["FreshnessHigh"] = (msg.seq >> COUNTER_BITS) % (1 << (FRESHNESS_BITS - COUNTER_BITS))
        values["Mac"] = 0
        return kind, values

    def pack(self, kind: str, values: dict, what: str) -> list[bytes]:
        """The data bytes of each frame of the group (cantools, strict ranges)."""
        datas = []
        for f in self.groups[kind]:
            sub = {s.name: values[s.name] for s in f.msg.signals}
            try:
                datas.append(f.msg.encode(sub, scaling=True, padding=False, strict=True))
            except (_CantoolsEncodeError, OverflowError, ValueError) as exc:
                raise CanEncodeError("range", f"{what}: {exc}") from None
        return datas

    def frames(self, kind: str, datas: list[bytes]) -> list[can.Message]:
        return [can.Message(arbitration_id=f.frame_id, data=data, is_extended_id=False, is_fd=f.is_fd,
                            bitrate_switch=f.is_fd, check=False)
                for f, data in zip(self.groups[kind], datas, strict=True)]  # fmt: skip

    def _state_signals(self, m: JointState, counter: int) -> dict:
        _finite("JointState", *m.q, *m.qdot, *m.force_N)
        v = {
            "Counter": counter, "Flags": m.flags, "PassIndex": m.pass_index,
            "Q1": m.q[0], "Q2": m.q[1], "Qdot1": m.qdot[0], "Qdot2": m.qdot[1],
            "Fx": m.force_N[0], "Fy": m.force_N[1],
        }  # fmt: skip
        if self.is_fd:
            v["PlantTime"] = m.plant_time_ns
            v["SendTime"] = m.send_time_ns
        else:
            if m.plant_time_ns < 0:
                raise CanEncodeError("range", f"plant_time_ns {m.plant_time_ns}")
            raw = (m.plant_time_ns // PLANT_TIME_CLASSIC_NS) % PLANT_TIME_CLASSIC_MOD
            v["PlantTime"] = raw * 0.1  # DBC unit ms
        return v

    def _command_signals(self, m: TorqueCommand, counter: int) -> dict:
        _finite("TorqueCommand", *m.tau, m.kn)
        if m.flags & ~_CMD_FLAGS:
            raise CanEncodeError("range", f"TorqueCommand.flags 0x{m.flags:x} has bits CAN does not carry")
        return {
            "Counter": counter, "StateCounter": m.state_seq % COUNTER_MOD,
            "Tau1": m.tau[0], "Tau2": m.tau[1], "Kn": m.kn,
            "KnActive": int(bool(m.flags & CMD_KN_ACTIVE)), "SafeStop": int(bool(m.flags & CMD_SAFE_STOP)),
            "Final": int(bool(m.flags & CMD_FINAL)),
            "SendTime": m.send_time_ns if self.is_fd else (m.send_time_ns // 1000) % _US32,
        }  # fmt: skip

    def _heartbeat_signals(self, m: Heartbeat, counter: int) -> dict:
        _finite("Heartbeat", m.success_rate)
        frames = self.groups[HB_KIND[m.role]]
        sat = {s.name: s.maximum for f in frames for s in f.msg.signals}
        return {
            "Counter": counter, "Role": m.role, "Restart": int(m.seq == 0), "Status": m.status,
            "SenderId": m.sender_id, "SuccessRate": min(max(m.success_rate, 0.0), 1.0),
            # Statistics saturate rather than fail: a heartbeat must never be lost to a big count.
            "MaxConsecMisses": min(m.max_consecutive_misses, sat["MaxConsecMisses"]),
            "Cycles": min(m.cycles, sat["Cycles"]), "Misses": min(m.misses, sat["Misses"]),
            "SendTime": m.send_time_ns,
        }  # fmt: skip

    # ---- frame -> signals -----------------------------------------------------------------------------
    def unpack(self, frame: can.Message) -> tuple[Frame, dict]:
        """The frame's DBC message and its decoded signals; DecodeError ("dlc", "unknown_id", "range") for a
        frame that is not one of this layout's, or a signal outside its DBC [min|max]."""
        if frame.is_error_frame or frame.is_remote_frame:
            raise DecodeError("dlc", "error or remote frame")
        if frame.is_extended_id:
            raise DecodeError("unknown_id", f"extended id 0x{frame.arbitration_id:x}")
        f = self.by_id.get(frame.arbitration_id)
        if f is None:
            raise DecodeError("unknown_id", f"0x{frame.arbitration_id:x}")
        data = frame.data
        if data is None or len(data) != f.length:
            n = 0 if data is None else len(data)
            raise DecodeError("dlc", f"{f.name}: {n} bytes, expected {f.length}")
        try:
            values = f.msg.decode(bytes(data), decode_choices=False, scaling=True)
        except Exception as exc:  # cantools on malformed input: reject, never crash the rx thread
            raise DecodeError("dlc", f"{f.name}: {exc}") from None
        for name, lo, hi in f.limits:
            v = values[name]
            if not lo <= v <= hi:
                raise DecodeError("range", f"{f.name}.{name}={v}")
        return f, values

    # ---- signals -> message ---------------------------------------------------------------------------
    def joint_state(self, v: dict, sender: int, seq: int, plant_time: PlantTimeUnwrap, now_ns: int) -> JointState:
        if self.is_fd:
            plant_t, send_t = v["PlantTime"], v["SendTime"]
        else:  # classic: plant time modulo 6.5536 s, unwrapped per stream; no send time (receipt instead)
            plant_t, send_t = plant_time.unwrap(round(v["PlantTime"] * 10)), now_ns
        return JointState(sender, seq, plant_t, send_t, (v["Q1"], v["Q2"]), (v["Qdot1"], v["Qdot2"]),
                          (v["Fx"], v["Fy"]), v["Flags"], v["PassIndex"])  # fmt: skip

    def torque_command(self, v: dict, sender: int, seq: int, sent_state: tuple[int, int] | None,
                       now_ns: int) -> TorqueCommand:
        """sent_state: (seq, send time) of the state with the command's StateCounter, from the log of the
        side that sent it (None: the counter itself, time 0)."""
        state_seq, state_send = sent_state if sent_state is not None else (v["StateCounter"], 0)
        if self.is_fd:
            send_t = v["SendTime"]
        else:  # low 32 bits of us: the latest time <= now with those low bits (same host)
            now_us = now_ns // 1000
            send_t = (now_us - ((now_us - v["SendTime"]) % _US32)) * 1000
        flags = ((CMD_KN_ACTIVE if v["KnActive"] else 0) | (CMD_SAFE_STOP if v["SafeStop"] else 0)
                 | (CMD_FINAL if v["Final"] else 0))  # fmt: skip
        return TorqueCommand(sender, seq, state_seq, state_send, send_t, (v["Tau1"], v["Tau2"]), v["Kn"], flags)

    def hello(self, v: dict, sender: int, role: Role) -> Hello:
        return Hello(sender, v["Counter"], role, v["Nonce"], v["Echo"])

    def heartbeat(self, v: dict, seq: int, now_ns: int) -> Heartbeat:
        return Heartbeat(v["SenderId"], seq, v["SendTime"] if self.is_fd else now_ns, v["Role"], v["Status"],
                         v["Cycles"], v["Misses"], v["MaxConsecMisses"], v["SuccessRate"], {})  # fmt: skip


class PlantTimeUnwrap:
    """Classic JointState.plant_time_ns: sent modulo 6.5536 s in 0.1 ms steps, unwrapped per stream (a receiver
    that joins late is off by a multiple of 6.5536 s)."""

    __slots__ = ("ns", "raw")

    def __init__(self):
        self.ns = 0
        self.raw: int | None = None

    def unwrap(self, raw: int) -> int:
        if self.raw is None:
            self.ns = raw * PLANT_TIME_CLASSIC_NS
        else:
            self.ns += ((raw - self.raw) % PLANT_TIME_CLASSIC_MOD) * PLANT_TIME_CLASSIC_NS
        self.raw = raw
        return self.ns
