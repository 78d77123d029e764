"""`grind campaign`: the spec (distributions clipped to the config model's ranges, cases x grid, safe
criteria), bad specs (one line naming the key, exit 2), draws reproducible from their seed bit for bit,
the Wilson interval, and the real engine: a `dask scheduler` and two `dask worker` processes on 127.0.0.1
(the CLI of the distributed package), a campaign on them, one worker killed mid-campaign, and --resume
after the campaign itself was killed with SIGKILL.
"""

from __future__ import annotations

import json
import math
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from grind.campaign_spec import (
    METRICS,
    Criterion,
    SpecError,
    clip_to_range,
    key_info,
    load_spec,
    yaml_value,
)
from grind.cli import main
from hil_core.config_load import load_config

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / "configs" / "case3_1khz_force_limit.yaml"
DASK = Path(sys.executable).parent / "dask"
# a short part (12 mm, 0.9 s per pass): about 0.05 s of wall time per run
SHORT = {"scenario.passes": 1, "workpiece.length_mm": 12, "workpiece.features.0.center_mm": 6,
         "workpiece.features.0.width_mm": 4, "workpiece.features.0.edge_mm": 1}
N_KILL = 24  # draws of the kill tests: rows arrive over a second or more, the kill lands mid-campaign
CRITERIA = {"peak": "fn_max_N <= 1.03 * F_nmax_N", "nominal": "abs(fn_nominal_N - 60) <= 3",
            "gouge": "gouge_max_mm <= 0.05"}


def write_spec(tmp_path: Path, name: str = "spec.yaml", **over) -> Path:
    spec = {"name": "t", "base": str(BASE), "seed": 11, "samples": 4, "set": dict(SHORT),
            "vary": {"plant.sensor.bias_N.0": "normal(0, 0.5)", "plant.sensor.noise_std_N": "uniform(0.1, 0.45)",
                     "plant.sensor.lowpass_hz": "loguniform(100, 450)",
                     "plant.command_delay_cycles": "choice([1, 2])",
                     "control.nominal_arm.link_masses_kg.0": "normal(2.0, 0.2)"},
            "criteria": dict(CRITERIA)}
    for k, v in over.items():
        if v is None:
            spec.pop(k, None)
        else:
            spec[k] = v
    p = tmp_path / name
    p.write_text(yaml.safe_dump(spec, sort_keys=False))
    return p


# ---------------------------------------------------------------- the spec

def test_metric_list_is_the_simulators():
    from grind.sim import simulate

    cfg = load_config(BASE, [f"{k}={v}" for k, v in SHORT.items()] + ["scenario.pass_duration_s=0.2"])
    assert set(simulate(cfg).metrics["passes"][0]) == set(METRICS)


def test_spec_reads_ranges_from_the_config_model(tmp_path):
    spec = load_spec(write_spec(tmp_path, grid={"control.law": ["paper", "force_limit"]},
                                cases={"lump": {}, "pit": {"workpiece.features": [
                                    {"kind": "pit", "center_mm": 6, "depth_mm": 0.5, "width_mm": 4}]}}))
    assert [c.name for c in spec.cases] == ["lump/law=paper", "lump/law=force_limit", "pit/law=paper",
                                            "pit/law=force_limit"]
    noise = spec.vary["plant.sensor.noise_std_N"].info
    assert (noise.kind, noise.lo, noise.lo_open, noise.hi) == ("float", 0.0, False, 1000.0)
    lp = spec.vary["plant.sensor.lowpass_hz"].info
    assert (lp.lo, lp.lo_open, lp.nullable) == (0.0, True, True)
    delay = spec.vary["plant.command_delay_cycles"].info
    assert (delay.kind, delay.lo, delay.hi) == ("int", 0, 20)
    # a tuple element sets its whole tuple; a key in the null nominal_arm sets the section
    assert spec.vary["plant.sensor.bias_N.0"].info.emit_at == "plant.sensor.bias_N"
    mass = spec.vary["control.nominal_arm.link_masses_kg.0"].info
    assert (mass.emit_at, mass.lo, mass.lo_open, mass.hi) == ("control.nominal_arm", 0.0, True, 500.0)
    # a key inside a case's feature: that feature's model
    pit = key_info(spec.base_configs["pit/law=paper"], "workpiece.features.0.depth_mm")
    assert (pit.lo, pit.lo_open, pit.hi) == (0.0, True, 50.0)


