"""`grind doctor`: can this machine hold the rig's deadlines, and what would help when it cannot.

In one run (about SECONDS plus a few seconds of start-up) it measures, like rt-tests' cyclictest and
libfranka's communication_test do before a controller runs:

- loop:      the bare FixedRateTimer loop (hil_core.scheduler, the daemons' timer and spin) at --rate-hz for
             SECONDS / 2, in a child process holding the real-time setup the daemons would get
             (hil_core.rt.apply_rt of the config's `rt` section): each tick's wake-up lateness;
- transport: two processes at the same pacing, for SECONDS / 2, with the same real-time setup, in two phases:
             the raw round trip (a pinger paced by the same timer sends a tagged 64-byte ping at each tick
             and blocks until the reply with that tag), then paced as the plant (at each tick the pinger
             takes what is queued, never waiting, and sends the next ping). The echo stamps its receive
             and send times in each reply. Zenoh: peer sessions on tcp loopback, multicast and gossip
             scouting off, express REAL_TIME publishers with congestion control DROP, the echo pulling from
             a FIFO channel (the pair's default receive path). CAN: python-can frames on vcan0 (SocketCAN)
             when it exists, else udp_multicast inside a private loopback-only network namespace
             (tools/netns_run.sh), else "not available here". Per tick of the second phase: the answer's
             age, the echo's send time minus the tick's deadline plus the reply's median transfer time from
             the first (a plant finds its command queued at its next tick, it does not wake up for it; the
             pinger's wake-up lateness at the tick is in the age, as a plant that wakes late sends late);
- steal:     /proc/stat over the whole run: the share of CPU time the hypervisor took (steal) and the share
             others' work used;
- stall:     does the machine stall periodically? The loop's wake-ups later than STALL_LATE_US (its own ticks:
             no extra time) and their alignment to a 100 ms period against chance (hil_core.timing.periodicity),
             with the steal over the loop's time in ms/s, and the cgroup's CPU quota where one is readable
             (cpu.max, cpu.cfs_quota_us / cpu.cfs_period_us): an exhausted quota throttles the whole machine
             until its next 100 ms period; `stall_verdict` says which it is;
- rt:        what is obtainable here: SCHED_FIFO, mlockall, the PM QoS request (/dev/cpu_dma_latency),
             isolated CPUs (/sys/devices/system/cpu/isolated), a PREEMPT_RT kernel (/sys/kernel/realtime,
             uname -v).

The verdict (`verdicts`, a pure function of the recorded measurements) says per rate (1, 2 and 4 kHz)
which share of cycles would go without their command and whether a run would likely trip the plant's
watchdog (plant.watchdog_s of consecutive cycles without a command). A cycle misses when its answer
arrives later than 0.9 period after its tick (ANSWER_BUDGET_SHARE, the convention of bench/zenoh_floor.py
and bench/bench_rt_path.py: the state leaves a little after the tick and the plant drains its commands at
the next one). Rates other than the measured pacing reuse the same answer ages with their own budget
(estimated, said so in the output). docs/doctor.md explains the model and its limits.

`--work-us PLANT,CONTROLLER` makes the probe's two sides busy per cycle as the pair's are (default 0,0: the
raw round trip).

    grind doctor [--rate-hz 1000] [--seconds 10] [--transport zenoh|can] [--config C] [--work-us P,C]
                 [--json PATH]
    grind doctor --from PATH.json     (judge a recorded measurement again, measuring nothing)
"""

from __future__ import annotations

import json
import math
import os
import platform
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

RATES_HZ = (1000.0, 2000.0, 4000.0)
ANSWER_BUDGET_SHARE = 0.9  # an answer later than this share of a period after its tick misses the cycle
REFERENCE_RUN_S = 60.0  # "a run" for the trip estimate from independent misses: one minute
TRIP_LIKELY_EXPECTED = 0.5  # expected trips per reference run at or above which a trip is "likely"
TRIP_POSSIBLE_EXPECTED = 0.01  # ... and "possible"
GAP_POSSIBLE_SHARE = 0.5  # a gap without a command of half the watchdog time: a trip is "possible"
MISS_SHARE_OK = 0.001  # at most 0.1 % of cycles without their command: the rate is "ok"
MISS_SHARE_MARGINAL = 0.01  # at most 1 %: "marginal"; above: "too slow"
STEAL_NOTE_PERCENT = 1.0  # steal above this over the run is worth a line
BUSY_NOTE_PERCENT = 30.0  # others' work above this share of the CPUs is worth a line
# a loop wake-up later than a threshold is a stall event (the loop spins to its deadline: p99 ~0.1 us on this VM
# when nothing stalls); the alignment is taken at each threshold: a host's stall of 200-300 us shows at 100 us, an
# exhausted quota's throttle (tens of ms) at 10 ms, where the shorter waits of a CPU shared with others do not
# dilute it
STALL_LATE_US = (100.0, 1000.0, 10000.0)
STALL_KEEP_EVENTS = 5000  # the late wake-ups kept in the record (times and lateness)
STALL_MIN_EVENTS = 5  # fewer late wake-ups than this: nothing to line up
STALL_MIN_SECONDS = 1.0  # a loop shorter than ten 100 ms periods cannot tell a period
STALL_RAYLEIGH_Z = 6.9  # N r^2 above this: aligned with p < 0.001 were the events at random phases (Rayleigh)
STALL_MIN_R = 0.5  # ... and at least half of the events' weight at one phase
STALL_HINT_Z = 3.0  # N r^2 above this (p < 0.05) with r >= STALL_MIN_R: a hint, worth a longer run
STALL_STEAL_MS_PER_S = 1.0  # steal above this (all CPUs summed) says the host took the CPUs
CGROUP_ROOT = Path("/sys/fs/cgroup")
PROC_STAT = "/proc/stat"
LOST_AGE_US = -1  # a reply that never came (kept in the answer-age list)
LOST_WAIT_S = 0.5  # the pinger gives a reply up after this long
STARTUP_TIMEOUT_S = 60.0  # the echo's start (Python, Zenoh or python-can) and first answer, s
STARTUP_TIMEOUT_TEXT = f"the echo process did not answer within {STARTUP_TIMEOUT_S:g} s of its start"
REPO = Path(__file__).resolve().parents[1]
NETNS_RUN = REPO / "tools" / "netns_run.sh"
PING_KEY, PONG_KEY = "grind/doctor/ping", "grind/doctor/pong"
WAKE = b"doctor-wake"
PING_CAN_ID, PONG_CAN_ID = 0x700, 0x701
_TAG = struct.Struct("<qq")  # tick index, send time ns
_ECHO = struct.Struct("<qq")  # the echo's receive and send times ns (CLOCK_MONOTONIC: one clock per host)
PAD = b"x" * 48  # 64-byte payloads, about a JointState
REPLY_SIZE = _TAG.size + _ECHO.size


