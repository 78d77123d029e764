"""The Rerun web viewer shows our telemetry: headless Chromium, screenshot through DevTools."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.parse
from pathlib import Path

import pytest
from conftest import wait_for_port

from hil_core.telemetry import rerun_cli

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"
MAGENTA = (255, 0, 255)  # the kn series colour: no other element of the viewer uses it

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} missing (apt-get install chromium)"),
]

FEEDER = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np
    import rerun as rr
    from hil_core.blueprint import grind_blueprint
    from hil_core.telemetry import Telemetry, TelemetryConfig
    # Queue larger than the whole feed: this test is about the viewer, not about drops.
    cfg = TelemetryConfig(sink="connect", url=sys.argv[1], recording_id="browser-test", queue_cycles=10000)
    tel = Telemetry(cfg, "plant", blueprint=grind_blueprint())
    tel.log_static("controller/kn", rr.SeriesLines(colors=[[255, 0, 255]], widths=[4.0], names=["kn"]))
    x = np.linspace(0.0, 0.1, 100)
    tel.log_surface("before", x, np.zeros_like(x))
    for i in range(2000):
        t = i * 1e-3
        tel.log("controller", t, {"kn": 1.0 + 0.5 * np.sin(6.0 * t)})
        tel.log("controller/force", t, {"Fn_measured": 60 + 10 * np.sin(4 * t), "F_nmax": 150.0})
        tel.log("plant/force", t, {"Fn": 60 + 10 * np.sin(4 * t + 0.1), "Ft": 20.0})
        tel.log_arm(t, [[0, 0], [0.5, 0.3 + 0.1 * np.sin(t)], [0.9, 0.1]], (0.9, 0.05), 0.05)
        if i % 100 == 0:
            time.sleep(0.02)  # pace like a real loop so the bounded queue does not overflow
    tel.log_surface("after", x, -0.3 * np.exp(-(((x - 0.05) / 0.01) ** 2)), t_s=2.0)
    tel.close()
    s = tel.stats()
    print(json.dumps({"drops": s.total_drops, "sent": s.total_rows_sent, "errors": s.sink_errors}))
    """
)


