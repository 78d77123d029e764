"""Start-up time of the live plant: process start to READY=1 (sd_notify), for the pure-Python kernel, the
compiled kernel with an empty disk cache (cold: numba compiles), with numba's cache (warm) and with the
variant built ahead of time (ahead: scripts/setup.sh's build, no numba imported).

    .venv/bin/python bench/bench_plant_start.py [--config configs/paper_case3_lump_1mm.yaml] [--repeat 3]
        [--set plant.preset=industrial ...] [--out out/bench/plant_start.json]

Each start is `python -m grind.cli plant CONFIG` with NOTIFY_SOCKET pointing at a socket of this script's:
the time from spawning the process to the READY=1 datagram, then the process is stopped (SIGTERM; it is
waiting for a controller by then). Legs run round-robin `repeat` times; the cold leg gets a fresh cache
directory (GRIND_KERNEL_CACHE) each time, the warm leg one filled beforehand by a start, the ahead leg one
with the variant's ahead-of-time module. Reported: median and min per leg, and the differences cold - python,
warm - python, ahead - python (the numbers the kernel adds to a start).
"""

import argparse
import json
import os
import platform
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def start_to_ready(config: str, kernel: str, cache: str, sets=(), timeout_s: float = 300.0) -> tuple[float, float]:
    """(wall seconds from the spawn to READY=1, CPU seconds the process used in all: user + sys, to its exit
    right after READY; on a loaded machine the wall time is mostly waiting for a CPU)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "notify")
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        sock.bind(path)
        sock.settimeout(0.2)
        key = os.path.join(tmp, "key")
        subprocess.run([sys.executable, "-m", "grind.cli", "keygen", key], cwd=REPO, check=True,
                       stdout=subprocess.DEVNULL)
        env = dict(os.environ, NOTIFY_SOCKET=path, GRIND_KERNEL_CACHE=cache, GRIND_KEY_PATH=key)
        t0 = time.perf_counter()  # the key is written before: grind up does that too, before the plant starts
        p = subprocess.Popen([sys.executable, "-m", "grind.cli", "plant", config, "--set", f"plant.kernel={kernel}",
                              "--set", "transport.ready_timeout_s=600", *(x for v in sets for x in ("--set", v)),
                              "--out", os.path.join(tmp, "out")],
                             cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            while time.perf_counter() - t0 < timeout_s:
                try:
                    msg = sock.recv(4096).decode()
                except TimeoutError:
                    if p.poll() is not None:
                        raise RuntimeError(f"the plant exited ({p.returncode}): "
                                           f"{p.stderr.read().decode()[-2000:]}") from None
                    continue
                if "READY=1" in msg.split("\n"):
                    wall = time.perf_counter() - t0
                    p.send_signal(signal.SIGTERM)
                    _, _, ru = os.wait4(p.pid, 0)
                    p.returncode = 0
                    return wall, ru.ru_utime + ru.ru_stime
            raise RuntimeError(f"no READY=1 within {timeout_s} s")
        finally:
            if p.returncode is None:
                p.kill()
                p.wait()
            sock.close()


# the config's kernel variant built ahead of time into $GRIND_KERNEL_CACHE (as scripts/setup.sh does)
AHEAD = """
import sys
from hil_core.config_load import load_config
from plant_emulator import kernel as kn
from plant_emulator.plant import PlantModel
m = PlantModel.from_config(load_config(sys.argv[1], ["plant.kernel=python", *sys.argv[2:]]))
kn.build_ahead(kn.switches(m.params))
"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/paper_case3_lump_1mm.yaml")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], help="a config override for every leg (repeatable)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    times = {"python": [], "compiled_cold": [], "compiled_warm": [], "compiled_ahead": []}
    cpu = {k: [] for k in times}
    load0 = [round(x, 2) for x in os.getloadavg()]
    with tempfile.TemporaryDirectory() as warm_cache, tempfile.TemporaryDirectory() as ahead_cache:
        start_to_ready(a.config, "compiled", warm_cache, a.set)  # fills the warm leg's cache (numba's JIT)
        subprocess.run([sys.executable, "-c", AHEAD, a.config, *a.set], cwd=REPO, check=True,
                       env=dict(os.environ, GRIND_KERNEL_CACHE=ahead_cache))  # what scripts/setup.sh builds
        for _ in range(a.repeat):
            for leg in times:
                with tempfile.TemporaryDirectory() as cold_cache:
                    cache = {"compiled_cold": cold_cache, "compiled_ahead": ahead_cache}.get(leg, warm_cache)
                    w, c = start_to_ready(a.config, "python" if leg == "python" else "compiled", cache, a.set)
                times[leg].append(w)
                cpu[leg].append(c)
    med = {k: statistics.median(v) for k, v in times.items()}
    cmed = {k: statistics.median(v) for k, v in cpu.items()}
    r = {"config": a.config, "set": a.set, "repeat": a.repeat, "python": platform.python_version(),
         "nproc": os.cpu_count(),
         "start_to_ready_s": {k: {"median": round(med[k], 3), "min": round(min(v), 3), "all": [round(x, 3) for x in v]}
                              for k, v in times.items()},
         "cpu_s_median": {k: round(v, 3) for k, v in cmed.items()},
         "cpu_s_all": {k: [round(x, 3) for x in v] for k, v in cpu.items()},
         "load_average_1min": round(os.getloadavg()[0], 2), "load_average_at_start": load0,
         "cold_minus_python_s": round(med["compiled_cold"] - med["python"], 3),
         "warm_minus_python_s": round(med["compiled_warm"] - med["python"], 3),
         "cold_minus_python_cpu_s": round(cmed["compiled_cold"] - cmed["python"], 3),
         "warm_minus_python_cpu_s": round(cmed["compiled_warm"] - cmed["python"], 3),
         "ahead_minus_python_s": round(med["compiled_ahead"] - med["python"], 3),
         "ahead_minus_python_cpu_s": round(cmed["compiled_ahead"] - cmed["python"], 3)}
    print(json.dumps(r, indent=2))
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(r, indent=2) + "\n")


if __name__ == "__main__":
    main()
