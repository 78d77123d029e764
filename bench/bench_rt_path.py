"""The live real-time path against the machine's floors, interleaved in one invocation (not a test).

Per round, in this order (so slow drift of the machine hits every leg alike):
  (a) floor    raw Zenoh-Python round trip between two processes, one every period, tagged replies
               (bench/zenoh_floor.py, pull style: the echo's loop blocks in a FifoChannel recv())
  (b) loop     the bare FixedRateTimer loop, SCHED_FIFO + mlockall (bench/bench_loop_jitter.py --child rt):
               ticks later than half a period
  (c) wire     ZenohTransport JointState -> TorqueCommand ping-pong at the same pacing (bench_zenoh_rtt.py):
               codec, InboundFilter, callback -> queue -> recv()
  (d) pair     the live pair, telemetry off (bench_live.run_once, case3_1khz_tuned, plant clock)
  (e) pair+tel the same, both processes saving a Rerun recording
  (f) pair+hog optional (--hogs N): (d) with N `while True: pass` processes at normal priority alongside

Then the targets' ratios: wire / floor (p50, p99); pair rtt p50 against floor p50 + plant compute p50 +
controller compute p50 + 50 us; plant cycles that did not apply their command against 2 x the loop's
late ticks (scaled to the pair's cycle count) + 10 per million; telemetry on / off; hogs / no hogs.
Every figure is pooled over the rounds (the percentile of the pooled round medians is not used).
The floor-aware line is also given round by round (each round's unapplied commands against the bound from that
round's own loop and floor legs: summary.per_round_floor_aware, and per leg rounds_within_floor_bound "N of M").
--placement P adds the pair pinned as bench_live places it (split, same, split-all, same-all), interleaved.

What the machine did in each leg (bench/machine_counters.py), in rounds[i]["machine"][leg] and printed as a table
at the end: per CPU the steal, irq and softirq ms (/proc/stat deltas; also per second of the leg, since the legs
differ in length), the machine's interrupts and context switches per second, the voluntary and involuntary
context switches of the bench process and of the leg's children (getrusage), and the worst 100 ms window of
steal and softirq (a sampler process started once per run). So a round whose pair lost a burst can be checked
for steal or interrupts its floor leg did not have.

--pair-length-floor also runs, each round after the others, a floor leg of --cycles pings and a loop leg of
--cycles / --rate-hz seconds (floor_pairlen, loop_pairlen: as long as the pair leg, where the default floor and
loop legs are --pings and --loop-s long): a stall that comes every few seconds is as likely to land in them as in
the pair. Each round's bound from them is reported beside the default one (per_round_floor_aware[i]
["floor_bound_pairlen_per_million"], per leg "rounds_within_pairlen_floor_bound"); the default bound, and the
targets, stay those of the --pings / --loop-s legs.

    .venv/bin/python bench/bench_rt_path.py --rounds 2 --cycles 5000 --out out/rt_path.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

import bench_live  # noqa: E402
import bench_zenoh_rtt  # noqa: E402
import machine_counters  # noqa: E402
import zenoh_floor  # noqa: E402

CONFIG = "configs/case3_1khz_tuned.yaml"


def leg_floor(n: int, period_s: float, port: int) -> dict:
    return zenoh_floor.ping(f"tcp/127.0.0.1:{port}", "pull", n, period_s, (None, None))


def leg_loop(seconds: float, rate_hz: float) -> dict:
    cmd = [sys.executable, str(REPO / "bench" / "bench_loop_jitter.py"), "--child", "rt", "--seconds", str(seconds),
           "--rate-hz", str(rate_hz)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    return {"ticks": r["ticks"], "skipped": r["skipped_ticks"], "late_half_period": r["late_half_period"],
            "lateness_us": r["lateness_us"], "rt": r["rt"]}


def leg_wire(n: int, period_s: float, rx: str = "pull") -> dict:
    r = bench_zenoh_rtt.run_variant(n, 300, None, period_s, rx)
    return {"p50_us": r["p50_us"], "p99_us": r["p99_us"], "p999_us": r["p99_9_us"], "max_us": r["max_us"],
            "lost": r["lost"]}


class IdleSpinners:
    """One busy loop per CPU at SCHED_IDLE (runs only when nothing else wants the CPU): the vCPUs never halt,
    so a wake-up needs no exit to the hypervisor. An experiment (--awake), not a product setting."""

    CODE = "import os; os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))\nwhile True: pass"

    def __enter__(self):
        self.procs = [subprocess.Popen([sys.executable, "-c", self.CODE],
                                       preexec_fn=lambda c=c: os.sched_setaffinity(0, {c}))
                      for c in sorted(os.sched_getaffinity(0))]
        time.sleep(0.3)
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
            p.wait()


def leg_pair(cycles: int, rate_hz: float, rerun: str, work: Path, hogs: int = 0, rx: str = "pull",
             extra_sets: tuple[str, ...] = (), placement: str = "none") -> dict:
    # placement: bench_live's (none: unpinned; split: the plant's loop thread on CPU 0, the controller's on 1,
    # rt.cpu_affinity; same: both on 1; -all: the whole process pinned, Zenoh's threads too)
    # rx: callback | pull (both sides), or pull-controller (the controller pulls, the plant keeps callbacks)
    role_rx = {"plant": rx, "controller": rx}
    if rx == "pull-controller":
        role_rx = {"plant": "callback", "controller": "pull"}
    args = argparse.Namespace(trip_limit_s=0.5, fixed_budgets=False, cpus=(0, 1), rerun=rerun,
                              role_sets={role: [f"transport.zenoh.rx={v}", *extra_sets] for role, v in role_rx.items()})
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(hogs)]
    try:
        r = bench_live.run_once(CONFIG, rate_hz, "plant", placement, cycles, args, work)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    p, c = r["plant"], r["controller"]
    lost_at = []  # the cycles the plant did not apply its command in, placed in time (CLOCK_MONOTONIC s)
    ts = Path(r["out_dir"]) / "plant_timeseries.csv"
    if r.get("plant_loop_start_monotonic_s") is not None and ts.exists():
        seqs = np.genfromtxt(ts, delimiter=",", names=True, usecols=("cmd_state_seq",))["cmd_state_seq"]
        lost_at = [r["plant_loop_start_monotonic_s"] + k / rate_hz for k in np.flatnonzero(~(seqs >= 0))]
    return {
        "_lost_at": lost_at,
        "cycles": p["cycles"], "plant_misses": p["misses"], "unapplied": p.get("unapplied"),
        "controller_misses": c["misses"], "exit_codes": r["exit_codes"], "status": r["status"],
        "rtt_us": p["rtt_us"], "plant_compute_us": p["compute_us"], "controller_compute_us": c["compute_us"],
        "plant_cycle_parts": p.get("cycle_parts"), "plant_warm_ups": p.get("warm_ups"),
        "state_to_command_us": c["state_to_command_us"], "plant_lateness_us": p["lateness_us"],
        "late_commands": (p.get("commands") or {}).get("late_commands"),
    }


def med(xs):
    xs = [x for x in xs if x is not None]
    return round(statistics.median(xs), 1) if xs else None


def q(d: dict | None, k: str):
    return None if not d else d.get(k)


def round_bound(lp: dict, fr: dict) -> float:
    """One round's floor-aware bound per million: 2 x (the loop's ticks later than half a period / its ticks +
    the floor's round trips over 0.9 T / its pings) x 1e6 + 10."""
    return round(2 * (lp["late_half_period"] / max(1, lp["ticks"]) + fr["over_0p9_period"] / max(1, fr["n"])) * 1e6
                 + 10, 1)


