"""configs/systemd/*.service: required settings present, and `systemd-analyze verify` accepts them."""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
from pathlib import Path

import pytest

UNIT_DIR = Path(__file__).resolve().parent.parent / "configs" / "systemd"
UNITS = ("grind-plant.service", "grind-controller.service")


def parse(path: Path) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    cp.optionxform = str  # systemd keys are case-sensitive
    cp.read(path)
    return cp


@pytest.mark.parametrize("name", UNITS)
def test_unit_has_the_real_time_and_notify_settings(name):
    svc = parse(UNIT_DIR / name)["Service"]
    role = name.removeprefix("grind-").removesuffix(".service")
    assert svc["Type"] == "notify" and svc["NotifyAccess"] == "main"
    # the plant unit runs the emulator as a service (re-armed for each controller), whatever the scenario file
    serve = " --set plant.serve=true" if role == "plant" else ""
    assert svc["ExecStart"] == f"/usr/local/bin/grind-{role} --config /etc/grind/{role}.yaml{serve}"
    assert svc["WatchdogSec"] and svc["Restart"] == "on-failure" and svc["RestartSec"]
    # a stop by SIGTERM exits 130 with the outputs written: clean, not failed; a config error (2) is final
    assert "130" in svc["SuccessExitStatus"].split() and "2" in svc["RestartPreventExitStatus"].split()
    assert svc["CPUSchedulingPolicy"] == "fifo" and 1 <= int(svc["CPUSchedulingPriority"]) <= 99
    assert svc["LimitMEMLOCK"] == "infinity"
    # the loop thread is raised to RtConfig.priority (default 80) by apply_rt: RLIMIT_RTPRIO must allow it
    assert int(svc["LimitRTPRIO"]) >= 80
    unit = parse(UNIT_DIR / name)["Unit"]
    assert int(unit["StartLimitBurst"]) >= 1 and unit["StartLimitIntervalSec"]


def test_controller_requires_and_is_ordered_after_the_plant():
    # Requires=, not BindsTo=: BindsTo= stops the controller when the plant process dies and so cancels the
    # controller's own restart (tests/test_systemd_services.py runs the faults under a real systemd)
    unit = parse(UNIT_DIR / "grind-controller.service")["Unit"]
    assert "grind-plant.service" in unit["Requires"].split()
    assert "grind-plant.service" in unit["After"].split()
    assert "BindsTo" not in unit


def test_nothing_ties_the_plant_to_the_controller():
    # the plant is the long-lived side: PartOf= would restart it with every controller restart,
    # PropagatesStopTo=/StopPropagatedFrom= would stop it whenever a controller ends
    unit = parse(UNIT_DIR / "grind-plant.service")["Unit"]
    for key in ("BindsTo", "Requires", "Wants", "PartOf", "StopPropagatedFrom", "Upholds"):
        assert "grind-controller" not in unit.get(key, ""), key
    ctl = parse(UNIT_DIR / "grind-controller.service")["Unit"]
    assert "grind-plant" not in ctl.get("PropagatesStopTo", "")


def _verify(unit_dir: Path) -> subprocess.CompletedProcess:
    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze not installed (Debian package 'systemd'): cannot verify the units")
    return subprocess.run(
        [exe, "verify", "--man=no", *(str(unit_dir / u) for u in UNITS)],
        capture_output=True, text=True, timeout=60, cwd=unit_dir,
    )


def _copy_with_stub_executables(tmp_path: Path) -> Path:
    """Copy the units into tmp_path with ExecStart pointing at stub executables there.

    `systemd-analyze verify` checks that ExecStart's binary exists and is executable. The real one,
    /usr/local/bin/grind-plant, exists only once the package is installed on the target machine, so the
    check runs against a copy whose ExecStart names an executable stub in the temp dir; nothing else in
    the units changes (the test asserts exactly one substitution per unit).
    """
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for u in UNITS:
        stub = bin_dir / u.removesuffix(".service")
        stub.write_text("#!/bin/sh\nexit 0\n")
        stub.chmod(0o755)
        text = (UNIT_DIR / u).read_text()
        assert text.count("/usr/local/bin/") == 1, u
        (tmp_path / u).write_text(text.replace("/usr/local/bin/", f"{bin_dir}{os.sep}"))
    return tmp_path


def _complaints(result: subprocess.CompletedProcess) -> list[str]:
    # verify exits 0 on warnings such as an unknown key, so its output must be empty as well; other units
    # of the host that it loads along the way may have their own warnings: keep only lines about ours
    lines = (result.stdout + result.stderr).splitlines()
    return [ln for ln in lines if any(u in ln for u in UNITS)]


def test_systemd_analyze_verify_accepts_the_units(tmp_path):
    result = _verify(_copy_with_stub_executables(tmp_path))
    assert result.returncode == 0, result.stdout + result.stderr
    assert _complaints(result) == []


def test_systemd_analyze_verify_would_catch_a_mistake(tmp_path):
    # control experiment: the check above must be able to fail
    d = _copy_with_stub_executables(tmp_path)
    p = d / "grind-plant.service"
    p.write_text(p.read_text().replace("WatchdogSec=", "WatchdogSecs="))
    result = _verify(d)
    assert any("WatchdogSecs" in ln for ln in _complaints(result)), result.stdout + result.stderr
