"""The telemetry process: drains a daemon's shared-memory ring and sends it to Rerun.

Started by hil_core.telemetry.Telemetry as `python -m hil_core.telemetry.sender SPEC` (SPEC: JSON with the
config, the process name, the blueprint and the numbers of the inherited file descriptors: the ring's
memfd, the control pipe it reads, the result pipe it writes). See hil_core/telemetry/ring.py for the ring.

`RerunSink` is the one place that turns rows into Rerun data (entities, styles, the timeline, the
blueprint); the offline simulator (grind/sim_rerun.py) sends through it too, so an offline and a live
recording hold the same entities.
"""

from __future__ import annotations

import json
import logging
import math
import mmap
import os
import pickle
import select
import signal
import sys
import time
from typing import Any

import numpy as np

from hil_core.telemetry.config import TIMELINE, TelemetryConfig
from hil_core.telemetry.memtrace import MemoryTrace, release_free_memory
from hil_core.telemetry.producer import RateLimitedLog
from hil_core.telemetry.ring import (
    CAP_OFF,
    HEAD_OFF,
    K_ARM,
    K_SCALARS,
    K_SCENE,
    K_SCHEMA,
    K_STATIC,
    K_STYLE,
    K_SURFACE,
    REC,
    RING_HEADER_BYTES,
    RING_MAGIC,
    TAIL_OFF,
    U64,
    U64x2,
    record_size,
)

log_ = logging.getLogger("hil_core.telemetry")
STATS_PERIOD_S = 0.5
# "0": no malloc_trim after a drain (for an A/B of the allocator's retained pages; see memtrace.py)
TRIM_ENV = "GRIND_TELEMETRY_MALLOC_TRIM"


