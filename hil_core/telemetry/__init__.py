"""Rerun telemetry shared by the plant emulator and the controller, sent by a separate process.

In a real-time process only the loop thread runs Python: every call below packs one fixed-layout record
into a preallocated shared-memory ring (a memfd mapped by both processes, single producer, single
consumer, no lock) and returns; a record that does not fit is dropped and counted per channel. A
separate telemetry process (hil_core/telemetry/sender.py, started by Telemetry()) maps the same ring,
drains it every `flush_period_s`, batches the rows of each channel into columns and sends them with
`RecordingStream.send_columns` on the one "plant_time" timeline (a duration timeline; log_time is
turned off, so no second timeline appears). The daemon process never imports the Rerun SDK.

API (all calls are cheap, never block and never raise into the caller; they return True if queued):

    cfg = TelemetryConfig(sink="save", path="run/tel_{process}.rrd", recording_id=run_id)
    tel = Telemetry(cfg, process="controller")  # the plant adds blueprint="hil_core.blueprint:grind_blueprint"
    tel.log("controller/force", t_s, {"Fn_measured": 60.1, "F_nmax": 150.0})
        # -> controller/force/Fn_measured, controller/force/F_nmax
    tel.log("controller/tau_p", t_s, (tau0, tau1))  # tuple/list/1-D array -> controller/tau_p/0, /1
    tel.log_arm(t_s, joints_xy, wheel_center_xy=(x, y), wheel_radii_m=(r, r))
        # -> plant/arm/links (line strip), plant/arm/joints (points), plant/arm/wheel (ellipse)
    tel.log_surface("before", x_m, height_mm, t_s=None)  # plant/surface/before; t_s=None -> static
    tel.log_scene(hil_core.blueprint.scene_params(cfg))  # static axes and the workpiece wall
    tel.log_static("plant/arm/links", archetype)  # any picklable Rerun archetype, logged static
    tel.log_series_style("controller/kn", (255, 0, 255), "kn", 3.0)
    tel.stats()   # TelemetryStats(rows_sent={channel: n}, drops={channel: n}, ...)
    tel.wait_ready()  # the telemetry process has opened its sink (call it before the loop starts)
    tel.close()   # the sender drains the ring, flushes, disconnects (writes the .rrd footer); idempotent

A "channel" is an entity path prefix; each value key (or index, for sequences) becomes a sub-entity
holding one `rr.Scalars` series. Keys may contain "/", so a daemon sends its whole cycle in one call:
log("controller", t_s, {"kn": .., "force/F_nmax": .., "tau_p/0": .., "timing/compute_us": ..}). The first
call with a new (channel, keys) layout also writes the layout into the ring (once); later calls pack only
the floats. Non-finite values are left out of the recording (no sample), as are the placeholders
hil_core.blueprint.SERIES declares (the workpiece's -1000 mm "air"). Every series gets the colour and
legend name of hil_core.blueprint.SERIES, static on the data. `decimate` keeps every Nth call of a
channel, e.g. {"plant/arm": 20}; decimated calls are neither queued nor counted as drops.

The ring's format is hil_core/telemetry/ring.py; the daemon's side (producer and spawner) is
producer.py, the grinding calls above domain.py, the telemetry process sender.py, metrics.json's
section report.py, and the offline helpers around .rrd files rrd.py. The memfd has no name: nothing is
left behind in /dev/shm, whatever ends the daemon.

The telemetry process is a fresh interpreter (fork + exec, no inherited threads or locks). It puts
itself back to SCHED_OTHER on all CPUs (or `worker_cpus`), whatever the daemon was started with,
ignores SIGINT/SIGTERM/SIGHUP (the daemon closes it), and ends when the daemon asks (close()) or when
the daemon is gone (EOF on its control pipe, e.g. after kill -9): either way it drains the ring and
writes the file's footer first.

Geometry helpers negate y because Rerun's 2D views point y down; arm geometry is in metres, the
surface profile in millimetres (x_m is multiplied by 1000), its heights drawn
hil_core.blueprint.SURFACE_HEIGHT_SCALE times taller.

One recording from two processes: both use the same `recording_id` and `application_id`.
 - sink "save": each process writes its own file (`path` with "{process}" substituted), each with
   a footer after close(); `merge_rrd([...], out)` (the `rerun rrd merge` CLI) makes ONE .rrd holding
   both processes' entities. This needs no server and is what the tests use.
 - sink "connect": both stream to one local server, e.g.
   `rerun --serve-grpc --bind 127.0.0.1 --port 9876 --save run.rrd` (headless) or
   `rerun --serve-web --bind 127.0.0.1 --port 9876 --web-viewer-port 9090` for a browser. The process
   that has a blueprint sends it as the active and default layout right after connecting and again after
   its first rows, so a viewer that is already open switches to the project's layout by itself.
`rerun_cli()` is the argv prefix of the CLI shipped in the wheel (for servers and merges).
Read back: `read_rrd_scalars(path) -> {entity_path: (t_s, values)}` (entity paths without the
leading "/"), `read_rrd_entities(path) -> set[str]`, `read_rrd_timelines(path) -> set[str]`.
"""

from hil_core.telemetry.config import (
    APPLICATION_ID,
    GIL_SWITCH_INTERVAL_S,
    GRIND_BLUEPRINT,
    TIMELINE,
    TelemetryConfig,
)
from hil_core.telemetry.domain import Telemetry
from hil_core.telemetry.producer import TelemetryStats
from hil_core.telemetry.report import telemetry_report
from hil_core.telemetry.rrd import (
    merge_rrd,
    new_recording_id,
    read_rrd_entities,
    read_rrd_scalars,
    read_rrd_timelines,
    rerun_cli,
    viewer_page_url,
)

__all__ = [
    "APPLICATION_ID", "GIL_SWITCH_INTERVAL_S", "GRIND_BLUEPRINT", "TIMELINE", "Telemetry", "TelemetryConfig",
    "TelemetryStats", "merge_rrd", "new_recording_id", "read_rrd_entities", "read_rrd_scalars",
    "read_rrd_timelines", "rerun_cli", "telemetry_report", "viewer_page_url",
]
