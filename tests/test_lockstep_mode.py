"""transport.clock lockstep in one process (docs/lockstep.md): the one switch and what it turns off, the
plant's wait for its command on a fake clock (its timeout, the reason it gives), and the start line. The
live pair in that mode: tests/test_live.py and the other process-pair tests."""

import pytest
from conftest import CONFIGS

from controller.cycle import controller_monitor
from controller.daemon import ControllerDaemon
from hil_core.config import ConfigError
from hil_core.config_load import load_config
from plant_emulator.daemon import PlantDaemon
from plant_emulator.node import plant_budgets
from protocol.loopback import loopback_pair
from protocol.transport import InboundFilterConfig


def config(*sets):
    return load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", "workpiece.length_mm=16", *sets])


def test_lockstep_turns_every_deadline_off_and_only_that():
    real, paced = config(), config("transport.clock=lockstep")
    assert not real.transport.paced_by_command and paced.transport.paced_by_command
    # the real-rate modes have budgets; lockstep records the same quantities against none
    assert controller_monitor(real).cfg.budgets_us and not controller_monitor(paced).cfg.budgets_us
    slow = dict(state_to_command_us=1e7, state_age_us=1e7, compute_us=1e7)  # 10 s each
    assert controller_monitor(real).cycle(**slow) and not controller_monitor(paced).cycle(**slow)
    assert plant_budgets(real)[1].budgets_us and not plant_budgets(paced)[1].budgets_us
    # the controller's gate: no age limit; the plant is lost after transport.lockstep_timeout_s
    g_real, g_paced = ControllerDaemon(real, "/nonexistent").gate, ControllerDaemon(paced, "/nonexistent").gate
    assert g_real.max_age_ns == 2_000_000 and g_real.peer_lost_ns == int(real.plant.watchdog_s * 1e9)
    assert g_paced.max_age_ns >= 10**17 and g_paced.peer_lost_ns == 10 * 10**9
    assert g_paced.fresh(send_time_ns=0, rx_ns=3600 * 10**9)  # an hour old: still computed on
    # what stays: the security, the filter, the plant's physics settings
    assert paced.security == real.security and paced.transport.inbound == real.transport.inbound


@pytest.mark.parametrize("value", ["0", "-1", "1e6"])
def test_lockstep_timeout_out_of_range_names_the_key(value):
    with pytest.raises(ConfigError) as e:
        config(f"transport.lockstep_timeout_s={value}")
    assert e.value.key == "transport.lockstep_timeout_s"


def test_start_line_says_the_deadlines_are_off(tmp_path):
    assert PlantDaemon(config(), tmp_path).clock_text() == "plant"
    text = PlantDaemon(config("transport.clock=lockstep", "transport.lockstep_timeout_s=30"), tmp_path).clock_text()
    assert text.startswith("lockstep (DEADLINES OFF: paced by command, not real time;")
    assert "transport.lockstep_timeout_s = 30 s" in text


class SilentController:
    """The plant's end of a loopback pair whose controller never answers; each receive that times out
    advances the fake clock by its timeout, as a real wait would."""

    def __init__(self, cfg):
        self.ns = 0
        self.recv_calls = 0
        self.plant_t, self.ctrl_t = loopback_pair(
            plant_filter=InboundFilterConfig(peer_sender_id=cfg.transport.controller_sender_id),
            controller_filter=InboundFilterConfig(peer_sender_id=cfg.transport.plant_sender_id),
            clock=lambda: self.ns * 1e-9)
        recv = self.plant_t.recv

        def waiting_recv(timeout_s=None):
            self.recv_calls += 1
            msg = recv(0.0)
            if msg is None and timeout_s:
                self.ns += int(timeout_s * 1e9)
            return msg

        self.plant_t.recv = waiting_recv

    def __call__(self) -> int:
        return self.ns


def test_the_plant_waits_for_its_command_then_trips_after_the_timeout(tmp_path):
    cfg = config("transport.clock=lockstep", "transport.lockstep_timeout_s=2.5")
    wire = SilentController(cfg)
    d = PlantDaemon(cfg, tmp_path, clock_ns=wire, state_seq_base=0)
    d.use_transport(wire.plant_t)
    d.begin_loop()
    d._await_answer_paced(7)
    # waited in heartbeat-period slices (each one feeding systemd's watchdog) up to the limit, not a cycle
    assert wire.ns == 2_500_000_000 and wire.recv_calls == 25
    assert d.fault == ("watchdog: no valid command answering state 7 for 2.5 s (lockstep: "
                       "transport.lockstep_timeout_s = 2.5 s)")
    assert d.watchdog_trip and d.drive.faulted  # the safe reaction from the next cycle on


def test_a_stop_request_ends_the_wait_at_once(tmp_path):
    cfg = config("transport.clock=lockstep")
    wire = SilentController(cfg)
    d = PlantDaemon(cfg, tmp_path, clock_ns=wire, state_seq_base=0)
    d.use_transport(wire.plant_t)
    d.begin_loop()
    d.stop_requested = "SIGTERM"
    d._await_answer_paced(3)
    assert wire.recv_calls == 0 and d.fault is None  # the next tick's supervision ends the run
