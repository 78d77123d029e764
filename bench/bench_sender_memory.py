"""RSS of the real telemetry process (hil_core.telemetry) fed like the plant's, faster than real time.

Not a test. A plain script opens Telemetry (sink=save, a temporary file) and logs what the plant logs: 14
scalars a cycle at 1 kHz, the arm every 20 cycles (50 Hz), the part's profile (300 points) every 100
cycles (10 Hz), sleeping 20 ms per 100 cycles (~5x real time). It prints the sender's RSS
(/proc/PID/status VmRSS) at every minute of plant time. --no-geometry / --no-surface leave the arm and
the profile out (which part grows); --footer keeps the .rrd footer's manifest (which grows by design).
--stall-every-s / --stall-ms stop the sender (SIGSTOP, then SIGCONT) for a while at a fixed wall-clock
period, as a loaded host does to the live sender: the ring fills, rows are dropped, and the next drain is
a full ring (the live soak's large, uneven drains). --trace writes the sender's memory diagnostic
(hil_core/telemetry/memtrace.py) there; GRIND_TELEMETRY_MALLOC_TRIM=0 turns the sender's trim off.

    .venv/bin/python bench/bench_sender_memory.py --minutes 12
    .venv/bin/python bench/bench_sender_memory.py --minutes 8 --stall-every-s 10 --stall-ms 1000 --json out.json
    GRIND_TELEMETRY_MALLOC_TRIM=0 .venv/bin/python bench/bench_sender_memory.py ...   # without the trim
    MALLOC_ARENA_MAX=2 .venv/bin/python bench/bench_sender_memory.py --minutes 12   # the allocator's arenas?
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil_core.telemetry import Telemetry, TelemetryConfig  # noqa: E402

NAMES = ["force/Fn", "force/Ft", "force/Fn_peak", "force/Fn_measured", "kn_applied", "s_mm", "surface_mm", "tool/x",
         "tool/y", "timing/compute_us", "timing/lateness_us", "deadline/misses", "deadline/consecutive_misses",
         "deadline/success_rate"]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_s(pid: int) -> float:
    """utime + stime of the process so far, seconds (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=12.0, help="minutes of plant time to send")
    ap.add_argument("--no-geometry", action="store_true", help="scalars only")
    ap.add_argument("--no-surface", action="store_true", help="no profile")
    ap.add_argument("--footer", action="store_true", help="telemetry.rrd_footer=true")
    ap.add_argument("--stall-every-s", type=float, default=0.0, help="stop the sender this often (wall clock)")
    ap.add_argument("--stall-ms", type=float, default=1000.0, help="for this long")
    ap.add_argument("--trace", help="the sender's memory diagnostic to this path (GRIND_TELEMETRY_TRACEMALLOC)")
    ap.add_argument("--trace-period-s", type=float, default=30.0)
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()
    if args.trace:
        os.environ["GRIND_TELEMETRY_TRACEMALLOC"] = args.trace
        os.environ["GRIND_TELEMETRY_TRACEMALLOC_PERIOD_S"] = str(args.trace_period_s)
    d = Path(tempfile.mkdtemp(prefix="grind-sender-mem-"))
    cfg = TelemetryConfig(sink="save", path=str(d / "t_{process}.rrd"), recording_id="sender-memory",
                          rrd_footer=args.footer, close_timeout_s=120)
    tel = Telemetry(cfg, "plant")
    tel.wait_ready(60)
    pid = tel._proc.pid
    x = np.linspace(0.0, 0.03, 300)
    print(f"sender pid {pid}, footer {args.footer}, geometry {not args.no_geometry}, surface "
          f"{not (args.no_geometry or args.no_surface)}", flush=True)
    per_min = []
    t_wall0 = time.monotonic()
    next_stall = t_wall0 + args.stall_every_s if args.stall_every_s > 0 else float("inf")
    stalls = 0
    for k in range(int(args.minutes * 60000)):
        t = k * 1e-3
        if k % 100 == 0 and time.monotonic() >= next_stall:
            os.kill(pid, signal.SIGSTOP)
            time.sleep(0)
            end = time.monotonic() + args.stall_ms / 1000.0
            while time.monotonic() < end:  # keep logging while it is stopped: the ring fills
                tel.log("plant", t, {name: float(np.sin(t + j)) for j, name in enumerate(NAMES)})
                time.sleep(0.0002)
            os.kill(pid, signal.SIGCONT)
            stalls += 1
            next_stall = time.monotonic() + args.stall_every_s
        tel.log("plant", t, {name: float(np.sin(t + j)) for j, name in enumerate(NAMES)})
        if k % 20 == 0 and not args.no_geometry:
            tel.log_arm(t, ((0.0, 0.0), (0.4, 0.3), (0.8, 0.1)), (0.8, 0.05), 0.05)
        if k % 100 == 0:
            if not (args.no_geometry or args.no_surface):
                tel.log_surface("after", x, np.sin(x * 100 + t), t)
            time.sleep(0.02)
        if k % 60000 == 0:
            per_min.append({"plant_min": k // 60000, "wall_s": round(time.monotonic() - t_wall0, 1),
                            "rss_MB": round(rss_mb(pid), 2), "drops": tel.stats().total_drops})
            print(f"{k / 60000:.0f} min: sender RSS {rss_mb(pid):.1f} MB, drops {tel.stats().drops}", flush=True)
    end_rss = rss_mb(pid)
    sender_cpu_s = cpu_s(pid)
    print(f"end: sender RSS {end_rss:.1f} MB", flush=True)
    drops = tel.stats().total_drops
    tel.close()
    if args.json:
        after = [m["rss_MB"] for m in per_min if m["plant_min"] >= 1] + [end_rss]
        res = {"bench": "bench_sender_memory", "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
               "machine": f"{platform.node()}, {os.cpu_count()} CPUs", "loadavg_end": os.getloadavg(),
               "args": vars(args) | {"json": str(args.json)},
               "malloc_trim": os.environ.get("GRIND_TELEMETRY_MALLOC_TRIM", "1") != "0",
               "malloc_arena_max": os.environ.get("MALLOC_ARENA_MAX"), "stalls": stalls, "drops": drops,
               "sender_cpu_s": round(sender_cpu_s, 2), "wall_s": round(time.monotonic() - t_wall0, 1),
               "env": {k: v for k, v in os.environ.items()
                       if k.startswith(("MIMALLOC_", "ARROW_", "MALLOC_", "GRIND_"))},
               "per_minute": per_min, "end_rss_MB": round(end_rss, 2),
               "growth_after_1st_min_MB": round(max(after) - after[0], 2) if len(after) > 1 else None}
        args.json.write_text(json.dumps(res, indent=2) + "\n")
    for f in d.glob("*.rrd"):
        f.unlink()
    d.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
