"""The telemetry process's memory: the allocator's trim, and an opt-in diagnostic of where its RSS goes.

`release_free_memory()`: glibc's malloc_trim(0), which hands the free pages inside every malloc arena back
to the kernel. The telemetry process allocates and frees a drain's worth of Arrow buffers at every drain,
from its own thread and the Rerun SDK's threads; a drain after a stall (a loaded host) is many times the
usual one, and glibc keeps the pages of that high-water mark mapped (RSS) after they are freed. Trimming
after each drain keeps RSS at what is in use. A no-op where the C library is not glibc.

The diagnostic, off unless asked for (docs/outputs.md, "The telemetry process's memory"):

    GRIND_TELEMETRY_TRACEMALLOC=/tmp/mem_{process}.jsonl      # '{process}' -> plant / controller
    GRIND_TELEMETRY_TRACEMALLOC_PERIOD_S=30                    # a line every 30 s (default)
    GRIND_TELEMETRY_TRACEMALLOC_TOP=10                         # tracemalloc top-N diffs; 0: no tracemalloc

Each JSON line: seconds since start; RSS split into anonymous and file-backed pages; the Python heap
(tracemalloc's traced bytes, and what tracemalloc itself uses); glibc's arena figures (mallinfo2: bytes
in use, bytes free but kept); pyarrow's memory pool; the mappings holding the most anonymous memory (a
mimalloc arena is a 1 GiB reservation); the drains since the last line (count, largest in records and
bytes); and the top-N source lines whose Python allocations grew since the first line and the previous
one. What RSS holds beyond the Python heap is native: the Rerun SDK (Rust, its own bundled mimalloc),
Arrow buffers, the allocators' kept pages.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import json
import os
import sys
import time
import tracemalloc

ENV = "GRIND_TELEMETRY_TRACEMALLOC"
ENV_PERIOD = "GRIND_TELEMETRY_TRACEMALLOC_PERIOD_S"
ENV_TOP = "GRIND_TELEMETRY_TRACEMALLOC_TOP"


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


def _libc():
    try:
        lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        lib.malloc_trim.argtypes = [ctypes.c_size_t]
        lib.malloc_trim.restype = ctypes.c_int
        lib.mallinfo2.restype = _Mallinfo2
        return lib
    except (OSError, AttributeError):
        return None


_LIBC = _libc()


def release_free_memory() -> bool:
    """malloc_trim(0): the free pages of every arena back to the kernel; True if anything was released."""
    return bool(_LIBC.malloc_trim(0)) if _LIBC is not None else False


def malloc_info() -> dict | None:
    """glibc's arena figures in KiB: in use (small + mmapped blocks), free but kept, the main arena's size."""
    if _LIBC is None:
        return None
    m = _LIBC.mallinfo2()
    return {"in_use_kb": (m.uordblks + m.hblkhd) // 1024, "free_kept_kb": m.fordblks // 1024,
            "arena_kb": m.arena // 1024, "mmapped_kb": m.hblkhd // 1024}


def pyarrow_pool() -> dict | None:
    """pyarrow's default memory pool (the Arrow buffers of send_columns), if pyarrow is loaded."""
    pa = sys.modules.get("pyarrow")
    if pa is None:
        return None
    pool = pa.default_memory_pool()
    return {"backend": pool.backend_name, "allocated_kb": pool.bytes_allocated() // 1024,
            "max_kb": pool.max_memory() // 1024}


def anon_regions(top: int = 6) -> list[dict]:
    """The mappings holding the most anonymous memory (/proc/self/smaps): a malloc heap, a thread's stack,
    a mimalloc arena (a 1 GiB reservation: the Rerun SDK and pyarrow each bundle mimalloc)."""
    regions, cur = [], None
    try:
        with open("/proc/self/smaps") as f:
            for line in f:
                first = line.split(maxsplit=6)
                if "-" in first[0] and len(first) >= 5 and not first[0].endswith(":"):
                    lo, hi = (int(x, 16) for x in first[0].split("-"))
                    cur = {"start": first[0].split("-")[0], "size_kb": (hi - lo) // 1024,
                           "name": first[5].strip() if len(first) > 5 else ""}
                    regions.append(cur)
                elif first[0] == "Anonymous:" and cur is not None:
                    cur["anon_kb"] = int(first[1])
    except (OSError, ValueError, IndexError):
        return []
    regions = [r for r in regions if r.get("anon_kb", 0) > 0]
    return sorted(regions, key=lambda r: -r["anon_kb"])[:top]


def proc_status_kb(pid: int | str = "self") -> dict:
    out = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key = line.split(":", 1)[0]
                if key in ("VmRSS", "RssAnon", "RssFile", "VmHWM"):
                    out[key] = int(line.split()[1])
    except OSError:
        pass
    return out


class MemoryTrace:
    """Writes one JSON line every period_s (see the module's docstring); drained() is told every drain."""

    def __init__(self, path: str, period_s: float = 30.0, top: int = 10) -> None:
        self.path, self.period_s, self.top = path, period_s, top
        self.t0 = time.monotonic()
        self.next_t = self.t0
        self.first = self.prev = None
        self._reset_drains()
        with open(path, "w"):  # first: a path that cannot be written costs nothing further
            pass
        if top > 0:
            tracemalloc.start(1)

    @classmethod
    def from_env(cls, process: str) -> MemoryTrace | None:
        path = os.environ.get(ENV)
        if not path:
            return None
        path = path.replace("{process}", process) if "{process}" in path else f"{path}.{process}"
        try:
            return cls(path, float(os.environ.get(ENV_PERIOD, "30")), int(os.environ.get(ENV_TOP, "10")))
        except (OSError, ValueError):
            return None  # a diagnostic must not cost the run

    def _reset_drains(self) -> None:
        self.drains = self.max_records = self.max_bytes = 0

    def drained(self, records: int, nbytes: int) -> None:
        self.drains += 1
        self.max_records = max(self.max_records, records)
        self.max_bytes = max(self.max_bytes, nbytes)

    def maybe_write(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if now < self.next_t:
            return
        self.next_t = now + self.period_s
        line: dict = {"t_s": round(now - self.t0, 1), **{k.lower() + "_kb": v for k, v in proc_status_kb().items()},
                      "malloc": malloc_info(), "pyarrow_pool": pyarrow_pool(), "anon_regions": anon_regions(),
                      "drains": {"count": self.drains, "max_records": self.max_records, "max_bytes": self.max_bytes}}
        self._reset_drains()
        if self.top > 0:
            traced, peak = tracemalloc.get_traced_memory()
            line["python_heap_kb"] = traced // 1024
            line["python_heap_peak_kb"] = peak // 1024
            line["tracemalloc_self_kb"] = tracemalloc.get_tracemalloc_memory() // 1024
            if "rssanon_kb" in line:
                line["native_anon_kb"] = line["rssanon_kb"] - line["python_heap_kb"] - line["tracemalloc_self_kb"]
            snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)])
            if self.first is None:
                self.first = snap
            else:
                line["top_since_first"] = _top(snap.compare_to(self.first, "lineno"), self.top)
                line["top_since_last"] = _top(snap.compare_to(self.prev, "lineno"), self.top)
            self.prev = snap
            tracemalloc.reset_peak()
        try:
            with open(self.path, "a") as f:
                f.write(json.dumps(line) + "\n")
        except OSError:
            pass


def _top(stats, n: int) -> list[dict]:
    stats = sorted(stats, key=lambda s: -abs(s.size_diff))[:n]
    return [{"where": str(s.traceback[0]), "size_diff_kb": round(s.size_diff / 1024, 1),
             "size_kb": round(s.size / 1024, 1), "count_diff": s.count_diff} for s in stats]
