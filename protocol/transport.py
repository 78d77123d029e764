"""The one transport interface (modelled on python-can's BusABC) and the inbound filter every backend uses.

A backend (Zenoh, CAN) subclasses Transport and implements four small hooks:

    _encode(msg) -> item          message -> whatever the backend writes (bytes, a can.Message, ...)
    _decode(item) -> msg          raises protocol.codec.DecodeError(reason) for invalid input
    _write(item) -> None          put one item on the wire (must be thread-safe: the fault pump calls it)
    _write_control(payload)       optional: a state's or command's codec bytes onto the wire in one native call
                                  (Zenoh binds its publisher's put); unset: _write(_control_item(payload))
    _close_backend() -> None

and calls `self._deliver(item)` from its receive thread/callback for every inbound item. The base class
does the rest: fault injection on send, decode + InboundFilter on receive, the bounded inbound queue,
counters. A backend whose items are not bytes overrides `_corrupt_item` for the fault injector.

Rejection reasons counted in `rejects` (reason -> count):
    codec:   "length", "version", "type", "crc", "nonfinite", "mac", "key", "session"   (see protocol.codec;
             the CAN codec adds "unknown_id", "dlc", "counter", "range", "sender", "mac", "restart")
    filter:  "role"     a message type this role never receives (e.g. a JointState at the plant), or a
                        Heartbeat whose role field is not the peer's role
             "sender"   sender_id is not the paired peer (a second controller), or a non-Heartbeat
                        message before pairing
             "seq"      seq not strictly greater than the last accepted seq of that sender and type
             "window"   seq more than seq_window ahead of the last accepted one (a corrupted or forged huge
                        seq must not lock the real sender out); `resync_after` consecutive seqs out there
                        are followed (a sender back after a long gap)
             "restart"  a peer's restart heartbeat (seq 0) while that peer is alive (restart_holdoff_s)
             "range"    |tau_i| > tau_max_Nm (NaN also fails this test) in a TorqueCommand
    queue:   "overflow" a valid message was dropped because the inbound queue was full (oldest first)

Session keys (with `auth`, security.mode mac; protocol.session): the base class runs the handshake. A Hello
rides on each heartbeat sent while this side has no session, every Hello received is answered at once (it is
consumed here, never queued or filtered), and states, commands and heartbeats are tagged and verified with
`data_auth`, the current session's key: none is sent before there is one. A new session makes the filter
(and the CAN codec) forget the peer's streams. `end_session()` drops the key (a serving plant between
controllers); `establish_session()` / `adopt_session()` are for tests and benches.
"""

from __future__ import annotations

import logging
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from protocol.codec import DecodeError, encode_torque_command, joint_state_encoder
from protocol.faults import FaultConfig, FaultInjector, corrupt_bytes
from protocol.freshness import RestartGuard, SeqWindow
from protocol.messages import STATUS_STOPPING, Heartbeat, Hello, JointState, Message, Role, TorqueCommand
from protocol.session import SessionHandshake

log = logging.getLogger(__name__)

__all__ = ["InboundFilter", "InboundFilterConfig", "Message", "Role", "Transport"]

# What each role may receive (its peer announces the peer's Role in Heartbeat.role).
_ACCEPTED_TYPES: dict[Role, tuple[type, ...]] = {
    Role.PLANT: (TorqueCommand, Heartbeat),
    Role.CONTROLLER: (JointState, Heartbeat),
}


class InboundFilterConfig(BaseModel):
    """Checks applied to every inbound message, whatever the transport."""

    model_config = ConfigDict(extra="forbid")

    peer_sender_id: int = Field(
        default=0,
        ge=0,
        le=2**32 - 1,
        description="sender_id of the only peer accepted; 0 = pair with the first peer Heartbeat",
    )
    tau_max_Nm: float = Field(
        default=200.0, gt=0.0, le=1e5, description="reject TorqueCommands with any |tau_i| above this, N*m"
    )
    rx_queue_len: int = Field(
        default=64, ge=1, le=65536, description="inbound queue capacity, messages (oldest dropped when full)"
    )
    log_interval_s: float = Field(
        default=1.0,
        ge=0.0,
        le=3600.0,
        description="at most one log line per rejection reason per interval, s",
    )
    seq_window: int = Field(
        default=1000,
        ge=1,
        le=2**31,
        description="largest forward jump of a sender's seq accepted, messages (1 s at 1 kHz); the CAN codec's "
        "window too when messages are authenticated",
    )
    resync_after: int = Field(
        default=3,
        ge=1,
        le=100,
        description="consecutive seqs beyond the window after which the filter follows the sender, count",
    )


