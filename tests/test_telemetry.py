"""Telemetry: two processes, one recording; values round-trip; drop-on-full never blocks."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import free_port, wait_for_port
from pydantic import ValidationError

from hil_core.telemetry import (
    Telemetry,
    TelemetryConfig,
    merge_rrd,
    new_recording_id,
    read_rrd_entities,
    read_rrd_scalars,
    rerun_cli,
)

REPO = Path(__file__).resolve().parents[1]
N_ROWS = 300

# Each process logs deterministic values so the test can recompute what it expects to read back.
WORKER = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from hil_core.telemetry import Telemetry, TelemetryConfig
    process, cfg_json, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    tel = Telemetry(TelemetryConfig.model_validate_json(cfg_json), process)
    for i in range(n):
        t = i * 1e-3
        if process == "plant":
            tel.log("plant/force", t, {"Fn": 50.0 + np.sin(0.01 * i), "Ft": 0.3 * i})
            tel.log("plant/tool", t, {"x": 0.001 * i, "y": -0.002 * i})
            tel.log_arm(t, [[0.0, 0.0], [0.4, 0.3], [0.8, 0.1 + 0.001 * i]], (0.8, 0.05), 0.05)
        else:
            tel.log("controller/force", t, {"Fn_measured": 49.0 + np.cos(0.01 * i), "F_nmax": 150.0})
            tel.log("controller/tau_p", t, (1.5 * i, -2.5 * i))
            tel.log("controller/timing", t, np.array([10.0 + i % 7]))
        if i % 50 == 0:
            tel.log_surface("after", np.linspace(0.0, 0.1, 20), np.full(20, -0.01 * i), t_s=t)
    tel.close()
    s = tel.stats()
    print(json.dumps({"rows_sent": s.rows_sent, "drops": s.drops, "sink_errors": s.sink_errors}))
    """
)


def expected(process: str, n: int) -> dict[str, np.ndarray]:
    i = np.arange(n, dtype=np.float64)
    if process == "plant":
        return {
            "plant/force/Fn": 50.0 + np.sin(0.01 * i),
            "plant/force/Ft": 0.3 * i,
            "plant/tool/x": 0.001 * i,
            "plant/tool/y": -0.002 * i,
        }
    return {
        "controller/force/Fn_measured": 49.0 + np.cos(0.01 * i),
        "controller/force/F_nmax": np.full(n, 150.0),
        "controller/tau_p/0": 1.5 * i,
        "controller/tau_p/1": -2.5 * i,
        "controller/timing/0": 10.0 + i % 7,
    }


# The telemetry process imports rerun-sdk before it drains the ring: seconds on a loaded 2-vCPU host (8.8 s
# seen at load 17), so close() may wait longer than its 5 s default here. These tests check what is
# written, not how fast.
LOADED_HOST_CLOSE_S = 90.0


def rerun_env(tmp_path: Path) -> dict[str, str]:
    """Environment for rerun processes: private config dirs with analytics off."""
    env = dict(os.environ)
    env["XDG_CONFIG_HOME"] = str(tmp_path / "xdg_config")
    env["XDG_DATA_HOME"] = str(tmp_path / "xdg_data")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    subprocess.run([*rerun_cli(), "analytics", "disable"], env=env,
                   capture_output=True, check=True, timeout=30)
    return env