def machine_table(rounds: list[dict]) -> list[str]:
    """One line per round and leg: what the machine did (bench/machine_counters.py), the pair's losses beside."""
    lines = ["round leg                  wall_s steal_ms/s softirq_ms/s worst100ms(steal,softirq)_ms "
             "intr/s ctxt/s children_csw(vol,invol) lost_per_million"]
    for i, r in enumerate(rounds):
        for leg, m in (r.get("machine") or {}).items():
            lost = ""
            if leg.startswith("pair") and r.get(leg, {}).get("cycles"):
                lost = round((r[leg]["unapplied"] or 0) * 1e6 / r[leg]["cycles"])
                a = m.get("lost_cycles") or {}
                if a.get("windows"):
                    lost = (f"{lost} (in steal windows {a['events_in_steal_windows']}/{a['events']}, bursts "
                            f"{a['burst_windows']}: steal {a['burst_windows_with_steal']}, next to steal "
                            f"{a['burst_windows_next_to_steal']}, softirq > median "
                            f"{a['burst_windows_softirq_over_median']})")
            lines.append(f"{i + 1:>5} {leg:<20} {m['wall_s']:>6} {m['steal_ms_per_s']:>10} {m['softirq_ms_per_s']:>12} "
                         f"{m.get('worst_100ms_steal_ms', '-')!s:>14},{m.get('worst_100ms_softirq_ms', '-')!s:<14} "
                         f"{m['intr_per_s']:>6} {m['ctxt_per_s']:>6} "
                         f"{m['children_csw']['voluntary']:>10},{m['children_csw']['involuntary']:<12} {lost}")
    return lines


