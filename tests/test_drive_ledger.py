"""plant_emulator.drive.AnswerLedger: state seq -> cycle, hits, late round trips; times passed in."""

import math

from plant_emulator.drive import AnswerLedger

US = 1000  # ns


def primed(mode="plant"):
    """Priming re-sends seq 3, 4, 5; the controller answered seq 4 (sent at 100 us) at 150 us; cycle 1's state
    goes out as seq 6."""
    a = AnswerLedger(mode)
    a.primed(4, 6, 100 * US, 150 * US)
    return a


def test_cycle_of_maps_seq_to_cycle_and_refuses_the_rest():
    a = AnswerLedger()
    assert a.cycle_of(0) is None and a.cycle_of(7) is None  # not primed: nothing answers a cycle
    a = primed()
    assert a.prime_seq == 4 and a.cycle_seq_base == 5
    assert a.cycle_of(4) == 0
    assert a.cycle_of(6) == 1 and a.cycle_of(15) == 10
    assert a.cycle_of(3) is None and a.cycle_of(5) is None  # another priming re-send
    assert a.cycle_of(10**9) == 10**9 - 5  # a future one: the mailbox refuses it (Post.FUTURE)


def test_priming_answer_is_cycle_0s_hit_with_its_round_trip():
    a = primed()
    assert a.send_time(0) == 100 * US and a.rtt_us[0] == 50.0 and a.fresh_rtt_us == 50.0
    assert a.close(0) == (True, 50.0)
    assert a.last_closed_cycle == 0


def test_answer_before_close_is_a_hit_after_close_is_late_with_its_rtt():
    a = primed()
    a.close(0)
    a.sent(1, 1000 * US)
    a.sent(2, 2000 * US)
    assert a.answer(1, 1300 * US) is None  # in time: recorded, not returned
    assert a.close(1) == (True, 300.0)
    assert a.close(2) == (False, a.rtt_us[2]) and math.isnan(a.rtt_us[2])  # no answer: a miss
    assert a.answer(2, 3500 * US) == 1500.0  # after its close: late, the round trip still reported
    assert a.answer(2, 3600 * US) == 1600.0  # (the mailbox refuses the duplicate; the ledger only times)
    a.sent(3, 3000 * US)
    a.answer(3, 3100 * US)
    a.answer(3, 3200 * US)  # a second answer before close: the first one's time stays
    assert a.close(3) == (True, 100.0)


def test_ring_reuse_and_the_late_window():
    a = primed()
    a.close(0)
    for k in range(1, 600):
        a.sent(k, k * 1000 * US)
        if k % 2:
            a.answer(k, k * 1000 * US + 10 * US)
        assert a.close(k)[0] == bool(k % 2)  # the ring slot of k - 256 never leaks a hit into k
    assert a.answer(599 - 249, 0) is not None  # inside the window
    assert a.answer(599 - 250, 0) is None  # too old: the ring slot now holds another cycle


def test_controller_clock_any_fresh_command_serves_the_cycle():
    a = primed("controller")
    assert a.close(0) == (True, 50.0)
    assert a.close(1) == (False, None)
    a.sent(2, 2000 * US)
    a.fresh(2, 2400 * US, current=3)
    assert a.close(3) == (True, 400.0)
    a.fresh(2, 0, current=2 + AnswerLedger.RING)  # its send time is out of the ring: served, no rtt
    got, rtt = a.close(4)
    assert got and math.isnan(rtt)
