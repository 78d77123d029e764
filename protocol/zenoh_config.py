"""Zenoh session and key settings (the `transport.zenoh` config section), importable without zenoh itself:
the config schema is read by tools that never open a session (grind sim, the config reference)."""

from __future__ import annotations

import json
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from protocol.keys import PREFIX_PATTERN, RIG_PATTERN
from protocol.messages import Role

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
    rx: Literal["pull", "callback"] = Field(
        default="pull",
        description="receive path of the control key (state or command): 'pull' (a RingChannel handler; recv() "
        "blocks in it and decodes in the caller's thread: one wake-up per message; timeouts by a timer "
        "thread's session-local wake sample) or 'callback' (Zenoh's thread decodes, filters and queues, recv() "
        "waits on the queue: one more thread wake-up per message; the pair's round trip p50 ~565 us against "
        "~320 us pulled, bench/bench_rt_path.py). Heartbeats always arrive by callback",
    )
    rx_ring_len: int = Field(
        default=4096, ge=16, le=1_000_000,
        description="rx='pull': samples the control key's ring holds until recv() takes them (junk included: "
        "they are checked when taken); a full ring drops its oldest sample uncounted, so it is sized for "
        "bursts of thousands within one loop period (a 250-frame fuzz burst lost a third in a 64-ring)",
    )  # fmt: skip
    heartbeat_wake_slack_ms: float = Field(
        default=0.0, ge=0.0, le=10.0,
        description="rx='pull': a heartbeat arriving while recv() is blocked with at most this long left before its "
        "deadline does not wake it (the call returns by its deadline or with the control message, and the next "
        "recv() takes the heartbeat first: it reaches the loop at most this much later); 0 (default): every "
        "heartbeat wakes the blocked recv(); 2 was measured at 2 kHz without a gain beyond the round-to-round "
        "noise (docs/plant.md), ms",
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

    def endpoints_for(self, role: Role | str) -> tuple[list[str], list[str]]:
        """(listen, connect) endpoints after applying the role defaults."""
        role = Role.of(role).label
        listen = self.listen_endpoints
        connect = self.connect_endpoints
        if listen is None:
            listen = [DEFAULT_ENDPOINT] if role == "plant" else []
        if connect is None:
            connect = [] if role == "plant" else [DEFAULT_ENDPOINT]
        return list(listen), list(connect)

    def to_zenoh_config(self, role: Role | str):
        """Build the session config (a zenoh.Config); scouting off is applied last so nothing can turn it back
        on."""
        import zenoh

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
