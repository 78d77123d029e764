"""The live pair over CAN frames at 500 Hz (python-can udp_multicast in a private network namespace, the MAC
on), against the same pair over Zenoh and against the offline simulator (see CAN_RATE for why 500 Hz).

Each leg is one `grind up` (both daemons as two processes) inside tools/netns_run.sh: a namespace whose
only interface is loopback, so the multicast frames never leave it and Zenoh's default port 7447 is
private to the leg. Scenario: test_live's shortened case 3 (1.1 s, 550 cycles at 500 Hz).

The three legs run in lockstep (docs/lockstep.md): every command applied, no miss, however loaded the host,
and each leg is the simulator exactly (every metric to 1e-9). The CAN legs carry the DBC's scaled integers,
which `grind sim` of a CAN config passes its state and command through (grind.sim.CanWire): without that
the CAN physics departs from the float64 simulation by up to 2e-3 relative (position_error_max_mm).

Both transports duplicate 3 % of what each side sends (transport.faults.duplicate_pct): over CAN the
receiver's codec rejects the repeated counter ("counter"), over Zenoh the InboundFilter the repeated seq
("seq"); either way a duplicate is counted in the metrics' transport section and never applied.

The fuzz test runs at the real rate (an intruder flooding the bus is also a load test): every fuzzed frame a
node reads is rejected and counted, and every one it did not read is in its socket's kernel drop count
(transport.can.socket_drops: the receive buffer overran while its rx thread did not run).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from test_live import CONFIG, GENEROUS, LOCKSTEP, SHORT, assert_every_cycle_accounted, assert_is_the_simulator

from grind.sim import simulate
from hil_core.config_load import load_config

NETNS = ROOT / "tools" / "netns_run.sh"
DUPLICATE_PCT = 3.0


def _netns_ok() -> bool:
    try:
        return subprocess.run([str(NETNS), "true"], capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not _netns_ok(), reason="cannot create a network namespace here (unshare --net needs "
                       "root or unprivileged user namespaces): udp_multicast runs only inside one"),
]

# Every leg runs at 500 Hz: through python-can's udp_multicast the plant's cycle (physics + frames out) took
# 300-600 us and the round trip ~800 us p50 / 1.2 ms p99 here (2026-12-15, quiet VM), so at 1 kHz 20-30 % of the
# answers came after their cycle, before and after this session's changes alike (measured A/B at bbac372); the
# Zenoh leg in its namespace lost 47 % once in CI at 1 kHz. The 1 kHz pair is test_live's.
CAN_RATE = ["control.period_s=0.002"]
CAN_FD = ["transport.kind=can", "transport.can.interface=udp_multicast", "transport.can.layout=fd", *CAN_RATE]
# classic + MAC needs 95 % of a 1 Mbit/s bus at 1 kHz (`grind can-budget`): refused; at 500 Hz it needs 48 %.
# The classic leg runs at 500 Hz with the MAC on (at 1 kHz without it, its 3-frame states and 2-frame commands
# through python-can's udp_multicast made most answers late on this VM, quiet or not: 413 of 1100 applied), and
# is compared with the simulator at its own rate, not with the 1 kHz Zenoh leg.
CAN_CLASSIC = ["transport.kind=can", "transport.can.interface=udp_multicast", "transport.can.layout=classic",
               *CAN_RATE]


def run_leg(out, sets: list[str], timeout_s: float = 90.0) -> tuple[dict, dict, str]:
    """One `grind up` inside its own network namespace; (controller metrics, plant metrics, its output)."""
    argv = [str(NETNS), sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(out), "--rerun", "off"]
    for s in [*SHORT, *LOCKSTEP, f"transport.faults.duplicate_pct={DUPLICATE_PCT}", *sets]:
        argv += ["--set", s]
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
                       env=dict(os.environ, RERUN_ANALYTICS="0"))
    logs = p.stdout + p.stderr + "".join((out / f"{r}.log").read_text() for r in ("plant", "controller")
                                        if (out / f"{r}.log").exists())
    assert p.returncode == 0, logs
    return (json.loads((out / "metrics.json").read_text()), json.loads((out / "plant_metrics.json").read_text()),
            logs)


SIM_FIGURES = ("fn_nominal_N", "fn_max_N", "fn_feature_median_N", "fn_feature_std_N", "feature_removed_mm",
               "feature_remaining_mm", "kn_active_fraction", "position_error_max_mm", "gouge_max_mm")


def assert_duplicates_rejected(m: dict, peer: dict, reason: str, frames: tuple[int, int] = (1, 1)) -> None:
    """Every duplicate the peer injected and this side read is rejected under `reason`, nothing else.
    CAN counts rejections per frame: `frames` is the (fewest, most) frames of a message this side receives."""
    dup = peer["transport"]["faults"]["duplicated"]
    rejects = m["transport"]["rejects"]
    assert dup > 0
    assert set(rejects) <= {reason}, rejects
    # a repeated seq-0 heartbeat is a restart announcement and is accepted; what the peer duplicated
    # after this side stopped reading is never seen: allow for both
    assert frames[0] * (dup - 3) <= rejects.get(reason, 0) <= frames[1] * dup, (rejects, dup)


def test_case3_over_can_in_lockstep_is_the_simulator(tmp_path):
    legs = {"zenoh": CAN_RATE, "can-fd": CAN_FD, "can-classic": CAN_CLASSIC}
    res = {name: run_leg(tmp_path / name, sets) for name, sets in legs.items()}

    for name, (m, pm, _logs) in res.items():
        cfg = load_config(CONFIG, [*SHORT, *LOCKSTEP, *legs[name]])
        n_cycles = round(cfg.pass_duration_s / cfg.control.period_s)
        assert m["status"] == "ok" and pm["status"] == "ok", (name, m["status"], pm["status"])
        assert m["clock"] == pm["clock"] == "lockstep", name
        assert pm["timing"]["cycles"] == n_cycles, name
        # paced by command: every answer drives its cycle, nothing is missed on either side
        assert pm["commands"]["commands_applied"] == n_cycles - cfg.plant.command_delay_cycles, (name, pm["commands"])
        assert pm["timing"]["misses"] == 0 and m["timing"]["misses"] == 0, name
        # the deadline monitor's figures are still measured, both sides
        lat = m["timing"]["quantities"]["state_to_command_us"]
        assert lat["count"] == n_cycles and 0 < lat["p50"] <= lat["p99"] <= lat["max"] + 1, name
        rtt = pm["timing"]["quantities"]["rtt_us"]
        assert rtt["count"] >= n_cycles - 1 and 0 < rtt["p50"] <= rtt["p99"], name
        assert pm["timing"]["kn_switch"]["events"] >= 1, name
        assert_is_the_simulator(pm, cfg)
        # the cap holds (uncapped, the lump force is ~300 N)
        assert pm["fn_feature_median_N"] == pytest.approx(cfg.control.F_nmax_N, rel=0.1), name
        reason = "seq" if name == "zenoh" else "counter"
        # classic: 2 frames per command / heartbeat, 3 per state, each + 1 authenticator frame (the MAC is on)
        classic = name == "can-classic"
        assert_duplicates_rejected(pm, m, reason, (3, 3) if classic else (1, 1))
        assert_duplicates_rejected(m, pm, reason, (3, 4) if classic else (1, 1))
        # a duplicate is never applied: the commands the plant applied have strictly increasing state_seq
        ts = np.genfromtxt(tmp_path / name / "plant_timeseries.csv", delimiter=",", names=True)
        applied = ts["cmd_state_seq"][ts["cmd_state_seq"] >= 0]
        assert len(applied) == pm["commands"]["commands_applied"] and np.all(np.diff(applied) > 0), name
        assert ts["Fn_peak"].max() < cfg.hard_force_limit_N, name
    # the wire is what makes the difference: over CAN, not the float64 simulation (and the two CAN layouts,
    # which scale the same signals alike, are the same run)
    zenoh_sim = simulate(load_config(CONFIG, [*SHORT, *LOCKSTEP, *CAN_RATE])).metrics
    fd, classic = res["can-fd"][1], res["can-classic"][1]
    assert fd["position_error_max_mm"] != pytest.approx(zenoh_sim["position_error_max_mm"], rel=1e-6)
    for key in SIM_FIGURES:
        assert fd[key] == pytest.approx(classic[key], rel=1e-9, abs=1e-9), (key, fd[key], classic[key])
        assert fd[key] == pytest.approx(zenoh_sim[key], rel=5e-3, abs=1e-6), (key, fd[key], zenoh_sim[key])

    for name, layout in (("can-fd", "fd"), ("can-classic", "classic")):
        m, pm, logs = res[name]
        assert m["transport"]["kind"] == "can" and "udp_multicast" in logs, name
        for side in (m, pm):
            c = side["transport"]["can"]
            assert c["layout"] == layout and c["interface"] == "udp_multicast"
            assert c["frames_received"] > pm["timing"]["cycles"]
            # udp_multicast loops every frame back to its sender: all dropped, never decoded
            assert c["own_frames_dropped"] > pm["timing"]["cycles"]
            assert c["state_send_time"] == ("carried" if layout == "fd" else "receipt")
            assert c["codec"]["resyncs"] == 0
        # frames per message: fd 1, classic 3 per state + its authenticator frame (multi-frame sets)
        per_state = 1 if layout == "fd" else 4
        assert m["transport"]["can"]["frames_received"] >= per_state * pm["timing"]["cycles"]
    zc = res["zenoh"][0]
    assert "can" not in zc["transport"]
    assert set(zc["transport"]["zenoh"]) == {"heartbeat_samples", "heartbeats_taken_in_loop"}  # (pull's counts)


N_FUZZ = 20_000


@pytest.mark.parametrize("layout", ["fd", "classic"])
def test_fuzz_20000_frames_on_the_bus_of_a_running_can_pair(tmp_path, layout):
    """The authenticated wire on CAN: an intruder without the key on the running pair's bus (tests/can_fuzzer.py: flips,
    random data on real ids, replays, random ids, all made from sniffed frames). At the real rate: the run
    finishes ok, nothing forged is applied, and every fuzzed frame is accounted for at each node: rejected and
    counted under its reason, or dropped by the kernel at the node's socket (its receive buffer full while the
    node's rx thread did not run: counted, transport.can.socket_drops)."""
    out = tmp_path / layout
    sets = [*SHORT, *GENEROUS, *CAN_RATE, "transport.kind=can", "transport.can.interface=udp_multicast",
            f"transport.can.layout={layout}", "scenario.passes=50"]  # 55 s: stopped (SIGINT) once the fuzz is over
    up = [sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(out), "--rerun", "off"]
    for s in sets:
        up += ["--set", s]
    fuzz = [sys.executable, str(ROOT / "tests" / "can_fuzzer.py"), "--layout", layout, "--frames", str(N_FUZZ),
            "--out", str(tmp_path / "fuzz.json")]
    # the pair runs until the fuzz is over (2 s on a quiet machine, 12 s seen on a loaded one), then SIGINT:
    # every fuzzed frame is sent while both nodes read (a frame sent after a node closed its bus reaches no
    # one: that was where a fifth of them went when a fixed-length run ended first)
    script = '"$@" & up=$!; ' + " ".join(fuzz) + '; fz=$?; kill -INT $up; wait $up; up_rc=$?; ' \
             'echo "rc $up_rc fuzzer $fz"; exit $(( up_rc != 130 ? 1 : fz ))'
    p = subprocess.run([str(NETNS), "bash", "-c", script, "fuzz", *up], cwd=ROOT, capture_output=True, text=True,
                       timeout=150, env=dict(os.environ, RERUN_ANALYTICS="0"))
    logs = p.stdout + p.stderr + "".join((out / f"{r}.log").read_text() for r in ("plant", "controller")
                                        if (out / f"{r}.log").exists())
    assert p.returncode == 0, logs[-4000:]
    fz = json.loads((tmp_path / "fuzz.json").read_text())
    m, pm = json.loads((out / "metrics.json").read_text()), json.loads((out / "plant_metrics.json").read_text())
    # stopped by the stop request (grind up hands SIGINT to both, SIGTERM to a child still running after a
    # moment: each stops, or sees the other stop first), and by nothing before it (no trip, no watchdog)
    stopped = ("interrupted (SIGINT)", "interrupted (SIGTERM)", "peer lost: the plant is stopping",
               "peer lost: no state from the plant for",  # the plant stopped, its STOPPING heartbeat not seen
               "ended early: controller stopped before the end (CMD_FINAL|CMD_SAFE_STOP")
    assert m["status"].startswith(stopped) and pm["status"].startswith(stopped), (m["status"], pm["status"])
    assert fz["frames"] == N_FUZZ and pm["timing"]["cycles"] > 500
    # every fuzzed frame reached both nodes; each node rejects those it reads (the reason counted; a frame held
    # in an incomplete set is counted as "counter" when the set is discarded). Over udp_multicast a node gets
    # its own frames back and drops every frame on an id it transmits unread (protocol/can_transport.py)
    from protocol.can_codec import CanCodec
    from protocol.messages import ROLE_CONTROLLER, ROLE_PLANT
    from protocol.security import Authenticator

    by_id = {int(k): v for k, v in fz["by_id"].items()}
    # both nodes still sent after the last fuzzed frame: each one was reading during the whole fuzz
    tx = {role: set(CanCodec(layout, auth=Authenticator(bytes(32))).tx_ids(role)) for role in (ROLE_CONTROLLER,
                                                                                               ROLE_PLANT)}
    assert all(tx[role] & set(fz["ids_after"]) for role in tx), (fz["ids_after"], fz["seconds"])
    accounting = {}
    for side, role, who in ((m, ROLE_CONTROLLER, "controller"), (pm, ROLE_PLANT, "plant")):
        own = CanCodec(layout, auth=Authenticator(bytes(32))).tx_ids(role)  # with the MAC's frames (classic)
        read = sum(n for i, n in by_id.items() if i not in own)
        rejects = side["transport"]["rejects"]
        can = side["transport"]["can"]
        drops, hellos = can["socket_drops"], can["hellos_received"]
        assert drops is not None, can
        # "session": a frame read while this node holds no session key (before its handshake, or after its stop
        # dropped the key with fuzzed frames still queued): refused and counted, as any other
        assert set(rejects) <= {"unknown_id", "dlc", "counter", "mac", "range", "sender", "restart", "session"}, rejects
        rejected = sum(rejects.values())
        # every fuzzed frame this node reads is rejected (a few genuine frames around them too: a classic set
        # broken by a fuzzed frame, up to 1 % more), or is a verbatim replay of the peer's session Hello (its MAC is the
        # rig key's: it verifies, is answered and changes no key, protocol/session.py; counted with the
        # handshake's own few), and every one neither was dropped at its socket, counted (drops also count
        # genuine frames lost in the overrun: an upper bound on the fuzzed ones)
        assert read - drops - hellos <= rejected <= 1.01 * read, (who, read, drops, hellos, rejects, can)
        accounting[who] = dict(fuzz_frames_read=read, rejected=rejected, hellos=hellos, socket_drops=drops,
                               unexplained=max(0, read - rejected - hellos - drops))
    print("frame accounting", layout, accounting)
    assert pm["commands"]["future_state_seq"] == 0
    ts = np.genfromtxt(out / "plant_timeseries.csv", delimiter=",", names=True)
    applied = ts["cmd_state_seq"][ts["cmd_state_seq"] >= 0]
    assert np.all(np.diff(applied) > 0)
    # real rate: what the host delivered is accounted for, not asserted (the physics is the lockstep tests')
    assert_every_cycle_accounted(pm)
