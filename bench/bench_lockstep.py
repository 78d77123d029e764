"""How fast the live pair runs in lockstep (transport.clock lockstep, docs/lockstep.md), not a test.

Per run: `grind up CONFIG --set transport.clock=lockstep` (two processes, Zenoh tcp loopback, telemetry off)
for --passes passes of the config's scenario; reported from its metrics: wall time of the plant's loop,
realtime factor (plant time / loop wall time), the plant's round trip state sent -> command received
(rtt_us p50 / p99 / p99.9), and whether the plant's metrics are `grind sim`'s to 1e-9 (they must be). The
baseline in the same run: `grind sim` of the same config in this process (its realtime factor), and the
machine's load average before and after each run (this VM's floor moves 2x within an hour).

    .venv/bin/python bench/bench_lockstep.py --repeats 3
    .venv/bin/python bench/bench_lockstep.py --repeats 5 --passes 4 --out out/bench_lockstep.json
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from grind.sim import simulate  # noqa: E402
from hil_core.config_load import load_config as load_with_overrides  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def same_as_sim(pm: dict, sim: dict) -> bool:
    for key, want in sim.items():
        if key in ("wall_time_s", "realtime_factor", "config", "passes") or not isinstance(want, (int, float)):
            continue
        got = pm.get(key)
        if got is None or abs(got - want) > 1e-9 * max(1.0, abs(want)):
            return False
    return True


def run_once(config: str, sets: list[str], work: Path) -> dict:
    out = work / f"run-{time.monotonic_ns()}"
    argv = [sys.executable, "-m", "grind.cli", "up", config, "--out", str(out), "--rerun", "off"]
    for s in [*sets, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]:
        argv += ["--set", s]
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, RERUN_ANALYTICS="0"))
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        return {"ok": False, "rc": p.returncode, "tail": (p.stdout + p.stderr)[-2000:]}
    pm = json.loads((out / "plant_metrics.json").read_text())
    rtt = pm["timing"]["quantities"]["rtt_us"]
    return {"ok": True, "up_wall_s": round(wall, 2), "realtime_factor": pm["realtime_factor"],
            "rtt_us": {k: rtt.get(k) for k in ("p50", "p99", "p999", "max")}, "misses": pm["timing"]["misses"],
            "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2), "plant": pm}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "case3_1khz_tuned.yaml"))
    ap.add_argument("--passes", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    sets = [f"scenario.passes={args.passes}", "transport.clock=lockstep"]
    cfg = load_with_overrides(args.config, sets)
    sim_runs = [simulate(cfg) for _ in range(args.repeats)]
    sim = sim_runs[0].metrics
    sim_rtf = statistics.median(r.metrics["realtime_factor"] for r in sim_runs)
    print(f"bench_lockstep: {os.cpu_count()} CPUs, {args.config} x {args.passes} passes "
          f"({sim['sim_time_s']:g} s plant time), grind sim realtime factor {sim_rtf:g} (median of {args.repeats})")
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_lockstep-") as work:
        for i in range(args.repeats):
            r = run_once(args.config, sets, Path(work))
            if r["ok"]:
                r["same_as_sim"] = same_as_sim(r.pop("plant"), sim)
                rtf = r["realtime_factor"]
                print(f"  run {i + 1}: realtime factor {rtf:g} ({rtf / sim_rtf:.3f} x "
                      f"grind sim), rtt p50/p99/p99.9 {r['rtt_us']['p50']}/{r['rtt_us']['p99']}/{r['rtt_us']['p999']} "
                      f"us, misses {r['misses']}, = sim: {r['same_as_sim']}, load {r['load_before']} -> "
                      f"{r['load_after']}")
            else:
                print(f"  run {i + 1}: FAILED rc {r['rc']}\n{r['tail']}")
            results.append(r)
    ok = [r for r in results if r["ok"]]
    summary = {"sim_realtime_factor": sim_rtf, "runs": results,
               "median_realtime_factor": statistics.median(r["realtime_factor"] for r in ok) if ok else None,
               "all_same_as_sim": bool(ok) and all(r["same_as_sim"] for r in ok) and len(ok) == len(results)}
    print(f"median realtime factor {summary['median_realtime_factor']}, every run = grind sim: "
          f"{summary['all_same_as_sim']}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=2) + "\n")
    return 0 if summary["all_same_as_sim"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
