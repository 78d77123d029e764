"""Screenshot the Rerun web viewer in headless Chromium through the DevTools protocol.

Chromium's one-shot --screenshot fires before the viewer's wasm has started, so this drives the
browser instead: open the page, take a screenshot every few seconds until `ready(png)` says the data
shows (or a timeout), and keep the last one. Outside requests are blocked by the resolver rules, so
the page can only talk to 127.0.0.1.

    python tools/viewer_screenshot.py --web-port 9090 --grpc-port 9876 --out shot.png   # a running viewer
    python tools/viewer_screenshot.py --rrd runs/demo/recording.rrd --out docs/viewer.png --timeout-s 300 \
        --settle-s 30 --window 1600,1000                                     # the README's screenshot

Needs Debian's chromium and the websocket-client package.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
import urllib.parse
import urllib.request
from collections.abc import Callable
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"

CHROMIUM_FLAGS = [
    "--headless=new",
    "--no-sandbox",
    "--no-first-run",
    "--no-default-browser-check",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--metrics-recording-only",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    # Everything but loopback fails to resolve: the page links web fonts on the internet.
    "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",
    "--remote-debugging-address=127.0.0.1",
    "--window-size=1280,800",  # the software rasterizer's cost grows with the pixels
]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# What the web viewer's page (rerun 0.41, served by `rerun --serve-web`) honours, from its index.html:
# `manifest_url` pointed at the viewer's own server keeps it from fetching the examples list from
# app.rerun.io, `hide_welcome_screen` skips the examples page, `persist=0` does not restore an earlier
# session's layout from localStorage. Not switchable there (seen in DevTools with every parameter set,
# `notebook=true` included): the web viewer's analytics (tel.rerun.io; `rerun analytics disable` only
# configures the native CLI/viewer), its check for a newer release (api.github.com) and the page's web
# fonts (fonts.googleapis.com). The page works without them: block outside requests (as below).
def viewer_url(web_port: int, grpc_port: int, private: bool = True) -> str:
    """The web viewer's page streaming from the gRPC server; private: the query parameters above."""
    from hil_core.telemetry import viewer_page_url

    proxy = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    if private:
        return viewer_page_url(web_port, proxy)
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(proxy, safe='')}"


class Cdp:
    """Minimal DevTools protocol client: one page target, synchronous calls; events are kept."""

    def __init__(self, ws_url: str, timeout_s: float = 90.0) -> None:
        import websocket  # websocket-client

        self._ws = websocket.create_connection(ws_url, timeout=timeout_s, suppress_origin=True)
        self.timeout_s = timeout_s
        self._next_id = 0
        self.events: list[dict] = []

    def call(self, method: str, **params: object) -> dict:
        """Send one command and wait for its reply, at most timeout_s in all: the page's events (a streaming
        viewer sends Network events without pause) keep each recv() short, so the socket's own timeout alone
        never fires if the reply never comes (a CI run hung here for an hour on Page.captureScreenshot)."""
        self._next_id += 1
        msg_id = self._next_id
        self._ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout_s
        while True:
            if time.monotonic() > deadline:
                raise TimeoutError(f"DevTools {method}: no reply within {self.timeout_s:.0f} s")
            reply = json.loads(self._ws.recv())
            if reply.get("id") == msg_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            if "method" in reply and len(self.events) < 100_000:
                self.events.append(reply)

    def close(self) -> None:
        self._ws.close()


def png_colour_stats(png: bytes) -> tuple[int, float]:
    """(distinct colours, pixel standard deviation) of a PNG: a blank page has ~1 colour, 0 std."""
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    packed = (img[..., 0].astype(np.uint32) << 16) | (img[..., 1].astype(np.uint32) << 8) | img[..., 2]
    return int(np.unique(packed).size), float(img.std())


def count_colour(png: bytes, rgb: tuple[int, int, int], tol: int = 40) -> int:
    """Number of pixels within `tol` (per channel) of `rgb`."""
    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.int16)
    close = np.all(np.abs(img - np.array(rgb, dtype=np.int16)) <= tol, axis=-1)
    return int(close.sum())


def _mask(img, rgb, tol: int):
    import numpy as np

    return np.all(np.abs(img.astype(np.int16) - np.array(rgb, dtype=np.int16)) <= tol, axis=-1)


