"""The live plant's cycle span by span (plant.cycle_parts), hot, after a sleep and spin, and warmed in the spin
(not a test).

The real PlantDaemon and ControllerDaemon in one process, in lockstep over the loopback transport pair with MAC
and session keys (tests/lockstep_pair.py: the live daemons' own cycle code, on a fake clock for their decisions),
configs/case3_1khz_tuned.yaml, the plant's cycle timed part by part (plant_emulator/cycle_parts.py, on the real
monotonic clock). Three ways of running each plant cycle:

    hot         back to back (the controller's answer between two plant cycles)
    cold        right after a sleep of --sleep-us and a spin of --spin-us, as hil_core.scheduler's timer runs
                the live loop
    warmed      the same, with PlantNode.warm_cycle() at the spin's start (plant.warm_cycle, as the live loop)

Reported: each part's p50 (us) over the cycles of a run, the median over --rounds rounds. The put here is the
loopback transport's write (the peer's decode and queue in this thread), not Zenoh's: only the other parts
compare with the live cycle's. The wake part needs the timer's clock and is not measured here (0).

--base TREE alternates, round by round, this tree with another one (e.g. `git archive` of an older commit), each
run in a child process importing its tree's code (this file is copied into neither): the before / after of a
change in one run, and the ratio of each part.

    .venv/bin/python bench/bench_plant_cycle.py --rounds 3 --cycles 1500
    .venv/bin/python bench/bench_plant_cycle.py --base /tmp/base --rounds 5 --cycles 1500 --out out/plant_cycle.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MODES = ("hot", "cold", "warmed")


def child(tree: Path, mode: str, cycles: int, sleep_us: float, spin_us: float, sets: list[str]) -> dict:
    """One lockstep run of `tree`'s code (this process imports it), its plant's cycle parts' p50s."""
    sys.path.insert(0, str(tree))
    from hil_core.config_load import load_config
    from protocol.security import Authenticator
    from tests.lockstep_pair import run_pair

    clock = time.monotonic_ns
    sleep_s, spin_ns = sleep_us * 1e-6, int(spin_us * 1e3)

    def before_cycle(k, plant, _controller):
        if mode == "hot" or k == 0:
            return
        time.sleep(sleep_s)
        deadline = clock() + spin_ns
        if mode == "warmed":
            plant.warm_cycle()
        while clock() < deadline:
            pass

    cfg = load_config(tree / "configs" / "case3_1khz_tuned.yaml",
                      ["scenario.passes=1", "plant.cycle_parts=true", f"plant.warm_cycle={mode == 'warmed'}", *sets])
    run = run_pair(cfg, cycles=cycles, auth=Authenticator(bytes(range(32))), before_cycle=before_cycle,
                   done_phase=False)
    parts = run.plant.parts.summary()
    return {name: v["p50"] for name, v in parts.items() if isinstance(v, dict)}


def run_child(tree: Path, mode: str, a) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(tree), "--mode", mode, "--cycles",
           str(a.cycles), "--sleep-us", str(a.sleep_us), "--spin-us", str(a.spin_us)]
    for s in a.set:
        cmd += ["--set", s]
    out = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", help="another tree, alternated with this one round by round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--cycles", type=int, default=1500, help="plant cycles per run (case 3: at most one pass)")
    ap.add_argument("--sleep-us", type=float, default=700.0)
    ap.add_argument("--spin-us", type=float, default=200.0)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--set", action="append", default=[], help="a config override for both trees (key=value)")
    ap.add_argument("--out", help="write the figures as JSON here")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--mode", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(Path(a.child), a.mode, a.cycles, a.sleep_us, a.spin_us, a.set)))
        return 0
    trees = {"new": REPO} if not a.base else {"base": Path(a.base).resolve(), "new": REPO}
    modes = a.modes.split(",")
    load0 = os.getloadavg()[0]
    runs: dict = {t: {m: [] for m in modes} for t in trees}
    for _ in range(a.rounds):
        for m in modes:
            for t, tree in trees.items():
                runs[t][m].append(run_child(tree, m, a))
    med = {t: {m: {p: round(statistics.median(r[p] for r in rs), 2) for p in rs[0]} for m, rs in ms.items()}
           for t, ms in runs.items()}
    res = {"bench": "plant_cycle", "trees": {t: str(p) for t, p in trees.items()}, "rounds": a.rounds,
           "cycles": a.cycles, "sets": a.set, "load_1min": [round(load0, 2), round(os.getloadavg()[0], 2)],
           "p50_us": med, "runs": runs}
    if a.base:
        res["new_over_base"] = {m: {p: round(med["new"][m][p] / med["base"][m][p], 3) if med["base"][m][p] else None
                                    for p in med["new"][m]} for m in modes}
    for m in modes:
        print(f"{m}:")
        for p in med["new"][m]:
            line = f"  {p:10s}" + "".join(f" {t} {med[t][m][p]:7.2f}" for t in trees)
            if a.base:
                r = res["new_over_base"][m][p]
                line += f"   new/base {r:.3f}" if r is not None else ""
            print(line)
    print(f"(load {res['load_1min']}, {a.rounds} rounds x {a.cycles} cycles, p50 us, median of rounds)")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
