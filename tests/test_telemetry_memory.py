"""The telemetry process's memory: its allocator settings, the trim, and the opt-in diagnostic."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

from hil_core.telemetry import Telemetry, TelemetryConfig
from hil_core.telemetry.memtrace import ENV, ENV_PERIOD, ENV_TOP, malloc_info
from hil_core.telemetry.producer import SENDER_ALLOCATOR_ENV
from hil_core.telemetry.rrd import read_rrd_scalars

ROOT = Path(__file__).resolve().parents[1]


def _environ(pid: int) -> dict[str, str]:
    raw = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return dict(item.decode().split("=", 1) for item in raw if b"=" in item)


def test_sender_gets_the_allocator_settings_and_a_callers_value_wins(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("MIMALLOC_PURGE_DELAY", "7")
    monkeypatch.delenv("ARROW_DEFAULT_MEMORY_POOL", raising=False)
    cfg = TelemetryConfig(sink="save", path=str(tmp_path / "env_{process}.rrd"), recording_id="env",
                          rrd_footer=False)
    with Telemetry(cfg, "plant") as tel:
        assert tel.wait_ready(60)
        env = _environ(tel.sender_pid)
    assert env["MIMALLOC_PURGE_DELAY"] == "7"  # the caller's
    assert env["ARROW_DEFAULT_MEMORY_POOL"] == SENDER_ALLOCATOR_ENV["ARROW_DEFAULT_MEMORY_POOL"]


def test_malloc_trim_hands_freed_heap_pages_back() -> None:
    """40 MB in 64 KiB blocks (below glibc's mmap threshold, so inside the heap), all freed but the last
    (the top of the heap stays in use, so free() cannot shrink it): RSS stays up until malloc_trim."""
    code = textwrap.dedent("""
        import json
        from hil_core.telemetry.memtrace import proc_status_kb, release_free_memory
        blocks = [bytearray(64 * 1024) for _ in range(640)]
        keep = blocks[-1]
        before = proc_status_kb()["RssAnon"]
        del blocks
        freed = proc_status_kb()["RssAnon"]
        released = release_free_memory()
        trimmed = proc_status_kb()["RssAnon"]
        print(json.dumps([before, freed, trimmed, released, len(keep)]))
    """)
    env = dict(os.environ, PYTHONPATH=str(ROOT), MALLOC_ARENA_MAX="1")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True,
                         timeout=60)
    before, freed, trimmed, released, _ = json.loads(out.stdout)
    assert freed > before - 8 * 1024, "free() alone gave the pages back: nothing to test"
    assert released
    assert trimmed < freed - 30 * 1024, (before, freed, trimmed)


def test_memory_trace_writes_rss_heap_and_allocator_lines(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv(ENV, str(tmp_path / "mem_{process}.jsonl"))
    monkeypatch.setenv(ENV_PERIOD, "0.2")
    monkeypatch.setenv(ENV_TOP, "5")
    cfg = TelemetryConfig(sink="save", path=str(tmp_path / "mt_{process}.rrd"), recording_id="mt",
                          rrd_footer=False, flush_period_s=0.02)
    n = 3000
    with Telemetry(cfg, "plant") as tel:
        assert tel.wait_ready(60)
        for k in range(n):
            tel.log("plant", k * 1e-3, {"force/Fn": float(k)})
            if k % 500 == 0:
                time.sleep(0.3)
    lines = [json.loads(x) for x in (tmp_path / "mem_plant.jsonl").read_text().splitlines()]
    assert len(lines) >= 3
    for line in lines:
        assert line["vmrss_kb"] >= line["rssanon_kb"] > 0
        assert 0 < line["python_heap_kb"] < line["rssanon_kb"]
        assert line["native_anon_kb"] == line["rssanon_kb"] - line["python_heap_kb"] - line["tracemalloc_self_kb"]
        assert line["pyarrow_pool"] is None or line["pyarrow_pool"]["backend"] == "system"
        assert line["anon_regions"] and all(r["anon_kb"] <= r["size_kb"] for r in line["anon_regions"])
    if malloc_info() is not None:
        assert all(line["malloc"]["in_use_kb"] > 0 for line in lines)
    assert "top_since_first" in lines[-1] and len(lines[-1]["top_since_first"]) <= 5
    assert sum(line["drains"]["count"] for line in lines) >= 1
    assert max(line["drains"]["max_records"] for line in lines) > 1
    # the recording is the same with the diagnostic on
    t, v = read_rrd_scalars(tmp_path / "mt_plant.rrd")["plant/force/Fn"]
    assert len(t) == n and v[-1] == n - 1
