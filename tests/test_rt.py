"""hil_core.rt: every requested item is reported, failures are never silent, strict mode refuses."""

from __future__ import annotations

import ctypes
import errno
import json
import os
import struct
import subprocess
import sys

import pytest
from pydantic import ValidationError

from hil_core import rt
from hil_core.rt import RtConfig, RtError, apply_rt

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Only SCHED_FIFO requested: the in-process tests must not lock memory or freeze gc of the test runner.
ONLY_FIFO = dict(mlockall=False, cpu_affinity=None, timer_slack_ns=None, gc_freeze=False)


def test_config_ranges_and_extra_keys():
    assert RtConfig().priority == 80 and RtConfig().sched_fifo and not RtConfig().strict
    for bad in ({"priority": 0}, {"priority": 100}, {"timer_slack_ns": 0}, {"prio": 80}):
        with pytest.raises(ValidationError):
            RtConfig(**bad)


def test_injected_sched_failure_is_reported(monkeypatch):
    def refuse(*_args):
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    report = apply_rt(RtConfig(**ONLY_FIFO))
    assert not report.ok
    assert [i.name for i in report.missing] == ["SCHED_FIFO"]
    assert "PermissionError" in report.missing[0].reason
    assert report.obtained == []
    line = report.line()
    assert line.startswith("rt: SCHED_FIFO 80 MISSING (PermissionError")
    assert "mlockall off" in line and "gc on" in line


def test_strict_mode_raises_naming_the_missing_item(monkeypatch):
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: (_ for _ in ()).throw(PermissionError("no")))
    with pytest.raises(RtError) as exc_info:
        apply_rt(RtConfig(strict=True, **ONLY_FIFO))
    assert "SCHED_FIFO" in str(exc_info.value)
    assert exc_info.value.report.missing[0].name == "SCHED_FIFO"


def test_silent_non_application_is_caught_by_read_back(monkeypatch):
    # a setter that "succeeds" without effect must still be reported missing
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: None)
    monkeypatch.setattr(os, "sched_getscheduler", lambda pid: os.SCHED_OTHER)
    report = apply_rt(RtConfig(**ONLY_FIFO))
    assert report.missing[0].name == "SCHED_FIFO" and "not SCHED_FIFO" in report.missing[0].reason


class _FakeLibc:
    """Stands in for libc: mlockall fails with ENOMEM, the timer slack reads back unchanged."""

    def mlockall(self, flags):
        assert flags == rt.MCL_CURRENT | rt.MCL_FUTURE
        ctypes.set_errno(errno.ENOMEM)
        return -1

    class _Prctl:
        restype = None

        def __call__(self, option, *args):
            return 0 if option == rt.PR_SET_TIMERSLACK else 50_000

    prctl = _Prctl()


def test_libc_failures_are_reported_with_errno(monkeypatch):
    monkeypatch.setattr(rt, "_libc", lambda: _FakeLibc())
    cfg = RtConfig(sched_fifo=False, mlockall=True, cpu_affinity=None, timer_slack_ns=1, gc_freeze=False)
    report = apply_rt(cfg)
    reasons = {i.name: i.reason for i in report.missing}
    assert set(reasons) == {"mlockall", "slack"}
    assert os.strerror(errno.ENOMEM) in reasons["mlockall"]
    assert "50000" in reasons["slack"]
    assert "SCHED_OTHER" in report.line()


def test_impossible_affinity_is_missing_and_changes_nothing():
    before = os.sched_getaffinity(0)
    report = apply_rt(RtConfig(sched_fifo=False, mlockall=False, cpu_affinity=[4095], timer_slack_ns=None,
                               gc_freeze=False))
    assert os.sched_getaffinity(0) == before
    assert [i.name for i in report.missing] == ["affinity"]
    assert "affinity [4095] MISSING" in report.line()


