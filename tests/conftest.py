import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
CONFIGS = ROOT / "configs"
# the industrial configuration's hand-over bleed (with its restore and back-off bound) off: for the tests that measure
# another key as it was measured before the bleed shipped (docs/robust_control.md, "The touch-off's excess kept aside
# for the feature")
NO_HANDOVER_BLEED = ["control.registration.handover_integral_bleed_per_s=null",
                     "control.registration.drift_backoff_max_mm_s=null"]

# The process-pair tests: the controller and the plant as two OS processes on a real transport, on
# whatever machine this is. Marked `live` here (one explicit list); scripts/test.sh runs them in a stage of
# their own. Their functional checks run in lockstep (transport.clock=lockstep, docs/lockstep.md: paced by
# command, no deadline), the few at a real rate assert what the logic guarantees (every miss counted), so
# like every other test they must pass the first time, however busy the host. (The browser tests,
# tests/test_viewer_browser.py, marker `browser`, run pairs too but judge Chromium's software renderer,
# which a busy host starves: scripts/test.sh gives them a stage of their own with one rerun.)
PROCESS_PAIR_MODULES = frozenset({
    "test_can_live", "test_custom_law", "test_launcher", "test_live", "test_live_faults", "test_live_rerun",
    "test_plant_serve", "test_records_kill", "test_security_live", "test_security_netns", "test_wire_rejects",
})


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in PROCESS_PAIR_MODULES:
            item.add_marker(pytest.mark.live)

def pytest_runtest_teardown(item, nextitem):
    """No test may leave the test runner real-time (SCHED_FIFO, as a daemon's rt section makes its own
    process) or with the garbage collector off: every later test would run that way."""
    import gc

    policy = os.sched_getscheduler(0)
    assert policy == os.SCHED_OTHER, f"{item.nodeid} left the test runner at scheduling policy {policy}"
    assert gc.isenabled(), f"{item.nodeid} left the garbage collector disabled"


# security.mode mac is the default: every daemon a test starts directly (not through `grind up`, which
# makes its own key per run) finds this session's key through $GRIND_KEY_PATH (a path, not the key).
if not os.environ.get("GRIND_KEY_PATH"):
    from protocol.security import KEY_PATH_ENV, ephemeral_key_file

    os.environ[KEY_PATH_ENV] = str(ephemeral_key_file())


def sim_refusal_err(config, overrides, capsys) -> str:
    """`grind sim CONFIG --set O ...` must refuse the overrides with exit 2: its stderr (the caller checks that it
    names the key in one line)."""
    from grind.cli import main

    args = ["sim", str(config)]
    for o in overrides:
        args += ["--set", o]
    assert main(args) == 2
    return capsys.readouterr().err


@pytest.fixture
def closing():
    """closing(t): t.close() after the test, the last opened first (transports a test opens, on any exit)."""
    opened = []
    yield opened.append
    for t in reversed(opened):
        t.close()


def sim_metrics(config_name: str, *overrides: str) -> dict:
    """The metrics of `grind sim configs/CONFIG_NAME --set OVERRIDE ...`, run in this process; it must end ok."""
    from grind.sim import simulate
    from hil_core.config_load import load_config

    res = simulate(load_config(str(CONFIGS / config_name), list(overrides)))
    assert res.metrics["status"] == "ok"
    return res.metrics


def run_without_numba(code: str, kernel_cache: Path) -> subprocess.CompletedProcess:
    """`code` in a fresh interpreter in which numba cannot be imported, the kernel cache in `kernel_cache` (an
    empty one: no module built ahead of time either); it must exit 0. Its stdout and stderr for the caller."""
    r = subprocess.run([sys.executable, "-c", "import sys; sys.modules['numba'] = None\n" + code],
                       capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, GRIND_KERNEL_CACHE=str(kernel_cache)))
    assert r.returncode == 0, r.stderr
    return r


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")
