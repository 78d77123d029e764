import os
import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
CONFIGS = ROOT / "configs"

# The process-pair tests: the controller and the plant as two OS processes on a real transport, at real
# rates, on whatever machine this is. Marked `live` here (one explicit list); scripts/test.sh runs them
# in a stage of their own, the only one where a failure is tried once more (a host stall of 100+ ms on a
# shared 2-vCPU VM can still break one). Every other test (the lockstep pair on a fake clock included)
# must pass the first time.
PROCESS_PAIR_MODULES = frozenset({
    "test_can_live", "test_launcher", "test_live", "test_live_faults", "test_live_rerun", "test_plant_serve",
    "test_records_kill", "test_security_live", "test_security_netns", "test_viewer_browser", "test_wire_rejects",
})


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        if item.module is not None and item.module.__name__.rsplit(".", 1)[-1] in PROCESS_PAIR_MODULES:
            item.add_marker(pytest.mark.live)

# security.mode mac is the default: every daemon a test starts directly (not through `grind up`, which
# makes its own key per run) finds this session's key through $GRIND_KEY_PATH (a path, not the key).
if not os.environ.get("GRIND_KEY_PATH"):
    from protocol.security import KEY_PATH_ENV, ephemeral_key_file

    os.environ[KEY_PATH_ENV] = str(ephemeral_key_file())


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
