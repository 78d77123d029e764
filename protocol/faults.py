"""Transport-side fault injection: drop, delay + jitter, duplicate, reorder, corrupt, freeze.

Works on opaque items (bytes for Zenoh, frames for CAN) with a pluggable corrupt function, so every
transport shares it. `submit(item)` returns the items to write now; delayed / held items come out of
`due()` once their time has come (Transport runs a small pump thread for that). Deterministic for a
given seed and sequence of submit/due calls; the clock is injectable for tests.

Per submitted item, in this order:
  1. freeze: inside [t0 + freeze_at_s, t0 + freeze_at_s + freeze_for_s) the sender is silent: item gone
     (t0 = the injector's creation time, i.e. when the transport opened).
  2. drop with probability drop_pct.
  3. corrupt with probability corrupt_pct (flip bits in corrupt_bytes random bytes).
  4. duplicate with probability duplicate_pct (two copies, each delayed independently).
  5. delay each copy by delay_s + uniform(0, jitter_s) (none: written now).
  6. reorder with probability reorder_pct: the copy is held back and written right after the next
     submitted item (or after reorder_hold_s if no item follows), i.e. two messages swap places.
"""

from __future__ import annotations

import heapq
import random
import time
from collections.abc import Callable
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class FaultConfig(BaseModel):
    """Faults applied by the sending side of a transport. All zero = off (no cost)."""

    model_config = ConfigDict(extra="forbid")

    drop_pct: float = Field(default=0.0, ge=0.0, le=100.0, description="chance an item is dropped, percent")
    delay_s: float = Field(default=0.0, ge=0.0, le=10.0, description="fixed delay added to every item, s")
    jitter_s: float = Field(default=0.0, ge=0.0, le=10.0, description="extra uniform random delay 0..jitter_s, s")
    duplicate_pct: float = Field(default=0.0, ge=0.0, le=100.0, description="chance an item is sent twice, %")
    reorder_pct: float = Field(
        default=0.0, ge=0.0, le=100.0, description="chance an item swaps place with the next one, percent"
    )
    reorder_hold_s: float = Field(
        default=0.01, ge=0.0, le=10.0, description="longest a reordered item waits for a successor, s"
    )
    corrupt_pct: float = Field(default=0.0, ge=0.0, le=100.0, description="chance an item is corrupted, %")
    corrupt_bytes: int = Field(default=1, ge=1, le=64, description="bytes flipped in a corrupted item, count")
    freeze_at_s: float | None = Field(
        default=None,
        ge=0.0,
        le=1e6,
        description="sender goes silent at this time after open, s (None = never)",
    )
    freeze_for_s: float = Field(default=0.0, ge=0.0, le=1e6, description="length of the silence, s")
    seed: int = Field(default=0, ge=0, le=2**63 - 1, description="random seed (deterministic faults), -")

    @property
    def enabled(self) -> bool:
        return bool(
            self.drop_pct or self.delay_s or self.jitter_s or self.duplicate_pct or self.reorder_pct
            or self.corrupt_pct or (self.freeze_at_s is not None and self.freeze_for_s > 0.0)
        )  # fmt: skip

    @property
    def needs_timer(self) -> bool:
        """True if some items are written later than submitted (delay, jitter, reorder)."""
        return bool(self.delay_s or self.jitter_s or self.reorder_pct)


def corrupt_bytes(data: bytes, rng: random.Random, n_bytes: int = 1) -> bytes:
    """Flip bits in n_bytes distinct random bytes of data (XOR with a random non-zero byte)."""
    if not data:
        return data
    buf = bytearray(data)
    for i in rng.sample(range(len(buf)), min(n_bytes, len(buf))):
        buf[i] ^= rng.randrange(1, 256)
    return bytes(buf)


# corrupt(item, rng, n_bytes) -> corrupted item
CorruptFn = Callable[[Any, random.Random, int], Any]


class FaultInjector:
    """See the module docstring. Not thread-safe: Transport serialises calls under its own lock."""

    def __init__(
        self,
        config: FaultConfig,
        clock: Callable[[], float] = time.monotonic,
        corrupt: CorruptFn | None = None,
    ):
        self.config = config
        self.now = clock
        self._corrupt = corrupt or corrupt_bytes
        self._rng = random.Random(config.seed)
        self._t0 = clock()
        self._later: list[tuple[float, int, Any]] = []  # heap of (due time, tie-break counter, item)
        self._counter = 0
        self._held: list[Any] = []  # reordered items waiting for the next submit
        self._held_until = 0.0
        self.stats = {
            "submitted": 0, "written": 0, "dropped": 0, "frozen": 0, "corrupted": 0,
            "duplicated": 0, "delayed": 0, "reordered": 0,
        }  # fmt: skip

    def frozen(self, now: float) -> bool:
        c = self.config
        if c.freeze_at_s is None:
            return False
        t = now - self._t0
        return c.freeze_at_s <= t < c.freeze_at_s + c.freeze_for_s

    def submit(self, item: Any) -> list[Any]:
        """Apply faults to one item; return the items to write now (possibly none, possibly several)."""
        c = self.config
        rng = self._rng
        now = self.now()
        st = self.stats
        st["submitted"] += 1
        if self.frozen(now):
            st["frozen"] += 1
            return []
        if c.drop_pct and rng.random() * 100.0 < c.drop_pct:
            st["dropped"] += 1
            return []
        if c.corrupt_pct and rng.random() * 100.0 < c.corrupt_pct:
            item = self._corrupt(item, rng, c.corrupt_bytes)
            st["corrupted"] += 1
        copies = [item]
        if c.duplicate_pct and rng.random() * 100.0 < c.duplicate_pct:
            copies.append(item)
            st["duplicated"] += 1

        out: list[Any] = []
        for copy in copies:
            delay = c.delay_s + (rng.random() * c.jitter_s if c.jitter_s else 0.0)
            if delay > 0.0:
                st["delayed"] += 1
                self._push_later(now + delay, copy)
            elif c.reorder_pct and rng.random() * 100.0 < c.reorder_pct:
                st["reordered"] += 1
                out.extend(self._release_held())  # an earlier held item keeps its order relative to this one
                self._held.append(copy)
                self._held_until = now + c.reorder_hold_s
            else:
                out.append(copy)
                # A held item is written right after the item that overtook it.
                if self._held:
                    out.extend(self._release_held())
        st["written"] += len(out)
        return out

    def due(self) -> list[Any]:
        """Items whose delay has expired (and held items past reorder_hold_s), in due order."""
        now = self.now()
        out: list[Any] = []
        later = self._later
        while later and later[0][0] <= now:
            out.append(heapq.heappop(later)[2])
        if self._held and now >= self._held_until:
            out.extend(self._release_held())
        self.stats["written"] += len(out)
        return out

    def next_due_s(self) -> float | None:
        """Clock time at which due() will next return something, or None if nothing is pending."""
        times = []
        if self._later:
            times.append(self._later[0][0])
        if self._held:
            times.append(self._held_until)
        return min(times) if times else None

    def pending(self) -> int:
        return len(self._later) + len(self._held)

    def _push_later(self, when: float, item: Any) -> None:
        self._counter += 1
        heapq.heappush(self._later, (when, self._counter, item))

    def _release_held(self) -> list[Any]:
        held, self._held = self._held, []
        return held
