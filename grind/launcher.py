"""`grind up CONFIG`: run the live HIL pair on this machine.

Starts the plant emulator and, once the plant listens (its READY), the controller daemon as two
separate child processes (they talk only over the configured transport, loopback by default), waits
until both report READY over the sd_notify protocol (each child gets its own NOTIFY_SOCKET, exactly as
under systemd), forwards SIGINT/SIGTERM, and ends with a summary table. The plant, started first, waits
transport.ready_timeout_s + 30 s for its controller (the controller's own start-up included).

Run key (security.mode mac, the default): a fresh random key per run, written with mode 0600 into the
launcher's private temporary directory (mkdtemp: mode 0700, owned by this user), handed to both children
as `--set security.key_path=PATH` (a path on the command line, never the key) and removed as soon as both
are READY (each has read it by then) or at the end. The trust boundary is the user id either way (a
process of the same uid could read /proc/PID/environ or the file alike; no other user can read either).
A file rather than an environment variable: the daemons and the systemd services then read the key one
way only (security.key_path, checked to be 0600), it is not inherited by every grandchild (the Rerun
viewer, subprocesses) nor shown by `ps e` / dumped with the environment, and it is gone after start-up.

Telemetry: by default each child saves its own .rrd and the launcher merges them into DIR/recording.rrd
(one recording id, one timeline); `--viewer` starts a local Rerun web viewer (bound to 127.0.0.1) and both
children stream to it live.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from grind.args import make_out_dir
from grind.service import ServiceProcess
from hil_core.config import ConfigError
from hil_core.config_load import load_config
from hil_core.node import ExitCode
from protocol.zenoh_config import DEFAULT_ENDPOINT

VIEWER_GRPC_PORT = 9876
VIEWER_WEB_PORT = 9090


def _Child(role: str, argv: list[str], notify_dir: Path, log_path: Path) -> ServiceProcess:
    return ServiceProcess(role, argv, log_path, notify_dir / f"{role}.sock")


def _child_argv(role: str, args, out: Path, rerun: list[str], extra_sets: tuple[str, ...] = ()) -> list[str]:
    argv = [sys.executable, "-m", "grind.cli", role, args.config, "--out", str(out)]
    for s in (*args.set, *extra_sets):
        argv += ["--set", s]
    return argv + ["--rerun", *rerun]


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _free_zenoh_endpoint(cfg) -> str | None:
    """A free loopback endpoint for the pair when its config leaves the Zenoh endpoints at their default and
    the default port is taken (two `grind up` at once on one machine); None: keep the config's."""
    z = cfg.transport.zenoh
    if (cfg.transport.kind != "zenoh" or z.listen_endpoints is not None or z.connect_endpoints is not None
            or z.base_config_path is not None):
        return None
    default_port = int(DEFAULT_ENDPOINT.rsplit(":", 1)[1])
    if _port_free(default_port):
        return None
    return f"tcp/127.0.0.1:{_pick_port(default_port, {default_port})}"


def _pick_port(preferred: int, taken: set[int]) -> int:
    """The usual port if it is free, else any free one (a second `grind up --viewer`, a test run)."""
    if preferred not in taken and _port_free(preferred):
        return preferred
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port not in taken:
            return port


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


