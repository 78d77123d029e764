"""The live plant's timed loop decodes the controller's heartbeats in its own thread, after each cycle's state is
sent and its answer waited for (Transport.hold_heartbeats / take_heartbeats), and still sees every one of them: the
peer's liveness (last_peer_rx_ns) is fed at the next cycle's drain, and what is held when the loop ends reaches
end_loop's drain. Lockstep (no timer) decodes as before."""

from __future__ import annotations

import pytest

import plant_emulator.daemon as daemon_mod
from hil_core.config_load import load_config
from hil_core.scheduler import Tick
from protocol.loopback import loopback_pair
from protocol.messages import ROLE_CONTROLLER, Heartbeat
from tests.conftest import CONFIGS
from tests.lockstep_pair import NOWHERE

PERIOD_NS = 1_000_000


class Timer:
    """FixedRateTimer's interface on a clock the test moves: tick i at i periods."""

    def __init__(self, period_s, **_kw):
        self.period_ns = int(round(period_s * 1e9))
        self.index = -1

    def start(self):
        pass

    def wait(self, before_spin=None):
        self.index += 1
        return Tick(self.index, self.index * self.period_ns, 0, 0)

    def deadline_ns(self, index):
        return index * self.period_ns


def _plant(monkeypatch, sets, events, cycles=3, fault_at=None):
    """A PlantDaemon whose transport and tick record what the loop calls, in order."""
    monkeypatch.setattr(daemon_mod, "FixedRateTimer", Timer)
    now = [0]
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1", *sets])
    plant = daemon_mod.PlantDaemon(cfg, NOWHERE, clock_ns=lambda: now[0])
    t = loopback_pair()[0]
    plant.use_transport(t)
    real_take = t.take_heartbeats

    def recv(timeout_s=0.0):
        events.append("recv")
        now[0] += int((timeout_s or 0.0) * 1e9) + 1  # the wait runs to its deadline: no answer comes
        return None

    def take():
        events.append("take")
        return real_take()

    monkeypatch.setattr(t, "recv", recv)
    monkeypatch.setattr(t, "hold_heartbeats", lambda on: events.append(f"hold {on}"))
    monkeypatch.setattr(t, "take_heartbeats", take)
    monkeypatch.setattr(t, "idle", lambda: events.append("idle"))

    def tick(k, *a, **kw):
        events.append("tick")
        if fault_at is not None and k == fault_at:
            plant.supervisor.fault = "test trip"
        return k < cycles - 1

    monkeypatch.setattr(plant, "tick", tick)
    monkeypatch.setattr(plant, "end_loop", lambda completed: events.append("end_loop"))
    return plant


def test_the_timed_loop_holds_heartbeats_and_takes_them_after_each_wait(monkeypatch):
    events: list[str] = []
    _plant(monkeypatch, [], events)._loop()
    cycle = ["tick", "recv", "take", "idle"]
    assert events == ["hold True", *cycle, *cycle, "tick", "hold False", "end_loop"]


def test_after_a_trip_the_loop_still_takes_heartbeats_every_cycle(monkeypatch):
    """Tripped (no wait for an answer): the controller's heartbeats are still taken every cycle (its liveness
    decides, at the end of the safe reaction, between a fault and a lost peer)."""
    events: list[str] = []
    _plant(monkeypatch, [], events, cycles=4, fault_at=1)._loop()
    assert events == ["hold True", "tick", "recv", "take", "idle", "tick", "take", "tick", "take", "tick",
                      "hold False", "end_loop"]


@pytest.mark.parametrize("clock", ["controller", "lockstep"])
def test_controller_clock_takes_after_the_tick_and_lockstep_holds_nothing(clock, monkeypatch):
    events: list[str] = []
    _plant(monkeypatch, [f"transport.clock={clock}"], events, cycles=2)._loop()
    if clock == "controller":  # no wait for the answer: taken after the cycle itself
        assert events == ["hold True", "tick", "take", "tick", "hold False", "end_loop"]
    else:  # lockstep: the heartbeats decoded on the receive path as before
        assert "hold True" not in events and "take" not in events and events[-1] == "end_loop"


def test_a_held_heartbeat_feeds_the_peers_liveness_at_the_next_drain():
    """On Zenoh's pull path: a controller heartbeat held during the loop is not seen by the drain until it is taken
    (after a cycle's wait); then the next drain hands it to _on_message, which stamps last_peer_rx_ns with the
    drain's time."""
    import time

    from conftest import free_port

    from protocol.zenoh_transport import ZenohConfig, ZenohTransport

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = load_config(CONFIGS / "case3_1khz_tuned.yaml", ["scenario.passes=1"])
    now = [5 * PERIOD_NS]
    plant = daemon_mod.PlantDaemon(cfg, NOWHERE, clock_ns=lambda: now[0])
    t = ZenohTransport("plant", ZenohConfig(listen_endpoints=[endpoint], rx="pull"))
    c = ZenohTransport("controller", ZenohConfig(connect_endpoints=[endpoint], rx="pull"))
    try:
        assert c.wait_for_peer(5.0) and t.wait_for_peer(5.0)
        plant.use_transport(t)
        t.hold_heartbeats(True)
        c.send(Heartbeat(7, 0, 0, ROLE_CONTROLLER, 1))
        deadline = time.monotonic() + 5.0
        while not t._heartbeat_raw and time.monotonic() < deadline:
            time.sleep(0.005)
        plant.drain()
        assert plant.last_peer_rx_ns == 0  # held: not decoded, not seen
        assert t.take_heartbeats() == 1
        now[0] = 6 * PERIOD_NS
        plant.drain()
        assert plant.last_peer_rx_ns == 6 * PERIOD_NS and t.peer_id == 7
    finally:
        c.close()
        t.close()
