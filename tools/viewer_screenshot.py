"""Screenshot the Rerun web viewer in headless Chromium through the DevTools protocol.

Chromium's one-shot --screenshot fires before the viewer's wasm has started, so this drives the
browser instead: open the page, take a screenshot every few seconds until `ready(png)` says the data
shows (or a timeout), and keep the last one. Outside requests are blocked by the resolver rules, so
the page can only talk to 127.0.0.1.

    python tools/viewer_screenshot.py --web-port 9090 --grpc-port 9876 --out shot.png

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
    "--window-size=1600,1000",
]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def viewer_url(web_port: int, grpc_port: int) -> str:
    proxy = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
    return f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(proxy, safe='')}"


class Cdp:
    """Minimal DevTools protocol client: one page target, synchronous calls."""

    def __init__(self, ws_url: str, timeout_s: float = 30.0) -> None:
        import websocket  # websocket-client

        self._ws = websocket.create_connection(ws_url, timeout=timeout_s, suppress_origin=True)
        self._next_id = 0

    def call(self, method: str, **params: object) -> dict:
        self._next_id += 1
        msg_id = self._next_id
        self._ws.send(json.dumps({"id": msg_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self._ws.recv())
            if reply.get("id") == msg_id:  # events (no id) are skipped
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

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


def screenshot(
    url: str,
    out_png: Path,
    ready: Callable[[bytes], bool],
    timeout_s: float = 60.0,
    poll_s: float = 3.0,
    chromium: str = CHROMIUM,
) -> tuple[bool, float]:
    """Open url, poll screenshots until ready(png) or timeout; write the last one. (ready, seconds)."""
    debug_port = free_port()
    profile = tempfile.mkdtemp(prefix="chromium-profile-")
    proc = subprocess.Popen(
        [chromium, *CHROMIUM_FLAGS, f"--remote-debugging-port={debug_port}", f"--user-data-dir={profile}",
         "about:blank"],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    t0 = time.monotonic()
    png = b""
    ok = False
    try:
        cdp = Cdp(_wait_for_page_target(debug_port, 30.0))
        try:
            cdp.call("Page.enable")
            cdp.call("Page.navigate", url=url)
            deadline = t0 + timeout_s
            while True:
                time.sleep(poll_s)
                png = base64.b64decode(cdp.call("Page.captureScreenshot", format="png")["data"])
                ok = ready(png)
                if ok or time.monotonic() > deadline:
                    break
        finally:
            cdp.close()
    finally:
        _stop_group(proc)
        shutil.rmtree(profile, ignore_errors=True)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    out_png.write_bytes(png)
    return ok, time.monotonic() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--web-port", type=int, default=9090)
    ap.add_argument("--grpc-port", type=int, default=9876)
    ap.add_argument("--out", type=Path, default=Path("viewer.png"))
    ap.add_argument("--timeout-s", type=float, default=60.0)
    ap.add_argument("--min-colours", type=int, default=200)
    args = ap.parse_args()
    if not os.path.exists(CHROMIUM):
        raise SystemExit(f"{CHROMIUM} missing: apt-get install -y chromium")
    ok, took_s = screenshot(
        viewer_url(args.web_port, args.grpc_port), args.out,
        ready=lambda png: png_colour_stats(png)[0] >= args.min_colours, timeout_s=args.timeout_s,
    )
    colours, std = png_colour_stats(args.out.read_bytes())
    print(json.dumps({"out": str(args.out), "ready": ok, "seconds": round(took_s, 1),
                      "colours": colours, "std": round(std, 1)}))


if __name__ == "__main__":
    main()