class RerunSink:
    """One RecordingStream on the plant_time timeline only (log_time off), with counters."""

    def __init__(self, application_id: str, recording_id: str, *, process: str = "offline") -> None:
        import rerun as rr

        self.rr = rr
        self.process = process
        self.rec = rr.RecordingStream(application_id, recording_id=recording_id)
        self.rec.set_log_time_enabled(False)  # one timeline: plant_time (rec.log would add log_time)
        self.blueprint = None
        self.rows_sent: dict[str, int] = {}
        self.rejected = 0
        self.sink_errors = 0
        self.late_flushes = 0
        self._styled: set[str] = set()
        self._warn = RateLimitedLog()
        self._blueprint_resent = False

    # ---- sink ---------------------------------------------------------------------------------------
    def open_save(self, path: str, blueprint: Any = None, footer: bool = True) -> None:
        """footer=False: no chunk manifest at the end, so the SDK keeps no per-chunk record in memory (it
        would grow for as long as the run sends); the file is still a valid .rrd (`rerun rrd merge` or
        `rerun rrd optimize` writes one with a footer)."""
        from pathlib import Path

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self.rec.save(path, write_footer=footer)
        self._set_blueprint(blueprint, resend=False)

    def open_connect(self, url: str, blueprint: Any = None) -> None:
        self.rec.connect_grpc(url)
        # An open viewer that already shows data of this application keeps its (automatic) layout unless
        # the blueprint is sent as the active one; sent again after the first rows (see sent_rows), it also
        # wins over the automatic layout a viewer makes when the other process's data arrives first.
        self._set_blueprint(blueprint, resend=True)

    def _set_blueprint(self, blueprint: Any, resend: bool) -> None:
        self.blueprint = blueprint
        self._blueprint_resent = not resend
        if blueprint is not None:
            self.rec.send_blueprint(blueprint, make_active=True, make_default=True)

    def _after_rows(self) -> None:
        if not self._blueprint_resent and self.blueprint is not None:
            self._blueprint_resent = True
            try:
                self.rec.send_blueprint(self.blueprint, make_active=True, make_default=True)
            except Exception as exc:
                self._error("blueprint", exc)

    def close(self, timeout_s: float = 5.0) -> None:
        try:
            self.rec.flush(timeout_sec=max(0.05, 0.5 * timeout_s))
        except Exception as exc:
            self._error("flush", exc)
        try:
            self.rec.disconnect()  # for save: writes the footer
        except Exception as exc:
            self._error("disconnect", exc)

    def _error(self, what: str, exc: Exception) -> None:
        self.sink_errors += 1
        self._warn.warning(what, "telemetry %s: %s failed: %s", self.process, what, exc)

    def _count(self, channel: str, n: int = 1) -> None:
        self.rows_sent[channel] = self.rows_sent.get(channel, 0) + n

    # ---- data ---------------------------------------------------------------------------------------
    def style(self, entity: str) -> None:
        """The SERIES style of this series, once, static on the data."""
        if entity in self._styled:
            return
        self._styled.add(entity)
        from hil_core.blueprint import series_archetype

        arch = series_archetype(entity)
        if arch is not None:
            try:
                self.rec.log(entity, arch, static=True)
            except Exception as exc:
                self._error("style", exc)

    def scalars(self, channel: str, names: list[str], t_s: np.ndarray, values: np.ndarray) -> None:
        """values: (rows, len(names)). Non-finite samples and SERIES placeholders are left out."""
        from hil_core.blueprint import absent_below

        rr = self.rr
        ok_t = np.isfinite(t_s)
        if not ok_t.all():
            self.rejected += int((~ok_t).sum())
            t_s, values = t_s[ok_t], values[ok_t]
        if t_s.size == 0:
            return
        full = [rr.TimeColumn(TIMELINE, duration=t_s)]
        try:
            for j, name in enumerate(names):
                entity = f"{channel}/{name}"
                self.style(entity)
                v = values[:, j]
                keep = np.isfinite(v)
                floor = absent_below(entity)
                if floor is not None:
                    keep &= v >= floor
                if keep.all():
                    index = full
                elif keep.any():
                    index = [rr.TimeColumn(TIMELINE, duration=t_s[keep])]
                    v = v[keep]
                else:
                    continue
                self.rec.send_columns(entity, indexes=index, columns=rr.Scalars.columns(scalars=v))
        except Exception as exc:
            self._error(f"send_columns({channel})", exc)
            return
        self._count(channel, int(t_s.size))
        self._after_rows()

    def _log(self, entity: str, archetype: Any, t_s: float | None) -> None:
        if t_s is None or not math.isfinite(t_s):
            self.rec.log(entity, archetype, static=True)
        else:
            self.rec.set_time(TIMELINE, duration=float(t_s))
            self.rec.log(entity, archetype)

    def arm(self, t_s: float | None, joints: np.ndarray, wheel: tuple[np.ndarray, np.ndarray] | None,
            channel: str = "plant/arm") -> None:
        rr = self.rr
        try:
            flipped = joints * np.array([1.0, -1.0])
            self._log(f"{channel}/links", rr.LineStrips2D([flipped], radii=-2.0, colors=[[200, 200, 200]]), t_s)
            self._log(f"{channel}/joints", rr.Points2D(flipped, radii=-5.0, colors=[[70, 130, 230]]), t_s)
            if wheel is not None:
                center, radii = wheel
                angle = np.linspace(0.0, 2.0 * np.pi, 65)
                ring = np.stack([center[0] + radii[0] * np.cos(angle),
                                 -(center[1] + radii[1] * np.sin(angle))], axis=1)
                self._log(f"{channel}/wheel", rr.LineStrips2D([ring], radii=-1.5, colors=[[240, 150, 40]]), t_s)
        except Exception as exc:
            self._error("arm", exc)
            return
        self._count(channel)

    def arm_rows(self, rows: list[tuple[float | None, np.ndarray, tuple[np.ndarray, np.ndarray] | None]],
                 channel: str = "plant/arm") -> None:
        """Many arm poses at once, as columns (one chunk per entity): the same entities and values as arm()
        row by row, but a row-wise log() per pose made the SDK's memory grow (~0.7 MB per minute at 50 Hz),
        columns do not. A static pose (t None) goes through arm()."""
        rr = self.rr
        timed = [r for r in rows if r[0] is not None and math.isfinite(r[0])]
        for r in rows:
            if r[0] is None or not math.isfinite(r[0]):
                self.arm(r[0], r[1], r[2], channel)
        if not timed:
            return
        try:
            t = np.array([r[0] for r in timed])
            flipped = [r[1] * np.array([1.0, -1.0]) for r in timed]
            n = len(timed)
            index = [rr.TimeColumn(TIMELINE, duration=t)]
            self.rec.send_columns(f"{channel}/links", indexes=index, columns=rr.LineStrips2D.columns(
                strips=flipped, radii=[-2.0] * n, colors=[[200, 200, 200]] * n))
            lengths = [len(f) for f in flipped]
            self.rec.send_columns(f"{channel}/joints", indexes=index, columns=rr.Points2D.columns(
                positions=np.concatenate(flipped), radii=[-5.0] * sum(lengths),
                colors=[[70, 130, 230]] * sum(lengths)).partition(lengths))
            wheels = [(r[0], r[2]) for r in timed if r[2] is not None]
            if wheels:
                angle = np.linspace(0.0, 2.0 * np.pi, 65)
                rings = [np.stack([c[0] + radii[0] * np.cos(angle), -(c[1] + radii[1] * np.sin(angle))], axis=1)
                         for _, (c, radii) in wheels]
                wheel_index = [rr.TimeColumn(TIMELINE, duration=[w[0] for w in wheels])]
                self.rec.send_columns(f"{channel}/wheel", indexes=wheel_index, columns=rr.LineStrips2D.columns(
                    strips=rings, radii=[-1.5] * len(rings), colors=[[240, 150, 40]] * len(rings)))
        except Exception as exc:
            self._error("arm", exc)
            return
        self._count(channel, len(timed))

    def surface(self, which: str, t_s: float | None, x_m: np.ndarray, h_mm: np.ndarray) -> None:
        """The part's profile at plant/surface/<which>: s in mm, height in mm x SURFACE_HEIGHT_SCALE (y negated:
        Rerun's 2D y points down)."""
        from hil_core.blueprint import SURFACE_AFTER, SURFACE_BEFORE, SURFACE_HEIGHT_SCALE

        rr = self.rr
        channel = f"plant/surface/{which}"
        strip = np.stack([x_m * 1000.0, -h_mm * SURFACE_HEIGHT_SCALE], axis=1)
        before = which == "before"
        radius, color = -2.0 if before else -1.0, list(SURFACE_BEFORE if before else SURFACE_AFTER)
        try:  # the legend is part of the scene (hil_core.blueprint.scene_archetypes)
            if t_s is None or not math.isfinite(t_s):
                self._log(channel, rr.LineStrips2D([strip], radii=radius, colors=[color]), t_s)
            else:  # as a column, like arm_rows: a row-wise log() made the SDK's memory grow
                self.rec.send_columns(channel, indexes=[rr.TimeColumn(TIMELINE, duration=[t_s])],
                                      columns=rr.LineStrips2D.columns(strips=[strip], radii=[radius], colors=[color]))
        except Exception as exc:
            self._error("surface", exc)
            return
        self._count(channel)

    def series_style(self, path: str, color: list[int], name: str | None, width: float) -> None:
        """A caller's style; hil_core.blueprint.SERIES wins for the series it names (one legend vocabulary)."""
        from hil_core.blueprint import SERIES

        if path in SERIES:
            self.style(path)
            self._count(path)
            return
        try:
            self.rec.log(path, self.rr.SeriesLines(colors=[color], widths=[width],
                                                   names=[name] if name else None), static=True)
            self._styled.add(path)
        except Exception as exc:
            self._error("style", exc)
            return
        self._count(path)

    def static(self, path: str, archetype: Any) -> None:
        try:
            self.rec.log(path, archetype, static=True)
        except Exception as exc:
            self._error("static", exc)
            return
        self._count(path)

    def scene(self, params: dict) -> None:
        from hil_core.blueprint import scene_archetypes

        try:
            for entity, arch in scene_archetypes(params):
                self.rec.log(entity, arch, static=True)
        except Exception as exc:
            self._error("scene", exc)
            return
        self._count("plant/scene")

    def counters(self) -> dict:
        return {"rows_sent": dict(self.rows_sent), "rejected": self.rejected, "sink_errors": self.sink_errors,
                "late_flushes": self.late_flushes}


