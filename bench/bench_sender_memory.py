"""RSS of the real telemetry process (hil_core.telemetry) fed like the plant's, faster than real time.

Not a test. A plain script opens Telemetry (sink=save, a temporary file) and logs what the plant logs: 14
scalars a cycle at 1 kHz, the arm every 20 cycles (50 Hz), the part's profile (300 points) every 100
cycles (10 Hz), sleeping 20 ms per 100 cycles (~5x real time). It prints the sender's RSS
(/proc/PID/status VmRSS) at every minute of plant time. --no-geometry / --no-surface leave the arm and
the profile out (which part grows); --footer keeps the .rrd footer's manifest (which grows by design).

    .venv/bin/python bench/bench_sender_memory.py --minutes 12
    MALLOC_ARENA_MAX=2 .venv/bin/python bench/bench_sender_memory.py --minutes 12   # the allocator's arenas?
"""

from __future__ import annotations

import argparse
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=12.0, help="minutes of plant time to send")
    ap.add_argument("--no-geometry", action="store_true", help="scalars only")
    ap.add_argument("--no-surface", action="store_true", help="no profile")
    ap.add_argument("--footer", action="store_true", help="telemetry.rrd_footer=true")
    args = ap.parse_args()
    d = Path(tempfile.mkdtemp(prefix="grind-sender-mem-"))
    cfg = TelemetryConfig(sink="save", path=str(d / "t_{process}.rrd"), recording_id="sender-memory",
                          rrd_footer=args.footer, close_timeout_s=120)
    tel = Telemetry(cfg, "plant")
    tel.wait_ready(60)
    pid = tel._proc.pid
    x = np.linspace(0.0, 0.03, 300)
    print(f"sender pid {pid}, footer {args.footer}, geometry {not args.no_geometry}, surface "
          f"{not (args.no_geometry or args.no_surface)}", flush=True)
    for k in range(int(args.minutes * 60000)):
        t = k * 1e-3
        tel.log("plant", t, {name: float(np.sin(t + j)) for j, name in enumerate(NAMES)})
        if k % 20 == 0 and not args.no_geometry:
            tel.log_arm(t, ((0.0, 0.0), (0.4, 0.3), (0.8, 0.1)), (0.8, 0.05), 0.05)
        if k % 100 == 0:
            if not (args.no_geometry or args.no_surface):
                tel.log_surface("after", x, np.sin(x * 100 + t), t)
            time.sleep(0.02)
        if k % 60000 == 0:
            print(f"{k / 60000:.0f} min: sender RSS {rss_mb(pid):.1f} MB, drops {tel.stats().drops}", flush=True)
    print(f"end: sender RSS {rss_mb(pid):.1f} MB", flush=True)
    tel.close()
    for f in d.glob("*.rrd"):
        f.unlink()
    d.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