class InboundFilter:
    """Accepts or rejects decoded inbound messages; counts and logs (rate-limited) every rejection.

    Transport-agnostic: it sees messages (or a codec reason), never bytes or frames.

    Pairing: with peer_sender_id = 0 the filter pairs with the sender_id of the first Heartbeat that
    announces the peer's role; until then every other message is rejected as "sender". Pairing is first
    come, first served: it keeps a stray second controller out once a first one is paired, but it is no
    authentication (use Zenoh ACL / TLS for that).

    Sequence numbers: per (sender, message type) seq must strictly increase, which rejects duplicates,
    replays of old traffic and out-of-order arrivals, and may jump ahead by at most seq_window (else
    "window": one huge seq cannot lock the real sender out; resync_after consecutive ones are followed).
    One reset is allowed: a Heartbeat with seq 0 from the paired peer means "I restarted" and clears that
    peer's seq history (so a restarted controller with the same sender_id is not locked out). With
    `restart_holdoff_s` set (authenticated transports) the reset is honoured only when the peer sent
    nothing valid for that long, or its last valid message was a STOPPING heartbeat (it left), so a
    replayed seq-0 heartbeat changes nothing while the peer is alive.
    Forged traffic is stopped by the MAC in the codec (protocol.security), before this filter.

    Thread-safe: backends may call it from several receive threads.
    """

    def __init__(
        self,
        role: Role | str,
        config: InboundFilterConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        name: str = "",
        restart_holdoff_s: float | None = None,
    ):
        role = Role.of(role)
        self.role = role
        self.config = config or InboundFilterConfig()
        self._clock = clock
        self._name = name or role.label
        self._accepted_types = _ACCEPTED_TYPES[role]
        self._peer_role = role.peer
        self._tau_max = self.config.tau_max_Nm
        # the plant's: does this state seq belong to a state it sent in this session? A command answering any
        # other is refused before it touches the seq history ("state"), so replayed commands of an earlier run
        # (MAC-valid under a service key) cannot pre-empt the real controller's seqs
        self.answers_state: Callable[[int], bool] | None = None
        self.peer_id: int | None = self.config.peer_sender_id or None
        self._windows: dict[tuple[int, type], SeqWindow] = {}  # (sender, message type) -> its seq window
        self._restarts = RestartGuard(restart_holdoff_s, clock)
        self._restart_holdoff_s = restart_holdoff_s
        self._refused_restart: set[int] = set()  # senders whose seq-0 restart came within the holdoff
        self.resyncs = 0
        self.rejects: dict[str, int] = {}
        self.accepted = 0
        self._lock = threading.Lock()
        # Rate-limited logging: per reason, time of last line and count since then.
        self._log_last_s: dict[str, float] = {}
        self._log_pending: dict[str, int] = {}

    def check(self, msg: Any) -> str | None:
        """Return None if msg is accepted (and record its seq), else the rejection reason (counted)."""
        with self._lock:
            reason = self._check_locked(msg)
            if reason is None:
                self.accepted += 1
                return None
            self._count(reason, msg)
            return reason

    def reject(self, reason: str, detail: Any = None) -> None:
        """Count a rejection decided elsewhere (a codec DecodeError, a queue overflow)."""
        with self._lock:
            self._count(reason, detail)

    def _check_locked(self, msg: Any) -> str | None:
        mtype = type(msg)
        if mtype not in self._accepted_types:
            return "role"
        sender = msg.sender_id
        if mtype is Heartbeat:
            if msg.role != self._peer_role:
                return "role"
            if self.peer_id is None:
                self.peer_id = sender
                log.info("%s: paired with peer sender_id %d (first heartbeat)", self._name, sender)
            elif sender != self.peer_id:
                return "sender"
            holdoff = self._restart_holdoff_s
            hb_window = self._windows.get((sender, Heartbeat))
            last_hb = None if hb_window is None else hb_window.last
            restart = msg.seq == 0 and (holdoff is None or last_hb is not None)
            # A restart refused within the holdoff (a peer killed with -9 and restarted by systemd at once: no
            # parting STOPPING heartbeat) is taken once the old stream has been silent for the holdoff and the
            # new one goes on from below the old seqs; otherwise its whole handshake was rejected as "seq"
            late_restart = (sender in self._refused_restart and last_hb is not None and msg.seq <= last_hb
                            and holdoff is not None)
            if restart or late_restart:
                # Peer restart announcement (with a holdoff: only a seq-0 heartbeat after others is one; the
                # first heartbeat may come after the first commands, another key's message can overtake it)
                if not self._restarts.quiet(sender):
                    if restart:
                        self._refused_restart.add(sender)
                        return "restart"
                    return "seq"
                self._refused_restart.discard(sender)
                self._forget_streams(sender)
        elif sender != self.peer_id:
            return "sender"
        if mtype is TorqueCommand:  # stateless checks before anything that looks at or changes seq state
            tau_max = self._tau_max
            for tau_i in msg.tau:
                if not abs(tau_i) <= tau_max:  # NaN fails too
                    return "range"
            answers = self.answers_state
            if answers is not None and not answers(msg.state_seq):
                return "state"
        key = (sender, mtype)
        window = self._windows.get(key)
        if window is None:
            window = self._windows[key] = SeqWindow(self.config.seq_window, self.config.resync_after)
        last = window.last
        reason = window.admit(msg.seq)
        if reason is not None:
            return reason
        if window.resynced:
            self.resyncs += 1
            log.warning("%s: following sender %d's seq %d (was %d: %d consecutive seqs beyond the window)",
                        self._name, sender, msg.seq, last, self.config.resync_after)
        # the peer said it is leaving (authenticated, in sequence): its restart needs no holdoff. A service
        # plant's next controller starts with seq 0 within a fraction of a second of the last one's parting
        # heartbeat on a fast machine; refused, its whole handshake was rejected as "seq"
        self._restarts.valid(sender, leaving=mtype is Heartbeat and msg.status == STATUS_STOPPING)
        return None

    def peer_quiet(self) -> bool:
        """Has the paired peer been silent for the restart holdoff (or said it leaves)? True when unpaired."""
        with self._lock:
            return self.peer_id is None or self._restarts.quiet(self.peer_id)

    def forget_peer(self) -> None:
        """A new session with the peer (protocol.session): its streams start over, as after a restart."""
        with self._lock:
            sender = self.peer_id
            if sender is not None:
                self._forget_streams(sender)
                self._restarts.forget(sender)
                self._refused_restart.discard(sender)

    def _forget_streams(self, sender: int) -> None:
        """Forget a sender's seq history (it restarted)."""
        for key in [k for k in self._windows if k[0] == sender]:
            del self._windows[key]

    def summary(self) -> str:
        """What the rejections mean, in words, for a status line ("" if nothing was rejected)."""
        with self._lock:
            r = dict(self.rejects)
        words = []
        forged = r.get("mac", 0)
        if forged:
            words.append(f"rejected {forged} forged message{'s' if forged != 1 else ''} (MAC)")
        named = {"sender": "from a foreign sender", "seq": "replayed or out of order", "window": "with a seq "
                 "far ahead", "restart": "replayed restart heartbeat(s)", "key": "on the wrong key or id",
                 "state": "answering no state this plant sent", "session": "before the session handshake"}
        for reason, what in named.items():
            if r.get(reason):
                words.append(f"{r[reason]} {what}")
        rest = sum(v for k, v in r.items() if k != "mac" and k not in named)
        if rest:
            words.append(f"{rest} other rejection{'s' if rest != 1 else ''} (malformed, overflow, ...)")
        return "; ".join(words)

    def _count(self, reason: str, detail: Any) -> None:
        self.rejects[reason] = self.rejects.get(reason, 0) + 1
        pending = self._log_pending.get(reason, 0) + 1
        now = self._clock()
        last = self._log_last_s.get(reason)
        if last is None or now - last >= self.config.log_interval_s:
            since = "" if last is None else f" in the last {now - last:.1f} s"
            log.warning(
                "%s: rejected %d inbound message(s) (%s)%s, %d in total; latest: %.200r",
                self._name, pending, reason, since, self.rejects[reason], detail,
            )  # fmt: skip
            self._log_last_s[reason] = now
            self._log_pending[reason] = 0
        else:
            self._log_pending[reason] = pending


