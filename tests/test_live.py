"""The live pair: plant emulator and controller daemon as two OS processes over Zenoh on loopback, 1 kHz.

A shortened case 3 (the 1 kHz-tuned law, a 16 mm part with a 1 mm lump, 1.1 s). The functional checks run
in lockstep (transport.clock=lockstep, docs/lockstep.md): the real processes and the real transport, the
plant stepping when the command answering its last state is in, no deadline anywhere. There the live pair is
the offline simulator exactly (every metric to 1e-9, the plant's force series to the CSV's 9 digits) and the
controller's metrics are the in-process lockstep pair's (tests/lockstep_pair.py), however loaded the host.

The tests at a real rate (plant clock, controller clock) assert what the logic guarantees whatever the host
delivers: every cycle's torque accounted for (applied, held, substituted, safe reaction), every miss counted
on both sides and in the summary line, and a clean end or a safe stop with its reason. This VM is a loaded
2-vCPU machine where a whole process is sometimes stalled for 50-100 ms; those runs set the watchdog and the
miss limit to 0.3 s (GENEROUS) so that a stall rarely trips them.

Helpers here are shared with test_live_faults.py, test_wire_rejects.py and the other live tests.
"""

from __future__ import annotations

import contextlib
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
LOCKSTEP = ["transport.clock=lockstep"]
CONTROLLER_VIEW = ("calibration",)  # the controller's own records (its tare, its registration): in metrics.json
NOT_PHYSICS = ("wall_time_s", "realtime_factor", "plant_kernel", "law_kernel")  # the host's figures, not the run's
# grind sim records two figures from the law's side: Fn_measured is the law's (tared, filtered) force and
# error_normal_m the law's error from its own path (its kinematic model, its encoders). The plant records
# the sensor's raw output and the true tool's error from the nominal path. On the ideal plant the two
# views are the same numbers; on a non-ideal one (bias, calibration error, elastic joints) they are not,
# and these keys of grind sim's metrics are then the controller's metrics.json, not plant_metrics.json.
LAW_VIEW = ("position_error_max_mm", "fn_measured_off_contact_N")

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

    def wait_running(self, timeout_s: float = 60.0) -> None:
        """Until the plant's loop runs (its STATUS= "plant running"): the pair is past its priming."""
        deadline = time.monotonic() + timeout_s
        while not any(n.startswith("STATUS=plant running") for n in self.plant.notices):
            assert time.monotonic() < deadline and self.plant.proc.poll() is None, self.plant.text()
            self.plant.poll_notify()
            time.sleep(0.01)

    def pause_controller(self) -> None:
        self.controller.proc.send_signal(signal.SIGSTOP)

    def resume_controller(self) -> None:
        self.controller.proc.send_signal(signal.SIGCONT)

    @contextlib.contextmanager
    def controller_paused(self):
        """Lockstep: the controller stopped (SIGSTOP, as a debugger's breakpoint) while the body runs; the
        plant waits for its command meanwhile (up to transport.lockstep_timeout_s), so whatever the body
        sends arrives mid-run however long it takes on this host."""
        self.pause_controller()
        try:
            yield
        finally:
            self.resume_controller()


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