# ---- the pure part: verdicts over a recorded measurement -------------------------------------------------
def _served_gaps(ages_us: list[int], budget_us: float) -> tuple[int, int]:
    """(cycles without a timely answer, the longest run of them) of the probe's cycles at one budget. Ticks
    the pinger skipped are not cycles: they are its own stalls (it never waits for an answer)."""
    unserved = run = longest = 0
    for age in ages_us:
        if 0 <= age <= budget_us:
            run = 0
        else:
            unserved += 1
            run += 1
            longest = max(longest, run)
    return unserved, longest


def rate_verdict(record: dict, rate_hz: float) -> dict:
    """The verdict for one control rate from a recorded measurement (see `measure`): pure, no clocks.

    miss_share: the share of the transport probe's ticks whose answer came later than ANSWER_BUDGET_SHARE x
    period (or never; ticks the pinger skipped are its own stalls, not cycles); without a transport
    measurement, the share of the bare loop's ticks later than that budget (a lower bound).
    longest_gap: the longest time without a timely answer while the pinger ran. The watchdog trips after
    plant.watchdog_s without a command: "likely" when the probe saw such a gap or the expected number of
    runs of that many consecutive misses, were misses independent, reaches TRIP_LIKELY_EXPECTED per
    REFERENCE_RUN_S; "possible" at GAP_POSSIBLE_SHARE of that gap, or TRIP_POSSIBLE_EXPECTED, or when the
    bare loop stalled GAP_POSSIBLE_SHARE of the watchdog time or more (a controller stalled that long
    answers nothing; a stall of the whole VM stalls the plant too, which then misses nothing: the loop alone
    cannot tell which); else "unlikely".
    """
    period_us = 1e6 / rate_hz
    budget_us = ANSWER_BUDGET_SHARE * period_us
    watchdog_s = record["watchdog_s"]
    pacing_hz = record["rate_hz"]
    loop = record["loop"]
    tr = record["transport"]
    notes: list[str] = []
    if rate_hz != pacing_hz:
        notes.append(f"estimated from the {pacing_hz / 1e3:g} kHz measurement with this rate's budget")
    loop_stall_s = (loop["lateness_us"]["max"] or 0.0) * 1e-6 if loop.get("ticks") else 0.0
    if tr.get("available") and tr.get("answer_age_us"):
        cycles = len(tr["answer_age_us"])
        unserved, longest = _served_gaps(tr["answer_age_us"], budget_us)
        miss_share = unserved / cycles if cycles else math.nan
        gap_s = (longest + 1) / pacing_hz  # from the last timely answer to the next
        source = "transport"
    else:
        # the loop's share of ticks later than the budget (the largest recorded threshold within it, so
        # never less than the true share): the transport's own misses would come on top
        late = loop.get("late_over_us", {})
        within = [t for t in late if float(t) <= budget_us]
        if loop.get("ticks") and within:
            miss_share = late[max(within, key=float)] / loop["ticks"]
        else:
            miss_share = math.nan
        gap_s = 0.0
        source = "loop only"
        notes.append("transport not measured: a lower bound (the loop alone)")
    longest_gap_s = gap_s
    n_trip = max(1, math.ceil(watchdog_s * rate_hz - 1e-9))  # the plant's watchdog, in cycles
    p = min(max(miss_share, 0.0), 1.0) if math.isfinite(miss_share) else 0.0
    # runs of >= n_trip consecutive misses start at a cycle with probability (1 - p) p^n_trip (independent)
    expected_trips = REFERENCE_RUN_S * rate_hz * (1.0 - p) * p ** n_trip if p < 1.0 else math.inf
    if longest_gap_s >= watchdog_s or expected_trips >= TRIP_LIKELY_EXPECTED:
        trip = "likely"
    elif (max(longest_gap_s, loop_stall_s) >= GAP_POSSIBLE_SHARE * watchdog_s
          or expected_trips >= TRIP_POSSIBLE_EXPECTED):
        trip = "possible"
    else:
        trip = "unlikely"
    if trip == "likely" or not (miss_share <= MISS_SHARE_MARGINAL):
        verdict = "too slow"
    elif source == "loop only":
        verdict = "unknown"  # the loop alone holds, but the round trip, the larger part, was not measured
    elif trip == "possible" or miss_share > MISS_SHARE_OK:
        verdict = "marginal"
    else:
        verdict = "ok"
    return {
        "rate_hz": rate_hz,
        "budget_us": round(budget_us, 1),
        "miss_share": round(miss_share, 9) if math.isfinite(miss_share) else None,
        "longest_gap_ms": round(longest_gap_s * 1e3, 3),
        "loop_stall_ms": round(loop_stall_s * 1e3, 3),
        "watchdog_ms": round(watchdog_s * 1e3, 3),
        "watchdog_cycles": n_trip,
        "expected_trips_per_min": (round(expected_trips, 6) if math.isfinite(expected_trips) else None),
        "trip": trip,
        "verdict": verdict,
        "source": source,
        "notes": notes,
    }


def verdicts(record: dict, rates_hz: tuple[float, ...] = RATES_HZ) -> list[dict]:
    """One verdict per rate: RATES_HZ, and the measured pacing where it is not one of them."""
    rates = sorted(set(rates_hz) | {float(record["rate_hz"])})
    return [rate_verdict(record, r) for r in rates]


# ---- the machine's periodic stall (pure) -----------------------------------------------------------------
def parse_cpu_max(text: str) -> dict | None:
    """cgroup v2 cpu.max ("QUOTA PERIOD", QUOTA "max" for none): {"quota_us", "period_us", "cpus"}; cpus is
    quota / period, None without a quota. None when the text is not that."""
    parts = text.split()
    try:
        period_us = int(parts[1]) if len(parts) > 1 else 100000
        quota_us = None if parts[0] == "max" else int(parts[0])
    except (IndexError, ValueError):
        return None
    if len(parts) > 2 or period_us <= 0 or (quota_us is not None and quota_us <= 0):
        return None
    return {"quota_us": quota_us, "period_us": period_us,
            "cpus": None if quota_us is None else round(quota_us / period_us, 3)}


