"""The live pair over CAN frames at 500 Hz (python-can udp_multicast in a private network namespace, the MAC
on), against the same pair over Zenoh and against the offline simulator (see CAN_RATE for why 500 Hz).

Each leg is one `grind up` (both daemons as two processes) inside tools/netns_run.sh: a namespace whose
only interface is loopback, so the multicast frames never leave it and Zenoh's default port 7447 is
private to the leg. Scenario: test_live's shortened case 3 (1.1 s, 550 cycles at 500 Hz) with GENEROUS overrides
(this VM stalls whole processes for 50-150 ms now and then).

Both transports duplicate 3 % of what each side sends (transport.faults.duplicate_pct): over CAN the
receiver's codec rejects the repeated counter ("counter"), over Zenoh the InboundFilter the repeated seq
("seq"); either way a duplicate is counted in the metrics' transport section and never applied.

Tolerances (as test_live against the simulator; a missed cycle makes the plant hold / substitute, and a
few happen on this VM): peak force 10 %, the capped force over the lump 5 %, removed depth 15 %,
kn-active fraction 0.1 absolute. A transport that delivered wrong values (a scaling error in the DBC,
commands not applied, a wrong sign) misses them by far: without the cap the lump force reaches ~300 N.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import ROOT
from test_live import CONFIG, GENEROUS, SHORT

from grind.sim import simulate
from hil_core.config_load import load_config

NETNS = ROOT / "tools" / "netns_run.sh"
DUPLICATE_PCT = 3.0
AGREE = {"fn_max_N": ("rel", 0.10), "fn_feature_median_N": ("rel", 0.05), "feature_removed_mm": ("rel", 0.15),
         "kn_active_fraction": ("abs", 0.1)}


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
    for s in [*SHORT, *GENEROUS, f"transport.faults.duplicate_pct={DUPLICATE_PCT}", *sets]:
        argv += ["--set", s]
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s,
                       env=dict(os.environ, RERUN_ANALYTICS="0"))
    logs = p.stdout + p.stderr + "".join((out / f"{r}.log").read_text() for r in ("plant", "controller")
                                        if (out / f"{r}.log").exists())
    assert p.returncode == 0, logs
    return (json.loads((out / "metrics.json").read_text()), json.loads((out / "plant_metrics.json").read_text()),
            logs)


def assert_agree(got: dict, ref: dict, what: str) -> None:
    for key, (kind, tol) in AGREE.items():
        if kind == "rel":
            assert got[key] == pytest.approx(ref[key], rel=tol), f"{what}: {key} {got[key]} vs {ref[key]}"
        else:
            assert got[key] == pytest.approx(ref[key], abs=tol), f"{what}: {key} {got[key]} vs {ref[key]}"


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


def test_case3_over_can_matches_zenoh_and_sim(tmp_path):
    legs = {"zenoh": CAN_RATE, "can-fd": CAN_FD, "can-classic": CAN_CLASSIC}
    res = {name: run_leg(tmp_path / name, sets) for name, sets in legs.items()}

    zc, zp, _ = res["zenoh"]
    for name, (m, pm, _logs) in res.items():
        cfg = load_config(CONFIG, [*SHORT, *GENEROUS, *legs[name]])
        sim = simulate(cfg).metrics
        n_cycles = round(cfg.pass_duration_s / cfg.control.period_s)
        same_rate = cfg.control.period_s == zp["control_period_s"]
        assert m["status"] == "ok" and pm["status"] == "ok", (name, m["status"], pm["status"])
        assert pm["timing"]["cycles"] == n_cycles, name
        # most cycles get their command in time (host stalls and classic's 3-frame states cost some)
        assert pm["commands"]["commands_applied"] > 0.8 * n_cycles, (name, pm["commands"])
        # the deadline monitor's figures, both sides
        lat = m["timing"]["quantities"]["state_to_command_us"]
        assert lat["count"] > 0.8 * n_cycles and 0 < lat["p50"] <= lat["p99"] <= lat["max"] + 1, name
        rtt = pm["timing"]["quantities"]["rtt_us"]
        assert rtt["count"] > 0.8 * n_cycles and 0 < rtt["p50"] <= rtt["p99"], name
        assert pm["timing"]["kn_switch"]["events"] >= 1, name
        assert_agree(pm, sim, f"{name} plant vs sim")
        assert_agree(m, sim, f"{name} controller vs sim")
        if name != "zenoh" and same_rate:
            assert_agree(pm, zp, f"{name} plant vs zenoh plant")
            assert_agree(m, zc, f"{name} controller vs zenoh controller")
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
    assert "can" not in zc["transport"] and zc["transport"]["zenoh"] is None


N_FUZZ = 20_000


@pytest.mark.parametrize("layout", ["fd", "classic"])
def test_fuzz_20000_frames_on_the_bus_of_a_running_can_pair(tmp_path, layout):
    """Issue 13 on CAN: an intruder without the key on the running pair's bus (tests/can_fuzzer.py: flips,
    random data on real ids, replays, random ids, all made from sniffed frames). The run finishes ok, nothing
    forged is applied, the fuzz is rejected and counted, and the physics is the simulator's."""
    out = tmp_path / layout
    sets = [*SHORT, *GENEROUS, *CAN_RATE, "transport.kind=can", "transport.can.interface=udp_multicast",
            f"transport.can.layout={layout}", "scenario.passes=4"]
    up = [sys.executable, "-m", "grind.cli", "up", CONFIG, "--out", str(out), "--rerun", "off"]
    for s in sets:
        up += ["--set", s]
    fuzz = [sys.executable, str(ROOT / "tests" / "can_fuzzer.py"), "--layout", layout, "--frames", str(N_FUZZ),
            "--out", str(tmp_path / "fuzz.json")]
    script = '"$@" & up=$!; ' + " ".join(fuzz) + '; fz=$?; wait $up; up_rc=$?; echo "rc $up_rc fuzzer $fz"; ' \
             'exit $(( up_rc != 0 ? up_rc : fz ))'
    p = subprocess.run([str(NETNS), "bash", "-c", script, "fuzz", *up], cwd=ROOT, capture_output=True, text=True,
                       timeout=120, env=dict(os.environ, RERUN_ANALYTICS="0"))
    logs = p.stdout + p.stderr + "".join((out / f"{r}.log").read_text() for r in ("plant", "controller")
                                        if (out / f"{r}.log").exists())
    assert p.returncode == 0, logs[-4000:]
    fz = json.loads((tmp_path / "fuzz.json").read_text())
    m, pm = json.loads((out / "metrics.json").read_text()), json.loads((out / "plant_metrics.json").read_text())
    assert m["status"] == "ok" and pm["status"] == "ok", (m["status"], pm["status"])
    cfg = load_config(CONFIG, sets)
    n_cycles = round(4 * cfg.pass_duration_s / cfg.control.period_s)
    assert pm["timing"]["cycles"] == n_cycles and fz["frames"] == N_FUZZ
    # every fuzzed frame reached both nodes; each node rejects those it reads (the reason counted; a frame held
    # in an incomplete set is counted as "counter" when the set is discarded). Over udp_multicast a node gets
    # its own frames back and drops every frame on an id it transmits unread (protocol/can_transport.py)
    from protocol.can_codec import CanCodec
    from protocol.messages import ROLE_CONTROLLER, ROLE_PLANT
    from protocol.security import Authenticator

    by_id = {int(k): v for k, v in fz["by_id"].items()}
    for side, role in ((m, ROLE_CONTROLLER), (pm, ROLE_PLANT)):
        own = CanCodec(layout, auth=Authenticator(bytes(32))).tx_ids(role)  # with the MAC's frames (classic)
        read = sum(n for i, n in by_id.items() if i not in own)
        rejects = side["transport"]["rejects"]
        assert set(rejects) <= {"unknown_id", "dlc", "counter", "mac", "range", "sender", "restart"}, rejects
        assert 0.95 * read <= sum(rejects.values()) <= read + 50, (read, rejects, side["transport"])
    assert pm["commands"]["future_state_seq"] == 0
    ts = np.genfromtxt(out / "plant_timeseries.csv", delimiter=",", names=True)
    applied = ts["cmd_state_seq"][ts["cmd_state_seq"] >= 0]
    assert np.all(np.diff(applied) > 0) and pm["commands"]["commands_applied"] > 0.8 * n_cycles, pm["commands"]
    sim = simulate(cfg).metrics
    for key in ("fn_max_N", "fn_feature_median_N", "feature_removed_mm"):
        assert pm[key] == pytest.approx(sim[key], rel=0.02), (key, pm[key], sim[key])
