"""`grind sweep CONFIG --vary KEY=V1,V2,... [--vary ...] --out DIR`: the offline simulator over a grid.

Every combination of the varied keys is one `grind sim` run (the config with `--set` overrides, then the
grid's own), run in parallel, one process per run, on all cores (or `--jobs`). Writes DIR/sweep.csv (one
row per run: its keys, status and the first pass's metrics) and DIR/sweep.png (a heat map of `--metric`
over the first two varied keys, or lines over the first one), with a progress line on stderr.
"""

from __future__ import annotations

import csv
import itertools
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import yaml

from hil_core.config import ConfigError
from hil_core.config_load import load_config

METRICS = (
    "fn_max_N", "fn_overshoot_pct", "fn_feature_median_N", "fn_feature_std_N", "fn_nominal_N",
    "feature_removed_mm", "feature_remaining_mm", "gouge_max_mm", "contact_loss_ms", "kn_active_fraction",
    "position_error_max_mm",
)


def parse_vary(spec: str) -> tuple[str, list[str]]:
    """`KEY=V1,V2,...` -> (KEY, [V1, V2, ...]); each value is parsed as YAML when applied."""
    if "=" not in spec:
        raise ConfigError(spec, "--vary must look like key.path=V1,V2,...")
    key, raw = spec.split("=", 1)
    values = [v.strip() for v in raw.split(",") if v.strip()]
    if not values:
        raise ConfigError(key, "--vary needs at least one value")
    return key, values


def grid(varies: list[tuple[str, list[str]]]) -> list[dict[str, str]]:
    keys = [k for k, _ in varies]
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(v for _, v in varies))]


def _run_one(config: str, overrides: list[str]) -> dict:
    """One simulation in a worker process: its status and first-pass metrics."""
    from grind.sim import simulate

    m = simulate(load_config(config, overrides)).metrics
    return {"status": m["status"], **{k: m.get(k) for k in METRICS}, "wall_time_s": m.get("wall_time_s")}


def _progress(done: int, total: int, t0: float) -> None:
    width = 30
    fill = int(width * done / total) if total else width
    el = time.monotonic() - t0
    eta = el / done * (total - done) if done else float("nan")
    print(f"\rsweep [{'#' * fill}{'.' * (width - fill)}] {done}/{total} runs, {el:.0f} s"
          + (f", ~{eta:.0f} s left" if done and done < total else "") + " " * 8,
          end="" if done < total else "\n", file=sys.stderr, flush=True)