def parse_cfs(quota_text: str, period_text: str) -> dict | None:
    """cgroup v1 cpu.cfs_quota_us (-1: none) and cpu.cfs_period_us: as parse_cpu_max."""
    try:
        quota_us, period_us = int(quota_text.strip()), int(period_text.strip())
    except ValueError:
        return None
    if period_us <= 0 or (quota_us <= 0 and quota_us != -1):
        return None
    return {"quota_us": None if quota_us == -1 else quota_us, "period_us": period_us,
            "cpus": None if quota_us == -1 else round(quota_us / period_us, 3)}


def _time_text(us: float) -> str:
    return f"{us:.0f} us" if us < 1000.0 else f"{us / 1e3:.3g} ms"


def _aligned(a: dict) -> bool:
    """N r^2 past the Rayleigh bound, and r at least STALL_MIN_R: aligned to 100 ms beyond chance."""
    n, r = a["events"], a.get("r_at_100ms", 0.0)
    return n >= STALL_MIN_EVENTS and n * r * r >= STALL_RAYLEIGH_Z and r >= STALL_MIN_R


def stall_pick(stall: dict) -> dict:
    """The threshold that tells most: the best aligned one among those aligned beyond chance, else the lowest."""
    aligned = [a for a in stall["by_threshold"] if _aligned(a)]
    return max(aligned, key=lambda a: a["r_at_100ms"]) if aligned else stall["by_threshold"][0]


def stall_verdict(stall: dict | None, quota: dict | None) -> str:
    """One line: does the machine stall every 100 ms, and is it the host's (steal) or a CPU quota's? (pure)"""
    if not stall:
        return "machine: the stall check is not in this record (recorded before it existed)"
    steal = stall.get("steal_ms_per_s")
    steal_text = "steal not readable" if steal is None else f"steal {steal:.1f} ms/s"
    limited = [q for q in (quota or {}).get("files", []) if q.get("cpus") is not None]
    if stall["seconds"] < STALL_MIN_SECONDS:
        return (f"machine: too short to tell a 100 ms stall ({stall['seconds']:g} s of loop; --seconds 4 or more), "
                f"{steal_text}")
    a = stall_pick(stall)
    n = a["events"]
    if n < STALL_MIN_EVENTS:
        return (f"machine: no periodic stall seen ({n} wake-up{'' if n == 1 else 's'} later than "
                f"{_time_text(a['late_over_us'])} in {stall['seconds']:g} s), {steal_text}")
    stat = (f"r {a['r_at_100ms']:.2f} vs chance {a['chance_r']:.2f}, {n} wake-ups later than "
            f"{_time_text(a['late_over_us'])}")
    if not _aligned(a):
        hint = [b for b in stall["by_threshold"] if b["events"] >= STALL_MIN_EVENTS and b.get("r_at_100ms", 0.0)
                >= STALL_MIN_R and b["events"] * b["r_at_100ms"] ** 2 >= STALL_HINT_Z]
        if hint:
            b = max(hint, key=lambda b: b["r_at_100ms"])
            return (f"machine: maybe a stall every 100 ms (r {b['r_at_100ms']:.2f} vs chance {b['chance_r']:.2f}, "
                    f"{b['events']} wake-ups later than {_time_text(b['late_over_us'])}: too few to be sure), "
                    f"{steal_text}; a longer run tells (--seconds 20)")
        if steal is not None and steal >= STALL_STEAL_MS_PER_S:
            return (f"machine: no periodic stall seen ({stat}), {steal_text}: the host takes the CPUs at no fixed "
                    "period (a crowded host, not a quota)")
        return f"machine: no periodic stall seen ({stat}), {steal_text}"
    head = f"machine: periodic stall every 100 ms ({stat}, up to {_time_text(a['late_max_us'])})"
    tail = "lost cycles at 2 kHz come from it, not from the product"
    if limited:
        q = min(limited, key=lambda q: q["cpus"])
        return (f"{head} with {steal_text} and a CPU quota of {q['cpus']:g} CPUs per {q['period_us'] / 1e3:g} ms "
                f"({q['path']}): the quota throttles this machine; {tail}")
    if steal is not None and steal >= STALL_STEAL_MS_PER_S:
        return f"{head} with {steal_text}: the host throttles this machine (a CPU quota); {tail}"
    return (f"{head}, {steal_text}: something stalls this machine every 100 ms (a host's CPU quota that steal does "
            f"not show, or a periodic interrupt); {tail}")


def quota_text(quota: dict) -> str:
    """The cgroup CPU quota line of the report."""
    files = quota.get("files", [])
    if not files:
        return f"cgroup CPU quota not readable ({quota.get('reason', 'no cpu.max or cpu.cfs_quota_us here')})"
    return "; ".join(f"{q['path']}: " + ("no quota" if q["cpus"] is None else
                                          f"{q['cpus']:g} CPUs ({q['quota_us']} us per {q['period_us']} us)")
                     for q in files)


def improvements(record: dict, vs: list[dict]) -> list[str]:
    """What would lower the misses here, from what was measured and what is obtainable (pure)."""
    rt = record["rt_obtainable"]
    held = record["rt_held"]
    out: list[str] = []
    if not rt["isolated_cpus"]:
        out.append("isolated CPUs: none here (/sys/devices/system/cpu/isolated is empty); boot with "
                   "isolcpus=/nohz_full= for one or two CPUs and pin the loops there (rt.cpu_affinity)")
    if not rt["preempt_rt"]:
        out.append(f"an RT kernel: this one is not PREEMPT_RT ({rt['kernel']}); a PREEMPT_RT kernel bounds "
                   "wake-up latency")
    if held.get("cpu_dma_latency_us") is None:
        if rt["cpu_dma_latency"]["ok"]:
            out.append("the PM QoS request: obtainable here but not held by this config; set "
                       "rt.cpu_dma_latency_us: 0 (as configs/case3_1khz_*.yaml do): idle CPUs poll instead of "
                       "halting, the round trip roughly halves on a VM")
        else:
            out.append(f"the PM QoS request: not obtainable ({rt['cpu_dma_latency']['reason']}); run as root or "
                       "give the daemons write access to /dev/cpu_dma_latency")
    for item, fix in (("sched_fifo", "CAP_SYS_NICE or an RLIMIT_RTPRIO (LimitRTPRIO= in the unit)"),
                      ("mlockall", "CAP_IPC_LOCK or LimitMEMLOCK=infinity")):
        if not rt[item]["ok"]:
            out.append(f"{item}: not obtainable ({rt[item]['reason']}): {fix}")
    st = record["steal"]
    if st["steal_percent"] is not None and st["steal_percent"] >= STEAL_NOTE_PERCENT:
        out.append(f"fewer shared vCPUs: the hypervisor took {st['steal_percent']:.1f} % of the CPU time (steal) "
                   "during the run; dedicated or pinned vCPUs, or a less crowded host")
    if st["others_busy_percent"] is not None and st["others_busy_percent"] >= BUSY_NOTE_PERCENT:
        out.append(f"a quieter machine: other work used {st['others_busy_percent']:.0f} % of the CPUs during the "
                   "run (the rig's processes compete with it)")
    sl = record["loop"].get("stall")
    if sl and sl["seconds"] >= STALL_MIN_SECONDS and _aligned(stall_pick(sl)):
        out.append("a machine without a CPU quota: this one stalls every 100 ms, as an exhausted quota does (the "
                   "host's, or the cgroup's: cpu.max, docker --cpus); a VM with dedicated vCPUs, or a quota above "
                   "the pair's use, removes the stall")
    ok = [v["rate_hz"] for v in vs if v["verdict"] == "ok"]
    if len(ok) < len(vs) and (record["machine"]["cpus"] or 0) <= 2:
        out.append(f"more CPUs: {record['machine']['cpus']} here, shared by the plant, the controller and their "
                   "transport threads")
    if len(ok) < len(vs):
        if ok:
            out.append(f"a lower rate: {max(ok) / 1e3:g} kHz holds its deadlines here (control.period_s = "
                       f"{1.0 / max(ok):g})")
        out.append("for functional runs that need no wall-clock deadlines: transport.clock: lockstep (the pair "
                   "paced by command, no budgets, no watchdog on time)")
    return out