class _Viewer:
    """`rerun --serve-web` bound to 127.0.0.1: a gRPC server the children stream to, and the web viewer's
    page. Its own session (the CLI may fork), so stop() ends the whole group. Analytics off: the server
    runs with a private config directory in which `rerun analytics disable` was run."""

    def __init__(self, out: Path, timeout_s: float = 30.0):
        from hil_core.telemetry import rerun_cli

        self.grpc_port = _pick_port(VIEWER_GRPC_PORT, set())
        self.web_port = _pick_port(VIEWER_WEB_PORT, {self.grpc_port})
        self.home = Path(tempfile.mkdtemp(prefix="grind-viewer-"))
        env = dict(os.environ, XDG_CONFIG_HOME=str(self.home / "config"), XDG_DATA_HOME=str(self.home / "data"))
        subprocess.run([*rerun_cli(), "analytics", "disable"], env=env, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=30, check=False)
        argv = rerun_cli() + ["--serve-web", "--bind", "127.0.0.1", "--port", str(self.grpc_port),
                              "--web-viewer-port", str(self.web_port)]
        self.log = open(out / "viewer.log", "w")
        self.proc = subprocess.Popen(argv, env=env, stdin=subprocess.DEVNULL, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)
        self.ready = self._wait(timeout_s)

    def _wait(self, timeout_s: float) -> bool:
        """Both ports accept connections (the children must not stream into nothing)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                return False
            if _listening(self.grpc_port) and _listening(self.web_port):
                return True
            time.sleep(0.1)
        return False

    @property
    def grpc_url(self) -> str:
        return f"rerun+http://127.0.0.1:{self.grpc_port}/proxy"

    @property
    def page_url(self) -> str:
        from hil_core.telemetry import viewer_page_url

        return viewer_page_url(self.web_port, self.grpc_url)

    def stop(self) -> None:
        for sig, wait_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(self.proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                self.proc.wait(wait_s)
                break
            except subprocess.TimeoutExpired:
                continue
        self.log.close()
        shutil.rmtree(self.home, ignore_errors=True)


# the statuses the stop that --duration asks for leaves: the controller's SIGTERM, and the plant's end of the
# run after the controller's CMD_FINAL (or, had none reached it, its controller gone)
_DURATION_STOP_STATUS = {"controller": ("interrupted (SIGTERM)",), "plant": ("ended early: ", "peer lost: ")}


def summary_rows(metrics: dict, plant: dict | None, duration_s: float | None = None) -> list[tuple[str, str, str]]:
    """(key, controller's estimate, plant's truth) for the summary table. duration_s: the run was stopped by
    `--duration duration_s` (no outside signal); the status that stop leaves then reads as the stop asked
    for, not as an interruption (a fault or any other status stays as it is)."""
    keys = ("fn_nominal_N", "fn_max_N", "fn_feature_median_N", "feature_removed_mm", "feature_remaining_mm",
            "kn_active_fraction", "position_error_max_mm")

    def fmt(v):
        return "-" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))

    def as_asked(role, m):
        s = m.get("status") if m else None
        return duration_s is not None and isinstance(s, str) and s.startswith(_DURATION_STOP_STATUS[role])

    asked = f"stopped after --duration {duration_s} s, as asked"
    c_asked = as_asked("controller", metrics)
    p_asked = c_asked and as_asked("plant", plant)  # the plant's end follows from the controller's stop only
    rows = [("status", asked if c_asked else fmt(metrics.get("status")),
             asked if p_asked else fmt(plant.get("status") if plant else None))]
    for i, p in enumerate(metrics.get("passes", [])):
        pp = (plant or {}).get("passes", [{}] * (i + 1))
        pp = pp[i] if i < len(pp) else {}
        rows.append((f"pass {i + 1}", "", ""))
        rows += [(f"  {k}", fmt(p.get(k)), fmt(pp.get(k))) for k in keys]
    t = metrics.get("timing", {})
    q = t.get("quantities", {})
    for name in ("state_to_command_us", "rtt_us", "lateness_us", "state_age_us", "compute_us"):
        if name in q:
            rows.append((f"{name} p50/p99/p99.9/max",
                         "/".join(fmt(q[name].get(k)) for k in ("p50", "p99", "p999", "max")), ""))
    for k in ("cycles", "misses", "max_consecutive_misses"):
        if k in t:
            pt = (plant or {}).get("timing", {}).get(k)
            rows.append((k, fmt(t[k]), fmt(pt)))
    return rows


def deadlines_note(metrics: dict, plant: dict | None, period_s: float, codes: dict | None = None) -> str:
    """hil_core.timing.missed_deadlines_note for the pair: either side's status, the plant's cycle counts (its
    truth: cycles without a command) where it wrote them, else the controller's. A side killed by a signal
    (exit code < 0: kill -9, a crash) explains the other's watchdog itself: no note then."""
    from hil_core.timing import missed_deadlines_note

    if codes and any(c is not None and c < 0 and c != -signal.SIGTERM for c in codes.values()):
        return ""
    status = f"{metrics.get('status') or ''} {(plant or {}).get('status') or ''}"
    t = (plant or {}).get("timing") or metrics.get("timing") or {}
    return missed_deadlines_note(status, t.get("cycles") or 0, t.get("misses") or 0, period_s)


def format_summary(rows) -> str:
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows + [("", "controller", "")])
    head = f"{'':<{w0}}  {'controller':<{w1}}  plant (truth)"
    return "\n".join([head] + [f"{a:<{w0}}  {b:<{w1}}  {c}" for a, b, c in rows])


