"""grind doctor: the verdict logic on recorded measurements (pure), the run-end note on missed deadlines, and
the command itself (a short run: well-formed output and JSON; no machine timing is asserted)."""

import json
import math
import subprocess
import sys

import pytest
from conftest import ROOT

from grind.doctor import STARTUP_TIMEOUT_TEXT, improvements, rate_verdict, verdicts
from grind.launcher import deadlines_note
from hil_core.timing import missed_deadlines_note

PACING_HZ = 1000.0


def record(ages_us, indices=None, total_ticks=None, loop_max_us=50.0, steal_percent=0.0, others_percent=5.0,
           dma_held=None, dma_ok=True, isolated="", preempt_rt=False, cpus=2, transport=True):
    """A measurement record as grind.doctor.measure writes it, with the transport's answer ages given."""
    indices = list(range(len(ages_us))) if indices is None else indices
    ok = {"ok": True, "reason": ""}
    tr = {"available": True, "kind": "zenoh", "total_ticks": total_ticks or (indices[-1] + 1 if indices else 0),
          "indices": indices, "answer_age_us": list(ages_us)}
    if not transport:
        tr = {"available": False, "kind": "can", "reason": "no vcan0"}
    return {
        "rate_hz": PACING_HZ, "seconds": 10.0, "watchdog_s": 0.020, "machine": {"cpus": cpus},
        "rt_held": {"cpu_dma_latency_us": dma_held},
        "rt_obtainable": {"sched_fifo": ok, "mlockall": ok,
                          "cpu_dma_latency": ok if dma_ok else {"ok": False, "reason": "PermissionError"},
                          "isolated_cpus": isolated, "preempt_rt": preempt_rt, "kernel": "6.1 #1 SMP"},
        "loop": {"ticks": 5000, "skipped": 0, "lateness_us": {"p50": 0.1, "p99": 20.0, "p999": 200.0,
                                                               "max": loop_max_us},
                 "late_over_us": {"225": 12, "450": 6, "900": 3}},
        "transport": tr,
        "steal": {"steal_percent": steal_percent, "others_busy_percent": others_percent, "busy_percent": 40.0},
    }


def quiet_vm() -> dict:
    """5000 ticks: answers 150..350 us after their tick, two of them 1.2 ms late (the 2026-12-16 evening)."""
    ages = [150 + (k * 37) % 200 for k in range(5000)]
    ages[1000] = ages[4000] = 1200
    return record(ages, loop_max_us=300.0)


def busy_vm() -> dict:
    """The issue's busy hour: answers p50 ~550 us, one in five past 0.9 ms, and a 25 ms stall of the echo
    (the pings of those 25 ticks answered in a burst after it), a 3 ms stall of the bare loop."""
    ages = [450 + (k * 53) % 200 for k in range(5000)]
    for k in range(0, 5000, 5):
        ages[k] = 1100
    for j in range(25):
        ages[2000 + j] = 25000 - 1000 * j
    return record(ages, loop_max_us=3000.0, steal_percent=4.2, others_percent=70.0)


def by_rate(vs):
    return {v["rate_hz"]: v for v in vs}


def test_quiet_and_busy_records_give_different_verdicts():
    quiet, busy = by_rate(verdicts(quiet_vm())), by_rate(verdicts(busy_vm()))
    assert quiet[1000.0]["verdict"] == "ok" and quiet[1000.0]["trip"] == "unlikely"
    assert quiet[1000.0]["miss_share"] == pytest.approx(2 / 5000)
    assert busy[1000.0]["verdict"] == "too slow" and busy[1000.0]["trip"] == "likely"
    assert busy[1000.0]["miss_share"] > 0.2
    # quiet: 2 kHz (budget 450 us) still holds, 4 kHz (225 us) does not: most answers take longer
    assert quiet[2000.0]["verdict"] == "ok"
    assert quiet[4000.0]["verdict"] == "too slow" and quiet[4000.0]["miss_share"] > 0.5
    assert [v["rate_hz"] for v in verdicts(quiet_vm())] == [1000.0, 2000.0, 4000.0]
    assert quiet[2000.0]["notes"] and not quiet[1000.0]["notes"]  # other rates are said to be estimated


