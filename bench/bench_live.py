"""The live pair (plant emulator + controller daemon, two processes, Zenoh tcp loopback, telemetry off) for
a fixed number of cycles at several control rates, in both clock modes and several CPU placements (not a
test). Issues 3 and 4: latency percentiles, wake-up lateness, state age, misses per million cycles, the
longest run of misses, the kn switch latency, trips, and CPU per process.

Each run is `python -m grind.cli plant|controller CONFIG --set ...` started as a systemd-style service
(own NOTIFY_SOCKET, READY=1 awaited), exactly as the tests and `grind up` start them. Overrides per run:
  control.period_s = 1/rate, plant.physics_rate_hz = 20 kHz (an integer multiple of every rate here);
  scenario.passes / pass_duration_s so that the plant steps exactly --cycles cycles (passes of ~1.8 s,
  the case-3 scan, so kn switch events happen in every pass);
  timing.budgets_us scaled with the period (the 1 kHz defaults in periods: lateness 0.5 T, compute
  0.5 T, state age 1.5 T, plant rtt 2 T), so that a miss means the same thing at every rate
  (--fixed-budgets keeps the 1 kHz values in us); safety.max_state_age_s stays at the config's 2 ms (at
  2 ms = 10 periods at 5 kHz the controller still computes and the state-age budget counts the miss;
  scaled to 2 T the controller-clocked 5 kHz pair never got past its first state here);
  plant.watchdog_s and timing.consecutive_miss_limit_s relaxed (--trip-limit-s, default 0.5 s) so a
  100-160 ms host stall of this VM does not end the run early; a trip is still reported.
Placements (rt.cpu_affinity pins the loop thread only; the *-all variants pin the whole process, i.e.
also Zenoh's threads, with sched_setaffinity before exec): none, split (plant loop on CPU A, controller
loop on CPU B), same (both loops on CPU B), split-all, same-all.

CPU per process: (user + sys) of the child from os.wait4 over the child's whole life (start-up, outputs
and all), and `cpu_loop` = the same from /proc/PID/stat sampled every 0.1 s over the steady part of the
loop (0.5 s after both are READY to 0.25 s before the expected end) divided by that wall time. The rest
of the machine's load in the same window comes from /proc/stat (busy CPU-seconds of the whole machine
minus ours) and os.getloadavg().

Plant misses are the deadline monitor's (no answer before the cycle closed, budgets). The bench also
counts `unapplied`: plant cycles that did not apply the command due for them (held_last +
substitute_hold + safe_reaction from plant_metrics.json `commands`), since an answer that arrives after
the torque for its cycle was chosen is not a monitor miss but is not applied either.

Target: per rate, misses <= 10 per million cycles in BOTH processes (plant: the larger of its
monitor misses and the unapplied cycles), p99.9 controller
state-to-command latency below min(500 us, T/2) (500 us = half the 1 kHz period), no trip. With N cycles
one miss is 1e6/N ppm: below 100 000 cycles "0 misses" does not resolve 10 ppm, the table says so.

    .venv/bin/python bench/bench_live.py --quick
    .venv/bin/python bench/bench_live.py --cycles 20000 --out out/bench_live.json
    .venv/bin/python bench/bench_live.py --rates 1000 --cycles 100000 --placements same --out out/1k.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import signal
import socket
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from grind.service import ServiceProcess  # noqa: E402

DEFAULT_CONFIG = "configs/case3_1khz_tuned.yaml"
PHYSICS_RATE_HZ = 20_000
PASS_S = 1.8  # the case-3 scan: (30 mm + 2 x 3 mm) / 20 mm/s
MAX_PASSES = 50  # scenario.passes range
PLACEMENTS = ("none", "split", "same", "split-all", "same-all")
TARGET_PPM = 10.0
TARGET_P999_US = 500.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_overrides(rate_hz: float, cycles: int, mode: str, trip_limit_s: float, scaled_budgets: bool,
                  port: int) -> list[str]:
    """The --set overrides shared by both processes for one run."""
    T = 1.0 / rate_hz
    total_s = cycles * T
    passes = max(1, min(MAX_PASSES, round(total_s / PASS_S)))
    sets = [
        f"control.period_s={T!r}",
        f"plant.physics_rate_hz={PHYSICS_RATE_HZ}",
        f"scenario.passes={passes}",
        f"scenario.pass_duration_s={total_s / passes!r}",
        f"transport.clock={mode}",
        f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{port}]",
        f"plant.watchdog_s={trip_limit_s}",
        f"timing.consecutive_miss_limit_s={trip_limit_s}",
    ]
    if scaled_budgets:
        us = T * 1e6
        sets.append(f"timing.budgets_us={{lateness_us: {0.5 * us:g}, compute_us: {0.5 * us:g}, "
                    f"state_age_us: {1.5 * us:g}, rtt_us: {2.0 * us:g}}}")
    return sets


def placement_cpus(placement: str, cpu_a: int, cpu_b: int) -> dict[str, tuple[list[int] | None, bool]]:
    """role -> (CPUs of its loop thread or None, whether the whole process is pinned to them)."""
    whole = placement.endswith("-all")
    base = placement.removesuffix("-all")
    if base == "none":
        return {"plant": (None, False), "controller": (None, False)}
    if base == "split":
        return {"plant": ([cpu_a], whole), "controller": ([cpu_b], whole)}
    if base == "same":
        return {"plant": ([cpu_b], whole), "controller": ([cpu_b], whole)}
    raise ValueError(f"unknown placement {placement!r}")


def proc_cpu_s(pid: int) -> float | None:
    """user + sys seconds of a live process (all its threads) from /proc/PID/stat."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime, stime (fields 14, 15)


