"""Streamed outputs (hil_core.stream) and `grind report` (grind/report.py), without live processes.

The real daemons run in one process on a fake clock (tests/lockstep_pair.py) while their writer threads
stream to real files: what a kill -9 would leave is the directory as it stands at that moment (copied),
and `grind report` on that copy must give the metrics the daemons themselves write at a clean end.
The live kill -9 tests are in tests/test_records_kill.py.
"""

from __future__ import annotations

import filecmp
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIGS

from controller import records as crec
from grind.cli import main as grind_main
from grind.report import recompute_controller, recompute_plant
from hil_core.config_load import load_config
from hil_core.stream import TableStream, read_streamed_csv
from plant_emulator import records as prec
from tests.lockstep_pair import run_pair


class Table:
    """A producer as the records classes are: a preallocated table and a published row count."""

    def __init__(self, n: int, cols: int = 3):
        self.rows = np.full((n, cols), np.nan)
        self.n_rows = 0

    def add(self, *row) -> None:
        self.rows[self.n_rows] = row
        self.n_rows += 1


def approx_tree(x):
    """x with every float as pytest.approx: the series are stored at 9 significant digits (the times exactly),
    the metrics rounded to 6 decimals, so a recomputed figure may differ in its last digit."""
    if isinstance(x, dict):
        return {k: approx_tree(v) for k, v in x.items()}
    if isinstance(x, list):
        return [approx_tree(v) for v in x]
    return pytest.approx(x, rel=1e-6, abs=2e-6) if isinstance(x, float) else x


def wait_written(stream: TableStream, n: int, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while stream.written < n:
        assert time.monotonic() < deadline, (stream.written, n)
        time.sleep(0.01)


def test_the_stream_appends_within_its_period_holds_back_and_flushes_all_at_stop(tmp_path):
    t = Table(100)
    s = TableStream(tmp_path / "x.csv", ("t", "a", "seq"), ("%.9g", "%.9g", "%.17g"), t, hold_back=2,
                    period_s=0.05).start()
    try:
        for k in range(10):
            t.add(k * 0.001, k / 3.0, 2**40 + k)
        wait_written(s, 8)  # every row but the two held back, without the producer doing anything more
        time.sleep(3 * 0.05)
        assert s.written == 8
        cols, rows, torn = read_streamed_csv(tmp_path / "x.csv")
        assert cols == ("t", "a", "seq") and not torn and len(rows) == 8
        t.rows[7, 1] = -1.0  # a held-back row may still change: the file gets the new value
        t.rows[8, 1] = -2.0
    finally:
        s.stop()
    _, rows, _ = read_streamed_csv(tmp_path / "x.csv")
    assert len(rows) == 10 and rows[8, 1] == -2.0 and rows[7, 1] == pytest.approx(7 / 3.0)
    assert rows[9, 2] == 2**40 + 9  # sequence numbers exact (17 digits)
    assert s.flushes >= 3


def test_a_torn_last_line_is_dropped(tmp_path):
    p = tmp_path / "torn.csv"
    p.write_text("t,a\n0,1\n0.001,2\n0.002,")
    cols, rows, torn = read_streamed_csv(p)
    assert torn and rows.tolist() == [[0.0, 1.0], [0.001, 2.0]]
    p.write_text("t,a\n0,1\n0.001\n")  # a line cut at a field boundary, newline included by chance
    _, rows, torn = read_streamed_csv(p)
    assert torn and rows.tolist() == [[0.0, 1.0]]
    p.write_text("t,a\n")
    _, rows, torn = read_streamed_csv(p)
    assert not torn and rows.shape == (0, 2)


def config(*sets):
    return load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=2", "scenario.pass_duration_s=0.6",
                                                           *sets])