def sweep(config: str, varies: list[tuple[str, list[str]]], out: Path, overrides: list[str] = (),
          metric: str = "fn_max_N", jobs: int | None = None, progress: bool = True) -> list[dict]:
    if metric not in METRICS:
        raise ConfigError("--metric", f"one of {', '.join(METRICS)}")
    points = grid(varies)
    runs = []
    for p in points:  # refuse a bad grid before starting anything: one line naming the key
        ov = list(overrides) + [f"{k}={v}" for k, v in p.items()]
        load_config(config, ov)
        runs.append(ov)
    jobs = jobs or os.cpu_count() or 1
    rows: list[dict | None] = [None] * len(points)
    t0 = time.monotonic()
    if progress:
        _progress(0, len(points), t0)
    # one fresh interpreter per run (spawned, used once): no state from one run reaches the next
    with ProcessPoolExecutor(max_workers=min(jobs, len(points)), mp_context=multiprocessing.get_context("spawn"),
                             max_tasks_per_child=1) as ex:
        futs = {ex.submit(_run_one, config, ov): i for i, ov in enumerate(runs)}
        for n, f in enumerate(as_completed(futs), 1):
            i = futs[f]
            try:
                res = f.result()
            except Exception as e:  # a crashed run is a row, not the end of the sweep
                res = {"status": f"error: {type(e).__name__}: {e}"}
            rows[i] = {**points[i], **res}
            if progress:
                _progress(n, len(points), t0)
    out.mkdir(parents=True, exist_ok=True)
    keys = [k for k, _ in varies]
    cols = keys + ["status", *METRICS, "wall_time_s"]
    with open(out / "sweep.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({c: ("" if r.get(c) is None else r.get(c)) for c in cols})
    plot_sweep(rows, varies, metric, out / "sweep.png", title=f"{Path(config).name}: {metric}")
    return rows


def _num(v: str):
    try:
        x = yaml.safe_load(v)
        return float(x) if isinstance(x, (int, float)) else None
    except yaml.YAMLError:
        return None


def cell_label(row: dict) -> str:
    """A map cell's label where it has no value: the simulator stopped the run as unstable, the run failed,
    or the metric does not apply to it (e.g. no feature on the part)."""
    status = str(row.get("status", ""))
    if status.startswith("unstable"):
        return "unstable"
    return "n/a" if status == "ok" else "error"


def plot_sweep(rows: list[dict], varies, metric: str, path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    def val(r):
        v = r.get(metric)
        return float(v) if (v is not None and r["status"] == "ok") else math.nan

    fig, ax = plt.subplots(figsize=(8, 5.5), constrained_layout=True)
    (k1, v1) = varies[0]
    if len(varies) >= 2:
        (k2, v2) = varies[1]
        Z = np.full((len(v2), len(v1)), math.nan)
        labels: dict[tuple[int, int], str] = {}
        for r in rows:  # further varied keys: the first value of each (the plot is a slice)
            if all(r[k] == v[0] for k, v in varies[2:]):
                j, i = v2.index(r[k2]), v1.index(r[k1])
                Z[j, i] = val(r)
                labels[j, i] = cell_label(r)
        im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label=metric)
        colour = {"unstable": "firebrick", "error": "black", "n/a": "grey"}
        for (j, i), z in np.ndenumerate(Z):
            text = labels.get((j, i), "n/a") if math.isnan(z) else f"{z:.3g}"
            ax.text(i, j, text, ha="center", va="center", fontsize=7, color="w" if math.isnan(z) else "k",
                    bbox=None if not math.isnan(z) else {"facecolor": colour.get(text, "grey"), "edgecolor": "none"})
        ax.set_xticks(range(len(v1)), v1)
        ax.set_yticks(range(len(v2)), v2)
        ax.set_xlabel(k1)
        ax.set_ylabel(k2)
    else:
        xs = [_num(v) for v in v1]
        numeric = all(x is not None for x in xs)
        x = xs if numeric else list(range(len(v1)))
        y = [val(next(r for r in rows if r[k1] == v)) for v in v1]
        ax.plot(x, y, "o-")
        if not numeric:
            ax.set_xticks(x, v1)
        ax.set_xlabel(k1)
        ax.set_ylabel(metric)
        ax.grid(alpha=0.3)
    ax.set_title(title + ("" if len(varies) <= 2 else f" ({', '.join(f'{k}={v[0]}' for k, v in varies[2:])})"))
    fig.savefig(path, dpi=90)
    plt.close(fig)


def cmd_sweep(args) -> int:
    varies = [parse_vary(v) for v in args.vary]
    rows = sweep(args.config, varies, Path(args.out), args.set, metric=args.metric, jobs=args.jobs,
                 progress=not args.quiet)
    bad = sum(1 for r in rows if r["status"] != "ok")
    print(f"wrote {args.out}/sweep.csv, sweep.png: {len(rows)} runs, {bad} not ok")
    return 0


def register(sub, add_config_args) -> None:
    sp = sub.add_parser("sweep", help="offline simulations over a grid of config values, in parallel")
    add_config_args(sp)
    sp.add_argument("--vary", action="append", required=True, metavar="KEY=V1,V2,...",
                    help="a config key and its values (repeatable: the grid is every combination)")
    sp.add_argument("--out", required=True, help="output directory (sweep.csv, sweep.png)")
    sp.add_argument("--metric", default="fn_max_N", help=f"metric of sweep.png, one of {', '.join(METRICS)}")
    sp.add_argument("--jobs", type=int, default=None, help="parallel processes (default: all cores)")
    sp.add_argument("--quiet", action="store_true", help="no progress line")
    sp.set_defaults(func=cmd_sweep)