def machine_busy_s() -> float:
    """Busy CPU-seconds of the whole machine since boot (all CPUs, /proc/stat; idle and iowait excluded)."""
    parts = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    v = [int(x) for x in parts]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return (sum(v[:8]) - idle) / CLK_TCK  # user..steal; guest time is already inside user


class Child(ServiceProcess):
    """One daemon started like a systemd service (grind.service): its own NOTIFY_SOCKET, output to a log file."""

    def __init__(self, role: str, config: str, out: Path, sets: list[str], pin: list[int] | None,
                 rerun: str = "off"):
        argv = [sys.executable, "-m", "grind.cli", role, config, "--out", str(out), "--rerun", rerun]
        for s in sets:
            argv += ["--set", s]
        super().__init__(role, argv, out.parent / f"{out.name}-{role}.log", out.parent / f"{out.name}-{role}.notify",
                         cwd=REPO, preexec_fn=(lambda: os.sched_setaffinity(0, pin)) if pin else None)


def _q(timing: dict, name: str) -> dict | None:
    q = (timing or {}).get("quantities", {}).get(name)
    if not q or not q.get("count"):
        return None
    return {k: q.get(k) for k in ("count", "p50", "p99", "p999", "max", "budget", "over_budget")}


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def run_once(config: str, rate_hz: float, mode: str, placement: str, cycles: int, args, work: Path) -> dict:
    port = free_port()
    name = f"r{int(rate_hz)}-{mode}-{placement}"
    out = work / name
    out.mkdir(parents=True, exist_ok=True)
    sets = run_overrides(rate_hz, cycles, mode, args.trip_limit_s, not args.fixed_budgets, port)
    sets += list(getattr(args, "extra_sets", None) or [])  # e.g. transport.zenoh.rx=poll (bench_rt_path --rx)
    from protocol.security import ephemeral_key_file

    sets.append(f"security.key_path={ephemeral_key_file()}")  # the pair's run key (security.mode mac)
    cpus = placement_cpus(placement, args.cpus[0], args.cpus[1])
    from hil_core.config_load import load_config

    cfg = load_config(str(REPO / config), sets)  # refuse a bad override before starting anything
    n_cycles = int(round(cfg.pass_duration_s * cfg.scenario.passes / cfg.control.period_s))
    children = {}
    for role in ("plant", "controller"):
        loop_cpus, whole = cpus[role]
        role_sets = sets + ([f"rt.cpu_affinity={loop_cpus}"] if loop_cpus is not None else [])
        role_sets += list((getattr(args, "role_sets", None) or {}).get(role, []))  # e.g. one side's rx
        children[role] = Child(role, config, out, role_sets, loop_cpus if whole else None,
                               getattr(args, "rerun", "off"))
    expected_s = n_cycles * cfg.control.period_s
    t0 = time.monotonic()
    load0 = os.getloadavg()
    samples: list[tuple[float, float, float | None, float | None]] = []
    t_ready = None
    t_loop = None  # CLOCK_MONOTONIC, s: when the plant's loop started (bench_rt_path places its cycles in time)
    next_sample = 0.0
    deadline = t0 + 60.0 + expected_s * 3
    killed = None
    try:
        while not all(c.reap() for c in children.values()):
            now = time.monotonic()
            for c in children.values():
                c.poll_notify()
            if t_loop is None and children["plant"].status.startswith("plant running"):
                t_loop = now  # the plant's STATUS= just before its timed loop (seen within this poll's 20 ms)
            if t_ready is None and all(c.ready for c in children.values()):
                t_ready = now
            if t_ready is not None and now >= next_sample:
                next_sample = now + 0.1
                samples.append((now, machine_busy_s(), proc_cpu_s(children["plant"].pid),
                                proc_cpu_s(children["controller"].pid)))
            if now > deadline and killed is None:
                killed = "timeout"
                for c in children.values():
                    c.signal(signal.SIGTERM)
                deadline = now + 10.0
            elif now > deadline:
                for c in children.values():
                    c.signal(signal.SIGKILL)
            # one side ended: give the other its own safe stop (watchdog / peer lost), then insist
            ended = [c for c in children.values() if c.exit_code is not None]
            if ended and killed is None and now - min(c.t_exit for c in ended) > 10.0:
                killed = "the other process did not stop"
                for c in children.values():
                    c.signal(signal.SIGTERM)
                deadline = now + 5.0
            time.sleep(0.02)
    finally:
        for c in children.values():
            c.close()
    load1 = os.getloadavg()

    m = _read(out / "metrics.json") or {}
    pm = _read(out / "plant_metrics.json") or {}
    ct, pt = m.get("timing") or {}, pm.get("timing") or {}
    res: dict = {
        "rate_hz": rate_hz, "mode": mode, "placement": placement,
        "loop_cpus": {r: cpus[r][0] for r in cpus}, "whole_process_pinned": {r: cpus[r][1] for r in cpus},
        "cycles_requested": n_cycles, "duration_s": round(expected_s, 6),
        "exit_codes": {r: c.exit_code for r, c in children.items()},
        "status": {"controller": m.get("status"), "plant": pm.get("status")},
        "killed": killed,
        "controller": {
            "cycles": ct.get("cycles"), "misses": ct.get("misses"), "marked_misses": ct.get("marked_misses"),
            "misses_per_million": ct.get("misses_per_million"),
            "max_consecutive_misses": ct.get("max_consecutive_misses"),
            "state_to_command_us": _q(ct, "state_to_command_us"), "lateness_us": _q(ct, "lateness_us"),
            "state_age_us": _q(ct, "state_age_us"), "compute_us": _q(ct, "compute_us"),
            "period_us": _q(ct, "period_us"), "commands": m.get("commands"), "rt": m.get("rt"),
            "realtime_factor": m.get("realtime_factor"),
        },
        "plant": {
            "cycles": pt.get("cycles"), "misses": pt.get("misses"), "marked_misses": pt.get("marked_misses"),
            "misses_per_million": pt.get("misses_per_million"),
            "max_consecutive_misses": pt.get("max_consecutive_misses"),
            "rtt_us": _q(pt, "rtt_us"), "lateness_us": _q(pt, "lateness_us"),
            "compute_us": _q(pt, "compute_us"), "cycle_parts": pt.get("cycle_parts"), "warm_ups": pt.get("warm_ups"),
            "overrun_ticks": pt.get("overrun_ticks"), "commands": pm.get("commands"), "rt": pm.get("rt"),
            "realtime_factor": pm.get("realtime_factor"),
        },
        "plant_fault": pm.get("fault"),
        "kn_switch": pt.get("kn_switch") or ct.get("kn_switch"),
        "fn_feature_median_N": pm.get("fn_feature_median_N"),
        "loadavg_start": [round(x, 2) for x in load0], "loadavg_end": [round(x, 2) for x in load1],
        "plant_loop_start_monotonic_s": t_loop, "out_dir": str(out),
    }
    # CPU per process over each child's whole life (os.wait4) ...
    for role, c in children.items():
        ru = c.rusage
        wall = (c.t_exit or time.monotonic()) - c.t_start
        if ru is not None:
            res[role]["cpu_user_s"] = round(ru.ru_utime, 3)
            res[role]["cpu_sys_s"] = round(ru.ru_stime, 3)
            res[role]["wall_s"] = round(wall, 3)
            res[role]["cpu_total_frac"] = round((ru.ru_utime + ru.ru_stime) / wall, 3) if wall > 0 else None
    # ... and over the steady part of the loop (start-up imports and output writing left out)
    if t_ready is not None:
        win = [s for s in samples if t_ready + 0.5 <= s[0] <= t_ready + expected_s - 0.25
               and s[2] is not None and s[3] is not None]
        if len(win) >= 2:
            (ta, ma, pa, ca), (tb, mb, pb, cb) = win[0], win[-1]
            dt = tb - ta
            res["plant"]["cpu_loop_frac"] = round((pb - pa) / dt, 3)
            res["controller"]["cpu_loop_frac"] = round((cb - ca) / dt, 3)
            res["cpu_window_s"] = round(dt, 2)
            res["other_load_cpus"] = round(max(0.0, (mb - ma) - (pb - pa) - (cb - ca)) / dt, 2)
    pc = res["plant"]["commands"] or {}
    if pc and res["plant"]["cycles"]:
        # cycle 0 is primed (applied before the timer starts); every other cycle should apply its command
        unapplied = sum(pc.get(k, 0) for k in ("held_last", "substitute_hold", "safe_reaction"))
        res["plant"]["unapplied"] = unapplied
        res["plant"]["unapplied_per_million"] = unapplied * 1e6 / res["plant"]["cycles"]
    res["target"] = judge(res)
    if any(v != 0 for v in res["exit_codes"].values()):
        res["log_tail"] = {r: c.log_tail() for r, c in children.items()}
    return res