def project_layout(png: bytes) -> dict:
    """Where the project's blueprint puts things, found by colour (no OCR): a dict of figures with
    `layout` (the project's views are the ones shown), `data` (the live series are drawn where that
    layout puts them) and `ok` (both).

    layout: the blueprint alone gives the two 2D views (surface, arm) their VIEW_BACKGROUND_2D, which the
    viewer's own automatic layout never has; shown, both fill the top of the right column (a large patch
    of that colour, right of the middle of the page, from near its top; offline they fill the column).
    data: left of them, the left column draws the F_nmax line (red) in the normal force view at its top
    and the kn series (magenta) in the view below it."""
    import numpy as np
    from PIL import Image

    from hil_core.blueprint import MAGENTA, RED, SURFACE_AFTER, VIEW_BACKGROUND_2D

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))
    h, w, _ = img.shape
    bg = _mask(img, VIEW_BACKGROUND_2D, 4)
    out: dict = {"bg_fraction": round(float(bg.mean()), 4), "layout": False, "data": False, "ok": False}
    cols = np.nonzero(bg.sum(axis=0) > 0.05 * h)[0]
    rows = np.nonzero(bg.sum(axis=1) > 0.05 * w)[0]
    if bg.sum() < 0.02 * h * w or not cols.size or not rows.size:
        return out
    x0 = int(cols.min())
    out.update(bg_x0=x0, bg_x1=int(cols.max()), bg_y0=int(rows.min()), bg_y1=int(rows.max()))
    out["layout"] = bool(x0 > 0.45 * w and out["bg_y0"] < 0.15 * h)
    # the cut profile's colour inside the 2D views (figure only: a live run sends it at a low rate)
    views_2d = img[out["bg_y0"]:out["bg_y1"] + 1, x0:out["bg_x1"] + 1]
    out["surface_after_px"] = int(_mask(views_2d, SURFACE_AFTER, 30).sum())
    left = img[:, :x0]
    red = _mask(left, RED, 25)
    magenta = _mask(left, MAGENTA, 40)
    red_rows = np.nonzero(red.any(axis=1))[0]
    mag_rows = np.nonzero(magenta.any(axis=1))[0]
    out.update(red_px=int(red.sum()), magenta_px=int(magenta.sum()),
               red_y=int(np.median(red_rows)) if red_rows.size else None,
               magenta_y=int(np.median(mag_rows)) if mag_rows.size else None)
    out["data"] = bool(red.sum() > 150 and magenta.sum() > 150  # F_nmax and kn drawn, left of the 2D views
                       and out["red_y"] < out["magenta_y"] and out["red_y"] < 0.35 * h)  # force above kn
    out["ok"] = out["layout"] and out["data"]
    return out


def _wait_for_page_target(debug_port: int, timeout_s: float) -> str:
    deadline = time.monotonic() + timeout_s
    last_exc: Exception | None = None
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{debug_port}/json/list", timeout=2) as r:
                for target in json.load(r):
                    if target.get("type") == "page" and target.get("webSocketDebuggerUrl"):
                        return target["webSocketDebuggerUrl"]
        except OSError as exc:
            last_exc = exc
        time.sleep(0.2)
    raise TimeoutError(f"chromium DevTools on port {debug_port} not ready: {last_exc}")


def _stop_group(proc: subprocess.Popen) -> None:
    # Chromium forks renderer/GPU processes; it was started as its own session, so end that group.
    for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def outside_urls(events: list[dict]) -> list[str]:
    """URLs the page asked for on any host but 127.0.0.1 (the resolver rules make them fail)."""
    urls = []
    for ev in events:
        if ev.get("method") != "Network.requestWillBeSent":
            continue
        url = ev["params"]["request"]["url"]
        host = urllib.parse.urlparse(url).hostname
        if url.startswith(("http:", "https:", "ws:", "wss:")) and host not in ("127.0.0.1", "localhost", "::1"):
            urls.append(url)
    return sorted(set(urls))