class RingReader:
    """The consumer's side of the ring: copy records out, publish the read position, then send."""

    def __init__(self, mm: mmap.mmap) -> None:
        self.mm = mm
        self.cap = U64.unpack_from(mm, CAP_OFF)[0]
        if U64.unpack_from(mm, CAP_OFF + 8)[0] & 0xFFFFFFFF != RING_MAGIC:
            raise RuntimeError("not a telemetry ring")
        self.tail, self.tail_records = U64x2.unpack_from(mm, TAIL_OFF)
        self.schemas: dict[int, tuple[str, list[str]]] = {}

    def _read(self, pos: int, n: int) -> bytes:
        base = RING_HEADER_BYTES
        p = pos % self.cap
        if p + n <= self.cap:
            return self.mm[base + p:base + p + n]
        first = self.cap - p
        return self.mm[base + p:base + self.cap] + self.mm[base:base + n - first]

    def drain(self, sink: RerunSink) -> int:
        """Everything written so far into the sink; returns the number of records."""
        head = U64.unpack_from(self.mm, HEAD_OFF)[0]
        rows: dict[int, tuple[list[float], list[bytes]]] = {}
        other: list[tuple[int, int, float, bytes]] = []
        n = 0
        start = self.tail
        while self.tail < head:
            kind, ident, t_s, nbytes = REC.unpack(self._read(self.tail, REC.size))
            payload = self._read(self.tail + REC.size, nbytes)
            self.tail += record_size(nbytes)
            n += kind != K_SCHEMA  # layout records are not counted (queue_cycles counts log calls)
            if kind == K_SCALARS:
                group = rows.get(ident)
                if group is None:
                    group = rows[ident] = ([], [])
                group[0].append(t_s)
                group[1].append(payload)
            elif kind == K_SCHEMA:
                spec = json.loads(payload)
                self.schemas[ident] = (spec["channel"], spec["names"])
            else:
                other.append((kind, ident, t_s, payload))
        if self.tail != start:
            self.tail_records += n
            U64x2.pack_into(self.mm, TAIL_OFF, self.tail, self.tail_records)  # room for the producer
        for sid, (ts, payloads) in rows.items():
            channel, names = self.schemas.get(sid, (None, None))
            if channel is None:
                sink.rejected += len(ts)
                continue
            values = np.frombuffer(b"".join(payloads), dtype="<f8").reshape(len(ts), len(names))
            sink.scalars(channel, names, np.asarray(ts, dtype=np.float64), values)
        arms = []
        for kind, ident, t_s, payload in other:
            if kind == K_ARM:  # sent together, as columns, after the loop
                try:
                    arms.append(_arm_row(ident, t_s, payload))
                except Exception as exc:
                    sink.rejected += 1
                    sink._warn.warning("reject", "telemetry %s: rejected an arm record: %s", sink.process, exc)
                continue
            _dispatch(sink, kind, ident, t_s, payload)
        if arms:
            sink.arm_rows(arms)
        return n