def test_what_a_kill_leaves_is_the_run_so_far_and_grind_report_recomputes_the_daemons_metrics(tmp_path):
    cfg = config()
    out, crash, end = tmp_path / "run", tmp_path / "crash", tmp_path / "end"
    crash_cycle = 1000  # in the second pass (600 cycles each)

    def before_cycle(k, plant, ctrl):
        if k == 0:
            plant.out = ctrl.out = out
            plant.begin_records(), ctrl.begin_records()
        if k == crash_cycle:
            # the loop stands still here (a kill -9 would leave this): within the writer's period the files
            # hold every row but the held-back ones
            wait_written(plant.rec.stream, plant.rec.n_rows - plant.rec.stream.hold_back)
            wait_written(ctrl.rec.stream, ctrl.rec.n_rows - 1)
            # and a profile snapshot (every 4th flush) begun after the loop stopped: the pass so far
            n0, deadline = plant.rec.profile_snapshots, time.monotonic() + 60.0
            while plant.rec.profile_snapshots < n0 + 2:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            shutil.copytree(out, crash)

    run = run_pair(cfg, before_cycle=before_cycle)
    plant, ctrl = run.plant, run.controller
    assert plant.status == "ok" and ctrl.status == "ok"
    plant.end_records(), ctrl.end_records()
    shutil.copytree(out, end)  # killed after the loop, before the outputs: every row streamed
    plant.write_outputs(), ctrl.write_outputs()
    # the streamed files are the final ones, byte for byte (nothing came late in this clean run)
    for name in (prec.TIMESERIES_FILE, crec.TIMESERIES_FILE, prec.PROFILE_FILE):
        assert filecmp.cmp(end / name, out / name, shallow=False), name

    # grind report on the image of the end: the daemons' own pass metrics exactly
    pm, cm = (json.loads((out / f).read_text()) for f in (prec.METRICS_FILE, crec.METRICS_FILE))
    rp, rc = recompute_plant(end), recompute_controller(end)
    assert rp["passes"] == approx_tree(pm["passes"]) and len(pm["passes"]) == 2
    assert rc["passes"] == approx_tree(cm["passes"])
    assert rp["sim_time_s"] == pm["sim_time_s"] and rc["sim_time_s"] == cm["sim_time_s"]
    assert rp["fn_true_max_N"] == pytest.approx(pm["fn_true_max_N"], rel=1e-8)
    assert rp["recomputed"]["notes"] == [] and rp["status"].startswith("did not end cleanly")

    # the image of the kill: the rows so far, exactly as in memory, and the profile of the pass so far
    _, rows, torn = read_streamed_csv(crash / prec.TIMESERIES_FILE)
    hold = int(round(prec.ROWS_HELD_BACK_S / cfg.control.period_s))
    assert not torn and len(rows) == crash_cycle - hold
    np.testing.assert_allclose(rows, plant.rec.rows[: len(rows)], rtol=1e-8, atol=1e-12)
    _, crows, _ = read_streamed_csv(crash / crec.TIMESERIES_FILE)
    np.testing.assert_allclose(crows, ctrl.rec.rows[: len(crows)], rtol=1e-8, atol=1e-12)
    assert len(crows) >= len(rows)
    names, prof, _ = read_streamed_csv(crash / prec.PROFILE_FILE)
    assert names == ("s_mm", "initial_mm", "after_pass1_mm")  # the pass done
    names, cur, _ = read_streamed_csv(crash / prec.PROFILE_CURRENT_FILE)
    assert names == ("s_mm", "after_pass2_mm")  # and the pass so far
    final_prof = np.genfromtxt(out / prec.PROFILE_FILE, delimiter=",", names=True)
    np.testing.assert_allclose(prof[:, 2], final_prof["after_pass1_mm"], rtol=1e-6)
    cut_so_far = prof[:, 2] - cur[:, 1]
    assert cut_so_far.max() > 0.0  # the second pass had cut by then
    assert (cur[:, 1] >= final_prof["after_pass2_mm"] - 1e-6).all()  # and not more than by its end
    assert not (out / prec.PROFILE_CURRENT_FILE).exists()  # at the clean end every pass is in the profile

    # `grind report` on the kill image: both metrics written, marked, the first pass as the daemons had it
    assert grind_main(["report", str(crash), "--no-plots"]) == 0
    kp, kc = (json.loads((crash / f).read_text()) for f in (prec.METRICS_FILE, crec.METRICS_FILE))
    for m in (kp, kc):
        assert m["recomputed"]["by"] == "grind report" and "did not end cleanly" in m["status"]
        assert len(m["passes"]) == 2
    assert kp["passes"][0] == approx_tree(pm["passes"][0]) and kc["passes"][0] == approx_tree(cm["passes"][0])
    assert kp["recomputed"]["rows"] == crash_cycle - hold
    assert kp["sim_time_s"] == pytest.approx((crash_cycle - hold) * cfg.control.period_s)


def test_grind_report_on_a_directory_without_a_run_exits_2(tmp_path, capsys):
    assert grind_main(["report", str(tmp_path)]) == 2
    assert "RUN_DIR" in capsys.readouterr().err
    assert grind_main(["report", str(tmp_path / "missing")]) == 2