def assert_is_the_simulator(pm: dict, cfg, ts: np.ndarray | None = None, rel: float = 1e-9,
                            m: dict | None = None) -> None:
    """The plant's metrics are `grind sim`'s of the same config: every key but the host's figures (wall
    time, realtime factor, the kernel grind sim used) and the config, numbers to `rel` (1e-9: the same
    floats, up to the JSON's 6 decimals), the per-pass list the same way; and the plant's force series is
    the simulator's to the CSV's 9 significant digits (ts: plant_timeseries.csv). With the controller's
    metrics `m`, the LAW_VIEW keys (top level and per pass) are checked against them instead."""
    sim = simulate(cfg)
    if m is not None:
        # the law's error is the controller's own figure exactly; its reading in the air after the part is
        # the controller's median over the samples its estimate of s puts there (grind sim selects them by
        # the true s): the same signal, a window a cycle or two apart
        for got, want in [(m, sim.metrics), *zip(m["passes"], sim.metrics["passes"], strict=True)]:
            assert got["position_error_max_mm"] == pytest.approx(want["position_error_max_mm"], rel=rel, abs=rel)
            if "fn_measured_off_contact_N" in want:
                assert got["fn_measured_off_contact_N"] == pytest.approx(want["fn_measured_off_contact_N"],
                                                                         abs=0.02)
        law = {k: sim.metrics[k] for k in LAW_VIEW if k in sim.metrics}
        pm = {**pm, **law, "passes": [{**p, **{k: sp[k] for k in LAW_VIEW if k in sp}}
                                      for p, sp in zip(pm["passes"], sim.metrics["passes"], strict=True)]}

    def same(got, want, key):
        if isinstance(want, dict):
            for k in want:
                same(got[k], want[k], f"{key}.{k}")
        elif isinstance(want, list):
            assert len(got) == len(want), key
            for i, (g, w) in enumerate(zip(got, want, strict=True)):
                same(g, w, f"{key}[{i}]")
        elif isinstance(want, float):
            assert got == pytest.approx(want, rel=rel, abs=rel), (key, got, want)
        else:
            assert got == want, (key, got, want)

    for key, want in sim.metrics.items():
        if key in NOT_PHYSICS or key in CONTROLLER_VIEW or key == "config":
            continue
        same(pm[key], want, key)
    if ts is not None:
        np.testing.assert_allclose(ts["Fn"], sim.rec["Fn"], rtol=1e-8, atol=1e-9)


def assert_every_cycle_accounted(pm: dict) -> None:
    """Real rate: each plant cycle's torque is one of applied / held / substituted / safe reaction / the
    start-up hold (plant clock: the first `command_delay_cycles`), and every cycle without its command is a
    counted miss (a miss in the last `delay` cycles drives no cycle: the run ended first)."""
    c, delay = pm["commands"], pm["command_delay_cycles"]
    n = pm["timing"]["cycles"]
    used = c["commands_applied"] + c["held_last"] + c["substitute_hold"] + c["safe_reaction"]
    assert used + (0 if pm["clock"] == "controller" else delay) == n, (c, n)
    if pm["clock"] == "controller":
        return  # a tick's miss and a held cycle need not be the same cycle there (two clocks)
    held = c["held_last"] + c["substitute_hold"]
    misses = pm["timing"]["marked_misses"]
    assert held <= misses <= held + delay + c["safe_reaction"], (c, pm["timing"])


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


@pytest.mark.parametrize("config", [CONFIG, str(CONFIGS / "case3_1khz_force_limit.yaml"),
                                    str(CONFIGS / "case3_1khz_force_limit_industrial.yaml")],
                         ids=["paper_kn_tuned", "force_limit", "force_limit_industrial"])
