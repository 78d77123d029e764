"""controller.gate: which state the controller computes on, and when the plant counts as lost (pure)."""

from controller.gate import StateGate, phase_lock_start_ns

MS = 1_000_000


def gate(**kw) -> StateGate:
    return StateGate(**{"max_age_ns": 2 * MS, "peer_lost_ns": 100 * MS, "first_wait_ns": 5000 * MS, **kw})


def test_plant_clock_counts_every_state_never_answered():
    g = gate()
    assert g.take(0, 0, 1 * MS, by_seq=True) == 0
    assert g.take(1, 0, 2 * MS, by_seq=True) == 0
    assert g.take(5, 1, 6 * MS, by_seq=True) == 3  # 2, 3, 4 never answered (one of them passed over)
    assert g.take(5, 0, 7 * MS, by_seq=True) is None  # the same state again: not new
    assert g.take(4, 0, 7 * MS, by_seq=True) is None  # older: not new, nothing counted
    assert g.skipped_states == 3 and g.last_seq == 5 and g.last_rx_ns == 6 * MS


def test_plant_clock_first_state_counts_what_the_drain_passed_over():
    g = gate()
    assert g.take(7, 2, 1 * MS, by_seq=True) == 2  # seq 7 first: only the two queued before it are known
    assert g.skipped_states == 2


def test_controller_clock_counts_only_states_passed_over():
    g = gate()
    assert g.take(3, 0, 1 * MS, by_seq=False) == 0
    assert g.take(6, 2, 2 * MS, by_seq=False) == 0  # the tick is the cycle: 4 and 5 were passed over
    assert g.take(6, 0, 3 * MS, by_seq=False) is None  # the drain gave the same newest state again
    assert g.skipped_states == 2


def test_stale_states_are_counted_and_their_run_is_told():
    g = gate()
    assert g.fresh(0, 2 * MS)  # exactly the limit: still fresh
    assert not g.fresh(0, 3_100_000) and not g.fresh(1 * MS, 4_100_000)
    assert g.stale_states == 2 and g.stale_run == 2
    assert g.stale_text() == "all 2 states since the last computed one stale (age 3.1 ms > 2 ms)"
    assert g.fresh(5 * MS, 5 * MS + 10)
    assert g.stale_run == 0 and g.stale_text() == "" and g.stale_states == 2


def test_peer_lost_clock_before_and_after_the_first_state():
    g = gate()
    g.begin(1000 * MS)
    assert g.remaining_ns(1000 * MS) == 5000 * MS  # waiting for the first state: ready_timeout_s
    assert g.remaining_ns(6001 * MS) < 0
    g.take(0, 0, 2000 * MS, by_seq=True)
    assert g.remaining_ns(2000 * MS) == 100 * MS  # then plant.watchdog_s since the last state
    assert g.remaining_ns(2100 * MS) == 0 and g.remaining_ns(2101 * MS) < 0
    g.take(1, 0, 2101 * MS, by_seq=True)
    assert g.remaining_ns(2101 * MS) == 100 * MS


def test_phase_lock_puts_the_tick_between_arrival_and_the_next_state():
    period = 1 * MS
    # transit 100 us each way, compute 50 us: (1000 - 200 - 50) / 2 = 375 us after the arrival
    assert phase_lock_start_ns(10 * MS, 100_000, period) == 10 * MS + 375_000
    # a transit near a period: at least a tenth of a period; a negative one: at most half
    assert phase_lock_start_ns(0, 900_000, period) == 100_000
    assert phase_lock_start_ns(0, -5 * MS, period) == 500_000
