"""What Rerun telemetry costs per control cycle inside the live daemons: the same live run, telemetry off
versus saving (`grind up --rerun off` / `--rerun save`, each child writing its own .rrd, merged after).

Per run it reads the figures the daemons themselves record (hil_core.timing, HDR-binned to 3 digits):
  controller: compute_us (state received -> command sent), state_to_command_us (state sent -> command
              sent, so transit and the plant's send path are in it), state_age_us;
  plant:      compute_us (wake-up -> physics step done), lateness_us, rtt_us;
  both:       misses, and with telemetry on the cost of the per-cycle telemetry calls themselves
              (metrics.json "telemetry".call_us: the dict build + log() on the loop thread) and the rows
              sent / dropped.
The daemons log AFTER the command is sent (controller) or after the physics step (plant), so the direct
call cost is not inside compute_us; what telemetry adds there is indirect: the sender thread competing
for the GIL and the CPUs. Both are reported. Modes alternate (off, save, off, save, ...) so slow drift of
the machine hits both; the table gives the median over repeats of each percentile and save - off.

    .venv/bin/python bench/bench_live_telemetry.py --repeats 3 --out bench_live_telemetry.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CONFIG = ROOT / "configs" / "case3_1khz_tuned.yaml"
# one pass of case 3 (1.8 s at 1 kHz); this VM stalls whole processes for 5-150 ms now and then, so the
# watchdog and the miss limit are generous: a stall must not end the run early and skew one mode
DEFAULT_SETS = ["scenario.passes=1", "plant.watchdog_s=0.3", "timing.consecutive_miss_limit_s=0.3"]
PCTS = ("p50", "p99", "p999", "max")
FIGURES = (  # (label, metrics file, path into it)
    ("controller compute_us", "metrics.json", ("timing", "quantities", "compute_us")),
    ("controller state_to_command_us", "metrics.json", ("timing", "quantities", "state_to_command_us")),
    ("controller state_age_us", "metrics.json", ("timing", "quantities", "state_age_us")),
    ("plant compute_us", "plant_metrics.json", ("timing", "quantities", "compute_us")),
    ("plant lateness_us", "plant_metrics.json", ("timing", "quantities", "lateness_us")),
    ("plant rtt_us", "plant_metrics.json", ("timing", "quantities", "rtt_us")),
    ("controller telemetry call_us", "metrics.json", ("telemetry", "call_us")),
    ("plant telemetry call_us", "plant_metrics.json", ("telemetry", "call_us")),
)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dig(d: dict | None, path: tuple[str, ...]):
    for k in path:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def one_run(config: Path, sets: list[str], mode: str, out: Path, timeout_s: float) -> dict:
    argv = [sys.executable, "-m", "grind.cli", "up", str(config), "--out", str(out), "--rerun", mode]
    for s in [*sets, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]:
        argv += ["--set", s]
    t0 = time.monotonic()
    r = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s)
    wall_s = time.monotonic() - t0
    files = {}
    for name in ("metrics.json", "plant_metrics.json"):
        try:
            files[name] = json.loads((out / name).read_text())
        except (OSError, ValueError):
            files[name] = None
    res = {"mode": mode, "exit_code": r.returncode, "wall_s": round(wall_s, 2),
           "status": dig(files["metrics.json"], ("status",)),
           "plant_status": dig(files["plant_metrics.json"], ("status",))}
    for label, fname, path in FIGURES:
        q = dig(files[fname], path)
        res[label] = {k: q.get(k) for k in (*PCTS, "count")} if isinstance(q, dict) else None
    for side, fname in (("controller", "metrics.json"), ("plant", "plant_metrics.json")):
        m = files[fname] or {}
        res[f"{side} misses"] = dig(m, ("timing", "misses"))
        res[f"{side} cycles"] = dig(m, ("timing", "cycles"))
        tel = m.get("telemetry") or {}
        res[f"{side} telemetry"] = {k: tel.get(k) for k in ("sink", "rows_sent", "drops")}
    if r.returncode != 0:
        res["stderr_tail"] = (r.stdout + r.stderr)[-1500:]
    return res


def summarise(runs: list[dict]) -> dict:
    """Median over the repeats of each percentile, per mode, and save - off."""
    table: dict[str, dict] = {}
    for label, _, _ in FIGURES + (("controller misses", None, None), ("plant misses", None, None)):
        row: dict[str, dict] = {}
        for mode in ("off", "save"):
            vals = [r[label] for r in runs if r["mode"] == mode and r.get(label) is not None]
            if not vals:
                continue
            if isinstance(vals[0], dict):
                row[mode] = {k: statistics.median(v[k] for v in vals if v.get(k) is not None)
                             for k in PCTS if any(v.get(k) is not None for v in vals)}
            else:
                row[mode] = {"median": statistics.median(vals)}
        if "off" in row and "save" in row:
            row["save_minus_off"] = {k: round(row["save"][k] - row["off"][k], 2)
                                     for k in row["off"] if k in row["save"]}
        table[label] = row
    return table


def format_table(table: dict) -> str:
    lines = [f"{'figure (median of repeats)':<34} {'off p50/p99/p99.9/max':<28} {'save p50/p99/p99.9/max':<28}"
             " save-off p50/p99/p99.9"]

    def fmt(d: dict | None, keys) -> str:
        if not d:
            return "-"
        return "/".join(f"{d[k]:.4g}" if d.get(k) is not None else "-" for k in keys)

    for label, row in table.items():
        keys = PCTS if "misses" not in label else ("median",)
        lines.append(f"{label:<34} {fmt(row.get('off'), keys):<28} {fmt(row.get('save'), keys):<28} "
                     f"{fmt(row.get('save_minus_off'), keys[:3])}")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help=f"extra config overrides (after the defaults {DEFAULT_SETS})")
    ap.add_argument("--repeats", type=int, default=3, help="runs per mode")
    ap.add_argument("--timeout-s", type=float, default=180.0, help="per run")
    ap.add_argument("--keep", type=Path, default=None, help="keep the run directories here")
    ap.add_argument("--out", type=Path, default=None, help="write JSON here")
    args = ap.parse_args()
    sets = DEFAULT_SETS + args.set
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench_live_tel_") as tmp:
        base = args.keep or Path(tmp)
        for i in range(args.repeats):
            for mode in ("off", "save"):
                res = one_run(args.config, sets, mode, base / f"{mode}_{i}", args.timeout_s)
                print(f"run {i} {mode}: exit {res['exit_code']}, {res['wall_s']} s, controller compute p99 "
                      f"{dig(res, ('controller compute_us', 'p99'))} us", file=sys.stderr, flush=True)
                runs.append(res)
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    table = summarise([r for r in runs if r["exit_code"] == 0])
    report = {
        "bench": "live_telemetry",
        "config": str(args.config), "sets": sets, "repeats": args.repeats,
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "kernel": platform.release(),
                    "placement": "unpinned (rt.cpu_affinity as configured)", "loadavg_after": load},
        "runs": runs,
        "summary": table,
    }
    if args.out:
        args.out.write_text(json.dumps(report, indent=2) + "\n")
    print(format_table(table))
    failed = [r for r in runs if r["exit_code"] != 0]
    if failed:
        print(f"{len(failed)} run(s) failed (left out of the table): "
              + ", ".join(f"{r['mode']} exit {r['exit_code']}" for r in failed), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
