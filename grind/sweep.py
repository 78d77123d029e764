"""`grind sweep CONFIG --vary KEY=V1,V2,... [--vary ...] --out DIR`: the offline simulator over a grid.

Every combination of the varied keys is one `grind sim` run (the config with `--set` overrides, then the
grid's own), run on the campaign engine (grind/engine.py: dask.distributed; a local cluster of `--jobs`
worker processes, default one per core, or an existing cluster with `--scheduler`). Writes
DIR/runs.parquet (the campaign's format: one row per grid point, draw 0, the point as its case),
DIR/sweep.csv (one row per run: its keys, status and the first pass's metrics) and DIR/sweep.png (a heat
map of `--metric` over the first two varied keys, or lines over the first one), with a progress bar on
stderr. `--resume` keeps the rows already in DIR/runs.parquet and runs only the missing points.
"""

from __future__ import annotations

import csv
import itertools
import math
import shutil
from pathlib import Path

import yaml

from grind import engine
from grind.args import make_out_dir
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


def point_name(point: dict[str, str]) -> str:
    """A grid point as runs.parquet's case: `kn=1/period_s=0.001` (last key component = value)."""
    return "/".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in point.items())


def _yaml(v: str):
    try:
        return yaml.safe_load(v)
    except yaml.YAMLError:
        return v


def sweep(config: str, varies: list[tuple[str, list[str]]], out: Path, overrides: list[str] = (),
          metric: str = "fn_max_N", jobs: int | None = None, progress: bool = True, scheduler: str | None = None,
          resume: bool = False) -> list[dict]:
    from grind.campaign import _column_type, row_maker, run_schema

    if metric not in METRICS:
        raise ConfigError("--metric", f"one of {', '.join(METRICS)}")
    points = grid(varies)
    names = [point_name(p) for p in points]
    if len(set(names)) < len(names):  # two keys ending alike: name the cases by the whole key
        names = ["/".join(f"{k}={v}" for k, v in p.items()) for p in points]
    runs = []
    for p in points:  # refuse a bad grid before starting anything: one line naming the key
        ov = list(overrides) + [f"{k}={v}" for k, v in p.items()]
        load_config(config, ov)
        runs.append(ov)
    out = make_out_dir(out)
    keys = [k for k, _ in varies]
    schema = run_schema({k: _column_type([_yaml(v) for v in vals]) for k, vals in varies})
    if (out / engine.RUNS).exists() and not resume:
        shutil.rmtree(out / engine.RUNS)  # a sweep reruns its grid (--resume keeps what is there)
    existing = engine.read_runs(out) if resume else None
    if existing is not None and [f.name for f in existing.schema] != schema.names:
        raise ConfigError("--resume", f"{out}/runs.parquet is not this sweep's: use a new --out")
    done = set(existing.column("case").to_pylist()) if existing is not None else set()
    base_text = Path(config).read_text()
    tasks = [{"draw": 0, "case": n, "seed": None, "grid": {k: _yaml(v) for k, v in p.items()},
              "base": str(Path(config).resolve()), "base_text": base_text, "overrides": ov}
             for n, p, ov in zip(names, points, runs, strict=True) if n not in done]
    if tasks:
        writer = engine.PartWriter(out, schema)
        bar = engine.Progress("sweep", len(points), done=len(points) - len(tasks), enabled=progress)
        engine.run_tasks(tasks, row_maker(schema), writer, scheduler=scheduler,
                         n_workers=min(jobs or engine.default_workers(), len(tasks)), progress=bar, label="sweep")
    engine.compact(out)
    by_case = {r["case"]: r for r in engine.read_runs(out).to_pylist()}
    rows = []
    for n, p in zip(names, points, strict=True):
        r = by_case.get(n, {"status": "error: no result (engine)"})
        rows.append({**p, "status": r["status"], **{k: r.get(k) for k in METRICS}, "wall_time_s": r.get("wall_time_s")})
    out.mkdir(parents=True, exist_ok=True)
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
    if args.jobs is not None and (args.jobs < 1 or args.scheduler):
        raise ConfigError("--jobs", "a positive integer, for the local cluster only (not with --scheduler)")
    seen = [k for k, _ in varies]
    for k in seen:
        if seen.count(k) > 1:
            raise ConfigError("--vary", f"{k} is given twice: one --vary per key, with all its values")
    rows = sweep(args.config, varies, Path(args.out), args.set, metric=args.metric, jobs=args.jobs,
                 progress=not args.quiet, scheduler=args.scheduler, resume=args.resume)
    bad = sum(1 for r in rows if r["status"] != "ok")
    print(f"wrote {args.out}/runs.parquet, sweep.csv, sweep.png: {len(rows)} runs, {bad} not ok")
    return 0


def register(sub, add_config_args) -> None:
    sp = sub.add_parser("sweep", help="offline simulations over a grid of config values, on the campaign engine")
    add_config_args(sp)
    sp.add_argument("--vary", action="append", required=True, metavar="KEY=V1,V2,...",
                    help="a config key and its values (repeatable: the grid is every combination)")
    sp.add_argument("--out", required=True, help="output directory (runs.parquet, sweep.csv, sweep.png)")
    sp.add_argument("--metric", default="fn_max_N", help=f"metric of sweep.png, one of {', '.join(METRICS)}")
    sp.add_argument("--jobs", type=int, default=None, help="local cluster: worker processes (default: all cores)")
    sp.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                    help="an existing Dask scheduler (default: a local cluster)")
    sp.add_argument("--resume", action="store_true", help="keep the rows in DIR/runs.parquet, run the missing points")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_sweep)
