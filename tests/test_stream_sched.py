"""The stream's writer thread under a real-time loop: SCHED_FIFO priority 1 (below the loop, above every normal
process, so a loaded host does not preempt it while it holds the GIL the loop needs); under a normal process:
SCHED_OTHER, as before."""

import os
import subprocess
import sys

import pytest

CHILD = r"""
import os, sys, threading, time
import numpy as np
from hil_core.stream import TableStream, WRITER_FIFO_PRIORITY
if sys.argv[1] == "fifo":
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
class Src:
    rows = np.zeros((10, 2)); n_rows = 0
seen = []
def job(final):
    tid = threading.get_native_id()
    seen.append((os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority))
s = TableStream(sys.argv[2], ("a", "b"), ("%g", "%g"), Src(), period_s=0.01, jobs=[job]).start()
time.sleep(0.1)
s.stop()
main = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
print(seen[0][0], seen[0][1], main[0], main[1], WRITER_FIFO_PRIORITY)
"""


def run_child(mode, tmp_path):
    out = subprocess.run([sys.executable, "-c", CHILD, mode, str(tmp_path / "t.csv")], capture_output=True, text=True,
                         cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if out.returncode != 0 and "Operation not permitted" in out.stderr:
        pytest.skip("no SCHED_FIFO here")
    assert out.returncode == 0, out.stderr
    return [int(x) for x in out.stdout.split()]


def test_writer_thread_runs_at_fifo_1_under_a_real_time_process(tmp_path):
    policy, prio, main_policy, main_prio, expected = run_child("fifo", tmp_path)
    assert (policy, prio) == (os.SCHED_FIFO, expected) == (os.SCHED_FIFO, 1)
    assert (main_policy, main_prio) == (os.SCHED_FIFO, 60)  # the loop's own thread is left as it was


def test_writer_thread_stays_normal_under_a_normal_process(tmp_path):
    policy, prio, main_policy, _, _ = run_child("other", tmp_path)
    assert policy == main_policy == os.SCHED_OTHER and prio == 0
