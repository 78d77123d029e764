"""The wire's freshness rules, in one place: the sequence window of one stream and the restart holdoff.

Both receivers use them: the inbound filter every transport runs (protocol.transport.InboundFilter, on the
full seq of decoded messages) and the CAN codec (protocol.can_codec, on the seq it rebuilds from the
truncated freshness value or the 8-bit rolling counter of the frames).

SeqWindow, the rule for one stream (one message type from one sender):
    - the first seq is taken as it comes;
    - a later one must be strictly greater than the last accepted one ("seq": a duplicate, a replay of old
      traffic, an out-of-order arrival);
    - and at most `window` ahead of it ("window": one corrupted-yet-valid or forged huge seq must not lock
      the real sender out). A sender really back after a long gap is followed once `resync_after`
      consecutive seqs (each one above the previous) came beyond the window: only a run proves a live
      sender.

RestartGuard, the rule for a peer's restart announcement (a seq-0 heartbeat: forget its streams): honoured
only when the peer has sent nothing valid for `holdoff` (it really was gone), or its last valid message said
it was leaving (a STOPPING heartbeat), so a recorded restart replayed while the peer is alive changes
nothing. A holdoff of None honours every restart (unauthenticated links, where anyone could forge one).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

SEQ = "seq"  # not after the last accepted seq
WINDOW = "window"  # beyond the window (a resync candidate)


class SeqWindow:
    """Sequence-number window of one stream (see the module docstring). Not thread-safe.

    admit(seq) -> None (accepted and recorded) | "seq" | "window"
    After an accepted seq: `skipped` = seqs missing just before it (0 in sequence), `resynced` = it was
    followed beyond the window (end of a run of `resync_after`).
    """

    __slots__ = ("window", "resync_after", "last", "skipped", "resynced", "_probe", "_run")

    def __init__(self, window: int, resync_after: int):
        if window < 1:
            raise ValueError("window must be >= 1")
        self.window = window
        self.resync_after = max(1, resync_after)
        self.reset()

    def reset(self, last: int | None = None) -> None:
        """Forget the stream (last = None: the next seq is taken as it comes), or restart it at `last`."""
        self.last = last
        self.skipped = 0
        self.resynced = False
        self._probe: int | None = None  # the last seq seen beyond the window
        self._run = 0  # consecutive seqs beyond the window, ending at _probe

    def next_above(self, low_bits: int, bits: int) -> int:
        """The smallest seq above the last accepted one whose low `bits` bits are `low_bits` (the first
        message of a stream: low_bits itself). How a receiver rebuilds a seq sent truncated."""
        if self.last is None:
            return low_bits
        mod = 1 << bits
        return self.last + ((low_bits - self.last - 1) % mod) + 1

    def admit(self, seq: int) -> str | None:
        self.skipped, self.resynced = 0, False
        last = self.last
        if last is not None:
            d = seq - last
            if d <= 0:
                return SEQ
            if d > self.window:
                self._run = self._run + 1 if self._probe is not None and seq == self._probe + 1 else 1
                self._probe = seq
                if self._run < self.resync_after:
                    return WINDOW
                self.resynced = True
            else:
                self.skipped = d - 1
        self._probe, self._run = None, 0
        self.last = seq
        return None


class RestartGuard:
    """When a peer's restart may be honoured (see the module docstring). Not thread-safe.

    Peers are keyed by anything hashable (the filter: sender_id; the CAN codec: the role). `holdoff` is in the
    units of `clock` (the filter: s, the CAN codec: ns); None: every restart is honoured.
    """

    __slots__ = ("holdoff", "_clock", "_last_ok")

    def __init__(self, holdoff: float | None, clock: Callable[[], float]):
        self.holdoff = holdoff
        self._clock = clock
        self._last_ok: dict[Hashable, float] = {}  # peer -> time of its last valid message (not a STOPPING one)

    def quiet(self, peer: Hashable) -> bool:
        """May a restart of this peer be honoured now?"""
        if self.holdoff is None:
            return True
        last_ok = self._last_ok.get(peer)
        return last_ok is None or self._clock() - last_ok >= self.holdoff

    def since_last_ok(self, peer: Hashable) -> float | None:
        """Time since the peer's last valid message (None: none on record)."""
        last_ok = self._last_ok.get(peer)
        return None if last_ok is None else self._clock() - last_ok

    def valid(self, peer: Hashable, leaving: bool = False) -> None:
        """A valid message of this peer was accepted; leaving: it said it stops (STOPPING), so its restart
        needs no holdoff (a serving plant's next controller comes within a fraction of a second)."""
        if leaving:
            self._last_ok.pop(peer, None)
        else:
            self._last_ok[peer] = self._clock()

    def forget(self, peer: Hashable) -> None:
        self._last_ok.pop(peer, None)
