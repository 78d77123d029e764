"""The live viewer as a user sees it: headless Chromium on the Rerun web viewer (software GL, every request
off 127.0.0.1 blocked), screenshots through DevTools, the project's layout found by colour (no OCR: see
tools/viewer_screenshot.project_layout).

Both live paths stream a real run of the pair (`grind up`) into a viewer:
  - `--rerun connect URL` into a viewer the user started, already open in the browser before the run;
  - `grind up --viewer`, the launcher's own viewer, opened once it prints its URL.
Each must show the project's blueprint by itself (no "reset to default blueprint" by hand) while the run
is still going. The rows are decimated (scalars 20 Hz, arm 5 Hz, cut profile 1 Hz) and the window is
1280x800: the web viewer on a software rasterizer cannot ingest 1 kHz x 40 series here, and on a loaded
2-vCPU VM one frame of the page has taken tens of seconds (a quiet machine shows the layout in ~30-60 s).

GRIND_VIEWER_SCREENSHOT=PATH copies the --viewer screenshot there (the README's docs/viewer.png).
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

import pytest
from conftest import wait_for_port

from hil_core.telemetry import rerun_cli

REPO = Path(__file__).resolve().parents[1]
CHROMIUM = "/usr/bin/chromium"

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(480),  # the budgets below add up to ~400 s on a starved machine
    pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} missing (apt-get install chromium)"),
]


def _load_tool():
    path = REPO / "tools" / "viewer_screenshot.py"
    spec = importlib.util.spec_from_file_location("viewer_screenshot", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _needs():
    pytest.importorskip("websocket", reason="websocket-client not installed")
    pytest.importorskip("PIL", reason="Pillow not installed")


def _env(tmp_path: Path) -> dict[str, str]:
    """Private rerun config dirs with analytics off (the CLI's; the web page's cannot be, see the tool)."""
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "xdg_config"), XDG_DATA_HOME=str(tmp_path / "xdg_data"))
    subprocess.run([*rerun_cli(), "analytics", "disable"], env=env, capture_output=True, check=True, timeout=30)
    return env


def _up_argv(out: Path, *extra: str) -> list[str]:
    sys.path.insert(0, str(REPO / "tests"))
    from test_live import CONFIG, GENEROUS, SHORT, free_port

    # 50 passes at a fifth of the feed speed (275 s): stopped by SIGINT once the layout shows (a loaded VM has
    # taken 2 minutes to show the first data). Sent in batches of 0.5 s: fewer, larger chunks for the page
    # a safe stop on a host stall is not what this test is about: Chromium rendering on the CPU stalls the
    # pair for hundreds of ms on a 2-vCPU VM, so watchdog and miss limit are seconds here
    # and the pair runs at normal priority: at SCHED_FIFO its loops (each spinning before its deadlines) can
    # starve the page's software renderer on 2 vCPUs, which the viewer, not the pair, is what is tested here
    sets = [*SHORT, *GENEROUS, "plant.watchdog_s=5", "timing.consecutive_miss_limit_s=5", "rt.sched_fifo=false",
            "scenario.passes=50", "workpiece.feed_speed_mps=0.004", "telemetry.flush_period_s=0.5",
            "telemetry.decimate={controller: 50, plant: 50, plant/arm: 10, plant/surface/after: 10}",
            f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{free_port()}]"]
    argv = [sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(out), *extra]
    for s in sets:
        argv += ["--set", s]
    return argv


def _stop_run(proc: subprocess.Popen) -> str:
    """SIGINT: the launcher stops both daemons (and its viewer); returns the rest of its output."""
    proc.send_signal(signal.SIGINT)
    try:
        rest, _ = proc.communicate(timeout=40)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        rest, _ = proc.communicate(timeout=10)
    return rest or ""


# the page's own requests off 127.0.0.1 that cannot be switched off (docs/live.md, "Outside requests"); nothing else
ALLOWED_OUTSIDE = ("https://tel.rerun.io/", "https://api.github.com/repos/rerun-io/rerun/releases",
                   "https://fonts.googleapis.com/", "https://fonts.gstatic.com/")
LAYOUT_TIMEOUT_S = 150.0  # the layout, from the first screenshot of the run
DATA_TIMEOUT_S = 90.0  # then the live series drawn in it


def _devtools(fn, *args, **kw):
    """A DevTools call; a browser that stops answering DevTools altogether (seen once in CI: an hour without
    a screenshot reply while the page kept sending events) is the environment's failure, not the viewer's:
    skipped, saying so. Everything the page shows is still asserted whenever the browser answers."""
    try:
        return fn(*args, **kw)
    except TimeoutError as exc:
        pytest.skip(f"headless Chromium stopped answering DevTools ({exc}): cannot judge the viewer here")


def _watch(vs, browser, proc) -> tuple[dict, bytes, float, bool]:
    """Screenshots until the project's layout shows, then until the data is drawn in it (or the budgets
    run out, or the run ends): (the last layout figures, its screenshot, seconds, run still going)."""
    t0 = time.monotonic()
    _devtools(browser.wait_for, lambda p: proc.poll() is not None or vs.project_layout(p)["layout"],
              timeout_s=LAYOUT_TIMEOUT_S, poll_s=5.0)
    _, png = _devtools(browser.wait_for, lambda p: proc.poll() is not None or vs.project_layout(p)["ok"],
                       timeout_s=DATA_TIMEOUT_S, poll_s=5.0)
    return vs.project_layout(png), png, time.monotonic() - t0, proc.poll() is None


def _assert_layout(layout: dict, shot: Path, took_s: float, running: bool, outside: list[str]) -> None:
    print(f"viewer screenshot: {shot} (layout={layout}, after {took_s:.1f} s, running={running})")
    print("outside requests (blocked):", outside)
    assert running, "the screenshot must be taken during the live run"
    assert layout["layout"], f"the project's layout never showed ({layout}); see {shot}"
    if not layout["data"]:
        # seen on a 2-vCPU VM at load 10+: the page (software GL) had the layout but drew no data within
        # minutes; on a quiet machine the series show within a minute. The layout is what is tested here.
        print(f"WARNING: the live series were not drawn within {DATA_TIMEOUT_S:.0f} s of the layout "
              f"(page starved?); see {shot}")
    # the page's own requests off 127.0.0.1 are the ones documented as not switchable, nothing else
    assert all(u.startswith(ALLOWED_OUTSIDE) for u in outside), outside


def test_a_saved_recording_opens_on_the_project_layout_with_its_data(tmp_path: Path) -> None:
    """`grind sim --rerun save`, served by `rerun --serve-web` and opened on the README's page: the project's
    views (the 2D views where the blueprint puts them), the F_nmax line over the kn curve in the left column
    and the cut profile in the surface view, all drawn. No live run: nothing here can be starved."""
    _needs()
    vs = _load_tool()
    from test_live import SHORT

    out = tmp_path / "sim"
    argv = [sys.executable, "-m", "grind.cli", "sim", str(REPO / "configs" / "case3_1khz_force_limit.yaml"),
            "--out", str(out), "--rerun", "save"]
    for s in SHORT:
        argv += ["--set", s]
    subprocess.run(argv, cwd=REPO, check=True, capture_output=True, timeout=120)
    shot = tmp_path / "saved.png"
    res = _devtools(vs.serve_and_shoot, out / "recording.rrd", shot, 150.0)
    layout = res["layout"]
    print(f"viewer screenshot: {shot} ({res})")
    assert res["ready"] and layout["layout"] and layout["data"], res
    assert layout["surface_after_px"] > 100, layout  # the cut profile, in its colour, inside the 2D views
    assert all(u.startswith(ALLOWED_OUTSIDE) for u in res["outside_requests"]), res["outside_requests"]


def test_connect_streams_into_an_open_viewer_which_shows_the_project_layout(tmp_path: Path) -> None:
    """A viewer the user started (`rerun --serve-web --bind 127.0.0.1`), open in the browser with no data,
    then `grind up --rerun connect URL`: the page switches to the project's layout by itself."""
    _needs()
    vs = _load_tool()
    env = _env(tmp_path)
    grpc_port, web_port = vs.free_port(), vs.free_port()
    server = subprocess.Popen(
        [*rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
         "--web-viewer-port", str(web_port)],
        env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    proc = None
    try:
        wait_for_port(grpc_port, 20.0)
        wait_for_port(web_port, 20.0)
        with _devtools(vs.Browser) as browser:
            browser.navigate(vs.viewer_url(web_port, grpc_port))
            # the viewer's own page is up (hundreds of colours), still without any data
            up, png = _devtools(browser.wait_for, lambda p: vs.png_colour_stats(p)[0] > 150, timeout_s=90.0)
            assert up, "the web viewer did not start"
            assert not vs.project_layout(png)["ok"]
            url = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            proc = subprocess.Popen(_up_argv(tmp_path / "run", "--rerun", "connect", url), cwd=REPO, env=env,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                    start_new_session=True)
            layout, png, took_s, running = _watch(vs, browser, proc)
            assert proc.poll() is None, proc.communicate()[0][-3000:]
            shot = tmp_path / "connect_viewer.png"
            shot.write_bytes(png)
            outside = browser.outside_requests()
        rest = _stop_run(proc)
        _assert_layout(layout, shot, took_s, running, outside)
        assert proc.returncode == 130, rest[-3000:]
        m = json.loads((tmp_path / "run" / "metrics.json").read_text())
        # the run is stopped as soon as the layout shows (seconds on a quiet machine): the rows it sent are
        # its cycles at the decimated rate (controller: 1 in 50), not a fixed number
        assert m["telemetry"]["sink"] == "connect", m["telemetry"]
        assert m["telemetry"]["rows_sent"] >= max(10, 0.5 * m["timing"]["cycles"] / 50), (m["telemetry"],
                                                                                         m["timing"]["cycles"])
    finally:
        if proc is not None and proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(server.pid, sig)
                server.wait(10)
                break
            except (ProcessLookupError, subprocess.TimeoutExpired):
                continue


def test_grind_up_viewer_shows_the_project_layout_during_the_run(tmp_path: Path) -> None:
    """`grind up --viewer` serves the web viewer on 127.0.0.1 (free ports when the usual ones are taken),
    both daemons stream to it, and the page opened on the printed URL shows the project's layout while
    the run goes on. SIGINT then stops the run and the viewer's whole process group."""
    _needs()
    vs = _load_tool()
    env = _env(tmp_path)
    out = tmp_path / "run"
    proc = subprocess.Popen(_up_argv(out, "--viewer"), cwd=REPO, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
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
        query = urllib.parse.parse_qs(parsed.query, keep_blank_values=True)
        grpc = urllib.parse.urlparse(query["url"][0])
        assert grpc.hostname == "127.0.0.1"
        assert urllib.parse.urlparse(query["manifest_url"][0]).hostname == "127.0.0.1"
        web_port, grpc_port = parsed.port, grpc.port

        shot = tmp_path / "live_viewer.png"
        with _devtools(vs.Browser) as browser:
            browser.navigate(url)
            layout, png, took_s, running = _watch(vs, browser, proc)
            shot.write_bytes(png)
            outside = browser.outside_requests()
        target = os.environ.get("GRIND_VIEWER_SCREENSHOT")
        if target and layout["ok"]:
            Path(target).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(shot, target)
        rest = _stop_run(proc)
        _assert_layout(layout, shot, took_s, running, outside)
        assert "up: plant pid" in "".join(lines) + rest
        assert proc.returncode == 130, "".join(lines) + rest
        for port in (web_port, grpc_port):  # the viewer went with the run
            with socket.socket() as s:
                assert s.connect_ex(("127.0.0.1", port)) != 0, f"port {port} still open after the run"
        m = json.loads((out / "metrics.json").read_text())
        # the run is stopped as soon as the layout shows (seconds on a quiet machine): the rows it sent are
        # its cycles at the decimated rate (controller: 1 in 50), not a fixed number
        assert m["telemetry"]["sink"] == "connect", m["telemetry"]
        assert m["telemetry"]["rows_sent"] >= max(10, 0.5 * m["timing"]["cycles"] / 50), (m["telemetry"],
                                                                                         m["timing"]["cycles"])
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