def judge(r: dict) -> dict:
    """The target for this run: both processes <= 10 misses per million cycles, p99.9 state-to-command
    latency below min(500 us, half a period), no trip. `resolvable` says whether the cycle count can show
    10 ppm at all."""
    limit_us = min(TARGET_P999_US, 0.5e6 / r["rate_hz"])
    s2c = r["controller"].get("state_to_command_us") or {}
    ppm = [r["controller"].get("misses_per_million"), r["plant"].get("misses_per_million"),
           r["plant"].get("unapplied_per_million")]
    ok_status = r["status"]["controller"] == "ok" and r["status"]["plant"] == "ok"
    ok_ppm = all(p is not None and p <= TARGET_PPM for p in ppm)
    ok_lat = s2c.get("p999") is not None and s2c["p999"] < limit_us
    cycles = r["plant"].get("cycles") or 0
    return {"p999_limit_us": limit_us, "ok_misses": ok_ppm, "ok_latency": ok_lat, "ok_status": ok_status,
            "meets": ok_ppm and ok_lat and ok_status, "resolvable": cycles >= 1e6 / TARGET_PPM,
            "ppm_per_miss": round(1e6 / cycles, 1) if cycles else None}


def fmt(v, nd=0) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        if math.isnan(v):
            return "-"
        return f"{v:.{nd}f}"
    return str(v)


