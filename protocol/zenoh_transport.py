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

import json
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocol import codec
from protocol.faults import FaultConfig
from protocol.keys import PREFIX_PATTERN, RIG_PATTERN, RigKeys, rig_keys
from protocol.messages import Heartbeat, JointState, TorqueCommand
from protocol.transport import InboundFilterConfig, Message, Role, Transport

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# Config paths callers may not override: discovery must stay off on every node we start.
_FORBIDDEN_OVERRIDE_PREFIXES = ("scouting",)


class ZenohConfig(BaseModel):
    """Zenoh session and key settings of one side (plant or controller)."""

    model_config = ConfigDict(extra="forbid")

    prefix: str = Field(default="grind", pattern=PREFIX_PATTERN, description="key prefix shared by all rigs")
    rig: str = Field(default="rig0", pattern=RIG_PATTERN, description="rig name: one plant/controller pair")
    mode: Literal["peer", "client"] = Field(default="peer", description="Zenoh session mode")
    base_config_path: str | None = Field(
        default=None,
        description="JSON5 Zenoh config file loaded first (e.g. configs/zenoh/plant-acl.json5); the fields "
        "below are applied on top, endpoints only where set (None keeps the file's)",
    )
    listen_endpoints: list[str] | None = Field(
        default=None,
        description=f"locators to listen on; None = [{DEFAULT_ENDPOINT!r}] (plant) or [] (controller)",
    )
    connect_endpoints: list[str] | None = Field(
        default=None,
        description=f"locators to dial; None = [] for the plant, [{DEFAULT_ENDPOINT!r}] for the controller",
    )
    connect_timeout_s: float = Field(
        default=2.0, gt=0.0, le=600.0, description="give up opening the session after this, s"
    )
    connect_exit_on_failure: bool = Field(
        default=True,
        description="fail open() if a connect endpoint is unreachable (else retry in background)",
    )
    tls_root_ca_path: str | None = Field(default=None, description="PEM CA that signed the listener's cert")
    tls_cert_path: str | None = Field(default=None, description="PEM certificate of this side (listener; mTLS)")
    tls_key_path: str | None = Field(default=None, description="PEM private key matching tls_cert_path")
    tls_mtls: bool = Field(default=False, description="require and present client certificates (mutual TLS)")
    json5_overrides: dict[str, Any] = Field(
        default_factory=dict,
        description="extra Zenoh config, path -> JSON value (e.g. {'access_control': {...}}); not scouting/*",
    )
    wait_for_peer_timeout_s: float = Field(
        default=10.0, ge=0.0, le=3600.0, description="default timeout of wait_for_peer(), s"
    )

    @field_validator("listen_endpoints", "connect_endpoints")
    @classmethod
    def _endpoint_format(cls, v: list[str] | None) -> list[str] | None:
        for ep in v or []:
            proto, sep, addr = ep.partition("/")
            if not sep or not proto or not addr:
                raise ValueError(f"endpoint {ep!r} is not '<proto>/<address>'")
        return v

    @field_validator("json5_overrides")
    @classmethod
    def _no_scouting(cls, v: dict[str, Any]) -> dict[str, Any]:
        for path in v:
            if path.strip("/").startswith(_FORBIDDEN_OVERRIDE_PREFIXES):
                raise ValueError(f"override {path!r}: scouting stays off (multicast and gossip)")
        return v

    def endpoints_for(self, role: Role) -> tuple[list[str], list[str]]:
        """(listen, connect) endpoints after applying the role defaults."""
        listen = self.listen_endpoints
        connect = self.connect_endpoints
        if listen is None:
            listen = [DEFAULT_ENDPOINT] if role == "plant" else []
        if connect is None:
            connect = [] if role == "plant" else [DEFAULT_ENDPOINT]
        return list(listen), list(connect)

    def to_zenoh_config(self, role: Role) -> zenoh.Config:
        """Build the session config; scouting off is applied last so nothing can turn it back on."""
        cfg = zenoh.Config.from_file(self.base_config_path) if self.base_config_path else zenoh.Config()
        listen, connect = self.endpoints_for(role)

        def put(path: str, value: Any) -> None:
            cfg.insert_json5(path, json.dumps(value))

        put("mode", self.mode)
        if not (self.base_config_path and self.listen_endpoints is None):
            put("listen/endpoints", listen)
        if not (self.base_config_path and self.connect_endpoints is None):
            put("connect/endpoints", connect)
        # Always paired: exit_on_failure without timeout_ms makes zenoh.open hang forever.
        put("connect/timeout_ms", int(self.connect_timeout_s * 1000))
        put("connect/exit_on_failure", self.connect_exit_on_failure)
        tls = "transport/link/tls"
        if self.tls_root_ca_path:
            put(f"{tls}/root_ca_certificate", self.tls_root_ca_path)
        if self.tls_cert_path and self.tls_key_path:
            put(f"{tls}/listen_certificate", self.tls_cert_path)
            put(f"{tls}/listen_private_key", self.tls_key_path)
            if self.tls_mtls:
                put(f"{tls}/connect_certificate", self.tls_cert_path)
                put(f"{tls}/connect_private_key", self.tls_key_path)
        if self.tls_mtls:
            put(f"{tls}/enable_mtls", True)
        for path, value in self.json5_overrides.items():
            put(path.strip("/"), value)
        put("scouting/multicast/enabled", False)
        put("scouting/gossip/enabled", False)
        return cfg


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
