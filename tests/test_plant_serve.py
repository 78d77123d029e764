"""plant.serve without systemd: one plant process serves controller after controller, feeding its watchdog.

The plant runs as its systemd unit runs it (plant.serve=true, a NOTIFY_SOCKET and WATCHDOG_USEC), the
controllers as one-shot processes: a run to its end, then a controller killed mid-run. Each session's
outputs go to their own directory (session-0001/, ...), the plant's and its controller's; a plant or a
controller killed mid-session leaves that session's streamed files, from which `grind report` recomputes
its metrics, and the next session's files go beside them, not over them. Under a real
systemd the same is tested in tests/test_systemd_services.py (through tools/systemd_harness.sh).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

from conftest import CONFIGS, ROOT, free_port
from test_live import Daemon

from hil_core.stream import read_streamed_csv

# Case 3 time-scaled x10 to 100 Hz as in tests/test_vcan.py (the same discrete-time dynamics as at 1 kHz),
# 2 s runs at the real rate (SETS: what the records tests kill at a random wall-clock moment).
CONFIG = str(CONFIGS / "paper_case3_lump_1mm.yaml")
SETS = [
    "control.period_s=0.01", "plant.physics_rate_hz=1000", "plant.command_delay_cycles=2",
    "workpiece.feed_speed_mps=0.002", "grinding.wheel_speed_mps=3", "arm.link_masses_kg=[200, 200]",
    "arm.gravity_mps2=0.0981", "control.kp=100", "control.kv=10", "scenario.pass_duration_s=2.0",
    "plant.watchdog_s=0.3", "timing.consecutive_miss_limit_s=0.3", "safety.max_state_age_s=0.05",
]  # fmt: skip
# The serving test in lockstep (paced by command, no deadlines): what it tests is the serving, not the
# deadlines, and on the shared 2-vCPU VM a pair under other engineers' real-time load tripped within half a
# second. 60 s of plant time per session (6000 cycles, a few seconds of wall time here) leave room for the
# kill of session 2; its plant finds the controller gone after transport.lockstep_timeout_s = 1 s.
SERVE_PASS_S = 60.0
SERVE_SETS = [*(s for s in SETS if not s.startswith("scenario.pass_duration_s")),
              f"scenario.pass_duration_s={SERVE_PASS_S}", "transport.clock=lockstep",
              "transport.lockstep_timeout_s=1.0"]


def pump(d: Daemon, seconds: float) -> None:
    """Read d's notifications for that long."""
    end = time.monotonic() + seconds
    while True:
        d.poll_notify()
        if time.monotonic() >= end:
            return
        time.sleep(0.02)


def wait_status(d: Daemon, prefix: str, contains: str = "", timeout_s: float = 30.0) -> str:
    """The first STATUS= line from d starting with prefix and containing `contains` (read as they come:
    the receiver must keep reading, or the plant drops its STATUS= datagrams rather than block)."""
    deadline = time.monotonic() + timeout_s
    while True:
        for n in d.notices:
            if n.startswith("STATUS=" + prefix) and contains in n:
                return n
        assert time.monotonic() < deadline, (prefix, d.notices[-10:], d.text())
        assert d.proc.poll() is None, d.text()
        pump(d, 0.05)


def wait_exit(c: Daemon, plant: Daemon, timeout_s: float = 60.0) -> int:
    """Wait for c to exit while reading the plant's notifications."""
    deadline = time.monotonic() + timeout_s
    while not c.reap():
        assert time.monotonic() < deadline, c.text()
        pump(plant, 0.05)
    return c.exit_code


