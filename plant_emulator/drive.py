"""The drive's decisions, as small pure classes (no I/O, no clock: times are passed in).

CommandMailbox   which command drives cycle k: the answer to the state of cycle k - delay (plant clock),
                 or the newest new command (controller clock); duplicates, late, future and unknown
                 answers are refused and named.
MissPolicy       what a cycle without its command gets: the last torque for ONE cycle, then the
                 drive's own hold.
KnSwitchLatency  the plant-side kn switch latency: true Fn crosses F_nmax -> a kn-active command is
                 applied.
AnswerLedger     which cycle an answer belongs to (by the seq of the state it answers) and its round trip:
                 answered before its cycle closed (a hit for the deadline monitor) or after (late).

The offline simulator (grind.sim) drives its plant through the same CommandMailbox, so offline and live
apply a command in the same cycle by construction.
"""

from __future__ import annotations

import math
from enum import Enum
from typing import Any


class Post(Enum):
    """What the mailbox made of a command (the counter the plant reports it under, where refused)."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate_answers"  # this cycle already has its answer, or it was applied
    LATE = "late_commands"  # the torque of the cycle it was due in is already chosen
    FUTURE = "future_state_seq"  # answers a state that was never sent
    UNKNOWN = "late_commands"  # answers no cycle of this run (a priming state, something older)
    SUPERSEDED = "superseded"  # controller clock: a newer answer is already waiting (not counted)


class CommandMailbox:
    """Answers by the cycle of the state they answer.

    Plant clock: cycle k applies the answer to state k - delay; before that one is due (k < delay) the
    drive holds the answer to state 0, as a drive holds its first setpoint. An answer is accepted until
    the torque of the cycle it is due in has been chosen.
    Controller clock: cycle k applies the newest answer that arrived since the last cycle start, if it
    is newer than the last one applied.
    """

    def __init__(self, delay: int, mode: str = "plant"):
        if delay < 0:
            raise ValueError("delay must be >= 0")
        self.delay = delay
        self.mode = mode
        self.answers: dict[int, Any] = {}
        self.newest: tuple[int, Any] | None = None  # controller clock: (cycle, command)
        self.last_applied = -1
        self.last_chosen = -1

    def post(self, cycle: int | None, cmd: Any, current: int) -> Post:
        """File the answer to the state of `cycle` while the drive is in cycle `current`."""
        if cycle is None:
            return Post.UNKNOWN
        if cycle > current:
            return Post.FUTURE
        if cycle <= self.last_applied or cycle in self.answers:
            return Post.DUPLICATE
        if self.mode == "controller":
            if self.newest is not None and cycle <= self.newest[0]:
                return Post.SUPERSEDED
            self.newest = (cycle, cmd)
            return Post.ACCEPTED
        if cycle + self.delay <= self.last_chosen:
            return Post.LATE
        self.answers[cycle] = cmd
        return Post.ACCEPTED

    def has_answer(self, cycle: int) -> bool:
        return cycle in self.answers

    def choose(self, k: int) -> tuple[Any | None, bool]:
        """(the command that drives cycle k or None, whether it is the start-up hold of the first answer).

        Marks cycle k's torque as chosen: answers due by then arrive late from now on."""
        self.last_chosen = k
        if self.mode == "controller":
            newest, self.newest = self.newest, None
            if newest is None or newest[0] <= self.last_applied:
                return None, False
            self.last_applied = newest[0]
            return newest[1], False
        j = k - self.delay
        if j < 0:
            return self.answers.get(0), True
        cmd = self.answers.pop(j, None)
        if cmd is not None:
            self.last_applied = j
        if self.answers:  # usually empty: the answer due next arrives during this cycle
            for stale in [c for c in self.answers if c < j]:
                del self.answers[stale]
        return cmd, False

    def clear(self) -> None:
        """Forget every pending answer (a trip: nothing queued may be applied afterwards)."""
        self.answers.clear()
        self.newest = None


class MissPolicy:
    """A cycle without its command: hold the last torque for one cycle, then the drive's own hold."""

    HELD_LAST = "held_last"
    SUBSTITUTE = "substitute_hold"

    def __init__(self) -> None:
        self.miss_run = 0

    def hit(self) -> None:
        self.miss_run = 0

    def miss(self) -> str:
        self.miss_run += 1
        return self.HELD_LAST if self.miss_run == 1 else self.SUBSTITUTE


