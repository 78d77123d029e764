"""Offline helpers around recordings: ids, the viewer page, the rerun CLI, merging and reading .rrd files."""

from __future__ import annotations

import os
import subprocess
import sys
import uuid
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from hil_core.telemetry.config import TIMELINE


def new_recording_id() -> str:
    """A fresh id for one run; the launcher passes it to both processes."""
    return f"grind-{uuid.uuid4()}"


def viewer_page_url(web_port: int, grpc_url: str) -> str:
    """The web viewer's page (served by `rerun --serve-web` on 127.0.0.1:web_port) streaming from grpc_url,
    with what the page honours to stay local (rerun 0.41): `manifest_url` on its own server (the examples
    list is not fetched from app.rerun.io), `hide_welcome_screen`, and `persist=0` (an earlier session's
    layout is not restored from the browser's storage over the project's blueprint). What it reaches out
    to anyway, and cannot be turned off: README, "Outside requests"."""
    from urllib.parse import quote

    manifest = quote(f"http://127.0.0.1:{web_port}/examples_manifest.json", safe="")
    return (f"http://127.0.0.1:{web_port}/?url={quote(grpc_url, safe='')}"
            f"&manifest_url={manifest}&hide_welcome_screen&persist=0")


def rerun_cli() -> list[str]:
    """argv prefix that runs the rerun CLI shipped in the rerun-sdk wheel (no PATH lookup).

    The binary itself, not `python -m rerun_cli`: that wrapper forwards to it as a child process, so
    terminating the wrapper would leave a server running.
    """
    import rerun_cli as pkg

    binary = Path(os.environ.get("RERUN_CLI_PATH", Path(pkg.__file__).with_name("rerun")))
    if not binary.exists():
        return [sys.executable, "-m", "rerun_cli"]
    return [str(binary)]


def merge_rrd(inputs: Iterable[str | Path], output: str | Path, timeout_s: float | None = None) -> Path:
    """Merge .rrd files (e.g. the plant's and the controller's, same recording_id) into one file.

    timeout_s: default 120 s plus 1 s per 5 MB of input (369 MB of input took 13 s on this
    2-vCPU VM at load ~2; merging writes the footer the per-process files may lack)."""
    srcs = [str(p) for p in inputs]
    if timeout_s is None:
        timeout_s = 120.0 + sum(Path(p).stat().st_size for p in srcs if Path(p).exists()) / 5e6
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(
        [*rerun_cli(), "rrd", "merge", *srcs, "-o", str(out)],
        capture_output=True, text=True, timeout=timeout_s, check=False,
    )
    if proc.returncode != 0 or not out.exists():
        raise RuntimeError(f"rerun rrd merge failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return out


def _stream_chunks(path: str | Path):
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        # A file written by `rerun --save` that was interrupted has no footer; stream() still reads it.
        warnings.filterwarnings("ignore", message=".*no footer.*")
        reader = RrdReader(str(path))
    return reader.stream()


def read_rrd_entities(path: str | Path) -> set[str]:
    """All entity paths (without the leading '/') in the first recording of an .rrd file."""
    return {str(ch.entity_path).lstrip("/") for ch in _stream_chunks(path)}


def read_rrd_scalars(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{entity_path: (t_s, values)} for every Scalars series on the plant_time timeline, sorted by time.

    Entity paths lack the leading '/', so they equal the names given to Telemetry.log().
    values has shape (n,) for one scalar per row, (n, k) otherwise.
    """
    import pyarrow as pa
    import pyarrow.compute as pc

    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for ch in _stream_chunks(path):
        if TIMELINE not in ch.timeline_names:
            continue
        batch = ch.to_record_batch()
        if "Scalars:scalars" not in batch.schema.names:
            continue
        t_col = batch.column(TIMELINE).cast(pa.int64())
        col = batch.column("Scalars:scalars")
        valid = pc.invert(pc.is_null(col))
        t_ns = np.asarray(t_col.filter(valid).to_numpy(zero_copy_only=False), dtype=np.int64)
        lists = col.filter(valid)
        flat = np.asarray(lists.flatten().to_numpy(zero_copy_only=False), dtype=np.float64)
        width = flat.size // max(len(lists), 1)
        vals = flat.reshape(len(lists), width) if width != 1 else flat
        parts.setdefault(str(ch.entity_path).lstrip("/"), []).append((t_ns * 1e-9, vals))
    out: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for entity, chunks in parts.items():
        t = np.concatenate([c[0] for c in chunks])
        v = np.concatenate([c[1] for c in chunks])
        order = np.argsort(t, kind="stable")
        out[entity] = (t[order], v[order])
    return out


def read_rrd_timelines(path: str | Path) -> set[str]:
    """Every timeline name used by any chunk of the file (static chunks use none)."""
    return {str(name) for ch in _stream_chunks(path) for name in ch.timeline_names}
