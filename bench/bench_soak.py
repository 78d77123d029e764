"""A long soak of the live rig: memory, miss rate and outputs over time (not a CI test).

Part 1, the pair: `grind up` of case 3 at 1 kHz (20 kHz physics) with telemetry saving, for --minutes
(default 30: 1.8 million cycles), as passes of PASS_S each (the feed slowed so a pass scans the same
part). Every SAMPLE_S (10 s) it samples the RSS (/proc/PID/status VmRSS) of the plant, the controller and
their telemetry processes (their children), and the sizes of the streamed files.
Part 2, a serving plant (plant.serve=true, telemetry off) through --sessions (default 20) consecutive
controller processes, each one pass of case 3 at 1 kHz (1.5 s); the plant's RSS sampled the same way.

Checks, each reported with its figure (pass / FAIL), never asserted:
  - RSS growth of every process after the first minute: max(RSS after 60 s) - RSS at 60 s <= 5 MB
    (the plant keeps one workpiece profile per pass for its metrics: 8 B x grid samples per pass, named
    in the output; everything else is preallocated);
  - misses in the last window <= 1.2 x the first window (window: 10 min, or a third of a shorter run):
    the plant's unanswered cycles (FLAG_HELD_LAST / a substitute, from its streamed plant_timeseries.csv)
    and the controller's unanswered states (gaps in its state_seq), both per 1000 cycles. Beside them, the
    host's floor in the same windows: a bare 1 kHz loop probe in its own process (the config's rt section,
    FixedRateTimer without the spin, so it costs next to nothing), started when the pair is ready and
    stopped when it ends; its misses are deadlines skipped or woken more than PROBE_LATE_US late, counted
    per second. The verdict: the pair's ratio <= 1.2 x max(1, the probe's ratio) (a host that got worse
    by 2x in the run lets the pair's ratio be 2.4x); both ratios and the raw verdict are in the JSON;
  - file sizes: every cycle in plant_timeseries.csv / timeseries.csv (rows = cycles run), bytes per row
    steady (what each streamed sample showed against the rows it held), the .rrd files growing;
  - every serving session's outputs complete: session-000N/ with plant_metrics.json (status ok), a time
    series with every cycle, a profile, and its controller's metrics.json (ok).
The miss figures depend on what else runs on the host: run it on a quiet machine; the machine, its load
average at every sample (min / mean / max over the pair's run), and the duration are in the JSON.

    .venv/bin/python bench/bench_soak.py --minutes 30 --sessions 20 --out docs/runs/soak_30min.json
    .venv/bin/python bench/bench_soak.py --minutes 3 --sessions 5 --out docs/runs/soak_smoke.json   # smoke
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller import records as crec  # noqa: E402
from hil_core.stream import read_streamed_csv  # noqa: E402
from plant_emulator import records as prec  # noqa: E402
from protocol.messages import FLAG_FAULT, FLAG_HELD_LAST, FLAG_SAFE_REACTION  # noqa: E402

CONFIG = ROOT / "configs" / "case3_1khz_tuned.yaml"
SAMPLE_S = 10.0
PASS_S = 90.0  # one pass of the soak; the scenario's own pass is 1.5 s at 20 mm/s
BASE_PASS_S, BASE_FEED_MPS = 1.5, 0.02
# a stall of the shared VM (100-300 ms at a load of 8 on 2 vCPUs) must not end a 30-minute run: what is
# soaked is memory, misses and outputs, not the trip limits (tests/test_live_faults.py tests those)
GENEROUS = ["plant.watchdog_s=1.0", "timing.consecutive_miss_limit_s=1.0"]
RSS_LIMIT_MB = 5.0
MISS_RATIO_LIMIT = 1.2
LATE_GROWTH_FROM_S = 600.0
SESSIONS_WARM_UP = 2  # serving: RSS growth counted from the end of session 3 on (after_session_kb[2:])
PROBE_RATE_HZ = 1000.0
PROBE_LATE_US = (100, 500)  # counted per second; a probe miss: skipped, or woken > PROBE_LATE_US[-1] late


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def probe_child(path: Path) -> int:
    """The floor probe (its own process): the config's rt section, a 1 kHz FixedRateTimer without the final
    spin; one line per second: seconds since start, ticks, skipped deadlines, ticks later than each
    PROBE_LATE_US. Ends at SIGTERM."""
    import signal

    from hil_core.config_load import load_config
    from hil_core.rt import apply_rt
    from hil_core.scheduler import FixedRateTimer

    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    report = apply_rt(load_config(CONFIG, []).rt)
    timer = FixedRateTimer(1.0 / PROBE_RATE_HZ, spin_us=0.0)
    per_s = int(PROBE_RATE_HZ)
    with open(path, "w") as f:
        f.write(f"# rt: {report.line()}\n")
        f.flush()
        ticks = skipped = 0
        late = [0] * len(PROBE_LATE_US)
        second = 1
        timer.start()
        while not stop:
            tick = timer.wait()
            ticks += 1
            skipped += tick.skipped
            for i, us in enumerate(PROBE_LATE_US):
                late[i] += tick.lateness_ns > us * 1000
            if tick.index >= second * per_s:
                f.write(" ".join(str(x) for x in (second, ticks, skipped, *late)) + "\n")
                f.flush()
                ticks = skipped = 0
                late = [0] * len(PROBE_LATE_US)
                second += 1
    return 0


def probe_windows(path: Path, run_s: float, window_s: float) -> dict:
    """The probe's misses per 1000 deadlines in the first and the last window of the pair's run."""
    rows = np.array([[float(x) for x in line.split()] for line in path.read_text().splitlines()
                     if line and not line.startswith("#")]).reshape(-1, 3 + len(PROBE_LATE_US))
    rt = path.read_text().splitlines()[0][len("# rt: "):] if path.stat().st_size else None
    t, ticks, skipped = rows[:, 0], rows[:, 1], rows[:, 2]
    out = {"rt": rt, "seconds": int(len(t)), "rate_hz": PROBE_RATE_HZ,
           "miss": f"skipped or > {PROBE_LATE_US[-1]} us late"}
    first, last = t <= window_s, (t > run_s - window_s) & (t <= run_s)
    for name, sel in (("first", first), ("last", last)):
        n = max(float(ticks[sel].sum() + skipped[sel].sum()), 1.0)
        out[f"{name}_per_1000"] = round(1000.0 * float(skipped[sel].sum() + rows[sel, -1].sum()) / n, 3)
        for i, us in enumerate(PROBE_LATE_US):
            out[f"{name}_late_over_{us}us_per_1000"] = round(1000.0 * float(rows[sel, 3 + i].sum()) / n, 3)
    f = out["first_per_1000"]
    out["ratio_last_first"] = round(out["last_per_1000"] / f, 3) if f > 0 else None
    return out


def sizes(d: Path, names) -> dict:
    return {n: (d / n).stat().st_size if (d / n).exists() else 0 for n in names}


def growth(samples: list[dict], key: str, after_s: float = 60.0, loop_s: float = float("inf")) -> dict:
    """RSS of one process while the loops ran (samples marked running, at most loop_s after the pair was
    ready): at after_s, its max after that, growth in MB (None if not sampled); and its peak after the
    loops (the end of the last pass, the outputs written), apart."""
    def during(s: dict) -> bool:
        return s.get("running", True) and s["t_s"] <= loop_s

    pts = [(s["t_s"], s["rss_kb"].get(key)) for s in samples if s["rss_kb"].get(key) is not None and during(s)]
    end = [s["rss_kb"][key] for s in samples if s["rss_kb"].get(key) is not None and not during(s)]
    base = [v for t, v in pts if t >= after_s]
    if not base:
        return {"samples": len(pts), "growth_MB": None}
    late = [v for t, v in pts if t >= LATE_GROWTH_FROM_S]  # does it level off? (not a verdict)
    return {"samples": len(pts), "first_kb": pts[0][1], "at_60s_kb": base[0], "max_after_kb": max(base),
            "last_kb": base[-1], "growth_MB": round((max(base) - base[0]) / 1024, 2),
            "growth_after_10min_MB": round((max(late) - late[0]) / 1024, 2) if late else None,
            "pass": (max(base) - base[0]) / 1024 <= RSS_LIMIT_MB,
            "peak_writing_outputs_kb": max(end) if end else None}


def session_growth(rss_after_kb: list[int | None], skip: int = SESSIONS_WARM_UP) -> dict:
    """The serving plant's RSS after each session: growth from session skip + 1 to the last (the first
    sessions fault in what the process keeps), in MB and per session; the limit is RSS_LIMIT_MB over all."""
    v = [x for x in rss_after_kb[skip:] if x is not None]
    if len(v) < 2:
        return {"growth_MB": None}
    g = (max(v) - v[0]) / 1024
    half = v[len(v) // 2:]
    return {"after_session_kb": rss_after_kb, "from_session": skip + 1, "growth_MB": round(g, 2),
            "growth_last_half_MB": round((max(half) - half[0]) / 1024, 2),
            "per_session_MB": round((v[-1] - v[0]) / 1024 / (len(v) - 1), 3), "pass": g <= RSS_LIMIT_MB}


def miss_windows(run: Path, Ts: float, window_s: float, probe: dict | None = None) -> dict:
    """Unanswered cycles per 1000 in the first and the last window, plant and controller side; with the
    floor probe's ratio in the same windows, each side's verdict allows 1.2 x max(1, that ratio)."""
    _, p, _ = read_streamed_csv(run / prec.TIMESERIES_FILE)
    _, c, _ = read_streamed_csv(run / crec.TIMESERIES_FILE)
    P = {k: p[:, i] for i, k in enumerate(prec.TIMESERIES_COLUMNS)}
    C = {k: c[:, i] for i, k in enumerate(crec.TIMESERIES_COLUMNS)}
    flags = P["flags"].astype(np.int64)
    plant_miss = ((flags & (FLAG_HELD_LAST | FLAG_SAFE_REACTION)) != 0) & ((flags & FLAG_FAULT) == 0)
    seq = C["state_seq"]
    ctrl_gap = np.concatenate(([0.0], np.maximum(np.diff(seq) - 1, 0)))  # states never answered before this one
    T = P["t"][-1] + Ts if len(P["t"]) else 0.0
    out = {"run_s": round(float(T), 3), "window_s": window_s}
    probe_ratio = (probe or {}).get("ratio_last_first")
    allowed = MISS_RATIO_LIMIT * max(1.0, probe_ratio or 1.0)
    for side, t, miss in (("plant", P["t"], plant_miss.astype(float)), ("controller", C["t"], ctrl_gap)):
        first = t < window_s
        last = t >= T - window_s
        n_first, n_last = max(int(first.sum()), 1), max(int(last.sum()), 1)
        f, la = float(1000.0 * miss[first].sum() / n_first), float(1000.0 * miss[last].sum() / n_last)
        # the ratio's floor: one miss per window (a ratio of two near-zero counts says nothing)
        floor = 1000.0 / n_first
        out[side] = {"first_per_1000": round(f, 3), "last_per_1000": round(la, 3),
                     "total": int(miss.sum()), "cycles": int(len(t)),
                     "ratio_last_first": round(la / f, 3) if f > 0 else None,
                     "floor_probe_ratio": probe_ratio, "ratio_allowed": round(allowed, 3),
                     "pass_raw": bool(la <= MISS_RATIO_LIMIT * max(f, floor)),
                     "pass": bool(la <= allowed * max(f, floor))}
    return out


def soak_pair(minutes: float, out: Path, extra: list[str]) -> dict:
    passes = max(1, int(round(minutes * 60.0 / PASS_S)))
    pass_s = minutes * 60.0 / passes
    feed = BASE_FEED_MPS * BASE_PASS_S / pass_s
    sets = [f"scenario.passes={passes}", f"scenario.pass_duration_s={pass_s}", f"workpiece.feed_speed_mps={feed}",
            *GENEROUS, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]", *extra]
    argv = [sys.executable, "-m", "grind.cli", "up", str(CONFIG), "--out", str(out), "--rerun", "save"]
    for s in sets:
        argv += ["--set", s]
    log = open(out.parent / f"{out.name}-up.log", "w")
    t_start = time.monotonic()
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=log, text=True)
    pids: dict[str, int] = {}
    lines = []
    assert proc.stdout is not None
    for line in proc.stdout:  # until the ready line names the pids
        lines.append(line)
        m = re.search(r"plant pid (\d+) and controller pid (\d+) ready", line)
        if m:
            pids = {"plant": int(m.group(1)), "controller": int(m.group(2))}
            break
    if not pids:
        proc.wait()
        return {"error": "the pair did not start", "output": "".join(lines)[-2000:]}
    os.set_blocking(proc.stdout.fileno(), False)
    probe_path = out.parent / f"{out.name}-probe.txt"
    probe = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--probe-child", str(probe_path)],
                             cwd=ROOT)
    t0 = time.monotonic()
    samples = []
    names = (prec.TIMESERIES_FILE, crec.TIMESERIES_FILE, "telemetry_plant.rrd", "telemetry_controller.rrd")
    next_t = 0.0
    while proc.poll() is None:
        t = time.monotonic() - t0
        if t >= next_t:
            next_t += SAMPLE_S
            rss = {}
            for role, pid in pids.items():
                rss[role] = rss_kb(pid)
                for i, ch in enumerate(children(pid)):
                    rss[f"{role} telemetry" + (f" {i}" if i else "")] = rss_kb(ch)
            # running: the loops are on (neither side has written its metrics yet)
            running = not ((out / crec.METRICS_FILE).exists() or (out / prec.METRICS_FILE).exists())
            rss["floor probe"] = rss_kb(probe.pid)
            samples.append({"t_s": round(t, 1), "running": running, "rss_kb": rss, "bytes": sizes(out, names),
                            "loadavg": [round(x, 2) for x in os.getloadavg()]})
            if not running and probe.poll() is None:
                probe.terminate()  # the loops are over: the floor's windows are the run's
        try:
            chunk = proc.stdout.read()
            if chunk:
                lines.append(chunk)
        except (OSError, TypeError):
            pass
        time.sleep(0.5)
    wall_s = time.monotonic() - t_start
    if probe.poll() is None:
        probe.terminate()
    probe.wait(30)
    lines.append(proc.stdout.read() or "")
    cfg_ts = 0.001
    res: dict = {"minutes": minutes, "passes": passes, "pass_s": round(pass_s, 3), "feed_speed_mps": feed,
                 "sets": sets, "exit_code": proc.returncode, "wall_s": round(wall_s, 1),
                 "samples": samples, "output_tail": "".join(lines)[-3000:]}
    m = _read(out / crec.METRICS_FILE) or {}
    pm = _read(out / prec.METRICS_FILE) or {}
    res["status"], res["plant_status"] = m.get("status"), pm.get("status")
    res["timing"] = {side: {k: (mm.get("timing") or {}).get(k) for k in ("cycles", "misses", "max_consecutive_misses")}
                     for side, mm in (("controller", m), ("plant", pm))}
    res["telemetry"] = {side: {k: (mm.get("telemetry") or {}).get(k) for k in ("rows_sent", "drops")}
                        for side, mm in (("controller", m), ("plant", pm))}
    keys = sorted({k for s in samples for k in s["rss_kb"]})
    res["rss"] = {k: growth(samples, k, loop_s=minutes * 60.0) for k in keys}
    grid = None
    try:
        from hil_core.config_load import load_config
        from hil_core.workpiece import Workpiece

        grid = len(Workpiece(load_config(CONFIG, sets).workpiece).s_mm)
    except Exception:
        pass
    res["plant_profile_bytes_per_pass"] = 8 * grid if grid else None
    window_s = min(600.0, minutes * 60.0 / 3.0)
    run_samples = [s for s in samples if s["running"]]
    loads = np.array([s["loadavg"][0] for s in run_samples]) if run_samples else np.zeros(1)
    res["loadavg_1min_during_run"] = {"min": round(float(loads.min()), 2), "mean": round(float(loads.mean()), 2),
                                      "max": round(float(loads.max()), 2), "samples": len(run_samples)}
    try:
        res["floor_probe"] = probe_windows(probe_path, minutes * 60.0, window_s)
    except (OSError, ValueError, IndexError) as e:
        res["floor_probe"] = {"error": str(e)}
    try:
        res["misses"] = miss_windows(out, cfg_ts, window_s, res["floor_probe"])
    except (OSError, ValueError) as e:
        res["misses"] = {"error": str(e)}
    res["files"] = file_check(out, samples, pm, m)
    return res


def file_check(out: Path, samples: list[dict], pm: dict, m: dict) -> dict:
    """Rows = cycles; bytes per row of each streamed sample near the final file's; the .rrd growing."""
    res = {}
    for name, cycles in ((prec.TIMESERIES_FILE, (pm.get("timing") or {}).get("cycles")),
                         (crec.TIMESERIES_FILE, None)):
        p = out / name
        if not p.exists():
            res[name] = {"error": "missing"}
            continue
        n_rows = sum(1 for _ in open(p)) - 1
        size = p.stat().st_size
        bpr = size / max(n_rows, 1)
        streamed = [s["bytes"][name] for s in samples if s["bytes"].get(name)]
        steady = all(b2 >= b1 for b1, b2 in zip(streamed, streamed[1:], strict=False))
        res[name] = {"rows": n_rows, "bytes": size, "bytes_per_row": round(bpr, 1), "cycles_in_metrics": cycles,
                     "grew_at_every_sample": steady, "samples_with_data": len(streamed),
                     "pass": (cycles is None or n_rows == cycles) and steady and 100 < bpr < 400}
    for name in ("recording.rrd",):
        p = out / name
        rr = [s["bytes"].get("telemetry_plant.rrd", 0) + s["bytes"].get("telemetry_controller.rrd", 0)
              for s in samples]
        while rr and rr[-1] == 0:  # grind up merges the two files into recording.rrd (and removes them) at the end
            rr.pop()
        res[name] = {"bytes": p.stat().st_size if p.exists() else 0, "sampled_bytes": rr[-3:],
                     "grew": all(b2 >= b1 for b1, b2 in zip(rr, rr[1:], strict=False)) and (rr[-1] if rr else 0) > 0}
        res[name]["pass"] = res[name]["grew"] and res[name]["bytes"] > 0
    return res


