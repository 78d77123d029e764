"""kill -9 of either live daemon at a random moment of a run: nothing but the last second is lost.

The pair runs as two processes over Zenoh on loopback (started as the systemd units start them). At a random
moment of the run one side gets SIGKILL. The other side stops safely and writes its outputs as always; the
killed side's streamed files (hil_core.stream) must be readable, cover the run to within 1 s of the kill
(measured against what the surviving side saw of it), hold exactly what the other side saw for the cycles
both recorded, and `grind report` must recompute its metrics from them. The same for a serving plant's
session (its own session-000N/ directory) in tests/test_plant_serve.py.

Case 3 time-scaled x10 to 100 Hz as in tests/test_plant_serve.py: what is tested is the streaming, not the
1 kHz deadlines, and a 1 kHz pair under the shared VM's load can trip before the kill. The moment is drawn
from a fresh seed printed in every assertion message.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import CONFIGS, ROOT, free_port
from test_live import Daemon
from test_plant_serve import SETS, wait_status

from controller import records as crec
from hil_core.stream import read_streamed_csv
from plant_emulator import records as prec

CONFIG = str(CONFIGS / "paper_case3_lump_1mm.yaml")
PASS_S = 6.0
Ts = 0.01
CONTACT_BY_S = 2.5  # the tool starts 3 mm before the part at 1.8 mm/s: in contact by then


def real_rate(sets: list[str], pass_s: float) -> list[str]:
    """The serving tests' time-scaled case 3 at its real rate (plant clock, not lockstep: the kill must fall
    inside a run, and "within 1 s" is plant time, which lockstep runs many times faster than the wall)."""
    drop = ("scenario.pass_duration_s", "transport.clock", "transport.lockstep_timeout_s")
    return [*(s for s in sets if not s.startswith(drop)), "transport.clock=plant", f"scenario.pass_duration_s={pass_s}"]


def run_sets() -> list[str]:
    return [*real_rate(SETS, PASS_S), "scenario.passes=1",
            f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]


def grind_report(run_dir) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "grind.cli", "report", str(run_dir), "--no-plots"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("victim", ["plant", "controller"])
def test_kill_9_at_a_random_moment_loses_at_most_the_last_second(tmp_path, victim):
    seed = random.randrange(1 << 30)
    kill_after_s = random.Random(seed).uniform(0.5, PASS_S - 1.5)
    why = f"seed {seed}: kill -9 of the {victim} {kill_after_s:.2f} s into the run"
    out = tmp_path / "run"
    sets = run_sets()
    plant = Daemon("plant", out, sets, CONFIG)
    ctrl = Daemon("controller", out, sets, CONFIG)
    try:
        assert plant.wait_notice("READY=1", 30.0), plant.text()
        wait_status(plant, "plant running: session 1", timeout_s=60.0)
        time.sleep(kill_after_s)
        victim_d, other = (plant, ctrl) if victim == "plant" else (ctrl, plant)
        assert victim_d.proc.poll() is None, why + victim_d.text()  # still running: the kill is mid-run
        victim_d.signal(signal.SIGKILL)
        assert victim_d.wait(10) == -signal.SIGKILL
        assert other.wait(40) in (3, 4), why + other.text()  # its safe stop: peer lost or a watchdog trip
    finally:
        plant.close(), ctrl.close()

    _, p_rows, _ = read_streamed_csv(out / prec.TIMESERIES_FILE)
    _, c_rows, _ = read_streamed_csv(out / crec.TIMESERIES_FILE)
    P = {c: p_rows[:, i] for i, c in enumerate(prec.TIMESERIES_COLUMNS)}
    C = {c: c_rows[:, i] for i, c in enumerate(crec.TIMESERIES_COLUMNS)}
    assert len(P["t"]) > 10 and len(C["t"]) > 10, why
    np.testing.assert_allclose(P["t"], np.arange(len(P["t"])) * Ts, atol=1e-6, err_msg=why)  # every cycle, once
    if victim == "plant":
        # the controller computed on states up to the kill: the plant's own file reaches within 1 s of them
        t_seen = C["t"].max()
        assert P["t"][-1] >= t_seen - 1.0, (why, P["t"][-1], t_seen)
        assert (out / crec.METRICS_FILE).exists() and not (out / prec.METRICS_FILE).exists()
    else:
        # the plant applied commands answering states up to cmd_state_seq's maximum; the controller's own file
        # holds its answers to within 1 s (100 states) of that
        applied = P["cmd_state_seq"][P["cmd_state_seq"] >= 0]
        assert C["state_seq"].max() >= applied.max() - 1.0 / Ts, (why, C["state_seq"].max(), applied.max())
        assert (out / prec.METRICS_FILE).exists() and not (out / crec.METRICS_FILE).exists()
    # for the cycles both recorded, the controller's rows hold the states the plant's rows say it sent
    common, ip, ic = np.intersect1d(np.round(P["t"] / Ts), np.round(C["t"] / Ts), return_indices=True)
    assert len(common) > 10, why
    for c in ("q1", "q2", "qd1", "qd2"):
        np.testing.assert_allclose(C[c][ic], P[c][ip], rtol=1e-7, atol=1e-12, err_msg=f"{why}: {c}")

    r = grind_report(out)
    assert r.returncode == 0, why + r.stdout + r.stderr
    killed_file = prec.METRICS_FILE if victim == "plant" else crec.METRICS_FILE
    assert f"{victim}: {killed_file} RECOMPUTED from the streamed files" in r.stdout, r.stdout
    other_side = "controller" if victim == "plant" else "plant"
    assert f"{other_side}: " in r.stdout and "ended cleanly" in r.stdout, r.stdout
    m = json.loads((out / killed_file).read_text())
    assert "did not end cleanly" in m["status"] and m["recomputed"]["by"] == "grind report"
    rows = len(p_rows) if victim == "plant" else len(c_rows)
    assert m["recomputed"]["rows"] == rows and m["timing"]["cycles"] == rows
    assert len(m["passes"]) == 1 and m["passes"][0]["position_error_max_mm"] is not None
    t_last = m["recomputed"]["t_last_s"]
    if t_last >= CONTACT_BY_S:  # the wheel reaches the part (s = 0 mm at 1.67 s) before this
        assert m["passes"][0]["fn_max_N"] > 1.0, (why, t_last)
