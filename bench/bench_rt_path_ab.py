"""bench_rt_path.py of another tree (an older commit) and of this one, alternated round by round (not a test).

Each round runs `bench/bench_rt_path.py --rounds 1 ...` from the base tree (with this interpreter: its
children import the base tree's code, their working directory) and then from this tree, which adds three
legs of its own: `plant.kernel: python` (the reference kernel), `plant.cycle_parts: true` (the cycle's parts
timed; its put p50 is the floor of the plant's compute: the Zenoh publisher's put() of the state, which no
change of ours makes cheaper) and `plant.warm_cycle: false` (no_warm: the cycle without its warm-up in the
timer's spin). Reported per round and as medians: plant compute p50 of each leg, and the ratios new / base,
new / python kernel and new / no_warm, both as they stand and with the put floor taken off both sides, and
no_warm / base.

    mkdir -p /tmp/base && git archive cb47840 | tar -x -C /tmp/base
    .venv/bin/python bench/bench_rt_path_ab.py --base /tmp/base --rounds 3 -- --cycles 10000 --pings 3000 \\
        --loop-s 3 --no-telemetry-leg --out out/bench/rt_path_ab.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def one(tree: Path, args: list[str], extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory(prefix="rt_ab_") as tmp:
        out = Path(tmp) / "r.json"
        cmd = [sys.executable, str(tree / "bench" / "bench_rt_path.py"), "--rounds", "1", *args, *extra,
               "--out", str(out)]
        subprocess.run(cmd, cwd=tree, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return json.loads(out.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", required=True, help="the other tree (e.g. git archive of an older commit)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", help="write everything as JSON here")
    ap.add_argument("rest", nargs=argparse.REMAINDER, help="-- then bench_rt_path.py's own arguments")
    a = ap.parse_args()
    args = [x for x in a.rest if x != "--"]
    if "--out" in args:  # ours, not the child's
        i = args.index("--out")
        a.out = a.out or args[i + 1]
        del args[i:i + 2]
    new_extra = ["--variant", "python_kernel=plant.kernel=python", "--variant", "parts=plant.cycle_parts=true",
                 "--variant", "no_warm=plant.warm_cycle=false"]
    rounds = []
    t0 = time.time()
    for _ in range(a.rounds):
        load0 = os.getloadavg()[0]
        base = one(Path(a.base).resolve(), args, [])
        new = one(REPO, args, new_extra)
        bs, ns = base["summary"], new["summary"]
        parts = ns["pair_off_parts"].get("plant_cycle_parts_p50_us") or {}
        r = {
            "load_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
            "base_compute_p50_us": bs["pair_off"]["plant_compute_p50_us"],
            "new_compute_p50_us": ns["pair_off"]["plant_compute_p50_us"],
            "python_kernel_compute_p50_us": ns["pair_off_python_kernel"]["plant_compute_p50_us"],
            "parts_compute_p50_us": ns["pair_off_parts"]["plant_compute_p50_us"],
            "no_warm_compute_p50_us": ns["pair_off_no_warm"]["plant_compute_p50_us"],
            "put_p50_us": parts.get("put"),
            "parts_p50_us": parts,
            "base_floor_p50_us": bs["floor_p50_us"], "new_floor_p50_us": ns["floor_p50_us"],
            "base_unapplied_per_million": bs["pair_off"]["unapplied_per_million"],
            "new_unapplied_per_million": ns["pair_off"]["unapplied_per_million"],
            "no_warm_unapplied_per_million": ns["pair_off_no_warm"]["unapplied_per_million"],
            "base_summary": bs, "new_summary": ns,
        }
        put = r["put_p50_us"] or 0.0
        for name, ref in (("base", r["base_compute_p50_us"]), ("python_kernel", r["python_kernel_compute_p50_us"]),
                          ("no_warm", r["no_warm_compute_p50_us"])):
            r[f"new_over_{name}"] = round(r["new_compute_p50_us"] / ref, 3)
            r[f"new_over_{name}_minus_put"] = round((r["new_compute_p50_us"] - put) / (ref - put), 3)
        r["no_warm_over_base"] = round(r["no_warm_compute_p50_us"] / r["base_compute_p50_us"], 3)
        rounds.append(r)
        print(json.dumps({k: v for k, v in r.items() if not k.endswith("summary")}), flush=True)
    keys = ("base_compute_p50_us", "new_compute_p50_us", "python_kernel_compute_p50_us", "no_warm_compute_p50_us",
            "put_p50_us", "new_over_base", "new_over_base_minus_put", "new_over_python_kernel",
            "new_over_python_kernel_minus_put", "new_over_no_warm", "no_warm_over_base")
    med = {k: round(statistics.median(r[k] for r in rounds), 3) for k in keys}
    doc = {"bench": "rt_path_ab", "base": str(a.base), "args": args, "rounds": rounds, "median": med,
           "wall_s": round(time.time() - t0, 1)}
    print(json.dumps(med, indent=1))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(doc, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