def format_report(record: dict, vs: list[dict], tips: list[str]) -> str:
    loop, tr, st, rt = record["loop"], record["transport"], record["steal"], record["rt_obtainable"]
    m = record["machine"]
    lines = [f"grind doctor: {m['cpus']} CPUs, {rt['kernel']}, load {m['loadavg_1min']:.2f}; measured at "
             f"{record['rate_hz'] / 1e3:g} kHz for {record['seconds']:g} s ({record['started_utc']})"]
    lat = loop["lateness_us"]
    lines.append(f"  loop       {loop['ticks']} ticks, lateness us p50 {lat['p50']} p99 {lat['p99']} p99.9 "
                 f"{lat['p999']} max {lat['max']}; {loop['skipped']} skipped; {loop['rt']}")
    if tr.get("available"):
        a = tr["answer_age_us_pct"]
        r = tr["rtt_us"]
        rt_ = tr["round_trip"]
        lines.append(f"  transport  {tr['kind']} ({tr['path']}): round trip us p50 {r['p50']} p99 {r['p99']} "
                     f"p99.9 {r['p999']} max {r['max']} ({rt_['answered']} of {rt_['ticks']} ticks, {rt_['lost']} "
                     f"lost); paced as the plant ({len(tr['indices'])} of {tr['total_ticks']} ticks): answer "
                     f"queued after its tick p50 {a['p50']} p99 {a['p99']} p99.9 {a['p999']} max {a['max']}, "
                     f"{tr['lost']} lost")
    else:
        lines.append(f"  transport  {tr['kind']}: not available here ({tr['reason']})")
    steal = "-" if st["steal_percent"] is None else f"{st['steal_percent']:.2f} %"
    busy = "-" if st["others_busy_percent"] is None else f"{st['others_busy_percent']:.0f} %"
    total = "-" if st["busy_percent"] is None else f"{st['busy_percent']:.0f} %"
    lines.append(f"  steal      {steal} of CPU time over the run; the CPUs were busy {total}, others' work {busy}")
    sl = loop.get("stall")
    if sl:
        steal_ms = "not readable" if sl["steal_ms_per_s"] is None else f"{sl['steal_ms_per_s']:.1f} ms/s"
        parts = [f"later than {_time_text(a['late_over_us'])}: {a['events']}" +
                 (f" (r {a['r_at_100ms']:.2f} vs chance {a['chance_r']:.2f}, phase "
                  f"{a['phase_in_100ms_of_monotonic_ms']:g} ms)" if "r_at_100ms" in a else "")
                 for a in sl["by_threshold"]]
        lines.append(f"  stall      loop wake-ups in {sl['seconds']:g} s and their alignment to the clock's 100 ms: "
                     f"{'; '.join(parts)}; max {_time_text(sl['by_threshold'][0]['late_max_us'])}; steal {steal_ms} "
                     "(all CPUs) over the loop")
    if "cpu_quota" in record:
        lines.append(f"  quota      {quota_text(record['cpu_quota'])}")

    def yn(item):
        return "yes" if item["ok"] else f"no ({item['reason']})"

    lines.append(f"  rt here    SCHED_FIFO {yn(rt['sched_fifo'])}, mlockall {yn(rt['mlockall'])}, "
                 f"cpu_dma_latency {yn(rt['cpu_dma_latency'])}, isolated CPUs "
                 f"{rt['isolated_cpus'] or 'none'}, PREEMPT_RT {'yes' if rt['preempt_rt'] else 'no'}")
    lines.append(f"verdict (a cycle misses when its answer comes later than {ANSWER_BUDGET_SHARE:g} period after "
                 f"its tick; watchdog plant.watchdog_s = {record['watchdog_s']:g} s):")
    for v in vs:
        share = "-" if v["miss_share"] is None else f"{100.0 * v['miss_share']:.3g} %"
        note = f" [{'; '.join(v['notes'])}]" if v["notes"] else ""
        stall = (f"; the bare loop stalled {v['loop_stall_ms']:.1f} ms"
                 if v["loop_stall_ms"] >= GAP_POSSIBLE_SHARE * v["watchdog_ms"] else "")
        if v["source"] == "loop only":
            share = f"at least {share}"
            gap = f"no round trip measured, watchdog {v['watchdog_ms']:g} ms{stall}"
        else:
            gap = f"longest gap {v['longest_gap_ms']:.1f} ms of {v['watchdog_ms']:g}{stall}"
        lines.append(f"  {v['rate_hz'] / 1e3:g} kHz: {v['verdict'].upper()}: {share} of cycles without their "
                     f"command (budget {v['budget_us']:g} us); watchdog trip {v['trip']} ({gap}){note}")
    lines.append(stall_verdict(loop.get("stall"), record.get("cpu_quota")))
    if tips:
        lines.append("what would improve it:")
        lines += [f"  - {t}" for t in tips]
    return "\n".join(lines)


# ---- measurements (each in a child process: apply_rt cannot be undone) ----------------------------------
def _pct(values: list[float]) -> dict:
    if not values:
        return {"p50": None, "p99": None, "p999": None, "max": None}
    v = sorted(values)

    def q(p: float) -> float:
        return round(v[min(len(v) - 1, int(p * len(v)))], 1)

    return {"p50": q(0.5), "p99": q(0.99), "p999": q(0.999), "max": round(v[-1], 1)}