def soak_serve(sessions: int, out: Path, extra: list[str]) -> dict:
    from protocol.security import KEY_PATH_ENV, ephemeral_key_file

    env = dict(os.environ)
    env.setdefault(KEY_PATH_ENV, str(ephemeral_key_file()))
    common = ["scenario.passes=1", *GENEROUS, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]",
              "telemetry.sink=off", *extra]

    def argv(role: str, d: Path, sets: list[str]) -> list[str]:
        a = [sys.executable, "-m", "grind.cli", role, str(CONFIG), "--out", str(d)]
        for s in sets:
            a += ["--set", s]
        return a

    plant_log = open(out.parent / f"{out.name}-plant.log", "w")
    plant = subprocess.Popen(argv("plant", out, [*common, "plant.serve=true"]), cwd=ROOT, env=env,
                             stdout=plant_log, stderr=subprocess.STDOUT)
    t0 = time.monotonic()
    samples, runs = [], []
    next_t = 0.0

    def sample() -> None:
        nonlocal next_t
        t = time.monotonic() - t0
        if t >= next_t:
            next_t += SAMPLE_S
            samples.append({"t_s": round(t, 1), "rss_kb": {"serving plant": rss_kb(plant.pid)}})

    try:
        time.sleep(2.0)
        for i in range(1, sessions + 1):
            d = out.parent / f"{out.name}-controller-{i:02d}"
            with open(out.parent / f"{out.name}-controller-{i:02d}.log", "w") as log:
                c = subprocess.Popen(argv("controller", d, common), cwd=ROOT, env=env, stdout=log,
                                     stderr=subprocess.STDOUT)
                while c.poll() is None:
                    sample()
                    time.sleep(0.2)
                    if time.monotonic() - t0 > 120.0 * sessions:
                        c.kill()
            # paired with the serving plant's session i: the controller's files are in d/session-000i/
            runs.append({"session": i, "controller_exit": c.returncode,
                         "controller_status": (_read(d / f"session-{i:04d}" / crec.METRICS_FILE) or {}).get("status")})
            # the plant writes the session and re-arms: its outputs are there before the next controller pairs
            sd = out / f"session-{i:04d}"
            deadline = time.monotonic() + 30.0
            while not (sd / prec.METRICS_FILE).exists() and time.monotonic() < deadline:
                sample()
                time.sleep(0.1)
            time.sleep(0.5)  # its re-arm (a fresh state, the collector) follows the metrics file
            runs[-1]["plant_rss_kb_after"] = rss_kb(plant.pid)
        # a minute's worth of samples at least, so growth after the first minute means something
        while time.monotonic() - t0 < 70.0:
            sample()
            time.sleep(0.5)
        sample()
    finally:
        plant.terminate()
        try:
            plant.wait(30)
        except subprocess.TimeoutExpired:
            plant.kill()
    complete = []
    for r in runs:
        sd = out / f"session-{r['session']:04d}"
        pm = _read(sd / prec.METRICS_FILE) or {}
        try:
            n = len(read_streamed_csv(sd / prec.TIMESERIES_FILE)[1])
        except (OSError, ValueError):
            n = None
        ok = (pm.get("status") == "ok" and pm.get("session") == r["session"] and n is not None
              and n == (pm.get("timing") or {}).get("cycles") and (sd / prec.PROFILE_FILE).exists()
              and r["controller_status"] == "ok")
        r.update(plant_status=pm.get("status"), rows=n, cycles=(pm.get("timing") or {}).get("cycles"),
                 plant_misses=(pm.get("timing") or {}).get("misses"), complete=ok)
        complete.append(ok)
    per_session = [r.get("plant_rss_kb_after") for r in runs]
    return {"sessions": sessions, "plant_exit": plant.returncode, "runs": runs, "samples": samples,
            "rss": {"serving plant": growth(samples, "serving plant"),
                    "serving plant per session": session_growth(per_session)},
            "every_session_complete": all(complete) and len(complete) == sessions,
            "sessions_complete": sum(complete)}