def test_distributions_clip_to_the_keys_range():
    from grind.campaign_spec import KeyInfo, parse_distribution

    d = parse_distribution("plant.sensor.noise_std_N", "normal(0.1, 1.0)", "vary.x")
    d.info = KeyInfo("plant.sensor.noise_std_N", "float", 0.0, 1000.0)
    xs = [d.sample(s) for s in range(400)]
    assert min(xs) == 0.0 and sum(x == 0.0 for x in xs) > 100 and max(xs) > 1.0  # the lower tail clipped
    open_lo = KeyInfo("k", "float", 0.0, 10.0, lo_open=True)
    assert 0.0 < clip_to_range(-3.0, open_lo) < 1e-300 and clip_to_range(11.0, open_lo) == 10.0
    ints = KeyInfo("k", "int", 0, 20)
    assert clip_to_range(-0.7, ints) == 0 and clip_to_range(21.4, ints) == 20 and clip_to_range(2.6, ints) == 3
    u = parse_distribution("plant.command_delay_cycles", "uniform(1, 3)", "vary.x")
    u.info = ints
    assert {u.sample(s) for s in range(200)} == {1, 2, 3}  # an int key: the integers a..b, each
    lg = parse_distribution("k", {"loguniform": [10, 1000]}, "vary.k")  # the mapping form
    v = np.log10([lg.sample(s) for s in range(2000)])
    assert v.min() >= 1 and v.max() <= 3 and abs(np.median(v) - 2) < 0.1


def test_values_round_trip_through_yaml_text():
    for v in (0.1, 1e-05, 1.5e20, -0.0, 123456789.123456, 2.0, 1 / 3, 7, True, None, "paper", "yes", "1.0",
              [0.25, -1e-07], {"link_masses_kg": [2.2, 2.0]}):
        back = yaml.safe_load(yaml_value(v))
        assert back == v and type(back) is type(v), (v, yaml_value(v))


def test_criteria_are_parsed_not_evaluated():
    c = Criterion.parse("nominal", "abs(fn_nominal_N - 60) <= 3", "criteria.nominal")
    assert c.evaluate({"fn_nominal_N": 62.5}) is True and c.evaluate({"fn_nominal_N": 63.5}) is False
    assert c.evaluate({"fn_nominal_N": None}) is None  # undefined for the run: not judged
    assert c.margin({"fn_nominal_N": 66.0}) == pytest.approx(1.0)  # 6 N off a 3 N band: 100 % over
    peak = Criterion.parse("peak", "fn_max_N <= 1.03 * F_nmax_N", "criteria.peak")
    assert peak.evaluate({"fn_max_N": 154.0, "F_nmax_N": 150.0}) and not peak.evaluate(
        {"fn_max_N": 155.0, "F_nmax_N": 150.0})
    both = Criterion.parse("b", "gouge_max_mm <= 0.05 and control.F_nmax_N >= 100", "c")
    assert both.config_names == ("control.F_nmax_N",)
    for bad in ("__import__('os').system('true') == 0", "fn_max_N.__class__ == 1", "[x for x in fn_max_N]",
                "fn_max_N <= open('f')", "lambda: 1"):
        with pytest.raises(SpecError):
            Criterion.parse("x", bad, "criteria.x")


