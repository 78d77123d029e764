"""`grind campaign SPEC.yaml --out DIR [--samples N] [--scheduler tcp://HOST:8786] [--resume]`: a robustness
campaign. N random draws of the spec's distributions, each run on every case, on dask.distributed
(grind/engine.py); one row per draw x case in DIR/runs.parquet as results arrive; DIR/report.png and
report.html at the end (grind/campaign_report.py), and for each failed draw the `grind sim` line that
reruns it. The spec format: docs/campaigns.md.

Exit codes: 0 the campaign ran (whatever its pass rate: that is its result), 2 a bad spec or usage, 130
interrupted (the rows written so far stay; --resume goes on).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import pyarrow as pa

from grind import engine
from grind.args import make_out_dir
from grind.campaign_spec import METRICS, RUN_VALUES, Spec, SpecError, config_value_of, load_spec, yaml_value

# ---------------------------------------------------------------- rows and their schema

def _column_type(values: list) -> pa.DataType:
    vals = [v for v in values if v is not None]
    if vals and all(isinstance(v, bool) for v in vals):
        return pa.bool_()
    if vals and all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return pa.int64()
    if vals and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
        return pa.float64()
    return pa.string()


def _cell(v, t: pa.DataType):
    if v is None:
        return None
    if t == pa.string():
        return v if isinstance(v, str) else yaml_value(v)
    if t == pa.float64():
        return float(v)
    return v


def value_columns(spec: Spec) -> dict[str, pa.DataType]:
    """The sampled keys and the grid keys, each a column typed by what it can hold."""
    cols: dict[str, pa.DataType] = {}
    for k, d in spec.vary.items():
        if d.name == "choice":
            cols[k] = _column_type(list(d.args[0]))
        else:
            cols[k] = pa.int64() if d.info is not None and d.info.kind == "int" else pa.float64()
    for k in spec.grid_keys:
        if k not in cols:
            cols[k] = _column_type([c.values.get(k) for c in spec.cases])
    return cols


def _run_columns(names: list[str]) -> list[str]:
    """The columns that must match for --resume: all but the judgement (criteria may change)."""
    return [n for n in names if n in METRICS or n in RUN_VALUES or n in (
        "draw", "case", "seed", "status", "wall_time_s", "worker", "overrides")]


def criterion_config_names(spec: Spec) -> list[str]:
    return list(dict.fromkeys(n for c in spec.criteria for n in c.config_names if n not in spec.vary))


def schema_for(spec: Spec) -> pa.Schema:
    return run_schema(value_columns(spec), [n for n in criterion_config_names(spec) if n not in METRICS],
                      [c.name for c in spec.criteria])


def run_schema(value_cols: dict[str, pa.DataType], config_cols: list[str] = (), criteria: list[str] = ()):
    """runs.parquet's columns (campaign and sweep alike): one row per draw x case."""
    fields = [pa.field("draw", pa.int64()), pa.field("case", pa.string()), pa.field("seed", pa.int64()),
              pa.field("status", pa.string())]
    fields += [pa.field(k, t) for k, t in value_cols.items()]
    fields += [pa.field(m, pa.float64()) for m in METRICS + RUN_VALUES]
    fields += [pa.field(n, pa.float64()) for n in config_cols]
    fields += [pa.field(f"pass.{c}", pa.bool_()) for c in criteria] + [pa.field("pass", pa.bool_())]
    fields += [pa.field("wall_time_s", pa.float64()), pa.field("worker", pa.string()),
               pa.field("overrides", pa.list_(pa.string()))]
    return pa.schema(fields)


def row_maker(schema: pa.Schema, judge_fn=None):
    """A row from a task and its worker's result, typed for `schema` (judged by `judge_fn` if given)."""
    types = {f.name: f.type for f in schema}

    def make_row(task: dict, res: dict) -> dict:
        row = {"draw": task["draw"], "case": task["case"], "seed": task.get("seed"),
               "overrides": task["overrides"]}
        for k, v in {**task.get("grid", {}), **task.get("values", {})}.items():
            row[k] = _cell(v, types[k])
        for k, v in res.items():
            if k in types and k not in row:
                row[k] = _cell(v, types[k])
        if judge_fn is not None:
            row.update(judge_fn(row))
        return row

    return make_row


def judge(spec: Spec, row: dict) -> dict:
    """pass.<criterion> (None: a metric it needs is undefined for this run) and pass (status ok, no
    criterion false)."""
    out = {}
    ok = row.get("status") == "ok"
    missing = [n for n in criterion_config_names(spec) if row.get(n) is None]
    if ok and missing and row.get("overrides") is not None:
        # rows run before a criterion naming this config value was added: read it from the run's config
        cfg = spec.load_draw(row["overrides"])
        row = {**row, **{n: config_value_of(cfg, n) for n in missing}}
    for c in spec.criteria:
        out[f"pass.{c.name}"] = c.evaluate(row) if ok else False
    out["pass"] = ok and all(v is not False for v in out.values())
    return out


