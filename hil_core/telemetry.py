"""Rerun telemetry shared by the plant emulator and the controller, sent by a separate process.

In a real-time process only the loop thread runs Python: every call below packs one fixed-layout record
into a preallocated shared-memory ring (a memfd mapped by both processes, single producer, single
consumer, no lock) and returns; a record that does not fit is dropped and counted per channel. A
separate telemetry process (hil_core/telemetry_sender.py, started by Telemetry()) maps the same ring,
drains it every `flush_period_s`, batches the rows of each channel into columns and sends them with
`RecordingStream.send_columns` on the one "plant_time" timeline (a duration timeline; log_time is
turned off, so no second timeline appears). The daemon process never imports the Rerun SDK.

API (all calls are cheap, never block and never raise into the caller; they return True if queued):

    cfg = TelemetryConfig(sink="save", path="run/tel_{process}.rrd", recording_id=run_id)
    tel = Telemetry(cfg, process="controller")  # the plant adds blueprint="hil_core.blueprint:grind_blueprint"
    tel.log("controller/force", t_s, {"Fn_measured": 60.1, "F_nmax": 150.0})
        # -> controller/force/Fn_measured, controller/force/F_nmax
    tel.log("controller/tau_p", t_s, (tau0, tau1))  # tuple/list/1-D array -> controller/tau_p/0, /1
    tel.log_arm(t_s, joints_xy, wheel_center_xy=(x, y), wheel_radii_m=(r, r))
        # -> plant/arm/links (line strip), plant/arm/joints (points), plant/arm/wheel (ellipse)
    tel.log_surface("before", x_m, height_mm, t_s=None)  # plant/surface/before; t_s=None -> static
    tel.log_scene(hil_core.blueprint.scene_params(cfg))  # static axes and the workpiece wall
    tel.log_static("plant/arm/links", archetype)  # any picklable Rerun archetype, logged static
    tel.log_series_style("controller/kn", (255, 0, 255), "kn", 3.0)
    tel.stats()   # TelemetryStats(rows_sent={channel: n}, drops={channel: n}, ...)
    tel.wait_ready()  # the telemetry process has opened its sink (call it before the loop starts)
    tel.close()   # the sender drains the ring, flushes, disconnects (writes the .rrd footer); idempotent

A "channel" is an entity path prefix; each value key (or index, for sequences) becomes a sub-entity
holding one `rr.Scalars` series. Keys may contain "/", so a daemon sends its whole cycle in one call:
log("controller", t_s, {"kn": .., "force/F_nmax": .., "tau_p/0": .., "timing/compute_us": ..}). The first
call with a new (channel, keys) layout also writes the layout into the ring (once); later calls pack only
the floats. Non-finite values are left out of the recording (no sample), as are the placeholders
hil_core.blueprint.SERIES declares (the workpiece's -1000 mm "air"). Every series gets the colour and
legend name of hil_core.blueprint.SERIES, static on the data. `decimate` keeps every Nth call of a
channel, e.g. {"plant/arm": 20}; decimated calls are neither queued nor counted as drops.

The ring: a header (the producer's write position; the consumer's read position and record count; the
capacity) and `ring_kib` of records, each 24 bytes (kind, id, plant time, payload length) plus its
payload padded to 8 bytes, wrapping at the end. The producer writes the record, then publishes its new
position (one aligned 8-byte store); the consumer reads the position, copies the records out, then
publishes how far it has read. x86-64 keeps stores in order, which is all this needs; a weakly ordered
CPU would need a fence between the record and the position. At most `queue_cycles` records are in
flight. The memfd has no name: nothing is left behind in /dev/shm, whatever ends the daemon.

The telemetry process is a fresh interpreter (fork + exec, no inherited threads or locks). It puts
itself back to SCHED_OTHER on all CPUs (or `worker_cpus`), whatever the daemon was started with,
ignores SIGINT/SIGTERM/SIGHUP (the daemon closes it), and ends when the daemon asks (close()) or when
the daemon is gone (EOF on its control pipe, e.g. after kill -9): either way it drains the ring and
writes the file's footer first.

Geometry helpers negate y because Rerun's 2D views point y down; arm geometry is in metres, the
surface profile in millimetres (x_m is multiplied by 1000), its heights drawn
hil_core.blueprint.SURFACE_HEIGHT_SCALE times taller.

One recording from two processes: both use the same `recording_id` and `application_id`.
 - sink "save": each process writes its own file (`path` with "{process}" substituted), each with
   a footer after close(); `merge_rrd([...], out)` (the `rerun rrd merge` CLI) makes ONE .rrd holding
   both processes' entities. This needs no server and is what the tests use.
 - sink "connect": both stream to one local server, e.g.
   `rerun --serve-grpc --bind 127.0.0.1 --port 9876 --save run.rrd` (headless) or
   `rerun --serve-web --bind 127.0.0.1 --port 9876 --web-viewer-port 9090` for a browser. The process
   that has a blueprint sends it as the active and default layout right after connecting and again after
   its first rows, so a viewer that is already open switches to the project's layout by itself.
`rerun_cli()` is the argv prefix of the CLI shipped in the wheel (for servers and merges).
Read back: `read_rrd_scalars(path) -> {entity_path: (t_s, values)}` (entity paths without the
leading "/"), `read_rrd_entities(path) -> set[str]`, `read_rrd_timelines(path) -> set[str]`.
"""

