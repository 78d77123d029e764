"""Zenoh backend of protocol.transport.Transport (binary codec of protocol.codec on keys of protocol.keys).

Session defaults (see docs platform notes): peer mode, the plant listens on tcp/127.0.0.1:7447 and the
controller connects to it; multicast scouting and gossip are always off (nothing is discovered, every
link is explicit). Control-path publishers (state, command) use express=True, CongestionControl.DROP
and Priority.REAL_TIME: a stalled peer must never stall the sender's loop (with BLOCK a stalled
subscriber blocked put() for 5 s), and a late sample is worth less than the next one.
Heartbeats use Priority.DATA: they are not on the real-time path.

Ordering across keys is not guaranteed: the two subscriptions deliver on Zenoh's threads, and a
command sent right after the controller's first heartbeat can reach the plant's queue before it
(seen here in ~1 of 10 tries, with the same QoS on both keys too), to be rejected as "sender" since
the plant is not paired yet. So pair first: the plant starts streaming states only once
`transport.peer_id` is set (its controller's heartbeat arrived); the controller only commands in reply.

Samples published before the peer's subscriber exists are lost: call wait_for_peer() before the
first real-time exchange.

Receive path (`rx`, default 'pull'): the control key (state or command) goes into a RingChannel that recv()
blocks in; the sample is decoded, MAC-checked and filtered in the caller's (the loop's) thread, so a message
costs one thread wake-up. Zenoh-Python's handlers have no recv(timeout): a timeout is a session-local wake
sample (random 16-byte token + the call's generation) put on the same key by a lazy timer thread (_Waker);
heartbeats arrive by callback into the base queue and wake a blocked recv() the same way (unless its deadline is
within heartbeat_wake_slack_ms: then it returns by itself and the next recv() takes the heartbeat first).
While the caller holds them (hold_heartbeats(True): the live plant's timed loop), the callback only keeps the
heartbeat key's bytes and wakes nothing; take_heartbeats() decodes them (MAC, Hellos, filter) in the caller's
thread, where its cycle has slack, and queues them for the next recv().
'callback' is the earlier path: Zenoh's thread decodes, filters and queues, recv() waits on the queue (a second
wake-up and a GIL hand-off per message; the pair's round trip p50 ~565 us against ~320 us pulled, 2-vCPU VM,
2026-12-16).

Authentication (`auth`, security.mode mac): every payload carries a 64-bit tag (protocol.codec), checked
before anything is parsed, under the session key (protocol.session; the handshake's Hellos, under the rig
key, travel on the heartbeat keys); and each key accepts only its own message types (a TorqueCommand
published on the heartbeat key is rejected as "key", not treated as a command).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import zenoh

from protocol import codec
from protocol.faults import FaultConfig
from protocol.keys import RigKeys, rig_keys
from protocol.messages import Heartbeat, Hello, JointState, Message, Role, TorqueCommand
from protocol.transport import InboundFilterConfig, Transport
from protocol.zenoh_config import DEFAULT_ENDPOINT, ZenohConfig  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)

# rx='pull' (ZenohConfig.heartbeat_wake_slack_ms): a heartbeat that arrives while recv() is blocked in the ring with
# its deadline at most this far off does not wake it (no wake sample put from Zenoh's thread, no extra pass of the
# caller's loop): the call returns by its deadline anyway (then with the heartbeat) or with the control message
# first, and the next recv() takes the queued heartbeat before anything else. So a heartbeat reaches the caller at
# most this much later (the default 2 ms: 0.02 of HEARTBEAT_PERIOD_S); a call blocked for longer (or forever) is
# woken as before. At 1-2 kHz the live plant's wait for the answer is always within it.
_FOREVER = float("inf")  # _blocked_until when recv() is not blocked in the ring, or blocked without a deadline


class _Waker:
    """rx='pull': wakes a recv() blocked in the ring at its deadline, by calling fire(gen) from a daemon thread.
    Lazy on purpose: arming a later deadline does not wake the thread (it wakes at the earlier one, sees the
    later one and sleeps on), so a loop that re-arms every cycle costs this thread one wake-up per timeout
    span, not one per call; a deadline whose call already returned fires nothing."""

    def __init__(self, fire: Callable[[int], None]):
        self.token = os.urandom(16)  # wake samples start with it (a remote cannot guess it)
        self._fire = fire
        self._cv = threading.Condition()
        self._gen = 0
        self._target: float | None = None  # deadline of the current call, None: no call waiting
        self._sleep_until: float | None = None  # what the thread sleeps towards (None: idle)
        self._closed = False
        threading.Thread(target=self._run, name="zenoh-pull-waker", daemon=True).start()

    def arm(self, deadline: float | None) -> int:
        """A new blocking call with this deadline (None: forever): its generation number."""
        with self._cv:
            self._gen += 1
            self._target = deadline
            if deadline is not None and (self._sleep_until is None or deadline < self._sleep_until):
                self._cv.notify()  # idle, or asleep towards a later deadline
            return self._gen

    def disarm(self, gen: int) -> None:
        """Call gen returned before its deadline: nothing to fire (the thread is not woken for this)."""
        with self._cv:
            if self._gen == gen:
                self._target = None

    def idle(self) -> None:
        """The caller is about to sleep: a thread still asleep towards a deadline whose call returned early
        wakes now and goes idle, instead of at that deadline (for the live plant the next cycle's start,
        where it took the GIL from the cycle at its first release: ~25-45 us of its compute). Not on disarm:
        a controller computes right after its receive, and the thread's wake-up would take the GIL then."""
        with self._cv:
            if self._target is None and self._sleep_until is not None:
                self._cv.notify()

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                if self._closed:
                    return
                target = self._target
                if target is None:
                    self._sleep_until = None
                    self._cv.wait()
                    continue
                delay = target - time.monotonic()
                if delay > 0:
                    self._sleep_until = target
                    self._cv.wait(delay)
                    continue
                self._target, gen = None, self._gen
            self._fire(gen)


