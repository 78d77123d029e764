import json
import subprocess
import sys

import pytest
from conftest import CONFIGS, ROOT

from grind.cli import main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "grind.cli", *args], cwd=ROOT, capture_output=True, text=True)


@pytest.mark.parametrize("override, key", [
    ("control.kx=1", "control.kx"),  # unknown
    ("control.kp=fast", "control.kp"),  # ill-typed
    ("control.kv=-1", "control.kv"),  # out of range
    ("plant.physics_rate_hz=20500", "plant.physics_rate_hz"),  # not a multiple of the control rate
    ("workpiece.features.0.kind=bump", "workpiece.features.0"),  # unknown feature kind
    ("control.desired.x_m=0.95", "control.desired"),  # outside the workspace
])
def test_bad_config_exits_2_with_one_line_naming_the_key(override, key, capsys):
    rc = main(["sim", str(CONFIGS / "paper_case2_lump_0p1mm.yaml"), "--set", override, "--no-plots", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and key in err[0]


@pytest.mark.parametrize("override, key, kind", [
    ("scenario.passes=true", "scenario.passes", "an integer"),
    ("plant.command_delay_cycles=false", "plant.command_delay_cycles", "an integer"),
    ("timing.success_window_cycles=true", "timing.success_window_cycles", "an integer"),  # another module
    ("control.kp=true", "control.kp", "a number"),
    ("workpiece.features.0.height_mm=true", "workpiece.features.0.height_mm", "a number"),  # a list item
])
def test_a_bool_for_a_number_key_exits_2_naming_the_key(override, key, kind, capsys):
    rc = main(["sim", str(CONFIGS / "paper_case2_lump_0p1mm.yaml"), "--set", override, "--no-plots", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and key in err[0] and f"expected {kind}, got a bool" in err[0], err


def test_missing_required_key_and_bad_yaml(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("workpiece:\n  features:\n    - {kind: lump, height_mm: 1.0}\n")
    r = run_cli("sim", str(f))
    assert r.returncode == 2 and "workpiece.features.0.center_mm" in r.stderr and "missing" in r.stderr
    f.write_text("control: [1, 2\n")
    r = run_cli("analyze", str(f))
    assert r.returncode == 2 and "not valid YAML" in r.stderr
    r = run_cli("sim", str(tmp_path / "nope.yaml"))
    assert r.returncode == 2 and "cannot read" in r.stderr


def test_numerically_unstable_run_stops_with_a_clear_status(tmp_path):
    out = tmp_path / "o"
    rc = main(["sim", str(CONFIGS / "paper_case3_lump_1mm.yaml"), "--set", "control.kn=200", "--set",
               "control.kv=0", "--out", str(out), "--no-plots", "--quiet"])
    m = json.loads((out / "metrics.json").read_text())
    assert rc == 3
    assert m["status"].startswith("unstable")
    assert m["sim_time_s"] < 1.8


def test_can_budget_reports_and_refuses_an_overloaded_bus(capsys):
    cfg = str(CONFIGS / "paper_case3_lump_1mm.yaml")
    assert main(["can-budget", cfg]) == 0
    out = capsys.readouterr().out
    assert "classic" in out and "within budget" in out
    rc = main(["can-budget", cfg, "--set", "transport.can.layout=classic", "--set", "transport.can.bitrate_bps=500000"])
    assert rc == 3 and "OVERLOADED" in capsys.readouterr().out
    assert main(["can-budget", cfg, "--set", "transport.can.bitrate=1"]) == 2
