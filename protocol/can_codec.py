"""CAN codec: JointState / TorqueCommand / Heartbeat <-> CAN frames, defined by protocol/grinding.dbc.

All bit packing is cantools' (the DBC is the single definition); this module only maps message fields
onto DBC signals and keeps the per-stream state a CAN receiver needs.

Layouts
    "classic"  8-byte frames. JointState = 3 frames (JointStateQ, JointStateQdot, JointStateForce),
               TorqueCommand = 2 (TorqueCmd, TorqueCmdAux), Heartbeat = 2 (Heartbeat<Role>,
               HeartbeatStats<Role>). The frames of one message share its Counter: the receiver emits the
               message only when every frame of that counter has arrived, so q, qdot and force are one
               coherent sample.
    "fd"       CAN FD, one frame per message (48 bytes state, 32 bytes command, 48 bytes heartbeat, each
               incl. a 64-bit MAC: the smallest FD lengths that fit; 64-byte frames would load a 1/2 Mbit/s
               bus 75% at 1 kHz).

Authentication (`auth`, security.mode mac; AUTOSAR SecOC style): the freshness value is the message's seq.
It travels truncated to 32 bits (Counter = bits 0-7 in every frame, FreshnessHigh = bits 8-31 in the frame
that carries the MAC) and the receiver rebuilds the full value: the first message of a stream is taken as
seq = those 32 bits, later ones as the next value above the stream's seq with those low 32 bits. The MAC
(protocol.security, the sender role's direction key) covers every frame id of the message, every data
byte before the Mac signal and the full 64-bit seq: 64 bits in the last 8 bytes of each FD frame; classic
frames are full, so a classic message gets one more 8-byte frame, sent last (TorqueCmdAuth,
JointStateAuth, HeartbeatAuth<Role>: Counter, FreshnessHigh, a 32-bit Mac). Everything a frame could do to
the receiver's stream state (window, resync, loss counts, a Restart's reset of the peer's streams, the
discarding of older incomplete sets) happens only after the MAC of its complete message verified; a
heartbeat whose SenderId is not the expected peer (`data_sender_id`) is refused before it is even stored.
With auth the forward window is `seq_window` messages on the full seq (not max_counter_gap), and a
Restart is honoured only after `restart_holdoff_ns` without a valid message from that role.

Rolling counter (8 bits, every frame): counter = seq mod 256. Why 8 bits: at 1 kHz it wraps after
256 ms, longer than any outage the link survives (safety trips after ~20 ms), so the receiver can rebuild
the full seq from the counter without ambiguity; and a frame replayed from the past is accepted only if
its counter happens to fall in the small forward window (max_counter_gap of 256), while duplicates and
immediate replays are always caught. The receiver keeps the full seq per stream (first message seen:
seq = its counter; then seq += forward distance). A Heartbeat with seq 0 carries Restart=1: the receiver
resets its streams for that peer, so a restarted peer starts again at seq 0.

What the wire does not carry, and how the decoder rebuilds it
    sender_id of state/command frames: on CAN the identifier *is* the sender (two nodes may not send the
        same ID); decode() attributes them to `data_sender_id` (CanTransport passes its paired peer id),
        else to the sender_id of the last Heartbeat received from that role.
    TorqueCommand.state_seq / state_send_time_ns: the command carries the state's 8-bit counter; the
        encoder of the side that sent the states keeps a 256-entry log (counter -> seq, send time) and
        fills both in (exact as long as the answer comes within 256 states).
    classic only: JointState.plant_time_ns is sent modulo 6.5536 s in 0.1 ms steps and unwrapped per
        stream (a receiver that joins late is off by a multiple of 6.5536 s); JointState and Heartbeat
        send_time_ns are not carried: the decoder sets them to its own receive time (clock_ns). The classic
        TorqueCommand carries send time as the low 32 bits of microseconds, unwrapped against the local
        clock (same host only, like every send_time_ns).
    Heartbeat.extra is never sent on CAN (decoded as {}). Counters too big for their signal saturate.

Rejections: decode() raises protocol.codec.DecodeError(reason) for the frame at hand, reason in
CAN_REJECT_REASONS:
    "unknown_id"  arbitration id not in this layout (or an extended id)
    "dlc"         data length differs from the DBC message length (or a remote / error frame)
    "counter"     counter equal to the last accepted one (duplicate / replay), a frame already present in
                  its pending set, or (when a set completes) a counter outside the forward window
                  (stale replay, or a gap > max_counter_gap; after `resync_after` consecutive in-sequence
                  sets the receiver resynchronises and accepts)
    "range"       a decoded signal outside its DBC [min|max], or a heartbeat role that does not match its id
    "sender"      a heartbeat whose SenderId is not `data_sender_id` (another node claiming the peer's role)
    "mac"         (auth) the message's MAC does not verify at the rebuilt freshness value
    "restart"     (auth) a Restart heartbeat within restart_holdoff_ns of the peer's last valid message
                  (a replayed restart: the peer is alive)
Incomplete multi-frame sets (a frame lost or corrupted) are discarded when a newer set of the same stream
completes, reported once per set as "counter" through `on_reject(reason, detail)` (CanTransport routes it
to its InboundFilter). Counts are per frame, except incomplete sets (once per set).
encode() raises CanEncodeError(reason) with reason "range" or "nonfinite": the sender is the one at fault.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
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
    ROLE_CONTROLLER,
    ROLE_PLANT,
    STATUS_STOPPING,
    Heartbeat,
    JointState,
    TorqueCommand,
)

Layout = Literal["classic", "fd"]
LAYOUTS: tuple[str, ...] = ("classic", "fd")
CAN_REJECT_REASONS = ("unknown_id", "dlc", "counter", "range", "nonfinite", "sender", "mac", "restart")
DBC_PATH = Path(__file__).with_name("grinding.dbc")

COUNTER_BITS = 8
COUNTER_MOD = 1 << COUNTER_BITS
_CMD_FLAGS = CMD_KN_ACTIVE | CMD_SAFE_STOP | CMD_FINAL
_PLANT_TIME_CLASSIC_NS = 100_000  # classic PlantTime step: 0.1 ms
_PLANT_TIME_CLASSIC_MOD = 1 << 16
_US32 = 1 << 32
_FRESH_MOD = 1 << 32  # freshness bits on the wire: Counter (8) + FreshnessHigh (24)

Message = JointState | TorqueCommand | Heartbeat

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
# Classic only: the authenticator frame appended to each group when messages are authenticated.
_AUTH_FRAMES = {"state": "JointStateAuth", "command": "TorqueCmdAuth", "hb_plant": "HeartbeatAuthPlant",
                "hb_controller": "HeartbeatAuthController"}  # fmt: skip
_HB_KIND = {ROLE_PLANT: "hb_plant", ROLE_CONTROLLER: "hb_controller"}
# The role whose node transmits each stream.
STREAM_SENDER_ROLE = {"state": ROLE_PLANT, "command": ROLE_CONTROLLER,
                      "hb_plant": ROLE_PLANT, "hb_controller": ROLE_CONTROLLER}  # fmt: skip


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


def _group_names(layout: str, mac: bool) -> dict[str, tuple[str, ...]]:
    groups = _GROUPS[layout]
    if mac and layout == "classic":
        return {kind: names + (_AUTH_FRAMES[kind],) for kind, names in groups.items()}
    return groups


def layout_frames(layout: Layout, mac: bool = False) -> list[FrameSpec]:
    """Every frame of a layout, in stream order (state, command, heartbeats). Used by can_budget too.
    mac: with the classic authenticator frames (FD frames carry their MAC in any case)."""
    if layout not in _GROUPS:
        raise ValueError(f"layout must be one of {LAYOUTS}, not {layout!r}")
    db = load_dbc()
    out = []
    for kind, names in _group_names(layout, mac).items():
        for name in names:
            m = db.get_message_by_name(name)
            out.append(FrameSpec(name, m.frame_id, m.length, bool(m.is_fd), kind))
    return out


class _Frame:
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


class _Stream:
    """Receiver state of one stream (one message kind from one sender)."""

    __slots__ = ("last_counter", "seq", "pending", "probe_counter", "probe_run", "plant_time_ns",
                 "plant_time_raw")  # fmt: skip

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.last_counter: int | None = None
        self.seq = 0
        self.pending: dict[int, dict[int, dict]] = {}  # counter -> {frame index: decoded signals}
        self.probe_counter: int | None = None  # resync candidate
        self.probe_run = 0
        self.plant_time_ns = 0
        self.plant_time_raw: int | None = None


class CanCodec:
    """Encoder + stateful decoder/reassembler for one CAN endpoint. Not thread-safe (one rx thread).

    encode(msg) -> list[can.Message]   frames in send order
    decode(frame) -> message | None    None: frame accepted, its set is not complete yet
    """

    def __init__(
        self,
        layout: Layout = "fd",
        max_counter_gap: int = 32,
        resync_after: int = 3,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        on_reject: Callable[[str, str], None] | None = None,
        auth=None,
        seq_window: int = 1000,
        restart_holdoff_ns: int = 0,
    ):
        if layout not in _GROUPS:
            raise ValueError(f"layout must be one of {LAYOUTS}, not {layout!r}")
        if not 1 <= max_counter_gap < COUNTER_MOD // 2:
            raise ValueError("max_counter_gap must be in 1..127")
        self.layout = layout
        self.is_fd = layout == "fd"
        self.max_counter_gap = max_counter_gap
        self.resync_after = max(1, resync_after)
        self._clock_ns = clock_ns
        self.on_reject = on_reject
        self.auth = auth  # protocol.security.Authenticator, or None (security.mode off)
        self.seq_window = max(1, seq_window)
        self.restart_holdoff_ns = restart_holdoff_ns
        self._last_ok_ns: dict[int, int] = {}  # role -> time of its last valid message (restart holdoff)
        db = load_dbc()
        self._groups: dict[str, list[_Frame]] = {}
        self._by_id: dict[int, _Frame] = {}
        for kind, names in _group_names(layout, auth is not None).items():
            frames = [_Frame(db.get_message_by_name(n), kind, i) for i, n in enumerate(names)]
            self._groups[kind] = frames
            for f in frames:
                self._by_id[f.frame_id] = f
        self._streams = {kind: _Stream() for kind in self._groups}
        self._sent_states: list[tuple[int, int] | None] = [None] * COUNTER_MOD  # counter -> (seq, send_ns)
        self.hb_sender_id = {ROLE_PLANT: 0, ROLE_CONTROLLER: 0}
        self.stats = {"lost": 0, "resyncs": 0, "restarts": 0, "incomplete_sets": 0}
        self.side_rejects: dict[str, int] = {}

    def frame_ids(self, kinds: tuple[str, ...] | None = None) -> set[int]:
        """Arbitration ids of the given stream kinds (all if None)."""
        return {f.frame_id for k, fs in self._groups.items() if kinds is None or k in kinds for f in fs}

    def tx_ids(self, role: int) -> set[int]:
        """Ids a node of this role transmits (ROLE_PLANT or ROLE_CONTROLLER)."""
        return self.frame_ids(tuple(k for k, r in STREAM_SENDER_ROLE.items() if r == role))

    # ---- encode ----------------------------------------------------------------------------------
    def encode(self, msg: Message) -> list[can.Message]:
        mtype = type(msg)
        counter = msg.seq % COUNTER_MOD
        if mtype is JointState:
            kind, values = "state", self._state_signals(msg, counter)
            self._sent_states[counter] = (msg.seq, msg.send_time_ns)
        elif mtype is TorqueCommand:
            kind, values = "command", self._command_signals(msg, counter)
        elif mtype is Heartbeat:
            kind = _HB_KIND.get(msg.role)
            if kind is None:
                raise CanEncodeError("range", f"Heartbeat.role {msg.role}")
            values = self._heartbeat_signals(msg, counter)
        else:
            raise TypeError(f"cannot encode {mtype.__name__}")
        values["FreshnessHigh"] = (msg.seq >> 8) % (1 << 24)
        values["Mac"] = 0
        group = self._groups[kind]
        datas = []
        for f in group:
            sub = {s.name: values[s.name] for s in f.msg.signals}
            try:
                datas.append(f.msg.encode(sub, scaling=True, padding=False, strict=True))
            except (_CantoolsEncodeError, OverflowError, ValueError) as exc:
                raise CanEncodeError("range", f"{mtype.__name__}: {exc}") from None
        if self.auth is not None:
            last = group[-1]
            tag = self._tag(kind, datas, msg.seq, msg.state_seq if mtype is TorqueCommand else None)
            datas[-1] = datas[-1][: last.mac_off] + tag + datas[-1][last.mac_off + last.mac_len :]
        frames = []
        for f, data in zip(group, datas, strict=True):
            frames.append(
                can.Message(arbitration_id=f.frame_id, data=data, is_extended_id=False, is_fd=f.is_fd,
                            bitrate_switch=f.is_fd, check=False)  # fmt: skip
            )
        return frames

    def _tag(self, kind: str, datas: list[bytes], seq: int, state_seq: int | None = None) -> bytes:
        """MAC of one message: frame ids + data before the Mac signal + the full seq (the freshness value);
        a command's also covers the full seq of the state it answers (see _tag_input)."""
        n = self._groups[kind][-1].mac_len
        return self.auth.tag(STREAM_SENDER_ROLE[kind], self._tag_input(kind, datas, seq, state_seq), n)

    @staticmethod
    def _finite(name: str, *values: float) -> None:
        for v in values:
            if not math.isfinite(v):
                raise CanEncodeError("nonfinite", f"{name}={v}")

    def _state_signals(self, m: JointState, counter: int) -> dict:
        self._finite("JointState", *m.q, *m.qdot, *m.force_N)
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
            raw = (m.plant_time_ns // _PLANT_TIME_CLASSIC_NS) % _PLANT_TIME_CLASSIC_MOD
            v["PlantTime"] = raw * 0.1  # DBC unit ms
        return v

    def _command_signals(self, m: TorqueCommand, counter: int) -> dict:
        self._finite("TorqueCommand", *m.tau, m.kn)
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
        self._finite("Heartbeat", m.success_rate)
        frames = self._groups[_HB_KIND[m.role]]
        sat = {s.name: s.maximum for f in frames for s in f.msg.signals}
        return {
            "Counter": counter, "Role": m.role, "Restart": int(m.seq == 0), "Status": m.status,
            "SenderId": m.sender_id, "SuccessRate": min(max(m.success_rate, 0.0), 1.0),
            # Statistics saturate rather than fail: a heartbeat must never be lost to a big count.
            "MaxConsecMisses": min(m.max_consecutive_misses, sat["MaxConsecMisses"]),
            "Cycles": min(m.cycles, sat["Cycles"]), "Misses": min(m.misses, sat["Misses"]),
            "SendTime": m.send_time_ns,
        }  # fmt: skip

    # ---- decode ----------------------------------------------------------------------------------
    def decode(self, frame: can.Message, data_sender_id: int | None = None) -> Message | None:
        """Decode one inbound frame; raise DecodeError(reason) to reject it. Never raises anything else."""
        if frame.is_error_frame or frame.is_remote_frame:
            raise DecodeError("dlc", "error or remote frame")
        if frame.is_extended_id:
            raise DecodeError("unknown_id", f"extended id 0x{frame.arbitration_id:x}")
        f = self._by_id.get(frame.arbitration_id)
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
        counter = values["Counter"]
        st = self._streams[f.kind]
        is_hb = f.kind in ("hb_plant", "hb_controller")
        if is_hb and data_sender_id and "SenderId" in values and values["SenderId"] != data_sender_id:
            # another node claiming the peer's role: refused before it can touch any stream state (a
            # Restart from it used to reset the real peer's streams, locking its commands out)
            raise DecodeError("sender", f"{f.name}: SenderId {values['SenderId']}, expected {data_sender_id}")
        # Counter 0 of a heartbeat may be a restart (seq 0), which is allowed to repeat: decided below.
        if st.last_counter is not None and counter == st.last_counter and not (is_hb and counter == 0):
            raise DecodeError("counter", f"{f.name}: counter {counter} repeats the last message")
        group = self._groups[f.kind]
        sets = st.pending.setdefault(counter, {})
        if f.index in sets:
            raise DecodeError("counter", f"{f.name}: second frame with counter {counter}")
        sets[f.index] = (values, bytes(data))
        if len(sets) < len(group):
            if len(st.pending) > 4:  # bound memory: evict the oldest incomplete set
                self._drop_incomplete(st, f.kind, next(iter(st.pending)))
            return None
        del st.pending[counter]
        merged: dict = {}
        for part, _ in sets.values():
            merged.update(part)
        if self.auth is not None:
            return self._complete_authenticated(f.kind, st, merged, sets, data_sender_id)
        for c in list(st.pending):  # frames of older sets will not come any more
            self._drop_incomplete(st, f.kind, c)
        if is_hb and merged["Restart"]:
            pass  # the window does not apply: _build resets this peer's streams
        elif not self._accept_counter(st, f.kind, counter):
            raise DecodeError("counter", f"{f.kind}: counter {counter} outside the window after "
                                         f"{st.last_counter}")  # fmt: skip
        return self._build(f.kind, merged, st, data_sender_id)

    def _complete_authenticated(self, kind: str, st: _Stream, v: dict, sets: dict, data_sender_id: int | None):
        """A complete authenticated message: rebuild the freshness value, verify the MAC, and only then let
        it change the stream (window / resync, Restart, older incomplete sets)."""
        fresh = (v["FreshnessHigh"] << 8) | v["Counter"]
        restart = kind in ("hb_plant", "hb_controller") and v["Restart"]
        d = None
        if restart:
            if fresh != 0:
                raise DecodeError("counter", f"{kind}: Restart with freshness {fresh}, not 0")
            seq = 0
        elif st.last_counter is None:
            seq = fresh  # first message of this stream: senders keep their seqs below 2**32 (a plant's base is
            # random below 2**31 and rebased at a session start once past it, plant_emulator.node)
        else:
            d = (fresh - st.seq) % _FRESH_MOD
            if d == 0 or d >= _FRESH_MOD // 2:
                raise DecodeError("counter", f"{kind}: freshness {fresh} not after the stream's seq {st.seq}")
            seq = st.seq + d
        group = self._groups[kind]
        datas = [sets[i][1] for i in range(len(group))]
        last = group[-1]
        tag = datas[-1][last.mac_off : last.mac_off + last.mac_len]
        state_seq = None
        if kind == "command":
            sent = self._sent_states[v["StateCounter"]]
            if sent is None:
                raise DecodeError("mac", f"{kind}: cannot verify, answers state counter {v['StateCounter']} "
                                         "that this node never sent")  # fmt: skip
            state_seq = sent[0]
        if not self.auth.verify(STREAM_SENDER_ROLE[kind], self._tag_input(kind, datas, seq, state_seq), tag):
            raise DecodeError("mac", f"{kind}: MAC does not verify (seq {seq})")
        role = STREAM_SENDER_ROLE[kind]
        now = self._clock_ns()
        if restart:
            last_ok = self._last_ok_ns.get(role)
            if last_ok is not None and now - last_ok < self.restart_holdoff_ns:
                raise DecodeError("restart", f"{kind}: Restart {(now - last_ok) * 1e-6:.1f} ms after a valid "
                                             "message of that peer (a replay: the peer is alive)")  # fmt: skip
        elif d is not None and d > self.seq_window:
            # Beyond the window: authentic (the MAC verified), but only a run of consecutive messages proves
            # a live sender rather than one corrupted-yet-valid outlier; then follow it.
            if st.probe_counter is not None and seq == st.probe_counter + 1:
                st.probe_run += 1
            else:
                st.probe_run = 1
            st.probe_counter = seq
            if st.probe_run < self.resync_after:
                raise DecodeError("counter", f"{kind}: seq {seq} more than {self.seq_window} after {st.seq}")
            self.stats["resyncs"] += 1
        elif d is not None:
            self.stats["lost"] += d - 1
        for c in list(st.pending):  # frames of older sets will not come any more
            self._drop_incomplete(st, kind, c)
        st.probe_counter, st.probe_run = None, 0
        st.seq, st.last_counter = seq, v["Counter"]
        msg = self._build(kind, v, st, data_sender_id)
        if type(msg) is Heartbeat and msg.status == STATUS_STOPPING:
            # the peer said it leaves (authenticated, in sequence): its restart needs no holdoff (as in
            # protocol.transport.InboundFilter; a serving plant's next controller comes at once)
            self._last_ok_ns.pop(role, None)
        else:
            self._last_ok_ns[role] = now
        return msg

    def _tag_input(self, kind: str, datas: list[bytes], seq: int, state_seq: int | None = None) -> bytes:
        """A command carries only its state's 8-bit counter; its tag covers that state's full seq, which the
        plant knows from its own log of sent states. A command recorded from an earlier plant process (the
        service key outlives it; its seqs began at another random base, plant_emulator.node) does not verify
        against this one's states, even where the counters match."""
        group = self._groups[kind]
        last = group[-1]
        parts = [f.id_bytes + d for f, d in zip(group[:-1], datas[:-1], strict=True)]
        parts.append(last.id_bytes + datas[-1][: last.mac_off])
        parts.append((seq % (1 << 64)).to_bytes(8, "little"))
        if kind == "command":
            parts.append(((state_seq or 0) % (1 << 64)).to_bytes(8, "little"))
        return b"".join(parts)

    def _drop_incomplete(self, st: _Stream, kind: str, counter: int) -> None:
        """An incomplete set is given up: each frame it held is a rejection ("counter"), as every other
        rejected frame is counted one by one."""
        held = len(st.pending.pop(counter, None) or ())
        self.stats["incomplete_sets"] += 1
        self.side_rejects["counter"] = self.side_rejects.get("counter", 0) + held
        if self.on_reject is not None:
            for _ in range(held):
                self.on_reject("counter", f"{kind}: incomplete frame set with counter {counter} ({held} frames)")

    def _accept_counter(self, st: _Stream, kind: str, counter: int) -> bool:
        """Advance the stream's full seq for a completed set, or refuse it (replay / too far)."""
        if st.last_counter is None:
            st.last_counter, st.seq = counter, counter
            return True
        d = (counter - st.last_counter) % COUNTER_MOD
        if 1 <= d <= self.max_counter_gap:
            self.stats["lost"] += d - 1
        else:
            # Outside the window: a stale replay, or the sender came back after a long gap. Only a run of
            # consecutive counters proves a live sender; then follow it.
            if st.probe_counter is not None and (counter - st.probe_counter) % COUNTER_MOD == 1:
                st.probe_run += 1
            else:
                st.probe_run = 1
            st.probe_counter = counter
            if st.probe_run < self.resync_after:
                return False
            self.stats["resyncs"] += 1
        st.probe_counter, st.probe_run = None, 0
        st.seq += d
        st.last_counter = counter
        return True

    def _sender(self, kind: str, data_sender_id: int | None) -> int:
        if data_sender_id is not None:
            return data_sender_id
        return self.hb_sender_id[STREAM_SENDER_ROLE[kind]]

    def _build(self, kind: str, v: dict, st: _Stream, data_sender_id: int | None) -> Message:
        now_ns = self._clock_ns()
        if kind == "state":
            if self.is_fd:
                plant_t, send_t = v["PlantTime"], v["SendTime"]
            else:
                raw = round(v["PlantTime"] * 10)
                if st.plant_time_raw is None:
                    st.plant_time_ns = raw * _PLANT_TIME_CLASSIC_NS
                else:
                    delta = (raw - st.plant_time_raw) % _PLANT_TIME_CLASSIC_MOD
                    st.plant_time_ns += delta * _PLANT_TIME_CLASSIC_NS
                st.plant_time_raw = raw
                plant_t, send_t = st.plant_time_ns, now_ns
            return JointState(
                self._sender(kind, data_sender_id), st.seq, plant_t, send_t,
                (v["Q1"], v["Q2"]), (v["Qdot1"], v["Qdot2"]), (v["Fx"], v["Fy"]), v["Flags"], v["PassIndex"],
            )  # fmt: skip
        if kind == "command":
            sent = self._sent_states[v["StateCounter"]]
            state_seq, state_send = sent if sent is not None else (v["StateCounter"], 0)
            if self.is_fd:
                send_t = v["SendTime"]
            else:  # low 32 bits of us: the latest time <= now with those low bits (same host)
                now_us = now_ns // 1000
                send_t = (now_us - ((now_us - v["SendTime"]) % _US32)) * 1000
            flags = ((CMD_KN_ACTIVE if v["KnActive"] else 0) | (CMD_SAFE_STOP if v["SafeStop"] else 0)
                     | (CMD_FINAL if v["Final"] else 0))  # fmt: skip
            return TorqueCommand(
                self._sender(kind, data_sender_id), st.seq, state_seq, state_send, send_t,
                (v["Tau1"], v["Tau2"]), v["Kn"], flags,
            )  # fmt: skip
        role = v["Role"]
        if v["Restart"]:
            # Peer restarted (seq 0): its streams start over, as InboundFilter forgets its seq history.
            self.stats["restarts"] += 1
            for k, s in self._streams.items():
                if STREAM_SENDER_ROLE[k] == role:
                    pending_hb = s.pending if k == kind else {}
                    s.reset()
                    s.pending = pending_hb
            st.last_counter, st.seq = v["Counter"], 0
        self.hb_sender_id[role] = v["SenderId"]
        return Heartbeat(
            v["SenderId"], st.seq, v["SendTime"] if self.is_fd else now_ns, role, v["Status"],
            v["Cycles"], v["Misses"], v["MaxConsecMisses"], v["SuccessRate"], {},
        )  # fmt: skip
