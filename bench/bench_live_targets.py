"""The robustness targets live against offline (a measurement, not a pass/fail test).

For each target case of `tools/law_table.py --robust --targets-only --presets industrial` (the same base
config, the same overrides, one pass), this runs
  offline:  python -m grind.cli sim CONFIG --set ... --no-plots --quiet
  live:     python -m grind.cli up CONFIG --rerun off --set ...   (real time over Zenoh, the config's rate)
  lockstep: the same `up` with transport.clock=lockstep (optional, --lockstep)
and compares the target metrics: peak / F_nmax, nominal after 0.2 s of contact, contact loss, gouge and
removed / allowed. The live figures are the plant's (plant_metrics.json: the true arm and workpiece); the
offline ones are `grind sim`'s metrics.json. Per live run it also records the plant's cycles and the cycles
without a fresh command (held_last + substitute_hold + safe_reaction of plant_metrics.json "commands"), the
plant's deadline-monitor misses, the load average sampled every 0.5 s over the run (min / max of the 1-min
figure) and the UTC start time. With --rerun-spoiled a live run whose plant ran more than --spoiled-cycles
cycles without a fresh command is run once more (both kept in the JSON; the table uses the second).

    .venv/bin/python bench/bench_live_targets.py --out out/live_targets.json
    .venv/bin/python bench/bench_live_targets.py --cases "lump 1 mm" --lockstep --out out/lump.json
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

import law_table  # noqa: E402

METRICS = (("peak / F_nmax", "peak_ratio"), ("nominal after 0.2 s [N]", "fn_nominal_settled_N"),
           ("contact loss [ms]", "contact_loss_ms"), ("gouge [mm]", "gouge_max_mm"),
           ("removed / allowed", "feature_removed_vs_allowed"))


def case_overrides(case_overrides: list[str], preset: str, identified: float) -> list[str]:
    """The overrides law_table.py gives a targets case on `preset` with --robust."""
    return [*law_table.REGULATED, *case_overrides, *law_table.preset_overrides(preset),
            *law_table.robust_overrides(preset, identified)]


class LoadSampler(threading.Thread):
    """os.getloadavg()[0] every 0.5 s while running."""

    def __init__(self):
        super().__init__(daemon=True)
        self.samples: list[float] = []
        self._done = threading.Event()

    def run(self):
        while not self._done.is_set():
            self.samples.append(os.getloadavg()[0])
            self._done.wait(0.5)

    def stop(self) -> dict:
        self._done.set()
        self.join()
        return {"min": min(self.samples), "max": max(self.samples)} if self.samples else {}


def run_cmd(argv: list[str], timeout_s: float) -> dict:
    utc = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
    load = LoadSampler()
    load.start()
    t0 = time.monotonic()
    p = subprocess.run(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                       timeout=timeout_s, check=False)
    return {"utc": utc, "wall_s": round(time.monotonic() - t0, 2), "rc": p.returncode,
            "loadavg_1min": load.stop(), "output_tail": p.stdout[-2000:]}


def targets(m: dict | None, f_nmax_N: float) -> dict:
    if not m:
        return {}
    out = {k: m.get(k) for _, k in METRICS if k != "peak_ratio"}
    out["peak_ratio"] = m["fn_max_N"] / f_nmax_N if m.get("fn_max_N") is not None else None
    out["status"] = m.get("status")
    return out


def read_json(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.is_file() else None


def plant_cycles(plant: dict | None) -> dict:
    if not plant:
        return {}
    c = plant.get("commands", {})
    t = plant.get("timing", {})
    return {"cycles": t.get("cycles"), "monitor_misses": t.get("misses"), **c,
            "without_fresh_command": sum(c.get(k, 0) for k in ("held_last", "substitute_hold", "safe_reaction"))}


def numeric_diffs(offline: dict | None, plant: dict | None, tol: float = 1e-9) -> dict:
    """Every numeric top-level metric of the plant that differs from `grind sim`'s by more than tol."""
    diffs = {}
    for k, v in (offline or {}).items():
        if k in ("wall_time_s", "realtime_factor"):  # the run's speed, not its result
            continue
        w = (plant or {}).get(k)
        if isinstance(v, float) and isinstance(w, (int, float)) and abs(v - w) > tol:
            diffs[k] = [v, w]
    return diffs


def unfresh_cycles(run_dir: Path) -> list[dict]:
    """The plant cycles whose applied command did not answer the previous cycle's state (cmd_state_seq not
    one more than the cycle before's; -1: no command), from plant_timeseries.csv: where the live run leaves
    the offline one."""
    import numpy as np

    path = run_dir / "plant_timeseries.csv"
    if not path.is_file():
        return []
    d = np.genfromtxt(path, delimiter=",", names=True)
    seq = d["cmd_state_seq"]
    out = []
    for j in range(2, len(seq)):  # cycle 0 has no command yet, cycle 1 the first
        if seq[j] != seq[j - 1] + 1 and not (seq[j - 1] < 0 and seq[j] == seq[j - 2] + 2):
            out.append({"t_s": round(float(d["t"][j]), 4), "s_mm": round(float(d["s_mm"][j]), 3),
                        "Fn_N": round(float(d["Fn"][j]), 2), "cmd_state_seq": int(seq[j])})
    return out


