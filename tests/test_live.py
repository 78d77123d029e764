"""The live pair: plant emulator and controller daemon as two OS processes over Zenoh on loopback, 1 kHz.

A shortened case 3 (the 1 kHz-tuned law, a 16 mm part with a 1 mm lump, 1.1 s) is compared with the
offline simulator of the same config. The live loop has the simulator's timing exactly (one cycle of
command delay) except on missed cycles, where the plant holds / substitutes, so the comparison allows
for a few: the force cap within 10 %, the removed depth within 15 %. A broken loop (no delay, a wrong
sign, commands not applied) misses these by far. This VM is a loaded 2-vCPU machine where a whole
process is sometimes stalled for 50-100 ms; the runs that test agreement therefore set the watchdog and
the miss limit to 0.3 s (measured: a SCHED_FIFO 90 thread sleeping 0.5 ms here saw 20 gaps of 5-130 ms
in 8 s while other work ran; the fault tests measure detection in plant cycles, which a stall of the
whole VM does not advance).

Helpers here are shared with test_live_faults.py and test_wire_rejects.py.
"""

from __future__ import annotations

import json
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import CONFIGS, ROOT, free_port

from grind.service import ServiceProcess
from grind.sim import simulate
from hil_core.config_load import load_config

CONFIG = str(CONFIGS / "case3_1khz_tuned.yaml")
SHORT = [
    "scenario.passes=1",
    "workpiece.length_mm=16",
    "workpiece.features=[{kind: lump, center_mm: 8, height_mm: 1.0, width_mm: 6, edge_mm: 1.5}]",
]
GENEROUS = ["plant.watchdog_s=0.3", "timing.consecutive_miss_limit_s=0.3"]

SIM_KEYS = ("fn_nominal_N", "fn_max_N", "fn_feature_median_N", "fn_feature_min_N", "fn_feature_max_N",
            "fn_feature_std_N", "feature_height_mm", "feature_removed_mm", "feature_remaining_mm",
            "kn_active_fraction", "position_error_max_mm", "passes", "control_period_s", "physics_rate_hz",
            "command_delay_cycles", "sim_time_s", "wall_time_s", "realtime_factor", "status", "config",
            "gouge_max_mm", "contact_loss_ms", "fn_overshoot_pct")




class Daemon(ServiceProcess):
    """One live process started like a systemd service (grind.service)."""

    def __init__(self, role: str, out: Path, sets: list[str], config: str = CONFIG):
        self.out = out
        argv = [sys.executable, "-m", "grind.cli", role, config, "--out", str(out)]
        for s in sets:
            argv += ["--set", s]
        super().__init__(role, argv, out.parent / f"{out.name}-{role}.log", out.parent / f"{out.name}-{role}.notify",
                         cwd=ROOT)

    def wait(self, timeout_s: float = 40.0) -> int:
        return super().wait(timeout_s)


class Pair:
    def __init__(self, tmp: Path, common=(), plant=(), controller=(), name="run", config: str = CONFIG):
        self.port = free_port()
        self.out = tmp / name
        sets = [*SHORT, f"transport.zenoh.listen_endpoints=[tcp/127.0.0.1:{self.port}]", *common]
        self.plant = Daemon("plant", self.out, [*sets, *plant], config)
        self.controller = Daemon("controller", self.out, [*sets, *controller], config)
        self.cfg = load_config(config, [*sets, *plant])

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        assert self.plant.wait_notice("READY=1", timeout_s), self.plant.text()
        assert self.controller.wait_notice("READY=1", timeout_s), self.controller.text()

    def wait(self, timeout_s: float = 40.0) -> tuple[int, int]:
        return self.plant.wait(timeout_s), self.controller.wait(timeout_s)

    def metrics(self) -> dict:
        return json.loads((self.out / "metrics.json").read_text())

    def plant_metrics(self) -> dict:
        return json.loads((self.out / "plant_metrics.json").read_text())

    def plant_series(self) -> np.ndarray:
        return np.genfromtxt(self.out / "plant_timeseries.csv", delimiter=",", names=True)

    def close(self) -> None:
        self.plant.close()
        self.controller.close()


def make_pairs(tmp_path):
    """Generator behind the `pairs` fixture (test files that share it: `yield from make_pairs(tmp_path)`)."""
    made: list[Pair] = []

    def make(**kw) -> Pair:
        p = Pair(tmp_path, **kw)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()


