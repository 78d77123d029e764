"""The daemon's side of the telemetry ring: packs records into shared memory and starts the telemetry
process that drains it (hil_core/telemetry/sender.py). Generic rows only (scalars, static archetypes);
the grinding-specific calls are in hil_core/telemetry/domain.py."""

from __future__ import annotations

import atexit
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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hil_core.telemetry.config import TelemetryConfig
from hil_core.telemetry.ring import (
    CAP_OFF,
    HEAD_OFF,
    K_SCALARS,
    K_SCHEMA,
    K_STATIC,
    REC,
    RING_HEADER_BYTES,
    RING_MAGIC,
    TAIL_OFF,
    U64,
    U64x2,
    record_size,
)

log_ = logging.getLogger("hil_core.telemetry")


# The telemetry process's allocators (hil_core/telemetry/memtrace.py, docs/outputs.md): the Rerun SDK's
# bundled mimalloc returns freed pages to the kernel at once (its default purge delay left the pages of
# large drains resident: RSS grew without the Python heap or glibc's arenas growing), and pyarrow takes
# its buffers from glibc's malloc (trimmed by the sender after each drain) instead of its own mimalloc.
SENDER_ALLOCATOR_ENV = {"MIMALLOC_PURGE_DELAY": "0", "ARROW_DEFAULT_MEMORY_POOL": "system"}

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


class RateLimitedLog:
    """At most one message per kind per period, so a broken sink cannot flood the log."""

    def __init__(self, period_s: float = 5.0) -> None:
        self._period_s = period_s
        self._last: dict[str, float] = {}

    def warning(self, kind: str, msg: str, *args: Any) -> None:
        now = time.monotonic()
        if now - self._last.get(kind, -math.inf) >= self._period_s:
            self._last[kind] = now
            log_.warning(msg, *args)


class TelemetryProducer:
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
        self._warn = RateLimitedLog()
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
            root = str(Path(__file__).resolve().parents[2])
            env = dict(os.environ, PYTHONPATH=root + os.pathsep + os.environ.get("PYTHONPATH", ""))
            for key, value in SENDER_ALLOCATOR_ENV.items():  # what the caller's environment sets wins
                env.setdefault(key, value)
            if not self.config.rrd_footer and "RUST_LOG" not in env:
                # the SDK warns at every file saved without a footer; the one who asked for that (grind up)
                # writes the footer in its merge, so the warning would only bury the start line in the log
                env["RUST_LOG"] = "warn,re_log_encoding::rrd::file_sink=error"
            try:
                self._proc = subprocess.Popen(
                    [sys.executable, "-m", "hil_core.telemetry.sender", json.dumps(spec)],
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

    def __enter__(self) -> TelemetryProducer:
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
