"""The `telemetry` config section and the constants both sides of the ring share."""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal
from urllib.parse import urlparse

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

TIMELINE = "plant_time"
# GIL hand-over period the live daemons set with telemetry on (CPython default 5 ms). With the sender in
# its own process nothing else in the daemon wants the GIL for long; kept for the daemons that set it.
GIL_SWITCH_INTERVAL_S = 0.0002
APPLICATION_ID = "grind-hil"
# The viewer layout, as the telemetry process imports it (the daemon itself never imports rerun).
GRIND_BLUEPRINT = "hil_core.blueprint:grind_blueprint"


class TelemetryConfig(BaseModel):
    """Where and how both processes stream their Rerun telemetry."""

    model_config = ConfigDict(extra="forbid")

    sink: Literal["off", "save", "connect"] = Field(
        "off", description="off: log() is a no-op; save: write an .rrd file; connect: stream over gRPC"
    )
    path: str = Field(
        "telemetry_{process}.rrd",
        min_length=1,
        description="output file for sink=save; '{process}' is replaced by the process name",
    )
    rrd_footer: bool = Field(
        True,
        description="sink=save: end the .rrd with its chunk manifest; the SDK keeps it in memory until close "
                    "(grows with the chunks sent, ~2.7 MB per minute of 20 series at 1 kHz): off for long runs "
                    "(the file stays readable; grind up turns it off, its merged recording.rrd has a footer)",
    )
    url: str = Field(
        "rerun+http://127.0.0.1:9876/proxy", description="gRPC proxy URL of a Rerun server for sink=connect"
    )
    allow_remote_viewer: bool = Field(
        False, description="allow a non-loopback host in url (off: tests and CI must stay on loopback)"
    )
    recording_id: str = Field(
        "grind-hil-run",
        min_length=1,
        max_length=128,
        pattern=r"^[A-Za-z0-9_.:\-]+$",
        description="shared by both processes so one viewer shows both; the launcher sets one per run",
    )
    application_id: str = Field(APPLICATION_ID, min_length=1, max_length=128)
    decimate: dict[str, int] = Field(
        default_factory=dict,
        description="channel (entity prefix) -> keep every Nth call [1..100000], e.g. {'plant/arm': 20}",
    )
    queue_cycles: int = Field(
        4096, ge=1, le=1_000_000,
        description="most records (log calls) in the ring at once; calls beyond it are dropped and counted",
    )
    ring_kib: int = Field(
        4096, ge=64, le=1_048_576,
        description="KiB of shared memory for the ring (a plant row ~0.2 KiB, a cut profile ~24 KiB); "
                    "a call that does not fit is dropped and counted",
    )
    flush_period_s: float = Field(
        0.1, ge=0.001, le=10.0, description="how often the telemetry process drains the ring and sends, seconds"
    )
    close_timeout_s: float = Field(5.0, ge=0.1, le=120.0, description="max time close() waits, seconds")
    worker_cpus: list[int] = Field(
        default_factory=list, description="CPU ids for the telemetry process; empty = every CPU (never the "
                                          "daemon's pinning)"
    )

    @field_validator("sink", mode="before")
    @classmethod
    def _yaml_off(cls, v):
        # YAML 1.1 reads a bare `off` as false: `telemetry: {sink: off}` must mean "off"
        return "off" if v is False else v

    @field_validator("decimate")
    @classmethod
    def _check_decimate(cls, v: dict[str, int]) -> dict[str, int]:
        for channel, every in v.items():
            if not channel or not 1 <= every <= 100_000:
                raise ValueError(f"decimate[{channel!r}]={every}: need a channel name and 1 <= N <= 100000")
        return v

    @field_validator("worker_cpus")
    @classmethod
    def _check_cpus(cls, v: list[int]) -> list[int]:
        if any(c < 0 or c > 4095 for c in v):
            raise ValueError("worker_cpus must be CPU ids in [0, 4095]")
        return v

    @model_validator(mode="after")
    def _check_url(self) -> TelemetryConfig:
        parsed = urlparse(self.url)
        if parsed.scheme not in ("rerun", "rerun+http", "rerun+https") or parsed.path != "/proxy":
            raise ValueError(f"url {self.url!r}: expected rerun+http://host:port/proxy")
        if not self.allow_remote_viewer and not _is_loopback(parsed.hostname or ""):
            raise ValueError(f"url {self.url!r} is not loopback; set allow_remote_viewer to allow it")
        try:
            self.path.format(process="x")
        except (KeyError, IndexError, ValueError) as exc:
            raise ValueError(f"path {self.path!r}: only the '{{process}}' placeholder is allowed") from exc
        return self

    def path_for(self, process: str) -> Path:
        return Path(self.path.format(process=process))


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