def row(r: dict) -> list[str]:
    c, p = r["controller"], r["plant"]
    s2c = c.get("state_to_command_us") or {}
    rtt = p.get("rtt_us") or {}
    late = c.get("lateness_us") or {}
    age = c.get("state_age_us") or {}
    kn = r.get("kn_switch") or {}
    t = r["target"]
    trip = "ok" if t["ok_status"] else "TRIP"
    verdict = ("yes" if t["meets"] else "no") + ("" if t["resolvable"] else "*")
    return [
        f"{r['rate_hz'] / 1000:g}k", r["mode"][:4], r["placement"], fmt(p.get("cycles")),
        "/".join(fmt(s2c.get(k)) for k in ("p50", "p99", "p999", "max")),
        "/".join(fmt(rtt.get(k)) for k in ("p50", "p999")),
        "/".join(fmt(late.get(k)) for k in ("p99", "p999")) if late else "-",
        "/".join(fmt(age.get(k)) for k in ("p50", "p999")),
        f"{fmt(c.get('misses'))}/{fmt(p.get('misses'))}/{fmt(p.get('unapplied'))}",
        f"{fmt(c.get('misses_per_million'))}/{fmt(p.get('misses_per_million'))}",
        f"{fmt(c.get('max_consecutive_misses'))}/{fmt(p.get('max_consecutive_misses'))}",
        f"{fmt(kn.get('p50_us'))}/{fmt(kn.get('max_us'))} ({fmt(kn.get('events'))})",
        f"{fmt(p.get('cpu_loop_frac'), 2)}/{fmt(c.get('cpu_loop_frac'), 2)}",
        fmt(r.get("other_load_cpus"), 2), trip, verdict,
    ]


