"""metrics.json["telemetry"]: what one process's telemetry sent, dropped and cost."""

from __future__ import annotations

from typing import Any

import numpy as np

from hil_core.telemetry.producer import TelemetryProducer


def telemetry_report(tel: TelemetryProducer | None, call_ns: np.ndarray | None = None) -> dict:
    """metrics.json["telemetry"] of one process: sink, rows sent and dropped (in total and per channel),
    rejected rows, errors, and, if the caller timed its per-cycle telemetry calls (`call_ns`, one entry
    per cycle, ns), their cost percentiles in us. Call it after tel.close() for final counts."""
    if tel is None:
        return {"sink": "off"}
    s = tel.stats()
    out: dict[str, Any] = {
        "sink": tel.config.sink,
        "target": str(tel.config.path_for(tel.process)) if tel.config.sink == "save" else tel.config.url,
        "recording_id": tel.config.recording_id,
        "rows_sent": s.total_rows_sent,
        "drops": s.total_drops,
        "queued_unsent": s.queue_len,
        "rejected": s.rejected,
        "caller_errors": s.caller_errors,
        "sink_errors": s.sink_errors,
        "late_flushes": s.late_flushes,
        "rows_sent_by_channel": dict(sorted(s.rows_sent.items())),
        "drops_by_channel": dict(sorted(s.drops.items())),
    }
    if call_ns is not None and len(call_ns):
        us = np.asarray(call_ns, dtype=np.float64) * 1e-3
        out["call_us"] = {
            "count": int(us.size),
            "p50": round(float(np.percentile(us, 50)), 2),
            "p99": round(float(np.percentile(us, 99)), 2),
            "p999": round(float(np.percentile(us, 99.9)), 2),
            "max": round(float(us.max()), 2),
            "mean": round(float(us.mean()), 3),
        }
    return out
