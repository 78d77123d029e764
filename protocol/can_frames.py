"""CAN frame reassembly: the frames of one multi-frame message share its Counter, and the receiver emits the
message only when every frame of that counter has arrived (so q, qdot and force are one coherent sample).

One FrameSets per stream. A set still incomplete when a newer set of its stream completes will never complete
(CAN delivers one sender's frames in order): it is given up and reported once per set, each frame it held
counted as a "counter" rejection. At most MAX_PENDING incomplete sets are kept (the oldest is given up).
"""

from __future__ import annotations

from collections.abc import Callable

from protocol.codec import DecodeError

MAX_PENDING = 4


class FrameSets:
    """Pending frame sets of one stream: counter -> {frame index: (decoded signals, data bytes)}."""

    __slots__ = ("n_frames", "pending", "_given_up")

    def __init__(self, n_frames: int, given_up: Callable[[int, int], None]):
        self.n_frames = n_frames
        self.pending: dict[int, dict[int, tuple[dict, bytes]]] = {}
        self._given_up = given_up  # (counter, frames it held): an incomplete set was discarded

    def add(self, name: str, counter: int, index: int, values: dict, data: bytes) -> dict | None:
        """Store one frame; its complete set ({index: (values, data)}) once every frame is in, else None.
        DecodeError("counter") for a second frame of the same index and counter."""
        sets = self.pending.setdefault(counter, {})
        if index in sets:
            raise DecodeError("counter", f"{name}: second frame with counter {counter}")
        sets[index] = (values, data)
        if len(sets) < self.n_frames:
            if len(self.pending) > MAX_PENDING:  # bound memory: give up the oldest incomplete set
                self.give_up(next(iter(self.pending)))
            return None
        del self.pending[counter]
        return sets

    def give_up_older(self) -> None:
        """A set completed: the frames of older sets will not come any more."""
        for counter in list(self.pending):
            self.give_up(counter)

    def give_up(self, counter: int) -> None:
        held = len(self.pending.pop(counter, None) or ())
        self._given_up(counter, held)

    def clear(self) -> None:
        """Forget every pending set without reporting it (the sender restarted)."""
        self.pending = {}
