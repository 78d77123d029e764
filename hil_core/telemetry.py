"""Rerun telemetry shared by the plant emulator and the controller.

The real-time thread never touches the Rerun SDK: every call below only appends a small tuple to a
bounded queue (drop-on-full, drops counted per channel) and returns. A background thread drains the
queue every `flush_period_s`, batches the rows per channel into columns and sends them with
`RecordingStream.send_columns` on the "plant_time" timeline (seconds, a duration timeline).

API (all calls are cheap, never block and never raise into the caller; they return True if queued):

    cfg = TelemetryConfig(sink="save", path="run/tel_{process}.rrd", recording_id=run_id)
    tel = Telemetry(cfg, process="controller")  # the plant adds blueprint=grind_blueprint()
    tel.log("controller/force", t_s, {"Fn_measured": 60.1, "F_nmax": 150.0})
        # -> controller/force/Fn_measured, controller/force/F_nmax
    tel.log("controller/tau_p", t_s, (tau0, tau1))  # tuple/list/1-D array -> controller/tau_p/0, /1
    tel.log("controller/timing", t_s, {"compute_us": 41.0})  # -> controller/timing/compute_us
    tel.log_arm(t_s, joints_xy, wheel_center_xy=(x, y), wheel_radii_m=(r, r))
        # -> plant/arm/links (line strip), plant/arm/joints (points), plant/arm/wheel (ellipse)
    tel.log_surface("before", x_m, height_mm, t_s=None)  # plant/surface/before; t_s=None -> static
    tel.log_static("plant/arm/links", rr.LineStrips2D(...))  # any archetype, logged static by the worker
    tel.stats()   # TelemetryStats(rows_sent={channel: n}, drops={channel: n}, ...)
    tel.close()   # drains the queue, flushes, disconnects (writes the .rrd footer); idempotent

A "channel" is an entity path prefix; each value key (or index, for sequences) becomes a sub-entity
holding one `rr.Scalars` series. Keys may contain "/", so a controller can send its whole cycle in
one call: log("controller", t_s, {"kn": .., "force/F_nmax": .., "tau_p/0": .., "timing/compute_us": ..})
(cheapest: ~1 us per cycle for 15 scalars, see bench/bench_telemetry.py).
`decimate` (config) keeps every Nth call of a channel, e.g. {"plant/arm": 20}; decimated calls are
neither queued nor counted as drops.

Geometry helpers negate y because Rerun's 2D views point y down; arm geometry is in metres, the
surface profile in millimetres on both axes (x_m is multiplied by 1000) so its shape is not distorted.

One recording from two processes: both use the same `recording_id` and `application_id`.
 - sink "save": each process writes its own file (`path` with "{process}" substituted), each with
   a footer after close(); `merge_rrd([...], out)` (the `rerun rrd merge` CLI) makes ONE .rrd holding
   both processes' entities. This needs no server and is what the tests use.
 - sink "connect": both stream to one local server, e.g.
   `rerun --serve-grpc --bind 127.0.0.1 --port 9876 --save run.rrd` (headless; `--save` also writes
   one file, but without a footer when the server is interrupted) or
   `rerun --serve-web --bind 127.0.0.1 --port 9876 --web-viewer-port 9090` for a browser.
`rerun_cli()` is the argv prefix of the CLI shipped in the wheel (for servers and merges).
Read back: `read_rrd_scalars(path) -> {entity_path: (t_s, values)}` (entity paths without the
leading "/"), `read_rrd_entities(path) -> set[str]`.

The worker thread demotes itself to SCHED_OTHER (and to `worker_cpus` if set) before it creates the
RecordingStream, so neither it nor the threads Rerun spawns from it inherit a real-time policy or the
real-time thread's CPU. Once the process's main (loop) thread runs under SCHED_FIFO/RR, the worker itself
(only it) moves to SCHED_FIFO 1: it holds the GIL while batching, and must not be kept off the CPU by
ordinary processes meanwhile (priority inversion on the GIL, see _maybe_lift).
The queue is safe for one producer thread per Telemetry (CPython deque);
several producers may overshoot the bound by a few entries, nothing worse. The worker is Python and
shares the GIL: it drains in slices and yields (time.sleep(0)) between sends; a daemon that cares
about wake-up latency should also lower sys.setswitchinterval (CPython's default hand-over is 5 ms;
the live daemons set GIL_SWITCH_INTERVAL_S when telemetry is on).
"""

