"""`grind up`: two separate OS processes on loopback, readiness over sd_notify, summary, recording and plot;
SIGINT forwarded; a bad config refused before anything starts. The pairs run in lockstep (docs/lockstep.md):
what is tested is the launcher, not the deadlines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from conftest import ROOT
from test_live import CONFIG, LOCKSTEP, SHORT, free_port


def up_argv(out, port, *extra):
    argv = [sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(out)]
    for s in SHORT + LOCKSTEP + [f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{port}]"]:
        argv += ["--set", s]
    return argv + list(extra)


def test_up_runs_the_pair_and_summarises(tmp_path):
    out = tmp_path / "run"
    r = subprocess.run(up_argv(out, free_port()), cwd=ROOT, capture_output=True, text=True, timeout=180,
                       env=dict(os.environ, RERUN_ANALYTICS="0"))
    assert r.returncode == 0, r.stdout + r.stderr
    # readiness announced with two distinct child pids, then the summary table
    ready = [line for line in r.stdout.splitlines() if line.startswith("up: plant pid")][0]
    pids = [int(w) for w in ready.replace("(", " ").split() if w.isdigit()]
    assert len(pids) == 2 and pids[0] != pids[1] and os.getpid() not in pids
    assert "controller" in r.stdout and "plant (truth)" in r.stdout and "fn_max_N" in r.stdout
    m = json.loads((out / "metrics.json").read_text())
    p = json.loads((out / "plant_metrics.json").read_text())
    assert m["status"] == "ok" and p["status"] == "ok"
    assert abs(m["fn_max_N"] - p["fn_max_N"]) < 0.1 * p["fn_max_N"]  # measured vs true force agree
    # they talked over loopback only: both start lines name the 127.0.0.1 endpoint (the controller, started
    # once the plant listens, may log its session key from the transport's thread before its start line)
    for role in ("plant", "controller"):
        start = [line for line in (out / f"{role}.log").read_text().splitlines()
                 if line.startswith(f"{role}: start ")][0]
        assert "127.0.0.1" in start and "0.0.0.0" not in start
    assert (out / "recording.rrd").stat().st_size > 10_000  # both telemetry files merged into one
    assert not (out / "telemetry_plant.rrd").exists()
    assert (out / "plots.png").stat().st_size > 20_000


def test_up_forwards_sigint_and_still_writes_the_summary(tmp_path):
    out = tmp_path / "run"
    argv = up_argv(out, free_port(), "--rerun", "off") + ["--set", "scenario.passes=30"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, RERUN_ANALYTICS="0"))
    t0 = time.monotonic()
    for line in proc.stdout:
        if line.startswith("up: plant pid"):
            break
        assert time.monotonic() - t0 < 90, "pair never became ready"
    time.sleep(1.0)
    proc.send_signal(signal.SIGINT)
    t_sig = time.monotonic()
    rest = proc.stdout.read()
    rc = proc.wait(timeout=90)
    # a hang guard, not a timing figure: the stop writes both sides' outputs and plots (16 s seen at load 7)
    assert time.monotonic() - t_sig < 60
    assert rc == 130, rest
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] != "ok" and m["sim_time_s"] < 30 * 1.1  # stopped early, outputs written
    assert "up: exit codes" in rest
    status = [line for line in rest.splitlines() if line.startswith("status ")][0]
    assert "interrupted (SIG" in status and "as asked" not in status, status  # a Ctrl-C is an interruption


def test_up_refuses_a_bad_config_before_starting(tmp_path):
    r = subprocess.run([sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(tmp_path / "x"), "--set",
                        "control.kp=-5"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "control.kp" in r.stderr
    assert not (tmp_path / "x" / "plant.log").exists()


def test_up_duration_stops_the_pair_cleanly(tmp_path):
    """--duration S: the controller is stopped once (its retract and CMD_FINAL reach the plant, which ends
    the run), both write their outputs, and the stop the user asked for is a success: exit 0, not a fault
    of a plant killed by a second SIGTERM and a controller that lost its peer."""
    out = tmp_path / "run"
    argv = up_argv(out, free_port(), "--rerun", "off", "--duration", "0.3") + ["--set", "scenario.passes=30"]
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=180,
                       env=dict(os.environ, RERUN_ANALYTICS="0"))
    assert r.returncode == 0, r.stdout + r.stderr
    codes = [line for line in r.stdout.splitlines() if line.startswith("up: exit codes")][0]
    assert "'controller': 130" in codes and "-15" not in codes, codes  # no second SIGTERM killed anyone
    assert "'plant': 0" in codes, codes  # the controller's CMD_FINAL announced the stop: the plant ends cleanly
    m = json.loads((out / "metrics.json").read_text())
    p = json.loads((out / "plant_metrics.json").read_text())
    assert m["sim_time_s"] < 30 * 1.1 and p["status"].startswith("ended early: "), p["status"]
    # the summary says the stop was the one asked for, on both sides, not "interrupted ... ended early"
    status = [line for line in r.stdout.splitlines() if line.startswith("status ")][0]
    assert status.split() == ["status"] + "stopped after --duration 0.3 s, as asked".split() * 2, status
    assert "interrupted" not in r.stdout and "ended early" not in r.stdout, r.stdout


def test_the_summary_reads_a_duration_stop_as_asked_and_anything_else_as_it_was():
    from grind.launcher import summary_rows

    m, p = {"status": "interrupted (SIGTERM)"}, {"status": "ended early: controller stopped before the end"}
    assert summary_rows(m, p, 2.0)[0] == ("status", "stopped after --duration 2.0 s, as asked",
                                          "stopped after --duration 2.0 s, as asked")
    assert summary_rows(m, p)[0] == ("status", "interrupted (SIGTERM)", p["status"])  # an outside SIGTERM
    fault = {"status": "fault: hard force limit"}  # a fault before the duration ran out stays a fault
    assert summary_rows(fault, p, 2.0)[0] == ("status", "fault: hard force limit", p["status"])
    plant_fault = {"status": "fault: watchdog"}
    assert summary_rows(m, plant_fault, 2.0)[0] == ("status", "stopped after --duration 2.0 s, as asked",
                                                    "fault: watchdog")
    assert summary_rows({"status": "interrupted (SIGINT)"}, None, 2.0)[0] == ("status", "interrupted (SIGINT)", "-")


def test_up_moves_to_a_free_port_when_the_default_one_is_taken(tmp_path):
    """Another pair (another user's `grind up`) holds tcp/127.0.0.1:7447: a config that leaves the endpoints
    at their default runs on a free loopback port instead, and says so."""
    import socket

    holder = socket.socket()
    try:
        holder.bind(("127.0.0.1", 7447))
        holder.listen()
    except OSError:
        pass  # taken already: the same situation
    try:
        argv = [sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(tmp_path / "run"), "--rerun", "off"]
        for s in SHORT + LOCKSTEP:
            argv += ["--set", s]
        r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=180,
                           env=dict(os.environ, RERUN_ANALYTICS="0"))
    finally:
        holder.close()
    assert r.returncode == 0, r.stdout + r.stderr
    assert "tcp/127.0.0.1:7447 is in use" in r.stdout
