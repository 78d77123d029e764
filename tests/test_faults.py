import pytest
from pydantic import ValidationError

from protocol.faults import FaultConfig, FaultInjector, corrupt_bytes


class FakeClock:
    def __init__(self, t=0.0):
        self.t = t

    def __call__(self):
        return self.t


def run(config, n=10_000, clock=None, step_s=0.001):
    """Submit n numbered items at step_s intervals; return everything written, in write order."""
    clock = clock or FakeClock()
    inj = FaultInjector(config, clock=clock)
    written = []
    for i in range(n):
        written += inj.submit(i)
        written += inj.due()
        clock.t += step_s
    clock.t += 100.0
    written += inj.due()
    return inj, written


def test_all_zero_config_is_disabled():
    assert not FaultConfig().enabled
    assert FaultConfig(drop_pct=1).enabled
    assert not FaultConfig(freeze_at_s=1.0).enabled  # a freeze of length 0 is no fault
    assert FaultConfig(freeze_at_s=1.0, freeze_for_s=0.5).enabled
    with pytest.raises(ValidationError):
        FaultConfig(drop_pct=101)
    with pytest.raises(ValidationError):
        FaultConfig(unknown=1)


def test_drop_statistics_and_determinism():
    inj, written = run(FaultConfig(drop_pct=20.0, seed=11))
    assert inj.stats["dropped"] + len(written) == 10_000
    assert 1800 <= inj.stats["dropped"] <= 2200  # binomial sd = 40
    assert written == sorted(written)  # dropping never reorders
    _, again = run(FaultConfig(drop_pct=20.0, seed=11))
    _, other = run(FaultConfig(drop_pct=20.0, seed=12))
    assert again == written and other != written


def test_duplicate_statistics():
    inj, written = run(FaultConfig(duplicate_pct=10.0, seed=2))
    dups = len(written) - 10_000
    assert dups == inj.stats["duplicated"]
    assert 850 <= dups <= 1150
    assert sorted(set(written)) == list(range(10_000))


def test_delay_and_jitter_bounds():
    clock = FakeClock()
    inj = FaultInjector(FaultConfig(delay_s=0.010, jitter_s=0.005, seed=4), clock=clock)
    sent_at = {}
    arrived_at = {}
    for i in range(2000):
        sent_at[i] = clock.t
        assert inj.submit(i) == []  # nothing goes out immediately
        for it in inj.due():
            arrived_at[it] = clock.t
        clock.t += 0.0005
    while inj.pending():
        clock.t += 0.0005
        for it in inj.due():
            arrived_at[it] = clock.t
    lat = [arrived_at[i] - sent_at[i] for i in range(2000)]
    assert min(lat) >= 0.010 - 1e-9
    assert max(lat) <= 0.015 + 0.0005 + 1e-9  # + one polling step
    mean = sum(lat) / len(lat)
    assert 0.0122 <= mean <= 0.0133  # uniform jitter: 10 + 2.5 ms + half a step
    # jitter larger than the send period reorders some items; the stats say how many were delayed
    assert inj.stats["delayed"] == 2000


def test_reorder_swaps_neighbours():
    inj, written = run(FaultConfig(reorder_pct=10.0, seed=5))
    assert sorted(written) == list(range(10_000))  # nothing lost
    inversions = sum(1 for a, b in zip(written, written[1:], strict=False) if a > b)
    # a held item overtaken by a successor that is itself held keeps its order: p * (1 - p) * n swaps
    assert inversions <= inj.stats["reordered"]
    assert 750 <= inversions <= 1050
    # every displacement is a swap with the immediate successor
    assert all(abs(pos - item) <= 1 for pos, item in enumerate(written))


def test_reordered_item_released_after_hold_without_successor():
    clock = FakeClock()
    inj = FaultInjector(FaultConfig(reorder_pct=100.0, reorder_hold_s=0.02), clock=clock)
    assert inj.submit("a") == []
    clock.t += 0.019
    assert inj.due() == []
    clock.t += 0.002
    assert inj.due() == ["a"]


def test_corrupt_flips_bytes_with_default_and_custom_function():
    payload = bytes(range(64))
    inj = FaultInjector(FaultConfig(corrupt_pct=30.0, corrupt_bytes=2, seed=8), clock=FakeClock())
    out = [inj.submit(payload)[0] for _ in range(2000)]
    changed = [o for o in out if o != payload]
    assert len(changed) == inj.stats["corrupted"]
    assert 500 <= len(changed) <= 700
    for o in changed:
        assert len(o) == len(payload)
        assert sum(1 for a, b in zip(o, payload, strict=True) if a != b) == 2

    def corrupt_frame(frame, rng, n_bytes):
        return {**frame, "data": corrupt_bytes(frame["data"], rng, n_bytes)}

    inj = FaultInjector(FaultConfig(corrupt_pct=100.0), clock=FakeClock(), corrupt=corrupt_frame)
    frame = {"id": 0x101, "data": b"\0" * 8}
    (out_frame,) = inj.submit(frame)
    assert out_frame["id"] == 0x101 and out_frame["data"] != frame["data"]


def test_freeze_window_silences_sender():
    clock = FakeClock(50.0)
    inj = FaultInjector(FaultConfig(freeze_at_s=1.0, freeze_for_s=0.5), clock=clock)
    step_s = 1.0 / 1024  # binary-exact steps: the window edges fall exactly on items 1024 and 1536
    written = []
    for i in range(3072):  # 3 s
        written += inj.submit(i)
        clock.t += step_s
    assert inj.stats["frozen"] == 512
    assert written == list(range(1024)) + list(range(1536, 3072))


def test_combined_faults_reproducible():
    cfg = FaultConfig(drop_pct=5, duplicate_pct=5, reorder_pct=5, corrupt_pct=5, jitter_s=0.002, seed=99)
    a = run(cfg, n=3000)
    b = run(cfg, n=3000)
    assert a[1] == b[1] and a[0].stats == b[0].stats