def summarize(rounds: list[dict], cycles: int) -> dict:
    s: dict = {}
    fl = [r["floor"] for r in rounds]
    wi = [r["wire"] for r in rounds]
    s["floor_p50_us"], s["floor_p99_us"] = med([x["p50_us"] for x in fl]), med([x["p99_us"] for x in fl])
    s["wire_p50_us"], s["wire_p99_us"] = med([x["p50_us"] for x in wi]), med([x["p99_us"] for x in wi])
    s["wire_over_floor_p50"] = round(s["wire_p50_us"] / s["floor_p50_us"], 2)
    s["wire_over_floor_p99"] = round(s["wire_p99_us"] / s["floor_p99_us"], 2)
    # raw round trips longer than 0.9 period: a pair whose answers took that long would miss those cycles
    s["floor_over_0p9_period_per_million"] = round(
        sum(x["over_0p9_period"] for x in fl) * 1e6 / max(1, sum(x["n"] for x in fl)), 0)
    lp = [r["loop"] for r in rounds]
    late_frac = sum(x["late_half_period"] for x in lp) / max(1, sum(x["ticks"] for x in lp))
    s["loop_late_half_period_per_million"] = round(late_frac * 1e6, 1)
    if any("floor_dma" in r for r in rounds):
        s["floor_dma_p50_us"] = med([r["floor_dma"]["p50_us"] for r in rounds if "floor_dma" in r])
        s["floor_dma_p99_us"] = med([r["floor_dma"]["p99_us"] for r in rounds if "floor_dma" in r])
    if any("floor_awake" in r for r in rounds):
        s["floor_awake_p50_us"] = med([r["floor_awake"]["p50_us"] for r in rounds if "floor_awake" in r])
        s["floor_awake_p99_us"] = med([r["floor_awake"]["p99_us"] for r in rounds if "floor_awake" in r])
    for extra in sorted({k for r in rounds for k in r if k.startswith("wire_")}):  # --rx: other receive paths
        xs = [r[extra] for r in rounds if extra in r]
        s[f"{extra}_p50_us"], s[f"{extra}_p99_us"] = med([x["p50_us"] for x in xs]), med([x["p99_us"] for x in xs])
        s[f"{extra}_over_floor_p50"] = round(s[f"{extra}_p50_us"] / s["floor_p50_us"], 2)
        s[f"{extra}_over_floor_p99"] = round(s[f"{extra}_p99_us"] / s["floor_p99_us"], 2)
    pair_legs = sorted({k for r in rounds for k in r if k.startswith("pair_")})
    for leg in pair_legs:
        prs = [r[leg] for r in rounds if leg in r]
        if not prs:
            continue
        n = sum(x["cycles"] or 0 for x in prs)
        unapplied = sum((x["unapplied"] or 0) for x in prs)
        s[leg] = {
            "cycles": n, "unapplied": unapplied, "unapplied_per_million": round(unapplied * 1e6 / max(1, n), 0),
            "plant_misses": sum((x["plant_misses"] or 0) for x in prs),
            "rtt_p50_us": med([q(x["rtt_us"], "p50") for x in prs]),
            "rtt_p99_us": med([q(x["rtt_us"], "p99") for x in prs]),
            "plant_compute_p50_us": med([q(x["plant_compute_us"], "p50") for x in prs]),
            "controller_compute_p50_us": med([q(x["controller_compute_us"], "p50") for x in prs]),
            "s2c_p50_us": med([q(x["state_to_command_us"], "p50") for x in prs]),
            "s2c_p99_us": med([q(x["state_to_command_us"], "p99") for x in prs]),
            # plant.cycle_parts (a --variant ...=plant.cycle_parts=true): each part's p50, median over the rounds
            **({"plant_cycle_parts_p50_us": {k: med([x["plant_cycle_parts"][k]["p50"] for x in prs
                                                     if x.get("plant_cycle_parts")])
                                             for k in prs[0]["plant_cycle_parts"] if k != "cycles"}}
               if prs[0].get("plant_cycle_parts") else {}),
            "exit_codes": [x["exit_codes"] for x in prs],
        }
    off = s.get("pair_off")
    if off:
        bound = s["floor_p50_us"] + (off["plant_compute_p50_us"] or 0) + (off["controller_compute_p50_us"] or 0) + 50
        s["pair_rtt_p50_bound_us"] = round(bound, 1)
        s["miss_bound_per_million"] = round(2 * s["loop_late_half_period_per_million"] + 10, 1)
        # the same bound with the transport's own tail in it (not the target; the honest floor)
        s["miss_floor_bound_per_million"] = round(
            2 * (s["loop_late_half_period_per_million"] + s["floor_over_0p9_period_per_million"]) + 10, 1)
    # the floor-aware line round by round (the "in N of N rounds"): each round's unapplied commands per
    # million against the bound from that round's own loop and floor legs
    per_round = []
    for r in rounds:
        row = {"floor_bound_per_million": round_bound(r["loop"], r["floor"])}
        if "floor_pairlen" in r:  # --pair-length-floor: the same bound from legs as long as the pair's
            row["floor_bound_pairlen_per_million"] = round_bound(r["loop_pairlen"], r["floor_pairlen"])
        for leg in pair_legs:
            if leg in r and r[leg]["cycles"]:
                row[leg] = round((r[leg]["unapplied"] or 0) * 1e6 / r[leg]["cycles"], 0)
        per_round.append(row)
    s["per_round_floor_aware"] = per_round
    for leg in pair_legs:
        rows = [x for x in per_round if leg in x]
        met = sum(x[leg] <= x["floor_bound_per_million"] for x in rows)
        s[leg]["rounds_within_floor_bound"] = f"{met} of {len(rows)}"
        if rows and all("floor_bound_pairlen_per_million" in x for x in rows):
            met = sum(x[leg] <= x["floor_bound_pairlen_per_million"] for x in rows)
            s[leg]["rounds_within_pairlen_floor_bound"] = f"{met} of {len(rows)}"
    on = s.get("pair_save")
    if off and on:
        s["telemetry_misses_ratio"] = round((on["unapplied"] + 1) / (off["unapplied"] + 1), 2)
        s["telemetry_rtt_p99_ratio"] = round(on["rtt_p99_us"] / off["rtt_p99_us"], 2) if off["rtt_p99_us"] else None
    hog = s.get("pair_hogs")
    if off and hog:
        s["hogs_misses_ratio"] = round((hog["unapplied"] + 1) / (off["unapplied"] + 1), 2)
    return s


