"""CAN bus budget: bus load and worst-case response time of the frames of one control cycle.

Frames (from the DBC via can_codec.layout_frames): every state frame (plant -> controller) and command
frame (controller -> plant) once per control period; both heartbeats (and, classic, their stats frames)
every 100 ms (10 Hz). With `mac` (security.mode mac, the default) classic messages have one more 8-byte
authenticator frame each (JointStateAuth, TorqueCmdAuth, HeartbeatAuth<Role>); FD frames carry their
64-bit MAC inside (32-byte command, 48-byte state and heartbeats) whatever the mode.
The session handshake's Hellos (protocol.session; mac only) are not periodic: a pairing exchanges four (the
controller's first Hello, the plant's offer, the controller's answer, the plant's confirmation; a few more
when a side offers before the other is up, at most one per heartbeat, 20 Hz while pairing), then none until
the next session; `handshake` in bus_budget() gives their cost: bus time of one Hello and of one
pairing, and the load if they came at the heartbeat rate each way (a peer answering replayed Hellos, say).
Their ids are below every periodic frame's priority and no Hello frame is longer than a periodic one, so they
change no periodic frame's worst-case blocking or response time.
Priority = arbitration id (lower wins). Deadline: the control period for state and
command frames, the heartbeat period for heartbeats. No queuing jitter (J = 0): frames are queued at the
start of their period, which is how the daemons send them.

Frame length, worst-case bit stuffing (11-bit identifiers):
  classic  C = 8s + 47 + floor((34 + 8s - 1) / 4) bits  (Davis, Burns, Bril, Lukkien 2007, eq. 1 with
           g = 34: 34 stuffable header bits + 8s data, 13 unstuffed bits incl. 3-bit interframe space).
           8 bytes: 135 bits.
  FD       arbitration phase at the nominal rate: SOF, 11-bit id, RRS, IDE, FDF, res, BRS = 17 bits +
           floor((17 - 1)/4) = 4 stuff bits, plus CRC delimiter, ACK, ACK delimiter, EOF 7, IFS 3 = 13 bits.
           Data phase at the data rate: ESI + DLC + 8s data = 5 + 8s bits + floor((5 + 8s - 1)/4) dynamic
           stuff bits, stuff count 4 bits, CRC 17 (s <= 16) or 21 bits, and one fixed stuff bit per 4 bits of
           stuff count + CRC (ceil((4 + crc)/4)). Splitting the stuff bits per phase is an approximation
           within a bit or two of ISO 11898-1:2015.

Response time (Davis et al. 2007, the revised analysis, non-preemptive fixed priority):
  B_m = max C_k over lower-priority frames (one already on the bus);
  busy period t_m = B_m + sum_{k in hep(m)} ceil(t_m / T_k) C_k;
  for each instance q in 0..ceil(t_m / T_m) - 1:
      w_m(q) = B_m + q C_m + sum_{k in hp(m)} ceil((w_m(q) + tau_bit) / T_k) C_k
      R_m(q) = w_m(q) - q T_m + C_m;      R_m = max_q R_m(q).
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from protocol.can_signals import HELLO_KINDS, LAYOUTS, layout_frames
from protocol.messages import HEARTBEAT_PERIOD_S

DEFAULT_LOAD_LIMIT_PCT = 70.0


class BudgetError(RuntimeError):
    """The bus cannot carry this configuration within the limits."""


def classic_frame_bits(data_bytes: int) -> int:
    """Worst-case length of a classic CAN data frame with an 11-bit id, bits (incl. 3-bit IFS)."""
    if not 0 <= data_bytes <= 8:
        raise ValueError("classic CAN carries 0..8 data bytes")
    return 8 * data_bytes + 47 + (34 + 8 * data_bytes - 1) // 4


def fd_frame_bits(data_bytes: int) -> tuple[int, int]:
    """Worst-case CAN FD frame with an 11-bit id: (bits at the nominal rate, bits at the data rate)."""
    if data_bytes not in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64):
        raise ValueError(f"{data_bytes} is not a CAN FD data length")
    nominal = 17 + (17 - 1) // 4 + 13
    crc = 17 if data_bytes <= 16 else 21
    dyn = 5 + 8 * data_bytes
    data = dyn + (dyn - 1) // 4 + 4 + crc + math.ceil((4 + crc) / 4)
    return nominal, data


def frame_time_s(data_bytes: int, fd: bool, bitrate: float, data_bitrate: float | None = None) -> float:
    """Worst-case transmission time of one frame, s."""
    if not fd:
        return classic_frame_bits(data_bytes) / bitrate
    nominal, data = fd_frame_bits(data_bytes)
    return nominal / bitrate + data / (data_bitrate or bitrate)


def _response_times(frames: list[dict], tau_bit_s: float) -> None:
    """Fill frame["R_s"] (worst-case response time) in place; frames sorted by priority (id)."""
    for i, m in enumerate(frames):
        hp = frames[:i]
        lower = frames[i + 1 :]
        b = max((k["C_s"] for k in lower), default=0.0)
        c, t = m["C_s"], m["T_s"]
        # Level-m busy period; it never ends when hp + m already fill the bus.
        if sum(k["C_s"] / k["T_s"] for k in hp + [m]) >= 1.0:
            m["R_s"] = math.inf
            continue
        busy = b + c
        for _ in range(10000):
            nxt = b + sum(math.ceil(busy / k["T_s"] - 1e-12) * k["C_s"] for k in hp + [m])
            if nxt <= busy + 1e-15:
                break
            busy = nxt
        else:
            m["R_s"] = math.inf
            continue
        worst = 0.0
        for q in range(max(1, math.ceil(busy / t - 1e-12))):
            w = b + q * c
            for _ in range(10000):
                nxt = b + q * c + sum(math.ceil((w + tau_bit_s) / k["T_s"] - 1e-12) * k["C_s"] for k in hp)
                if nxt <= w + 1e-15:
                    break
                w = nxt
            else:
                w = math.inf
            worst = max(worst, w - q * t + c)
        m["R_s"] = worst


def bus_budget(rate_hz: float, bitrate: float, layout: str, data_bitrate: float | None = None,
               mac: bool = False) -> dict:
    """Bus load (%) and worst-case response times of one layout at a control rate (mac: authenticated).

    Returns {layout, mac, rate_hz, period_s, bitrate, data_bitrate, load_pct, cycle_busy_s, frames: [...],
    messages: {state|command|hb_plant|hb_controller: worst R_s of its frames}, max_cycle_response_s,
    handshake (mac only, else None): {frames_per_hello, bits_per_hello, hello_s, hellos_per_pairing,
    pairing_s, load_pct_at_heartbeat_rate}}.
    Each frame: name, id, bytes, kind, C_s (transmission time), T_s (period), D_s (deadline), R_s, ok.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}")
    if rate_hz <= 0 or bitrate <= 0:
        raise ValueError("rate_hz and bitrate must be positive")
    period = 1.0 / rate_hz
    fd = layout == "fd"
    if fd and data_bitrate is None:
        data_bitrate = bitrate
    frames = []
    for spec in sorted(layout_frames(layout, mac), key=lambda s: s.frame_id):
        t = HEARTBEAT_PERIOD_S if spec.kind.startswith("hb") else period
        frames.append({
            "name": spec.name, "id": spec.frame_id, "bytes": spec.length, "kind": spec.kind,
            "C_s": frame_time_s(spec.length, fd, bitrate, data_bitrate), "T_s": t, "D_s": t,
        })  # fmt: skip
    _response_times(frames, 1.0 / bitrate)
    for f in frames:
        f["ok"] = f["R_s"] <= f["D_s"]
    handshake = None
    if mac:
        hello = [x for x in layout_frames(layout, mac, handshake=True) if x.kind == HELLO_KINDS[0]]
        hello_s = sum(frame_time_s(x.length, fd, bitrate, data_bitrate) for x in hello)
        bits = sum(classic_frame_bits(x.length) if not fd else sum(fd_frame_bits(x.length)) for x in hello)
        assert max(x.length for x in hello) <= max(f["bytes"] for f in frames)  # never a longer blocking frame
        handshake = {"frames_per_hello": len(hello), "bits_per_hello": bits, "hello_s": hello_s,
                     "hellos_per_pairing": 4, "pairing_s": 4 * hello_s,
                     "load_pct_at_heartbeat_rate": 100.0 * 2 * hello_s / HEARTBEAT_PERIOD_S}  # fmt: skip
    load = sum(f["C_s"] / f["T_s"] for f in frames)
    messages: dict[str, float] = {}
    for f in frames:
        messages[f["kind"]] = max(messages.get(f["kind"], 0.0), f["R_s"])
    return {
        "layout": layout, "mac": mac, "rate_hz": rate_hz, "period_s": period, "bitrate": bitrate,
        "data_bitrate": data_bitrate if fd else None, "load_pct": 100.0 * load,
        "cycle_busy_s": sum(f["C_s"] for f in frames if f["kind"] in ("state", "command")),
        "frames": frames, "messages": messages,
        "max_cycle_response_s": max(messages.get("state", 0.0), messages.get("command", 0.0)),
        "handshake": handshake,
    }  # fmt: skip