def _read(p: Path) -> dict | None:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return None


def verdicts_of(res: dict) -> dict:
    verdicts = {}
    if "pair" in res and "rss" in res["pair"]:
        p = res["pair"]
        verdicts.update({f"pair rss {k}": v.get("pass") for k, v in p["rss"].items() if k != "floor probe"})
        verdicts.update({f"pair misses {s}": (p.get("misses") or {}).get(s, {}).get("pass")
                         for s in ("plant", "controller")})
        verdicts.update({f"pair file {k}": v.get("pass") for k, v in p.get("files", {}).items()})
    if "serve" in res:
        verdicts["serve rss"] = res["serve"]["rss"]["serving plant"].get("pass")
        if "serving plant per session" in res["serve"]["rss"]:
            verdicts["serve rss per session"] = res["serve"]["rss"]["serving plant per session"].get("pass")
        verdicts["serve every session complete"] = res["serve"]["every_session_complete"]
    return verdicts


def reanalyse(path: Path) -> int:
    """The pair's RSS growth recomputed from the samples with this file's growth() (samples after the loops'
    scheduled end count as 'after the loops'), the verdicts again; rewrites the JSON, says what changed."""
    res = json.loads(path.read_text())
    p = res.get("pair", {"rss": {}, "samples": [], "minutes": 0})
    keys = sorted({k for s in p["samples"] for k in s["rss_kb"]})
    old = {k: v.get("growth_MB") for k, v in p["rss"].items()}
    if "pair" in res:
        p["rss"] = {k: growth(p["samples"], k, loop_s=p["minutes"] * 60.0) for k in keys}
    if "serve" in res and any("plant_rss_kb_after" in r for r in res["serve"]["runs"]):
        res["serve"]["rss"]["serving plant per session"] = session_growth(
            [r.get("plant_rss_kb_after") for r in res["serve"]["runs"]])
    res["verdicts"] = verdicts_of(res)
    res["reanalysed_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    path.write_text(json.dumps(res, indent=2) + "\n")
    for k, v in p["rss"].items():
        print(f"{k}: growth {old.get(k)} -> {v.get('growth_MB')} MB, after 10 min {v.get('growth_after_10min_MB')}")
    print(json.dumps(res["verdicts"], indent=2))
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="length of the pair's soak")
    ap.add_argument("--sessions", type=int, default=20, help="controller sessions through the serving plant")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra overrides (both parts)")
    ap.add_argument("--keep", type=Path, help="keep the run directories here (default: a temporary directory)")
    ap.add_argument("--skip-pair", action="store_true")
    ap.add_argument("--skip-serve", action="store_true")
    ap.add_argument("--out", type=Path, help="write the JSON here (e.g. docs/runs/soak.json)")
    ap.add_argument("--probe-child", type=Path, help=argparse.SUPPRESS)  # the floor probe's own process
    ap.add_argument("--reanalyse", type=Path, metavar="JSON",
                    help="recompute the pair's RSS figures and the verdicts of an earlier run's JSON from its samples")
    args = ap.parse_args()
    if args.probe_child:
        return probe_child(args.probe_child)
    if args.reanalyse:
        return reanalyse(args.reanalyse)
    base = args.keep or Path(tempfile.mkdtemp(prefix="grind-soak-"))
    base.mkdir(parents=True, exist_ok=True)
    res = {"bench": "bench_soak", "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} CPUs, "
           f"{platform.platform()}", "python": platform.python_version(), "started_utc": time.strftime(
               "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "loadavg_start": os.getloadavg(), "config": str(CONFIG),
           "sample_s": SAMPLE_S, "limits": {"rss_growth_MB": RSS_LIMIT_MB, "miss_ratio": MISS_RATIO_LIMIT},
           "placement": "unpinned (the config's rt section: SCHED_FIFO where permitted)", "dir": str(base)}
    if not args.skip_pair:
        res["pair"] = soak_pair(args.minutes, base / "pair", args.set)
    if not args.skip_serve:
        res["serve"] = soak_serve(args.sessions, base / "serve", args.set)
    res["loadavg_end"] = os.getloadavg()
    res["verdicts"] = verdicts_of(res)
    text = json.dumps(res, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    summary = {k: v for k, v in res.items() if k not in ("pair", "serve")}
    if "pair" in res:
        summary["pair"] = {k: res["pair"].get(k) for k in ("exit_code", "status", "plant_status", "wall_s", "rss",
                                                           "misses", "floor_probe", "loadavg_1min_during_run",
                                                           "files", "timing", "telemetry")}
    if "serve" in res:
        summary["serve"] = {k: res["serve"].get(k) for k in ("rss", "sessions_complete", "every_session_complete")}
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
