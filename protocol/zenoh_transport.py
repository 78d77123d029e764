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

Authentication (`auth`, security.mode mac): every payload carries a 64-bit tag (protocol.codec), checked
before anything is parsed; and each key accepts only its own message type (a TorqueCommand published
on the heartbeat key is rejected as "key", not treated as a command).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from protocol import codec
from protocol.faults import FaultConfig
from protocol.keys import RigKeys, rig_keys
from protocol.messages import Heartbeat, JointState, TorqueCommand
from protocol.transport import InboundFilterConfig, Message, Role, Transport
from protocol.zenoh_config import DEFAULT_ENDPOINT, ZenohConfig  # noqa: F401  (re-exported)

log = logging.getLogger(__name__)


class ZenohTransport(Transport):
    """Transport over one Zenoh session. Plant: publishes state + heartbeat/plant, subscribes command +
    heartbeat/controller. Controller: the mirror image."""

    def __init__(
        self,
        role: Role,
        config: ZenohConfig | None = None,
        filter_config: InboundFilterConfig | None = None,
        faults: FaultConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        name: str = "",
        auth=None,
        restart_holdoff_s: float = 0.5,
    ):
        super().__init__(role, filter_config, faults, clock=clock, name=name or f"zenoh-{role}", auth=auth,
                         restart_holdoff_s=restart_holdoff_s)
        self.config = config or ZenohConfig()
        self.keys: RigKeys = rig_keys(self.config.prefix, self.config.rig)
        peer = "controller" if role == "plant" else "plant"
        # The only message type each inbound key carries.
        self._rx_types = {
            (self.keys.command if role == "plant" else self.keys.state):
                codec.MSG_TORQUE_COMMAND if role == "plant" else codec.MSG_JOINT_STATE,
            self.keys.heartbeat(peer): codec.MSG_HEARTBEAT,
        }  # fmt: skip
        self.session = zenoh.open(self.config.to_zenoh_config(role))
        try:
            # Subscribers first: the peer's wait_for_peer() then sees us as soon as we exist.
            rx_keys = [self.keys.command if role == "plant" else self.keys.state, self.keys.heartbeat(peer)]
            self._subscribers = [self.session.declare_subscriber(k, self._on_sample) for k in rx_keys]
            control_key = self.keys.state if role == "plant" else self.keys.command
            self._control_pub = self.session.declare_publisher(
                control_key,
                express=True,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.REAL_TIME,
            )
            self._heartbeat_pub = self.session.declare_publisher(
                self.keys.heartbeat(role),
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA,
            )
        except Exception:
            self.session.close()
            raise
        self._control_type = JointState if role == "plant" else TorqueCommand
        # Peer present = its subscribers for BOTH our keys exist (declarations may arrive one by one).
        self._publishers = (self._control_pub, self._heartbeat_pub)
        self._matched = threading.Event()
        self._matching_listeners = [p.declare_matching_listener(self._on_matching) for p in self._publishers]
        self._on_matching(None)

    # ---- Transport hooks ---------------------------------------------------------------------------
    def _encode(self, msg: Message) -> tuple[Any, bytes]:
        # The item carries its publisher so delayed / reordered items still go to the right key.
        if type(msg) is self._control_type:
            return self._control_pub, codec.encode(msg, self.auth)
        if type(msg) is Heartbeat:
            return self._heartbeat_pub, codec.encode(msg, self.auth)
        raise TypeError(f"{self.role} does not send {type(msg).__name__}")

    def _decode(self, item: tuple[int, bytes]) -> Message:
        expect_type, payload = item
        return codec.decode(payload, self.auth, expect_type)

    def _write(self, item: tuple[Any, bytes]) -> None:
        publisher, payload = item
        publisher.put(payload)

    def _corrupt_item(self, item: tuple[Any, bytes], rng, n_bytes: int) -> tuple[Any, bytes]:
        publisher, payload = item
        return publisher, super()._corrupt_item(payload, rng, n_bytes)

    def _close_backend(self) -> None:
        try:
            self.session.close()
        except Exception as exc:  # closing twice / runtime shut down: nothing left to release
            log.debug("zenoh session close: %s", exc)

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