_NO_KEY = object()  # Transport._state_encoding before its first encoder


class Transport(ABC):
    """One bidirectional link between the plant and the controller.

    send(msg): encode and write (through the fault injector when faults are configured).
    recv(timeout_s): next VALID inbound message in arrival order, or None after timeout_s
        (0 polls, None blocks). Invalid input never raises: it is counted in `rejects`.
    Counters: `sent` (send() calls, whatever faults then do), `received` (messages queued for recv),
    `rejects` (reason -> count, see the module docstring).
    """

    def __init__(
        self,
        role: Role | str,
        filter_config: InboundFilterConfig | None = None,
        faults: FaultConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        name: str = "",
        pump_thread: bool = True,
        auth=None,
        restart_holdoff_s: float = 0.5,
    ):
        role = Role.of(role)
        name = name or role.label
        self.role = role
        # protocol.security.Authenticator of the rig key (security.mode mac) or None. With it every message but
        # the session handshake's Hellos is tagged and verified under the session key (protocol.session)
        self.auth = auth
        self.handshake = SessionHandshake(role, auth) if auth is not None else None
        self.session_auth = None  # the current session's Authenticator (None: no session yet)
        self.unsent_no_session = 0  # messages send() dropped because no session key existed yet
        # send_state's encoder (protocol.codec.joint_state_encoder) and the key it was made for, remade when the
        # key changes (_NO_KEY: none made yet)
        self._state_encoding: tuple = (_NO_KEY, None)
        self._sender_id = 0  # ours, from the last heartbeat we sent (a Hello carries it)
        self._session_lock = threading.Lock()  # a key change and its stream resets, as one step
        self.filter = InboundFilter(role, filter_config, clock=clock, name=name,
                                    restart_holdoff_s=restart_holdoff_s if auth is not None else None)
        self.sent = 0
        self.received = 0
        self._queue: deque = deque()
        self._queue_len = self.filter.config.rx_queue_len
        self._queue_cv = threading.Condition()
        self._closed = False
        # Faults off (the normal case) costs one `is None` test per send.
        self._faults: FaultInjector | None = None
        self._pump: threading.Thread | None = None
        self._pump_cv = threading.Condition()
        if faults is not None and faults.enabled:
            self._faults = FaultInjector(faults, clock=clock, corrupt=self._corrupt_item)
            if faults.needs_timer and pump_thread:
                self._pump = threading.Thread(target=self._pump_loop, name=f"{name}-faults", daemon=True)
                self._pump.start()

    @property
    def rejects(self) -> dict[str, int]:
        return self.filter.rejects

    @property
    def peer_id(self) -> int | None:
        """sender_id of the paired peer (configured or learned from its first Heartbeat), else None."""
        return self.filter.peer_id

    @property
    def fault_stats(self) -> dict[str, int] | None:
        return None if self._faults is None else self._faults.stats

    # What a backend adds about itself (overridden where it has more to say).
    carries_heartbeat_extras = True  # False where the wire has no room for Heartbeat.extra (classic CAN)

    def backend_metrics(self) -> dict | None:
        """The backend's own section of a metrics file's transport block (None: nothing to add)."""
        return None

    def wait_for_peer(self, timeout_s: float | None = None) -> bool:
        """Block until the peer can receive what we send (backend-specific); True by default."""
        return True

    # ---- session keys (protocol.session) ---------------------------------------------------------
    @property
    def data_auth(self):
        """The Authenticator states, commands and heartbeats are tagged and verified with (None: untagged)."""
        return self.auth if self.handshake is None else self.session_auth

    @property
    def hello_auth(self):
        """The Authenticator of the handshake's Hellos (the rig key's), None without sessions."""
        return self.auth if self.handshake is not None else None

    def _auth_for(self, msg: Any):
        return self.hello_auth if type(msg) is Hello else self.data_auth

    def end_session(self) -> None:
        """Drop the session key (a serving plant between two controllers): nothing of the session verifies any
        more; the next heartbeat sent offers a fresh session."""
        if self.handshake is not None:
            with self._session_lock:
                self.handshake.end_session()
                self._use_session(None)

    def adopt_session(self, nonce_plant: int, nonce_controller: int):
        """Use the session of these nonces as if the handshake had made it; returns its Authenticator (tests
        and benches that inject messages encoded with it)."""
        with self._session_lock:
            auth = self.handshake.adopt(nonce_plant, nonce_controller)
            self._use_session(auth)
        return auth

    def establish_session(self, sender_id: int | None = None, timeout_s: float = 2.0, poll_s: float = 0.02) -> bool:
        """Run the handshake until this side has a session key (what a node's heartbeats do): send our Hello
        every poll_s (sender_id: ours, else the one of the last heartbeat sent). True at once without sessions
        (security off)."""
        if self.handshake is None:
            return True
        if sender_id is not None:
            self._sender_id = sender_id
        deadline = time.monotonic() + timeout_s
        while self.session_auth is None:
            hello = self.handshake.offer(self._sender_id)
            if hello is not None:
                self._send_hello(hello)
            if time.monotonic() >= deadline:
                return self.session_auth is not None
            time.sleep(poll_s)
        return True

    def _use_session(self, auth) -> None:
        self.session_auth = auth
        self.filter.forget_peer()  # the peer's streams start over under the new key
        self._session_changed(auth)

    def _session_changed(self, auth) -> None:  # noqa: B027  (a hook: most backends need nothing)
        """Backend hook: the session key changed (None: dropped)."""

    def _send_hello(self, hello: Hello) -> None:
        """Write a Hello (not through the fault injector: the handshake is not part of the traffic faults act
        on); a broken link never raises here (a receive thread may call it)."""
        try:
            self._write(self._encode(hello))
        except Exception as exc:
            log.debug("%s: hello not sent: %s", self.filter._name, exc)

    def _on_hello(self, hello: Hello) -> None:
        hs = self.handshake
        if hs is None or hello.role != self.role.peer:
            self.filter.reject("role" if hs is not None else "type", hello)
            return
        # (no sender check: a Hello's tag proves the rig key, its sender_id is informational (a reply may come
        # before this side's first heartbeat told it its own); the filter pairs by sender id on the heartbeats)
        with self._session_lock:  # (the reply is sent outside: on a loopback link its answer comes back here)
            reply, new_auth = hs.on_hello(hello, self._sender_id, self.filter.peer_quiet())
            if new_auth is not None:
                self._use_session(new_auth)
        if new_auth is not None:
            log.info("%s: session key %d taken (nonces plant %x, controller %x)", self.filter._name, hs.sessions,
                     *hs.nonces)
        if reply is not None:
            self._send_hello(reply)

    # ---- backend hooks -------------------------------------------------------------------------
    @abstractmethod
    def _encode(self, msg: Message) -> Any: ...

    @abstractmethod
    def _decode(self, item: Any) -> Message: ...

    @abstractmethod
    def _write(self, item: Any) -> None: ...

    @abstractmethod
    def _close_backend(self) -> None: ...

    def _corrupt_item(self, item: Any, rng, n_bytes: int) -> Any:
        return corrupt_bytes(item, rng, n_bytes)

    # ---- public API ----------------------------------------------------------------------------
    def send(self, msg: Message) -> None:
        if self._closed:
            raise RuntimeError("transport is closed")
        hs = self.handshake
        if hs is not None:
            if type(msg) is Heartbeat:  # the handshake rides on the heartbeats
                self._sender_id = msg.sender_id
                if msg.status == STATUS_STOPPING and self.role is Role.CONTROLLER:
                    hs.leaving = True
                hello = hs.offer(msg.sender_id)
                if hello is not None:
                    self._send_hello(hello)
            if self.session_auth is None:
                self.unsent_no_session += 1
                return
        item = self._encode(msg)
        self.sent += 1
        if self._faults is None:
            self._write(item)
            return
        with self._pump_cv:
            now_items = self._faults.submit(item)
            self._pump_cv.notify()
        for it in now_items:
            self._write(it)

    # A backend whose wire item for a state or a command is its codec bytes (protocol.codec) defines
    # _control_item(payload) -> item: send_state and send_command then encode without building the message
    _control_item = None

    # A backend whose write of a state's or command's codec bytes is one native call (Zenoh's publisher.put) binds
    # it here: send_state and send_command then call it with the bytes, no Python frame between the encoding and
    # the wire; None: _write(_control_item(payload))
    _write_control = None

    def send_state(self, sender_id: int, seq: int, plant_time_ns: int, send_time_ns: int, q1: float, q2: float,
                   qd1: float, qd2: float, fx: float, fy: float, flags: int, pass_index: int,
                   write: bool = True) -> None:
        """send(JointState(...)) from its fields (the plant's send every cycle): the same bytes on the wire, the
        same counts and checks. Where the backend writes codec bytes (_control_item) and no faults are injected,
        the fields go straight into protocol.codec.encode_joint_state, without the message object and the
        dispatch on its type; anywhere else, send() of the message.

        write=False (warm_send_state, the live plant's warm-up in the timer's spin): the same code up to the
        encoding, CRC and tag under the same key, then nothing written, counted or numbered: one code object
        for both, so the warm-up runs the very bytecode (and its specialisations) the send runs after it."""
        if self._control_item is None or self._faults is not None or self._closed or self.role is not Role.PLANT:
            if write:
                self.send(JointState(sender_id, seq, plant_time_ns, send_time_ns, (q1, q2), (qd1, qd2), (fx, fy),
                                     flags, pass_index))
            return
        auth = self.auth if self.handshake is None else self.session_auth
        if auth is None and self.handshake is not None:
            if write:
                self.unsent_no_session += 1  # no session key yet: as send() does
            return
        key, encode = self._state_encoding
        if key is not auth:  # the first state under this key (a session's, or the rig's)
            key, encode = self._state_encoding = (auth, joint_state_encoder(auth))
        payload = encode(sender_id, seq, plant_time_ns, send_time_ns, q1, q2, qd1, qd2, fx, fy, flags, pass_index)
        if write:
            self.sent += 1
            put = self._write_control
            if put is None:
                self._write(self._control_item(payload))
            else:
                put(payload)

    def warm_send_state(self, sender_id: int, seq: int, plant_time_ns: int, send_time_ns: int, q1: float, q2: float,
                        qd1: float, qd2: float, fx: float, fy: float, flags: int, pass_index: int) -> None:
        """send_state's encoding, CRC and tag (the same key, the same code: send_state with write=False), thrown
        away: nothing is written or counted (the live plant runs it in the timer's spin so that the send after
        the deadline is not the first touch of that code, plant.warm_cycle). Does nothing where send_state would
        not encode itself."""
        self.send_state(sender_id, seq, plant_time_ns, send_time_ns, q1, q2, qd1, qd2, fx, fy, flags, pass_index,
                        False)

    def send_command(self, sender_id: int, seq: int, state_seq: int, state_send_time_ns: int, send_time_ns: int,
                     tau1: float, tau2: float, kn: float, flags: int) -> None:
        """send(TorqueCommand(...)) from its fields (the controller's send every cycle), as send_state."""
        if (self._control_item is None or self._faults is not None or self._closed
                or self.role is not Role.CONTROLLER):
            self.send(TorqueCommand(sender_id, seq, state_seq, state_send_time_ns, send_time_ns, (tau1, tau2), kn,
                                    flags))
            return
        auth = self.auth if self.handshake is None else self.session_auth
        if auth is None and self.handshake is not None:
            self.unsent_no_session += 1
            return
        payload = encode_torque_command(sender_id, seq, state_seq, state_send_time_ns, send_time_ns, tau1, tau2, kn,
                                        flags, auth)
        self.sent += 1
        put = self._write_control
        if put is None:
            self._write(self._control_item(payload))
        else:
            put(payload)

    def hold_heartbeats(self, on: bool) -> None:  # noqa: B027  (a hook: most backends need nothing)
        """A backend that decodes the heartbeat key on a receive thread of its own (protocol.zenoh_transport's pull
        path) keeps its samples raw while this is on, for take_heartbeats() to decode in the caller's thread, and
        wakes no blocked recv() for them; off: it takes what it holds and decodes on its thread again. The live
        plant's timed loop holds them (plant_emulator.daemon), so that the heartbeat's decode runs where the cycle
        has slack, not on the receive thread while the cycle waits for its answer or its wake-up."""

    def take_heartbeats(self) -> int:
        """hold_heartbeats: decode, filter and queue (Hellos: the handshake) the heartbeat key's samples held
        since the last call, in the caller's thread; the next recv() returns them. Returns how many were taken."""
        return 0

    def idle(self) -> None:  # noqa: B027  (a hook: most backends need nothing)
        """The caller's loop is about to sleep until its next deadline: a moment for a backend's own threads
        (protocol.zenoh_transport's pull waker) that costs the loop nothing."""

    def warm_recv(self) -> None:  # noqa: B027  (a hook: most backends need nothing)
        """The live plant's warm-up in the timer's spin (plant.warm_cycle): a backend whose receive runs native
        code of its own (protocol.zenoh_transport's pull ring) runs it once now, so that the cycle's drain after
        the deadline does not meet it cold; what it takes in, the next recv() returns first (nothing dropped or
        reordered)."""

    def recv(self, timeout_s: float | None = 0.0) -> Message | None:
        with self._queue_cv:
            if not self._queue:
                if timeout_s is not None and timeout_s <= 0.0:
                    return None
                self._queue_cv.wait_for(lambda: self._queue or self._closed, timeout_s)
                if not self._queue:
                    return None
            return self._queue.popleft()

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._pump_cv:
            self._pump_cv.notify()
        if self._pump is not None:
            self._pump.join(timeout=1.0)
        with self._queue_cv:
            self._queue_cv.notify_all()
        self._close_backend()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- receive path (backend thread) -----------------------------------------------------------
    def _accept(self, item: Any) -> Message | None:
        """Decode and filter one inbound item: the message, or None (rejected and counted). Never raises."""
        try:
            msg = self._decode(item)
        except DecodeError as exc:
            self.filter.reject(exc.reason, exc)
            return None
        except Exception as exc:  # a backend decoder bug must not kill the receive thread
            self.filter.reject("type", exc)
            return None
        if type(msg) is Hello:  # the session handshake: consumed here, never queued
            self._on_hello(msg)
            return None
        if self.filter.check(msg) is not None:
            return None
        return msg

    def _deliver(self, item: Any) -> None:
        """Decode, filter and queue one inbound item. Never raises."""
        msg = self._accept(item)
        if msg is None:
            return
        with self._queue_cv:
            if len(self._queue) >= self._queue_len:
                self._queue.popleft()
                overflow = True
            else:
                overflow = False
            self._queue.append(msg)
            self.received += 1
            self._queue_cv.notify()
        if overflow:
            self.filter.reject("overflow", "inbound queue full, oldest dropped")

    def pump_due(self) -> int:
        """Write the delayed / held items whose time has come (what the pump thread does, for a transport
        made with pump_thread=False and driven by an injected clock). Returns how many were written."""
        if self._faults is None:
            return 0
        with self._pump_cv:
            due = self._faults.due()
        for it in due:
            self._write(it)
        return len(due)

    # ---- fault pump: writes delayed / held items when they fall due -------------------------------
    def _pump_loop(self) -> None:
        faults = self._faults
        assert faults is not None
        while not self._closed:
            with self._pump_cv:
                due = faults.due()
                if not due:
                    next_s = faults.next_due_s()
                    wait = 0.05 if next_s is None else max(0.0, next_s - faults.now())
                    self._pump_cv.wait(min(wait, 0.05))
                    continue
            for it in due:
                try:
                    self._write(it)
                except Exception as exc:  # closed underneath us, etc.
                    log.debug("fault pump write failed: %s", exc)