class ZenohTransport(Transport):
    """Transport over one Zenoh session. Plant: publishes state + heartbeat/plant, subscribes command +
    heartbeat/controller. Controller: the mirror image."""

    _held = None  # rx='pull': the message warm_recv() took, for the next recv() (set before any session change)
    _hold_heartbeats = False  # rx='pull', hold_heartbeats(): the heartbeat key's samples kept raw in _heartbeat_raw

    def __init__(
        self,
        role: Role | str,
        config: ZenohConfig | None = None,
        filter_config: InboundFilterConfig | None = None,
        faults: FaultConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        name: str = "",
        auth=None,
        restart_holdoff_s: float = 0.5,
    ):
        role = Role.of(role)
        plant = role is Role.PLANT
        self._held_lock = threading.Lock()  # _held: taken by recv() or refused by _session_changed(), once
        super().__init__(role, filter_config, faults, clock=clock, name=name or f"zenoh-{role.label}", auth=auth,
                         restart_holdoff_s=restart_holdoff_s)
        self.config = config or ZenohConfig()
        self.keys: RigKeys = rig_keys(self.config.prefix, self.config.rig)
        # The only message type each inbound key carries.
        self._rx_types = {
            (self.keys.command if plant else self.keys.state):
                codec.MSG_TORQUE_COMMAND if plant else codec.MSG_JOINT_STATE,
            self.keys.heartbeat(role.peer.label): (codec.MSG_HEARTBEAT, codec.MSG_HELLO),
        }  # fmt: skip
        self.session = zenoh.open(self.config.to_zenoh_config(role.label))
        try:
            # Subscribers first: the peer's wait_for_peer() then sees us as soon as we exist.
            rx_keys = [self.keys.command if plant else self.keys.state, self.keys.heartbeat(role.peer.label)]
            self._pull = None
            self._held = None  # rx='pull': the message warm_recv() took, for the next recv()
            self._blocked_until = _FOREVER  # rx='pull': the deadline (monotonic s) of a recv() blocked in the ring
            self._hb_wake_slack_s = self.config.heartbeat_wake_slack_ms * 1e-3
            # hold_heartbeats(): the heartbeat key's payloads, not decoded yet (bounded as the inbound queue)
            self._heartbeat_raw: deque = deque(maxlen=self.filter.config.rx_queue_len)
            self.heartbeat_samples = 0  # samples on the heartbeat key (the callback's count)
            self.heartbeats_taken = 0  # of them, decoded by take_heartbeats() in the caller's thread
            if self.config.rx == "pull":
                # the control key into a ring (a full ring drops its oldest, never blocks Zenoh), taken by
                # recv() in the caller's thread; heartbeats by callback as always (they also wake a recv() not near
                # its deadline)
                self._waker = _Waker(self._wake)  # before the heartbeat callback can run
                ring = zenoh.handlers.RingChannel(self.config.rx_ring_len)
                self._pull = self.session.declare_subscriber(rx_keys[0], ring)
                self._pull_type = self._rx_types[rx_keys[0]]
                self._hb_rx_types = self._rx_types[rx_keys[1]]
                self._subscribers = [self._pull, self.session.declare_subscriber(rx_keys[1], self._on_heartbeat)]
            else:
                self._subscribers = [self.session.declare_subscriber(k, self._on_sample) for k in rx_keys]
            control_key = self.keys.state if plant else self.keys.command
            self._control_pub = self.session.declare_publisher(
                control_key,
                express=True,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME,
            )
            self._heartbeat_pub = self.session.declare_publisher(
                self.keys.heartbeat(role.label),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA,
            )
        except Exception:
            if getattr(self, "_waker", None) is not None:
                self._waker.close()
            self.session.close()
            raise
        self._control_type = JointState if plant else TorqueCommand
        # a state's or command's bytes go straight to the publisher's put (Transport._write_control): no Python
        # frame between the encoding and Zenoh on the plant's and the controller's per-cycle send
        self._write_control = self._control_pub.put
        # Peer present = its subscribers for BOTH our keys exist (declarations may arrive one by one).
        self._publishers = (self._control_pub, self._heartbeat_pub)
        self._matched = threading.Event()
        self._matching_listeners = [p.declare_matching_listener(self._on_matching) for p in self._publishers]
        self._on_matching(None)

    # ---- Transport hooks ---------------------------------------------------------------------------
    def _encode(self, msg: Message) -> tuple[Any, bytes]:
        # The item carries its publisher so delayed / reordered items still go to the right key.
        if type(msg) is self._control_type:
            return self._control_pub, codec.encode(msg, self.data_auth)
        if type(msg) is Heartbeat or type(msg) is Hello:  # the session handshake on the heartbeat key
            return self._heartbeat_pub, codec.encode(msg, self._auth_for(msg))
        raise TypeError(f"{self.role.label} does not send {type(msg).__name__}")

    def _control_item(self, payload: bytes) -> tuple[Any, bytes]:
        return self._control_pub, payload  # (our role's state or command: send_state / send_command check it)

    def _decode(self, item: tuple[int, bytes]) -> Message:
        expect_type, payload = item
        return codec.decode(payload, self.data_auth, expect_type, self.hello_auth)

    def _write(self, item: tuple[Any, bytes]) -> None:
        publisher, payload = item
        publisher.put(payload)

    def _corrupt_item(self, item: tuple[Any, bytes], rng, n_bytes: int) -> tuple[Any, bytes]:
        publisher, payload = item
        return publisher, super()._corrupt_item(payload, rng, n_bytes)

    def _close_backend(self) -> None:
        self._held = None  # a closed transport hands nothing on
        if self._pull is not None:
            self._waker.close()
            self._wake(-2)
        try:
            self.session.close()
        except Exception as exc:  # closing twice / runtime shut down: nothing left to release
            log.debug("zenoh session close: %s", exc)

    # ---- receive ('pull') -------------------------------------------------------------------------
    def recv(self, timeout_s: float | None = 0.0) -> Message | None:
        """rx='callback': the base class's queue. rx='pull': a queued heartbeat, else the control key's ring:
        taken at once if something is there, else block in the ring until a sample or a wake sample (the
        timer thread's at the deadline, or a heartbeat's)."""
        if self._pull is None:
            return super().recv(timeout_s)
        if self._heartbeat_raw and not self._hold_heartbeats:  # held ones left over from a hold just ended
            self.take_heartbeats()
        if self._held is not None:  # what warm_recv() took: the next message there was
            with self._held_lock:  # taken here or refused by a session change on Zenoh's thread, never both
                msg, self._held = self._held, None
            if msg is not None:
                return msg
        gen = None
        queue = self._queue
        while True:
            # heartbeats (callback); the lock only when there is one (a deque's length is read atomically: one
            # queued after this read wakes the ring, and the next pass finds it)
            msg = super().recv(0.0) if queue else None
            if msg is not None:
                if gen is not None:
                    self._waker.disarm(gen)
                return msg
            sample = self._pull.try_recv()
            if sample is None:
                if self._closed or (timeout_s is not None and timeout_s <= 0.0):
                    return None
                if gen is None:  # arm the timer once per call
                    deadline = None if timeout_s is None else time.monotonic() + timeout_s
                    gen = self._waker.arm(deadline)
                self._blocked_until = _FOREVER if deadline is None else deadline  # read by _on_heartbeat
                try:
                    sample = self._pull.recv()
                finally:  # a stale deadline would hold back every later heartbeat's wake
                    self._blocked_until = _FOREVER
            payload = sample.payload.to_bytes()
            if payload.startswith(self._waker.token):
                if int.from_bytes(payload[len(self._waker.token):], "little") == gen or self._closed:
                    return super().recv(0.0)  # our deadline (or close): a heartbeat that came with it, else None
                continue  # a heartbeat's wake (looked at above), or an earlier call's stale deadline
            msg = self._accept((self._pull_type, payload))
            if msg is not None:
                self.received += 1
                if gen is not None:
                    self._waker.disarm(gen)
                return msg

    def warm_recv(self) -> None:
        """rx='pull' (plant.warm_cycle, in the timer's spin): recv(0.0) run once, so that the cycle's drain after
        the deadline meets its code warm (the ring's try_recv right after the sleep ~2-3 us, warmed ~0.4; the
        whole recv(0.0) ~3.9 against ~2.0 with the ring alone warmed: bench/bench_cold_calls.py). What it
        returns (the next message, decoded, filtered and counted as any recv() does) is held, and the next
        recv() returns it first: nothing is dropped or reordered, only taken in a little earlier (unless the session
        key changes first: then it is refused, _session_changed)."""
        if self._pull is not None and self._held is None:
            self._held = self.recv(0.0)

    def _session_changed(self, auth) -> None:
        """The session key changed or was dropped: a message warm_recv() took under the old key is not handed
        on under the new one (a ring sample is decoded at recv(), so what is still there meets the new key);
        refused and counted as "session"."""
        with self._held_lock:
            held, self._held = self._held, None
        if held is not None:
            self.filter.reject("session", f"{type(held).__name__} taken under the previous session key")

    def hold_heartbeats(self, on: bool) -> None:
        """rx='pull' (see Transport.hold_heartbeats): on, the heartbeat callback keeps the samples' bytes and wakes
        nothing; off, what is held is taken now and the callback decodes again. A sample the callback keeps just
        as the hold ends is taken by the next recv()."""
        if self._pull is None:
            return
        self._hold_heartbeats = on
        if not on:
            self.take_heartbeats()

    def take_heartbeats(self) -> int:
        """rx='pull': the held heartbeat-key samples decoded, filtered (Hellos: the handshake answered) and queued,
        oldest first, in the caller's thread."""
        if self._pull is None:
            return 0
        raw, n = self._heartbeat_raw, 0
        while raw:
            self._deliver((self._hb_rx_types, raw.popleft()))
            n += 1
        self.heartbeats_taken += n
        return n

    def backend_metrics(self) -> dict | None:
        if self._pull is None:
            return None
        return {"heartbeat_samples": self.heartbeat_samples, "heartbeats_taken_in_loop": self.heartbeats_taken}

    def idle(self) -> None:
        """The loop is about to sleep (the live plant, after its wait for the answer): the pull waker's
        housekeeping now rather than at the next cycle's start."""
        if self._pull is not None:
            self._waker.idle()

    def _wake(self, gen: int) -> None:
        """Wake a recv() blocked in the ring: a sample on the control key that never leaves this session."""
        try:
            self.session.put(self._pull.key_expr, self._waker.token + gen.to_bytes(8, "little", signed=True),
                             allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except Exception as exc:  # closed session: recv() sees _closed
            log.debug("wake: %s", exc)

    def _on_heartbeat(self, sample: zenoh.Sample) -> None:
        """Held (hold_heartbeats): keep the bytes for take_heartbeats(), nothing else. Else queue the heartbeat
        and wake a recv() blocked in the ring unless its deadline is near (heartbeat_wake_slack_ms). Not blocked
        (_FOREVER): woken as well, which a call about to block needs."""
        try:  # _on_sample with the key's types bound: the subscription is on this one key
            payload = sample.payload.to_bytes()
        except Exception as exc:
            self.filter.reject("length", exc)
            return
        self.heartbeat_samples += 1
        if self._hold_heartbeats:
            raw = self._heartbeat_raw
            if len(raw) == raw.maxlen:  # the caller has not taken any for rx_queue_len samples: oldest dropped
                self.filter.reject("overflow", "held heartbeats full, oldest dropped")
            raw.append(payload)
            return
        self._deliver((self._hb_rx_types, payload))
        if self._blocked_until - time.monotonic() > self._hb_wake_slack_s:
            self._wake(-1)

    # ---- Zenoh callbacks (Zenoh's threads) -----------------------------------------------------
    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload.to_bytes()
            expect_type = self._rx_types.get(str(sample.key_expr), -1)
        except Exception as exc:
            self.filter.reject("length", exc)
            return
        self._deliver((expect_type, payload))

    def _on_matching(self, _status: zenoh.MatchingStatus | None) -> None:
        if self._all_matched():
            self._matched.set()
        else:
            self._matched.clear()

    def _all_matched(self) -> bool:
        # zenoh 1.10 returns a MatchingStatus object here (its stub says bool): use .matching.
        return all(p.matching_status.matching for p in self._publishers)

    # ---- extras ----------------------------------------------------------------------------------
    def wait_for_peer(self, timeout_s: float | None = None) -> bool:
        """Block until the peer's subscribers for our control and heartbeat keys exist (matching status).

        Returns False on timeout. Both sides should call it: each side's own publisher must match.
        """
        timeout = self.config.wait_for_peer_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        while True:
            # The listener is the fast path; polling the status guards against a missed notification.
            if self._matched.wait(min(0.05, max(0.0, deadline - time.monotonic()))):
                return True
            if self._all_matched():
                self._matched.set()
                return True
            if time.monotonic() >= deadline:
                return False

    @property
    def peer_matched(self) -> bool:
        return self._matched.is_set()
