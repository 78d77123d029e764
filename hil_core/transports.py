"""Transports (`transport.kind`): how the two live processes talk. The offline simulator uses none.

Each transport registers in TRANSPORTS, as python-can's interface table does:
  section   its config section, at transport.<kind> (validated with the config whatever the kind)
  factory   opener(cfg, role, inbound filter config, faults or None, auth=, restart_holdoff_s=) -> a
            protocol.transport.Transport; the backend is imported only when the transport is opened
  describe  hook (cfg, role) -> the start line's words for where this side talks ("can vcan0:...")
Its backend figures (Transport.backend_metrics()) go to metrics.json under transport.<kind>.

A new transport: its section, its opener and one TRANSPORTS.register call.
"""

from __future__ import annotations

from protocol.can_config import CanConfig
from protocol.registry import Registry
from protocol.zenoh_config import ZenohConfig

TRANSPORTS = Registry("transport")


def zenoh_config_for(role: str, zc):
    """One config file serves both sides. The plant listens on listen_endpoints (default loopback:7447)
    and dials only connect endpoints it does not listen on itself (a router); the controller dials
    connect_endpoints, by default the plant's listen endpoints, and listens nowhere."""
    if role == "plant":
        listen, connect = zc.endpoints_for("plant")
        if zc.connect_endpoints is not None:
            connect = [e for e in zc.connect_endpoints if e not in listen]
        return zc.model_copy(update={"listen_endpoints": listen, "connect_endpoints": connect})
    connect = zc.connect_endpoints
    if connect is None:
        connect = zc.endpoints_for("plant")[0]
    return zc.model_copy(update={"listen_endpoints": [], "connect_endpoints": list(connect)})


def _open_zenoh(cfg, role: str, inbound, faults, **security):
    from protocol.zenoh_transport import ZenohTransport

    return ZenohTransport(role, zenoh_config_for(role, cfg.transport.zenoh), inbound, faults, name=role, **security)


def _describe_zenoh(cfg, role: str) -> str:
    zc = zenoh_config_for(role, cfg.transport.zenoh)
    return f"zenoh {zc.mode} listen {zc.listen_endpoints} connect {zc.connect_endpoints}"


def can_config(cfg):
    """transport.can (validated with the config), refused when it would overload the bus."""
    from hil_core.config import ConfigError
    from protocol.can_budget import BudgetError, check_budget

    can = cfg.transport.can
    if can.interface != "virtual":
        try:
            check_budget(1.0 / cfg.control.period_s, can.bitrate_bps, can.layout,
                         can.data_bitrate_bps if can.layout == "fd" else None, mac=cfg.security.mode == "mac")
        except BudgetError as e:
            raise ConfigError("transport.can", f"the bus would be overloaded: {e}") from None
    return can


def _open_can(cfg, role: str, inbound, faults, **security):
    from protocol.can_transport import CanTransport

    return CanTransport(role, can_config(cfg), inbound, faults, name=role, **security)


def _describe_can(cfg, role: str) -> str:
    return f"can {cfg.transport.can.interface}:{cfg.transport.can.channel}"


TRANSPORTS.register("zenoh", section=ZenohConfig, factory=_open_zenoh, describe=_describe_zenoh,
                    description="Zenoh over TCP/TLS (loopback by default)")
TRANSPORTS.register("can", section=CanConfig, factory=_open_can, describe=_describe_can,
                    description="CAN / CAN FD through python-can (SocketCAN, vcan, virtual)")
