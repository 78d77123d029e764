"""The `transport.can` section (pydantic only: importable without python-can, like protocol/zenoh_config.py)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class CanConfig(BaseModel):
    """CAN transport settings (the `transport.can` section)."""

    model_config = ConfigDict(extra="forbid")

    interface: Literal["socketcan", "udp_multicast", "virtual"] = Field(
        default="socketcan", description="python-can interface; udp_multicast only inside tools/netns_run.sh"
    )
    channel: str = Field(
        default="vcan0", min_length=1, max_length=64,
        description="socketcan: interface name; virtual: any bus name; udp_multicast: ignored (udp_group)",
    )  # fmt: skip
    layout: Literal["classic", "fd"] = Field(
        default="fd", description="frame layout of protocol/grinding.dbc: classic (8-byte) or fd"
    )
    bitrate_bps: int = Field(
        default=1_000_000, ge=10_000, le=1_000_000,
        description="nominal (arbitration) bit rate, bit/s (SocketCAN: set by `ip link`; used by the budget)",
    )  # fmt: skip
    data_bitrate_bps: int = Field(
        default=5_000_000, ge=1_000_000, le=12_000_000, description="CAN FD data-phase bit rate, bit/s"
    )
    receive_own_messages: bool = Field(default=False, description="socketcan/virtual: loop own frames back")
    udp_group: str = Field(
        default="239.74.163.2", pattern=r"^2(2[4-9]|3[0-9])\.\d{1,3}\.\d{1,3}\.\d{1,3}$",
        description="udp_multicast IPv4 group (IPv6 does not deliver in a loopback-only netns)",
    )  # fmt: skip
    udp_port: int = Field(default=43113, ge=1024, le=65535, description="udp_multicast UDP port")
    max_counter_gap: int = Field(
        default=32, ge=1, le=127,
        description="largest forward jump of a rolling counter accepted, messages (security.mode off; with the "
        "MAC the full seq is rebuilt and transport.inbound.seq_window applies)"
    )
    resync_after: int = Field(
        default=3, ge=1, le=100,
        description="consecutive in-sequence messages outside the window that resynchronise a stream, count",
    )  # fmt: skip
    rx_poll_s: float = Field(
        default=0.05, gt=0.0, le=1.0, description="receive thread wake-up interval (close latency), s"
    )
