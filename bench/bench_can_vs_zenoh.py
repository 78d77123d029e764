"""Control-cycle latency of the live pair over CAN frames against Zenoh: same machine, same run, same scenario.

Each leg is the real pair (`grind plant` + `grind controller`, two processes, telemetry off) on the same
case-3 scenario for the same number of cycles; the legs run one after the other, interleaved over
--repeat rounds (zenoh, can-fd, can-classic, zenoh, ...) so slow drifts of a shared VM hit all alike.
Per leg it reports, pooled over the rounds from the per-cycle time series:

  - controller state->command (JointState sent by the plant -> TorqueCommand sent by the controller):
    p50 / p99 / p99.9 / max. Over classic CAN the state's send time is not on the wire (8-byte frames,
    no room): the controller stamps the state's receipt, so the classic figure starts at the receipt of
    the last frame of the state, i.e. it leaves out the state's transit (marked "from receipt");
  - plant round trip (state sent -> its command received, both on the plant's clock; comparable for every
    transport): p50 / p99 / p99.9 / max, from plant_timeseries.csv, which also holds the answers that came
    after their cycle closed (the deadline monitor's rtt_us in plant_metrics.json has only the hits);
  - misses: controller and plant deadline-monitor misses, the longest run, plant cycles that held the
    last torque or ran the plant's own hold, rejected inbound messages, and the run's status.

Modes
  native (default): inside one private network namespace with only loopback (tools/netns_run.sh, the
      script re-executes itself there): Zenoh on tcp loopback and CAN over python-can's udp_multicast,
      at 1 kHz with 20 kHz physics (configs/case3_1khz_tuned.yaml, one pass, 1.8 s = 1800 cycles).
  vcan: inside the QEMU harness (tools/vcan_harness.sh, re-executed there when vcan0 is missing): CAN on
      real SocketCAN vcan0 and Zenoh on the guest's loopback, at 100 Hz on the case 3 time-scaled x10
      (tests/test_vcan.py VCAN_SETS). EMULATED-KERNEL FIGURES: TCG QEMU runs everything ~30x slower, so
      they compare CAN with Zenoh under the same emulation and say nothing about a real machine.

    .venv/bin/python bench/bench_can_vs_zenoh.py --repeat 3 --out out/can_vs_zenoh.json
    .venv/bin/python bench/bench_can_vs_zenoh.py --mode vcan --out out/can_vs_zenoh_vcan.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from grind.service import ServiceProcess  # noqa: E402

CONFIG = str(REPO / "configs" / "case3_1khz_tuned.yaml")
# A stall of this VM (50-150 ms) must not end a leg early: the figures are what we want, trips are counted.
GENEROUS = ["plant.watchdog_s=0.3", "timing.consecutive_miss_limit_s=0.3"]
LEGS = {
    "zenoh": ["transport.kind=zenoh"],
    "can-fd": ["transport.kind=can", "transport.can.layout=fd"],
    "can-classic": ["transport.kind=can", "transport.can.layout=classic"],
}
PCTS = (("p50", 50.0), ("p99", 99.0), ("p99.9", 99.9), ("max", 100.0))


def only_loopback() -> bool:
    try:
        return [n for _, n in socket.if_nameindex()] == ["lo"]
    except OSError:
        return False


def has_vcan0() -> bool:
    try:
        return "vcan0" in [n for _, n in socket.if_nameindex()]
    except OSError:
        return False


def leg_sets(mode: str, leg: str) -> list[str]:
    sets = list(LEGS[leg])
    if leg.startswith("can"):
        sets += (["transport.can.interface=udp_multicast"] if mode == "native" else
                 ["transport.can.interface=socketcan", "transport.can.channel=vcan0"])  # fmt: skip
    if mode == "vcan":
        sys.path.insert(0, str(REPO / "tests"))
        from test_vcan import VCAN_GENEROUS, VCAN_SCALED  # the scenario and budgets of the vcan test

        sets = [*VCAN_SCALED, *VCAN_GENEROUS, *sets]
    else:
        sets = [*GENEROUS, *sets]
    return ["scenario.passes=1", *sets]


def run_pair(out: Path, sets: list[str], timeout_s: float) -> dict:
    """Start the plant and the controller (two processes), wait for both; the leg's figures."""
    out.mkdir(parents=True, exist_ok=True)
    procs = {}
    from protocol.security import ephemeral_key_file

    sets = [*sets, f"security.key_path={ephemeral_key_file()}"]  # the pair's run key (security.mode mac)
    for role in ("plant", "controller"):
        argv = [sys.executable, "-m", "grind.cli", role, CONFIG, "--out", str(out), "--rerun", "off"]
        for s in sets:
            argv += ["--set", s]
        procs[role] = ServiceProcess(role, argv, out / f"{role}.log", out / f"{role}.notify", cwd=REPO)
    t0 = time.monotonic()
    codes = {}
    for role, p in procs.items():
        try:
            codes[role] = p.wait(max(1.0, timeout_s - (time.monotonic() - t0)))
        except subprocess.TimeoutExpired:
            codes[role] = p.exit_code
        p.close()
    m = json.loads((out / "metrics.json").read_text())
    pm = json.loads((out / "plant_metrics.json").read_text())
    ctl = np.genfromtxt(out / "timeseries.csv", delimiter=",", names=True)
    pts = np.genfromtxt(out / "plant_timeseries.csv", delimiter=",", names=True)
    return {"codes": codes, "metrics": m, "plant_metrics": pm,
            "s2c_us": ctl["state_to_command_us"], "rtt_us": pts["rtt_us"]}  # fmt: skip