def targets(s: dict) -> dict:
    t = {
        "wire p50 <= 1.5 x floor p50": s["wire_over_floor_p50"] <= 1.5,
        "wire p99 <= 2 x floor p99": s["wire_over_floor_p99"] <= 2.0,
    }
    off, on = s.get("pair_off"), s.get("pair_save")
    if off:
        t["pair rtt p50 <= floor p50 + computes + 50 us"] = (off["rtt_p50_us"] or 1e9) <= s["pair_rtt_p50_bound_us"]
        t["pair (tel off) unapplied <= 2 x loop late + 10 ppm"] = \
            off["unapplied_per_million"] <= s["miss_bound_per_million"]
        t["(floor-aware) pair (tel off) unapplied <= 2 x (loop late + floor > 0.9 T) + 10 ppm"] = \
            off["unapplied_per_million"] <= s["miss_floor_bound_per_million"]
        got, of = off["rounds_within_floor_bound"].split(" of ")
        t[f"(floor-aware, round by round) pair (tel off) within its round's bound in every round ({got} of {of})"] = \
            got == of
    if on:
        t["pair (tel on) unapplied <= 2 x loop late + 10 ppm"] = \
            on["unapplied_per_million"] <= s["miss_bound_per_million"]
        t["telemetry: misses within 10 %, rtt p99 within 10 %"] = (
            s["telemetry_misses_ratio"] <= 1.1 and (s["telemetry_rtt_p99_ratio"] or 9) <= 1.1)
    if "hogs_misses_ratio" in s:
        t["two CPU hogs: misses at most 2x"] = s["hogs_misses_ratio"] <= 2.0
    return t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--cycles", type=int, default=5000, help="live pair cycles per leg and round")
    ap.add_argument("--pings", type=int, default=3000, help="round trips per floor / wire leg and round")
    ap.add_argument("--loop-s", type=float, default=5.0, help="bare loop seconds per round")
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--hogs", type=int, default=0, help="also run the pair with N CPU hogs (2 in the published runs)")
    ap.add_argument("--no-telemetry-leg", action="store_true")
    ap.add_argument("--awake", action="store_true", help="also: floor and pair with SCHED_IDLE spinners on every CPU")
    ap.add_argument("--rx", default="pull",
                    help="transport.zenoh.rx of the wire and pair legs; a comma list adds wire_<rx> / pair_off_<rx> "
                         "legs for the others, interleaved (callback, pull, pull-controller: only the "
                         "controller pulls)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE[;KEY=VALUE]",
                    help="also run the pair (telemetry off) with these --set overrides on both sides, as leg "
                         "pair_off_NAME, e.g. dma0=rt.cpu_dma_latency_us=0")
    ap.add_argument("--placement", action="append", default=[], metavar="PLACEMENT",
                    help="also run the pair (telemetry off) with bench_live's CPU placement (split, same, split-all, "
                         "same-all: rt.cpu_affinity of the loop threads, -all the whole processes on CPUs 0 / 1) "
                         "as leg pair_off_place_PLACEMENT, interleaved")
    ap.add_argument("--floor-dma-latency-us", type=int, default=None,
                    help="also measure the floor while holding this PM QoS request (root), leg floor_dma")
    ap.add_argument("--pair-length-floor", action="store_true",
                    help="also a floor leg of --cycles pings and a loop leg of --cycles / --rate-hz s per round "
                         "(floor_pairlen, loop_pairlen): the round's bound from legs as long as the pair's, reported "
                         "beside the default one (which stays the target's)")
    ap.add_argument("--out", help="write everything as JSON here")
    a = ap.parse_args()
    rxs = a.rx.split(",")
    variants = [(v.split("=", 1)[0], tuple(v.split("=", 1)[1].split(";"))) for v in a.variant]
    period = 1.0 / a.rate_hz
    rounds = []
    port = 18100
    t0 = time.time()
    sampler = None
    with tempfile.TemporaryDirectory(prefix="rt_path_") as tmp:
        sampler = machine_counters.MachineSampler(Path(tmp) / "machine.txt")
        try:
            for i in range(a.rounds):
                r: dict = {"machine": {}}

                def leg(key: str, fn, *args, r=r, i=i, **kw):
                    """r[key] = fn(...), with what the machine did meanwhile in r["machine"][key]."""
                    with machine_counters.Leg() as m:
                        r[key] = fn(*args, **kw)
                    r["machine"][key] = {**m.result, **sampler.worst(m.t0, m.t1)}
                    lost_at = r[key].pop("_lost_at", None) if isinstance(r[key], dict) else None
                    if lost_at is not None:  # a pair leg: its lost cycles against the machine's windows
                        r["machine"][key]["lost_cycles"] = sampler.attribute(m.t0, m.t1, lost_at)
                    print(f"round {i + 1}: {key} {json.dumps(r[key])[:400]}", flush=True)

                port += 1
                leg("floor", leg_floor, a.pings, period, port)
                if a.floor_dma_latency_us is not None:  # the floor with the same PM QoS request the variant holds
                    with open("/dev/cpu_dma_latency", "wb", buffering=0) as qos:
                        qos.write(struct.pack("<i", a.floor_dma_latency_us))
                        leg("floor_dma", leg_floor, a.pings, period, port + 700)
                leg("loop", leg_loop, a.loop_s, a.rate_hz)
                leg("wire", leg_wire, a.pings, period, rxs[0])
                leg("pair_off", leg_pair, a.cycles, a.rate_hz, "off", Path(tmp) / f"r{i}-off", rx=rxs[0])
                for rx in rxs[1:]:  # the other receive paths, interleaved with the first
                    if rx in ("callback", "pull"):  # the wire leg has no sides to mix
                        leg(f"wire_{rx}", leg_wire, a.pings, period, rx)
                    leg(f"pair_off_{rx}", leg_pair, a.cycles, a.rate_hz, "off", Path(tmp) / f"r{i}-off-{rx}", rx=rx)
                for name, sets in variants:  # --variant: the pair with extra settings, interleaved
                    leg(f"pair_off_{name}", leg_pair, a.cycles, a.rate_hz, "off", Path(tmp) / f"r{i}-{name}",
                        rx=rxs[0], extra_sets=sets)
                for pl in a.placement:  # --placement: the pair pinned, interleaved
                    leg(f"pair_off_place_{pl}", leg_pair, a.cycles, a.rate_hz, "off", Path(tmp) / f"r{i}-place-{pl}",
                        rx=rxs[0], placement=pl)
                if not a.no_telemetry_leg:
                    leg("pair_save", leg_pair, a.cycles, a.rate_hz, "save", Path(tmp) / f"r{i}-save", rx=rxs[0])
                if a.awake:
                    with IdleSpinners():
                        leg("floor_awake", leg_floor, a.pings, period, port + 500)
                        leg("pair_awake", leg_pair, a.cycles, a.rate_hz, "off", Path(tmp) / f"r{i}-awake", rx=rxs[0])
                if a.hogs:
                    leg("pair_hogs", leg_pair, a.cycles, a.rate_hz, "off", Path(tmp) / f"r{i}-hogs", a.hogs, rx=rxs[0])
                if a.pair_length_floor:  # the floor and the loop as long as the pair leg (the bound beside)
                    leg("floor_pairlen", leg_floor, a.cycles, period, port + 300)
                    leg("loop_pairlen", leg_loop, a.cycles / a.rate_hz, a.rate_hz)
                rounds.append(r)
        finally:
            sampler.close()
    s = summarize(rounds, a.cycles)
    t = targets(s)
    doc = {"bench": "rt_path", "host": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
           "kernel": platform.release(), "rate_hz": a.rate_hz, "rounds": rounds, "summary": s, "targets": t,
           "wall_s": round(time.time() - t0, 1), "loadavg_end": os.getloadavg()}
    print(json.dumps(s, indent=1))
    print("\n".join(machine_table(rounds)))
    for k, v in t.items():
        print(f"{'MET ' if v else 'MISS'} {k}")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
