"""The engine under `grind campaign` and `grind sweep`: dask.distributed futures, and results written as
they arrive to DIR/runs.parquet.

No `--scheduler`: an in-process LocalCluster, one single-threaded worker process per core (bound to
127.0.0.1). With `--scheduler tcp://HOST:8786`: an existing cluster (`dask scheduler` + `dask worker`
with this project installed). Scheduling, retries (a task that raises is retried `RETRIES` times) and
re-running the tasks of a worker that died are the engine's; this module only submits, collects with
`as_completed`, and writes.

runs.parquet is a directory of parquet files, one per batch of results `as_completed` hands over (written
to a hidden temporary name and renamed, so a reader never sees half a file and a campaign killed with
SIGKILL loses only the runs in flight). pyarrow.parquet.read_table("DIR/runs.parquet") reads it whole.
A finished campaign compacts the parts into one file.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

RETRIES = 2  # a task that raises: run again this many times (on any worker) before its row says error
RUNS = "runs.parquet"


# ---------------------------------------------------------------- the task a worker runs

def run_case(task: dict) -> dict:
    """One simulation on a worker: the base config's text with the task's overrides (the same path as
    `grind sim BASE --set ...`), its status, every first-pass metric, wall time and the worker."""
    t0 = time.perf_counter()
    from grind.campaign_spec import METRICS, RUN_VALUES, config_value_of
    from grind.sim import simulate
    from hil_core.config import ConfigError
    from hil_core.config_load import config_from_text

    out = {"worker": _worker_name()}
    try:
        cfg = config_from_text(task["base_text"], Path(task["base"]), task["overrides"])
    except ConfigError as e:  # a draw the cross-key checks refuse (e.g. an unreachable path): a row
        out.update(status=f"invalid: {e}", wall_time_s=time.perf_counter() - t0)
        return out
    for name in task.get("config_names", ()):  # config values the pass criteria name (F_nmax_N, ...)
        out[name] = config_value_of(cfg, name)
    m = simulate(cfg).metrics
    out.update({k: m.get(k) for k in METRICS + RUN_VALUES})
    out.update(status=m["status"], wall_time_s=time.perf_counter() - t0)
    return out


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return get_worker().address
    except ValueError:  # not on a worker (called in-process)
        return f"local-{os.getpid()}"


def _warm() -> int:
    """Import the simulator on a worker before the clock starts (the first task would pay it)."""
    import grind.sim  # noqa: F401
    import hil_core.config  # noqa: F401

    return os.getpid()


def _ignore_sigint() -> None:
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)


# ---------------------------------------------------------------- results on disk

class PartWriter:
    """One parquet file per batch of rows in DIR/runs.parquet/, each complete before it becomes visible."""

    def __init__(self, out: Path, schema: pa.Schema):
        self.dir = out / RUNS
        self.dir.mkdir(parents=True, exist_ok=True)
        self.schema = schema
        self.run_id = time.strftime("%Y%m%dT%H%M%S") + f"-{os.getpid()}-{uuid.uuid4().hex[:6]}"
        self.seq = 0

    def write(self, rows: list[dict]) -> None:
        if not rows:
            return
        table = pa.Table.from_pylist([{c: r.get(c) for c in self.schema.names} for r in rows], schema=self.schema)
        name = f"part-{self.run_id}-{self.seq:06d}.parquet"
        self.seq += 1
        tmp = self.dir / f".{name}.tmp"  # hidden: pyarrow's dataset reader skips names starting with '.'
        pq.write_table(table, tmp)
        os.replace(tmp, self.dir / name)


def read_runs(out: Path) -> pa.Table | None:
    """Every row in DIR/runs.parquet, one per (draw, case) (the first where a compaction was cut short)."""
    d = out / RUNS
    files = sorted(p for p in d.glob("*.parquet") if not p.name.startswith(".")) if d.is_dir() else []
    if not files:
        return None
    tables = [pq.read_table(p) for p in files]
    table = pa.concat_tables(tables, promote_options="default")
    seen: set = set()
    keep = []
    for i, (dr, c) in enumerate(zip(table.column("draw").to_pylist(), table.column("case").to_pylist(),
                                    strict=True)):
        if (dr, c) not in seen:
            seen.add((dr, c))
            keep.append(i)
    return table.take(keep) if len(keep) < table.num_rows else table


def compact(out: Path) -> None:
    """Merge the parts into one file (written whole and renamed before the parts are removed)."""
    d = out / RUNS
    files = sorted(p for p in d.glob("*.parquet") if not p.name.startswith("."))
    if len(files) <= 1:
        return
    table = read_runs(out)
    name = f"part-compact-{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:6]}.parquet"
    tmp = d / f".{name}.tmp"
    pq.write_table(table, tmp)
    os.replace(tmp, d / name)
    for p in files:
        p.unlink()


# ---------------------------------------------------------------- progress

class Progress:
    """A bar with rate and ETA on stderr (redrawn in place on a terminal, a line every few s otherwise)."""

    def __init__(self, label: str, total: int, done: int = 0, enabled: bool = True):
        self.label, self.total, self.start_done, self.done = label, total, done, done
        self.failed = 0
        self.t0 = time.monotonic()
        self.enabled = enabled
        self.tty = sys.stderr.isatty()
        self.last = 0.0
        self.draw(force=True)

    def start(self) -> None:
        """The clock of the rate and the ETA starts here (the cluster is up, the first task submitted)."""
        self.t0 = time.monotonic()

    def step(self, n: int = 1, failed: int = 0) -> None:
        self.done += n
        self.failed += failed
        self.draw()

    def draw(self, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        end = self.done >= self.total
        if not (force or end or (self.tty and now - self.last > 0.2) or now - self.last > 5.0):
            return
        self.last = now
        el = now - self.t0
        ran = self.done - self.start_done
        rate = ran / el if el > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        width = 30
        fill = int(width * self.done / self.total) if self.total else width
        text = (f"{self.label} [{'#' * fill}{'.' * (width - fill)}] {self.done}/{self.total} runs, "
                f"{self.failed} not ok, {el:.0f} s" + (f", {rate:.1f}/s, ETA {eta:.0f} s" if ran and not end else ""))
        print(("\r" + text + " " * 6) if self.tty else text, end="\n" if (end or not self.tty) else "",
              file=sys.stderr, flush=True)


# ---------------------------------------------------------------- the engine

@dataclass
class EngineRun:
    submitted: int = 0
    written: int = 0
    lost: int = 0  # no row: the engine cancelled the task (the scheduler went away); --resume runs it
    workers: int = 0
    startup_s: float = 0.0  # cluster up and the simulator imported on every worker
    run_s: float = 0.0  # first submit to last row written
    dashboard: str | None = None


def dashboard_available() -> bool:
    return importlib.util.find_spec("bokeh") is not None


def default_workers() -> int:
    """One worker process per core this process may run on."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:
        return os.cpu_count() or 1