def cmd_up(args) -> int:
    cfg = load_config(args.config, args.set)  # refuse a bad config before starting anything
    if args.duration is not None and not args.duration > 0:
        raise ConfigError("--duration", f"must be > 0 s, got {args.duration:g}")
    out_arg = Path(args.out) if args.out else Path("runs") / cfg.scenario.name
    if args.rerun:
        from grind.live_cli import telemetry_config

        telemetry_config(cfg, args.rerun, out_arg)  # a bad mode or URL: refused here, not by both children
    out = make_out_dir(out_arg)
    moved = _free_zenoh_endpoint(cfg)
    if moved:
        print(f"up: {DEFAULT_ENDPOINT} is in use (another pair?); this run listens on {moved}", flush=True)
        args.set = [*args.set, f"transport.zenoh.listen_endpoints=[{moved}]"]
    from hil_core.telemetry import merge_rrd, new_recording_id

    rec_id = new_recording_id()
    # the per-process files carry no chunk manifest (the SDK would hold it in memory for the whole run);
    # their merge below writes recording.rrd with one. A --set of the user's comes later and wins.
    args.set = ["telemetry.rrd_footer=false", *args.set, f"telemetry.recording_id={rec_id}"]
    viewer = None
    mode = list(args.rerun) if args.rerun else ["save"]
    if args.viewer:
        viewer = _Viewer(out)
        if viewer.ready:
            mode = ["connect", viewer.grpc_url]
            print(f"viewer: {viewer.page_url}", flush=True)
        else:
            print(f"up: the Rerun viewer did not start (see {out / 'viewer.log'}); saving the recording "
                  "instead", file=sys.stderr, flush=True)
            viewer.stop()
            viewer = None

    def rerun_for(role):
        if mode[0] == "save" and len(mode) == 1:
            return ["save", str(out / f"telemetry_{role}.rrd")]
        return mode

    notify_dir = Path(tempfile.mkdtemp(prefix="grind-up-"))
    key_path = None
    if cfg.security.mode == "mac":
        from protocol.security import write_key_file

        key_path = write_key_file(notify_dir / "run.key")
        args.set = list(args.set) + [f"security.key_path={key_path}"]
    # The plant starts first and the controller once the plant listens (below), so the plant's wait for its
    # controller also covers the controller's interpreter and library start-up: the same 30 s the launcher
    # allows both for readiness.
    plant_argv = _child_argv("plant", args, out, rerun_for("plant"),
                             (f"transport.ready_timeout_s={cfg.transport.ready_timeout_s + 30.0:g}",))
    children = [_Child("plant", plant_argv, notify_dir, out / "plant.log")]
    stop_requested = []

    def on_signal(signum, _frame):
        stop_requested.append(signum)
        for c in children:
            c.terminate()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    t_start = time.monotonic()
    ready_deadline = t_start + cfg.transport.ready_timeout_s + 30.0  # + interpreter and library start-up
    # The controller starts once the plant listens (its READY=1), as the systemd units order them: on a busy
    # host the plant's start-up (imports, the model, the kernel) can take longer than the controller's
    # transport.ready_timeout_s, which counts from the controller's own start.
    plant_child = children[0]
    while (not plant_child.ready and plant_child.proc.poll() is None and not stop_requested
           and time.monotonic() < ready_deadline):
        plant_child.poll_notify()
        time.sleep(0.02)
    if plant_child.proc.poll() is None and not stop_requested:
        children.append(_Child("controller", _child_argv("controller", args, out, rerun_for("controller")),
                               notify_dir, out / "controller.log"))
    total = cfg.pass_duration_s * cfg.scenario.passes
    announced = False
    duration_stop = False
    last_progress = t_start
    grace_deadline = None
    try:
        while any(c.proc.poll() is None for c in children):
            for c in children:
                c.poll_notify()
            now = time.monotonic()
            if not announced and len(children) == 2 and all(c.ready for c in children):
                announced = True
                _remove(key_path)  # both have read it: no copy outlives the start-up
                t_run = now
                print(f"up: plant pid {children[0].proc.pid} and controller pid {children[1].proc.pid} ready "
                      f"({now - t_start:.1f} s); running {cfg.scenario.name} ({total:.1f} s)", flush=True)
            if not announced and now > ready_deadline:
                print("up: the processes did not become ready in time; stopping them", file=sys.stderr)
                for c in children:
                    c.terminate()
                ready_deadline = float("inf")
            if announced and now - last_progress >= 1.0:
                last_progress = now
                print(f"up: {min(now - t_run, total):.1f} / {total:.1f} s", flush=True)
            if announced and args.duration is not None and now - t_run > args.duration and not duration_stop:
                # once, and the controller only: it retracts and sends CMD_FINAL, so the plant ends the run
                # itself (the order of `systemctl stop grind-plant`); the grace below covers a plant that does not
                duration_stop = True
                children[1].terminate()
            if any(c.proc.poll() is not None for c in children):
                # one side ended: give the other its own safe stop (watchdog / peer lost), then insist
                if all(c.proc.poll() is not None for c in children):
                    break
                if grace_deadline is None:
                    grace_deadline = now + 5.0
                elif now > grace_deadline:
                    for c in children:
                        c.terminate()
            time.sleep(0.02)
        for c in children:
            try:
                c.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                c.proc.kill()
                c.proc.wait()
    finally:
        _remove(key_path)
        for s, h in old.items():
            signal.signal(s, h)
        for c in children:
            c.close()
        if viewer is not None:
            viewer.stop()
    codes = {c.role: c.proc.returncode for c in children}

    rrds = [out / f"telemetry_{r}.rrd" for r in ("plant", "controller")]
    if all(p.exists() for p in rrds):
        try:
            merge_rrd(rrds, out / "recording.rrd")
            for p in rrds:
                p.unlink()
        except Exception as e:  # a failed merge must not hide the run's result
            print(f"up: could not merge the recordings: {e}", file=sys.stderr)

    # a side that did not end cleanly (kill -9, a crash) left its streamed files: its metrics from them
    from grind.report import recompute_missing

    for line in recompute_missing(out, plots=False):
        if "RECOMPUTED" in line:
            print(f"up: {line}", flush=True)
    metrics = _read_json(out / "metrics.json")
    plant = _read_json(out / "plant_metrics.json")
    # the plant: 0 when the controller's CMD_FINAL ended its run, 4 when it saw its controller go without one
    duration_stopped = (duration_stop and codes.get("controller") in (0, 130)
                        and codes.get("plant") in (0, 130, ExitCode.PEER_LOST))
    if metrics is not None:
        as_asked = args.duration if duration_stopped and not stop_requested else None  # not a Ctrl-C / kill
        print(format_summary(summary_rows(metrics, plant, as_asked)))
        note = deadlines_note(metrics, plant, cfg.control.period_s, codes)
        if note:
            print(f"up: {note}")
        _plot_live(cfg, out)
    for role, code in codes.items():
        if code not in (ExitCode.OK, 130, -signal.SIGTERM) and not duration_stopped:
            killed = f"killed by {signal.Signals(-code).name}; " if code < 0 and -code in signal.valid_signals() else ""
            print(f"up: {role}: {killed}{_stop_reason(out, role)}", file=sys.stderr)
    print(f"up: exit codes {codes}; outputs in {out}/")
    if any(v == ExitCode.CONFIG for v in codes.values()):
        return ExitCode.CONFIG
    if stop_requested and all(v in (0, 130, -signal.SIGTERM) for v in codes.values()):
        return 130
    if duration_stopped:
        return ExitCode.OK  # the stop --duration asked for
    bad = [v for v in codes.values() if v != ExitCode.OK]
    return ExitCode.OK if not bad else (bad[0] if bad[0] > 0 else ExitCode.FAULT)


def _stop_reason(out: Path, role: str) -> str:
    """Why a child ended badly: the status in its metrics file, else the last line of its log."""
    m = _read_json(out / ("plant_metrics.json" if role == "plant" else "metrics.json"))
    if isinstance(m, dict) and m.get("status"):
        return str(m["status"])
    try:
        lines = [x for x in (out / f"{role}.log").read_text(errors="replace").splitlines() if x.strip()]
    except OSError:
        lines = []
    return lines[-1] if lines else f"no metrics and no log (see {out})"


def _remove(path: Path | None) -> None:
    if path is not None:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _plot_live(cfg, out: Path) -> None:
    """plots.png from the plant's true time series (same layout as `grind sim`; grind.report.plot_dir)."""
    from grind.report import plot_dir

    try:
        plot_dir(out)
    except Exception as e:
        print(f"up: no plot: {e}", file=sys.stderr)