def test_miss_share_is_the_share_of_answers_past_0p9_period():
    # every 10th answer 950 us after its tick, the rest 100 us: 10 % at 1 kHz (budget 900 us) and at 2 and
    # 4 kHz alike (both budgets are above 100 us); 200 us answers would be in at 4 kHz (225) but not at 8 kHz
    ages = [950 if k % 10 == 0 else 100 for k in range(4000)]
    for rate in (1000.0, 2000.0, 4000.0):
        v = rate_verdict(record(ages), rate)
        assert v["miss_share"] == pytest.approx(0.1)
        assert v["budget_us"] == pytest.approx(0.9e6 / rate)
        assert v["longest_gap_ms"] == pytest.approx(2.0)  # a miss between two answered ticks
        assert v["trip"] == "unlikely"  # runs of 20+ misses at p = 0.1: ~1e-20 per cycle
        assert v["verdict"] == "too slow"  # 10 % of cycles without their command
    ages = [200] * 1000
    assert rate_verdict(record(ages), 4000.0)["miss_share"] == 0.0
    assert rate_verdict(record(ages), 8000.0)["miss_share"] == 1.0


def test_the_watchdog_needs_a_gap_as_long_as_plant_watchdog_s():
    # answered ticks 0..99, then 19 ticks late (2 ms), then answered again: 20 ms without a timely command
    def with_late_run(n_late):
        ages = [100] * 100 + [2000] * n_late + [100] * 100
        return rate_verdict(record(ages), 1000.0)

    assert with_late_run(19)["longest_gap_ms"] == pytest.approx(20.0)
    assert with_late_run(19)["trip"] == "likely"
    assert with_late_run(18)["trip"] == "possible"  # 19 ms: more than half the watchdog
    assert with_late_run(5)["trip"] == "unlikely"
    # the same 20 ms gap at 4 kHz is 80 cycles: the watchdog is time, not cycles
    v = rate_verdict(record([100] * 100 + [2000] * 19 + [100] * 100), 4000.0)
    assert v["watchdog_cycles"] == 80 and v["trip"] == "likely"


def test_lost_answers_count_as_cycles_without_their_command_and_the_pingers_own_stalls_do_not():
    # the pinger skipped ticks 100..129 (its own stall: a stalled plant runs no cycles); the first reply
    # never came; from tick 200 the echo answered 25 ticks in a row 3 ms late (it was stalled)
    indices = list(range(100)) + list(range(130, 300))
    ages = [100] * len(indices)
    ages[0] = -1
    for i in range(indices.index(200), indices.index(225)):
        ages[i] = 3000
    v = rate_verdict(record(ages, indices=indices, total_ticks=300), 1000.0)
    assert v["miss_share"] == pytest.approx(26 / 270)
    assert v["longest_gap_ms"] == pytest.approx(26.0) and v["trip"] == "likely"
    ages[indices.index(200):indices.index(225)] = [100] * 25
    v = rate_verdict(record(ages, indices=indices, total_ticks=300), 1000.0)
    assert v["miss_share"] == pytest.approx(1 / 270) and v["longest_gap_ms"] == pytest.approx(2.0)


def test_many_independent_misses_can_trip_the_watchdog_too():
    # 70 % of answers late, never 20 in a row in the sample: at 1 kHz a minute-long run expects many runs of
    # 20 (0.7^20 x 0.3 x 60000 = 14)
    ages = [2000 if (k % 10) < 7 else 100 for k in range(3000)]
    v = rate_verdict(record(ages), 1000.0)
    assert v["longest_gap_ms"] < 20.0
    assert v["expected_trips_per_min"] == pytest.approx(60000 * 0.3 * 0.7 ** 20, rel=1e-3)
    assert v["trip"] == "likely"