def _answers(url: str) -> bool:
    import urllib.request

    try:
        with urllib.request.urlopen(url, timeout=5.0) as r:
            return r.status == 200
    except (OSError, ValueError):
        return False


def open_client(scheduler: str | None, n_workers: int | None):
    """(client, cluster or None): a LocalCluster of single-threaded processes, or the given scheduler."""
    from distributed import Client, LocalCluster

    if scheduler:
        from hil_core.config import ConfigError

        try:
            return Client(scheduler, timeout="15s"), None
        except (OSError, ValueError, TypeError) as e:  # refused, timed out, not an address
            raise ConfigError("--scheduler", f"cannot reach a Dask scheduler at {scheduler}: "
                              f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    n = n_workers or default_workers()
    # the scheduler's HTTP server (the dashboard with bokeh, health routes without) on loopback, any port
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=40)
    return Client(cluster), cluster


def run_tasks(tasks: Iterable[dict], make_row: Callable[[dict, dict], dict], writer: PartWriter, *,
              scheduler: str | None = None, n_workers: int | None = None, progress: Progress | None = None,
              label: str = "grind") -> EngineRun:
    """Submit every task (run_case on a worker), write a row per result as results arrive."""
    from distributed import as_completed

    tasks = list(tasks)
    stats = EngineRun()
    t0 = time.monotonic()
    client, cluster = open_client(scheduler, n_workers)
    try:
        info = client.scheduler_info()
        stats.workers = len(info.get("workers", {}))
        # the scheduler's HTTP server runs without bokeh too (health routes): a dashboard only where one answers
        if "dashboard" in info.get("services", {}):
            if scheduler is None:
                stats.dashboard = client.dashboard_link if dashboard_available() else None
            else:
                stats.dashboard = client.dashboard_link if _answers(client.dashboard_link) else None
        if stats.dashboard:
            print(f"{label}: Dask dashboard {stats.dashboard}", file=sys.stderr)
        elif scheduler is None:
            print(f"{label}: no Dask dashboard (install bokeh, e.g. pip install -e '.[dashboard]', to get one)",
                  file=sys.stderr)
        else:
            print(f"{label}: the scheduler serves no dashboard", file=sys.stderr)
        if stats.workers == 0:
            try:
                client.wait_for_workers(1, timeout=60)
            except TimeoutError:
                from hil_core.config import ConfigError

                raise ConfigError("--scheduler", f"no worker joined {scheduler} within 60 s") from None
            stats.workers = len(client.scheduler_info().get("workers", {}))
        client.run(_warm)
        if cluster is not None:
            # Ctrl-C in a terminal reaches the whole process group: the campaign's client closes its local
            # cluster, so its workers need not each print the interrupt
            client.run(_ignore_sigint)
        stats.startup_s = time.monotonic() - t0
        t1 = time.monotonic()
        if progress is not None:
            progress.start()
        token = uuid.uuid4().hex[:8]
        futures, submitted = {}, []
        for i, t in enumerate(tasks):
            f = client.submit(run_case, t, key=f"{label}-{token}-{i}", retries=RETRIES, pure=False)
            futures[f.key] = t
            submitted.append(f)
        stats.submitted = len(futures)
        ac = as_completed(submitted)
        del submitted  # as_completed holds each future until it hands it over
        for batch in ac.batches():
            rows, failed = [], 0
            for f in batch:
                task = futures[f.key]
                if f.status == "finished":
                    res = f.result()
                elif f.status == "error":
                    exc = f.exception()
                    res = {"status": f"error: {type(exc).__name__}: {exc}"}
                else:  # cancelled / lost: no row, the draw stays missing for --resume
                    stats.lost += 1
                    f.release()
                    continue
                f.release()
                row = make_row(task, res)
                failed += row.get("status") != "ok"
                rows.append(row)
            writer.write(rows)
            stats.written += len(rows)
            if progress is not None:
                progress.step(len(rows), failed)
        stats.run_s = time.monotonic() - t1
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return stats