def test_a_criterion_power_that_overflows_or_has_no_real_value_never_raises():
    """`**` is allowed: a float overflow is an infinity (as `*` gives), a negative base to a fractional power
    is no real number, so the criterion is undefined for that run (None), as for a missing metric."""
    big = Criterion.parse("big", "9 ** 9 ** 9 <= fn_max_N", "criteria.big")
    assert big.evaluate({"fn_max_N": 150.0}) is False
    assert Criterion.parse("neg", "-(fn_max_N ** 3.0) <= 0", "c").evaluate({"fn_max_N": -1e200}) is False
    root = Criterion.parse("root", "fn_overshoot_pct ** 0.5 <= 2", "criteria.root")
    assert root.evaluate({"fn_overshoot_pct": 3.0}) is True
    assert root.evaluate({"fn_overshoot_pct": -3.0}) is None
    assert root.margin({"fn_overshoot_pct": -3.0}) is None


@pytest.mark.parametrize("over, where, says", [
    ({"vary": {"plant.sensor.noise_stdd_N": "uniform(0, 1)"}}, "vary.plant.sensor.noise_stdd_N",
     "no such config key"),
    ({"vary": {"plant.sensor.noise_std_N": "uniform(-1, 0.5)"}}, "vary.plant.sensor.noise_std_N",
     "outside the key's valid range [0, 1000]"),
    ({"vary": {"plant.command_delay_cycles": "normal(30, 1)"}}, "vary.plant.command_delay_cycles",
     "outside the key's valid range [0, 20]"),
    ({"vary": {"plant.sensor.lowpass_hz": "loguniform(0, 100)"}}, "vary.plant.sensor.lowpass_hz", "a > 0"),
    ({"vary": {"control.law": "uniform(0, 1)"}}, "vary.control.law", "needs a numeric key"),
    ({"vary": {"control.law": "choice([paper, pid])"}}, "vary.control.law", "value pid refused"),
    ({"vary": {"plant.sensor.noise_std_N": "gamma(1, 2)"}}, "vary.plant.sensor.noise_std_N",
     "unknown distribution 'gamma'"),
    ({"criteria": {"cap": "F_nmax_N <= 200"}}, "criteria.cap", "names no metric"),
    ({"criteria": {"peak": "fn_maxx_N <= 150"}}, "criteria.peak", "'fn_maxx_N'"),
    ({"criteria": {"peak": "__import__('os').system('true') == 0"}}, "criteria.peak", "may be called"),
    ({"grid": {"control.law": ["paper", "pid"]}}, "grid.control.law", "pid"),
    ({"cases": {"deep": {"workpiece.features.0.height_mm": 80}}}, "cases.deep.workpiece.features.0.height_mm",
     "less than or equal to 50"),
    ({"samplez": 3}, "samplez", "unknown spec key"),
    ({"plant": "nosuchpreset"}, "plant", "preset"),
    ({"vary": {"plant.joints.stiffness_Nm_per_rad.0": "uniform(1e4, 1e5)"}},
     "vary.plant.joints.stiffness_Nm_per_rad.0", "is null here"),
    ({"vary": {"plant.sensor.bias_N.2": "normal(0, 1)"}}, "vary.plant.sensor.bias_N.2", "tuple of 2"),
    ({"grid": {"plant.command_delay_cycles": [1, 2]}, "vary": {"plant.command_delay_cycles": "choice([1, 2])"}},
     "vary.plant.command_delay_cycles", "grid key too"),
])
def test_a_bad_spec_is_one_line_naming_it_and_exit_2(tmp_path, capsys, over, where, says):
    p = write_spec(tmp_path, **over)
    assert main(["campaign", str(p), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and where in err and says in err, err
    assert not (tmp_path / "out").exists()  # nothing ran


@pytest.mark.parametrize("base_text, says", [
    ("control: {law: [paper\n", "is not valid YAML"),
    ("[]\n", "the config must be a YAML mapping"),
])
def test_a_base_config_that_is_no_config_is_one_line_naming_base_and_exit_2(tmp_path, capsys, base_text, says):
    """The base file is read as `grind sim BASE` reads it (hil_core.config_load.config_from_text): YAML that does
    not parse, or is no mapping, is the spec's `base` error, not a traceback or the default config."""
    base = tmp_path / "base.yaml"
    base.write_text(base_text)
    p = write_spec(tmp_path, base=str(base))
    assert main(["campaign", str(p), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "base: " in err and says in err, err
    assert not (tmp_path / "out").exists()


def test_a_distribution_cut_at_its_comma_by_yaml_flow_style_says_to_quote_it(tmp_path, capsys):
    p = tmp_path / "flow.yaml"
    p.write_text(f"name: t\nbase: {BASE}\nsamples: 2\nvary: {{plant.sensor.noise_std_N: uniform(0, 1)}}\n")
    assert main(["campaign", str(p), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "vary.plant.sensor.noise_std_N" in err and "got 'uniform(0'" in err, err
    assert "unbalanced parenthesis" in err and "quote it: 'uniform(0, 1)'" in err, err
    # quoted, the same spec is read
    p.write_text(f"name: t\nbase: {BASE}\nsamples: 2\nvary: {{plant.sensor.noise_std_N: 'uniform(0, 1)'}}\n")
    assert load_spec(p).vary["plant.sensor.noise_std_N"].args == (0.0, 1.0)


def test_a_draw_is_its_seed_bit_for_bit(tmp_path):
    """The same seed gives the same values and the same run; the printed `grind sim` line reruns it."""
    from grind.campaign import build_tasks
    from grind.engine import run_case

    spec = load_spec(write_spec(tmp_path, plant="industrial"))  # every element of the plant on
    again = load_spec(write_spec(tmp_path, name="again.yaml", plant="industrial"))
    t1 = build_tasks(spec, 3, set())
    assert [t["overrides"] for t in t1] == [t["overrides"] for t in build_tasks(again, 3, set())]
    assert len({t["seed"] for t in t1}) == 3 and t1[0]["values"] != t1[1]["values"]
    # another key in the spec leaves the others' values alone (each key draws from its own stream)
    more = load_spec(write_spec(tmp_path, name="more.yaml", plant="industrial", vary={
        **yaml.safe_load(write_spec(tmp_path).read_text())["vary"], "control.kv": "uniform(80, 120)"}))
    assert all(build_tasks(more, 3, set())[i]["values"][k] == t1[i]["values"][k] for i in range(3)
               for k in t1[i]["values"])
    task = t1[2]
    a, b = run_case(task), run_case(task)
    assert {k: a[k] for k in METRICS} == {k: b[k] for k in METRICS} and a["status"] == "ok"
    line = shlex.split(spec.rerun_line(task["overrides"]))
    assert line[:2] == ["grind", "sim"] and "plant.sensor.seed=%d" % task["seed"] in line
    assert line[3:5] == ["--plant", "industrial"]
    out = tmp_path / "rerun"
    line[line.index("--out") + 1] = str(out)
    main(line[1:] + ["--no-plots", "--quiet"])
    m = json.loads((out / "metrics.json").read_text())
    assert {k: m[k] for k in METRICS} == {k: a[k] for k in METRICS}
    assert m["config"]["plant"]["sensor"]["noise_std_N"] == task["values"]["plant.sensor.noise_std_N"]


def test_wilson_interval_matches_scipy():
    from scipy.stats import binomtest

    from grind.campaign_report import wilson

    for k, n in ((0, 10), (5, 10), (10, 10), (37, 200), (199, 200)):
        ci = binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert wilson(k, n) == pytest.approx((ci.low, ci.high), abs=1e-9)


def test_sweep_writes_the_campaign_format(tmp_path, capsys):
    short = [a for k, v in SHORT.items() for a in ("--set", f"{k}={v}")]
    argv = ["sweep", str(BASE), *short, "--vary", "control.law=paper,force_limit", "--out", str(tmp_path),
            "--jobs", "1", "--quiet"]
    assert main(argv) == 0
    t = pq.read_table(tmp_path / "runs.parquet")
    rows = sorted(t.to_pylist(), key=lambda r: r["case"])
    assert [r["case"] for r in rows] == ["law=force_limit", "law=paper"] and {r["draw"] for r in rows} == {0}
    assert [r["control.law"] for r in rows] == ["force_limit", "paper"] and all(r["status"] == "ok" for r in rows)
    assert rows[0]["fn_max_N"] <= 1.03 * 150 < rows[1]["fn_max_N"]  # the force limit holds the cap, kn=10 not
    assert rows[0]["overrides"][-1] == "control.law=force_limit"
    capsys.readouterr()
    assert main(argv + ["--resume"]) == 0  # nothing missing: nothing runs, the same rows
    assert pq.read_table(tmp_path / "runs.parquet").num_rows == 2


# ---------------------------------------------------------------- the real engine

def _start(args: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([str(DASK), *args], stdout=open(log, "w"), stderr=subprocess.STDOUT,
                            start_new_session=True)


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


class LoopbackCluster:
    """`dask scheduler` and `dask worker` processes bound to 127.0.0.1 (no dashboard, any free port)."""

    def __init__(self, d: Path):
        self.d, self.workers, self.n = d, {}, 0
        sf = d / "scheduler.json"
        self.scheduler = _start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                 "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sf)],
                                d / "scheduler.log")
        t0 = time.monotonic()
        while not sf.exists() or not sf.read_text().strip().endswith("}"):
            assert time.monotonic() - t0 < 60 and self.scheduler.poll() is None, (d / "scheduler.log").read_text()
            time.sleep(0.1)
        self.address = json.loads(sf.read_text())["address"]
        assert self.address.startswith("tcp://127.0.0.1:")

    def add_worker(self) -> str:
        self.n += 1
        name = f"w{self.n}"
        # no nanny: SIGKILL to this pid is the worker gone (a nanny would restart it)
        self.workers[name] = _start(["worker", self.address, "--name", name, "--nthreads", "1", "--no-nanny",
                                     "--no-dashboard", "--dashboard-address", "127.0.0.1:0", "--host", "127.0.0.1"],
                                    self.d / f"{name}.log")
        return name

    def wait_workers(self, n: int) -> dict:
        from distributed import Client

        with Client(self.address, timeout="30s") as c:
            c.wait_for_workers(n, timeout=90)
            return {w["name"]: a for a, w in c.scheduler_info()["workers"].items()}

    def close(self):
        for p in self.workers.values():
            _stop(p)
        _stop(self.scheduler)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    c = LoopbackCluster(tmp_path_factory.mktemp("dask"))
    try:
        c.add_worker()
        c.add_worker()
        c.wait_workers(2)
        yield c
    finally:
        c.close()


def _campaign(spec: Path, out: Path, *extra) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "grind.cli", "campaign", str(spec), "--out", str(out), "--quiet",
                             *extra], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)


def _rows_written(out: Path) -> int:
    d = out / "runs.parquet"
    n = 0
    for p in d.glob("part-*.parquet") if d.is_dir() else ():
        try:
            n += pq.read_metadata(p).num_rows
        except OSError:  # compacted away under us
            pass
    return n


def _wait_rows(out: Path, n: int, proc: subprocess.Popen, timeout: float = 90) -> int:
    t0 = time.monotonic()
    while (k := _rows_written(out)) < n:
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() - t0 < timeout, "no rows"
        time.sleep(0.02)
    return k


def _keys(out: Path) -> list:
    t = pq.read_table(out / "runs.parquet")  # the whole directory, no de-duplication
    return list(zip(t.column("draw").to_pylist(), t.column("case").to_pylist(), strict=True))


@pytest.mark.timeout(240)
def test_campaign_on_a_real_cluster_every_draw_once(cluster, tmp_path, capsys):
    spec = write_spec(tmp_path, samples=6, grid={"control.law": ["paper", "force_limit"]})
    out = tmp_path / "out"
    assert main(["campaign", str(spec), "--out", str(out), "--scheduler", cluster.address, "--quiet"]) == 0
    text = capsys.readouterr()
    keys = _keys(out)
    assert sorted(keys) == sorted((d, c) for d in range(6) for c in ("law=paper", "law=force_limit"))
    t = pq.read_table(out / "runs.parquet").to_pylist()
    assert all(r["worker"].startswith("tcp://127.0.0.1:") for r in t) and all(r["status"] == "ok" for r in t)
    assert all(r["pass"] == (r["pass.peak"] and r["pass.nominal"] is not False and r["pass.gouge"]) for r in t)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rates"]["all"]["overall"]["passed"] == sum(r["pass"] for r in t)
    assert (out / "report.png").stat().st_size > 50_000 and "12 runs" in text.out
    # a row computed on a remote worker, after other runs there, is what `grind sim` gives in a fresh run
    r = max(t, key=lambda r: r["fn_max_N"])
    assert r["plant.sensor.noise_std_N"] > 0 and r["seed"] is not None
    line = shlex.split(load_spec(spec).rerun_line(r["overrides"]))
    line[line.index("--out") + 1] = str(tmp_path / "rerun")
    main(line[1:] + ["--no-plots", "--quiet"])
    m = json.loads((tmp_path / "rerun" / "metrics.json").read_text())
    assert {k: m[k] for k in METRICS} == {k: r[k] for k in METRICS}


@pytest.mark.timeout(240)
def test_a_worker_killed_mid_campaign_loses_no_draw(cluster, tmp_path):
    spec = write_spec(tmp_path, samples=N_KILL)
    out = tmp_path / "out"
    proc = _campaign(spec, out, "--scheduler", cluster.address, "--no-report")
    try:
        at_kill = _wait_rows(out, 4, proc)
        victim = next(iter(cluster.workers))
        cluster.workers.pop(victim).send_signal(signal.SIGKILL)
        assert proc.wait(180) == 0, proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    assert at_kill < N_KILL
    keys = _keys(out)
    assert len(keys) == N_KILL and sorted(keys) == [(d, "base") for d in range(N_KILL)]
    cluster.add_worker()  # the next test has two workers again
    cluster.wait_workers(2)


@pytest.mark.timeout(240)
def test_resume_after_a_killed_campaign_runs_only_the_missing_draws(cluster, tmp_path):
    spec = write_spec(tmp_path, samples=N_KILL)
    out = tmp_path / "out"
    proc = _campaign(spec, out, "--scheduler", cluster.address, "--no-report")
    try:
        _wait_rows(out, 4, proc)
        os.killpg(proc.pid, signal.SIGKILL)  # the campaign itself, kill -9
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    before = pq.read_table(out / "runs.parquet").to_pylist()  # readable as the kill left it
    done = {(r["draw"], r["case"]): r for r in before}
    assert 0 < len(done) == len(before) < N_KILL
    resumed = _campaign(spec, out, "--scheduler", cluster.address, "--resume", "--no-report")
    log = resumed.communicate(timeout=180)[0]
    assert resumed.returncode == 0, log
    assert f"({len(done)} already in {out}, running {N_KILL - len(done)})" in log
    assert f"campaign: {N_KILL - len(done)} runs in" in log
    after = pq.read_table(out / "runs.parquet").to_pylist()
    assert sorted((r["draw"], r["case"]) for r in after) == [(d, "base") for d in range(N_KILL)]
    for r in after:  # the rows of the killed run are kept as they were, not run again
        if (r["draw"], r["case"]) in done:
            assert r["wall_time_s"] == done[r["draw"], r["case"]]["wall_time_s"]
    # new criteria on the same draws: --resume runs nothing and judges every row again
    rejudge = write_spec(tmp_path, name="rejudge.yaml", samples=N_KILL, criteria={
        **CRITERIA, "contact": "contact_loss_ms <= 0.5 * control.F_nmax_N"})
    assert main(["campaign", str(rejudge), "--out", str(out), "--resume", "--no-report", "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rates"]["all"]["contact"]["n"] == N_KILL and pq.read_table(out / "runs.parquet").num_rows == N_KILL
    # the same spec without --resume refuses to mix into a finished campaign; a changed spec refuses --resume
    assert main(["campaign", str(spec), "--out", str(out)]) == 2
    changed = write_spec(tmp_path, name="changed.yaml", samples=N_KILL, seed=12)
    assert main(["campaign", str(changed), "--out", str(out), "--resume"]) == 2
    assert not math.isnan(after[0]["fn_max_N"])
