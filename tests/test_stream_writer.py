"""rt.stream_writer: process. The streamed time series formatted and written by a child process
(hil_core/stream_writer.py), so that no formatting holds the daemon's GIL: the same bytes as the writer thread's
own formatting, the child at SCHED_OTHER under a real-time process, gone when the daemon is killed, and the
writer thread formatting again where the child cannot run."""

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil_core import stream as hs
from hil_core.config import ConfigError
from hil_core.config_load import load_config
from hil_core.stream import TableStream
from plant_emulator.records import TIMESERIES_COLUMNS, TIMESERIES_FORMATS

REPO = Path(__file__).resolve().parents[1]


class Src:
    def __init__(self, n: int):
        rng = np.random.default_rng(7)
        self.rows = rng.normal(0.0, 300.0, (n, len(TIMESERIES_COLUMNS)))
        self.rows[:, 0] = np.arange(n) * 1e-3 + 1e-12  # t as the loop writes it (exactly, %r)
        self.rows[::7, 5] = np.nan  # a round trip not filled in
        self.n_rows = 0


def stream_rows(tmp: Path, writer: str, n: int = 2500) -> tuple[bytes, bytes, TableStream]:
    src = Src(n)
    whole = tmp / "whole.csv"
    s = TableStream(tmp / "ts.csv", TIMESERIES_COLUMNS, TIMESERIES_FORMATS, src, hold_back=3, period_s=0.02,
                    jobs=[lambda final: s.write_csv(whole, ("s_mm", "h_mm"), ("%.6g", "%.6g"), src.rows[:50, 1:3])],
                    writer=writer)
    s.start()  # after `s` is bound: the job's first run may come before a loaded host returns from start()
    for i in range(n):  # the producer: rows published while the writer flushes behind it
        src.n_rows = i + 1
        if i % 250 == 0:
            time.sleep(0.03)
    s.stop()
    return (tmp / "ts.csv").read_bytes(), whole.read_bytes(), s


def test_process_writer_writes_the_same_bytes_as_the_thread(tmp_path):
    (tmp_path / "t").mkdir()
    (tmp_path / "p").mkdir()
    ts_t, whole_t, st = stream_rows(tmp_path / "t", "thread")
    ts_p, whole_p, sp = stream_rows(tmp_path / "p", "process")
    assert sp.flushes > 3 and sp.written == st.written == 2500  # streamed in several flushes, not only at the end
    assert ts_p == ts_t
    assert whole_p == whole_t
    assert ts_p.count(b"\n") == 2501 and ts_p.startswith(",".join(TIMESERIES_COLUMNS).encode() + b"\n")
    assert not (tmp_path / "p" / "whole.csv.tmp").exists()


def test_process_writer_streams_while_the_run_goes_on(tmp_path):
    src = Src(1000)
    s = TableStream(tmp_path / "ts.csv", TIMESERIES_COLUMNS, TIMESERIES_FORMATS, src, period_s=0.02,
                    writer="process").start()
    try:
        src.n_rows = 400
        deadline = time.monotonic() + 5.0
        while (tmp_path / "ts.csv").read_bytes().count(b"\n") < 401 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert (tmp_path / "ts.csv").read_bytes().count(b"\n") == 401  # the header and the 400 rows, before stop()
    finally:
        s.stop()


def test_a_formatter_that_cannot_start_leaves_the_formatting_to_the_thread(tmp_path, monkeypatch, caplog):
    def no_child(self):
        raise OSError("no such interpreter")

    monkeypatch.setattr(hs._Formatter, "__init__", no_child)
    (tmp_path / "t").mkdir()
    (tmp_path / "p").mkdir()
    ts_t, whole_t, _ = stream_rows(tmp_path / "t", "thread", n=1500)
    with caplog.at_level(logging.WARNING, logger="hil_core.stream"):
        ts_p, whole_p, _ = stream_rows(tmp_path / "p", "process", n=1500)
    assert ts_p == ts_t and whole_p == whole_t  # every row, by the thread
    assert any("did not start" in r.getMessage() for r in caplog.records)