from __future__ import annotations

import atexit
import ipaddress
import json
import logging
import math
import mmap
import os
import pickle
import select
import struct
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlparse

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

log_ = logging.getLogger(__name__)

TIMELINE = "plant_time"
# GIL hand-over period the live daemons set with telemetry on (CPython default 5 ms). With the sender in
# its own process nothing else in the daemon wants the GIL for long; kept for the daemons that set it.
GIL_SWITCH_INTERVAL_S = 0.0002
APPLICATION_ID = "grind-hil"
# The viewer layout, as the telemetry process imports it (the daemon itself never imports rerun).
GRIND_BLUEPRINT = "hil_core.blueprint:grind_blueprint"

# ---- the shared-memory ring (layout shared with hil_core/telemetry_sender.py) ------------------------
RING_HEADER_BYTES = 192  # producer line, consumer line, constants: one 64-byte cache line each
HEAD_OFF = 0  # u64 bytes written (producer)
TAIL_OFF = 64  # u64 bytes read, u64 records read (consumer)
CAP_OFF = 128  # u64 capacity in bytes, u32 magic
RING_MAGIC = 0x47524E44
REC = struct.Struct("<IIdI4x")  # kind, id, plant time (s; NaN = static), payload bytes
U64 = struct.Struct("<Q")
U64x2 = struct.Struct("<QQ")
# record kinds
K_SCHEMA, K_SCALARS, K_ARM, K_SURFACE, K_STYLE, K_STATIC, K_SCENE = 1, 2, 3, 4, 5, 6, 7


def record_size(payload_bytes: int) -> int:
    return REC.size + ((payload_bytes + 7) & ~7)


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


@dataclass
class TelemetryStats:
    rows_sent: dict[str, int] = field(default_factory=dict)  # log calls sent, per channel
    drops: dict[str, int] = field(default_factory=dict)  # log calls dropped (queue full), per channel
    rejected: int = 0  # rows the worker could not convert (non-numeric, bad shape)
    caller_errors: int = 0  # exceptions swallowed inside log calls
    sink_errors: int = 0  # exceptions from the Rerun SDK in the worker
    late_flushes: int = 0  # periodic flushes that did not finish within a flush period (data kept)
    queue_len: int = 0

    @property
    def total_drops(self) -> int:
        return sum(self.drops.values())

    @property
    def total_rows_sent(self) -> int:
        return sum(self.rows_sent.values())


class _RateLimitedLog:
    """At most one message per kind per period, so a broken sink cannot flood the log."""

    def __init__(self, period_s: float = 5.0) -> None:
        self._period_s = period_s
        self._last: dict[str, float] = {}

    def warning(self, kind: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -math.inf) >= self._period_s:
            self._last[kind] = now
            log_.warning(msg, *args)