def test_live_pair_in_lockstep_is_the_offline_sim(pairs, config):
    """Both law families live, in lockstep: the paper's switch (tuned kn) and the force-limiting law of the
    README's demo. Every metric is the simulator's, every command is applied, no cycle is missed."""
    pair = pairs(common=LOCKSTEP, config=config)
    pair.wait_ready()
    rc_plant, rc_ctrl = pair.wait()
    assert (rc_plant, rc_ctrl) == (0, 0), pair.plant.text() + pair.controller.text()
    for d in (pair.plant, pair.controller):  # sd_notify: READY=1 (checked above), then STOPPING=1
        assert d.wait_notice("STOPPING=1", 2.0), d.notices
        # the start line says so (the session handshake, on the transport's threads, may log before it)
        start = next(line for line in d.text().splitlines() if ", clock " in line)
        assert "clock lockstep (DEADLINES OFF" in start
    m, pm = pair.metrics(), pair.plant_metrics()
    assert set(SIM_KEYS) <= set(m), set(SIM_KEYS) - set(m)
    assert set(SIM_KEYS) <= set(pm)
    assert m["status"] == "ok" and pm["status"] == "ok"
    assert m["clock"] == pm["clock"] == "lockstep"

    n_cycles = round(pair.cfg.pass_duration_s / pair.cfg.control.period_s)
    t = m["timing"]
    assert t["misses"] == 0 and pm["timing"]["misses"] == 0
    # one state answered per cycle (sample 0 is cycle 0's), plus CMD_FINAL for the DONE state
    assert t["cycles"] == n_cycles and m["commands"]["commands_sent"] == n_cycles + 1
    lat = t["quantities"]["state_to_command_us"]  # still measured, never a miss
    assert lat["count"] == n_cycles and 0 < lat["p50"] <= lat["p99"] <= lat["max"] + 1
    assert m["transport"]["rejects"] == {} and pm["transport"]["rejects"] == {}
    delay = pair.cfg.plant.command_delay_cycles
    assert pm["timing"]["cycles"] == n_cycles
    c = pm["commands"]
    assert c["commands_applied"] == n_cycles - delay
    assert c["held_last"] == c["substitute_hold"] == c["late_commands"] == c["safe_reaction"] == 0
    # kn switch latency, measured on the plant, reaches the controller's metrics
    kn = t["kn_switch"]
    ideal = "industrial" not in config
    # on the industrial configuration the cap's margins and J^T F sent at 98 % (control.torque_scale) hold the
    # true force under F_nmax (145 N offline): no crossing to time there
    assert kn is not None and (kn["events"] >= 1 or not ideal)
    # the true force's crossings, each answered by kn; on the industrial plant the law sees the sensor's
    # delayed, tared force, and a crossing by less than the sensor chain's error may go unseen by it
    assert kn["unanswered"] == 0 or not ideal
    if kn["events"] and pair.cfg.control.law == "paper":  # the switch answers the crossing sample, a cycle later
        assert kn["max_cycles"] >= 1
    elif kn["events"]:  # force_limit bounds the reference before the force gets there: in charge when it crosses
        assert kn["max_cycles"] <= 1
    assert kn == pm["timing"]["kn_switch"]

    ts = assert_arm_safe(pair)
    assert len(ts) == n_cycles
    assert_is_the_simulator(pm, pair.cfg, ts, m=m)
    # the controller's estimate: the same as the in-process lockstep pair's (its daemon's own code)
    from lockstep_pair import run_pair

    ref = run_pair(pair.cfg).controller.rec.run_metrics()
    for key, want in ref.items():
        assert m[key] == (pytest.approx(want, rel=1e-9, abs=1e-9) if isinstance(want, float) else want), key
    # the cap holds: the force in the middle of the lump sits at F_nmax, not at the uncapped ~300 N; on the industrial
    # configuration J^T F sent at 98 % (control.torque_scale) leaves the cap a spring's sag under it: 125 N, within
    # 10 % of F_nmax with J^T F whole
    sag = 0.1 if ideal else 0.2
    assert pm["fn_feature_median_N"] == pytest.approx(pair.cfg.control.F_nmax_N, rel=sag)
    for name in ("timeseries.csv", "plant_profile.csv"):
        assert (pair.out / name).stat().st_size > 0