LOOP_LATE_THRESHOLDS_US = (25, 50, 100, 200, 225, 250, 450, 500, 900, 1000, 2000, 5000, 10000, 20000)


def _loop_child(rate_hz: float, seconds: float, rt_json: str) -> dict:
    from hil_core.live import spin_us_for
    from hil_core.rt import RtConfig, apply_rt
    from hil_core.scheduler import FixedRateTimer
    from hil_core.timing import periodicity

    report = apply_rt(RtConfig.model_validate_json(rt_json))
    period_s = 1.0 / rate_hz
    timer = FixedRateTimer(period_s, spin_us=spin_us_for(period_s))
    n = max(1, int(seconds * rate_hz))
    lateness = []
    # the wake-ups later than STALL_LATE_US: when they came (CLOCK_MONOTONIC, ms; the end of the stall, for a
    # quota the refill at its period's start) and how late
    late_at_ms: list[float] = []
    late_us: list[float] = []
    stat0, t0 = cpu_times(), time.monotonic()
    timer.start()
    while True:
        tick = timer.wait()
        if tick.index >= n:
            break
        lateness.append(tick.lateness_ns * 1e-3)
        if lateness[-1] > STALL_LATE_US[0]:
            late_at_ms.append((tick.deadline_ns + tick.lateness_ns) * 1e-6)
            late_us.append(lateness[-1])
    stat1, wall_s = cpu_times(), time.monotonic() - t0
    steal = None
    if len(stat0) == len(stat1) == 8 and wall_s > 0:
        steal = round((stat1[7] - stat0[7]) * 1e3 / os.sysconf("SC_CLK_TCK") / wall_s, 2)
    stall = {"seconds": round(wall_s, 2), "steal_ms_per_s": steal,
             "by_threshold": [{"late_over_us": thr, "late_max_us": round(max(late_us, default=0.0), 1),
                               **periodicity([t for t, x in zip(late_at_ms, late_us, strict=True) if x > thr])}
                              for thr in STALL_LATE_US],
             "late_at_ms": [round(t, 3) for t in late_at_ms[:STALL_KEEP_EVENTS]],
             "late_us": [round(x, 1) for x in late_us[:STALL_KEEP_EVENTS]]}
    # skipped: deadlines within the run the timer passed over (not skipped_total: the last wait may jump past n)
    return {
        "ticks": len(lateness), "skipped": n - len(lateness), "rt": report.line(),
        "lateness_us": _pct(lateness),
        "late_over_us": {str(t): sum(1 for x in lateness if x > t) for t in LOOP_LATE_THRESHOLDS_US},
        "stall": stall,
    }


def _zenoh_config(listen: str | None = None, connect: str | None = None):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps([connect]))
        c.insert_json5("connect/timeout_ms", "5000")
    return c


def _spin(us: float) -> None:
    """Busy for `us` microseconds: the CPU a cycle's own work takes (the plant's physics, the law)."""
    if us > 0.0:
        end = time.perf_counter_ns() + int(us * 1e3)
        while time.perf_counter_ns() < end:
            pass


def _echo_zenoh(endpoint: str, rt_json: str, work_us: float) -> None:
    import zenoh

    from hil_core.live import io_threads_fifo
    from hil_core.rt import RtConfig, apply_rt

    rt = RtConfig.model_validate_json(rt_json)
    io_threads_fifo(rt)  # before the session, as the daemons: Zenoh's threads inherit FIFO
    s = zenoh.open(_zenoh_config(connect=endpoint))
    pub = s.declare_publisher(PONG_KEY, express=True, congestion_control=zenoh.CongestionControl.DROP,
                              priority=zenoh.Priority.REAL_TIME)
    sub = s.declare_subscriber(PING_KEY, zenoh.handlers.FifoChannel(16384))
    apply_rt(rt)
    while True:
        b = sub.recv().payload.to_bytes()
        t1 = time.monotonic_ns()
        _spin(work_us)
        pub.put(b[: _TAG.size] + _ECHO.pack(t1, time.monotonic_ns()) + PAD[: -_ECHO.size])


class _ZenohPinger:
    def __init__(self, rt, port: int):
        import zenoh

        from hil_core.live import io_threads_fifo

        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.path = f"tcp loopback {self.endpoint}, scouting off"
        io_threads_fifo(rt)
        self.s = zenoh.open(_zenoh_config(listen=self.endpoint))
        self.sub = self.s.declare_subscriber(PONG_KEY, zenoh.handlers.FifoChannel(16384))
        self.pub = self.s.declare_publisher(PING_KEY, express=True, congestion_control=zenoh.CongestionControl.DROP,
                                            priority=zenoh.Priority.REAL_TIME)
        self.waiting_since: float | None = None
        self.closed = False
        threading.Thread(target=self._waker, daemon=True).start()

    def echo_argv(self, rt_json: str, work_us: float) -> list[str]:
        return ["--child", "echo-zenoh", "--endpoint", self.endpoint, "--rt", rt_json, "--work-us", str(work_us)]

    def _waker(self) -> None:
        """A reply that never comes must not block the pinger: after LOST_WAIT_S a local wake sample."""
        while not self.closed:
            time.sleep(0.1)
            since = self.waiting_since
            if since is not None and time.monotonic() - since > LOST_WAIT_S:
                self.s.put(PONG_KEY, WAKE)

    def send(self, tag: bytes) -> None:
        self.pub.put(tag + PAD)

    def recv(self) -> bytes | None:
        """The next reply (blocking), None when it has not come within LOST_WAIT_S (the waker's sample)."""
        since = self.waiting_since = time.monotonic()
        try:
            while True:
                b = self.sub.recv().payload.to_bytes()
                if b != WAKE:
                    return b[:REPLY_SIZE]
                if time.monotonic() - since > LOST_WAIT_S:  # else a late wake sample meant for an earlier wait
                    return None
        finally:
            self.waiting_since = None

    def try_recv(self) -> bytes | None:
        while (r := self.sub.try_recv()) is not None:
            b = r.payload.to_bytes()
            if b != WAKE:
                return b[:REPLY_SIZE]
        return None

    def close(self) -> None:
        self.closed = True
        self.s.close()


def _can_config(interface: str, port: int):
    from protocol.can_config import CanConfig

    return CanConfig(interface=interface, channel="vcan0", layout="fd", udp_port=port)


