"""The systemd units under a real systemd: start order, STATUS=, faults and recovery, clean stops.

Runs only through tools/systemd_harness.sh (scripts/test.sh does it), which boots systemd as PID 1 of a
systemd-nspawn container over a throw-away root, installs configs/systemd/*.service unchanged and
exports SYSD_PID / SYSD_ROOT. Every scenario runs in that one booted container, one after the other
(module order); `systemctl reset-failed` between them, because StartLimitBurst counts every start.

What "the pair runs" means here: both units active/running and the plant's STATUS= says "plant running:
session N" with N above the session seen before the fault, i.e. a controller finished the handshake
with the plant and the plant's loop runs on its commands. Recovery times are printed (pytest -rP) and
must stay within RECOVERY_BUDGET_S of the fault.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.systemd

PID1 = os.environ.get("SYSD_PID")
ROOT = Path(os.environ["SYSD_ROOT"]) if os.environ.get("SYSD_ROOT") else None
PLANT, CTRL = "grind-plant.service", "grind-controller.service"
RECOVERY_BUDGET_S = 10.0
RUN_DIR = "var/lib/grind/runs/rig"  # WorkingDirectory=/var/lib/grind, runs/<scenario.name>

# The scenario both units run (written as /etc/grind/plant.yaml and controller.yaml): paper case 3's part
# with a pass long enough that no run ends by itself during the tests, time-scaled x10 to 100 Hz as in
# tests/test_vcan.py (masses x100, gravity / 100, kp / 100, kv / 10, feed and wheel speed / 10: the same
# discrete-time dynamics and forces as at 1 kHz). These tests are about systemd's handling of crashes and
# freezes, not about the 1 kHz deadlines (the live tests cover those): on the shared 2-vCPU VM, with other
# engineers' 1 kHz real-time pairs running, a 1 kHz pair here missed most of its deadlines for seconds and
# tripped again and again. The pair's own watchdogs are 500 ms, the safe hold 0.5 s.
RIG_YAML = """\
scenario: {name: rig, passes: 1, pass_duration_s: 300.0}
workpiece:
  surface: {point_m: [0.6, 0.0], normal: [1.0, 0.0]}
  length_mm: 30.0
  feed: workpiece
  feed_speed_mps: 0.002
  features:
    - {kind: lump, center_mm: 15.0, height_mm: 1.0, width_mm: 10.0, edge_mm: 3.0}
arm: {link_masses_kg: [200.0, 200.0], gravity_mps2: 0.0981}
grinding: {wheel_speed_mps: 3.0}
control: {period_s: 0.01, kp: 100.0, kv: 10.0, kn: 10.0, F_nmax_N: 150.0,
          desired: {x_m: 0.600145, y_m: 0.1, elbow: 1}}
plant: {physics_rate_hz: 1000, command_delay_cycles: 2, watchdog_s: 0.5}
safety: {retract_time_s: 0.5, max_state_age_s: 0.05}
security: {key_path: /etc/grind/rig.key}   # the run key tools/systemd_harness.sh made (grind keygen)
timing:
  consecutive_miss_limit_s: 0.5
  budgets_us: {lateness_us: 5000, compute_us: 10000, state_age_us: 20000, state_to_command_us: 20000,
               rtt_us: 20000}