def test_a_clean_run_is_kept_and_said_so(tmp_path, capsys):
    d = Path(tmp_path)
    (d / crec.TIMESERIES_FILE).write_text(",".join(crec.TIMESERIES_COLUMNS) + "\n")
    (d / crec.METRICS_FILE).write_text(json.dumps({"status": "ok", "passes": [], "transport": {}}))
    assert grind_main(["report", str(d)]) == 0
    assert "ended cleanly, metrics.json is the daemon's own" in capsys.readouterr().out
    assert json.loads((d / crec.METRICS_FILE).read_text()) == {"status": "ok", "passes": [], "transport": {}}


def test_report_on_an_offline_sim_folder_says_it_is_an_offline_run(tmp_path, capsys):
    out = tmp_path / "sim"
    assert grind_main(["sim", str(CONFIGS / "paper_case2_lump_0p1mm.yaml"), "--out", str(out), "--no-plots",
                       "--quiet", "--set", "scenario.passes=1"]) == 0
    before = (out / crec.METRICS_FILE).read_text()
    capsys.readouterr()
    assert grind_main(["report", str(out)]) == 0
    said = capsys.readouterr().out
    assert f"{out}: an offline run (grind sim): metrics.json is its own" in said, said
    assert "daemon" not in said.splitlines()[0], said
    assert (out / crec.METRICS_FILE).read_text() == before  # nothing recomputed


def test_a_restarted_serving_plant_numbers_its_sessions_after_the_ones_on_disk(tmp_path):
    """systemd restarts a serving plant into the same run directory: its sessions go to new directories,
    and nothing an earlier plant process wrote is overwritten."""
    from hil_core.config_load import load_config
    from plant_emulator.daemon import PlantDaemon

    cfg = load_config(CONFIGS / "paper_case3_lump_1mm.yaml", ["plant.serve=true"])
    first = PlantDaemon(cfg, tmp_path)
    # before its first controller: the directory that session will write (an empty run directory: from 1 on),
    # the number its heartbeats announce
    assert first.session_dir().name == "session-0001" and first.session_number() == 1
    (tmp_path / "session-0001").mkdir()
    (tmp_path / "session-0007").mkdir()
    (tmp_path / "session-notes").mkdir()  # not a session directory
    restarted = PlantDaemon(cfg, tmp_path)
    assert restarted.session_dir().name == "session-0008" and restarted.session_number() == 8
    one_shot = PlantDaemon(load_config(CONFIGS / "paper_case3_lump_1mm.yaml"), tmp_path)
    assert one_shot.session_dir() == tmp_path


def test_report_after_a_recompute_does_not_call_the_recomputed_metrics_the_daemons_own(tmp_path):
    """grind up recomputes a killed side's metrics at its end; a later `grind report` must still say that
    side did not end cleanly, not that the file is the daemon's own."""
    from grind.report import recompute_missing

    (tmp_path / crec.TIMESERIES_FILE).write_text("t_s\n0.0\n")
    (tmp_path / crec.METRICS_FILE).write_text(json.dumps(
        {"status": "did not end cleanly (metrics recomputed by grind report from the streamed files)",
         "recomputed": {"rows": 2046, "t_last_s": 2.046, "notes": [], "torn_last_line_dropped": False}}))
    (tmp_path / prec.TIMESERIES_FILE).write_text("t_s\n0.0\n")
    (tmp_path / prec.METRICS_FILE).write_text(json.dumps({"status": "ok"}))
    lines = recompute_missing(tmp_path, plots=False)
    assert any("controller: did not end cleanly" in x and "recomputed" in x and "2046 rows" in x for x in lines), lines
    assert any("plant: ended cleanly" in x for x in lines), lines
    assert not any("controller: ended cleanly" in x for x in lines), lines


def test_the_plant_session_a_heartbeat_announces_and_where_the_controller_writes_it(tmp_path):
    """A serving plant's heartbeat says {"session": N}; anything else there (a one-shot plant says nothing,
    classic CAN carries no extras) leaves the controller in its output directory. The run paired with
    session N writes into session-000N/, and never over a controller run already there."""
    assert crec.plant_session({"session": 3}) == 3
    for extra in ({}, {"session": 0}, {"session": -1}, {"session": True}, {"session": "3"}, {"session": 3.0},
                  {"session": 10**6}, {"session": None}, None, []):
        assert crec.plant_session(extra) is None, extra
    assert crec.plant_session({"session": 10**6 - 1}) == 10**6 - 1

    d = crec.session_run_dir(tmp_path, 3)
    assert d == tmp_path / "session-0003"
    d.mkdir()
    (d / "plant_config.json").write_text("{}")  # the plant's files of that session: the same directory
    assert crec.session_run_dir(tmp_path, 3) == d
    (d / crec.TIMESERIES_FILE).write_text("t\n")  # a controller's run already there (it died unpaired)
    d2 = crec.session_run_dir(tmp_path, 3)
    assert d2 == tmp_path / "session-0003-2"
    d2.mkdir()
    (d2 / crec.CONFIG_FILE).write_text("{}")
    assert crec.session_run_dir(tmp_path, 3) == tmp_path / "session-0003-3"
    assert crec.session_run_dir(tmp_path, 4) == tmp_path / "session-0004"


