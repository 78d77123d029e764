"""Streamed outputs: the time series of a live run appended to its CSV file while the run goes on, so a
`kill -9` at any moment loses at most the last `period_s` (0.25 s) of rows.

The loop thread never writes a file. It fills the rows of a preallocated table (numpy, one row per cycle)
and then publishes the new row count (`n_rows`), as the records classes always did. A writer thread
(`TableStream`) wakes every period_s, copies the rows from the last one it wrote up to the published count
(minus `hold_back` rows that the loop may still change, e.g. a round trip filled in when a cycle closes),
formats them as CSV and appends them with os.write (or has a child process do it, below). That is the whole
hand-off: one producer that only moves a count forward, one consumer that only reads behind it; no lock, no
queue, nothing the loop waits on.

What the writer costs the loop: with rt.stream_writer: process (the default) almost nothing of the GIL. The
thread copies the new rows (one short C call) and writes them as float64 bytes to a child process
(hil_core/stream_writer.py, SCHED_OTHER), which formats them and appends them to the file; the jobs' whole files
(write_csv) go the same way. A kill -9 of the daemon closes the pipe: the child writes what it has and exits; a
SIGKILL of the whole process group (systemd's final kill of a unit) loses the rows still in the pipe too, at most
the last flush's. Formatting in the thread cost ~20 us of GIL a row: at 2 kHz each flush was a burst of
10-50 ms in which the loop waited for the GIL after each of its sleeps and receives, and most of the live pair's lost
cycles fell in those bursts (docs/plant.md, "The tail at 2 kHz"). With rt.stream_writer: thread, or where the child
cannot start or dies, the thread formats, and shares the GIL: it formats at most BATCH_ROWS rows between two writes
(tens of microseconds of Python, interruptible), copies big lists in slices of COPY_CHUNK items (no single
C call holds the GIL for long), and the stream lowers the interpreter's switch interval to
hil_core.telemetry.GIL_SWITCH_INTERVAL_S (0.2 ms) so a loop thread waiting for the GIL gets it back
within that. The thread runs on the CPUs the loop does not pin, and below the loop (it is started after
apply_rt and would otherwise inherit the loop's priority and CPU): at SCHED_FIFO priority 1 under a
real-time loop, so no normal process preempts it while it holds the GIL.

File format: exactly what np.savetxt writes at the end of a clean run (same header line, same number
formats), appended in whole lines; os.write of a block can be cut short at a page boundary by kill -9,
so a reader drops a last line without its newline (read_streamed_csv). At a clean end the records write
the complete file again, atomically (tmp + rename), from memory: the streamed file is then replaced by
the same rows with every late value filled in. Data goes to the page cache at each write; it survives
the process (kill -9, a crash), not a power cut (no fsync: the loop's host is not a logger of record).
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

# imported here, not in the writer thread: a first import there held the GIL ~1 ms in the loop's run
from hil_core.stream_writer import APPEND, HEADER, WHOLE

log = logging.getLogger("hil_core.stream")

PERIOD_S = 0.25  # the writer's wake-up period: at most this much of the run is lost to a kill -9
BATCH_ROWS = 32  # rows formatted between two writes (bounded GIL hold, ~0.2 ms)
COPY_CHUNK = 2048  # items per slice when a big Python list is copied (each slice one short C call)
GIL_SWITCH_INTERVAL_S = 0.0002  # as hil_core.telemetry (not imported: keeps this module light)
WRITER_STACK_BYTES = 1 << 20  # the writer's stack (formatting and os.write: shallow)


def csv_line_format(formats: Sequence[str]) -> str:
    """The per-row format np.savetxt uses for these column formats (delimiter ',')."""
    return ",".join(formats) + "\n"


def copy_list(values: list) -> np.ndarray:
    """np.array(values) in slices: a list the loop thread mutates is copied without one long GIL hold
    (a slice may be a cycle newer than the one before it: fine for a profile snapshot)."""
    n = len(values)
    out = np.empty(n)
    for i in range(0, n, COPY_CHUNK):
        out[i:i + COPY_CHUNK] = values[i:i + COPY_CHUNK]
    return out


def write_csv_atomic(path: Path, columns: Sequence[str], formats: Sequence[str], rows: np.ndarray) -> None:
    """A whole CSV through a temporary file (a reader never sees half of it), in batches (the GIL)."""
    tmp = path.with_name(path.name + ".tmp")
    fmt = csv_line_format(formats)
    with open(tmp, "w") as f:
        f.write(",".join(columns) + "\n")
        for i in range(0, len(rows), BATCH_ROWS * 8):
            f.write("".join(fmt % tuple(r) for r in rows[i:i + BATCH_ROWS * 8].tolist()))
    os.replace(tmp, path)


WRITER_FIFO_PRIORITY = 1  # under a real-time loop: the lowest SCHED_FIFO priority


def _leave_real_time() -> None:
    """This thread on every CPU the process may use except a single pinned one, and under a SCHED_FIFO
    process at SCHED_FIFO priority 1: below the loop and the transport's threads, above every normal process.
    At SCHED_OTHER a loaded host preempted it while it held the GIL, and the loop then waited for the GIL
    until the writer next got a CPU (milliseconds; the switch interval only reaches a running thread)."""
    try:
        if os.sched_getscheduler(0) == os.SCHED_FIFO:
            if os.sched_getparam(0).sched_priority != WRITER_FIFO_PRIORITY:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(WRITER_FIFO_PRIORITY))
        elif os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        cpus = os.sched_getaffinity(0)
        allowed = set(range(os.cpu_count() or 1))
        if len(cpus) == 1 and len(allowed) > 1:  # inherited the loop's pinning
            os.sched_setaffinity(0, allowed - cpus)
    except (OSError, AttributeError) as e:
        log.debug("writer thread scheduling unchanged: %s", e)


WRITERS = ("thread", "process")
WRITER_SCRIPT = Path(__file__).with_name("stream_writer.py")
CHILD_EXIT_WAIT_S = 10.0  # at stop(): the formatter's last rows written


class _Formatter:
    """rt.stream_writer: process. The child (hil_core/stream_writer.py) that formats and writes; the writer thread
    sends it the rows as float64 bytes: one copy and a pipe write, the GIL released during the write (and while
    the pipe is full), so no Python formatting runs in the daemon."""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-I", "-S", str(WRITER_SCRIPT)], stdin=subprocess.PIPE,
                                     stdout=subprocess.DEVNULL, close_fds=True, bufsize=0)
        self.fd = self.proc.stdin.fileno()

    def send(self, kind: int, path: Path, first: str, fmt: str, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=np.float64)
        nrows, ncols = rows.shape if rows.ndim == 2 else (0, 0)
        p, f, r = str(path).encode(), first.encode(), fmt.encode()
        data = HEADER.pack(kind, ncols, nrows, len(p), len(f), len(r)) + p + f + r
        view = memoryview(data + rows.tobytes())
        while view:
            view = view[os.write(self.fd, view):]

    def close(self) -> str | None:
        """Input closed, the child waited for: None, or what went wrong."""
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        try:
            rc = self.proc.wait(CHILD_EXIT_WAIT_S)
        except Exception as e:  # noqa: BLE001 - a hung formatter is killed, the daemon goes on
            self.proc.kill()
            return f"formatter did not exit: {e}"
        return None if rc == 0 else f"formatter exited with {rc}"


class TableStream:
    """Appends the rows of `source` (an object with `rows`: 2-D array and `n_rows`: int, the producer's
    published count) to `path` from a writer thread. `jobs`: more callables the thread runs after each
    flush, job(final) (e.g. a profile snapshot; final: the stream is stopping), each guarded: a failing job is
    logged once and dropped. A job writes a whole file with `write_csv` (the writer's way, below).

    writer (rt.stream_writer): "thread" formats the rows in the writer thread (Python, holding the GIL ~20 us a
    row); "process" has a child process format and write them (hil_core/stream_writer.py: the thread only copies
    the rows and writes them to a pipe), the same bytes in the files. Where the child cannot start, or dies,
    the thread formats from there on (logged)."""

    def __init__(self, path: Path, columns: Sequence[str], formats: Sequence[str], source, hold_back: int = 0,
                 period_s: float = PERIOD_S, jobs: Sequence[Callable[[bool], None]] = (), writer: str = "thread"):
        if writer not in WRITERS:
            raise ValueError(f"writer must be one of {WRITERS}, got {writer!r}")
        self.writer = writer
        self._formatter: _Formatter | None = None
        self.path = Path(path)
        self.columns = tuple(columns)
        self.fmt = csv_line_format(formats)
        self.source = source
        self.hold_back = max(0, int(hold_back))
        self.period_s = period_s
        self.jobs = list(jobs)
        self.written = 0  # rows appended so far
        self.flushes = 0
        self.error: str | None = None
        self._stop = threading.Event()
        self._fd: int | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> TableStream:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)
        os.write(self._fd, (",".join(self.columns) + "\n").encode())
        if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        # a small stack: under mlockall(MCL_FUTURE) a thread's whole stack (8 MiB by default) is locked in RAM
        old = threading.stack_size(WRITER_STACK_BYTES)
        try:
            self._thread = threading.Thread(target=self._run, name=f"stream {self.path.name}", daemon=True)
            self._thread.start()
        finally:
            threading.stack_size(old)
        return self

    def _run(self) -> None:
        _leave_real_time()
        if self.writer == "process":  # started from this thread: the child starts at its policy, not the loop's
            try:
                self._formatter = _Formatter()
            except OSError as e:
                log.warning("%s: the formatter process did not start (%s); formatting in the writer thread",
                            self.path.name, e)
        while not self._stop.wait(self.period_s):
            self._flush(final=False)
            self._run_jobs(final=False)
        self._flush(final=True)
        self._run_jobs(final=True)
        if self._formatter is not None:
            err = self._formatter.close()
            self._formatter = None
            if err is not None:
                log.warning("%s: %s", self.path.name, err)

    def _to_formatter(self, kind: int, path: Path, first: str, fmt: str, rows) -> bool:
        """rows to the child; False where there is none (or it just died: formatted here from now on)."""
        if self._formatter is None:
            return False
        try:
            self._formatter.send(kind, path, first, fmt, rows)
            return True
        except OSError as e:
            log.warning("%s: the formatter process failed (%s); formatting in the writer thread", self.path.name, e)
            self._formatter.proc.poll()  # reaped if it is gone
            self._formatter = None
            return False

    def write_csv(self, path: Path, columns: Sequence[str], formats: Sequence[str], rows: np.ndarray) -> None:
        """A whole CSV, atomically (write_csv_atomic), by this stream's writer (for the jobs: in the thread)."""
        if not self._to_formatter(WHOLE, Path(path), ",".join(columns) + "\n", csv_line_format(formats), rows):
            write_csv_atomic(Path(path), columns, formats, rows)

    def _run_jobs(self, final: bool) -> None:
        for job in list(self.jobs):
            try:
                job(final)
            except Exception as e:  # a snapshot must never stop the stream, nor the run
                log.warning("%s: %s dropped: %s", self.path.name, getattr(job, "__name__", job), e)
                self.jobs.remove(job)

    def _flush(self, final: bool) -> None:
        if self.error is not None or self._fd is None:
            return
        src = self.source
        end = src.n_rows if final else src.n_rows - self.hold_back
        try:
            if self.written < end and self._formatter is not None:
                # one copy of the rows (a short C call) and a pipe write; the child formats and appends
                if self._to_formatter(APPEND, self.path, "", self.fmt, src.rows[self.written:end]):
                    self.written = end
            while self.written < end:
                stop = min(self.written + BATCH_ROWS, end)
                block = src.rows[self.written:stop].tolist()  # one short C call: a consistent copy
                os.write(self._fd, "".join(self.fmt % tuple(r) for r in block).encode())
                self.written = stop
            self.flushes += 1
        except OSError as e:  # a full disk: the run goes on, its file stops here (said in the log)
            self.error = str(e)
            log.error("%s: streaming stopped after %d rows: %s", self.path, self.written, e)

    def stop(self, timeout_s: float = 10.0) -> None:
        """The last rows appended (all of them, hold-back included), the thread joined, the file closed.
        Idempotent."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout_s)
            self._thread = None
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_streamed_csv(path: Path) -> tuple[tuple[str, ...], np.ndarray, bool]:
    """(columns, rows, torn) of a CSV that may have been cut off mid-write: the header line, then every
    complete line (a last line without its newline, or with the wrong field count, is dropped: torn)."""
    text = Path(path).read_text()
    lines = text.split("\n")
    torn = not text.endswith("\n")
    if torn:
        lines = lines[:-1]
    elif lines and lines[-1] == "":
        lines = lines[:-1]
    if not lines:
        raise ValueError(f"{path}: empty (no header line)")
    columns = tuple(lines[0].split(","))
    body = lines[1:]
    if body and body[-1].count(",") != len(columns) - 1:
        body, torn = body[:-1], True
    if not body:
        return columns, np.empty((0, len(columns))), torn
    rows = np.loadtxt(body, delimiter=",", ndmin=2)
    return columns, rows, torn