def _load_tool():
    path = REPO / "tools" / "viewer_screenshot.py"
    spec = importlib.util.spec_from_file_location("viewer_screenshot", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module




def test_web_viewer_renders_streamed_telemetry(tmp_path: Path) -> None:
    pytest.importorskip("websocket", reason="websocket-client not installed")
    pytest.importorskip("PIL", reason="Pillow not installed")
    vs = _load_tool()
    env = dict(os.environ)
    env["XDG_CONFIG_HOME"] = str(tmp_path / "xdg_config")  # private rerun config: analytics off
    env["XDG_DATA_HOME"] = str(tmp_path / "xdg_data")
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    subprocess.run([*rerun_cli(), "analytics", "disable"], env=env,
                   capture_output=True, check=True, timeout=30)
    grpc_port, web_port = vs.free_port(), vs.free_port()
    server = subprocess.Popen(
        [*rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
         "--web-viewer-port", str(web_port)],
        env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )
    try:
        wait_for_port(grpc_port, 20.0)
        wait_for_port(web_port, 20.0)
        feed = subprocess.run([sys.executable, "-c", FEEDER, f"rerun+http://127.0.0.1:{grpc_port}/proxy"],
                              env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert feed.returncode == 0, feed.stderr[-2000:]
        stats = json.loads(feed.stdout.strip().splitlines()[-1])
        assert stats["drops"] == 0 and stats["errors"] == 0 and stats["sent"] > 8000, stats

        out = tmp_path / "viewer.png"
        ok, took_s = vs.screenshot(
            vs.viewer_url(web_port, grpc_port), out,
            ready=lambda png: vs.count_colour(png, MAGENTA) > 300, timeout_s=60.0,
        )
        print(f"viewer screenshot: {out} (ready={ok} after {took_s:.1f} s)")
        png = out.read_bytes()
        colours, std = vs.png_colour_stats(png)
        # An empty page is one colour with zero spread; the loaded layout has hundreds of colours,
        # and the kn series (magenta) is drawn as a thick curve.
        assert ok, f"kn series never appeared within 60 s (see {out})"
        assert colours > 200 and std > 10.0, (colours, std)
        assert vs.count_colour(png, MAGENTA) > 300
    finally:
        server.terminate()
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait(5)


# ---- `grind up --viewer`: the live pair streams to the launcher's web viewer ---------------------------

# The controller styles its kn series magenta (static SeriesLines on the data, so in whatever layout the
# viewer picks; seen: the web viewer's own grid, not the plant's blueprint): no element of the viewer's
# chrome has that colour, it shows only once the live data is drawn.


def _live_data_drawn(vs, png: bytes) -> bool:
    return vs.count_colour(png, MAGENTA) > 300


def test_grind_up_viewer_renders_the_live_run(tmp_path: Path) -> None:
    """`grind up --viewer` serves the web viewer on 127.0.0.1 (free ports when the usual ones are taken),
    both daemons stream to it, and headless Chromium (outside requests blocked) shows the live data while
    the run is still going. SIGINT then stops the run and the viewer's whole process group."""
    pytest.importorskip("websocket", reason="websocket-client not installed")
    pytest.importorskip("PIL", reason="Pillow not installed")
    sys.path.insert(0, str(REPO / "tests"))
    from test_live import CONFIG, GENEROUS, SHORT, free_port

    vs = _load_tool()
    out = tmp_path / "run"
    # 50 passes of 2.2 s (half the feed speed), stopped by SIGINT once the data shows: Chromium with a
    # software rasterizer takes 10-60 s to load the viewer on a loaded 2-vCPU VM
    # the scalar rows decimated to 100 Hz: the web viewer on a software rasterizer cannot ingest 1 kHz x 35
    # series here and starves the page (the DevTools calls then time out)
    sets = [*SHORT, *GENEROUS, "scenario.passes=50", "workpiece.feed_speed_mps=0.01",
            "telemetry.decimate={controller: 10, plant: 10}",
            f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]
    argv = [sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(out), "--viewer"]
    for s in sets:
        argv += ["--set", s]
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "xdg_config"), XDG_DATA_HOME=str(tmp_path / "xdg_data"))
    proc = subprocess.Popen(argv, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    lines: list[str] = []
    try:
        url = None
        t0 = time.monotonic()
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("viewer: "):  # printed once the server listens, before the pair starts
                url = line.split(" ", 1)[1].strip()
                break
            assert time.monotonic() - t0 < 90, "".join(lines)
        assert url is not None, "".join(lines)
        parsed = urllib.parse.urlparse(url)
        assert parsed.hostname == "127.0.0.1"
        grpc = urllib.parse.urlparse(urllib.parse.parse_qs(parsed.query)["url"][0])
        assert grpc.hostname == "127.0.0.1"
        web_port, grpc_port = parsed.port, grpc.port

        shot = tmp_path / "live_viewer.png"
        ok, took_s = vs.screenshot(url, shot, ready=lambda png: _live_data_drawn(vs, png), timeout_s=90.0)
        still_running = proc.poll() is None
        png = shot.read_bytes()
        colours, std = vs.png_colour_stats(png)
        print(f"live viewer screenshot: {shot} (ready={ok} after {took_s:.1f} s, running={still_running}, "
              f"{colours} colours)")
        assert ok, f"the live data never showed within 90 s (see {shot})"
        assert still_running, "the screenshot must be taken during the live run"
        assert colours > 200 and std > 10.0, (colours, std)

        proc.send_signal(signal.SIGINT)
        rest = proc.stdout.read()
        assert "up: plant pid" in "".join(lines) + rest
        assert proc.wait(30) == 130, "".join(lines) + rest
        for port in (web_port, grpc_port):  # the viewer went with the run
            with socket.socket() as s:
                assert s.connect_ex(("127.0.0.1", port)) != 0, f"port {port} still open after the run"
        m = json.loads((out / "metrics.json").read_text())
        assert m["telemetry"]["sink"] == "connect" and m["telemetry"]["rows_sent"] > 100, m["telemetry"]
    finally:
        if proc.poll() is None:
            # SIGTERM: the launcher stops its children and the viewer (each in its own session, which a
            # SIGKILL of the launcher would leave running)
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(40)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
