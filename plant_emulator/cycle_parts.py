"""Opt-in timing of the parts of the live plant's cycle (`plant.cycle_parts: true`; off by default).

What the plant calls its compute (timing.compute_us, bench_rt_path's "plant compute") runs from the wake-up
(the timer's last clock read) to the end of the cycle's physics step. With this on, the cycle reads the
monotonic clock between its parts (time.monotonic_ns: the clock the timer's wake-up time is on) and
plant_metrics.json gets, under timing.cycle_parts, the percentiles of each part in us over the session:

    wake       the timer's wake-up -> tick() entered (the loop's own step)
    drain      the inbound queue drained (commands already waited for arrive here only when late)
    close      cycle k - 1 closed (the answer ledger)
    supervise  the stop request, CMD_FINAL, the command watchdog
    torque     the pass's tracking and the drive's choice of torque
    state      the force sensor's report and the JointState built (encoders)
    encode     the state encoded: struct, CRC32, the MAC tag
    put        the Zenoh publisher's put() (the transport's write)
    sample     the state as sent read for what comes after the step, the command's apply time
    physics    the kernel's period of physics (plant_emulator.plant.step)
    total      the sum (= compute_us, but for the few hundred ns the marks cost)

    after      what the cycle does after its compute (the answer ledger's send time, the kn latency, cycle
               k - 1's close and its deadline accounting, the records, the force check, telemetry,
               the systemd watchdog's feed, heartbeats): not part of compute_us, but before the wait for the answer

The marks cost ~0.1 us each (about 1 us a cycle): the figures to compare against another build are the
plain compute_us with this off; these tell where a cycle's time goes.
"""

from __future__ import annotations

import time

import numpy as np

PARTS = ("wake", "drain", "close", "supervise", "torque", "state", "encode", "put", "sample", "physics", "after")
COMPUTE_PARTS = PARTS[:-1]  # wake .. physics: what compute_us covers
(WAKE, DRAIN, CLOSE, SUPERVISE, TORQUE, STATE, ENCODE, PUT, SAMPLE, PHYSICS, AFTER) = range(len(PARTS))

_now = time.monotonic_ns
_ZEROS = [0] * len(PARTS)


class CycleParts:
    """Per cycle, the ns each part took; `summary()` their percentiles (us)."""

    def __init__(self, n_cycles: int):
        self.ns = np.zeros((max(1, n_cycles), len(PARTS)), dtype=np.int64)
        self.row = [0] * len(PARTS)
        self.n = 0
        self.last = 0  # the clock at the last mark
        self.put_ns = 0  # the transport's write of this cycle (timed around it, in the send)

    def begin(self, wake_ns: int) -> None:
        """tick() entered (wake_ns: the timer's wake-up on the same clock; 0 or an injected clock: no wake part).
        The row is all zeros here (end() cleared it): clearing it here, a Python loop run cold after the sleep,
        put ~3 us of this timing's own cost into the drain part (measured live, docs/plant.md)."""
        now = _now()
        self.row[WAKE] = now - wake_ns if 0 < wake_ns <= now and now - wake_ns < 1_000_000_000 else 0
        self.last = now
        self.put_ns = 0

    def mark(self, part: int) -> None:
        now = _now()
        self.row[part] += now - self.last
        self.last = now

    def mark_send(self) -> None:
        """The state's send is over: split into encode and put (the put was timed by the transport's wrapper)."""
        now = _now()
        row = self.row
        row[PUT] += self.put_ns
        row[ENCODE] += now - self.last - self.put_ns
        self.last = now

    def end(self, k: int) -> None:
        """Cycle k's after-part is over: its row stored."""
        self.mark(AFTER)
        row = self.row
        if k < len(self.ns):
            self.ns[k] = row
            self.n = max(self.n, k + 1)
        row[:] = _ZEROS  # for the next cycle's begin(), after this cycle's last mark (counted in no part)

    def timed_write(self, write):
        """The transport's write (the Zenoh put) wrapped: its time goes into this cycle's put part."""

        def timed(item):
            t0 = _now()
            try:
                return write(item)
            finally:
                self.put_ns += _now() - t0

        return timed

    def summary(self) -> dict:
        """{part: {p50, p90, p99, mean} in us} over the cycles recorded, and the compute parts' sum."""
        a = self.ns[: self.n].astype(np.float64) * 1e-3
        if not len(a):
            return {}
        out: dict = {}
        total = a[:, : len(COMPUTE_PARTS)].sum(axis=1)
        for name, col in [*zip(PARTS, a.T, strict=True), ("total", total)]:
            p50, p90, p99 = np.percentile(col, (50, 90, 99))
            out[name] = {"p50": round(float(p50), 2), "p90": round(float(p90), 2), "p99": round(float(p99), 2),
                         "mean": round(float(col.mean()), 2)}
        out["cycles"] = int(self.n)
        return out
