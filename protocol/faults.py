"""Transport-side fault injection: drop, delay + jitter, duplicate, reorder, corrupt, freeze.

Works on opaque items (bytes for Zenoh, frames for CAN) with a pluggable corrupt function, so every
transport shares it. `submit(item)` returns the items to write now; delayed / held items come out of
`due()` once their time has come (Transport runs a small pump thread for that). Deterministic for a
given seed and sequence of submit/due calls; the clock is injectable for tests.

Each fault is registered once in FAULTS (below): its keys (a pydantic section whose keys sit flat in
transport.faults), whether a config turns it on (`active`, from its own keys only: a fault cannot be
left out of `enabled`), whether it needs the pump thread (`timer`), the counter it keeps and its stage.
A stage takes the copies of one item still on their way and returns those that go on; what the last
stage returns is written now. FaultConfig and the injector read the registry; a new fault is one
section, one stage function and one FAULTS.register call.

Per submitted item, in registration order:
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
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from protocol.registry import Registry, Section

# name -> Variant(section: its keys, factory: its stage(injector, copies, now) -> copies,
#                 hooks: active(config) -> bool, timer: bool, stat: the counter it increments)
FAULTS = Registry("fault")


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


class FaultConfig(BaseModel):
    """Faults applied by the sending side of a transport: every registered fault's keys, flat, plus the
    seed. All zero = off (no cost)."""

    model_config = ConfigDict(extra="allow", frozen=True)
    merged_registry: ClassVar[Registry] = FAULTS  # whose sections' keys sit flat in this one

    seed: int = Field(default=0, ge=0, le=2**63 - 1, description="random seed (deterministic faults), -")

    @model_validator(mode="wrap")
    @classmethod
    def _fault_keys(cls, data: Any, handler: Any) -> Any:
        """Each fault's keys validated by its own section (errors name the key); unknown keys refused."""
        if not isinstance(data, dict):
            return handler(data)
        own = {k: v for k, v in data.items() if k in cls.model_fields}
        rest = {k: v for k, v in data.items() if k not in cls.model_fields}
        for fault in cls.merged_registry:
            keys = fault.section.model_fields
            section = fault.section.model_validate({k: rest.pop(k) for k in list(rest) if k in keys})
            own.update(section.model_dump())
        for key, value in rest.items():
            raise ValidationError.from_exception_data(cls.__name__, [{"type": "extra_forbidden", "loc": (key,),
                                                                      "input": value}])
        return handler(own)

    def active_faults(self) -> list[str]:
        """The faults this config turns on, in the order they act."""
        return [f.name for f in FAULTS if f.hook("active")(self)]

    @property
    def enabled(self) -> bool:
        return bool(self.active_faults())

    @property
    def needs_timer(self) -> bool:
        """True if some items are written later than submitted (delay, jitter, reorder)."""
        return any(FAULTS.get(f).hook("timer", False) for f in self.active_faults())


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
        self.stats = {"submitted": 0, "written": 0} | {f.hook("stat"): 0 for f in FAULTS}
        # the stages this config turns on, in registration order
        self._stages = [FAULTS.get(name).factory for name in config.active_faults()]

    def frozen(self, now: float) -> bool:
        c = self.config
        if c.freeze_at_s is None:
            return False
        t = now - self._t0
        return c.freeze_at_s <= t < c.freeze_at_s + c.freeze_for_s

    def push_later(self, when: float, item: Any) -> None:
        self._push_later(when, item)

    def submit(self, item: Any) -> list[Any]:
        """Apply faults to one item; return the items to write now (possibly none, possibly several)."""
        now = self.now()
        self.stats["submitted"] += 1
        copies = [item]
        for stage in self._stages:
            copies = stage(self, copies, now)
            if not copies:
                break
        self.stats["written"] += len(copies)
        return copies

    def random(self) -> float:
        """The next draw of the injector's random stream, uniform in [0, 1)."""
        return self._rng.random()

    def chance(self, pct: float) -> bool:
        """One draw of the injector's random stream: True with probability pct percent."""
        return self._rng.random() * 100.0 < pct

    def corrupt(self, item: Any, n_bytes: int) -> Any:
        return self._corrupt(item, self._rng, n_bytes)

    def release_held(self) -> list[Any]:
        return self._release_held()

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

    def hold(self, item: Any, until: float) -> None:
        """Keep `item` back until the next item written now (or until `until`)."""
        self._held.append(item)
        self._held_until = until

    def _release_held(self) -> list[Any]:
        held, self._held = self._held, []
        return held


