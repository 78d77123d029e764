"""Real-time process setup for the control-loop thread: SCHED_FIFO, mlockall, CPU affinity, timer slack, GC.

`apply_rt(cfg)` tries every requested item and reports each one, obtained or missing with the reason;
nothing fails silently. In strict mode a missing item raises `RtError` so a daemon refuses to start
without the guarantees it was configured for.

Call it from the thread that runs the control loop: on Linux the scheduling policy, the CPU affinity and
the timer slack are per thread (pid 0 = calling thread), and threads created afterwards inherit them. So
start helper threads that must not run at real-time priority (telemetry batching, ...) before calling
`apply_rt`, or give them their own policy.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import struct
from dataclasses import dataclass, field
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

log = logging.getLogger("hil_core.rt")

# <sys/mman.h> and <linux/prctl.h> values (identical on every Linux architecture we target)
MCL_CURRENT = 1
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30


class RtConfig(BaseModel):
    """Real-time setup of the control-loop thread (section `rt` of a daemon config)."""

    model_config = ConfigDict(extra="forbid")

    sched_fifo: bool = Field(
        True, description="run the loop thread under SCHED_FIFO (needs root, CAP_SYS_NICE or RLIMIT_RTPRIO)"
    )
    priority: int = Field(80, ge=1, le=99, description="SCHED_FIFO priority, 1..99 (dimensionless)")
    mlockall: bool = Field(True, description="lock current and future pages in RAM (no page faults in loop)")
    cpu_affinity: list[int] | None = Field(
        None, description="CPU ids the loop thread may run on; null = leave as inherited"
    )
    timer_slack_ns: int | None = Field(
        1, ge=1, le=100_000_000, description="timer slack of the loop thread in ns (kernel default 50_000); "
        "null = leave as is"
    )
    gc_freeze: bool = Field(True, description="collect, freeze and disable the cyclic garbage collector")
    cpu_dma_latency_us: int | None = Field(
        None, ge=0, le=1_000_000,
        description="PM QoS request held for the process's life (/dev/cpu_dma_latency, root): CPUs use no idle "
        "state with a longer exit latency, us; 0 = idle CPUs poll instead of halting (a VM's vCPUs then never "
        "exit to the hypervisor to idle: faster wake-ups, 100 % CPU); null = leave as is",
    )
    stream_writer: Literal["thread", "process"] = Field(
        "process",
        description="who formats the streamed time series (hil_core/stream.py): 'process', a child process "
        "(the daemon's writer thread only copies the rows to it; no formatting holds the daemon's GIL), or "
        "'thread', the writer thread itself (~20 us of GIL a row); the same bytes in the files",
    )
    strict: bool = Field(False, description="raise RtError unless every requested item was obtained")


@dataclass(slots=True)
class RtItem:
    name: str  # "SCHED_FIFO", "mlockall", "affinity", "slack", "gc", "cpu_dma_latency"
    detail: str  # what was asked, e.g. "80", "[1]", "1ns"
    reason: str = ""  # why it is missing (empty when obtained)


@dataclass(slots=True)
class RtReport:
    obtained: list[RtItem] = field(default_factory=list)
    missing: list[RtItem] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)  # items the config did not request

    @property
    def ok(self) -> bool:
        return not self.missing

    def line(self) -> str:
        """One line, e.g. 'rt: SCHED_FIFO 80 ok, mlockall ok, affinity [1] ok, slack 1ns ok, gc frozen'."""
        parts: list[str] = []
        for it in self.obtained:
            if it.name == "gc":
                parts.append("gc frozen")
            else:
                parts.append(f"{it.name} {it.detail} ok" if it.detail else f"{it.name} ok")
        for it in self.missing:
            what = f"{it.name} {it.detail}" if it.detail else it.name
            parts.append(f"{what} MISSING ({it.reason})")
        not_requested = {"SCHED_FIFO": "SCHED_OTHER", "mlockall": "mlockall off",
                         "affinity": "affinity inherited", "slack": "slack unchanged", "gc": "gc on",
                         "cpu_dma_latency": "idle states unchanged"}
        parts.extend(not_requested[name] for name in self.skipped)
        return "rt: " + (", ".join(parts) if parts else "nothing requested")

    def as_dict(self) -> dict:
        return {
            "obtained": [{"name": i.name, "detail": i.detail} for i in self.obtained],
            "missing": [{"name": i.name, "detail": i.detail, "reason": i.reason} for i in self.missing],
            "skipped": list(self.skipped),
        }


class RtError(RuntimeError):
    """Strict mode: some requested real-time item could not be obtained."""

    def __init__(self, report: RtReport):
        self.report = report
        names = ", ".join(f"{i.name} ({i.reason})" for i in report.missing)
        super().__init__(f"real-time setup incomplete, missing: {names}")


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)


def _errno_reason() -> str:
    err = ctypes.get_errno()
    return f"errno {err}: {os.strerror(err)}"


def _exc_reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def _try_fifo(priority: int) -> str | None:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return _exc_reason(exc)
    # read back: trust the kernel, not the absence of an exception
    if os.sched_getscheduler(0) != os.SCHED_FIFO:
        return "policy is not SCHED_FIFO after setting it"
    got = os.sched_getparam(0).sched_priority
    if got != priority:
        return f"priority reads back as {got}"
    return None


def _try_mlockall() -> str | None:
    try:
        libc = _libc()
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            return _errno_reason()
    except (OSError, AttributeError) as exc:
        return _exc_reason(exc)
    return None


def _try_affinity(cpus: list[int]) -> str | None:
    try:
        os.sched_setaffinity(0, cpus)
        got = os.sched_getaffinity(0)
    except (OSError, ValueError, AttributeError) as exc:
        return _exc_reason(exc)
    if got != set(cpus):
        return f"affinity reads back as {sorted(got)}"
    return None


def _try_timer_slack(slack_ns: int) -> str | None:
    try:
        libc = _libc()
        libc.prctl.restype = ctypes.c_int
        if libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), ctypes.c_ulong(0), ctypes.c_ulong(0),
                      ctypes.c_ulong(0)) != 0:
            return _errno_reason()
        got = libc.prctl(PR_GET_TIMERSLACK, ctypes.c_ulong(0), ctypes.c_ulong(0), ctypes.c_ulong(0),
                         ctypes.c_ulong(0))
    except (OSError, AttributeError) as exc:
        return _exc_reason(exc)
    # Newer kernels (>= 6.7) give SCHED_FIFO/RR threads zero slack and ignore the request: less slack than
    # asked is at least as good, so only more slack counts as missing.
    if got < 0 or got > slack_ns:
        return f"timer slack reads back as {got} ns"
    return None


def _try_gc_freeze() -> str | None:
    try:
        gc.collect()  # free what is garbage now, so it is not frozen for the life of the process
        gc.freeze()
        gc.disable()
    except Exception as exc:  # noqa: BLE001 - gc is never expected to fail; still report, not crash
        return _exc_reason(exc)
    if gc.isenabled():
        return "gc still enabled"
    return None


DMA_LATENCY_PATH = "/dev/cpu_dma_latency"
_PM_QOS_HOLD: list = []  # the open request: the kernel drops it when the file is closed (at exit at the latest)


def _try_dma_latency(us: int) -> str | None:
    """Hold a PM QoS CPU latency request of `us` microseconds (what cyclictest does by default)."""
    try:
        f = open(DMA_LATENCY_PATH, "wb", buffering=0)  # noqa: SIM115 (held open on purpose)
        f.write(struct.pack("<i", us))
    except OSError as exc:
        return _exc_reason(exc)
    for old in _PM_QOS_HOLD:  # a second apply_rt replaces the request
        old.close()
    _PM_QOS_HOLD[:] = [f]
    return None


def apply_rt(cfg: RtConfig) -> RtReport:
    """Apply each requested item to the calling thread/process; return what was obtained and what not.

    Raises RtError when cfg.strict and anything requested is missing. Logs the report line (INFO when
    complete, WARNING otherwise).
    """
    report = RtReport()

    def attempt(name: str, detail: str, requested: bool, fn, *args) -> None:
        if not requested:
            report.skipped.append(name)
            return
        reason = fn(*args)
        (report.missing if reason else report.obtained).append(RtItem(name, detail, reason or ""))

    # mlockall first: the later steps then run with memory already locked
    attempt("mlockall", "", cfg.mlockall, _try_mlockall)
    attempt("SCHED_FIFO", str(cfg.priority), cfg.sched_fifo, _try_fifo, cfg.priority)
    attempt("affinity", str(cfg.cpu_affinity), cfg.cpu_affinity is not None, _try_affinity, cfg.cpu_affinity)
    attempt("slack", f"{cfg.timer_slack_ns}ns", cfg.timer_slack_ns is not None, _try_timer_slack,
            cfg.timer_slack_ns)
    attempt("gc", "", cfg.gc_freeze, _try_gc_freeze)
    attempt("cpu_dma_latency", f"{cfg.cpu_dma_latency_us}us", cfg.cpu_dma_latency_us is not None,
            _try_dma_latency, cfg.cpu_dma_latency_us)

    # keep the line in the natural reading order regardless of the order applied
    order = {"SCHED_FIFO": 0, "mlockall": 1, "affinity": 2, "slack": 3, "gc": 4, "cpu_dma_latency": 5}
    report.obtained.sort(key=lambda i: order[i.name])
    report.missing.sort(key=lambda i: order[i.name])
    report.skipped.sort(key=lambda n: order[n])

    (log.info if report.ok else log.warning)("%s", report.line())
    if cfg.strict and not report.ok:
        raise RtError(report)
    return report