def _echo_can(interface: str, port: int, rt_json: str, work_us: float) -> None:
    import can

    from hil_core.rt import RtConfig, apply_rt
    from protocol.can_transport import open_bus

    bus = open_bus(_can_config(interface, port))
    apply_rt(RtConfig.model_validate_json(rt_json))
    while True:
        f = bus.recv(1.0)
        if f is not None and f.arbitration_id == PING_CAN_ID:
            t1 = time.monotonic_ns()
            _spin(work_us)
            data = bytes(f.data[: _TAG.size]) + _ECHO.pack(t1, time.monotonic_ns()) + PAD[: -_ECHO.size]
            bus.send(can.Message(arbitration_id=PONG_CAN_ID, data=data, is_extended_id=False, is_fd=True))


class _CanPinger:
    def __init__(self, rt, port: int, interface: str):
        from protocol.can_transport import open_bus

        self.interface, self.port = interface, port
        self.path = ("SocketCAN vcan0, CAN FD frames" if interface == "socketcan" else
                     "python-can udp_multicast in a private loopback-only network namespace, CAN FD frames")
        self.bus = open_bus(_can_config(interface, port))

    def echo_argv(self, rt_json: str, work_us: float) -> list[str]:
        return ["--child", "echo-can", "--interface", self.interface, "--port", str(self.port), "--rt", rt_json,
                "--work-us", str(work_us)]

    def send(self, tag: bytes) -> None:
        import can

        self.bus.send(can.Message(arbitration_id=PING_CAN_ID, data=tag + PAD, is_extended_id=False, is_fd=True))

    def recv(self) -> bytes | None:
        deadline = time.monotonic() + LOST_WAIT_S
        while (left := deadline - time.monotonic()) > 0:
            f = self.bus.recv(left)
            if f is not None and f.arbitration_id == PONG_CAN_ID:
                return bytes(f.data[:REPLY_SIZE])
        return None

    def try_recv(self) -> bytes | None:
        f = self.bus.recv(0.0)
        while f is not None and f.arbitration_id != PONG_CAN_ID:
            f = self.bus.recv(0.0)
        return None if f is None else bytes(f.data[:REPLY_SIZE])

    def close(self) -> None:
        self.bus.shutdown()


def _ping_child(kind: str, rate_hz: float, seconds: float, rt_json: str, port: int, interface: str,
                work_us: tuple[float, float]) -> dict:
    """The transport probe: the pinger (this process) and its echo (a child), both with the rt setup."""
    from hil_core.live import spin_us_for
    from hil_core.rt import RtConfig, apply_rt
    from hil_core.scheduler import FixedRateTimer

    rt = RtConfig.model_validate_json(rt_json)
    pinger = _ZenohPinger(rt, port) if kind == "zenoh" else _CanPinger(rt, port, interface)
    echo = subprocess.Popen([sys.executable, "-m", "grind.doctor", *pinger.echo_argv(rt_json, work_us[1])])
    try:
        t_give_up = time.monotonic() + STARTUP_TIMEOUT_S
        seq = -1
        while True:  # until the echo answers a ping of its own (its session / bus is up)
            if echo.poll() is not None:
                raise RuntimeError(f"the echo process exited ({echo.returncode}) before answering")
            if time.monotonic() > t_give_up:
                raise RuntimeError(f"{STARTUP_TIMEOUT_TEXT} (a machine too loaded to start a process)")
            pinger.send(_TAG.pack(seq, 0))
            # read every reply that comes within 50 ms: one to an earlier ping, answered late while the
            # echo's session came up, must not stand in the queue ahead of this ping's reply
            t_wait = time.monotonic() + 0.05
            answered = False
            while time.monotonic() < t_wait and not answered:
                got = pinger.try_recv()
                if got is None:
                    time.sleep(0.002)
                else:
                    answered = _TAG.unpack_from(got)[0] == seq
            if answered:
                break
            seq -= 1
        time.sleep(0.05)
        while pinger.try_recv() is not None:
            pass
        report = apply_rt(rt)
        period_s = 1.0 / rate_hz
        spin_us = spin_us_for(period_s)
        n = max(1, int(seconds / 2.0 * rate_hz))
        clock = time.monotonic_ns

        # Phase 1, the raw round trip: at each tick a ping, then wait for its reply (blocking).
        rtts: list[float] = []
        transfers: list[float] = []  # the echo's send -> the pinger has the reply
        rtt_lost = 0
        timer = FixedRateTimer(period_s, spin_us=spin_us)
        timer.start()
        while (tick := timer.wait()).index < n:
            t0 = clock()
            pinger.send(_TAG.pack(tick.index, t0))
            while (got := pinger.recv()) is not None and _TAG.unpack_from(got)[0] != tick.index:
                pass  # a reply to an earlier ping that had been given up
            t3 = clock()
            if got is None:
                rtt_lost += 1
            else:
                rtts.append((t3 - t0) * 1e-3)
                transfers.append((t3 - _ECHO.unpack_from(got, _TAG.size)[1]) * 1e-3)
            _spin(work_us[0])
        rtt_skipped = n - len(rtts) - rtt_lost
        time.sleep(0.05)
        while pinger.try_recv() is not None:
            pass

        # Phase 2, as the plant runs: at each tick take what is queued (no wait), then send the next ping.
        # The plant finds its command queued at its next tick and does not wake for it: the answer's age is
        # the echo's send time after the tick's deadline plus the reply's median transfer from phase 1. A
        # stall of the pinger itself skips ticks (plant time is cycle count: a stalled plant runs no cycles).
        pending: dict[int, int] = {}  # tick index -> its deadline, ns
        echo_sent: dict[int, int] = {}  # tick index -> the echo's reply sent after that deadline, ns
        indices: list[int] = []
        stale = 0

        def drain() -> None:
            nonlocal stale
            while (got := pinger.try_recv()) is not None:
                k = _TAG.unpack_from(got)[0]
                deadline = pending.pop(k, None)
                if deadline is None:
                    stale += 1
                else:
                    echo_sent[k] = _ECHO.unpack_from(got, _TAG.size)[1] - deadline

        timer = FixedRateTimer(period_s, spin_us=spin_us)
        timer.start()
        while (tick := timer.wait()).index < n:
            drain()
            indices.append(tick.index)
            pending[tick.index] = tick.deadline_ns
            pinger.send(_TAG.pack(tick.index, clock()))
            _spin(work_us[0])  # the plant's physics after its send
        t_end = time.monotonic() + 0.2  # the last answers
        while time.monotonic() < t_end and pending:
            time.sleep(0.005)
            drain()
        transfer_us = _pct(transfers)["p50"] or 0.0
        ages = [max(0, int(round(echo_sent[k] * 1e-3 + transfer_us))) if k in echo_sent else LOST_AGE_US
                for k in indices]
        return {"available": True, "kind": kind, "path": pinger.path, "rt": report.line(),
                "round_trip": {"ticks": n, "answered": len(rtts), "lost": rtt_lost, "skipped": rtt_skipped},
                "rtt_us": _pct(rtts), "transfer_us": _pct(transfers),
                "total_ticks": n, "skipped": n - len(indices), "lost": len(pending), "stale_replies": stale,
                "answer_age_us_pct": _pct([float(a) for a in ages if a >= 0]), "indices": indices,
                "answer_age_us": ages}
    finally:
        echo.kill()
        echo.wait()
        pinger.close()