def test_a_run_in_the_directory_of_one_that_did_not_end_moves_its_files_aside_for_grind_report(tmp_path):
    """Where the controller learns no session number (a one-shot plant; CAN, whose heartbeats carry no
    extras), it writes into the output directory itself: a run that begins where a killed run left its
    config.json and streamed timeseries.csv (no metrics.json) moves them into unfinished-0001/ first, as they
    were, and `grind report` recomputes them there; the files of a run that ended are replaced as before."""
    cfg = config()
    out = tmp_path / "run"

    def run(write_outputs: bool):
        def before_cycle(k, plant, ctrl):
            if k == 0:
                plant.out, ctrl.out = tmp_path / "plant", out
                plant.begin_records(), ctrl.begin_records()

        r = run_pair(cfg, cycles=300, before_cycle=before_cycle)
        r.plant.end_records(), r.controller.end_records()
        if write_outputs:
            r.controller.write_outputs()
        return r.controller

    run(write_outputs=False)  # killed after its loop: streamed files, no metrics.json
    killed = {name: (out / name).read_bytes() for name in (crec.CONFIG_FILE, crec.TIMESERIES_FILE)}
    n_killed = len(read_streamed_csv(out / crec.TIMESERIES_FILE)[1])
    assert n_killed > 200
    ctrl = run(write_outputs=True)  # the next run, into the same directory, ends cleanly
    kept = out / "unfinished-0001"
    assert {name: (kept / name).read_bytes() for name in killed} == killed
    assert not (kept / crec.METRICS_FILE).exists()
    assert json.loads((out / crec.METRICS_FILE).read_text())["status"] == ctrl.status
    assert grind_main(["report", str(out), "--no-plots"]) == 0
    m = json.loads((kept / crec.METRICS_FILE).read_text())
    assert "did not end cleanly" in m["status"] and m["recomputed"]["rows"] == n_killed
    run(write_outputs=True)  # after a run that ended: replaced, nothing more kept
    assert sorted(p.name for p in out.glob("unfinished-*")) == ["unfinished-0001"]
    assert crec.keep_unfinished(tmp_path / "empty") is None


class _Wire:
    """A transport stand-in for the controller's handshake: recv() hands out the queued messages in order."""

    carries_heartbeat_extras = True

    def __init__(self, messages):
        self.messages = list(messages)

    def wait_for_peer(self, timeout_s):
        return True

    def send(self, msg):
        pass

    def recv(self, timeout_s):
        return self.messages.pop(0) if self.messages else None


@pytest.mark.parametrize("first", ["heartbeat", "state"])
def test_the_controllers_handshake_takes_the_session_the_serving_plant_announces(tmp_path, first):
    """Whether the handshake ends on the plant's heartbeat or on its first state (a plant that paired on our
    heartbeat before we heard its own), the run's directory is the announced session's, chosen before any
    file is written; the newest state is kept for the loop. A plant that announces nothing: the directory."""
    from controller.daemon import ControllerDaemon
    from protocol.messages import STATUS_OK, STATUS_RUNNING, Heartbeat, JointState

    def state(seq):
        return JointState(1, seq, 0, 0, (0.0, 0.0), (0.0, 0.0), (0.0, 0.0))

    def heartbeat(status, extra):
        return Heartbeat(1, 0, 0, 1, status, extra=extra)

    for extra, where in (({"session": 7, "status": "ok"}, tmp_path / "session-0007"), ({"status": "ok"}, tmp_path)):
        ctrl = ControllerDaemon(config(), tmp_path)
        wire = ([heartbeat(STATUS_OK, extra), state(1)] if first == "heartbeat"
                else [state(1), state(2), heartbeat(STATUS_RUNNING, extra), state(3)])
        ctrl.transport = _Wire(wire)
        assert ctrl.handshake()
        assert ctrl.out == where and ctrl.plant_session == extra.get("session")
        assert not any(tmp_path.iterdir())  # nothing written yet: the records begin after the handshake
        if first == "state":
            assert ctrl.pending_state.seq == 2 and ctrl.transport.messages == [wire[-1]]