@pytest.fixture
def pairs(tmp_path):
    yield from make_pairs(tmp_path)


def assert_arm_safe(pair: Pair) -> np.ndarray:
    """No NaN, the true force under the hard limit, no command applied twice. Returns the plant series."""
    ts = pair.plant_series()
    assert len(ts) > 0
    for c in ("q1", "q2", "qd1", "qd2", "Fn", "tau1", "tau2"):
        assert np.all(np.isfinite(ts[c])), c
    assert ts["Fn_peak"].max() < pair.cfg.hard_force_limit_N
    applied = ts["cmd_state_seq"][ts["cmd_state_seq"] >= 0]
    assert np.all(np.diff(applied) > 0), "a command was applied twice (or out of order)"
    return ts


@pytest.mark.parametrize("config", [CONFIG, str(CONFIGS / "case3_1khz_force_limit.yaml")],
                         ids=["paper_kn_tuned", "force_limit"])
def test_live_pair_matches_offline_sim(pairs, config):
    """Both law families live: the paper's switch (tuned kn) and the force-limiting law of the README's demo."""
    pair = pairs(common=GENEROUS, config=config)
    pair.wait_ready()
    rc_plant, rc_ctrl = pair.wait()
    assert (rc_plant, rc_ctrl) == (0, 0), pair.plant.text() + pair.controller.text()
    for d in (pair.plant, pair.controller):  # sd_notify: READY=1 (checked above), then STOPPING=1
        assert d.wait_notice("STOPPING=1", 2.0), d.notices
    m, pm = pair.metrics(), pair.plant_metrics()
    assert set(SIM_KEYS) <= set(m), set(SIM_KEYS) - set(m)
    assert set(SIM_KEYS) <= set(pm)
    assert m["status"] == "ok" and pm["status"] == "ok"

    t = m["timing"]
    n_cycles = round(pair.cfg.pass_duration_s / pair.cfg.control.period_s)
    assert t["cycles"] >= n_cycles  # one per state answered or missed (plus start-up re-sends)
    lat = t["quantities"]["state_to_command_us"]
    assert lat["count"] > 0.9 * n_cycles
    assert 0 < lat["p50"] <= lat["p99"] <= lat["p999"] <= lat["max"] + 1
    assert {"misses", "max_consecutive_misses", "success_rate"} <= set(t)
    assert m["transport"]["sent"] > 0.9 * n_cycles and m["transport"]["rejects"] == {}
    # the plant stepped exactly the scenario's cycles and applied almost every command
    assert pm["timing"]["cycles"] == n_cycles
    assert pm["commands"]["commands_applied"] > 0.95 * n_cycles
    # kn switch latency, measured on the plant, reaches the controller's metrics
    kn = t["kn_switch"]
    assert kn is not None and kn["events"] >= 1 and kn["unanswered"] == 0
    if pair.cfg.control.law == "paper":  # the switch answers the crossing sample, at least a cycle later
        assert kn["max_cycles"] >= 1
    else:  # force_limit bounds the reference before the force gets there: in charge when it crosses
        assert kn["max_cycles"] <= 1
    assert kn == pm["timing"]["kn_switch"]

    sim = simulate(pair.cfg).metrics
    # 2026-12-16, pulled receive path, 5 runs on the 2-vCPU VM: every figure within 0.03 % of the simulator's,
    # kn_active_fraction within 0.004, 1091-1099 of 1100 commands applied; the bounds leave room for a loaded
    # CI machine (a few % of cycles held), not for a broken drive or law
    for got in (m, pm):  # the controller's estimate and the plant's truth
        assert got["fn_max_N"] == pytest.approx(sim["fn_max_N"], rel=0.02)
        assert got["fn_feature_median_N"] == pytest.approx(sim["fn_feature_median_N"], rel=0.01)
        assert got["feature_removed_mm"] == pytest.approx(sim["feature_removed_mm"], rel=0.02)
        assert got["kn_active_fraction"] == pytest.approx(sim["kn_active_fraction"], abs=0.02)
    # issue 12's metrics, the plant's truth against the simulator's
    assert pm["gouge_max_mm"] == pytest.approx(sim["gouge_max_mm"], abs=0.005)
    assert pm["fn_overshoot_pct"] == pytest.approx(sim["fn_overshoot_pct"], abs=2.0)
    assert pm["contact_loss_ms"] == pytest.approx(sim["contact_loss_ms"], abs=2.0)
    # the cap holds: the force in the middle of the lump sits at F_nmax, not at the uncapped ~300 N
    assert pm["fn_feature_median_N"] == pytest.approx(pair.cfg.control.F_nmax_N, rel=0.1)
    ts = assert_arm_safe(pair)
    assert len(ts) == n_cycles
    for name in ("timeseries.csv", "plant_profile.csv"):
        assert (pair.out / name).stat().st_size > 0