def live_run(config: str, sets: list[str], work: Path, name: str, timeout_s: float) -> dict:
    out = work / name
    argv = [sys.executable, "-m", "grind.cli", "up", config, "--rerun", "off", "--out", str(out)]
    for s in sets:
        argv += ["--set", s]
    r = run_cmd(argv, timeout_s)
    plant = read_json(out / "plant_metrics.json")
    r["plant"] = plant_cycles(plant)
    r["unfresh_cycles"] = unfresh_cycles(out)
    r["_plant_metrics"] = plant
    return r


def rel(a, b):
    if a is None or b is None:
        return None
    if b == 0:
        return 0.0 if a == 0 else None
    return (a - b) / abs(b)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="industrial", help="plant preset (law_table.py --presets)")
    ap.add_argument("--cases", default=",".join(c[0] for c in law_table.TARGET_CASES),
                    help="comma-separated target case labels of tools/law_table.py (default: all five)")
    ap.add_argument("--friction-identified", type=float, default=0.8, help="as law_table.py --friction-identified")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an extra override (repeatable)")
    ap.add_argument("--lockstep", action="store_true", help="also the live pair with transport.clock=lockstep")
    ap.add_argument("--rerun-spoiled", action="store_true",
                    help="run a live run once more if its plant ran > --spoiled-cycles cycles without a command")
    ap.add_argument("--spoiled-cycles", type=int, default=20)
    ap.add_argument("--timeout-s", type=float, default=300.0, help="per command")
    ap.add_argument("--out", help="JSON output path (default: stdout only)")
    args = ap.parse_args()

    from hil_core.config_load import load_config

    wanted = [c.strip() for c in args.cases.split(",")]
    cases = [c for c in law_table.TARGET_CASES if c[0] in wanted]
    if len(cases) != len(wanted):
        ap.error(f"--cases: unknown label in {wanted}; known: {[c[0] for c in law_table.TARGET_CASES]}")
    work = Path(tempfile.mkdtemp(prefix="live_targets_"))
    results = []
    for label, cfg_name, ov in cases:
        config = str(Path("configs") / cfg_name)
        sets = [*case_overrides(ov, args.preset, args.friction_identified), *args.set]
        cfg = load_config(REPO / config, sets)
        f_nmax = cfg.control.F_nmax_N
        slug = label.replace(" ", "_").replace(".", "p")
        sim_out = work / f"{slug}_sim"
        argv = [sys.executable, "-m", "grind.cli", "sim", config, "--no-plots", "--quiet", "--out", str(sim_out)]
        for s in sets:
            argv += ["--set", s]
        r = {"case": label, "config": config, "sets": sets, "F_nmax_N": f_nmax}
        r["offline"] = run_cmd(argv, args.timeout_s)
        offline = read_json(sim_out / "metrics.json")
        r["offline"]["targets"] = targets(offline, f_nmax)
        print(f"[{label}] offline rc={r['offline']['rc']} {r['offline']['targets']}", file=sys.stderr)
        tries = [live_run(config, sets, work, f"{slug}_live", args.timeout_s)]
        if args.rerun_spoiled and (tries[0]["plant"].get("without_fresh_command") or 0) > args.spoiled_cycles:
            tries.append(live_run(config, sets, work, f"{slug}_live2", args.timeout_s))
        for t in tries:
            plant_m = t.pop("_plant_metrics")
            t["targets"] = targets(plant_m, f_nmax)
            t["numeric_diffs_over_1e-9"] = numeric_diffs(offline, plant_m)
            print(f"[{label}] live rc={t['rc']} {t['plant']} load {t['loadavg_1min']} {t['targets']} "
                  f"unfresh {t['unfresh_cycles']}", file=sys.stderr)
        r["live_tries"] = tries
        live = tries[-1]["targets"]
        r["live_vs_offline"] = {k: rel(live.get(k), r["offline"]["targets"].get(k)) for _, k in METRICS}
        if args.lockstep:
            ls = live_run(config, [*sets, "transport.clock=lockstep"], work, f"{slug}_lockstep", args.timeout_s)
            plant_m = ls.pop("_plant_metrics")
            ls["targets"] = targets(plant_m, f_nmax)
            # every numeric top-level metric of the lockstep plant against grind sim's
            diffs = numeric_diffs(offline, plant_m)
            ls["numeric_diffs_over_1e-9"] = diffs
            r["lockstep"] = ls
            print(f"[{label}] lockstep rc={ls['rc']} diffs {diffs}", file=sys.stderr)
        results.append(r)

    doc = {"utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
           "host": os.uname().nodename, "cpus": os.cpu_count(), "preset": args.preset, "work_dir": str(work),
           "results": results}
    print("| case | " + " | ".join(f"{n} offline / live (diff)" for n, _ in METRICS) +
          " | plant cycles without a fresh command | load avg | UTC |")
    print("|---" * (len(METRICS) + 4) + "|")
    for r in results:
        t = r["live_tries"][-1]
        cells = []
        for _, k in METRICS:
            a, b, d = r["offline"]["targets"].get(k), t["targets"].get(k), r["live_vs_offline"][k]
            cells.append(f"{law_table.fmt(a, 3)} / {law_table.fmt(b, 3)} "
                         f"({'-' if d is None else f'{d * 100:+.2f} %'})")
        la = t["loadavg_1min"]
        print(f"| {r['case']} | " + " | ".join(cells) +
              f" | {t['plant'].get('without_fresh_command')} of {t['plant'].get('cycles')} | "
              f"{la.get('min', 0):.1f}-{la.get('max', 0):.1f} | {t['utc'][11:16]} |")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(doc, indent=1))
        print(f"wrote {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