def test_a_formatter_that_dies_mid_run_hands_the_rest_to_the_thread(tmp_path, caplog):
    src = Src(3000)
    s = TableStream(tmp_path / "ts.csv", TIMESERIES_COLUMNS, TIMESERIES_FORMATS, src, period_s=0.02,
                    writer="process").start()
    with caplog.at_level(logging.WARNING, logger="hil_core.stream"):
        src.n_rows = 1000
        deadline = time.monotonic() + 5.0
        while (tmp_path / "ts.csv").read_bytes().count(b"\n") < 1001 and time.monotonic() < deadline:
            time.sleep(0.02)
        os.kill(s._formatter.proc.pid, signal.SIGKILL)
        s._formatter.proc.wait(5)
        for i in range(1000, 3000):
            src.n_rows = i + 1
            if i % 200 == 0:
                time.sleep(0.03)
        s.stop()  # does not hang on the dead child
    lines = (tmp_path / "ts.csv").read_bytes().split(b"\n")
    fmt = hs.csv_line_format(TIMESERIES_FORMATS)
    last = (fmt % tuple(src.rows[2999].tolist())).encode()
    assert lines[-2] + b"\n" == last  # the rows after the death were written, by the thread
    assert lines[1000] + b"\n" == (fmt % tuple(src.rows[999].tolist())).encode()  # and the child's before it
    assert any("formatter" in r.getMessage() for r in caplog.records)


CHILD_FIFO = r"""
import os, sys, time
import numpy as np
from hil_core.stream import TableStream
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
class Src:
    rows = np.zeros((10, 2)); n_rows = 0
s = TableStream(sys.argv[1], ("a", "b"), ("%g", "%g"), Src(), period_s=0.01, writer="process").start()
deadline = time.monotonic() + 5
while s._formatter is None and time.monotonic() < deadline:
    time.sleep(0.01)
time.sleep(0.2)
pid = s._formatter.proc.pid
print(pid, os.sched_getscheduler(pid), flush=True)
if sys.argv[2] == "kill":
    time.sleep(30)
s.stop()
"""


def test_the_formatter_runs_at_sched_other_under_a_real_time_process(tmp_path):
    out = subprocess.run([sys.executable, "-c", CHILD_FIFO, str(tmp_path / "t.csv"), "stop"], capture_output=True,
                         text=True, cwd=REPO, timeout=60)
    if out.returncode != 0 and "Operation not permitted" in out.stderr:
        pytest.skip("no SCHED_FIFO here")
    assert out.returncode == 0, out.stderr
    _, policy = (int(x) for x in out.stdout.split())
    assert policy == os.SCHED_OTHER


def test_the_formatter_exits_when_the_daemon_is_killed(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", CHILD_FIFO, str(tmp_path / "t.csv"), "kill"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        line = p.stdout.readline()
        if not line:
            err = p.stderr.read()
            if "Operation not permitted" in err:
                pytest.skip("no SCHED_FIFO here")
            raise AssertionError(err)
        pid = int(line.split()[0])
        os.kill(p.pid, signal.SIGKILL)
        p.wait(10)
        deadline = time.monotonic() + 5.0
        gone = False
        while time.monotonic() < deadline:
            try:
                with open(f"/proc/{pid}/stat") as f:
                    gone = f.read().split(") ")[1].startswith("Z")  # exited, not yet reaped (its parent is dead)
            except FileNotFoundError:
                gone = True
            if gone:
                break
            time.sleep(0.02)
        assert gone, "the formatter outlived the killed daemon"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()


def test_the_formatter_outlives_the_signals_that_stop_the_daemon(tmp_path):
    src = Src(1200)
    s = TableStream(tmp_path / "ts.csv", TIMESERIES_COLUMNS, TIMESERIES_FORMATS, src, period_s=0.02,
                    writer="process").start()
    try:
        deadline = time.monotonic() + 5.0
        while s._formatter is None and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)  # the child's interpreter up, its handlers set
        pid = s._formatter.proc.pid
        os.kill(pid, signal.SIGTERM)  # systemd's stop of the unit's cgroup, a terminal's Ctrl-C
        os.kill(pid, signal.SIGINT)
        src.n_rows = 1200
        time.sleep(0.1)
        assert s._formatter is not None and s._formatter.proc.poll() is None
    finally:
        s.stop()
    assert (tmp_path / "ts.csv").read_bytes().count(b"\n") == 1201


def test_the_key_is_validated(tmp_path):
    assert load_config(REPO / "configs" / "case3_1khz_tuned.yaml").rt.stream_writer == "process"
    assert load_config(REPO / "configs" / "case3_1khz_tuned.yaml", ["rt.stream_writer=thread"]).rt.stream_writer \
        == "thread"
    with pytest.raises(ConfigError) as e:
        load_config(REPO / "configs" / "case3_1khz_tuned.yaml", ["rt.stream_writer=fork"])
    assert "rt.stream_writer" in str(e.value)