def _rt_probe_child(dma_us: int) -> dict:
    """Try each real-time item once (this child exits afterwards: nothing it obtained outlives it)."""
    from hil_core.rt import RtConfig, apply_rt

    def each(**kw) -> dict:
        r = apply_rt(RtConfig(**{"sched_fifo": False, "mlockall": False, "timer_slack_ns": None,
                                 "gc_freeze": False, **kw}))
        return {"ok": r.ok, "reason": "; ".join(i.reason for i in r.missing)}

    return {"mlockall": each(mlockall=True), "cpu_dma_latency": each(cpu_dma_latency_us=dma_us),
            "sched_fifo": each(sched_fifo=True, priority=80)}


def _read_text(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def kernel_facts() -> dict:
    realtime = _read_text("/sys/kernel/realtime")
    version = platform.uname().version
    return {"isolated_cpus": _read_text("/sys/devices/system/cpu/isolated") or "",
            "nohz_full": _read_text("/sys/devices/system/cpu/nohz_full") or "",
            "preempt_rt": realtime == "1" or "PREEMPT_RT" in version,
            "kernel": f"{platform.release()} {version}"}


def cpu_times() -> list[int]:
    """The machine's /proc/stat 'cpu' counters (USER_HZ ticks): user nice system idle iowait irq softirq steal."""
    try:
        with open(PROC_STAT) as f:
            for line in f:
                if line.startswith("cpu "):
                    return [int(v) for v in line.split()[1:9]]
    except (OSError, ValueError):
        pass  # not readable here (a sandbox, not Linux): the steal figures say "-" / "not readable"
    return []


def cpu_quota(root: Path = CGROUP_ROOT, proc_cgroup: str = "/proc/self/cgroup") -> dict:
    """The CFS bandwidth quotas over this process where readable: cgroup v2 cpu.max, v1 cpu.cfs_quota_us and
    cpu.cfs_period_us, at the hierarchy's root as this process sees it and along its own cgroup's path (a
    quota on any of them throttles it). {"files": [{"path", "quota_us", "period_us", "cpus"}...]}, with a
    "reason" when none could be read."""
    own: dict[str, str] = {}  # controller list ("" for v2) -> this process's cgroup path
    for line in (_read_text(proc_cgroup) or "").splitlines():
        parts = line.split(":", 2)
        if len(parts) == 3:
            own[parts[1]] = parts[2]

    def chain(base: Path, rel: str) -> list[Path]:
        rel_parts = [p for p in rel.split("/") if p]
        return list(dict.fromkeys([base, *(base.joinpath(*rel_parts[:k]) for k in range(1, len(rel_parts) + 1))]))

    files: list[dict] = []
    for d in chain(root, own.get("", "")):
        text = _read_text(str(d / "cpu.max"))
        q = parse_cpu_max(text) if text is not None else None
        if q:
            files.append({"path": str(d / "cpu.max"), **q})
    v1_rel = next((path for ctl, path in own.items() if "cpu" in ctl.split(",")), "")
    seen: set[Path] = set()
    for base in (root / "cpu", root / "cpu,cpuacct"):  # one is often a link to the other
        if not base.is_dir() or base.resolve() in seen:
            continue
        seen.add(base.resolve())
        for d in chain(base, v1_rel):
            quota, period = _read_text(str(d / "cpu.cfs_quota_us")), _read_text(str(d / "cpu.cfs_period_us"))
            q = parse_cfs(quota, period) if quota is not None and period is not None else None
            if q:
                files.append({"path": str(d / "cpu.cfs_quota_us"), **q})
    out: dict = {"files": files}
    if not files:
        out["reason"] = f"no readable cpu.max or cpu.cfs_quota_us under {root}"
    return out


def steal_over(before: list[int], after: list[int], own_cpu_s: float) -> dict:
    """Steal and the share of the CPUs others used, in percent of the CPU time over the run."""
    if len(before) < 8 or len(after) < 8:
        return {"steal_percent": None, "others_busy_percent": None, "busy_percent": None}
    d = [a - b for a, b in zip(after, before, strict=True)]
    total = sum(d) or 1
    hz = os.sysconf("SC_CLK_TCK")
    busy = total - d[3] - d[4] - d[7]
    others = max(0.0, busy - own_cpu_s * hz)
    return {"steal_percent": round(100.0 * d[7] / total, 2), "busy_percent": round(100.0 * busy / total, 1),
            "others_busy_percent": round(100.0 * others / total, 1)}


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_child(argv: list[str], timeout_s: float, prefix: list[str] | None = None) -> dict:
    cmd = [*(prefix or []), sys.executable, "-m", "grind.doctor", *argv]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p))
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env)
    lines = out.stdout.strip().splitlines()
    if out.returncode != 0 or not lines:
        tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"exit {out.returncode}: {tail}")
    return json.loads(lines[-1])


def _can_interface() -> tuple[str | None, list[str] | None, str]:
    """(python-can interface, command prefix, why not) for the native CAN path here."""
    if Path("/sys/class/net/vcan0").exists():
        return "socketcan", None, ""
    if NETNS_RUN.exists():
        probe = subprocess.run([str(NETNS_RUN), "true"], capture_output=True, timeout=10)
        if probe.returncode == 0:
            return "udp_multicast", [str(NETNS_RUN)], ""
        return None, None, "no vcan0, and no private network namespace for udp_multicast (unshare failed)"
    return None, None, "no vcan0, and tools/netns_run.sh is not here for udp_multicast"


