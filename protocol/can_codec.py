"""CAN codec: JointState / TorqueCommand / Heartbeat <-> CAN frames, defined by protocol/grinding.dbc.

All bit packing is cantools' (the DBC is the single definition). Three parts: protocol.can_signals maps
message fields onto DBC signals, protocol.can_frames reassembles multi-frame messages, and the freshness
rules (the seq window and resync, the restart holdoff) are protocol.freshness's SeqWindow and RestartGuard,
the same ones the inbound filter applies. This module is the codec that joins them, per stream.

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
Session keys (protocol.session): `auth` is the session's Authenticator and `hello_auth` the run key's; with
`hello_auth` the codec also carries the handshake's Hello frames (HelloPlant/HelloEchoPlant/HelloAuthPlant,
HelloPlantFD, ...: nonce, echo, a MAC over the frames under the run key; no freshness: a replayed Hello changes
no key), refuses every other message as "session" while it has no session key, and `set_session` resets the
peer's streams when the key changes.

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
    "session"     (session keys) a state, command or heartbeat before this node has a session key
Incomplete multi-frame sets (a frame lost or corrupted) are discarded when a newer set of the same stream
completes, reported once per set as "counter" through `on_reject(reason, detail)` (CanTransport routes it
to its InboundFilter). Counts are per frame, except incomplete sets (once per set).
encode() raises CanEncodeError(reason) with reason "range" or "nonfinite": the sender is the one at fault.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import can

from protocol.can_frames import FrameSets
from protocol.can_signals import (  # noqa: F401  (re-exported: the codec's public names)
    COUNTER_BITS,
    COUNTER_MOD,
    DBC_PATH,
    FRESHNESS_BITS,
    HB_KIND,
    HEARTBEAT_KINDS,
    HELLO_KINDS,
    LAYOUTS,
    STREAM_SENDER_ROLE,
    CanEncodeError,
    FrameSpec,
    Layout,
    PlantTimeUnwrap,
    SignalMap,
    group_names,
    layout_frames,
    load_dbc,
)
from protocol.codec import DecodeError
from protocol.freshness import WINDOW, RestartGuard, SeqWindow
from protocol.messages import STATUS_STOPPING, Heartbeat, Message, Role, TorqueCommand

CAN_REJECT_REASONS = ("unknown_id", "dlc", "counter", "range", "nonfinite", "sender", "mac", "restart", "session")
_FRESH_HALF = 1 << (FRESHNESS_BITS - 1)


class _Stream:
    """Receiver state of one stream (one message kind from one sender): its seq window, the counter of its
    last accepted message, its pending frame sets and the classic plant-time unwrapping."""

    __slots__ = ("window", "last_counter", "sets", "plant_time")

    def __init__(self, window: SeqWindow, sets: FrameSets):
        self.window = window
        self.sets = sets
        self.last_counter: int | None = None
        self.plant_time = PlantTimeUnwrap()

    def reset(self, keep_sets: bool = False) -> None:
        self.window.reset()
        self.last_counter = None
        self.plant_time = PlantTimeUnwrap()
        if not keep_sets:
            self.sets.clear()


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
        hello_auth=None,
    ):
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, not {layout!r}")
        if not 1 <= max_counter_gap < COUNTER_MOD // 2:
            raise ValueError("max_counter_gap must be in 1..127")
        self.layout = layout
        self.is_fd = layout == "fd"
        self.max_counter_gap = max_counter_gap
        self.resync_after = max(1, resync_after)
        self._clock_ns = clock_ns
        self.on_reject = on_reject
        # protocol.security.Authenticator of states, commands and heartbeats (the session's), or None: security
        # off, or (with hello_auth) no session yet: then every such message is refused as "session"
        self.auth = auth
        self.hello_auth = hello_auth  # the session handshake's (the rig key's); None: auth's
        self.mac = auth is not None or hello_auth is not None  # authenticated frames (and the Hello frames)
        self.seq_window = max(1, seq_window)
        # With auth the window is on the full seq; without, on the 8-bit counter's forward distance.
        window = self.seq_window if self.mac else max_counter_gap
        self._restarts = RestartGuard(restart_holdoff_ns, clock_ns)  # per sender Role
        self.signals = SignalMap(layout, self.mac)
        self._groups = self.signals.groups
        self._streams = {
            kind: _Stream(SeqWindow(window, self.resync_after),
                          FrameSets(len(frames), lambda c, n, kind=kind: self._given_up(kind, c, n)))
            for kind, frames in self._groups.items()
        }  # fmt: skip
        self._sent_states: list[tuple[int, int] | None] = [None] * COUNTER_MOD  # counter -> (seq, send_ns)
        self.hb_sender_id = {Role.PLANT: 0, Role.CONTROLLER: 0}
        self.stats = {"lost": 0, "resyncs": 0, "restarts": 0, "incomplete_sets": 0}
        self.side_rejects: dict[str, int] = {}

    @property
    def restart_holdoff_ns(self) -> int:
        return self._restarts.holdoff

    @restart_holdoff_ns.setter
    def restart_holdoff_ns(self, value: int) -> None:
        self._restarts.holdoff = value

    def set_session(self, auth, peer_role: Role) -> None:
        """A new session key (None: dropped): the peer's streams start over under it."""
        self.auth = auth
        for kind, st in self._streams.items():
            if STREAM_SENDER_ROLE[kind] == peer_role and kind not in HELLO_KINDS:
                st.reset()
        self._restarts.forget(peer_role)

    def frame_ids(self, kinds: tuple[str, ...] | None = None) -> set[int]:
        """Arbitration ids of the given stream kinds (all if None)."""
        return {f.frame_id for k, fs in self._groups.items() if kinds is None or k in kinds for f in fs}

    def tx_ids(self, role: int) -> set[int]:
        """Ids a node of this role transmits (Role.PLANT or Role.CONTROLLER)."""
        return self.frame_ids(tuple(k for k, r in STREAM_SENDER_ROLE.items() if r == role))

    # ---- encode ----------------------------------------------------------------------------------
    def encode(self, msg: Message) -> list[can.Message]:
        counter = msg.seq % COUNTER_MOD
        kind, values = self.signals.signals(msg, counter)
        if kind == "state":
            self._sent_states[counter] = (msg.seq, msg.send_time_ns)
        datas = self.signals.pack(kind, values, type(msg).__name__)
        if self.mac:
            last = self._groups[kind][-1]
            if kind in HELLO_KINDS:
                tag = (self.hello_auth or self.auth).tag(STREAM_SENDER_ROLE[kind], self._hello_tag_input(kind, datas),
                                                         last.mac_len)  # fmt: skip
            elif self.auth is None:
                raise CanEncodeError("range", f"{type(msg).__name__}: no session key yet")
            else:
                tag = self._tag(kind, datas, msg.seq, msg.state_seq if type(msg) is TorqueCommand else None)
            datas[-1] = datas[-1][: last.mac_off] + tag + datas[-1][last.mac_off + last.mac_len :]
        return self.signals.frames(kind, datas)

    def _tag(self, kind: str, datas: list[bytes], seq: int, state_seq: int | None = None) -> bytes:
        """MAC of one message: frame ids + data before the Mac signal + the full seq (the freshness value);
        a command's also covers the full seq of the state it answers (see _tag_input)."""
        n = self._groups[kind][-1].mac_len
        return self.auth.tag(STREAM_SENDER_ROLE[kind], self._tag_input(kind, datas, seq, state_seq), n)

    # ---- decode ----------------------------------------------------------------------------------
    def decode(self, frame: can.Message, data_sender_id: int | None = None) -> Message | None:
        """Decode one inbound frame; raise DecodeError(reason) to reject it. Never raises anything else."""
        f, values = self.signals.unpack(frame)
        counter = values["Counter"]
        st = self._streams[f.kind]
        is_hb = f.kind in HEARTBEAT_KINDS
        if is_hb and data_sender_id and "SenderId" in values and values["SenderId"] != data_sender_id:
            # another node claiming the peer's role: refused before it can touch any stream state (a
            # Restart from it used to reset the real peer's streams, locking its commands out)
            raise DecodeError("sender", f"{f.name}: SenderId {values['SenderId']}, expected {data_sender_id}")
        # Counter 0 of a heartbeat may be a restart (seq 0), which is allowed to repeat: decided below.
        if st.last_counter is not None and counter == st.last_counter and not (is_hb and counter == 0):
            raise DecodeError("counter", f"{f.name}: counter {counter} repeats the last message")
        sets = st.sets.add(f.name, counter, f.index, values, bytes(frame.data))
        if sets is None:
            return None
        merged: dict = {}
        for part, _ in sets.values():
            merged.update(part)
        if f.kind in HELLO_KINDS:
            return self._complete_hello(f.kind, st, merged, sets, data_sender_id)
        if self.mac:
            if self.auth is None:
                raise DecodeError("session", f"{f.kind} before the session handshake")
            return self._complete_authenticated(f.kind, st, merged, sets, data_sender_id)
        st.sets.give_up_older()
        if not (is_hb and merged["Restart"]):  # a Restart: the window does not apply, _build resets the streams
            self._advance_counter(st, f.kind, counter)
        return self._build(f.kind, merged, st, data_sender_id)

    def _complete_authenticated(self, kind: str, st: _Stream, v: dict, sets: dict, data_sender_id: int | None):
        """A complete authenticated message: rebuild the freshness value, verify the MAC, and only then let
        it change the stream (window / resync, Restart, older incomplete sets)."""
        fresh = (v["FreshnessHigh"] << COUNTER_BITS) | v["Counter"]
        restart = kind in HEARTBEAT_KINDS and v["Restart"]
        window = st.window
        if restart:
            if fresh != 0:
                raise DecodeError("counter", f"{kind}: Restart with freshness {fresh}, not 0")
            seq = 0
        else:
            # the first message of a stream: seq = its 32 bits (senders keep their seqs below 2**32: a plant's
            # base is random below 2**31 and rebased at a session start once past it, plant_emulator.node);
            # later ones: the next value above the stream's seq with those low 32 bits, at most half the range
            seq = window.next_above(fresh, FRESHNESS_BITS)
            if window.last is not None and seq - window.last >= _FRESH_HALF:
                raise DecodeError("counter", f"{kind}: freshness {fresh} not after the stream's seq {window.last}")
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
        role = STREAM_SENDER_ROLE[kind]
        if not self.auth.verify(role, self._tag_input(kind, datas, seq, state_seq), tag):
            raise DecodeError("mac", f"{kind}: MAC does not verify (seq {seq})")
        if restart:
            if not self._restarts.quiet(role):
                since_ns = self._restarts.since_last_ok(role)
                raise DecodeError("restart", f"{kind}: Restart {since_ns * 1e-6:.1f} ms after a valid message of "
                                             "that peer (a replay: the peer is alive)")  # fmt: skip
        else:
            # beyond the window: authentic (the MAC verified), but only a run of consecutive messages proves a
            # live sender rather than one corrupted-yet-valid outlier; then follow it
            if window.admit(seq) == WINDOW:
                raise DecodeError("counter", f"{kind}: seq {seq} more than {window.window} after {window.last}")
            self._count_advance(window)
        st.sets.give_up_older()
        st.last_counter = v["Counter"]
        msg = self._build(kind, v, st, data_sender_id)
        # the peer said it leaves (authenticated, in sequence): its restart needs no holdoff (as in the inbound
        # filter; a serving plant's next controller comes at once)
        self._restarts.valid(role, leaving=type(msg) is Heartbeat and msg.status == STATUS_STOPPING)
        return msg

    def _complete_hello(self, kind: str, st: _Stream, v: dict, sets: dict, data_sender_id: int | None):
        """A complete Hello of the session handshake: its MAC (the rig key) over the frames' ids and data. No
        freshness: a replayed Hello changes no key (protocol.session)."""
        group = self._groups[kind]
        datas = [sets[i][1] for i in range(len(group))]
        last = group[-1]
        tag = datas[-1][last.mac_off : last.mac_off + last.mac_len]
        role = STREAM_SENDER_ROLE[kind]
        if not (self.hello_auth or self.auth).verify(role, self._hello_tag_input(kind, datas), tag):
            raise DecodeError("mac", f"{kind}: MAC does not verify")
        st.sets.give_up_older()
        return self.signals.hello(v, self._sender(kind, data_sender_id), role)

    def _hello_tag_input(self, kind: str, datas: list[bytes]) -> bytes:
        group = self._groups[kind]
        last = group[-1]
        parts = [f.id_bytes + d for f, d in zip(group[:-1], datas[:-1], strict=True)]
        parts.append(last.id_bytes + datas[-1][: last.mac_off])
        return b"".join(parts)

    def _advance_counter(self, st: _Stream, kind: str, counter: int) -> None:
        """Unauthenticated: advance the stream's full seq by the counter's forward distance (1..256) for a
        completed set, or refuse it (a replay, or too far: a run of consecutive counters resyncs)."""
        window = st.window
        seq = counter if st.last_counter is None else window.last + ((counter - st.last_counter - 1) % COUNTER_MOD) + 1
        if window.admit(seq) is not None:
            raise DecodeError("counter", f"{kind}: counter {counter} outside the window after {st.last_counter}")
        self._count_advance(window)
        st.last_counter = counter

    def _count_advance(self, window: SeqWindow) -> None:
        if window.resynced:
            self.stats["resyncs"] += 1
        else:
            self.stats["lost"] += window.skipped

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

    def _given_up(self, kind: str, counter: int, held: int) -> None:
        """An incomplete set is given up: each frame it held is a rejection ("counter"), as every other
        rejected frame is counted one by one."""
        self.stats["incomplete_sets"] += 1
        self.side_rejects["counter"] = self.side_rejects.get("counter", 0) + held
        if self.on_reject is not None:
            for _ in range(held):
                self.on_reject("counter", f"{kind}: incomplete frame set with counter {counter} ({held} frames)")

    def _sender(self, kind: str, data_sender_id: int | None) -> int:
        if data_sender_id is not None:
            return data_sender_id
        return self.hb_sender_id[STREAM_SENDER_ROLE[kind]]

    def _build(self, kind: str, v: dict, st: _Stream, data_sender_id: int | None) -> Message:
        now_ns = self._clock_ns()
        if kind == "state":
            return self.signals.joint_state(v, self._sender(kind, data_sender_id), st.window.last, st.plant_time,
                                            now_ns)  # fmt: skip
        if kind == "command":
            return self.signals.torque_command(v, self._sender(kind, data_sender_id), st.window.last,
                                               self._sent_states[v["StateCounter"]], now_ns)  # fmt: skip
        role = v["Role"]
        if v["Restart"]:
            # Peer restarted (seq 0): its streams start over, as the inbound filter forgets its seq history.
            self.stats["restarts"] += 1
            for k, s in self._streams.items():
                if STREAM_SENDER_ROLE[k] == role:
                    s.reset(keep_sets=k == kind)
            st.window.reset(0)
            st.last_counter = v["Counter"]
        self.hb_sender_id[role] = v["SenderId"]
        return self.signals.heartbeat(v, st.window.last, now_ns)