def test_controller_clock_mode_with_telemetry(pairs, tmp_path):
    rrd = tmp_path / "tel_{process}.rrd"
    pair = pairs(common=[*GENEROUS, "transport.clock=controller", "telemetry.sink=save", f"telemetry.path={rrd}"])
    pair.wait_ready()
    assert pair.wait() == (0, 0), pair.plant.text() + pair.controller.text()
    m, pm = pair.metrics(), pair.plant_metrics()
    from hil_core.telemetry import read_rrd_entities, read_rrd_scalars

    assert {"plant/force/Fn", "plant/tool/x", "plant/arm/links", "plant/surface/after"} <= read_rrd_entities(
        tmp_path / "tel_plant.rrd")
    ctl = read_rrd_scalars(tmp_path / "tel_controller.rrd")
    for e in ("controller/force/Fn_measured", "controller/force/F_nmax", "controller/kn", "controller/tau_hat/0",
              "controller/error/normal_mm", "controller/timing/state_age_us"):
        assert len(ctl[e][0]) > 500, e
    assert m["clock"] == "controller"
    q = m["timing"]["quantities"]
    assert q["lateness_us"]["count"] > 500 and q["state_age_us"]["count"] > 500
    # the state used is at most about one period + transit old, and recorded every cycle
    assert q["state_age_us"]["p50"] < 2000
    sim = simulate(pair.cfg).metrics
    assert pm["fn_max_N"] == pytest.approx(sim["fn_max_N"], rel=0.10)
    assert pm["feature_removed_mm"] == pytest.approx(sim["feature_removed_mm"], rel=0.15)
    assert_arm_safe(pair)


def test_sigterm_controller_plant_reacts_safely(pairs):
    pair = pairs(common=[*GENEROUS, "scenario.passes=2"])
    pair.wait_ready()
    time.sleep(0.5)
    t0 = time.monotonic()
    pair.controller.proc.send_signal(signal.SIGTERM)
    rc_ctrl = pair.controller.wait(10)
    stopped_s = time.monotonic() - t0
    assert rc_ctrl == 130, pair.controller.text()
    assert stopped_s < 1.0, f"controller took {stopped_s:.2f} s to stop"
    rc_plant = pair.plant.wait(10)
    assert rc_plant == 4, pair.plant.text()
    m, pm = pair.metrics(), pair.plant_metrics()
    assert m["status"] == "interrupted (SIGTERM)"
    assert "controller stopped before the end" in pm["status"]
    ts = assert_arm_safe(pair)
    faulted = (ts["flags"].astype(int) & 1) != 0
    assert faulted.any() and faulted[-1]
    # the safe reaction retracted the tool: out of contact at the end, and the data up to the fault is kept
    assert ts["Fn"][-1] < 1.0
    assert ts["t"][np.argmax(faulted)] > 0.3
    assert (pair.out / "flight_recorder_plant.csv").exists()
    assert "trip at" in pair.plant.text()


def test_sigterm_plant_controller_stops(pairs):
    pair = pairs(common=[*GENEROUS, "scenario.passes=2"])
    pair.wait_ready()
    time.sleep(0.5)
    t0 = time.monotonic()
    pair.plant.proc.send_signal(signal.SIGTERM)
    rc_plant = pair.plant.wait(10)
    assert time.monotonic() - t0 < 1.0
    rc_ctrl = pair.controller.wait(10)
    assert (rc_plant, rc_ctrl) == (130, 4), pair.plant.text() + pair.controller.text()
    m, pm = pair.metrics(), pair.plant_metrics()
    assert pm["status"] == "interrupted (SIGTERM)"
    assert m["status"].startswith("peer lost")
    assert m["timing"]["cycles"] > 100  # the data up to the stop is in the output
    assert (pair.out / "flight_recorder_controller.csv").exists()
