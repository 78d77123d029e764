import os
import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
CONFIGS = ROOT / "configs"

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