def test_a_loop_stall_makes_a_trip_possible_and_without_a_transport_the_loop_gives_a_lower_bound():
    # a 25 ms stall of the bare loop: the controller could stall as long (a trip) or the whole VM did (the
    # plant stalls too: none): possible, not likely
    v = rate_verdict(record([100] * 1000, loop_max_us=25000.0), 1000.0)
    assert v["loop_stall_ms"] == pytest.approx(25.0) and v["longest_gap_ms"] == pytest.approx(1.0)
    assert v["trip"] == "possible" and v["verdict"] == "marginal"
    assert rate_verdict(record([100] * 1000, loop_max_us=9000.0), 1000.0)["trip"] == "unlikely"
    v = rate_verdict(record([], transport=False), 2000.0)
    assert v["source"] == "loop only" and "lower bound" in v["notes"][-1]
    assert v["miss_share"] == pytest.approx(6 / 5000)  # loop ticks later than 450 us
    assert v["verdict"] == "unknown"  # the loop holds; without the round trip that is no "ok"
    late = record([], transport=False)
    late["loop"]["late_over_us"]["900"] = 100  # 2 % of the loop's ticks later than 0.9 period: too slow anyway
    assert rate_verdict(late, 1000.0)["verdict"] == "too slow"


def test_improvements_follow_what_was_measured_and_what_is_obtainable():
    q = quiet_vm()
    tips = " | ".join(improvements(q, verdicts(q)))
    assert "isolated CPUs" in tips and "RT kernel" in tips
    assert "rt.cpu_dma_latency_us: 0" in tips  # obtainable, not held
    assert "lockstep" in tips  # 4 kHz does not hold
    assert "steal" not in tips
    q = record([100] * 1000, dma_held=0, isolated="1", preempt_rt=True)
    tips = " | ".join(improvements(q, verdicts(q)))
    assert "isolated" not in tips and "RT kernel" not in tips and "PM QoS" not in tips
    assert "lockstep" not in tips and "more CPUs" not in tips  # every rate holds
    b = busy_vm()
    tips = " | ".join(improvements(b, verdicts(b)))
    assert "4.2 % of the CPU time (steal)" in tips and "other work used 70 %" in tips
    tips = " | ".join(improvements(record([100] * 10, dma_ok=False), []))
    assert "not obtainable (PermissionError)" in tips


def test_a_run_stopped_on_missed_deadlines_says_so_and_points_to_the_doctor():
    watchdog = "fault: watchdog: no valid command for 20 ms (plant.watchdog_s = 0.02 s)"
    note = missed_deadlines_note(watchdog, 295, 85, 0.001)
    assert "stopped on missed deadlines" in note and "grind doctor" in note and "85 of 295" in note
    ctrl = "fault: 21 consecutive misses (> timing.consecutive_miss_limit_s = 0.02 s) at t=0.3 s"
    assert "grind doctor" in missed_deadlines_note(ctrl, 300, 21, 0.0005)
    assert "2 kHz" in missed_deadlines_note(ctrl, 300, 21, 0.0005)
    assert "missed its deadlines" in missed_deadlines_note("ok", 1000, 20, 0.001)  # 2 % > 1 %
    assert missed_deadlines_note("ok", 1000, 10, 0.001) == ""  # 1 %: no note
    assert missed_deadlines_note("peer lost: no state from the plant for 2000 ms", 1000, 0, 0.001) == ""
    # grind up: either side's status, the plant's counts
    ctrl_m = {"status": "fault: the plant tripped (watchdog: no valid command for 20 ms)",
              "timing": {"cycles": 290, "misses": 3}}
    assert "85 of 295" in deadlines_note(ctrl_m, {"status": "fault: watchdog: ...",
                                                   "timing": {"cycles": 295, "misses": 85}}, 0.001)
    assert deadlines_note({"status": "ok", "timing": {"cycles": 100, "misses": 0}}, None, 0.001) == ""


def test_a_controller_killed_mid_run_is_not_called_a_missed_deadline():
    """kill -9 of the controller: the plant's watchdog trips (it cannot tell dead from late), but grind up knows
    the controller died by a signal, so it does not send the user to grind doctor."""
    plant_m = {"status": "peer lost: watchdog: no valid command for 20 ms (plant.watchdog_s = 0.02 s)",
               "timing": {"cycles": 2598, "misses": 25}}
    ctrl_m = {"status": "did not end cleanly (metrics recomputed by grind report from the streamed files)",
              "timing": {"cycles": 2046, "misses": 0}}
    assert deadlines_note(ctrl_m, plant_m, 0.001, {"plant": 4, "controller": -9}) == ""
    assert "stopped on missed deadlines" in deadlines_note(ctrl_m, plant_m, 0.001, {"plant": 4, "controller": 4})
    assert "stopped on missed deadlines" in deadlines_note(ctrl_m, plant_m, 0.001)


