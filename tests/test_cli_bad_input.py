"""Bad input on the command line a new user meets first: a file that is not text, an output path that cannot be
a directory, a typo in a feature's key, a list too short, a doctor file that is not one. Each exits 2 with one
line naming the key or the option, never a traceback."""

import json
import subprocess
import sys

import pytest
from conftest import CONFIGS, ROOT

from grind.cli import main

CASE3 = str(CONFIGS / "paper_case3_lump_1mm.yaml")


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.fixture
def not_text(tmp_path):
    f = tmp_path / "binary.yaml"
    f.write_bytes(b"\xff\xfe\x00control: {kp: 1}\n")
    return f


def test_a_config_that_is_not_utf8_text_exits_2_naming_the_file(not_text, capsys):
    assert main(["sim", str(not_text), "--no-plots", "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "<file>" in line and str(not_text) in line and "UTF-8" in line


def test_a_plant_preset_that_is_not_utf8_text_exits_2_naming_plant_preset(not_text, capsys):
    assert main(["sim", CASE3, "--plant", str(not_text), "--no-plots", "--quiet"]) == 2
    assert "plant.preset" in one_error_line(capsys)


def test_a_campaign_spec_or_base_that_is_not_utf8_text_exits_2(not_text, tmp_path, capsys):
    assert main(["campaign", str(not_text), "--out", str(tmp_path / "o")]) == 2
    assert "<file>" in one_error_line(capsys)
    spec = tmp_path / "spec.yaml"
    spec.write_text(f"base: {not_text}\n")
    assert main(["campaign", str(spec), "--out", str(tmp_path / "o")]) == 2
    assert one_error_line(capsys).startswith("grind: config error: base:")


def test_a_typo_in_a_feature_key_names_the_typo_not_the_key_it_left_missing(tmp_path, capsys):
    f = tmp_path / "c.yaml"
    f.write_text("workpiece:\n  features:\n    - {kind: lump, center_mm: 15, heigth_mm: 1, width_mm: 10}\n")
    assert main(["analyze", str(f)]) == 2
    line = one_error_line(capsys)
    assert "workpiece.features.0.heigth_mm: unknown key" in line


def test_a_pair_given_one_value_says_how_many_it_needs(capsys):
    assert main(["analyze", CASE3, "--set", "arm.link_lengths_m=[0.4]"]) == 2
    line = one_error_line(capsys)
    assert "arm.link_lengths_m" in line and "2 items" in line and "[0.4]" in line


@pytest.mark.parametrize("argv", [
    ["sim", CASE3, "--no-plots", "--quiet", "--out"],
    ["sweep", CASE3, "--vary", "control.kn=1,2", "--quiet", "--out"],
    ["campaign", str(CONFIGS / "campaigns" / "industrial_force_limit.yaml"), "--samples", "1", "--out"],
    ["up", CASE3, "--out"],
    ["plant", "--config", CASE3, "--out"],
    ["controller", "--config", CASE3, "--out"],
])
def test_an_output_directory_that_is_a_file_exits_2_before_anything_runs(argv, tmp_path):
    taken = tmp_path / "a_file"
    taken.write_text("not a directory\n")
    # a process of its own: before the fix the daemons got as far as making their process real-time
    r = subprocess.run([sys.executable, "-m", "grind.cli", *argv, str(taken)], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1, r.stderr
    assert "--out" in err[0] and str(taken) in err[0]
    assert taken.read_text() == "not a directory\n"


def test_doctor_json_path_that_cannot_be_written_exits_2_before_measuring(tmp_path, capsys):
    taken = tmp_path / "a_file"
    taken.write_text("x\n")
    assert main(["doctor", "--seconds", "0.2", "--json", str(taken / "doctor.json")]) == 2
    line = one_error_line(capsys)
    assert "--json" in line and str(taken) in line


@pytest.mark.parametrize("content", ["[]", '{"measurements": {}}', '{"measurements": {"rate_hz": 1000}}',
                                     '{"measurements": []}'])
def test_doctor_from_a_file_that_is_not_a_doctor_record_exits_2(content, tmp_path, capsys):
    f = tmp_path / "m.json"
    f.write_text(content)
    assert main(["doctor", "--from", str(f)]) == 2
    line = one_error_line(capsys)
    assert "--from" in line and str(f) in line


def test_doctor_from_its_own_json_still_judges_it(capsys):
    """The check above refuses only what is not a record: a record --json wrote is judged again."""
    rc = main(["doctor", "--from", str(ROOT / "docs" / "runs" / "doctor_2026-12-17" / "quiet_force_limit.json")])
    out = capsys.readouterr().out
    assert rc == 0 and "1 kHz: TOO SLOW" in out


def test_up_says_why_a_process_stopped_when_it_ends_before_the_run(tmp_path):
    """A CAN channel that does not exist (or no CAN in this kernel at all): the plant cannot open its transport
    and ends with a fault. The user reads why on the terminal, not only in plant.log."""
    r = subprocess.run([sys.executable, "-m", "grind.cli", "up", CASE3, "--out", str(tmp_path / "o"), "--rerun", "off",
                        "--set", "transport.kind=can", "--set", "transport.can.channel=nocan9"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 3, r.stdout + r.stderr
    assert "up: plant: fault: cannot open the can transport" in r.stderr


class _ClosedPipe:
    """stdout of `grind ... | head -1` once head has gone."""

    def write(self, _text):
        raise BrokenPipeError(32, "Broken pipe")

    def flush(self):
        raise BrokenPipeError(32, "Broken pipe")


def test_output_into_a_closed_pipe_ends_quietly(monkeypatch, capsys):
    monkeypatch.setattr(sys, "stdout", _ClosedPipe())
    rc = main(["analyze", CASE3])
    assert rc == 141  # 128 + SIGPIPE, as a shell reports a process killed by it
    assert "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("content, says", [
    (None, "No such file or directory"),
    (b"s_mm,height_mm\n0,0\n1,abc\n", "bad row"),
    (b"s_mm,height_mm\n0,0\n", "at least two rows"),
    (b"\xff\xfe\x00\x01", "UTF-8"),
])
def test_a_sampled_profile_that_cannot_be_read_is_a_config_error(content, says, tmp_path, capsys):
    """kind: file reads its CSV when the config is loaded: a bad one exits 2 naming the key, before a run
    (or a live plant) starts, not with a traceback once the workpiece is built."""
    csv = tmp_path / "profile.csv"
    if content is not None:
        csv.write_bytes(content)
    cfg = tmp_path / "c.yaml"
    cfg.write_text("workpiece:\n  features:\n    - {kind: file, path: profile.csv}\n")
    assert main(["sim", str(cfg), "--out", str(tmp_path / "o"), "--no-plots", "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "workpiece.features.0.path" in line and says in line


@pytest.mark.parametrize("role", ["plant", "controller"])
def test_a_daemon_refused_its_key_says_so_in_one_line_and_writes_no_metrics(role, tmp_path):
    """A missing key file is found when the transport opens: exit 2 with the one line naming
    security.key_path, and no metrics file saying `ok` for a run that never started."""
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "grind.cli", role, "--config", CASE3, "--out", str(out),
                        "--set", f"security.key_path={tmp_path / 'no.key'}"], cwd=ROOT, capture_output=True,
                       text=True, timeout=120)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1, r.stderr
    assert "security.key_path" in err[0] and "no.key" in err[0]
    assert not (out / "plant_metrics.json").exists() and not (out / "metrics.json").exists()


def test_up_refuses_a_bad_rerun_or_duration_before_starting_anything(tmp_path, capsys):
    assert main(["up", CASE3, "--out", str(tmp_path / "o"), "--rerun", "bogus"]) == 2
    assert one_error_line(capsys).startswith("grind: config error: --rerun:")
    assert main(["up", CASE3, "--out", str(tmp_path / "o"), "--rerun", "connect", "foo"]) == 2
    assert one_error_line(capsys).startswith("grind: config error: telemetry")
    assert main(["up", CASE3, "--out", str(tmp_path / "o"), "--duration", "-1"]) == 2
    assert one_error_line(capsys).startswith("grind: config error: --duration:")
    assert not (tmp_path / "o" / "plant.log").exists()


def test_sweep_refuses_a_key_varied_twice_and_makes_no_folder_for_a_bad_grid(tmp_path, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", CASE3, "--vary", "control.kn=1,2", "--vary", "control.kn=3", "--out", str(out),
                 "--quiet"]) == 2
    line = one_error_line(capsys)
    assert "--vary" in line and "control.kn" in line and "twice" in line
    assert main(["sweep", CASE3, "--vary", "control.law=paper,nosuch", "--out", str(out), "--quiet"]) == 2
    assert "control.law" in one_error_line(capsys)
    assert not out.exists()


def test_can_budget_json_is_json_alone_on_stdout(capsys):
    assert main(["can-budget", CASE3, "--json"]) == 0
    captured = capsys.readouterr()
    rows = json.loads(captured.out)
    assert {r["layout"] for r in rows} >= {"classic", "fd"}
    assert "within budget" in captured.err