HEAD = ["rate", "clock", "place", "cycles", "s2c p50/p99/p99.9/max us", "rtt p50/p99.9", "late p99/p99.9",
        "age p50/p99.9", "miss c/p/unappl", "ppm c/p", "run c/p", "kn p50/max us (n)", "cpu p/c", "other",
        "status", "target"]


def table(results: list[dict]) -> str:
    rows = [HEAD] + [row(r) for r in results]
    w = [max(len(x[i]) for x in rows) for i in range(len(HEAD))]
    lines = ["  ".join(x[i].ljust(w[i]) for i in range(len(HEAD))) for x in rows]
    lines.insert(1, "  ".join("-" * n for n in w))
    return "\n".join(lines)


def best(results: list[dict]) -> dict:
    """Highest rate meeting the target, per clock mode and overall; the best placement per mode and rate
    (fewest misses of both processes, then lowest p99.9 state-to-command latency)."""
    out: dict = {"highest_rate_meeting_target": {}, "best_placement": {}}
    for mode in sorted({r["mode"] for r in results}):
        ok = [r for r in results if r["mode"] == mode and r["target"]["meets"]]
        top = max(ok, key=lambda r: r["rate_hz"]) if ok else None
        out["highest_rate_meeting_target"][mode] = (
            {"rate_hz": top["rate_hz"], "placement": top["placement"],
             "resolvable": top["target"]["resolvable"]} if top else None)
        for rate in sorted({r["rate_hz"] for r in results if r["mode"] == mode}):
            rs = [r for r in results if r["mode"] == mode and r["rate_hz"] == rate]

            def key(r):
                s2c = r["controller"].get("state_to_command_us") or {}
                return ((r["controller"].get("misses") or 0) + (r["plant"].get("misses") or 0)
                        + (r["plant"].get("unapplied") or 0)
                        + (0 if r["target"]["ok_status"] else 10**9), s2c.get("p999") or math.inf)
            ran = [r for r in rs if r["target"]["ok_status"]]  # a placement whose runs all tripped is no best
            out["best_placement"][f"{mode} {rate:g} Hz"] = min(ran, key=key)["placement"] if ran else None
    return out


