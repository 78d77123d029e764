"""hil_core.node: the lifecycle both daemons share, the stop reason and its exit code."""

import pytest

from hil_core.config_load import load_config
from hil_core.node import RUNNING, ExitCode, Node, Stop, StopKind
from hil_core.timing import DeadlineMonitor
from protocol.loopback import loopback_pair
from protocol.messages import Heartbeat
from tests.conftest import CONFIGS


class Notifier:
    def __init__(self):
        self.said = []

    def ready(self, text=""):
        self.said.append(("READY", text))

    def status(self, text):
        self.said.append(("STATUS", text))

    def stopping(self, text=""):
        self.said.append(("STOPPING", text))

    def watchdog(self):
        self.said.append(("WATCHDOG", ""))


class FakeNode(Node):
    ROLE = "plant"

    def __init__(self, cfg, tmp_path, script):
        super().__init__(cfg, tmp_path, None, Notifier())
        self.mon = DeadlineMonitor(cfg.timing)
        self.script = script
        self.calls = []
        self.peer = None

    def _step(self, name):
        self.calls.append(name)
        action = self.script.get(name)
        if isinstance(action, Exception):
            raise action
        if isinstance(action, Stop):
            self.end(action.kind, action.detail)
            return False
        return True

    def open(self):
        self.transport, self.peer = loopback_pair()
        return self._step("open")

    def started(self):
        self._step("started")

    def handshake(self):
        return self._step("handshake")

    def paired(self):
        self._step("paired")

    def loop(self):
        self._step("loop")

    def finished(self):
        self._step("finished")

    def send_final_heartbeat(self):
        self.calls.append("final heartbeat")
        self.send_heartbeat(3, {"final": True, "status": self.status})

    def write_outputs(self):
        self.calls.append("outputs")

    def summary_line(self):
        return f"stop, status {self.status}"

    def start_head(self):
        return "start fake"


@pytest.fixture
def cfg():
    # the node applies the rt section to its process: here that is the test runner, which must not end up
    # SCHED_FIFO with locked memory and a frozen collector for every test after this file's
    return load_config(CONFIGS / "case3_1khz_tuned.yaml", ["rt.sched_fifo=false", "rt.mlockall=false",
                                                          "rt.gc_freeze=false", "rt.timer_slack_ns=null",
                                                          "rt.cpu_dma_latency_us=null"])


def test_lifecycle_order_and_a_clean_exit(cfg, tmp_path):
    n = FakeNode(cfg, tmp_path, {})
    assert n.run() == 0 and n.status == "ok"
    assert n.calls == ["open", "started", "handshake", "paired", "loop", "finished", "final heartbeat", "outputs"]
    hb = n.peer.recv(0.0)
    assert isinstance(hb, Heartbeat) and hb.extra == {"final": True, "status": "ok"}
    assert n.notifier.said[-1] == ("STOPPING", "plant: ok")


def test_failed_handshake_skips_the_loop_but_writes_outputs(cfg, tmp_path):
    n = FakeNode(cfg, tmp_path, {"handshake": Stop(StopKind.PEER_LOST, "no controller within 10 s")})
    assert n.run() == ExitCode.PEER_LOST == 4
    assert n.status == "peer lost: no controller within 10 s"
    assert "loop" not in n.calls and n.calls[-2:] == ["final heartbeat", "outputs"]


def test_the_first_stop_reason_wins(cfg, tmp_path):
    n = FakeNode(cfg, tmp_path, {})
    n.end(StopKind.FAULT, "hard force limit")
    n.end(StopKind.PEER_LOST, "the plant is stopping")
    assert (n.status, n.exit_code) == ("fault: hard force limit", 3)
    m = FakeNode(cfg, tmp_path, {})
    m.stop_requested = "SIGTERM"
    m.interrupted()
    assert (m.status, m.exit_code) == ("interrupted (SIGTERM)", 130)


def test_outputs_are_written_when_the_loop_raises(cfg, tmp_path):
    n = FakeNode(cfg, tmp_path, {"loop": RuntimeError("bug")})
    with pytest.raises(RuntimeError):
        n.run()
    assert n.calls[-2:] == ["final heartbeat", "outputs"]


def test_no_transport_no_final_heartbeat(cfg, tmp_path):
    n = FakeNode(cfg, tmp_path, {"open": Stop(StopKind.FAULT, "cannot open the zenoh transport")})
    n.open = lambda: n._step("open")  # fails before a transport exists
    assert n.run() == 3
    assert "final heartbeat" not in n.calls and n.calls[-1] == "outputs"


def test_exit_codes_are_defined_once():
    assert [k.exit_code for k in StopKind] == [0, 3, 4, 0, 130]  # ENDED_EARLY: an announced stop, exit 0
    assert RUNNING.status == "ok" and Stop(StopKind.OK).exit_code == 0
