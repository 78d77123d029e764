import os
import socket
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
CONFIGS = ROOT / "configs"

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
# The live tests that may share the CPUs with one another (marker `live_parallel`: scripts/test.sh runs them
# with a worker a CPU): their pairs run in lockstep and no bound of theirs is under several seconds of wall
# time, so a busier host only makes them slower. Every other live test runs one at a time, alone: those at a
# real rate, and those whose lockstep timeout is 1 s (a starved live peer could reach it). A module's name
# (all its tests) or module::test.
PARALLEL_LIVE_TESTS = frozenset({
    "test_custom_law", "test_launcher", "test_live_rerun", "test_security_live", "test_wire_rejects",
    "test_can_live::test_case3_over_can_in_lockstep_is_the_simulator",
    "test_live::test_live_pair_in_lockstep_is_the_offline_sim",
    "test_live::test_sigterm_controller_plant_reacts_safely", "test_live::test_sigterm_plant_controller_stops",
    "test_live_faults::test_delay_and_jitter_states_in_lockstep",
    "test_live_faults::test_duplicate_and_reorder_commands_in_lockstep",
    "test_live_faults::test_hard_force_limit_stops_at_once",
})


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module is not None else None
        if module in PROCESS_PAIR_MODULES:
            item.add_marker(pytest.mark.live)
            if module in PARALLEL_LIVE_TESTS or f"{module}::{item.originalname}" in PARALLEL_LIVE_TESTS:
                item.add_marker(pytest.mark.live_parallel)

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