class Browser:
    """Headless Chromium driven over DevTools: open a page, screenshot it while it runs, list requests."""

    def __init__(self, chromium: str = CHROMIUM, window: str | None = None) -> None:
        self.debug_port = free_port()
        self.profile = tempfile.mkdtemp(prefix="chromium-profile-")
        flags = [f for f in CHROMIUM_FLAGS if window is None or not f.startswith("--window-size=")]
        if window is not None:
            flags.append(f"--window-size={window}")
        self.proc = subprocess.Popen(
            [chromium, *flags, f"--remote-debugging-port={self.debug_port}",
             f"--user-data-dir={self.profile}", "about:blank"],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            self.cdp = Cdp(_wait_for_page_target(self.debug_port, 30.0))
            self.cdp.call("Page.enable")
            self.cdp.call("Network.enable")
        except Exception:
            self.close()
            raise

    def navigate(self, url: str) -> None:
        self.cdp.call("Page.navigate", url=url)

    def screenshot(self) -> bytes:
        return base64.b64decode(self.cdp.call("Page.captureScreenshot", format="png")["data"])

    def wait_for(self, ready: Callable[[bytes], bool], timeout_s: float, poll_s: float = 3.0) -> tuple[bool, bytes]:
        """Screenshots every poll_s until ready(png) or timeout: (ready, the last screenshot)."""
        deadline = time.monotonic() + timeout_s
        while True:
            time.sleep(poll_s)
            png = self.screenshot()
            if ready(png):
                return True, png
            if time.monotonic() > deadline:
                return False, png

    def outside_requests(self) -> list[str]:
        return outside_urls(self.cdp.events)

    def close(self) -> None:
        cdp = getattr(self, "cdp", None)
        if cdp is not None:
            try:
                cdp.close()
            except Exception:
                pass
        _stop_group(self.proc)
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def screenshot(
    url: str,
    out_png: Path,
    ready: Callable[[bytes], bool],
    timeout_s: float = 60.0,
    poll_s: float = 3.0,
    chromium: str = CHROMIUM,
) -> tuple[bool, float]:
    """Open url, poll screenshots until ready(png) or timeout; write the last one. (ready, seconds)."""
    t0 = time.monotonic()
    with Browser(chromium) as browser:
        browser.navigate(url)
        ok, png = browser.wait_for(ready, timeout_s, poll_s)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    out_png.write_bytes(png)
    return ok, time.monotonic() - t0


def serve_and_shoot(rrd: Path, out_png: Path, timeout_s: float, settle_s: float = 5.0,
                    window: str | None = None) -> dict:
    """Serve a saved recording with `rerun --serve-web` (127.0.0.1, analytics off in a private config),
    open it, wait for the first screenshot that shows the project's layout with its data, then settle_s
    more (the page goes on loading the rest of the recording) and keep that one."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from hil_core.telemetry import rerun_cli

    home = Path(tempfile.mkdtemp(prefix="viewer-shot-"))
    env = dict(os.environ, XDG_CONFIG_HOME=str(home / "config"), XDG_DATA_HOME=str(home / "data"))
    subprocess.run([*rerun_cli(), "analytics", "disable"], env=env, capture_output=True, timeout=30, check=False)
    grpc_port, web_port = free_port(), free_port()
    server = subprocess.Popen([*rerun_cli(), "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                               "--web-viewer-port", str(web_port), str(rrd)], env=env, stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        time.sleep(2.0)
        t0 = time.monotonic()
        with Browser(window=window) as browser:
            browser.navigate(viewer_url(web_port, grpc_port))
            ok, png = browser.wait_for(lambda p: project_layout(p)["ok"], timeout_s, poll_s=5.0)
            time.sleep(settle_s)
            png = browser.screenshot() if ok else png
            outside = browser.outside_requests()
        out_png.parent.mkdir(parents=True, exist_ok=True)
        out_png.write_bytes(png)
        return {"out": str(out_png), "ready": ok, "seconds": round(time.monotonic() - t0, 1),
                "layout": project_layout(png), "outside_requests": outside}
    finally:
        _stop_group(server)
        shutil.rmtree(home, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rrd", type=Path, help="serve this recording and wait for the project's layout "
                                             "(e.g. for docs/viewer.png)")
    ap.add_argument("--web-port", type=int, default=9090)
    ap.add_argument("--grpc-port", type=int, default=9876)
    ap.add_argument("--out", type=Path, default=Path("viewer.png"))
    ap.add_argument("--timeout-s", type=float, default=60.0)
    ap.add_argument("--min-colours", type=int, default=200)
    ap.add_argument("--settle-s", type=float, default=5.0, help="--rrd: seconds to wait after the layout shows")
    ap.add_argument("--window", help="--rrd: browser window W,H (default 1280,800)")
    args = ap.parse_args()
    if not os.path.exists(CHROMIUM):
        raise SystemExit(f"{CHROMIUM} missing: apt-get install -y chromium")
    if args.rrd:
        print(json.dumps(serve_and_shoot(args.rrd, args.out, args.timeout_s, args.settle_s, args.window)))
        return
    ok, took_s = screenshot(
        viewer_url(args.web_port, args.grpc_port), args.out,
        ready=lambda png: png_colour_stats(png)[0] >= args.min_colours, timeout_s=args.timeout_s,
    )
    colours, std = png_colour_stats(args.out.read_bytes())
    print(json.dumps({"out": str(args.out), "ready": ok, "seconds": round(took_s, 1),
                      "colours": colours, "std": round(std, 1)}))


if __name__ == "__main__":
    main()