from __future__ import annotations

import atexit
import collections
import ipaddress
import logging
import math
import os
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
# GIL hand-over period for a real-time process with telemetry on (CPython default 5 ms): a loop thread that
# wakes while the sender holds the GIL gets it back after at most about this long
# (bench/bench_live_telemetry.py: save - off at p99 fell from ~+550 to ~+200 us state->command).
GIL_SWITCH_INTERVAL_S = 0.0002
APPLICATION_ID = "grind-hil"

# Queue item kinds (first tuple element).
_SCALARS = 0
_GEOMETRY = 1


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
        4096, ge=1, le=1_000_000, description="bounded queue length in log calls; calls beyond it are dropped"
    )
    flush_period_s: float = Field(0.1, ge=0.001, le=10.0, description="worker batching/flush period, seconds")
    close_timeout_s: float = Field(5.0, ge=0.1, le=120.0, description="max time close() waits, seconds")
    worker_cpus: list[int] = Field(
        default_factory=list, description="CPU ids for the worker thread (and Rerun's); empty = inherit"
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
    """Drop-on-full telemetry queue plus a background Rerun sender. See the module docstring."""

    def __init__(self, config: TelemetryConfig, process: str, *, blueprint: Any = None) -> None:
        self.config = config
        self.process = process
        self._blueprint = blueprint
        self._active = config.sink != "off"
        self._capacity = config.queue_cycles
        self._queue: collections.deque = collections.deque()
        self._decimate = dict(config.decimate)
        self._decimate_count: dict[str, int] = {}
        self._drops: dict[str, int] = {}  # written by the producer thread only
        self._rows_sent: dict[str, int] = {}  # written by the worker only
        self._caller_errors = 0
        self._rejected = 0
        self._sink_errors = 0
        self._late_flushes = 0
        self._paths: dict[tuple[str, Any], str] = {}
        self._warn = _RateLimitedLog()
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._closed = False
        self._close_deadline = math.inf
        self._close_lock = threading.Lock()
        self._rec: Any = None
        self._lifted = False  # the sender runs at SCHED_FIFO 1 (see _maybe_lift)
        self._thread: threading.Thread | None = None
        if self._active:
            self._thread = threading.Thread(target=self._run, name=f"telemetry-{process}", daemon=True)
            self._thread.start()
            atexit.register(self.close)

    # ---- real-time side: append only --------------------------------------------------------------

    def _keep(self, channel: str) -> bool:
        every = self._decimate.get(channel)
        if every is None:
            return True
        n = self._decimate_count.get(channel, 0)
        self._decimate_count[channel] = n + 1
        return n % every == 0

    def log(
        self, channel: str, t_s: float, values: Mapping[str, float] | Sequence[float] | np.ndarray
    ) -> bool:
        """Queue one row of scalars: channel/<key> (dict) or channel/<index> (sequence) at plant time t_s."""
        try:
            # Inlined _admit/_push checks: this is the per-cycle hot path.
            if not self._active:
                return False
            if self._decimate and not self._keep(channel):
                return False
            if len(self._queue) >= self._capacity:
                self._drops[channel] = self._drops.get(channel, 0) + 1
                return False
            kind = type(values)
            if kind is dict:
                item = (_SCALARS, channel, t_s, tuple(values), tuple(values.values()))
            elif kind is tuple:
                item = (_SCALARS, channel, t_s, None, values)
            elif kind is np.ndarray:
                item = (_SCALARS, channel, t_s, None, tuple(values.ravel().tolist()))
            elif isinstance(values, Mapping):
                item = (_SCALARS, channel, t_s, tuple(values.keys()), tuple(values.values()))
            else:
                item = (_SCALARS, channel, t_s, None, tuple(values))
            self._queue.append(item)
            return True
        except Exception:  # never raise into the real-time caller
            self._caller_errors += 1
            return False

    def _admit(self, channel: str) -> bool:
        """Active and not decimated away: checked before any conversion work is done."""
        return self._active and (not self._decimate or self._keep(channel))

    def _push(self, channel: str, item: tuple) -> bool:
        if len(self._queue) >= self._capacity:
            self._drops[channel] = self._drops.get(channel, 0) + 1
            return False
        self._queue.append(item)
        return True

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
            if not self._admit("plant/arm"):
                return False
            joints = np.array(joints_xy, dtype=np.float64).reshape(-1, 2)
            wheel = None
            if wheel_center_xy is not None and wheel_radii_m is not None:
                radii = np.broadcast_to(np.asarray(wheel_radii_m, dtype=np.float64), (2,))
                wheel = (np.array(wheel_center_xy, dtype=np.float64).reshape(2), radii.copy())
            return self._push("plant/arm", (_GEOMETRY, "plant/arm", t_s, "arm", (joints, wheel)))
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
            if not self._admit(channel):
                return False
            x = np.array(x_m, dtype=np.float64).ravel()
            h = np.array(height_mm, dtype=np.float64).ravel()
            if x.shape != h.shape:
                raise ValueError("x_m and height_mm differ in length")
            return self._push(channel, (_GEOMETRY, channel, t_s, "surface", (x, h)))
        except Exception:
            self._caller_errors += 1
            return False

    def log_static(self, entity_path: str, archetype: Any) -> bool:
        """Log any Rerun archetype as static data from the worker thread (styling, labels, ...)."""
        try:
            if not self._admit(entity_path):
                return False
            return self._push(entity_path, (_GEOMETRY, entity_path, None, "static", (archetype,)))
        except Exception:
            self._caller_errors += 1
            return False

    def log_series_style(self, entity_path: str, color_rgb: Sequence[int], name: str | None = None,
                         width_px: float = 1.5) -> bool:
        """Colour / name / width of one scalar series, static, built by the worker (the caller needs no
        Rerun import). Unlike the blueprint's overrides it holds in any layout the viewer shows."""
        try:
            if not self._admit(entity_path):
                return False
            style = (tuple(int(c) for c in color_rgb), name, float(width_px))
            if len(style[0]) != 3:
                raise ValueError("color_rgb needs 3 components")
            return self._push(entity_path, (_GEOMETRY, entity_path, None, "style", style))
        except Exception:
            self._caller_errors += 1
            return False

    # ---- status ---------------------------------------------------------------------------------

    def stats(self) -> TelemetryStats:
        return TelemetryStats(
            rows_sent=dict(self._rows_sent),
            drops=dict(self._drops),
            rejected=self._rejected,
            caller_errors=self._caller_errors,
            sink_errors=self._sink_errors,
            late_flushes=self._late_flushes,
            queue_len=len(self._queue),
        )

    def wait_ready(self, timeout_s: float = 10.0) -> bool:
        """True once the worker has opened the sink (only useful in tests and tools)."""
        return self._ready.wait(timeout_s)

    def close(self) -> None:
        """Stop accepting rows, send what is queued, flush, disconnect. Safe to call twice."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        if self._thread is None:
            return
        self._close_deadline = time.monotonic() + self.config.close_timeout_s
        self._stop.set()
        self._thread.join(self.config.close_timeout_s)
        if self._thread.is_alive():
            self._warn.warning("close", "telemetry %s: worker did not finish within %.1f s",
                               self.process, self.config.close_timeout_s)
        self._active = False
        try:
            atexit.unregister(self.close)
        except Exception:
            pass

    def __enter__(self) -> Telemetry:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- worker ---------------------------------------------------------------------------------

    def _demote_worker(self) -> None:
        # Threads inherit the creator's scheduling policy and affinity; the sender must not compete
        # with the real-time loop at real-time priority.
        try:
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (AttributeError, OSError):
            pass
        if self.config.worker_cpus:
            try:
                os.sched_setaffinity(0, set(self.config.worker_cpus))
            except (AttributeError, OSError) as exc:
                self._warn.warning("affinity", "telemetry: cannot set worker_cpus: %s", exc)

    def _maybe_lift(self) -> None:
        """Once the main (loop) thread runs under a real-time policy, run the sender itself at SCHED_FIFO 1,
        below every loop and io thread; Rerun's own threads were created before, at SCHED_OTHER, and stay
        there. The sender holds the GIL while it batches: left at SCHED_OTHER, any busy non-real-time
        process (a browser, a compiler) can keep it off the CPU while it holds the GIL, and the loop waits
        for the GIL meanwhile (seen: a 300 ms stall and a watchdog trip with Chromium rendering the viewer).
        At FIFO 1 it always runs on to its next GIL release. Checked once per flush (one syscall)."""
        try:
            if os.sched_getscheduler(threading.main_thread().native_id) not in (os.SCHED_FIFO, os.SCHED_RR):
                return
            self._lifted = True
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (AttributeError, OSError) as exc:
            self._lifted = True  # do not retry every flush
            self._warn.warning("lift", "telemetry: sender stays SCHED_OTHER: %s", exc)

    def _open_sink(self) -> Any:
        import rerun as rr  # deferred: ~250 ms, and only the worker needs it

        rec = rr.RecordingStream(self.config.application_id, recording_id=self.config.recording_id)
        if self.config.sink == "save":
            path = self.config.path_for(self.process)
            path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(str(path), default_blueprint=self._blueprint)
        else:
            rec.connect_grpc(self.config.url, default_blueprint=self._blueprint)
        return rec

    def _run(self) -> None:
        self._demote_worker()
        try:
            self._rec = self._open_sink()
        except Exception as exc:
            self._sink_errors += 1
            log_.error("telemetry %s: cannot open sink %s: %s", self.process, self.config.sink, exc)
            self._active = False  # log() becomes a no-op; nothing will ever drain the queue
            self._queue.clear()
            self._ready.set()
            return
        self._warm_up()
        self._ready.set()
        period_s = self.config.flush_period_s
        while not self._stop.wait(period_s):
            if not self._lifted:
                self._maybe_lift()
            self._drain_once()
            self._flush(timeout_s=period_s, final=False)
        self._active = False  # refuse new rows, then send everything that is left
        self._drain_once()
        self._finish()

    @staticmethod
    def _warm_up() -> None:
        """Build (not send) one of each batch the worker sends. The first use of these SDK paths costs
        ~130 ms of lazy imports and set-up holding the GIL; paid here, before wait_ready() returns, it
        does not stall the first cycles of the real-time loop."""
        import rerun as rr

        try:
            z = np.zeros(2)
            rr.TimeColumn(TIMELINE, duration=z)
            rr.Scalars.columns(scalars=z)
            rr.LineStrips2D([np.zeros((2, 2))], radii=-1.0)
            rr.Points2D(np.zeros((2, 2)), radii=-4.0)
        except Exception as exc:  # only a cost, never a failure
            log_.debug("telemetry warm-up: %s", exc)

    def _flush(self, timeout_s: float, final: bool = True) -> None:
        try:
            self._rec.flush(timeout_sec=timeout_s)
        except Exception as exc:
            if not final:
                # a periodic flush that ran out of time on a loaded machine: the SDK keeps the data and
                # the next (or the final) flush sends it, so it is counted apart from real sink errors
                self._late_flushes += 1
                return
            self._sink_errors += 1
            self._warn.warning("flush", "telemetry %s: flush failed: %s", self.process, exc)

    def _finish(self) -> None:
        # Leave disconnect() some of close()'s budget: with an unreachable server it waits too.
        remaining_s = self._close_deadline - time.monotonic()
        self._flush(timeout_s=max(0.05, 0.5 * remaining_s))
        try:
            self._rec.disconnect()  # for save: writes the footer
        except Exception as exc:
            self._sink_errors += 1
            log_.error("telemetry %s: disconnect failed: %s", self.process, exc)

    def _entity(self, channel: str, key: Any) -> str:
        path = self._paths.get((channel, key))
        if path is None:
            path = f"{channel}/{key}"
            self._paths[(channel, key)] = path
        return path

    def _drain_once(self) -> None:
        q = self._queue
        groups: dict[tuple[str, Any], tuple[list[float], list[tuple]]] = {}
        geometry: list[tuple] = []
        for n in range(len(q)):
            if n % 512 == 511:
                time.sleep(0)  # hand the GIL to the real-time thread if it is waiting
            item = q.popleft()
            if item[0] == _SCALARS:
                _, channel, t_s, keys, vals = item
                group = groups.get((channel, keys if keys is not None else len(vals)))
                if group is None:
                    group = ([], [])
                    groups[(channel, keys if keys is not None else len(vals))] = group
                group[0].append(t_s)
                group[1].append(vals)
            else:
                geometry.append(item)
        for (channel, keys), (ts, rows) in groups.items():
            self._send_scalars(channel, keys, ts, rows)
        for item in geometry:
            self._send_geometry(item)

    def _send_scalars(self, channel: str, keys: Any, ts: list[float], rows: list[tuple]) -> None:
        import rerun as rr

        try:
            t = np.asarray(ts, dtype=np.float64)
            v = np.asarray(rows, dtype=np.float64).reshape(len(rows), -1)
            if t.ndim != 1 or v.shape[1] == 0:
                raise ValueError("empty row")
        except (TypeError, ValueError):
            # One bad row must not cost the good ones of the batch: convert row by row.
            t, v = self._convert_rows(channel, ts, rows)
            if t.size == 0:
                return
        names = keys if isinstance(keys, tuple) else range(v.shape[1])
        index = [rr.TimeColumn(TIMELINE, duration=t)]
        try:
            for j, name in enumerate(names):
                self._rec.send_columns(
                    self._entity(channel, name), indexes=index, columns=rr.Scalars.columns(scalars=v[:, j])
                )
                time.sleep(0)  # as above: keep each GIL hold short
        except Exception as exc:
            self._sink_errors += 1
            self._warn.warning("send", "telemetry %s: send_columns(%s) failed: %s",
                               self.process, channel, exc)
            return
        self._rows_sent[channel] = self._rows_sent.get(channel, 0) + int(t.size)

    def _convert_rows(
        self, channel: str, ts: list[float], rows: list[tuple]
    ) -> tuple[np.ndarray, np.ndarray]:
        good_t: list[float] = []
        good_v: list[np.ndarray] = []
        for t_s, row in zip(ts, rows, strict=True):
            try:
                t_f = float(t_s)
                vals = np.asarray(row, dtype=np.float64).ravel()
                if vals.size == 0 or not math.isfinite(t_f):
                    raise ValueError("empty row or non-finite time")
            except (TypeError, ValueError) as exc:
                self._rejected += 1
                self._warn.warning("reject", "telemetry %s: rejected a row of %s: %s",
                                   self.process, channel, exc)
                continue
            good_t.append(t_f)
            good_v.append(vals)
        if not good_t:
            return np.empty(0), np.empty((0, 0))
        return np.asarray(good_t), np.stack(good_v)

    def _send_geometry(self, item: tuple) -> None:
        import rerun as rr

        _, channel, t_s, builder, payload = item
        try:
            if t_s is None:
                static = True
            else:
                static = False
                self._rec.set_time(TIMELINE, duration=float(t_s))
            if builder == "arm":
                joints, wheel = payload
                flipped = joints * np.array([1.0, -1.0])
                self._rec.log(f"{channel}/links", rr.LineStrips2D([flipped], radii=-1.5), static=static)
                self._rec.log(f"{channel}/joints", rr.Points2D(flipped, radii=-4.0), static=static)
                if wheel is not None:
                    center, radii = wheel
                    angle = np.linspace(0.0, 2.0 * np.pi, 65)
                    ring = np.stack([center[0] + radii[0] * np.cos(angle),
                                     -(center[1] + radii[1] * np.sin(angle))], axis=1)
                    self._rec.log(f"{channel}/wheel", rr.LineStrips2D([ring], radii=-1.5), static=static)
            elif builder == "surface":
                x, h = payload
                strip = np.stack([x * 1000.0, -h], axis=1)
                self._rec.log(channel, rr.LineStrips2D([strip], radii=-1.0), static=static)
            elif builder == "style":
                color, name, width = payload
                self._rec.log(channel, rr.SeriesLines(colors=[list(color)], widths=[width],
                                                      names=[name] if name else None), static=True)
            else:
                self._rec.log(channel, payload[0], static=True)
        except Exception as exc:
            self._sink_errors += 1
            self._warn.warning("geometry", "telemetry %s: logging %s failed: %s", self.process, channel, exc)
            return
        self._rows_sent[channel] = self._rows_sent.get(channel, 0) + 1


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
