"""The streamed outputs' formatter as a child process (hil_core.stream, rt.stream_writer: process): it turns the
rows the daemon's writer thread sends it into CSV text and writes the files, so that this work never holds the
daemon's GIL (in the writer thread it did, ~20 us a row: at 2 kHz bursts of 10-50 ms every flush in which the
loop thread waited for the GIL after each of its sleeps and receives; docs/plant.md, "The tail at 2 kHz").

Standard library only, run as a script (`python -I -S stream_writer.py`): nothing of the daemon's is imported.
It runs at SCHED_OTHER (the writer thread that starts it is at SCHED_FIFO 1 under a real-time daemon): it
holds no lock the loop waits on, so it may wait for a CPU like any normal process.

Messages on stdin, each: a header (struct HEADER: kind, ncols, nrows, then the byte lengths of the path, the
first line and the row format), the path, the first line, the row format (all UTF-8), then nrows x ncols
float64 (native order). kind APPEND: the rows appended to the file at path (the daemon made it and wrote its
header; opened once, O_APPEND; a first line, if any, written when it is first opened); kind WHOLE: the file at
path written whole through a temporary file and renamed (first line, then the rows). The text is byte for byte what
`fmt % tuple(row)` gives in the daemon (the same Python floats). End of input (the daemon's stop, or its death,
kill -9 included): a message cut short is dropped, the files are closed, the process exits. SIGINT and SIGTERM
are ignored (they reach it with the daemon's: a terminal's Ctrl-C, systemd's stop of the unit's cgroup); a SIGKILL of
the whole group (systemd's final kill) loses the rows still in the pipe, at most the last flush's.
"""

from __future__ import annotations

import os
import signal
import struct
import sys
from array import array

HEADER = struct.Struct("<6I")
APPEND, WHOLE = 1, 2
ROWS_PER_WRITE = 256  # rows formatted per os.write


def _read(fd: int, n: int) -> bytes | None:
    """Exactly n bytes, or None at the end of input (a message cut short included)."""
    chunks, got = [], 0
    while got < n:
        b = os.read(fd, min(n - got, 1 << 20))
        if not b:
            return None
        chunks.append(b)
        got += len(b)
    return b"".join(chunks)


def _lines(fmt: str, values: list, ncols: int, start: int, stop: int) -> bytes:
    return "".join(fmt % tuple(values[i * ncols:(i + 1) * ncols]) for i in range(start, stop)).encode()


def main() -> int:
    # the daemon's stop is this process's end of input: a Ctrl-C in the terminal or systemd's SIGTERM to the unit's
    # whole cgroup reaches this process too, and must not cut the rows still in the pipe short
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    fds: dict[str, int] = {}
    inp = sys.stdin.fileno()
    try:
        while True:
            head = _read(inp, HEADER.size)
            if head is None:
                return 0
            kind, ncols, nrows, n_path, n_first, n_fmt = HEADER.unpack(head)
            body = _read(inp, n_path + n_first + n_fmt + 8 * ncols * nrows)
            if body is None:
                return 0
            path = body[:n_path].decode()
            first = body[n_path:n_path + n_first]
            fmt = body[n_path + n_first:n_path + n_first + n_fmt].decode()
            values = array("d", body[n_path + n_first + n_fmt:]).tolist()
            if kind == APPEND:
                fd = fds.get(path)
                if fd is None:
                    fd = fds[path] = os.open(path, os.O_WRONLY | os.O_APPEND)  # the daemon made it, header in
                    if first:
                        os.write(fd, first)
                for i in range(0, nrows, ROWS_PER_WRITE):
                    os.write(fd, _lines(fmt, values, ncols, i, min(i + ROWS_PER_WRITE, nrows)))
            elif kind == WHOLE:
                tmp = path + ".tmp"
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                try:
                    os.write(fd, first)
                    for i in range(0, nrows, ROWS_PER_WRITE):
                        os.write(fd, _lines(fmt, values, ncols, i, min(i + ROWS_PER_WRITE, nrows)))
                finally:
                    os.close(fd)
                os.replace(tmp, path)
    finally:
        for fd in fds.values():
            os.close(fd)


if __name__ == "__main__":
    raise SystemExit(main())