"""

if PID1 is None or ROOT is None:
    pytest.skip("needs a booted container: run through tools/systemd_harness.sh (scripts/test.sh does)",
                allow_module_level=True)


def inside(*argv: str, check: bool = True, timeout: float = 30.0) -> str:
    """Run argv inside the container (all of its namespaces); its stdout."""
    r = subprocess.run(["nsenter", "-t", PID1, "-a", "--", *argv], capture_output=True, text=True,
                       timeout=timeout)
    if check and r.returncode != 0:
        raise AssertionError(f"{' '.join(argv)} -> {r.returncode}: {r.stdout}{r.stderr}")
    return r.stdout


PROPS = ("ActiveState", "SubState", "MainPID", "NRestarts", "StatusText", "Result", "ExecMainStatus",
         "WatchdogTimestampMonotonic", "ActiveEnterTimestampMonotonic", "ExecMainStartTimestampMonotonic")


def show(unit: str) -> dict[str, str]:
    out = inside("systemctl", "show", unit, *(f"--property={p}" for p in PROPS))
    return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)


def cursor() -> str:
    out = inside("journalctl", "-n", "0", "--show-cursor", "--no-pager", check=False)
    m = re.search(r"-- cursor: (\S+)", out)
    assert m, out
    return m.group(1)


def journal(after: str, *units: str) -> list[str]:
    """MESSAGE lines since the cursor, of the units (their processes and systemd's lines about them)."""
    args = ["journalctl", "--no-pager", "-o", "json", f"--after-cursor={after}"]
    for u in units or (PLANT, CTRL):
        args += ["-u", u]
    lines = []
    for raw in inside(*args, check=False).splitlines():
        try:
            e = json.loads(raw)
        except ValueError:
            continue
        msg = e.get("MESSAGE")
        if isinstance(msg, list):  # journald stores non-UTF-8 as bytes
            msg = bytes(msg).decode("utf-8", "replace")
        lines.append(f"{e.get('UNIT') or e.get('_SYSTEMD_UNIT') or '?'}: {msg}")
    return lines


def session_of(status_text: str) -> int | None:
    m = re.match(r"plant running: session (\d+)", status_text)
    return int(m.group(1)) if m else None


def paired(after_session: int = 0, old_plant_pid: str | None = None) -> tuple[bool, dict, dict]:
    p, c = show(PLANT), show(CTRL)
    ok = (p["ActiveState"] == "active" and p["SubState"] == "running" and c["ActiveState"] == "active"
          and c["SubState"] == "running" and (session_of(p["StatusText"]) or 0) > after_session
          and p["MainPID"] != old_plant_pid)
    return ok, p, c


def wait_paired(after_session: int, t_fault: float, what: str, after: str,
                old_plant_pid: str | None = None) -> tuple[float, dict, dict]:
    """Poll until the pair runs a session newer than after_session (of a plant process other than
    old_plant_pid); seconds since t_fault."""
    deadline = t_fault + RECOVERY_BUDGET_S + 20.0  # look a while past the budget: say how late it was
    while True:
        ok, p, c = paired(after_session, old_plant_pid)
        if ok:
            dt = time.monotonic() - t_fault
            print(f"{what}: pair running again after {dt:.2f} s (plant NRestarts {p['NRestarts']}, controller "
                  f"NRestarts {c['NRestarts']}, {p['StatusText']!r})")
            assert dt <= RECOVERY_BUDGET_S, f"{what}: recovery took {dt:.1f} s"
            return dt, p, c
        if time.monotonic() > deadline:
            log = "\n".join(journal(after)[-60:])
            raise AssertionError(f"{what}: pair not running again within {deadline - t_fault:.0f} s:\n"
                                 f"plant {p}\ncontroller {c}\n{log}")
        time.sleep(0.1)


def reset() -> None:
    """Both units stopped, their failed state and start-limit counters cleared."""
    inside("systemctl", "stop", CTRL, PLANT, timeout=40)
    inside("systemctl", "reset-failed", "grind-*")


def start_pair() -> tuple[dict, dict]:
    """Start the pair (the controller pulls in the plant) and wait for a running session."""
    reset()
    c0 = cursor()
    t0 = time.monotonic()
    inside("systemctl", "start", CTRL, timeout=60)
    _, p, c = wait_paired(0, t0, "start", c0)
    return p, c


def kill_main(unit: str, sig: str) -> str:
    pid = show(unit)["MainPID"]
    assert pid != "0", f"{unit} has no main process"
    inside("kill", f"-{sig}", pid)
    return pid


@pytest.fixture(scope="module", autouse=True)
def rig():
    for role in ("plant", "controller"):
        (ROOT / "etc" / "grind" / f"{role}.yaml").write_text(RIG_YAML)
    yield
    inside("systemctl", "stop", CTRL, PLANT, check=False, timeout=40)


@pytest.fixture
def pair():
    """The pair running, started fresh; the journal cursor from before the start."""
    c0 = cursor()
    p, c = start_pair()
    return c0, p, c


# ---- start -----------------------------------------------------------------------------------------------
def test_start_orders_the_controller_after_the_plants_ready_and_reports_status(pair):
    c0, p, c = pair
    # Type=notify + After=: the controller's process is exec'd only after the plant reported READY=1
    assert int(c["ExecMainStartTimestampMonotonic"]) >= int(p["ActiveEnterTimestampMonotonic"]) > 0, (p, c)
    assert session_of(p["StatusText"]) == 1, p["StatusText"]
    assert c["StatusText"].startswith("controller running"), c["StatusText"]
    log = journal(c0)
    started_plant = next(i for i, ln in enumerate(log) if "Started grind-plant.service" in ln)
    exec_ctrl = next(i for i, ln in enumerate(log) if ln.startswith(CTRL) and "controller: start rig" in ln)
    assert started_plant < exec_ctrl, log
    assert p["NRestarts"] == "0" and c["NRestarts"] == "0"


def _threads(pid: str) -> list[tuple[int, int]]:
    """(policy, rt_priority) of every thread of pid, inside the container."""
    out = inside("sh", "-c", f"cat /proc/{pid}/task/*/stat")
    res = []
    for line in out.splitlines():
        f = line[line.rindex(")") + 2:].split()  # fields from 3 on
        res.append((int(f[38]), int(f[37])))  # field 41 policy, field 40 rt_priority
    return res


def test_start_lines_say_what_rt_settings_were_obtained(pair):
    """The start line's claims (SCHED_FIFO, mlockall, the unit's limits) hold for the running process."""
    c0, p, c = pair
    log = journal(c0)
    for unit, role, props in ((PLANT, "plant", p), (CTRL, "controller", c)):
        line = next(ln for ln in log if ln.startswith(unit) and f"{role}: start rig" in ln)
        pid = props["MainPID"]
        m = re.search(r"SCHED_FIFO (\d+) (ok|MISSING)", line)
        assert m, line
        if m.group(2) == "ok":
            assert (1, int(m.group(1))) in _threads(pid), (line, _threads(pid))
        io = re.search(r"io threads FIFO (\d+)", line)
        if io:  # the unit's CPUSchedulingPolicy=fifo / Priority=50: the transport's threads at 50
            assert (1, int(io.group(1))) in _threads(pid), (line, _threads(pid))
        status = inside("cat", f"/proc/{pid}/status")
        vmlck = int(re.search(r"VmLck:\s+(\d+)", status).group(1))
        assert ("mlockall ok" in line) == (vmlck > 0), (line, vmlck)
        # LimitMEMLOCK= / LimitRTPRIO= / OOMScoreAdjust= as the process really has them
        limits = inside("cat", f"/proc/{pid}/limits")
        memlock = re.search(r"Max locked memory\s+(\S+)", limits).group(1)
        rtprio = re.search(r"Max realtime priority\s+(\S+)", limits).group(1)
        oom = inside("cat", f"/proc/{pid}/oom_score_adj").strip()
        lim = re.search(r"limits memlock (\S+), rtprio (\S+), oom_score_adj (\S+)", line)
        assert lim, line
        assert lim.group(1) == ("unlimited" if memlock == "unlimited" else f"{int(memlock) // 1024}KiB"), line
        assert lim.group(2) == rtprio and lim.group(3) == oom, (line, rtprio, oom)
        print(f"{role}: {line.split(', rt: ', 1)[-1]}")


# ---- the plant alone -------------------------------------------------------------------------------------
def test_plant_alone_waits_for_a_controller_feeding_its_watchdog():
    reset()
    c0 = cursor()
    inside("systemctl", "start", PLANT, timeout=60)
    p = show(PLANT)
    assert p["StatusText"].startswith("plant waiting for a controller"), p["StatusText"]
    pid, wd0 = p["MainPID"], int(p["WatchdogTimestampMonotonic"])
    time.sleep(20.0)  # ten times WatchdogSec: a plant that does not feed it while waiting is killed by now
    p = show(PLANT)
    assert (p["ActiveState"], p["SubState"], p["MainPID"], p["NRestarts"]) == ("active", "running", pid, "0"), p
    assert int(p["WatchdogTimestampMonotonic"]) > wd0 + 15e6, p  # pinged within the last few seconds
    m = re.match(r"plant waiting for a controller \(session 1 next, waited (\d+) s\)", p["StatusText"])
    assert m and int(m.group(1)) >= 15, p["StatusText"]  # STATUS= says how long it has been waiting
    assert not [ln for ln in journal(c0, PLANT) if "Watchdog timeout" in ln]
    # and the next controller pairs with it
    t0 = time.monotonic()
    inside("systemctl", "start", CTRL, timeout=60)
    wait_paired(0, t0, "controller after a lone plant", c0)
    assert show(PLANT)["MainPID"] == pid


# ---- crashes -----------------------------------------------------------------------------------------------
def test_kill9_of_the_plant_restarts_it_and_the_pair_runs_again(pair):
    c0, p, c = pair
    t0 = time.monotonic()
    kill_main(PLANT, "KILL")
    _, p2, c2 = wait_paired(0, t0, "kill -9 plant", c0, old_plant_pid=p["MainPID"])
    assert p2["MainPID"] != p["MainPID"] and int(p2["NRestarts"]) == int(p["NRestarts"]) + 1
    assert c2["MainPID"] != c["MainPID"]  # a controller never runs on against a fresh emulator
    log = journal(c0)
    assert any("grind-plant.service: Main process exited, code=killed, status=9/KILL" in ln for ln in log), log


def _controller_session_dirs(after: str) -> list[Path]:
    """The session-000N/ of every controller run since the cursor, in order (its journal says where)."""
    found = [re.search(r"paired with the plant's session \d+: outputs in (\S+)", ln) for ln in journal(after)
             if ln.startswith(CTRL)]
    # a path relative to the unit's WorkingDirectory=/var/lib/grind (the default runs/<scenario>), or absolute
    return [ROOT / "var/lib/grind" / m.group(1) if not m.group(1).startswith("/") else ROOT / m.group(1)[1:]
            for m in found if m]


def _streamed_rows(path: Path) -> int:
    try:
        return max(0, len(path.read_text().splitlines()) - 1)
    except FileNotFoundError:
        return 0


def test_kill9_of_the_controller_restarts_it_and_the_plant_rearms(pair):
    c0, p, c = pair
    s = session_of(p["StatusText"])
    deadline = time.monotonic() + 10.0
    while True:  # the running controller's directory (its journal line), and its first streamed rows
        dirs = _controller_session_dirs(c0)
        if dirs and _streamed_rows(dirs[-1] / "timeseries.csv") >= 20:
            killed = dirs[-1]
            break
        assert time.monotonic() < deadline, f"no streamed rows of the running controller: {dirs}"
        time.sleep(0.05)
    t0 = time.monotonic()
    kill_main(CTRL, "KILL")
    streamed = (killed / "timeseries.csv").read_bytes()
    _, p2, c2 = wait_paired(s, t0, "kill -9 controller", c0)
    assert p2["MainPID"] == p["MainPID"] and p2["NRestarts"] == "0", p2  # the plant stayed up
    assert c2["MainPID"] != c["MainPID"] and int(c2["NRestarts"]) >= int(c["NRestarts"]) + 1
    log = journal(c0)
    assert any("status=9/KILL" in ln for ln in log if ln.startswith(CTRL) or "grind-controller" in ln), log
    assert any(ln.startswith(PLANT) and "trip" in ln for ln in log), log  # its safe hold, then re-armed
    # the restarted controller writes into the plant's next session's directory: the killed run's
    # streamed rows stay as the kill left them, beside that session's plant files, for `grind report`
    dirs = _controller_session_dirs(c0)
    assert killed in dirs and dirs[-1] != killed, dirs
    time.sleep(0.5)  # the restart streams meanwhile
    assert (killed / "timeseries.csv").read_bytes() == streamed
    assert not (killed / "metrics.json").exists() and (killed / "plant_config.json").exists()
    assert _streamed_rows(dirs[-1] / "timeseries.csv") > 0


# ---- freezes: the frozen one's watchdog fires --------------------------------------------------------------
def test_sigstop_of_the_plant_fires_the_plants_watchdog(pair):
    c0, p, c = pair
    t0 = time.monotonic()
    kill_main(PLANT, "STOP")
    _, p2, c2 = wait_paired(0, t0, "SIGSTOP plant", c0, old_plant_pid=p["MainPID"])
    log = journal(c0)
    assert any("grind-plant.service: Watchdog timeout" in ln for ln in log), log
    assert not any("grind-controller.service: Watchdog timeout" in ln for ln in log), log
    assert p2["MainPID"] != p["MainPID"] and int(p2["NRestarts"]) == int(p["NRestarts"]) + 1


def test_sigstop_of_the_controller_fires_the_controllers_watchdog(pair):
    c0, p, c = pair
    s = session_of(p["StatusText"])
    t0 = time.monotonic()
    kill_main(CTRL, "STOP")
    _, p2, c2 = wait_paired(s, t0, "SIGSTOP controller", c0)
    log = journal(c0)
    assert any("grind-controller.service: Watchdog timeout" in ln for ln in log), log
    assert not any("grind-plant.service: Watchdog timeout" in ln for ln in log), log
    assert p2["MainPID"] == p["MainPID"] and p2["NRestarts"] == "0", p2  # the plant held and re-armed
    assert c2["MainPID"] != c["MainPID"]


# ---- clean stops ---------------------------------------------------------------------------------------------
def _path(name: str) -> Path:
    """The file in the newest session-000N/: the serving plant writes each session there, and the controller
    that paired with it its own files beside the plant's (both units share the run directory)."""
    run = ROOT / RUN_DIR
    sessions = sorted(p for p in run.glob("session-*") if p.is_dir())
    return (sessions[-1] if sessions else run) / name


def _metrics(name: str) -> dict:
    return json.loads(_path(name).read_text())


def _mtime(name: str) -> float:
    try:
        return _path(name).stat().st_mtime
    except FileNotFoundError:
        return 0.0


def _wait_file_newer(name: str, than: float, timeout_s: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while _mtime(name) <= than:
        assert time.monotonic() < deadline, f"{name} not rewritten"
        time.sleep(0.05)
    time.sleep(0.05)  # written through a temp file + rename: complete once it is there
    return _metrics(name)


def test_stop_of_the_controller_ends_the_run_cleanly_and_the_plant_rearms(pair):
    c0, p, c = pair
    time.sleep(1.0)  # a second of run
    before = time.time() - 0.01
    inside("systemctl", "stop", CTRL, timeout=30)
    c2 = show(CTRL)
    assert (c2["ActiveState"], c2["Result"]) == ("inactive", "success"), c2  # exit 130 is a clean stop
    m = _wait_file_newer("metrics.json", before)
    assert m["status"].startswith("interrupted (SIGTERM)"), m["status"]
    pm = _wait_file_newer("plant_metrics.json", before)
    assert "controller stopped before the end" in pm["status"], pm["status"]
    assert pm["sim_time_s"] > 0.5
    # the plant held safe, wrote its session, and waits for the next controller
    deadline = time.monotonic() + 5.0
    while not show(PLANT)["StatusText"].startswith("plant waiting for a controller"):
        assert time.monotonic() < deadline, show(PLANT)
        time.sleep(0.05)
    p2 = show(PLANT)
    assert p2["ActiveState"] == "active" and p2["MainPID"] == p["MainPID"], p2
    # STATUS= tells how the last session ended
    assert "session 1: ended early: controller stopped before the end" in p2["StatusText"], p2["StatusText"]


def test_stop_of_the_plant_ends_both_cleanly(pair):
    c0, p, c = pair
    time.sleep(1.0)
    before = time.time() - 0.01
    inside("systemctl", "stop", PLANT, timeout=30)
    p2, c2 = show(PLANT), show(CTRL)
    assert (p2["ActiveState"], p2["Result"]) == ("inactive", "success"), p2
    assert (c2["ActiveState"], c2["Result"]) == ("inactive", "success"), c2
    m = _wait_file_newer("metrics.json", before)
    pm = _wait_file_newer("plant_metrics.json", before)
    # Requires= + After=: the controller stops first, its retract and CMD_FINAL reach the plant
    assert m["status"].startswith("interrupted (SIGTERM)"), m["status"]
    assert "controller stopped before the end" in pm["status"] or pm["status"].startswith("interrupted"), \
        pm["status"]
    log = journal(c0)
    assert not any("Failed with result" in ln for ln in log), log


# ---- the start limit ----------------------------------------------------------------------------------------
def test_a_start_limited_unit_recovers_with_reset_failed():
    """StartLimitBurst= counts every start, manual ones too; the README's recovery brings the pair back."""
    reset()
    unit_text = (Path(__file__).resolve().parent.parent / "configs" / "systemd" / PLANT).read_text()
    burst = int(re.search(r"^StartLimitBurst=(\d+)", unit_text, re.M).group(1))
    for _ in range(burst):
        inside("systemctl", "restart", PLANT, timeout=60)
    refused = subprocess.run(["nsenter", "-t", PID1, "-a", "--", "systemctl", "restart", PLANT],
                             capture_output=True, text=True, timeout=60)
    p = show(PLANT)
    assert refused.returncode != 0 and p["Result"] == "start-limit-hit", (refused.stderr, p)
    assert p["ActiveState"] == "failed"
    # README "Running as services": reset-failed, then start the controller (it pulls in the plant)
    inside("systemctl", "reset-failed", "grind-*")  # a pattern: no error for a unit not loaded
    c0 = cursor()
    t0 = time.monotonic()
    inside("systemctl", "start", CTRL, timeout=60)
    wait_paired(0, t0, "after reset-failed", c0)
