"""Flight recorder: ring buffer of the last N loop cycles, dumped to CSV when something goes wrong.

Rows are numeric (float64), columns named at construction; the buffer is preallocated so `append` does
no allocation beyond numpy's row copy (~1 us). `dump(path, reason)` writes the last `window_s` seconds
(by the time column) in time order.

Format: CSV, chosen over .npz because a post-mortem should open in anything (a text editor, a
spreadsheet, pandas, numpy) without our code. The header is always 4 '#'-comment lines (title, reason,
dump time, row count) then one line of column names, so `numpy.genfromtxt(p, delimiter=",",
skip_header=4, names=True)` or `pandas.read_csv(p, comment="#")` read it. Values are written with 17
significant digits (float64 round-trips exactly). Dump from the loop thread after it stopped, or off the
hot path: writing 2000 rows takes tens of ms.
"""

from __future__ import annotations

import datetime as _dt
import os
from collections.abc import Sequence

import numpy as np


class FlightRecorder:
    def __init__(self, columns: Sequence[str], capacity_cycles: int = 4000, time_column: str | None = "t_s"):
        """`time_column` (seconds) selects the dump window; None dumps everything held."""
        if capacity_cycles < 1:
            raise ValueError("capacity_cycles must be >= 1")
        self.columns = tuple(columns)
        if len(set(self.columns)) != len(self.columns) or not self.columns:
            raise ValueError("columns must be non-empty and unique")
        for c in self.columns:
            if not c or "," in c or "\n" in c or c.startswith("#"):
                raise ValueError(f"column name {c!r} must be non-empty, without ',', newline or leading '#'")
        if time_column is not None and time_column not in self.columns:
            raise ValueError(f"time_column {time_column!r} is not one of the columns")
        self.capacity = int(capacity_cycles)
        self._time_idx = self.columns.index(time_column) if time_column is not None else None
        self._buf = np.zeros((self.capacity, len(self.columns)), dtype=np.float64)
        self._pos = 0  # next row to write
        self.appended = 0  # rows ever appended

    def __len__(self) -> int:
        return min(self.appended, self.capacity)

    def append(self, row: Sequence[float]) -> None:
        """Store one cycle's values, in column order (raises ValueError on a wrong length)."""
        self._buf[self._pos] = row
        self._pos = self._pos + 1 if self._pos + 1 < self.capacity else 0
        self.appended += 1

    def snapshot(self, window_s: float | None = None) -> np.ndarray:
        """Copy of the held rows, oldest first; restricted to the last window_s seconds if a time column."""
        n = len(self)
        if n < self.capacity:
            rows = self._buf[:n].copy()
        else:
            rows = np.concatenate((self._buf[self._pos:], self._buf[: self._pos]))
        if window_s is not None and self._time_idx is not None and n:
            t = rows[:, self._time_idx]
            rows = rows[t >= t[-1] - window_s]
        return rows

    def dump(self, path: str | os.PathLike, reason: str, window_s: float = 2.0) -> str:
        """Write the last window_s seconds as CSV with the reason in the header; return the path."""
        rows = self.snapshot(window_s)
        path = os.fspath(path)
        parent = os.path.dirname(path)
        if parent:
            os.makedirs(parent, exist_ok=True)
        reason_line = " ".join(str(reason).splitlines())
        header = "\n".join(
            [
                "# grind flight recorder",
                f"# reason: {reason_line}",
                f"# dumped_at_utc: {_dt.datetime.now(_dt.timezone.utc).isoformat()}",
                f"# rows: {len(rows)} (window_s {window_s}, capacity {self.capacity}, "
                f"appended {self.appended})",
                ",".join(self.columns),
            ]
        )
        tmp = path + ".tmp"
        np.savetxt(tmp, rows, delimiter=",", fmt="%.17g", header=header, comments="")
        os.replace(tmp, path)  # a reader never sees a half-written dump
        return path


def read_dump(path: str | os.PathLike) -> tuple[str, tuple[str, ...], np.ndarray]:
    """Read a dump back: (reason, columns, rows as float64 2-D array)."""
    reason = ""
    with open(path, encoding="utf-8") as f:
        lines = f.read().splitlines()
    i = 0
    while i < len(lines) and lines[i].startswith("#"):
        if lines[i].startswith("# reason: "):
            reason = lines[i][len("# reason: "):]
        i += 1
    columns = tuple(lines[i].split(","))
    body = [ln for ln in lines[i + 1:] if ln]
    data = np.array([[float(x) for x in ln.split(",")] for ln in body], dtype=np.float64)
    return reason, columns, data.reshape(len(body), len(columns))