def test_line_when_everything_obtained(monkeypatch):
    for name in ("_try_fifo", "_try_mlockall", "_try_affinity", "_try_timer_slack", "_try_gc_freeze",
                 "_try_dma_latency"):
        monkeypatch.setattr(rt, name, lambda *a: None)
    report = apply_rt(RtConfig(cpu_affinity=[1], strict=True))
    assert report.ok
    assert report.line() == ("rt: SCHED_FIFO 80 ok, mlockall ok, affinity [1] ok, slack 1ns ok, gc frozen, "
                             "idle states unchanged")
    report = apply_rt(RtConfig(cpu_affinity=[1], cpu_dma_latency_us=0, strict=True))
    assert report.line().endswith("gc frozen, cpu_dma_latency 0us ok")


_CHILD = r"""
import gc, json, os, sys
from hil_core.rt import RtConfig, apply_rt
report = apply_rt(RtConfig(priority=10, cpu_affinity=[0]))
status = dict(l.split(":", 1) for l in open("/proc/self/status").read().splitlines() if ":" in l)
print(json.dumps({
    "report": report.as_dict(), "line": report.line(),
    "policy": os.sched_getscheduler(0), "prio": os.sched_getparam(0).sched_priority,
    "affinity": sorted(os.sched_getaffinity(0)), "gc_enabled": gc.isenabled(),
    "slack_ns": int(open("/proc/self/timerslack_ns").read()),
    "vmlck_kb": int(status["VmLck"].split()[0]),
}))
"""


def test_real_application_in_a_child_process():
    # a child process, so the test runner itself never runs SCHED_FIFO with locked memory
    out = subprocess.run([sys.executable, "-c", _CHILD], cwd=REPO, capture_output=True, text=True, timeout=60,
                         check=True)
    r = json.loads(out.stdout)
    obtained = {i["name"] for i in r["report"]["obtained"]}
    missing = {i["name"] for i in r["report"]["missing"]}
    assert obtained | missing == {"SCHED_FIFO", "mlockall", "affinity", "slack", "gc"}
    # what the report claims must match what the kernel says
    assert ("SCHED_FIFO" in obtained) == (r["policy"] == os.SCHED_FIFO and r["prio"] == 10)
    assert ("affinity" in obtained) == (r["affinity"] == [0])
    assert ("slack" in obtained) == (r["slack_ns"] <= 1)  # RT threads get 0 on kernels >= 6.7
    assert ("mlockall" in obtained) == (r["vmlck_kb"] > 0)
    assert "gc" in obtained and not r["gc_enabled"]
    if os.geteuid() == 0:
        assert missing == set(), r["line"]


def test_cpu_dma_latency_request_is_written_held_and_replaced(monkeypatch, tmp_path):
    dev = tmp_path / "cpu_dma_latency"
    dev.write_bytes(b"")
    monkeypatch.setattr(rt, "DMA_LATENCY_PATH", str(dev))
    monkeypatch.setattr(rt, "_PM_QOS_HOLD", [])
    base = {"sched_fifo": False, "mlockall": False, "timer_slack_ns": None, "gc_freeze": False}
    r = rt.apply_rt(rt.RtConfig(**base, cpu_dma_latency_us=0))
    assert r.ok and "cpu_dma_latency 0us ok" in r.line()
    assert dev.read_bytes() == struct.pack("<i", 0)
    held = rt._PM_QOS_HOLD[0]
    assert not held.closed  # the request lasts as long as the file stays open
    rt.apply_rt(rt.RtConfig(**base, cpu_dma_latency_us=20))
    assert held.closed and len(rt._PM_QOS_HOLD) == 1  # replaced, not stacked
    # not requested: nothing opened, said so
    r = rt.apply_rt(rt.RtConfig(**base))
    assert "idle states unchanged" in r.line() and len(rt._PM_QOS_HOLD) == 1
    # not permitted (no such device, or not root): reported as missing, strict mode refuses
    monkeypatch.setattr(rt, "DMA_LATENCY_PATH", str(tmp_path / "absent" / "cpu_dma_latency"))
    r = rt.apply_rt(rt.RtConfig(**base, cpu_dma_latency_us=0))
    assert not r.ok and "cpu_dma_latency 0us MISSING" in r.line()
    with pytest.raises(rt.RtError, match="cpu_dma_latency"):
        rt.apply_rt(rt.RtConfig(**base, cpu_dma_latency_us=0, strict=True))