def measure(rate_hz: float, seconds: float, transport: str, rt, watchdog_s: float,
            work_us: tuple[float, float] = (0.0, 0.0)) -> dict:
    """Run the measurements (children) and return the record the verdicts are computed from."""
    rt_json = rt.model_dump_json()
    half = seconds / 2.0
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    load = os.getloadavg()[0]
    stat0, self0 = cpu_times(), os.times()
    rt_obt = {**_run_child(["--child", "rt-probe", "--dma-us", str(rt.cpu_dma_latency_us or 0)], 120),
              **kernel_facts()}
    loop = _run_child(["--child", "loop", "--rate-hz", str(rate_hz), "--seconds", str(half), "--rt", rt_json],
                      half + 120)
    argv = ["--child", "ping", "--kind", transport, "--rate-hz", str(rate_hz), "--seconds", str(half),
            "--rt", rt_json, "--port", str(_free_port() if transport == "zenoh" else 43113 + os.getpid() % 1000),
            "--work-us", f"{work_us[0]:g},{work_us[1]:g}"]
    prefix = None
    reason = ""
    if transport == "can":
        interface, prefix, reason = _can_interface()
        argv += ["--interface", interface or ""]
    if transport == "can" and interface is None:
        tr = {"available": False, "kind": transport, "reason": reason}
    else:
        try:
            tr = {**_run_child(argv, half + 150, prefix), "work_us": {"plant": work_us[0], "controller": work_us[1]}}
        except (RuntimeError, subprocess.TimeoutExpired, ValueError) as e:
            tr = {"available": False, "kind": transport, "reason": f"the probe failed: {e}"}
    self1, stat1 = os.times(), cpu_times()
    own_s = (self1.children_user - self0.children_user) + (self1.children_system - self0.children_system)
    return {
        "version": 1,
        "started_utc": started,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "watchdog_s": watchdog_s,
        "machine": {"node": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
                    "loadavg_1min": load},
        "rt_held": rt.model_dump(),
        "rt_obtainable": rt_obt,
        "loop": loop,
        "transport": tr,
        "steal": steal_over(stat0, stat1, own_s),
        "cpu_quota": cpu_quota(),
    }


# ---- command line ---------------------------------------------------------------------------------------
def register(sub) -> None:
    sp = sub.add_parser("doctor", help="can this machine hold the rig's deadlines? (loop, transport, steal, rt)")
    sp.add_argument("--rate-hz", type=float, default=1000.0, help="pacing of the loop and transport probes (Hz)")
    sp.add_argument("--seconds", type=float, default=10.0, help="measurement time, split between the loop and "
                    "the transport probe (s)")
    sp.add_argument("--transport", choices=("zenoh", "can"), default="zenoh")
    sp.add_argument("--config", help="take the rt section and plant.watchdog_s from this config (default: the "
                    "built-in defaults)")
    sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    sp.add_argument("--work-us", default="0,0", metavar="PLANT,CONTROLLER",
                    help="busy time per cycle emulating the pair's own work: the pinger after each answer, "
                    "the echo before it (us)")
    sp.add_argument("--json", metavar="PATH", help="also write the measurements and verdicts as JSON")
    sp.add_argument("--from", dest="from_json", metavar="JSON", help="measure nothing: judge the measurements "
                    "recorded in a --json file of an earlier run again")
    sp.set_defaults(func=cmd_doctor)


def cmd_doctor(args) -> int:
    from grind.args import make_out_dir
    from hil_core.config import Config, ConfigError
    from hil_core.live import rt_config

    if not (1.0 <= args.rate_hz <= 20000.0):
        raise ConfigError("--rate-hz", f"must be in [1, 20000] Hz, got {args.rate_hz:g}")
    if not (0.2 <= args.seconds <= 3600.0):
        raise ConfigError("--seconds", f"must be in [0.2, 3600] s, got {args.seconds:g}")
    if args.config:
        from hil_core.config_load import load_config

        cfg = load_config(args.config, args.set or ())
    elif args.set:
        raise ConfigError("--set", "needs --config")
    else:
        cfg = Config()
    try:
        work_us = tuple(float(x) for x in args.work_us.split(","))
    except ValueError:
        work_us = ()
    if len(work_us) != 2 or not all(0.0 <= w <= 1e6 / args.rate_hz for w in work_us):
        raise ConfigError("--work-us", f"expected PLANT,CONTROLLER in [0, one period] us, got {args.work_us!r}")
    if args.json:
        if Path(args.json).is_dir():
            raise ConfigError("--json", f"{args.json} is a directory: give a file name")
        make_out_dir(Path(args.json).parent, "--json")  # before measuring, not after
    if args.from_json:
        try:
            record = json.loads(Path(args.from_json).read_text())["measurements"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ConfigError("--from", f"cannot read measurements from {args.from_json}: {e}") from None
    else:
        try:
            record = measure(args.rate_hz, args.seconds, args.transport, rt_config(cfg.rt, False),
                             cfg.plant.watchdog_s, work_us)
        except (RuntimeError, subprocess.TimeoutExpired, ValueError) as e:
            # a machine so loaded that a child process cannot even start in time: that is the answer too
            print(f"grind doctor: could not measure ({e}): the machine may be too loaded to start a process in time",
                  file=sys.stderr)
            return 3
    try:
        vs = verdicts(record)
        tips = improvements(record, vs)
        report = format_report(record, vs, tips)
    except (KeyError, TypeError, AttributeError) as e:
        if not args.from_json:
            raise  # our own measurement: a bug, not bad input
        raise ConfigError("--from", f"{args.from_json} is not a `grind doctor --json` record "
                          f"({type(e).__name__}: {e})") from None
    print(report)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"measurements": record, "verdicts": vs, "improvements": tips}) + "\n")
        print(f"wrote {path}")
    return 0


def _child_main(argv: list[str]) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="grind.doctor")
    ap.add_argument("--child", required=True, choices=("loop", "ping", "echo-zenoh", "echo-can", "rt-probe"))
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--rt", default="{}")
    ap.add_argument("--kind", default="zenoh")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--interface", default="")
    ap.add_argument("--endpoint", default="")
    ap.add_argument("--dma-us", type=int, default=0)
    ap.add_argument("--work-us", default="0")
    a = ap.parse_args(argv)
    if a.child == "echo-zenoh":
        _echo_zenoh(a.endpoint, a.rt, float(a.work_us))
    elif a.child == "echo-can":
        _echo_can(a.interface, a.port, a.rt, float(a.work_us))
    elif a.child == "loop":
        print(json.dumps(_loop_child(a.rate_hz, a.seconds, a.rt)))
    elif a.child == "ping":
        plant_us, controller_us = (float(x) for x in a.work_us.split(","))
        print(json.dumps(_ping_child(a.kind, a.rate_hz, a.seconds, a.rt, a.port, a.interface,
                                     (plant_us, controller_us))))
    else:
        print(json.dumps(_rt_probe_child(a.dma_us)))
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