class KnSwitchLatency:
    """True Fn above F_nmax (the crossing sample of cycle k, sent at t_ns) -> the first applied command
    with kn active. A crossing not answered within timeout_cycles counts as unanswered."""

    def __init__(self, F_nmax: float, hysteresis_N: float, timeout_cycles: int, budget_us: float):
        self.F_nmax, self.hysteresis_N = F_nmax, hysteresis_N
        self.timeout_cycles = timeout_cycles
        self.budget_us = budget_us
        self.above = False
        self.event: tuple[int, int] | None = None  # (cycle, send time ns of the crossing sample)
        self.latency_us: list[float] = []
        self.latency_cycles: list[int] = []
        self.unanswered = 0

    def sample(self, k: int, Fn: float, send_ns: int) -> None:
        if not self.above and Fn > self.F_nmax:
            self.above = True
            if self.event is None:
                self.event = (k, send_ns)
        elif self.above and Fn <= self.F_nmax - self.hysteresis_N:
            self.above = False

    def applied(self, k: int, kn_active: bool, t_ns: int) -> None:
        ev = self.event
        if ev is None:
            return
        if kn_active:
            self.latency_cycles.append(k - ev[0])
            self.latency_us.append((t_ns - ev[1]) * 1e-3)
            self.event = None
        elif k - ev[0] > self.timeout_cycles:
            self.unanswered += 1
            self.event = None

    def summary(self) -> dict:
        us = sorted(self.latency_us)
        cyc = sorted(self.latency_cycles)
        n = len(us)

        def median(v: list) -> float:
            return float(v[n // 2]) if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])

        return {
            "events": n,
            "unanswered": self.unanswered,
            "p50_us": round(median(us), 1) if n else None,
            "max_us": round(us[-1], 1) if n else None,
            "p50_cycles": median(cyc) if n else None,
            "max_cycles": int(cyc[-1]) if n else None,
            "budget_us": self.budget_us,
            "over_budget": sum(1 for u in us if u > self.budget_us),
        }


class AnswerLedger:
    """The answers' bookkeeping: state seq -> cycle, send times, round trips, hits.

    The state of cycle k >= 1 goes out with seq cycle_seq_base + k; cycle 0's state is the priming sample the
    controller answered (seq prime_seq, possibly one of several re-sends). The last RING cycles' send times
    are kept. Plant clock: an answer is a hit when it arrives before its cycle closes (the plant closes cycle
    k at the start of cycle k + 1, after draining); one arriving later is a miss for the monitor, but its
    round trip is still reported (`answer` returns it) so that the time series is not censored at one period.
    Controller clock: a cycle is served when any new command arrived during it (`fresh`).
    Times (ns) are passed in; nothing here reads a clock.
    """

    RING = 256
    LATE_WINDOW = 250  # cycles after its close in which a late answer's round trip is still reported

    def __init__(self, mode: str = "plant"):
        self.mode = mode
        self.prime_seq = -1  # seq of the sample-0 state the controller answered
        self.cycle_seq_base = 0  # state seq of cycle k (k >= 1) = base + k
        self.send_ns = [0] * self.RING  # ring: send time of the state of cycle k
        self.got_answer = bytearray(self.RING)  # ring: answer of cycle k arrived before its cycle closed
        self.rtt_us = [math.nan] * self.RING
        self.last_closed_cycle = -1  # an answer arriving after its cycle closed is late, not a hit
        self.fresh_rtt_us: float | None = None  # controller clock: a new command arrived this cycle

    def cycle_of(self, state_seq: int) -> int | None:
        """The cycle whose state `state_seq` answers, None for a priming re-send or anything older."""
        if state_seq == self.prime_seq:
            return 0
        if state_seq > self.cycle_seq_base and self.prime_seq >= 0:
            return state_seq - self.cycle_seq_base
        return None

    def primed(self, prime_seq: int, next_seq: int, send_ns: int, rx_ns: int) -> None:
        """The controller answered the priming state `prime_seq` (sent at send_ns) at rx_ns; the state of
        cycle 1 will go out with seq next_seq."""
        self.prime_seq = prime_seq
        self.cycle_seq_base = next_seq - 1
        self.send_ns[0] = send_ns
        self.got_answer[0] = 1
        self.rtt_us[0] = (rx_ns - send_ns) * 1e-3
        self.fresh_rtt_us = self.rtt_us[0]

    def sent(self, k: int, send_ns: int) -> None:
        self.send_ns[k & (self.RING - 1)] = send_ns

    def send_time(self, k: int) -> int:
        return self.send_ns[k & (self.RING - 1)]

    def answer(self, cycle: int, rx_ns: int) -> float | None:
        """Plant clock: the first answer to `cycle` arrived at rx_ns (the mailbox filed it, or found it late).
        Returns its round trip (us) when its cycle closed already (within the ring), else None."""
        i = cycle & (self.RING - 1)
        if not self.got_answer[i] and cycle > self.last_closed_cycle:
            self.got_answer[i] = 1
            self.rtt_us[i] = (rx_ns - self.send_ns[i]) * 1e-3
        elif self.last_closed_cycle - self.LATE_WINDOW < cycle <= self.last_closed_cycle:
            return (rx_ns - self.send_ns[i]) * 1e-3
        return None

    def fresh(self, cycle: int, rx_ns: int, current: int) -> None:
        """Controller clock: a new command answering `cycle` arrived at rx_ns, during cycle `current`."""
        i = cycle & (self.RING - 1)
        self.fresh_rtt_us = (rx_ns - self.send_ns[i]) * 1e-3 if cycle > current - self.RING else math.nan

    def close(self, j: int) -> tuple[bool, float | None]:
        """Cycle j closes: (whether it was answered in time, the round trip in us)."""
        self.last_closed_cycle = j
        if self.mode == "controller":
            rtt, self.fresh_rtt_us = self.fresh_rtt_us, None
            return rtt is not None, rtt
        i = j & (self.RING - 1)
        got = bool(self.got_answer[i])
        self.got_answer[i] = 0
        return got, self.rtt_us[i]
