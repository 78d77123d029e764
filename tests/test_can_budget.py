"""CAN bus budget against hand calculations.

Hand calculation (classic, 11-bit id, 8 data bytes, worst-case stuffing, Davis et al. 2007 eq. 1):
    C = 8*8 + 47 + floor((34 + 64 - 1) / 4) = 64 + 47 + 24 = 135 bits -> 135 us at 1 Mbit/s.
At 1 kHz the classic layout sends 3 state + 2 command frames per period and 4 heartbeat frames per
100 ms: load = 5 * 135/1000 + 4 * 135/100000 = 0.675 + 0.0054 = 68.04 %.
JointStateForce (0x112) is the lowest-priority cycle frame: it waits for one lower-priority frame already
on the bus (a 135 us heartbeat) and the four higher-priority cycle frames (4 * 135 us), then takes
135 us itself: R = 135 + 540 + 135 = 810 us (< 1000 us period, no second instance interferes).

CAN FD, 48 data bytes (CRC-21): nominal part 17 + 4 stuff + 13 = 34 bits; data part ESI+DLC+data =
389 bits + 97 dynamic stuff + 4 stuff count + 21 CRC + ceil(25/4) = 7 fixed stuff = 518 bits.
At 1 / 5 Mbit/s: 34 us + 103.6 us = 137.6 us.
"""

from __future__ import annotations

import math

import pytest

from protocol.can_budget import (
    BudgetError,
    _response_times,
    bus_budget,
    check_budget,
    classic_frame_bits,
    fd_frame_bits,
    frame_time_s,
    main,
)


def test_frame_lengths_by_hand():
    assert classic_frame_bits(8) == 135
    assert classic_frame_bits(0) == 47 + 33 // 4  # 55 bits: the shortest worst-case data frame
    assert fd_frame_bits(48) == (34, 518)
    assert frame_time_s(48, True, 1e6, 5e6) == pytest.approx(34e-6 + 518 / 5e6)
    with pytest.raises(ValueError):
        fd_frame_bits(40)  # not a CAN FD length


def test_classic_1mbit_1khz_matches_hand_calculation():
    b = bus_budget(1000.0, 1e6, "classic")
    assert b["load_pct"] == pytest.approx(68.04, abs=1e-9)
    frames = {f["name"]: f for f in b["frames"]}
    assert frames["JointStateForce"]["R_s"] == pytest.approx(810e-6, abs=1e-12)
    assert frames["TorqueCmd"]["R_s"] == pytest.approx(270e-6, abs=1e-12)  # blocked once + itself
    assert b["messages"]["state"] == pytest.approx(810e-6, abs=1e-12)
    assert b["cycle_busy_s"] == pytest.approx(675e-6)


def test_check_budget_limits():
    assert check_budget(1000.0, 1e6, "classic")["load_pct"] < 70.0
    with pytest.raises(BudgetError, match="load"):
        check_budget(1000.0, 500e3, "classic")  # 136 %
    with pytest.raises(BudgetError, match="load"):
        check_budget(1000.0, 1e6, "classic", load_limit_pct=60.0)
    b = bus_budget(1000.0, 500e3, "classic")
    assert math.isinf(b["messages"]["state"])  # overloaded: no finite response time
    assert check_budget(1000.0, 1e6, "fd", 5e6)["load_pct"] < check_budget(1000.0, 1e6, "fd", 2e6)["load_pct"]


