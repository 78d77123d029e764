"""Does `grind doctor` predict the live pair? Interleaved rounds of (doctor, pair), same config (not a test).

Per round: `grind doctor --config CONFIG --seconds S --json`, then `grind up CONFIG --rerun off` (the real
pair, the config's own watchdog), then the doctor again; the pair's share of plant cycles without their
command (plant_metrics.json timing misses / cycles) and whether it tripped, beside what the two doctor runs
around it predicted for the config's rate (miss share, trip likely / possible / unlikely). The machine
drifts within minutes: compare a pair with the doctor runs just before and after it, never across rounds.

    .venv/bin/python bench/bench_doctor_vs_pair.py --rounds 5 --seconds 10 --out out/doctor_vs_pair.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def doctor(config: str, seconds: float, work: Path, name: str, work_us: str) -> dict:
    path = work / f"{name}.json"
    subprocess.run([sys.executable, "-m", "grind.cli", "doctor", "--config", config, "--seconds", str(seconds),
                    "--work-us", work_us, "--json", str(path)], cwd=REPO, check=True, capture_output=True)
    doc = json.loads(path.read_text())
    rate = doc["measurements"]["rate_hz"]
    v = next(v for v in doc["verdicts"] if v["rate_hz"] == rate)
    return {"miss_share": v["miss_share"], "trip": v["trip"], "verdict": v["verdict"],
            "longest_gap_ms": v["longest_gap_ms"], "steal": doc["measurements"]["steal"]}


def pair(config: str, work: Path, name: str) -> dict:
    out = work / name
    r = subprocess.run([sys.executable, "-m", "grind.cli", "up", config, "--rerun", "off", "--out", str(out)],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    plant = json.loads((out / "plant_metrics.json").read_text())
    t = plant["timing"]
    return {"cycles": t["cycles"], "misses": t["misses"], "miss_share": round(t["misses"] / max(1, t["cycles"]), 6),
            "max_consecutive_misses": t["max_consecutive_misses"], "status": plant["status"],
            "tripped": "watchdog:" in plant["status"], "exit": r.returncode}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/case3_1khz_tuned.yaml")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=10.0, help="each doctor run (s)")
    ap.add_argument("--work-us", default="0,0", help="grind doctor --work-us")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    rounds = []
    with tempfile.TemporaryDirectory(prefix="doctor-vs-pair-") as tmp:
        work = Path(tmp)
        before = doctor(a.config, a.seconds, work, "d0", a.work_us)
        for i in range(a.rounds):
            load = os.getloadavg()[0]
            p = pair(a.config, work, f"pair{i}")
            after = doctor(a.config, a.seconds, work, f"d{i + 1}", a.work_us)
            rounds.append({"round": i, "loadavg_1min": load, "doctor_before": before, "pair": p,
                           "doctor_after": after})
            print(f"round {i}: load {load:.1f}; doctor before {100 * before['miss_share']:.3g} % trip "
                  f"{before['trip']}; pair {p['misses']} of {p['cycles']} ({100 * p['miss_share']:.3g} %), "
                  f"max run {p['max_consecutive_misses']}, {'TRIPPED' if p['tripped'] else p['status']}; doctor "
                  f"after {100 * after['miss_share']:.3g} % trip {after['trip']}", flush=True)
            before = after
    res = {"config": a.config, "seconds": a.seconds, "work_us": a.work_us, "utc": time.strftime("%Y-%m-%d %H:%M"),
           "rounds": rounds}
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
