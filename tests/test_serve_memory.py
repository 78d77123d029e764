"""A serving plant (plant.serve) keeps nothing of its finished sessions.

The live daemons run with the cyclic garbage collector frozen and off (rt.gc_freeze), so an object graph
with a reference cycle that a session leaves behind is never freed on its own; a service re-arming for
weeks would keep every session's. hdrhistogram's HdrHistogram and its encoder refer to each other (and
hold a 17,408-word counts array each, ~140 KB): the plant's deadline monitor builds 8 per session. Counted
here, not measured in RSS: the number of those objects alive after N re-arms, with the collector off.
"""

from __future__ import annotations

import gc

import pytest
from conftest import CONFIGS
from lockstep_pair import NOWHERE, run_pair

from hil_core.config_load import load_config
from plant_emulator.daemon import PlantDaemon
from protocol.loopback import loopback_pair
from protocol.transport import InboundFilterConfig

CONFIG = CONFIGS / "case3_1khz_tuned.yaml"


def _alive(type_name: str) -> int:
    return sum(type(o).__name__ == type_name for o in gc.get_objects())


@pytest.mark.parametrize("warm_cycle", [True, False])
def test_rearm_keeps_no_cycle_of_a_finished_session(warm_cycle: bool) -> None:
    cfg = load_config(CONFIG, ["scenario.passes=1", "plant.serve=true", f"plant.warm_cycle={str(warm_cycle).lower()}"])
    t = cfg.transport
    plant_t, _ = loopback_pair(plant_filter=InboundFilterConfig(peer_sender_id=t.controller_sender_id),
                               controller_filter=InboundFilterConfig(peer_sender_id=t.plant_sender_id))
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()  # as rt.gc_freeze leaves a live daemon
    try:
        plant = PlantDaemon(cfg, NOWHERE, state_seq_base=0)
        plant.use_transport(plant_t)
        assert plant.rearm()
        after_one = {name: _alive(name) for name in ("HdrHistogram", "PlantData", "DeadlineMonitor")}
        # the session's plant, and with plant.warm_cycle the warm-up's scratch plant
        assert after_one["HdrHistogram"] > 0 and after_one["PlantData"] == 1 + warm_cycle
        for _ in range(5):
            assert plant.rearm()
        after_six = {name: _alive(name) for name in after_one}
        assert after_six == after_one, (after_one, after_six)
    finally:
        if was_enabled:
            gc.enable()


def test_a_full_session_leaves_nothing_to_collect_after_rearm() -> None:
    """A session that ran (the lockstep pair: 1800 cycles and a controller), then the re-arm: the
    collector, still off, finds nothing unreachable left (the session's cycles are freed by the re-arm)."""
    cfg = load_config(CONFIG, ["scenario.passes=1", "plant.serve=true"])
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    try:
        run = run_pair(cfg)
        assert run.cycles_run == run.plant.n_cycles
        run.plant.session_paired = False  # its outputs are not the point here (NOWHERE)
        histograms = _alive("HdrHistogram")
        assert run.plant.rearm()
        assert _alive("HdrHistogram") <= histograms  # the old monitor freed (a new, emptier one built)
        assert gc.collect() == 0
    finally:
        if was_enabled:
            gc.enable()
