"""The controller's state gate: which received JointState the law computes on, and when the plant is lost.

Pure: every time is an argument (monotonic ns), nothing here reads a clock or a transport, so each
decision is unit-tested alone (tests/test_gate.py) and the lockstep pair (tests/lockstep_pair.py) drives
the same object through the real ControllerDaemon on a fake clock.

Rules (both clock modes):
  - a state is new only if its seq is above the last one taken; an older or equal one is not computed
    on (the transport's filter already rejects those; the controller clock's drain can still hand the
    same newest state to two ticks);
  - plant clock: every state between the last taken one and this one was never answered (lost on the way,
    or passed over by the drain because the controller was late): one missed cycle each;
    controller clock: a tick is a cycle, so only the states the drain passed over are counted (as
    skipped) and a tick without a new state is the miss;
  - a state older than safety.max_state_age_s on arrival is never computed on (a miss: the plant holds
    or substitutes); a run of them is reported in the status ("all 12 states since the last computed
    one stale (age 3.1 ms > 2 ms)");
  - the plant is lost when no state came for plant.watchdog_s after the first one, or for
    transport.ready_timeout_s after the handshake before the first.
"""

from __future__ import annotations

from dataclasses import dataclass

MAX_MISSES_PER_STATE = 10_000  # a gap larger than this is still counted, but not cycle by cycle


@dataclass
class StateGate:
    max_age_ns: int
    peer_lost_ns: int  # no state for this long once the states flow: the plant is lost
    first_wait_ns: int  # ... and before the first state, after the handshake
    last_seq: int | None = None
    last_rx_ns: int = 0  # last state taken (or the handshake): the peer-lost clock
    skipped_states: int = 0  # never answered: lost, or passed over by the drain
    stale_states: int = 0
    stale_run: int = 0  # consecutive states too old to compute on
    stale_age_us: float = 0.0  # age of the latest of them

    @property
    def started(self) -> bool:
        return self.last_seq is not None

    def begin(self, now_ns: int) -> None:
        """The handshake is done: the wait for the first state starts now."""
        self.last_rx_ns = now_ns

    def remaining_ns(self, now_ns: int) -> int:
        """Time left before the plant counts as lost (<= 0: it does, unless a state is waiting)."""
        limit = self.peer_lost_ns if self.started else self.first_wait_ns
        return self.last_rx_ns + limit - now_ns

    def take(self, seq: int, skipped: int, rx_ns: int, by_seq: bool) -> int | None:
        """The newest state received (seq), with `skipped` older ones the drain passed over: None if it is
        not new (not computed on), else the cycles missed before it (by_seq: the plant clock's count of
        states never answered; otherwise 0 and the passed-over states are only counted)."""
        if self.last_seq is not None and seq <= self.last_seq:
            return None
        if by_seq:
            missed = skipped if self.last_seq is None else seq - self.last_seq - 1
        else:
            missed = 0
            self.skipped_states += skipped
        self.skipped_states += missed
        self.last_seq = seq
        self.last_rx_ns = rx_ns
        return missed

    def fresh(self, send_time_ns: int, rx_ns: int) -> bool:
        """False for a state too old to compute on (counted; the run of them is kept for the status)."""
        age_ns = rx_ns - send_time_ns
        if age_ns > self.max_age_ns:
            self.stale_states += 1
            self.stale_run += 1
            self.stale_age_us = age_ns * 1e-3
            return False
        self.stale_run = 0
        return True

    def stale_text(self) -> str:
        """The stale run in words, or "" (a status that says why no state was computed on)."""
        if not self.stale_run:
            return ""
        return (f"all {self.stale_run} states since the last computed one stale (age "
                f"{self.stale_age_us * 1e-3:.1f} ms > {self.max_age_ns * 1e-6:g} ms)")


def phase_lock_start_ns(rx_ns: int, transit_ns: int, period_ns: int, compute_ns: int = 50_000) -> int:
    """Controller clock: where to put the next tick once the plant's loop runs. Two clocks of one period but
    arbitrary phase: a state arriving near our tick, or our command near the plant's cycle start, turns
    jitter into cycles with two updates and cycles with none. With transit d each way and compute c,
    tick = arrival + (period - 2 d - c) / 2, kept within [period / 10, period / 2] after the arrival."""
    margin = (period_ns - 2 * transit_ns - compute_ns) // 2
    return rx_ns + min(max(margin, period_ns // 10), period_ns // 2)