def machine_info() -> dict:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"host": platform.node(), "kernel": platform.release(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "cpu_model": model,
            "preempt_rt": "PREEMPT_RT" in platform.version() or "PREEMPT RT" in platform.version(),
            "kernel_version": platform.version(), "euid": os.geteuid()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=DEFAULT_CONFIG, help=f"scenario (default {DEFAULT_CONFIG})")
    ap.add_argument("--cycles", type=int, default=20000, help="plant cycles per run, any rate")
    ap.add_argument("--rates", default="1000,2000,5000", help="control rates, Hz (comma list)")
    ap.add_argument("--modes", default="plant,controller", help="transport.clock values (comma list)")
    ap.add_argument("--placements", default="none,split,same",
                    help=f"comma list of {', '.join(PLACEMENTS)}")
    ap.add_argument("--cpus", default="0,1", help="CPU A,B for the placements (default 0,1)")
    ap.add_argument("--trip-limit-s", type=float, default=0.5,
                    help="plant.watchdog_s and the consecutive-miss limits for the runs, s (default 0.5)")
    ap.add_argument("--fixed-budgets", action="store_true",
                    help="keep the config's budgets in us at every rate (default: scaled with T)")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2000 cycles, placement none (< 60 s)")
    ap.add_argument("--out", help="write all runs as JSON here")
    ap.add_argument("--keep", help="keep each run's output directory under this folder")
    args = ap.parse_args(argv)
    if args.quick:
        args.cycles = 2000
        args.placements = "none"
    args.cpus = [int(x) for x in args.cpus.split(",")]
    rates = [float(x) for x in args.rates.split(",")]
    modes = args.modes.split(",")
    placements = args.placements.split(",")
    for p in placements:
        if p not in PLACEMENTS:
            ap.error(f"unknown placement {p!r}")
    for m in modes:
        if m not in ("plant", "controller"):
            ap.error(f"unknown clock mode {m!r}")
    if len(args.cpus) != 2 or any(c not in os.sched_getaffinity(0) for c in args.cpus):
        ap.error(f"--cpus needs two CPUs of this machine {sorted(os.sched_getaffinity(0))}")

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-live-"))
    work.mkdir(parents=True, exist_ok=True)
    info = machine_info()
    print(f"bench_live: {info['cpus']} CPUs ({info['cpu_model']}), kernel {info['kernel']}, "
          f"python {info['python']}, {args.cycles} cycles per run, config {args.config}", flush=True)
    results = []
    t_all = time.monotonic()
    try:
        for rate in rates:
            for mode in modes:
                for placement in placements:
                    t = time.monotonic()
                    r = run_once(args.config, rate, mode, placement, args.cycles, args, work)
                    results.append(r)
                    s2c = r["controller"].get("state_to_command_us") or {}
                    codes = r["exit_codes"]
                    print(f"  {rate:g} Hz {mode:<10} {placement:<9} {time.monotonic() - t:5.1f} s: "
                          f"s2c p99.9 {fmt(s2c.get('p999'))} us, misses c/p "
                          f"{fmt(r['controller'].get('misses'))}/{fmt(r['plant'].get('misses'))}, "
                          f"status {r['status']}" + (f", exit {codes}" if any(codes.values()) else ""),
                          flush=True)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    summary = best(results)
    doc = {"machine": info, "cycles_per_run": args.cycles, "config": args.config,
           "budgets": "fixed" if args.fixed_budgets else "scaled with the period",
           "trip_limit_s": args.trip_limit_s, "cpus": args.cpus,
           "wall_s": round(time.monotonic() - t_all, 1), "summary": summary, "runs": results}
    print()
    print(table(results))
    print("columns: c = controller, p = plant; s2c = controller state sent -> command sent; rtt =\n"
          "  plant state sent -> command received; unappl = plant cycles without their due command;\n"
          "  late = controller wake-up lateness (controller clock); age = state age at use; run = longest\n"
          "  run of consecutive misses; kn = plant sample with Fn > F_nmax -> kn-active command applied;\n"
          "  cpu = loop CPU share per process; other = the rest of the machine's load, CPUs; target * =\n"
          "  too few cycles to resolve 10 ppm")
    for mode, top in summary["highest_rate_meeting_target"].items():
        print(f"highest rate meeting the target, clock {mode}: "
              + (f"{top['rate_hz']:g} Hz ({top['placement']}"
                 + (")" if top["resolvable"] else ", cycles too few to resolve 10 ppm)") if top else "none"))
    bp = summary["best_placement"]
    print("best placement: " + ", ".join(f"{k}: {v or 'n/a (all tripped)'}" for k, v in bp.items()))
    print(f"total wall {doc['wall_s']} s, load average now {os.getloadavg()[0]:.2f}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