def check_budget(
    rate_hz: float,
    bitrate: float,
    layout: str,
    data_bitrate: float | None = None,
    load_limit_pct: float = DEFAULT_LOAD_LIMIT_PCT,
    mac: bool = False,
) -> dict:
    """bus_budget(), raising BudgetError if load > load_limit_pct or any frame misses its deadline."""
    b = bus_budget(rate_hz, bitrate, layout, data_bitrate, mac)
    problems = []
    if b["load_pct"] > load_limit_pct:
        problems.append(f"bus load {b['load_pct']:.1f}% > {load_limit_pct:g}%")
    for f in b["frames"]:
        if not f["ok"]:
            r_us, d_us = f["R_s"] * 1e6, f["D_s"] * 1e6
            problems.append(f"{f['name']} response {r_us:.0f} us > deadline {d_us:.0f} us")
    if problems:
        raise BudgetError(f"{layout}{' + MAC' if mac else ''} at {bitrate / 1e3:g} kbit/s, {rate_hz:g} Hz: "
                          + "; ".join(problems))
    return b


def _row(b: dict, limit: float) -> str:
    rate = f"{b['bitrate'] / 1e6:g}" + (f"/{b['data_bitrate'] / 1e6:g}" if b["data_bitrate"] else "")
    verdict = "ok" if b["load_pct"] <= limit and all(f["ok"] for f in b["frames"]) else "OVER"
    m = b["messages"]
    return (
        f"{b['layout']:<8} {rate:>9} {b['load_pct']:7.1f} {b['cycle_busy_s'] * 1e6:9.0f} "
        f"{m['state'] * 1e6:10.0f} {m['command'] * 1e6:10.0f} {b['period_s'] * 1e6:9.0f}  {verdict}"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="grind can-budget", description="CAN bus load and response times")
    p.add_argument("--rate", type=float, default=1000.0, help="control rate, Hz (default 1000)")
    p.add_argument("--limit", type=float, default=DEFAULT_LOAD_LIMIT_PCT, help="bus load limit, %%")
    p.add_argument("--fd-bitrate", type=float, default=1e6, help="CAN FD nominal (arbitration) rate, bit/s")
    p.add_argument("--security", choices=("mac", "off"), default="mac",
                   help="security.mode: mac adds the classic authenticator frames (default mac)")
    p.add_argument("--json", action="store_true", help="print the full budgets as JSON")
    a = p.parse_args(argv)
    mac = a.security == "mac"
    cases = [("classic", 500e3, None), ("classic", 1e6, None)]
    cases += [("fd", a.fd_bitrate, 2e6), ("fd", a.fd_bitrate, 5e6)]
    budgets = [bus_budget(a.rate, br, lay, dbr, mac) for lay, br, dbr in cases]
    if a.json:
        json.dump(budgets, sys.stdout, indent=1, default=str)
        print()
        return 0
    print(f"control rate {a.rate:g} Hz, heartbeats 10 Hz per node, load limit {a.limit:g}%, "
          f"worst-case bit stuffing, R = worst-case response time, security {a.security}"
          + (" (classic: + 1 authenticator frame per message; FD: 64-bit MAC in the frame)" if mac else ""))
    print(f"{'layout':<8} {'Mbit/s':>9} {'load %':>7} {'busy us':>9} {'R_state us':>10} {'R_cmd us':>10} "
          f"{'period us':>9}  verdict")  # fmt: skip
    for b in budgets:
        print(_row(b, a.limit))
    if mac:
        print("session handshake (per-session keys; Hellos only while pairing, lowest priority, no periodic "
              "load):")
        for b in budgets:
            h = b["handshake"]
            rate = f"{b['bitrate'] / 1e6:g}" + (f"/{b['data_bitrate'] / 1e6:g}" if b["data_bitrate"] else "")
            print(f"{b['layout']:<8} {rate:>9}  Hello {h['frames_per_hello']} frame(s), {h['bits_per_hello']} bits, "
                  f"{h['hello_s'] * 1e6:.0f} us; a pairing ({h['hellos_per_pairing']} Hellos) "
                  f"{h['pairing_s'] * 1e6:.0f} us of bus; at the heartbeat rate each way "
                  f"{h['load_pct_at_heartbeat_rate']:.2f} % load")
    return 0


if __name__ == "__main__":
    sys.exit(main())