def test_live_pair_at_the_plant_clock_counts_every_miss(pairs):
    """Real rate (plant clock, 1 kHz): whatever the host delivers, every cycle's torque is accounted for,
    every miss is counted on both sides and in the summary lines, and the run ends cleanly or in a safe
    stop that says why (a stall of 0.3 s: GENEROUS)."""
    pair = pairs(common=GENEROUS)
    rc = pair.wait()
    m, pm = pair.metrics(), pair.plant_metrics()
    assert m["clock"] == pm["clock"] == "plant"
    assert "DEADLINES OFF" not in pair.plant.text()
    if rc != (0, 0):  # a host stall past the limits: a safe stop with its reason, never a crash
        assert rc[0] in (3, 4) and rc[1] in (3, 4), pair.plant.text() + pair.controller.text()
        assert "misses" in pm["status"] + m["status"] or "watchdog" in pm["status"] + m["status"], (
            pm["status"], m["status"])
    assert_every_cycle_accounted(pm)
    for d, mon in ((pair.plant, pm["timing"]), (pair.controller, m["timing"])):
        assert f"{mon['misses']} misses (max run {mon['max_consecutive_misses']})" in d.text()
        assert mon["misses"] <= mon["cycles"] and 0.0 <= mon["success_rate"] <= 1.0
    # every state the controller did not answer is a miss there; every answer in time drove a cycle
    assert m["timing"]["misses"] >= m["commands"]["skipped_states"] + m["commands"]["stale_states"]
    assert pm["commands"]["commands_applied"] <= m["commands"]["commands_sent"]
    # the plant's timed loop decoded the controller's heartbeats in its own thread (Transport.hold_heartbeats):
    # those of the loop's span; the ones before it (handshake, priming) on Zenoh's thread. The controller holds none.
    pz, cz = pm["transport"]["zenoh"], m["transport"]["zenoh"]
    assert 1 <= pz["heartbeats_taken_in_loop"] < pz["heartbeat_samples"], pz
    assert cz["heartbeats_taken_in_loop"] == 0 and cz["heartbeat_samples"] >= 1, cz
    assert_arm_safe(pair)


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
    # a tick is a cycle: each one recorded its lateness; a state age for each tick that computed
    assert q["lateness_us"]["count"] == m["timing"]["cycles"] and q["state_age_us"]["count"] > 500
    assert_every_cycle_accounted(pm)
    assert_arm_safe(pair)


def test_sigterm_controller_plant_reacts_safely(pairs):
    pair = pairs(common=[*LOCKSTEP, "scenario.passes=20"])
    pair.wait_ready()
    time.sleep(0.5)
    t0 = time.monotonic()
    pair.controller.proc.send_signal(signal.SIGTERM)
    rc_ctrl = pair.controller.wait(10)
    stopped_s = time.monotonic() - t0
    assert rc_ctrl == 130, pair.controller.text()
    # its retract (safety.retract_time_s of plant time) then CMD_FINAL: paced by the pair, not the clock
    assert stopped_s < 10.0, f"controller took {stopped_s:.2f} s to stop"
    rc_plant = pair.plant.wait(10)
    assert rc_plant == 0, pair.plant.text()  # an announced stop (CMD_FINAL): the plant ends cleanly
    m, pm = pair.metrics(), pair.plant_metrics()
    assert m["status"] == "interrupted (SIGTERM)"
    assert pm["status"].startswith("ended early: controller stopped before the end"), pm["status"]
    ts = assert_arm_safe(pair)
    faulted = (ts["flags"].astype(int) & 1) != 0
    assert faulted.any() and faulted[-1]
    # the safe reaction retracted the tool: out of contact at the end, and the data up to the fault is kept
    assert ts["Fn"][-1] < 1.0
    assert ts["t"][np.argmax(faulted)] > 0.05
    assert (pair.out / "flight_recorder_plant.csv").exists()
    assert "trip at" in pair.plant.text()


def test_sigterm_plant_controller_stops(pairs):
    pair = pairs(common=[*LOCKSTEP, "scenario.passes=20"])
    pair.wait_ready()
    time.sleep(0.5)
    t0 = time.monotonic()
    pair.plant.proc.send_signal(signal.SIGTERM)
    rc_plant = pair.plant.wait(10)
    assert time.monotonic() - t0 < 5.0
    rc_ctrl = pair.controller.wait(10)
    assert (rc_plant, rc_ctrl) == (130, 4), pair.plant.text() + pair.controller.text()
    m, pm = pair.metrics(), pair.plant_metrics()
    assert pm["status"] == "interrupted (SIGTERM)"
    assert m["status"].startswith("peer lost")
    assert m["timing"]["cycles"] > 100  # the data up to the stop is in the output
    assert (pair.out / "flight_recorder_controller.csv").exists()