def build_tasks(spec: Spec, samples: int, done: set) -> list[dict]:
    names = criterion_config_names(spec)
    tasks = []
    for draw in range(samples):
        seed = spec.draw_seed(draw)
        values = spec.draw_values(seed)
        for case in spec.cases:
            if (draw, case.name) in done:
                continue
            tasks.append({"draw": draw, "case": case.name, "seed": seed, "values": values,
                          "grid": case.values, "base": str(spec.base), "base_text": spec.base_text,
                          "overrides": spec.draw_overrides(case, values, seed), "config_names": names})
    return tasks


def make_row_fn(spec: Spec, schema: pa.Schema):
    return row_maker(schema, lambda row: judge(spec, row))


# ---------------------------------------------------------------- the campaign

def run_campaign(spec: Spec, out: Path, samples: int | None = None, scheduler: str | None = None,
                 workers: int | None = None, resume: bool = False, progress: bool = True):
    """Run the missing (draw, case) rows into out/runs.parquet. Returns (EngineRun or None, rows already
    there, total rows)."""
    samples = samples or spec.samples
    meta_path = out / "campaign.json"
    existing = engine.read_runs(out)
    if existing is not None and not resume:
        raise SpecError("--out", f"{out} holds a campaign's results already: --resume to go on, or a new --out")
    if resume and meta_path.exists():
        meta = json.loads(meta_path.read_text())
        if meta.get("identity") != spec.identity_hash():
            raise SpecError("--resume", f"{out} was run from a different spec (base, set, vary, cases or seed "
                            "changed): use a new --out")
    done = set()
    if existing is not None:
        done = set(zip(existing.column("draw").to_pylist(), existing.column("case").to_pylist(), strict=True))
    schema = schema_for(spec)
    if existing is not None and _run_columns(existing.schema.names) != _run_columns(schema.names):
        raise SpecError("--resume", f"{out}/runs.parquet has other columns than this spec makes: use a new --out")
    tasks = build_tasks(spec, samples, done)
    out.mkdir(parents=True, exist_ok=True)
    total = samples * len(spec.cases)
    meta_path.write_text(json.dumps({"spec": str(spec.path), "name": spec.name, "identity": spec.identity_hash(),
                                     "seed": spec.seed, "samples": samples, "cases": [c.name for c in spec.cases],
                                     "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}, indent=2) + "\n")
    already = total - len(tasks)
    where = scheduler or f"a local cluster of {workers or 'one worker per core'}"
    print(f"campaign {spec.name}: {samples} draws x {len(spec.cases)} case(s) = {total} runs"
          + (f" ({already} already in {out}, running {len(tasks)})" if resume else "") + f" on {where}",
          file=sys.stderr)
    stats = None
    if tasks:
        writer = engine.PartWriter(out, schema)
        bar = engine.Progress("campaign", total, done=already, enabled=progress)
        stats = engine.run_tasks(tasks, make_row_fn(spec, schema), writer, scheduler=scheduler, n_workers=workers,
                                 progress=bar, label="campaign")
        print(f"campaign: {stats.written} runs in {stats.run_s:.1f} s on {stats.workers} worker(s) "
              f"(cluster start and warm-up {stats.startup_s:.1f} s)"
              + (f"; {stats.lost} lost by the engine: --resume runs them" if stats.lost else ""), file=sys.stderr)
    engine.compact(out)
    return stats, already, total


def cmd_campaign(args) -> int:
    from grind.campaign_report import print_summary, write_report

    spec = load_spec(args.spec)
    if args.samples is not None and args.samples < 1:
        raise SpecError("--samples", f"a positive integer, got {args.samples}")
    if args.workers is not None and (args.workers < 1 or args.scheduler):
        raise SpecError("--workers", "a positive integer, for the local cluster only (not with --scheduler)")
    out = make_out_dir(args.out)
    run_campaign(spec, out, args.samples, args.scheduler, args.workers, args.resume, progress=not args.quiet)
    table = engine.read_runs(out)
    if table is None:
        print("campaign: no rows", file=sys.stderr)
        return 0
    summary = write_report(spec, table, out, plots=not args.no_report)
    print_summary(spec, summary, out, plots=not args.no_report)
    return 0


def register(sub) -> None:
    sp = sub.add_parser("campaign", help="a robustness campaign: random draws of config keys x cases on "
                        "dask.distributed, pass rates and a report")
    sp.add_argument("spec", help="campaign spec YAML (docs/campaigns.md)")
    sp.add_argument("--out", required=True, help="output directory (runs.parquet, report.png, report.html)")
    sp.add_argument("--samples", type=int, default=None, help="number of draws (default: the spec's samples)")
    sp.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                    help="an existing Dask scheduler (default: a local cluster, one worker process per core)")
    sp.add_argument("--workers", type=int, default=None, help="local cluster: worker processes (default: cores)")
    sp.add_argument("--resume", action="store_true", help="keep the rows in DIR, run only the missing draws")
    sp.add_argument("--no-report", action="store_true", help="summary only, no report.png / report.html")
    sp.add_argument("--quiet", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_campaign)