def _arm_row(ident: int, t_s: float, payload: bytes):
    """(t or None, joints (ident, 2), (wheel centre, radii) or None) of a K_ARM record."""
    v = np.frombuffer(payload, dtype="<f8")
    if v.size < 2 * ident:
        raise ValueError(f"arm record of {v.size} values for {ident} joints")
    joints = v[: 2 * ident].reshape(ident, 2)
    wheel = (v[2 * ident:2 * ident + 2], v[2 * ident + 2:2 * ident + 4]) if v.size >= 2 * ident + 4 else None
    return (None if math.isnan(t_s) else t_s, joints, wheel)


def _dispatch(sink: RerunSink, kind: int, ident: int, t_s: float, payload: bytes) -> None:
    t = None if math.isnan(t_s) else t_s
    try:
        if kind == K_ARM:
            v = np.frombuffer(payload, dtype="<f8")
            joints = v[: 2 * ident].reshape(ident, 2)
            wheel = (v[2 * ident:2 * ident + 2], v[2 * ident + 2:2 * ident + 4]) if v.size >= 2 * ident + 4 else None
            sink.arm(t, joints, wheel)
        elif kind == K_SURFACE:
            v = np.frombuffer(payload, dtype="<f8")
            half = v.size // 2
            sink.surface("before" if ident == 0 else "after", t, v[:half], v[half:])
        elif kind == K_STYLE:
            s = json.loads(payload)
            sink.series_style(s["path"], s["color"], s["name"], s["width"])
        elif kind == K_STATIC:
            path, archetype = pickle.loads(payload)
            sink.static(path, archetype)
        elif kind == K_SCENE:
            sink.scene(json.loads(payload))
        else:
            sink.rejected += 1
    except Exception as exc:
        sink.rejected += 1
        sink._warn.warning("reject", "telemetry %s: rejected a record (kind %d): %s", sink.process, kind, exc)