class Telemetry:
    """The daemon's side: packs records into the shared ring; a telemetry process sends them. See the
    module docstring. `blueprint` is a 'module:function' spec (or such a function) that the telemetry
    process calls to build the layout it sends; a Blueprint object is pickled across instead."""

    def __init__(self, config: TelemetryConfig, process: str, *, blueprint: Any = None) -> None:
        self.config = config
        self.process = process
        self._active = config.sink != "off"
        self._decimate = dict(config.decimate)
        self._decimate_count: dict[str, int] = {}
        self._drops: dict[str, int] = {}
        self._caller_errors = 0
        self._schemas: dict[tuple[str, Any], tuple[int, struct.Struct, int]] = {}
        self._last_layout: dict[str, tuple[tuple, tuple[int, struct.Struct, int]]] = {}
        self._warn = _RateLimitedLog()
        self._closed = False
        self._close_lock = threading.Lock()
        self._remote: dict[str, Any] = {}  # the telemetry process's last stats message
        self._ready: bool | None = None  # None: not heard yet; False: the sink did not open
        self._final = False
        self._final_queue_len = 0
        self._res_buf = b""
        self._proc: subprocess.Popen | None = None
        self._mm: mmap.mmap | None = None
        if not self._active:
            return
        self._cap = max(4096, config.ring_kib * 1024) & ~7
        self._max_records = config.queue_cycles
        self._head = 0  # bytes written (local copy of the shared position)
        self._head_records = 0
        self._tail = 0  # the consumer's position, as last read
        self._tail_records = 0
        try:
            self._start(_blueprint_spec(blueprint))
        except Exception as exc:  # telemetry must never cost the run
            log_.error("telemetry %s: cannot start the telemetry process: %s", process, exc)
            self._active = False
            return
        atexit.register(self.close)

    def _start(self, blueprint: dict | None) -> None:
        fd = os.memfd_create(f"grind-telemetry-{self.process}", os.MFD_CLOEXEC)
        try:
            size = RING_HEADER_BYTES + self._cap
            os.ftruncate(fd, size)
            self._mm = mmap.mmap(fd, size)
            chunk = bytes(1 << 16)
            for off in range(0, size, len(chunk)):  # touch every page now, not in the loop
                n = min(len(chunk), size - off)
                self._mm[off:off + n] = chunk[:n]
            U64.pack_into(self._mm, CAP_OFF, self._cap)
            struct.pack_into("<I", self._mm, CAP_OFF + 8, RING_MAGIC)
            ctrl_r, self._ctrl_w = os.pipe()
            self._res_r, res_w = os.pipe()
            os.set_blocking(self._res_r, False)
            spec = {
                "config": self.config.model_dump(mode="json"), "process": self.process, "blueprint": blueprint,
                "ring_fd": fd, "ring_bytes": size, "ctrl_fd": ctrl_r, "result_fd": res_w, "parent_pid": os.getpid(),
            }
            root = str(Path(__file__).resolve().parents[1])
            env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
            try:
                self._proc = subprocess.Popen(
                    [sys.executable, "-m", "hil_core.telemetry_sender", json.dumps(spec)],
                    pass_fds=(fd, ctrl_r, res_w), stdin=subprocess.DEVNULL, env=env, close_fds=True,
                )
            finally:
                os.close(ctrl_r)
                os.close(res_w)
        finally:
            os.close(fd)

    # ---- real-time side: pack and publish -----------------------------------------------------------

    def _keep(self, channel: str) -> bool:
        every = self._decimate.get(channel)
        if every is None:
            return True
        n = self._decimate_count.get(channel, 0)
        self._decimate_count[channel] = n + 1
        return n % every == 0

    def _drop(self, channel: str) -> bool:
        self._drops[channel] = self._drops.get(channel, 0) + 1
        return False

    def _room(self, size: int) -> bool:
        """Space for one record of `size` bytes; re-reads the consumer's position only when short."""
        limit = self._max_records  # layout records are not counted: only log calls are
        if self._head + size - self._tail <= self._cap and self._head_records - self._tail_records < limit:
            return True
        self._tail, self._tail_records = U64x2.unpack_from(self._mm, TAIL_OFF)
        return self._head + size - self._tail <= self._cap and self._head_records - self._tail_records < limit

    def _publish(self, size: int, counted: bool = True) -> None:
        self._head += size
        self._head_records += counted
        U64.pack_into(self._mm, HEAD_OFF, self._head)

    def _write_bytes(self, data: bytes | memoryview) -> None:
        """Copy one whole record (header + payload) at the write position, wrapping if needed."""
        pos = self._head % self._cap
        n = len(data)
        base = RING_HEADER_BYTES
        if pos + n <= self._cap:
            self._mm[base + pos:base + pos + n] = data
        else:
            first = self._cap - pos
            self._mm[base + pos:base + self._cap] = data[:first]
            self._mm[base:base + n - first] = data[first:]

    def _put(self, channel: str, kind: int, ident: int, t_s: float | None, payload: bytes) -> bool:
        size = record_size(len(payload))
        if size > self._cap or not self._room(size):
            return self._drop(channel)
        rec = REC.pack(kind, ident, math.nan if t_s is None else float(t_s), len(payload)) + payload
        self._write_bytes(rec + bytes(size - len(rec)))
        self._publish(size, counted=kind != K_SCHEMA)
        return True

    def _schema(self, channel: str, keys: Any) -> tuple[int, struct.Struct, int] | None:
        schema = self._schemas.get((channel, keys))
        if schema is None:
            if not keys:
                raise ValueError("empty row")
            schema = self._register(channel, keys)
        return schema

    def _register(self, channel: str, keys: Any) -> tuple[int, struct.Struct, int] | None:
        """Write the layout record of a new (channel, keys) once; None if the ring has no room now."""
        sid = len(self._schemas) + 1
        names = list(keys) if isinstance(keys, tuple) else list(range(keys))
        payload = json.dumps({"channel": channel, "names": [str(k) for k in names]}).encode()
        if not self._put(channel, K_SCHEMA, sid, None, payload):
            return None
        width = len(names)
        schema = (sid, struct.Struct(f"<IIdI4x{width}d"), REC.size + 8 * width)
        self._schemas[(channel, keys)] = schema
        return schema

    def log(
        self, channel: str, t_s: float, values: Mapping[str, float] | Sequence[float] | np.ndarray
    ) -> bool:
        """Queue one row of scalars: channel/<key> (dict) or channel/<index> (sequence) at plant time t_s."""
        try:
            # the per-cycle hot path: one dict lookup, one struct pack into the ring, one 8-byte store
            if not self._active:
                return False
            if self._decimate and not self._keep(channel):
                return False
            kind = type(values)
            if kind is dict:
                keys: Any = tuple(values)
                vals: Any = values.values()
                # the same dict layout as last time on this channel: one tuple comparison, no hashing
                last = self._last_layout.get(channel)
                if last is not None and last[0] == keys:
                    schema = last[1]
                else:
                    schema = self._schema(channel, keys)
                    if schema is None:
                        return False
                    self._last_layout[channel] = (keys, schema)
            else:
                if kind is tuple:
                    vals = values
                elif kind is np.ndarray:
                    vals = values.ravel().tolist()
                elif isinstance(values, Mapping):
                    vals = list(values.values())
                else:
                    vals = tuple(values)
                keys = tuple(values.keys()) if isinstance(values, Mapping) else len(vals)
                schema = self._schema(channel, keys)
                if schema is None:
                    return False
            sid, st, size = schema
            head = self._head
            if (head + size - self._tail > self._cap
                    or self._head_records - self._tail_records >= self._max_records):
                if not self._room(size):
                    return self._drop(channel)
            pos = head % self._cap
            if pos + size <= self._cap:
                st.pack_into(self._mm, RING_HEADER_BYTES + pos, K_SCALARS, sid, t_s, size - REC.size, *vals)
            else:
                self._write_bytes(st.pack(K_SCALARS, sid, t_s, size - REC.size, *vals))
            self._head = head + size
            self._head_records += 1
            U64.pack_into(self._mm, HEAD_OFF, self._head)
            return True
        except Exception:  # never raise into the real-time caller
            self._caller_errors += 1
            return False

    def log_arm(
        self,
        t_s: float,
        joints_xy: Sequence[Sequence[float]] | np.ndarray,
        wheel_center_xy: Sequence[float] | None = None,
        wheel_radii_m: float | Sequence[float] | None = None,
    ) -> bool:
        """Arm in the plane: links as one line strip through the joints (base first, metres),
        the joints as points, the wheel as a circle/ellipse (radii (rx, ry) or one radius)."""
        try:
            if not self._active or (self._decimate and not self._keep("plant/arm")):
                return False
            joints = np.array(joints_xy, dtype=np.float64).reshape(-1, 2)
            parts = [joints.ravel()]
            if wheel_center_xy is not None and wheel_radii_m is not None:
                radii = np.broadcast_to(np.asarray(wheel_radii_m, dtype=np.float64), (2,))
                parts += [np.array(wheel_center_xy, dtype=np.float64).reshape(2), radii]
            payload = np.concatenate(parts).astype("<f8").tobytes()
            return self._put("plant/arm", K_ARM, len(joints), t_s, payload)
        except Exception:
            self._caller_errors += 1
            return False

    def log_surface(
        self, which: Literal["before", "after"], x_m: Sequence[float] | np.ndarray,
        height_mm: Sequence[float] | np.ndarray, t_s: float | None = None,
    ) -> bool:
        """Surface profile as a line strip at plant/surface/<which>; t_s=None logs it static."""
        try:
            if which not in ("before", "after"):
                raise ValueError(which)
            channel = f"plant/surface/{which}"
            if not self._active or (self._decimate and not self._keep(channel)):
                return False
            x = np.asarray(x_m, dtype="<f8").ravel()
            h = np.asarray(height_mm, dtype="<f8").ravel()
            if x.shape != h.shape:
                raise ValueError("x_m and height_mm differ in length")
            return self._put(channel, K_SURFACE, 0 if which == "before" else 1, t_s,
                             x.tobytes() + h.tobytes())
        except Exception:
            self._caller_errors += 1
            return False

    def _put_static(self, entity_path: str, kind: int, payload: bytes) -> bool:
        if not self._active or (self._decimate and not self._keep(entity_path)):
            return False
        return self._put(entity_path, kind, 0, None, payload)

    def log_static(self, entity_path: str, archetype: Any) -> bool:
        """Log any (picklable) Rerun archetype as static data, from the telemetry process."""
        try:
            return self._put_static(entity_path, K_STATIC, pickle.dumps((entity_path, archetype)))
        except Exception:
            self._caller_errors += 1
            return False

    def log_series_style(self, entity_path: str, color_rgb: Sequence[int], name: str | None = None,
                         width_px: float = 1.5) -> bool:
        """Colour / name / width of one scalar series, static on the data (it holds in any layout).
        Series named in hil_core.blueprint.SERIES get their style there already."""
        try:
            color = [int(c) for c in color_rgb]
            if len(color) not in (3, 4):
                raise ValueError("color_rgb needs 3 (or 4) components")
            payload = json.dumps({"path": entity_path, "color": color, "name": name, "width": float(width_px)})
            return self._put_static(entity_path, K_STYLE, payload.encode())
        except Exception:
            self._caller_errors += 1
            return False

    def log_scene(self, params: Mapping[str, float]) -> bool:
        """The static scene of hil_core.blueprint.scene_archetypes (axes, ticks, workpiece wall)."""
        try:
            return self._put_static("plant/scene", K_SCENE, json.dumps(dict(params)).encode())
        except Exception:
            self._caller_errors += 1
            return False

    # ---- status ---------------------------------------------------------------------------------

    def _read_results(self, timeout_s: float = 0.0, until: str | None = None) -> None:
        """Take in the telemetry process's messages (JSON lines): ready, periodic stats, final stats."""
        if self._proc is None:
            return
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                chunk = os.read(self._res_r, 65536)
            except BlockingIOError:
                chunk = None
            except OSError:
                chunk = b""
            if chunk:
                self._res_buf += chunk
                *lines, self._res_buf = self._res_buf.split(b"\n")
                for line in lines:
                    self._on_result(line)
                continue  # read all there is before deciding
            if chunk == b"":  # the telemetry process is gone
                if self._ready is None:
                    self._ready = False
                return
            if until is None or (until == "ready" and self._ready is not None) or (until == "final" and self._final):
                return
            left = deadline - time.monotonic()
            if left <= 0:
                return
            select.select([self._res_r], [], [], left)

    def _on_result(self, line: bytes) -> None:
        try:
            msg = json.loads(line)
        except ValueError:
            return
        if "ready" in msg:
            self._ready = bool(msg["ready"])
            if not self._ready:
                self._active = False  # nothing will drain the ring: stop filling it
                log_.error("telemetry %s: cannot open sink %s: %s", self.process, self.config.sink,
                           msg.get("error"))
        if "stats" in msg:
            self._remote = msg["stats"]
        if msg.get("final"):
            self._final = True

    def stats(self) -> TelemetryStats:
        if self._proc is not None and not self._closed:
            self._read_results()
        r = self._remote
        queue_len = self._final_queue_len
        if self._mm is not None and not self._mm.closed:
            queue_len = self._head_records - U64x2.unpack_from(self._mm, TAIL_OFF)[1]
        return TelemetryStats(
            rows_sent=dict(r.get("rows_sent", {})),
            drops=dict(self._drops),
            rejected=int(r.get("rejected", 0)),
            caller_errors=self._caller_errors,
            sink_errors=int(r.get("sink_errors", 0)) + (1 if self._ready is False else 0),
            late_flushes=int(r.get("late_flushes", 0)),
            queue_len=queue_len,
        )

    def wait_ready(self, timeout_s: float = 10.0) -> bool:
        """True once the telemetry process has opened its sink (call it before the real-time loop)."""
        if self._proc is None:
            return False
        if self._ready is None and not self._closed:
            self._read_results(timeout_s, until="ready")
        return bool(self._ready)

    def close(self) -> None:
        """Stop accepting rows; the telemetry process sends what is in the ring, flushes and disconnects
        (the footer of a saved file), reports its counts and ends. Bounded by close_timeout_s. Idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self._active = False
        if self._proc is None:
            return
        t_end = time.monotonic() + self.config.close_timeout_s
        try:
            os.write(self._ctrl_w, b"c")
        except OSError:
            pass
        self._read_results(self.config.close_timeout_s, until="final")
        try:
            self._proc.wait(max(0.1, t_end - time.monotonic()))
        except subprocess.TimeoutExpired:
            self._warn.warning("close", "telemetry %s: the telemetry process did not finish within %.1f s",
                               self.process, self.config.close_timeout_s)
            self._proc.kill()
            self._proc.wait(5.0)
        self._read_results()
        queue_len = self._head_records - U64x2.unpack_from(self._mm, TAIL_OFF)[1]
        self._final_queue_len = queue_len
        for fd in (self._ctrl_w, self._res_r):
            try:
                os.close(fd)
            except OSError:
                pass
        self._mm.close()
        try:
            atexit.unregister(self.close)
        except Exception:
            pass

    @property
    def sender_pid(self) -> int | None:
        """pid of the telemetry process (tests, tools)."""
        return self._proc.pid if self._proc is not None else None

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _blueprint_spec(blueprint: Any) -> dict | None:
    """How the telemetry process gets the layout: by import path, or pickled."""
    if blueprint is None:
        return None
    if isinstance(blueprint, str):
        return {"spec": blueprint}
    if callable(blueprint) and getattr(blueprint, "__module__", None) and "<" not in blueprint.__qualname__:
        return {"spec": f"{blueprint.__module__}:{blueprint.__qualname__}"}
    return {"pickle": pickle.dumps(blueprint).hex()}


# ---- reporting (metrics.json) ----------------------------------------------------------------------


def telemetry_report(tel: Telemetry | None, call_ns: np.ndarray | None = None) -> dict:
    """metrics.json["telemetry"] of one process: sink, rows sent and dropped (in total and per channel),
    rejected rows, errors, and, if the caller timed its per-cycle telemetry calls (`call_ns`, one entry
    per cycle, ns), their cost percentiles in us. Call it after tel.close() for final counts."""
    if tel is None:
        return {"sink": "off"}
    s = tel.stats()
    out: dict[str, Any] = {
        "sink": tel.config.sink,
        "target": str(tel.config.path_for(tel.process)) if tel.config.sink == "save" else tel.config.url,
        "recording_id": tel.config.recording_id,
        "rows_sent": s.total_rows_sent,
        "drops": s.total_drops,
        "queued_unsent": s.queue_len,
        "rejected": s.rejected,
        "caller_errors": s.caller_errors,
        "sink_errors": s.sink_errors,
        "late_flushes": s.late_flushes,
        "rows_sent_by_channel": dict(sorted(s.rows_sent.items())),
        "drops_by_channel": dict(sorted(s.drops.items())),
    }
    if call_ns is not None and len(call_ns):
        us = np.asarray(call_ns, dtype=np.float64) * 1e-3
        out["call_us"] = {
            "count": int(us.size),
            "p50": round(float(np.percentile(us, 50)), 2),
            "p99": round(float(np.percentile(us, 99)), 2),
            "p999": round(float(np.percentile(us, 99.9)), 2),
            "max": round(float(us.max()), 2),
            "mean": round(float(us.mean()), 3),
        }
    return out


# ---- offline helpers (tests, launcher) --------------------------------------------------------------


def new_recording_id() -> str:
    """A fresh id for one run; the launcher passes it to both processes."""
    return f"grind-{uuid.uuid4()}"


def viewer_page_url(web_port: int, grpc_url: str) -> str:
    """The web viewer's page (served by `rerun --serve-web` on 127.0.0.1:web_port) streaming from grpc_url,
    with what the page honours to stay local (rerun 0.41): `manifest_url` on its own server (the examples
    list is not fetched from app.rerun.io), `hide_welcome_screen`, and `persist=0` (an earlier session's
    layout is not restored from the browser's storage over the project's blueprint). What it reaches out
    to anyway, and cannot be turned off: README, "Outside requests"."""
    from urllib.parse import quote

    manifest = quote(f"http://127.0.0.1:{web_port}/examples_manifest.json", safe="")
    return (f"http://127.0.0.1:{web_port}/?url={quote(grpc_url, safe='')}"
            f"&manifest_url={manifest}&hide_welcome_screen&persist=0")


def rerun_cli() -> list[str]:
    """argv prefix that runs the rerun CLI shipped in the rerun-sdk wheel (no PATH lookup).

    The binary itself, not `python -m rerun_cli`: that wrapper forwards to it as a child process, so
    terminating the wrapper would leave a server running.
    """
    import rerun_cli as pkg

    binary = Path(os.environ.get("RERUN_CLI_PATH", Path(pkg.__file__).with_name("rerun")))
    if not binary.exists():
        return [sys.executable, "-m", "rerun_cli"]
    return [str(binary)]


def merge_rrd(inputs: Iterable[str | Path], output: str | Path, timeout_s: float = 120.0) -> Path:
    """Merge .rrd files (e.g. the plant's and the controller's, same recording_id) into one file."""
    srcs = [str(p) for p in inputs]
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(
        [*rerun_cli(), "rrd", "merge", *srcs, "-o", str(out)],
        capture_output=True, text=True, timeout=timeout_s, check=False,
    )
    if proc.returncode != 0 or not out.exists():
        raise RuntimeError(f"rerun rrd merge failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return out


def _stream_chunks(path: str | Path):
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        # A file written by `rerun --save` that was interrupted has no footer; stream() still reads it.
        warnings.filterwarnings("ignore", message=".*no footer.*")
        reader = RrdReader(str(path))
    return reader.stream()


def read_rrd_entities(path: str | Path) -> set[str]:
    """All entity paths (without the leading '/') in the first recording of an .rrd file."""
    return {str(ch.entity_path).lstrip("/") for ch in _stream_chunks(path)}


def read_rrd_scalars(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{entity_path: (t_s, values)} for every Scalars series on the plant_time timeline, sorted by time.

    Entity paths lack the leading '/', so they equal the names given to Telemetry.log().
    values has shape (n,) for one scalar per row, (n, k) otherwise.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for ch in _stream_chunks(path):
        if TIMELINE not in ch.timeline_names:
            continue
        batch = ch.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        t_col = batch.column(TIMELINE).cast(pa.int64())
        col = batch.column("Scalars:scalars")
        valid = pc.invert(pc.is_null(col))
        t_ns = np.asarray(t_col.filter(valid).to_numpy(zero_copy_only=False), dtype=np.int64)
        lists = col.filter(valid)
        flat = np.asarray(lists.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
        width = flat.size // max(len(lists), 1)
        vals = flat.reshape(len(lists), width) if width != 1 else flat
        parts.setdefault(str(ch.entity_path).lstrip("/"), []).append((t_ns * 1e-9, vals))
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for entity, chunks in parts.items():
        t = np.concatenate([c[0] for c in chunks])
        v = np.concatenate([c[1] for c in chunks])
        order = np.argsort(t, kind="stable")
        out[entity] = (t[order], v[order])
    return out


def read_rrd_timelines(path: str | Path) -> set[str]:
    """Every timeline name used by any chunk of the file (static chunks use none)."""
    return {str(name) for ch in _stream_chunks(path) for name in ch.timeline_names}