def _doctor(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "grind.cli", "doctor", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_the_command_runs_in_seconds_and_writes_well_formed_json(tmp_path, capsys):
    path = tmp_path / "doctor.json"
    r = _doctor("--seconds", "1", "--json", str(path))
    assert r.returncode == 0, r.stderr
    out = r.stdout
    for head in ("  loop ", "  transport ", "  steal ", "  rt here ", "verdict"):
        assert head in out, out
    for rate in ("1 kHz:", "2 kHz:", "4 kHz:"):
        line = next(ln for ln in out.splitlines() if ln.strip().startswith(rate))
        assert any(v in line for v in ("OK", "MARGINAL", "TOO SLOW", "UNKNOWN")) and "watchdog trip" in line
    doc = json.loads(path.read_text())
    m = doc["measurements"]
    assert m["rate_hz"] == 1000.0 and m["loop"]["ticks"] + m["loop"]["skipped"] == 500
    tr = m["transport"]
    if not tr["available"] and STARTUP_TIMEOUT_TEXT in tr["reason"]:
        pytest.skip(f"this host was too loaded to start the echo process: {tr['reason']}")
    assert tr["available"], tr.get("reason")
    assert tr["kind"] == "zenoh" and tr["total_ticks"] == tr["round_trip"]["ticks"] == 250
    assert len(tr["indices"]) == len(tr["answer_age_us"]) == 250 - tr["skipped"]
    assert tr["rtt_us"]["p50"] > 0 and tr["round_trip"]["answered"] + tr["round_trip"]["lost"] <= 250
    assert all(isinstance(a, int) for a in tr["answer_age_us"])
    assert set(m["rt_obtainable"]) >= {"sched_fifo", "mlockall", "cpu_dma_latency", "isolated_cpus", "preempt_rt"}
    assert m["steal"]["steal_percent"] is None or 0.0 <= m["steal"]["steal_percent"] <= 100.0
    vs = doc["verdicts"]
    assert [v["rate_hz"] for v in vs] == [1000.0, 2000.0, 4000.0]
    for v in vs:
        assert v["verdict"] in ("ok", "marginal", "too slow", "unknown")
        assert v["trip"] in ("likely", "possible", "unlikely")
        assert 0.0 <= v["miss_share"] <= 1.0 and math.isfinite(v["longest_gap_ms"])
    assert doc["verdicts"] == verdicts(m)  # the verdicts are a function of the recorded measurements
    assert isinstance(doc["improvements"], list)
    sl = m["loop"]["stall"]  # the stall check rides on the loop's own ticks: 0.5 s here, too short to tell a period
    assert sl["seconds"] > 0.3 and [a["late_over_us"] for a in sl["by_threshold"]] == [100.0, 1000.0, 10000.0]
    assert len(sl["late_at_ms"]) == len(sl["late_us"]) == sl["by_threshold"][0]["events"]
    assert all(x > 100.0 for x in sl["late_us"])
    assert sl["steal_ms_per_s"] is None or sl["steal_ms_per_s"] >= 0.0
    assert "files" in m["cpu_quota"] and "  stall " in out and "  quota " in out
    assert "machine: too short to tell a 100 ms stall" in out
    assert tr["work_us"] == {"plant": 0.0, "controller": 0.0}  # the raw round trip by default
    # --from judges the recorded measurements again, measuring nothing: the same verdict lines
    from grind.cli import main

    assert main(["doctor", "--from", str(path), "--json", str(tmp_path / "again.json")]) == 0
    again = capsys.readouterr().out
    assert [ln for ln in again.splitlines() if "kHz:" in ln] == [ln for ln in out.splitlines() if "kHz:" in ln]
    assert json.loads((tmp_path / "again.json").read_text())["verdicts"] == vs


def test_can_is_measured_natively_or_said_to_be_unavailable(tmp_path):
    path = tmp_path / "can.json"
    r = _doctor("--seconds", "0.6", "--transport", "can", "--json", str(path))
    assert r.returncode == 0, r.stderr
    tr = json.loads(path.read_text())["measurements"]["transport"]
    assert tr["kind"] == "can"
    if tr["available"]:
        assert tr["total_ticks"] == 150 and "CAN FD frames" in tr["path"]
    else:
        assert "not available here" in r.stdout and tr["reason"]


def test_bad_arguments_exit_2_naming_them(capsys):
    from grind.cli import main

    for args, key in ((["--rate-hz", "0"], "--rate-hz"), (["--work-us", "100"], "--work-us"),
                      (["--from", str(ROOT / "no-such.json")], "--from"), (["--set", "rt.priority=50"], "--set"),
                      (["--config", str(ROOT / "configs" / "case3_1khz_tuned.yaml"), "--set", "rt.priority=500"],
                       "rt.priority")):
        assert main(["doctor", *args]) == 2, args
        assert key in capsys.readouterr().err, args


def test_without_vcan0_or_a_network_namespace_can_is_not_available_here(monkeypatch, tmp_path):
    import grind.doctor as doctor
    from hil_core.rt import RtConfig

    real_exists = doctor.Path.exists
    monkeypatch.setattr(doctor, "NETNS_RUN", tmp_path / "no-netns_run.sh")
    monkeypatch.setattr(doctor.Path, "exists",
                        lambda self: False if str(self) == "/sys/class/net/vcan0" else real_exists(self))
    m = doctor.measure(1000.0, 0.4, "can", RtConfig(sched_fifo=False, mlockall=False), 0.02)
    assert m["transport"] == {"available": False, "kind": "can",
                              "reason": "no vcan0, and tools/netns_run.sh is not here for udp_multicast"}
    vs = doctor.verdicts(m)
    assert all(v["source"] == "loop only" and v["verdict"] in ("unknown", "too slow") for v in vs)
    text = doctor.format_report(m, vs, doctor.improvements(m, vs))
    assert "transport  can: not available here (no vcan0" in text


# ---- the machine's 100 ms stall: the alignment statistic, the cgroup quota, the verdict's wording -------------
def test_events_every_100_ms_align_and_their_phase_is_recovered_random_ones_sit_at_chance():
    import numpy as np

    from hil_core.timing import periodicity

    t_ms = 5_000.0 + 23.0 + 100.0 * np.arange(40)  # a stall at 23 ms of every 100 ms of the clock, 4 s
    p = periodicity(t_ms)
    assert p["r_at_100ms"] == pytest.approx(1.0, abs=1e-6)
    assert p["chance_r"] == pytest.approx(1 / math.sqrt(40), abs=0.01)
    assert p["phase_in_100ms_of_monotonic_ms"] == pytest.approx(23.0, abs=0.1)
    assert p["best_period_ms"] in (pytest.approx(50.0, abs=0.1), pytest.approx(100.0, abs=0.1))  # 50 divides 100
    assert p["r_at_250ms"] < 0.5  # 2.5 periods of 100 ms: the phases of 250 ms alternate
    jittered = t_ms + np.random.default_rng(1).normal(0.0, 5.0, len(t_ms))  # +-5 ms: still aligned
    assert periodicity(jittered)["r_at_100ms"] > 0.9
    rng = np.random.default_rng(7)
    for _ in range(5):  # uniform random times over 20 s: r near 1 / sqrt(N) (Rayleigh: N r^2 ~ Exp(1))
        q = periodicity(rng.uniform(0.0, 20_000.0, 400))
        assert q["chance_r"] == pytest.approx(0.05) and q["r_at_100ms"] < 3 * q["chance_r"]
    assert periodicity([1.0, 2.0]) == {"events": 2}


def test_the_cgroup_cpu_quota_parsers():
    from grind.doctor import parse_cfs, parse_cpu_max

    assert parse_cpu_max("max 100000") == {"quota_us": None, "period_us": 100000, "cpus": None}
    assert parse_cpu_max("200000 100000") == {"quota_us": 200000, "period_us": 100000, "cpus": 2.0}
    assert parse_cpu_max("50000 100000\n")["cpus"] == 0.5
    assert parse_cpu_max("max")["period_us"] == 100000  # the kernel's default period
    for bad in ("", "lots 100000", "100000 0", "1 2 3"):
        assert parse_cpu_max(bad) is None, bad
    assert parse_cfs("-1", "100000") == {"quota_us": None, "period_us": 100000, "cpus": None}
    assert parse_cfs("150000\n", "100000\n") == {"quota_us": 150000, "period_us": 100000, "cpus": 1.5}
    assert parse_cfs("x", "100000") is None and parse_cfs("1000", "0") is None


def test_the_cpu_quota_is_read_from_v2_and_v1_files_and_said_not_readable_without_them(tmp_path):
    from grind.doctor import cpu_quota, quota_text

    v2 = tmp_path / "v2"
    (v2 / "docker" / "abc").mkdir(parents=True)
    (v2 / "docker" / "abc" / "cpu.max").write_text("200000 100000\n")
    (tmp_path / "cg2").write_text("0::/docker/abc\n")
    q = cpu_quota(v2, str(tmp_path / "cg2"))
    assert q["files"] == [{"path": str(v2 / "docker" / "abc" / "cpu.max"), "quota_us": 200000, "period_us": 100000,
                           "cpus": 2.0}]
    assert "2 CPUs (200000 us per 100000 us)" in quota_text(q)
    v1 = tmp_path / "v1"
    (v1 / "cpu").mkdir(parents=True)
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    (v1 / "cpu,cpuacct").symlink_to(v1 / "cpu")  # as systemd mounts it: read once
    (tmp_path / "cg1").write_text("4:memory:/x\n1:cpu,cpuacct:/\n0::/\n")
    q = cpu_quota(v1, str(tmp_path / "cg1"))
    assert [f["cpus"] for f in q["files"]] == [None] and "no quota" in quota_text(q)
    q = cpu_quota(tmp_path / "nothing", str(tmp_path / "no-such-file"))
    assert q["files"] == [] and quota_text(q).startswith("cgroup CPU quota not readable")


def test_without_proc_stat_the_steal_is_not_readable(monkeypatch, tmp_path):
    import grind.doctor as doctor

    monkeypatch.setattr(doctor, "PROC_STAT", str(tmp_path / "no-stat"))
    assert doctor.cpu_times() == []
    assert doctor.steal_over([], [], 0.0)["steal_percent"] is None


def stall(events=30, r=0.8, steal=5.0, seconds=5.0, big=None):
    """A loop's stall record: `events` wake-ups later than 100 us at alignment r; `big` = (events, r) later than
    10 ms (none by default), with 20 more later than 1 ms at 0.7 of that alignment."""
    def at(thr, n, r_):
        return {"late_over_us": thr, "late_max_us": 260.0 if big is None else 60000.0, "events": n,
                **({"r_at_100ms": r_, "chance_r": round(1 / math.sqrt(n), 2), "phase_in_100ms_of_monotonic_ms": 5.0}
                   if n >= 3 else {})}
    n_big, r_big = big or (0, 0.0)
    return {"seconds": seconds, "steal_ms_per_s": steal,
            "by_threshold": [at(100.0, events, r), at(1000.0, n_big + 20 if big else 0, 0.7 * r_big),
                             at(10000.0, n_big, r_big)]}


def test_the_stall_verdict_says_which_it_is():
    from grind.doctor import stall_verdict

    none = {"files": [{"path": "/sys/fs/cgroup/cpu/cpu.cfs_quota_us", "quota_us": None, "period_us": 100000,
                       "cpus": None}]}
    quota = {"files": [{"path": "/sys/fs/cgroup/cpu.max", "quota_us": 150000, "period_us": 100000, "cpus": 1.5}]}
    v = stall_verdict(stall(), none)
    assert v == ("machine: periodic stall every 100 ms (r 0.80 vs chance 0.18, 30 wake-ups later than 100 us, up to "
                 "260 us) with steal 5.0 ms/s: the host throttles this machine (a CPU quota); lost cycles at 2 kHz "
                 "come from it, not from the product")
    # a quota's throttle: the short waits of a shared CPU are at no phase, the 40 long ones all at its refill
    v = stall_verdict(stall(events=500, r=0.27, steal=0.0, big=(40, 1.0)), quota)
    assert v.startswith("machine: periodic stall every 100 ms (r 1.00 vs chance 0.16, 40 wake-ups later than 10 ms, "
                        "up to 60 ms)")
    assert "a CPU quota of 1.5 CPUs per 100 ms (/sys/fs/cgroup/cpu.max): the quota throttles" in v
    assert "not from the product" in v
    v = stall_verdict(stall(steal=0.2), {"files": []})
    assert "periodic stall every 100 ms" in v and "steal 0.2 ms/s: something stalls this machine" in v
    assert "periodic stall" in stall_verdict(stall(steal=None), None)  # steal unreadable: still the stall
    assert "steal not readable" in stall_verdict(stall(steal=None), None)
    # 30 events at r 0.3: N r^2 = 2.7, what random phases give (p ~ 0.07): no stall
    assert stall_verdict(stall(r=0.3, steal=0.0), none) == (
        "machine: no periodic stall seen (r 0.30 vs chance 0.18, 30 wake-ups later than 100 us), steal 0.0 ms/s")
    # 500 events at r 0.27: beyond chance (N r^2 = 36) but most of them at no one phase: no stall either
    assert stall_verdict(stall(events=500, r=0.27, steal=0.0), none).startswith("machine: no periodic stall seen")
    assert "at no fixed period" in stall_verdict(stall(r=0.3, steal=60.0), none)
    # 12 at r 0.66 (N r^2 = 5.2, p ~ 0.005): a hint, not a finding (this VM at load 1.1-1.7, 2 kHz, 08:20)
    assert stall_verdict(stall(events=12, r=0.66, steal=2.0), none) == (
        "machine: maybe a stall every 100 ms (r 0.66 vs chance 0.29, 12 wake-ups later than 100 us: too few to be "
        "sure), steal 2.0 ms/s; a longer run tells (--seconds 20)")
    # r 0.79 of 14 events (N r^2 = 8.7): the FIFO 99 sleeper's run in docs/plant.md counts as aligned
    assert "periodic stall every" in stall_verdict(stall(events=14, r=0.79), none)
    assert stall_verdict(stall(events=3, r=1.0), none).startswith("machine: no periodic stall seen (3 wake-ups")
    assert stall_verdict(stall(events=1, r=1.0), none).startswith("machine: no periodic stall seen (1 wake-up later")
    assert stall_verdict(stall(seconds=0.5), none).startswith("machine: too short to tell")
    assert "not in this record" in stall_verdict(None, None)
    periodic, quiet = record([100] * 1000), record([100] * 1000)
    periodic["loop"]["stall"], quiet["loop"]["stall"] = stall(), stall(r=0.3)
    assert "without a CPU quota" in " | ".join(improvements(periodic, verdicts(periodic)))
    assert "without a CPU quota" not in " | ".join(improvements(quiet, verdicts(quiet)))


def test_the_stall_check_on_a_real_loop_gives_a_verdict_line():
    """1.2 s of the loop child at 2 kHz (no real-time setup: the test process stays as it is): the stall record is
    well-formed and its wake-up times lie within the loop's time; which verdict it gives is the machine's."""
    import time

    from grind.doctor import STALL_LATE_US, stall_verdict

    t0_ms = time.monotonic_ns() * 1e-6
    rt = json.dumps({"sched_fifo": False, "mlockall": False, "gc_freeze": False})
    out = subprocess.run([sys.executable, "-m", "grind.doctor", "--child", "loop", "--rate-hz", "2000", "--seconds",
                          "1.2", "--rt", rt], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    loop = json.loads(out.stdout.strip().splitlines()[-1])
    sl = loop["stall"]
    assert sl["seconds"] == pytest.approx(1.2, abs=0.3)
    assert [a["late_over_us"] for a in sl["by_threshold"]] == list(STALL_LATE_US)
    counts = [a["events"] for a in sl["by_threshold"]]
    assert counts == sorted(counts, reverse=True) and counts[0] == loop["late_over_us"]["100"]
    assert all(t0_ms < t < time.monotonic_ns() * 1e-6 for t in sl["late_at_ms"])
    assert stall_verdict(sl, {"files": []}).startswith("machine: ")