def _demote(cpus: list[int]) -> None:
    """Whatever the daemon was started with (SCHED_FIFO, a pinned CPU): ordinary scheduling, every CPU."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError) as exc:
        log_.warning("telemetry sender: cannot leave the real-time policy: %s", exc)
    try:
        os.sched_setaffinity(0, set(cpus) if cpus else set(range(os.cpu_count() or 1)))
    except (AttributeError, OSError) as exc:
        log_.warning("telemetry sender: cannot set its CPUs: %s", exc)


def _send(fd: int, msg: dict, block: bool) -> None:
    data = (json.dumps(msg) + "\n").encode()
    try:
        os.set_blocking(fd, block)
        os.write(fd, data)
    except (BlockingIOError, BrokenPipeError, OSError):
        pass  # nobody reads (the daemon is gone) or the pipe is full: a later message says the same


def main(argv: list[str]) -> int:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)  # the daemon decides when this process ends
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s", stream=sys.stderr)
    spec = json.loads(argv[1])
    cfg = TelemetryConfig.model_validate(spec["config"])
    process = spec["process"]
    _demote(cfg.worker_cpus)
    ctrl, result = spec["ctrl_fd"], spec["result_fd"]
    mm = mmap.mmap(spec["ring_fd"], spec["ring_bytes"])
    os.close(spec["ring_fd"])
    ring = RingReader(mm)
    try:
        sink = RerunSink(cfg.application_id, cfg.recording_id, process=process)
        bp = spec.get("blueprint")
        blueprint = None
        if bp:
            try:
                if "spec" in bp:
                    from hil_core.blueprint import blueprint_from_spec

                    blueprint = blueprint_from_spec(bp["spec"])
                else:
                    blueprint = pickle.loads(bytes.fromhex(bp["pickle"]))
            except Exception as exc:  # a layout problem must not cost the run
                log_.warning("telemetry %s: no blueprint: %s", process, exc)
        if cfg.sink == "save":
            sink.open_save(str(cfg.path_for(process)), blueprint, footer=cfg.rrd_footer)
        else:
            sink.open_connect(cfg.url, blueprint)
    except Exception as exc:
        log_.error("telemetry %s: cannot open sink %s: %s", process, cfg.sink, exc)
        _send(result, {"ready": False, "error": str(exc), "final": True, "stats": {"sink_errors": 1}}, True)
        return 1
    _send(result, {"ready": True, "pid": os.getpid()}, True)
    next_stats = time.monotonic() + STATS_PERIOD_S
    trace = MemoryTrace.from_env(process)
    trim = os.environ.get(TRIM_ENV, "1") != "0"
    parent = spec["parent_pid"]
    stop = False
    while not stop:
        ready, _, _ = select.select([ctrl], [], [], cfg.flush_period_s)
        if ready:
            try:
                data = os.read(ctrl, 64)
            except OSError:
                data = b""
            stop = not data or b"c" in data  # close() asked, or EOF: the daemon is gone
        if os.getppid() != parent:
            stop = True
        tail = ring.tail
        n = ring.drain(sink)
        if trim and ring.tail != tail:
            release_free_memory()
        if trace is not None:
            trace.drained(n, ring.tail - tail)
            trace.maybe_write()
        if time.monotonic() >= next_stats:
            next_stats = time.monotonic() + STATS_PERIOD_S
            _send(result, {"stats": sink.counters()}, False)
    ring.drain(sink)
    sink.close(cfg.close_timeout_s)
    _send(result, {"stats": sink.counters(), "final": True}, True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