# ---- the faults, in the order they act ---------------------------------------------------------------


class FreezeFault(Section):
    freeze_at_s: float | None = Field(
        default=None, ge=0.0, le=1e6, description="sender goes silent at this time after open, s (None = never)")
    freeze_for_s: float = Field(default=0.0, ge=0.0, le=1e6, description="length of the silence, s")


def _freeze(inj: FaultInjector, copies: list, now: float) -> list:
    if inj.frozen(now):
        inj.stats["frozen"] += 1
        return []
    return copies


class DropFault(Section):
    drop_pct: float = Field(default=0.0, ge=0.0, le=100.0, description="chance an item is dropped, percent")


def _drop(inj: FaultInjector, copies: list, now: float) -> list:
    if inj.chance(inj.config.drop_pct):
        inj.stats["dropped"] += 1
        return []
    return copies


class CorruptFault(Section):
    corrupt_pct: float = Field(default=0.0, ge=0.0, le=100.0, description="chance an item is corrupted, %")
    corrupt_bytes: int = Field(default=1, ge=1, le=64, description="bytes flipped in a corrupted item, count")


def _corrupt(inj: FaultInjector, copies: list, now: float) -> list:
    if inj.chance(inj.config.corrupt_pct):
        inj.stats["corrupted"] += 1
        return [inj.corrupt(c, inj.config.corrupt_bytes) for c in copies]
    return copies


class DuplicateFault(Section):
    duplicate_pct: float = Field(default=0.0, ge=0.0, le=100.0, description="chance an item is sent twice, %")


def _duplicate(inj: FaultInjector, copies: list, now: float) -> list:
    if inj.chance(inj.config.duplicate_pct):
        inj.stats["duplicated"] += 1
        return copies + copies
    return copies


class DelayFault(Section):
    delay_s: float = Field(default=0.0, ge=0.0, le=10.0, description="fixed delay added to every item, s")
    jitter_s: float = Field(default=0.0, ge=0.0, le=10.0, description="extra uniform random delay 0..jitter_s, s")


def _delay(inj: FaultInjector, copies: list, now: float) -> list:
    """Each copy delayed independently by delay_s + uniform(0, jitter_s)."""
    c = inj.config
    out = []
    for copy in copies:
        delay = c.delay_s + (inj.random() * c.jitter_s if c.jitter_s else 0.0)
        if delay > 0.0:
            inj.stats["delayed"] += 1
            inj.push_later(now + delay, copy)
        else:
            out.append(copy)
    return out


class ReorderFault(Section):
    reorder_pct: float = Field(
        default=0.0, ge=0.0, le=100.0, description="chance an item swaps place with the next one, percent")
    reorder_hold_s: float = Field(
        default=0.01, ge=0.0, le=10.0, description="longest a reordered item waits for a successor, s")


def _reorder(inj: FaultInjector, copies: list, now: float) -> list:
    """A held copy is written right after the next copy written now (the two swap places)."""
    out = []
    for copy in copies:
        if inj.chance(inj.config.reorder_pct):
            inj.stats["reordered"] += 1
            out.extend(inj.release_held())  # an earlier held item keeps its order relative to this one
            inj.hold(copy, now + inj.config.reorder_hold_s)
        else:
            out.append(copy)
            out.extend(inj.release_held())
    return out


FAULTS.register("freeze", section=FreezeFault, factory=_freeze, stat="frozen",
                active=lambda c: c.freeze_at_s is not None and c.freeze_for_s > 0.0)
FAULTS.register("drop", section=DropFault, factory=_drop, stat="dropped", active=lambda c: c.drop_pct > 0)
FAULTS.register("corrupt", section=CorruptFault, factory=_corrupt, stat="corrupted",
                active=lambda c: c.corrupt_pct > 0)
FAULTS.register("duplicate", section=DuplicateFault, factory=_duplicate, stat="duplicated",
                active=lambda c: c.duplicate_pct > 0)
FAULTS.register("delay", section=DelayFault, factory=_delay, stat="delayed", timer=True,
                active=lambda c: c.delay_s > 0 or c.jitter_s > 0)
FAULTS.register("reorder", section=ReorderFault, factory=_reorder, stat="reordered", timer=True,
                active=lambda c: c.reorder_pct > 0)