def test_response_time_analysis_by_hand():
    # Two high-priority frames of 0.4 each (period 1) plus a long low-priority one (C = 0.3, T = 10):
    # (load 0.83). Each waits for the lower-priority frame already on the bus and the higher ones.
    frames = [
        {"name": "a", "C_s": 0.4, "T_s": 1.0}, {"name": "b", "C_s": 0.4, "T_s": 1.0},
        {"name": "c", "C_s": 0.3, "T_s": 10.0},
    ]  # fmt: skip
    _response_times(frames, 1e-6)
    assert frames[0]["R_s"] == pytest.approx(0.8)  # blocked by b (longest lower frame, 0.4) + itself
    assert frames[1]["R_s"] == pytest.approx(1.1)  # blocked 0.3 + a 0.4 + itself 0.4: misses T = 1
    # c: a and b interfere twice: w = 0.8 -> ceil((0.8+tau)/1) = 1 each ... = 0.8; R = 0.8 + 0.3
    assert frames[2]["R_s"] == pytest.approx(1.1)


def test_cli_prints_the_four_cases(capsys):
    assert main(["--rate", "1000", "--security", "off"]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith(("classic", "fd"))]
    assert len(lines) == 4
    assert lines[0].endswith("OVER") and lines[1].endswith("ok")  # classic 500k over, 1M ok at 1 kHz
    assert "68.0" in lines[1]


def test_mac_costs_one_authenticator_frame_per_classic_message(capsys):
    # classic + MAC at 1 kHz: 4 state + 3 command frames per period, 6 heartbeat frames per 100 ms:
    # 7 * 135/1000 + 6 * 135/100000 = 0.945 + 0.0081 = 95.31 % of 1 Mbit/s: over the 70 % limit
    b = bus_budget(1000.0, 1e6, "classic", mac=True)
    assert b["load_pct"] == pytest.approx(95.31, abs=1e-9)
    assert {f["name"] for f in b["frames"]} >= {"TorqueCmdAuth", "JointStateAuth", "HeartbeatAuthPlant"}
    with pytest.raises(BudgetError, match="MAC"):
        check_budget(1000.0, 1e6, "classic", mac=True)
    assert check_budget(500.0, 1e6, "classic", mac=True)["load_pct"] == pytest.approx(48.06)
    # FD carries the MAC inside its frames: same frames with or without
    assert bus_budget(1000.0, 1e6, "fd", 5e6, mac=True)["load_pct"] == bus_budget(1000.0, 1e6, "fd", 5e6)["load_pct"]
    sizes = {f["name"]: f["bytes"] for f in bus_budget(1000.0, 1e6, "fd", 5e6)["frames"]}
    assert sizes == {"TorqueCmdFD": 32, "JointStateFD": 48, "HeartbeatPlantFD": 48, "HeartbeatControllerFD": 48}
    assert main(["--rate", "1000"]) == 0  # the default is security mac
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(("classic", "fd"))]
    assert "95.3" in lines[1] and lines[1].endswith("OVER") and lines[2].endswith("ok")


def test_the_session_handshake_costs_bus_time_only_while_pairing():
    """A Hello against the frame formulas: classic 3 frames of 8 bytes = 3 x 135 bits; FD one 24-byte frame =
    34 bits at the nominal rate + 278 at the data rate (5 + 192 data-phase bits, 49 stuff, 4 stuff count,
    CRC 21, 7 fixed stuff). No periodic frame changes: the load is the one without the handshake."""
    classic = bus_budget(500.0, 1e6, "classic", mac=True)["handshake"]
    assert classic["frames_per_hello"] == 3 and classic["bits_per_hello"] == 3 * 135
    assert classic["pairing_s"] == pytest.approx(4 * 405e-6)
    assert classic["load_pct_at_heartbeat_rate"] == pytest.approx(100 * 2 * 405e-6 / 0.1)
    fd = bus_budget(1000.0, 1e6, "fd", 2e6, mac=True)["handshake"]
    assert fd["frames_per_hello"] == 1 and fd["bits_per_hello"] == 34 + 278
    assert fd["hello_s"] == pytest.approx(34e-6 + 278 / 2e6)
    assert bus_budget(1000.0, 1e6, "fd", 2e6)["handshake"] is None  # security off: no handshake
    assert check_budget(500.0, 1e6, "classic", mac=True)["load_pct"] == pytest.approx(48.06)
