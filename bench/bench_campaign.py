"""The campaign engine's speed-up and overhead: one campaign on 1 worker and on 2, against the single-run
wall time measured in the same invocation.

    .venv/bin/python bench/bench_campaign.py [--spec configs/campaigns/industrial_force_limit.yaml]
        [--draws 200] [--case lump_1mm] [--law force_limit] [--baseline-runs 10] [--out out/bench/campaign.json]

The spec's distributions on one case and one law (`--draws` runs). First the floor: `--baseline-runs`
draws of that campaign run one after another in this process (engine.run_case, what a worker runs),
median wall time per run = t_single. Then the campaign on a LocalCluster of 1 worker process and of 2
(grind.campaign.run_campaign, results to a temporary DIR as in `grind campaign`), each timed from the
first submit to the last row written (run_s) and with the cluster's start and warm-up (total_s).

Targets: T(2 workers) <= 0.6 x T(1 worker); overhead = T(w) / (N x t_single / w) <= 1.1.
On the 2-vCPU VM the client and the scheduler share the two cores with the workers, and other load moves
every figure: run it on a quiet machine and read the ratios, which are measured in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from grind.campaign import build_tasks, run_campaign  # noqa: E402
from grind.campaign_spec import spec_from_dict  # noqa: E402
from grind.engine import read_runs, run_case  # noqa: E402


def one_case_spec(path: Path, case: str, law: str, draws: int):
    raw = yaml.safe_load(path.read_text())
    cases = raw.get("cases") or {"base": {}}
    if case not in cases:
        sys.exit(f"--case: one of {', '.join(cases)}")
    raw["cases"] = {case: cases[case]}
    raw["grid"] = {"control.law": [law]}
    raw["samples"] = draws
    return spec_from_dict(raw, path)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--spec", default="configs/campaigns/industrial_force_limit.yaml")
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--case", default="lump_1mm")
    ap.add_argument("--law", default="force_limit")
    ap.add_argument("--baseline-runs", type=int, default=10)
    ap.add_argument("--workers", default="1,2", help="worker counts to time, in order")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    spec = one_case_spec(Path(a.spec), a.case, a.law, a.draws)
    load0 = os.getloadavg()

    tasks = build_tasks(spec, a.baseline_runs, set())
    run_case(tasks[0])  # imports and caches, as a worker's warm-up does
    walls = []
    for t in tasks:
        t0 = time.perf_counter()
        run_case(t)
        walls.append(time.perf_counter() - t0)
    t_single = statistics.median(walls)

    results = {}
    for w in (int(x) for x in a.workers.split(",")):
        with tempfile.TemporaryDirectory() as d:
            t0 = time.monotonic()
            stats, _, total = run_campaign(spec, Path(d), a.draws, workers=w, progress=False)
            total_s = time.monotonic() - t0
            table = read_runs(Path(d))
            rows = table.num_rows
            row_walls = [x for x in table.column("wall_time_s").to_pylist() if x is not None]
        ideal = a.draws * t_single / w
        results[w] = {"workers": w, "runs": rows, "run_s": round(stats.run_s, 3), "total_s": round(total_s, 3),
                      "startup_s": round(stats.startup_s, 3), "ideal_s": round(ideal, 3),
                      "overhead": round(stats.run_s / ideal, 3), "overhead_with_startup": round(total_s / ideal, 3),
                      # per run on the workers (config load + simulate): the rest of run_s is the engine's
                      "row_wall_median_s": round(statistics.median(row_walls), 4),
                      "workers_busy_fraction": round(sum(row_walls) / (stats.run_s * w), 3)}
    r = {"spec": a.spec, "case": a.case, "law": a.law, "draws": a.draws, "baseline_runs": a.baseline_runs,
         "t_single_median_s": round(t_single, 4), "t_single_min_s": round(min(walls), 4),
         "t_single_max_s": round(max(walls), 4), "campaigns": list(results.values()),
         "cpus": os.cpu_count(), "loadavg_start": load0, "loadavg_end": os.getloadavg(),
         "python": platform.python_version(), "machine": platform.machine(),
         "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if 1 in results and 2 in results:
        r["speedup_ratio_2_vs_1"] = round(results[2]["run_s"] / results[1]["run_s"], 3)
        r["speedup_ratio_2_vs_1_with_startup"] = round(results[2]["total_s"] / results[1]["total_s"], 3)
    print(json.dumps(r, indent=2))
    print(f"t_single {t_single * 1e3:.1f} ms (median of {len(walls)}); " + "; ".join(
        f"{c['workers']} worker(s): {c['run_s']:.1f} s (+{c['startup_s']:.1f} s start), overhead {c['overhead']:.2f} x"
        for c in results.values()) + (f"; 2 vs 1: {r['speedup_ratio_2_vs_1']:.2f} x (target <= 0.6)"
                                      if "speedup_ratio_2_vs_1" in r else ""), file=sys.stderr)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(r, indent=2) + "\n")


if __name__ == "__main__":
    main()