def test_a_serving_plant_rearms_for_each_controller(tmp_path, monkeypatch):
    out = tmp_path / "serve"
    sets = [*SERVE_SETS, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")  # systemd's WatchdogSec=1s: a ping every 0.5 s
    plant = Daemon("plant", out, [*sets, "plant.serve=true"], CONFIG)
    monkeypatch.delenv("WATCHDOG_USEC")
    controllers = []
    try:
        assert plant.wait_notice("READY=1", 30.0), plant.text()
        # waiting for a controller: the loop feeds the watchdog, STATUS= says it waits
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            pump(plant, 0.05)
        assert plant.notices.count("WATCHDOG=1") >= 3, plant.notices
        assert any(n.startswith("STATUS=plant waiting for a controller (session 1 next") for n in plant.notices)

        # session 1: a controller runs the scenario to its end (exit 0); the plant stays up
        c1 = Daemon("controller", tmp_path / "c1", sets, CONFIG)
        controllers.append(c1)
        assert wait_exit(c1, plant) == 0, c1.text() + plant.text()
        wait_status(plant, "plant waiting for a controller (session 2 next", "session 1: ok)")
        m1 = json.loads((out / "session-0001" / "plant_metrics.json").read_text())
        assert m1["session"] == 1 and m1["status"] == "ok", m1["status"]
        n1 = len(read_streamed_csv(out / "session-0001" / "plant_timeseries.csv")[1])
        assert n1 == round(SERVE_PASS_S / 0.01), n1  # the whole scenario

        # session 2: a controller killed mid-run; the plant trips, holds safe, writes, re-arms
        c2 = Daemon("controller", tmp_path / "c2", sets, CONFIG)
        controllers.append(c2)
        wait_status(plant, "plant running: session 2")
        time.sleep(0.3)
        c2.signal(signal.SIGKILL)
        c2.wait(10)
        line = wait_status(plant, "plant waiting for a controller (session 3 next", "; session 2: ")
        assert "watchdog: no valid command" in line, line
        m2 = json.loads((out / "session-0002" / "plant_metrics.json").read_text())
        assert m2["session"] == 2 and "watchdog" in m2["status"]
        assert m1 == json.loads((out / "session-0001" / "plant_metrics.json").read_text())  # kept as it was
        assert plant.proc.poll() is None, plant.text()
        pings_before = plant.notices.count("WATCHDOG=1")
        pump(plant, 1.0)
        pump(plant, 1.0)
        assert plant.notices.count("WATCHDOG=1") > pings_before  # still fed after the re-arm

        # stopped while waiting: exit 130, and the sessions' outputs stay as they were
        plant.signal(signal.SIGTERM)
        assert plant.wait(20) == 130, plant.text()
        assert json.loads((out / "session-0002" / "plant_metrics.json").read_text())["session"] == 2
        assert sorted(p.name for p in out.glob("session-*")) == ["session-0001", "session-0002"]
        assert plant.wait_notice("STOPPING=1", 2.0)
        assert "re-armed: waiting for the next controller (session 3)" in plant.text()
    finally:
        for d in (plant, *controllers):
            d.close()


def test_a_serving_plant_killed_mid_session_leaves_that_session_for_grind_report(tmp_path):
    from test_records_kill import real_rate

    out = tmp_path / "serve"
    # at its real rate (6 s sessions): "to within 1 s of what the controller saw" is plant time
    sets = [*real_rate(SETS, 6.0), f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]
    plant = Daemon("plant", out, [*sets, "plant.serve=true"], CONFIG)
    controllers = []
    try:
        assert plant.wait_notice("READY=1", 30.0), plant.text()
        c1 = Daemon("controller", tmp_path / "c1", sets, CONFIG)
        controllers.append(c1)
        assert wait_exit(c1, plant) == 0, c1.text() + plant.text()
        wait_status(plant, "plant waiting for a controller (session 2 next")
        c2 = Daemon("controller", tmp_path / "c2", sets, CONFIG)
        controllers.append(c2)
        wait_status(plant, "plant running: session 2")
        time.sleep(1.2)
        plant.signal(signal.SIGKILL)
        assert plant.wait(10) == -signal.SIGKILL
        assert c2.wait(40) == 4, c2.text()  # peer lost
    finally:
        for d in (plant, *controllers):
            d.close()
    s2 = out / "session-0002"
    assert not (s2 / "plant_metrics.json").exists()
    _, rows, _ = read_streamed_csv(s2 / "plant_timeseries.csv")
    c_t = read_streamed_csv(tmp_path / "c2" / "session-0002" / "timeseries.csv")[1][:, 0]
    assert rows[-1, 0] >= c_t.max() - 1.0, (rows[-1, 0], c_t.max())  # to within 1 s of what c2 saw
    r = subprocess.run([sys.executable, "-m", "grind.cli", "report", str(out), "--no-plots"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "session-0001: plant: ended cleanly" in r.stdout, r.stdout
    assert "session-0002: plant: plant_metrics.json RECOMPUTED" in r.stdout, r.stdout
    m = json.loads((s2 / "plant_metrics.json").read_text())
    assert m["session"] == 2 and "did not end cleanly" in m["status"] and m["recomputed"]["rows"] == len(rows)
    assert json.loads((out / "session-0001" / "plant_metrics.json").read_text())["status"] == "ok"


def _rows(path) -> int:
    try:
        return len(read_streamed_csv(path)[1])
    except (OSError, ValueError, IndexError):
        return 0


def test_a_controller_killed_and_restarted_keeps_the_crashed_runs_files_for_grind_report(tmp_path):
    """What systemd does after a kill -9 of grind-controller: the same command again, against the serving
    plant, into the same directory as the plant's (the units share /var/lib/grind/runs/<scenario>). The killed
    run's streamed timeseries.csv stays in session-0001/ as it was, `grind report` recomputes its metrics;
    the restarted run writes its own files into session-0002/."""
    out = tmp_path / "rig"
    sets = [*SERVE_SETS, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]
    plant = Daemon("plant", out, [*sets, "plant.serve=true"], CONFIG)
    controllers = []
    s1, s2 = out / "session-0001", out / "session-0002"
    try:
        assert plant.wait_notice("READY=1", 30.0), plant.text()
        c1 = Daemon("controller", out, sets, CONFIG)
        controllers.append(c1)
        wait_status(plant, "plant running: session 1")
        deadline = time.monotonic() + 30.0
        while _rows(s1 / "timeseries.csv") < 200:  # two flushes of the stream at least
            assert time.monotonic() < deadline and c1.proc.poll() is None, c1.text() + plant.text()
            pump(plant, 0.05)
        c1.signal(signal.SIGKILL)
        assert c1.wait(10) == -signal.SIGKILL
        streamed = (s1 / "timeseries.csv").read_bytes()  # what the kill left
        wait_status(plant, "plant waiting for a controller (session 2 next", "; session 1: ")
        c1.close()  # its log and notify socket make way for the restart's (the same paths)
        c1.log_path.rename(tmp_path / "killed-controller.log")
        c1.sock_path.unlink()

        # systemd's restart: the same command, the same directory
        c2 = Daemon("controller", out, sets, CONFIG)
        controllers.append(c2)
        assert wait_exit(c2, plant) == 0, c2.text() + plant.text()
        wait_status(plant, "plant waiting for a controller (session 3 next", "session 2: ok)")
        assert "paired with the plant's session 2: outputs in" in c2.text(), c2.text()
    finally:
        for d in (plant, *controllers):
            d.close()
    # the crashed run: its streamed rows as the kill left them, no metrics (it did not end)
    assert (s1 / "timeseries.csv").read_bytes() == streamed
    assert not (s1 / "metrics.json").exists()
    n_killed = _rows(s1 / "timeseries.csv")
    assert n_killed >= 200
    # the restarted run: every file its own, the whole scenario, paired with session 2
    m2 = json.loads((s2 / "metrics.json").read_text())
    assert m2["status"] == "ok" and m2["plant_session"] == 2, m2["status"]
    assert _rows(s2 / "timeseries.csv") >= round(SERVE_PASS_S / 0.01) - 5
    assert json.loads((s2 / "plant_metrics.json").read_text())["session"] == 2
    # nothing of either run in the run directory itself
    assert not any((out / f).exists() for f in ("config.json", "timeseries.csv", "metrics.json"))

    r = subprocess.run([sys.executable, "-m", "grind.cli", "report", str(out), "--no-plots"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "session-0001: controller: metrics.json RECOMPUTED" in r.stdout, r.stdout
    assert "session-0002: controller: ended cleanly" in r.stdout, r.stdout
    m1 = json.loads((s1 / "metrics.json").read_text())
    assert "did not end cleanly" in m1["status"] and m1["recomputed"]["rows"] == n_killed, m1["recomputed"]
    # the killed run's rows are the plant's session 1 states: its last row a state the plant sent then
    c_t = read_streamed_csv(s1 / "timeseries.csv")[1][:, 0]
    p_t = read_streamed_csv(s1 / "plant_timeseries.csv")[1][:, 0]
    assert 0.0 < c_t.max() <= p_t.max() + 1e-9, (c_t.max(), p_t.max())