def percentiles(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if not len(x):
        return {k: None for k, _ in PCTS} | {"count": 0}
    return {k: round(float(np.percentile(x, q)), 1) for k, q in PCTS} | {"count": int(len(x))}


def summarise(leg: str, runs: list[dict]) -> dict:
    s2c = np.concatenate([r["s2c_us"] for r in runs])
    rtt = np.concatenate([r["rtt_us"] for r in runs])
    ms = [r["metrics"] for r in runs]
    pms = [r["plant_metrics"] for r in runs]

    def total(ds, *path):
        v = 0
        for d in ds:
            for p in path:
                d = d[p]
            v += d
        return v

    rejects: dict[str, int] = {}
    for d in ms + pms:
        for k, v in d["transport"]["rejects"].items():
            rejects[k] = rejects.get(k, 0) + v
    return {
        "leg": leg,
        "rounds": len(runs),
        "cycles_controller": total(ms, "timing", "cycles"),
        "cycles_plant": total(pms, "timing", "cycles"),
        "state_to_command_us": percentiles(s2c),
        "state_to_command_from": "receipt" if leg == "can-classic" else "send",
        "plant_rtt_us": percentiles(rtt),
        "misses_controller": total(ms, "timing", "misses"),
        "misses_plant": total(pms, "timing", "misses"),
        "max_consecutive_misses_plant": max(p["timing"]["max_consecutive_misses"] for p in pms),
        "plant_held_last": total(pms, "commands", "held_last"),
        "plant_substitute_hold": total(pms, "commands", "substitute_hold"),
        "rejects": rejects,
        "status": sorted({d["status"] for d in ms + pms}),
        "exit_codes": [r["codes"] for r in runs],
        "fn_max_N": [p["fn_max_N"] for p in pms],
        "feature_removed_mm": [p["feature_removed_mm"] for p in pms],
        "rt": ms[0].get("rt"),
    }


def table(result: dict) -> str:
    def f(v):
        return "-" if v is None else f"{v:.0f}"

    head = (f"{'leg':<12} {'cycles':>6}  {'state->command us p50/p99/p99.9/max':<36} "
            f"{'plant rtt us p50/p99/p99.9/max':<32} {'misses c/p (run)':<17} held/subst  rejects")
    lines = [result["title"], head]
    for s in result["legs"]:
        q, r = s["state_to_command_us"], s["plant_rtt_us"]
        s2c = "/".join(f(q[k]) for k, _ in PCTS) + (" (from receipt)" if s["state_to_command_from"] == "receipt"
                                                    else "")  # fmt: skip
        rtt = "/".join(f(r[k]) for k, _ in PCTS)
        miss = f"{s['misses_controller']}/{s['misses_plant']} ({s['max_consecutive_misses_plant']})"
        lines.append(f"{s['leg']:<12} {s['cycles_plant']:>6}  {s2c:<36} {rtt:<32} {miss:<17} "
                     f"{s['plant_held_last']}/{s['plant_substitute_hold']}  {s['rejects'] or '-'}")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("native", "vcan"), default="native")
    ap.add_argument("--legs", default="zenoh,can-fd,can-classic", help="comma-separated: " + ",".join(LEGS))
    ap.add_argument("--repeat", type=int, default=1, help="rounds over the legs")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override, all legs")
    ap.add_argument("--out", help="write the JSON result here")
    ap.add_argument("--keep", help="keep the run directories here (default: a temporary directory)")
    args = ap.parse_args(argv)
    legs = [x for x in args.legs.split(",") if x]
    for x in legs:
        if x not in LEGS:
            ap.error(f"unknown leg {x!r}")

    if args.mode == "native" and not only_loopback():
        # every leg inside ONE namespace invocation: same conditions, and multicast never leaves it
        return subprocess.call([str(REPO / "tools" / "netns_run.sh"), sys.executable, __file__, *sys.argv[1:]])
    if args.mode == "vcan" and not has_vcan0():
        host_out = Path(tempfile.mkdtemp(prefix="bench-can-vcan-"))
        inner = [sys.executable, __file__, *[a for a in sys.argv[1:]], "--out", str(host_out / "result.json")]
        env = dict(os.environ, VCAN_OUT_DIR=str(host_out))
        rc = subprocess.call(["bash", str(REPO / "tools" / "vcan_harness.sh"), *inner], env=env)
        if rc == 0 and args.out and (host_out / "result.json").exists():
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(host_out / "result.json", args.out)
        shutil.rmtree(host_out, ignore_errors=True)
        return rc

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench-can-zenoh-"))
    runs: dict[str, list[dict]] = {x: [] for x in legs}
    timeout_s = 120.0 if args.mode == "native" else 400.0
    for i in range(args.repeat):
        for leg in legs:
            r = run_pair(work / f"{leg}-{i}", leg_sets(args.mode, leg) + args.set, timeout_s)
            runs[leg].append(r)
            print(f"{leg} round {i + 1}: exit {r['codes']}, status {r['metrics']['status']!r} / "
                  f"{r['plant_metrics']['status']!r}", flush=True)
    m0 = runs[legs[0]][0]["metrics"]
    period = m0["control_period_s"]
    title = (("EMULATED KERNEL (TCG QEMU, ~30x slower): vcan0 socketcan vs Zenoh in the guest, "
              if args.mode == "vcan" else "native, one loopback-only netns: udp_multicast CAN vs Zenoh tcp, ")
             + f"{1 / period:g} Hz, {args.repeat} round(s) per leg")  # fmt: skip
    result = {
        "title": title,
        "mode": args.mode,
        "emulated_kernel": args.mode == "vcan",
        "config": CONFIG,
        "overrides": {x: leg_sets(args.mode, x) + args.set for x in legs},
        "control_period_s": period,
        "machine": {"node": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "kernel": platform.release(), "affinity": sorted(os.sched_getaffinity(0))},
        "legs": [summarise(x, runs[x]) for x in legs],
    }  # fmt: skip
    print(table(result))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