def run_workers(cfg: TelemetryConfig, env: dict[str, str], n: int = N_ROWS) -> dict[str, str]:
    procs = {
        p: subprocess.Popen([sys.executable, "-c", WORKER, p, cfg.model_dump_json(), str(n)], env=env,
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for p in ("plant", "controller")
    }
    out = {}
    for p, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 0, f"{p} failed: {stderr[-2000:]}"
        out[p] = stdout.strip().splitlines()[-1]
    return out


def assert_both_processes(path: Path, recording_id: str, n: int = N_ROWS) -> None:
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")  # `rerun --save` killed: no footer
        recordings = RrdReader(str(path)).recordings()
    assert [r.recording_id for r in recordings] == [recording_id]
    scalars = read_rrd_scalars(path)
    t_expected = np.arange(n) * 1e-3
    for process in ("plant", "controller"):
        for entity, values in expected(process, n).items():
            assert entity in scalars, f"{entity} missing; have {sorted(scalars)}"
            t, v = scalars[entity]
            np.testing.assert_allclose(t, t_expected, rtol=0, atol=1e-9)  # stored as integer ns
            np.testing.assert_array_equal(v, values)
    entities = read_rrd_entities(path)
    assert {"plant/arm/links", "plant/arm/joints", "plant/arm/wheel", "plant/surface/after"} <= entities


def test_two_processes_save_then_merge_into_one_rrd(tmp_path: Path) -> None:
    env = rerun_env(tmp_path)
    rid = new_recording_id()
    cfg = TelemetryConfig(sink="save", path=str(tmp_path / "tel_{process}.rrd"), recording_id=rid,
                          close_timeout_s=LOADED_HOST_CLOSE_S)
    run_workers(cfg, env)
    parts = [tmp_path / "tel_plant.rrd", tmp_path / "tel_controller.rrd"]
    # Each part alone holds only its own process's series.
    assert not any(e.startswith("controller/") for e in read_rrd_scalars(parts[0]))
    assert not any(e.startswith("plant/") for e in read_rrd_scalars(parts[1]))
    merged = merge_rrd(parts, tmp_path / "run.rrd")
    assert_both_processes(merged, rid)


def _footer_warnings(path: Path) -> list[str]:
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        RrdReader(str(path)).recordings()
    return [str(w.message) for w in caught if "footer" in str(w.message)]


def test_without_footer_the_parts_hold_everything_and_the_merge_has_one(tmp_path: Path) -> None:
    """rrd_footer=false (what grind up sets): no chunk manifest in the per-process files (the SDK would keep
    it in memory for the whole run), every value still in them, and the merged file ends with a footer."""
    env = rerun_env(tmp_path)
    rid = new_recording_id()
    cfg = TelemetryConfig(sink="save", path=str(tmp_path / "nf_{process}.rrd"), recording_id=rid,
                          rrd_footer=False, close_timeout_s=LOADED_HOST_CLOSE_S)
    run_workers(cfg, env)
    parts = [tmp_path / "nf_plant.rrd", tmp_path / "nf_controller.rrd"]
    for part in parts:
        assert _footer_warnings(part), f"{part.name} has a footer"
    merged = merge_rrd(parts, tmp_path / "run.rrd")
    assert _footer_warnings(merged) == []
    assert_both_processes(merged, rid)


def test_two_processes_connect_to_one_local_server_that_saves(tmp_path: Path) -> None:
    """The live variant: a headless `rerun --serve-grpc --bind 127.0.0.1 --save` records both."""
    env = rerun_env(tmp_path)
    port = free_port()
    out = tmp_path / "server.rrd"
    server = subprocess.Popen(
        [*rerun_cli(), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
         "--save", str(out)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        wait_for_port(port, 20.0)
        rid = new_recording_id()
        cfg = TelemetryConfig(sink="connect", url=f"rerun+http://127.0.0.1:{port}/proxy", recording_id=rid,
                              close_timeout_s=LOADED_HOST_CLOSE_S)
        run_workers(cfg, env)
        # Both clients flushed and disconnected; the server writes as data arrives. Poll for it.
        deadline = time.monotonic() + 20.0
        while True:
            try:
                assert_both_processes(out, rid)
                break
            except (AssertionError, OSError, ValueError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.5)
    finally:
        server.terminate()
        server.wait(10)






def test_drop_on_full_counts_drops_and_never_blocks(tmp_path: Path) -> None:
    # The telemetry process drains once per flush period (10 s): until close() the tiny ring stays full.
    cfg = TelemetryConfig(sink="save", path=str(tmp_path / "tiny_{process}.rrd"), queue_cycles=8,
                          close_timeout_s=LOADED_HOST_CLOSE_S,
                          flush_period_s=10.0, recording_id="drop-test")
    tel = Telemetry(cfg, "controller")
    durations = []
    results = []
    for i in range(200):
        t0 = time.perf_counter()
        results.append(tel.log("controller/force", i * 1e-3, {"Fn_measured": float(i)}))
        durations.append(time.perf_counter() - t0)
    assert results[:8] == [True] * 8 and not any(results[8:])
    stats = tel.stats()
    assert stats.drops == {"controller/force": 192}
    assert stats.queue_len == 8
    # Generous bound (a blocking queue would wait for the 10 s flush period).
    assert max(durations) < 0.05
    t0 = time.monotonic()
    tel.close()
    assert time.monotonic() - t0 < cfg.close_timeout_s + 1.0
    assert tel.stats().rows_sent == {"controller/force": 8}
    t, v = read_rrd_scalars(tmp_path / "tiny_controller.rrd")["controller/force/Fn_measured"]
    np.testing.assert_array_equal(v, np.arange(8.0))  # the first 8 rows were kept, later ones dropped


def test_bad_input_never_raises_and_is_counted(tmp_path: Path) -> None:
    cfg = TelemetryConfig(sink="save", path=str(tmp_path / "bad_{process}.rrd"), recording_id="bad",
                          close_timeout_s=LOADED_HOST_CLOSE_S)
    with Telemetry(cfg, "plant") as tel:
        assert tel.log("plant/force", 0.0, 12345) is False  # not iterable: caller error
        assert tel.log("plant/force", 0.0, {"Fn": "not a number"}) is False  # cannot be packed: caller error
        assert tel.log_arm(0.0, [[0.0, 0.0, 0.0]]) is False  # odd shape
        assert tel.log_surface("sideways", [0.0], [0.0]) is False  # type: ignore[arg-type]
        assert tel.log("plant/force", float("nan"), {"Fn": 3.0}) is True  # rejected by the sender: no time
        assert tel.log("plant/force", 1e-3, {"Fn": 7.0}) is True
    stats = tel.stats()
    assert stats.caller_errors == 4
    assert stats.rejected == 1
    assert stats.rows_sent == {"plant/force": 1}
    t, v = read_rrd_scalars(tmp_path / "bad_plant.rrd")["plant/force/Fn"]
    np.testing.assert_array_equal(v, [7.0])


def test_decimate_keeps_every_nth_call(tmp_path: Path) -> None:
    cfg = TelemetryConfig(sink="save", path=str(tmp_path / "dec_{process}.rrd"), recording_id="dec",
                          close_timeout_s=LOADED_HOST_CLOSE_S,
                          decimate={"plant/tool": 5})
    with Telemetry(cfg, "plant") as tel:
        for i in range(100):
            tel.log("plant/tool", i * 1e-3, (float(i),))
            tel.log("plant/force", i * 1e-3, {"Fn": float(i)})
    data = read_rrd_scalars(tmp_path / "dec_plant.rrd")
    np.testing.assert_array_equal(data["plant/tool/0"][1], np.arange(0.0, 100.0, 5.0))
    assert data["plant/force/Fn"][1].size == 100
    assert tel.stats().drops == {}


def test_off_sink_is_a_no_op(tmp_path: Path) -> None:
    tel = Telemetry(TelemetryConfig(sink="off", path=str(tmp_path / "x_{process}.rrd")), "plant")
    assert tel.log("plant/force", 0.0, {"Fn": 1.0}) is False
    tel.close()
    assert not list(tmp_path.iterdir())
    assert tel.stats().total_rows_sent == 0


def test_config_is_validated() -> None:
    with pytest.raises(ValidationError):
        TelemetryConfig(url="rerun+http://10.1.2.3:9876/proxy")  # not loopback
    TelemetryConfig(url="rerun+http://10.1.2.3:9876/proxy", allow_remote_viewer=True)
    with pytest.raises(ValidationError):
        TelemetryConfig(url="http://127.0.0.1:9876/")
    with pytest.raises(ValidationError):
        TelemetryConfig(decimate={"plant/arm": 0})
    with pytest.raises(ValidationError):
        TelemetryConfig(queue_cycles=0)
    with pytest.raises(ValidationError):
        TelemetryConfig(path="x_{pid}.rrd")
    with pytest.raises(ValidationError):
        TelemetryConfig(recording_id="has spaces")
    with pytest.raises(ValidationError):
        TelemetryConfig(sinks="save")  # extra key
    with pytest.raises(ValidationError, match="rrd_footer"):
        TelemetryConfig(rrd_footer="sometimes")
    assert TelemetryConfig().path_for("plant") == Path("telemetry_plant.rrd")


def test_unreachable_viewer_never_blocks_the_caller_and_close_is_bounded() -> None:
    # Nothing listens on this port: rerun's connect/disconnect each wait seconds inside the worker.
    cfg = TelemetryConfig(sink="connect", url=f"rerun+http://127.0.0.1:{free_port()}/proxy",
                          recording_id="unreachable", queue_cycles=100, close_timeout_s=1.0)
    tel = Telemetry(cfg, "controller")
    worst_s = 0.0
    for i in range(500):
        t0 = time.perf_counter()
        tel.log("controller/force", i * 1e-3, {"Fn_measured": float(i)})
        worst_s = max(worst_s, time.perf_counter() - t0)
    assert worst_s < 0.05  # generous; a blocking sender would stall for seconds
    stats = tel.stats()
    # Every call is accounted for; the worker is still importing/connecting, so most were dropped.
    assert stats.drops.get("controller/force", 0) + stats.queue_len + stats.total_rows_sent == 500
    assert stats.drops.get("controller/force", 0) >= 300
    t0 = time.monotonic()
    tel.close()
    assert time.monotonic() - t0 < cfg.close_timeout_s + 1.0
    assert tel.log("controller/force", 1.0, {"Fn_measured": 1.0}) is False  # closed: refused, no raise


def test_grind_sim_records_the_same_entities_as_the_live_processes(tmp_path):
    """`grind sim --rerun save`: one .rrd with every entity the offline layout names (no empty view, desired
    x included), the blueprint, one timeline (plant_time), and no -1000 mm placeholders."""
    import json

    from rerun.chunk import RrdReader

    from grind.cli import main
    from hil_core.blueprint import blueprint_entities
    from hil_core.telemetry import TIMELINE, read_rrd_entities, read_rrd_scalars, read_rrd_timelines

    cfg = str(Path(__file__).resolve().parent.parent / "configs" / "paper_case2_lump_0p1mm.yaml")
    out = tmp_path / "o"
    assert main(["sim", cfg, "--out", str(out), "--quiet", "--no-plots", "--rerun", "save"]) == 0
    rrd = out / "recording.rrd"
    ents = read_rrd_entities(rrd)
    missing = blueprint_entities(live=False) - ents
    assert not missing, sorted(missing)
    assert "controller/tool/desired_x" in ents and "plant/arm/links" in ents
    assert read_rrd_timelines(rrd) == {TIMELINE}
    assert len(RrdReader(str(rrd)).blueprints()) == 1
    m = json.loads((out / "metrics.json").read_text())
    sc = read_rrd_scalars(rrd)
    t, fn = sc["plant/force/Fn"]
    assert abs(float(np.max(fn)) - m["fn_max_N"]) < 0.5  # sampled series vs sub-step peak
    assert len(t) == round(m["sim_time_s"] / m["control_period_s"])
    _, h = sc["plant/surface_mm"]
    assert 0 < len(h) < len(t) and h.min() > -100.0  # over the air: left out
    _, xd = sc["controller/tool/desired_x"]
    assert np.allclose(xd, 0.600145)
    assert main(["sim", cfg, "--out", str(out), "--rerun", "bogus"]) == 2


# ---- the telemetry process: its own scheduling, its end, the file's footer ------------------------------

PARENT = textwrap.dedent(
    """
    import os, sys, time
    from hil_core.telemetry import Telemetry, TelemetryConfig
    rt = False
    try:  # as a real-time daemon would be: FIFO and pinned, before the telemetry starts
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        rt = True
    except OSError:
        pass
    os.sched_setaffinity(0, {0})
    tel = Telemetry(TelemetryConfig(sink="save", path=sys.argv[1], recording_id="kill9"), "plant")
    assert tel.wait_ready(30.0)
    for i in range(500):
        tel.log("plant/force", i * 1e-3, {"Fn": float(i)})
    print(tel.sender_pid, int(rt), flush=True)
    time.sleep(60)  # killed here
    """
)


def _ended(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")  # reparented zombie: ended
    except FileNotFoundError:
        return True


def test_sender_process_drops_rt_settings_and_survives_kill9_of_the_daemon(tmp_path: Path) -> None:
    """The sender does not keep the daemon's SCHED_FIFO or CPU pinning; when the daemon is killed with
    SIGKILL it notices (EOF on its control pipe), sends what was in the ring and writes the footer."""
    import warnings

    from rerun.chunk import RrdReader

    rrd = tmp_path / "kill9.rrd"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(rrd)], cwd=REPO, stdout=subprocess.PIPE,
                              text=True, env=dict(os.environ, PYTHONPATH=str(REPO)))
    try:
        line = parent.stdout.readline().split()
        assert line, "the parent did not start"
        pid, rt = int(line[0]), bool(int(line[1]))
        assert os.sched_getscheduler(pid) == os.SCHED_OTHER
        if os.cpu_count() and os.cpu_count() > 1:
            assert len(os.sched_getaffinity(pid)) > 1, os.sched_getaffinity(pid)
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 20.0
        while not _ended(pid):
            assert time.monotonic() < deadline, "the telemetry process outlived its daemon"
            time.sleep(0.1)
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait(10)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        RrdReader(str(rrd)).recordings()
    assert not [w for w in caught if "footer" in str(w.message)], [str(w.message) for w in caught]
    t, v = read_rrd_scalars(rrd)["plant/force/Fn"]
    np.testing.assert_array_equal(v, np.arange(500.0))  # every row of the ring reached the file
    print(f"sender {pid}: SCHED_OTHER on {len(os.sched_getaffinity(pid)) if not _ended(pid) else 'all'} CPUs; "
          f"daemon was FIFO: {rt}")


def test_log_call_cost_is_a_few_microseconds(tmp_path: Path) -> None:
    """A daemon-sized row (23 keys) costs microseconds: packing into the ring, no Python thread behind it.
    Generous bound (a loaded 2-vCPU VM); the figure itself is in the README."""
    import timeit

    cfg = TelemetryConfig(sink="save", path=str(tmp_path / "cost_{process}.rrd"), recording_id="cost",
                          queue_cycles=1_000_000, ring_kib=65536)
    with Telemetry(cfg, "controller") as tel:
        assert tel.wait_ready(30.0)
        row = {f"key/{j}": float(j) for j in range(23)}
        per_call_us = min(timeit.repeat(lambda: tel.log("controller", 0.5, row), number=5000, repeat=5)) / 5000 * 1e6
    print(f"log() of a 23-key row: {per_call_us:.2f} us (best of 5 x 5000)")
    assert per_call_us < 30.0
    assert tel.stats().total_drops == 0 and tel.stats().rows_sent == {"controller": 25000}
