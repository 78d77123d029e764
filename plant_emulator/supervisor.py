"""The live plant's supervisor: when the plant trips into its safe reaction, when a session ends.

A small state machine per session, fed with per-cycle facts by PlantNode (plant_emulator/node.py) and
answering with a `Decision` (what to do, and why). It owns no I/O: the node carries out a trip (the
drive's safe reaction, the FAULT heartbeat, the log line).

Facts it is told:
  - `command(k)`: a valid command that will be applied arrived during cycle k (feeds the watchdog);
  - `final(msg)`: the controller's CMD_FINAL arrived (authenticated, answering a state this plant sent);
  - the cycle number and plant time at the start of each cycle (`check`), the true normal force's peak
    over each cycle's physics (`check_force`), the time waited for a lockstep answer (`check_wait`).

The trips (one per session, the first one wins):
  - watchdog: no valid command for `watchdog_cycles` = ceil(plant.watchdog_s / period) cycles of plant
    time (counted in cycles: a stall of the plant itself is not blamed on the controller);
  - CMD_FINAL before the scenario's end (the controller stopped early);
  - hard force limit: the true Fn above safety.hard_force_limit_N, on the cycle it happened;
  - lockstep: no answer to the current state for transport.lockstep_timeout_s.
After a trip the safe reaction runs for safety.retract_time_s + 0.1 s of plant time, then the loop ends.
After the scenario's end, CMD_FINAL ends the session cleanly (no trip).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum

from hil_core.config import Config
from protocol.messages import CMD_SAFE_STOP, HEARTBEAT_PERIOD_S, TorqueCommand

POST_TRIP_EXTRA_S = 0.1  # after a trip: publish for retract_time_s + this, then stop
PEER_SILENT_HEARTBEATS = 3  # after a watchdog trip: the controller is gone when silent for this many periods


class Action(Enum):
    RUN = "run"  # go on with the cycle
    TRIP = "trip"  # trip now (the reason says why), then go on with the cycle: the safe reaction
    HOLD = "hold"  # tripped earlier: the safe reaction goes on
    INTERRUPT = "interrupt"  # a stop request (no trip): end the loop, interrupted
    END = "end"  # end the loop: the safe reaction is over, a stop request after a trip, CMD_FINAL when done


@dataclass(frozen=True, slots=True)
class Decision:
    action: Action
    reason: str = ""
    watchdog: bool = False  # the trip is the command watchdog's (the controller may be gone)
    peer_gone: bool = False  # the trip says the controller is gone (CMD_FINAL, the lockstep timeout)

    @property
    def ends(self) -> bool:
        """The loop must end."""
        return self.action in (Action.INTERRUPT, Action.END)


RUN = Decision(Action.RUN)
HOLD = Decision(Action.HOLD)


class PlantSupervisor:
    """One session's trip state: the watchdog, CMD_FINAL, the hard force limit, the safe reaction's end."""

    def __init__(self, period_s: float, watchdog_s: float, hard_force_limit_N: float, retract_time_s: float,
                 lockstep_timeout_s: float = math.inf, rejects: Callable[[], str] = lambda: ""):
        self.period_s = period_s
        self.watchdog_s = watchdog_s
        self.watchdog_cycles = max(1, int(math.ceil(watchdog_s / period_s - 1e-9)))
        self.hard_force_limit_N = hard_force_limit_N
        self.post_trip_s = retract_time_s + POST_TRIP_EXTRA_S
        self.lockstep_timeout_s = lockstep_timeout_s
        self.lockstep_timeout_ns = int(lockstep_timeout_s * 1e9) if math.isfinite(lockstep_timeout_s) else None
        self.rejects = rejects  # the inbound filter's summary ("rejected N forged messages (MAC)"), for the reason
        self.last_cmd_rx_cycle = 0  # the cycle in which the last valid command arrived
        self.final_received: TorqueCommand | None = None
        self.fault: str | None = None  # the trip's reason
        self.fault_t = 0.0  # plant time of the trip, s
        self.watchdog_trip = False
        self.peer_gone = False
        self.final_trip = False  # the trip is the controller's CMD_FINAL before the end: an announced stop

    @classmethod
    def from_config(cls, cfg: Config, rejects: Callable[[], str] = lambda: "") -> PlantSupervisor:
        return cls(cfg.control.period_s, cfg.plant.watchdog_s, cfg.hard_force_limit_N, cfg.safety.retract_time_s,
                   cfg.transport.lockstep_timeout_s, rejects)

    @property
    def tripped(self) -> bool:
        return self.fault is not None

    # ---- facts ----------------------------------------------------------------------------------------
    def command(self, k: int) -> None:
        """A valid command that will be applied arrived during cycle k."""
        self.last_cmd_rx_cycle = k

    def final(self, msg: TorqueCommand) -> None:
        """The controller's CMD_FINAL arrived."""
        self.final_received = msg

    # ---- decisions ------------------------------------------------------------------------------------
    def check(self, k: int, t_s: float, stop_requested: bool = False) -> Decision:
        """At the start of cycle k (plant time t_s): a stop request, CMD_FINAL, the watchdog, the end of the
        safe reaction. A TRIP decision is recorded (`trip`) before it is returned."""
        # the common case first, in few operations: it runs every cycle
        if not stop_requested and self.fault is None and self.final_received is None and \
                k - self.last_cmd_rx_cycle < self.watchdog_cycles:
            return RUN
        if stop_requested:
            return Decision(Action.END if self.tripped else Action.INTERRUPT, "stop requested")
        if self.tripped:
            return HOLD if t_s - self.fault_t < self.post_trip_s else Decision(Action.END, "safe reaction over")
        if self.final_received is not None:
            safe = "|CMD_SAFE_STOP" if self.final_received.flags & CMD_SAFE_STOP else ""
            self.final_trip = True
            return self.trip(f"controller stopped before the end (CMD_FINAL{safe} at t={t_s:.4f} s)", t_s,
                             peer_gone=True)
        silent = k - self.last_cmd_rx_cycle
        why = self.rejects()
        return self.trip(f"watchdog: no valid command for {silent * self.period_s * 1e3:.0f} ms "
                         f"(plant.watchdog_s = {self.watchdog_s:g} s)" + (f"; {why}" if why else ""), t_s,
                         watchdog=True)

    def check_force(self, fn_peak_N: float, t_s: float) -> Decision:
        """After a cycle's physics (ending at plant time t_s), its largest true normal force."""
        if not fn_peak_N > self.hard_force_limit_N:
            return RUN if self.fault is None else HOLD
        if self.fault is not None:
            return HOLD
        return self.trip(f"hard force limit: true Fn {fn_peak_N:.1f} N > {self.hard_force_limit_N:g} N at "
                         f"t={t_s:.4f} s", t_s)

    def check_wait(self, k: int, waited_ns: int, t_s: float) -> Decision:
        """Lockstep: waited `waited_ns` for the answer to state k (plant time t_s)."""
        if self.tripped:
            return HOLD
        if self.lockstep_timeout_ns is None or waited_ns < self.lockstep_timeout_ns:
            return RUN
        return self.trip(f"watchdog: no valid command answering state {k} for {waited_ns * 1e-9:.1f} s (lockstep: "
                         f"transport.lockstep_timeout_s = {self.lockstep_timeout_s:g} s)", t_s, peer_gone=True,
                         watchdog=True)

    def check_done(self, stop_requested: bool = False) -> Decision:
        """After the scenario (the DONE states): CMD_FINAL or a stop request ends the session."""
        if self.final_received is not None:
            return Decision(Action.END, "CMD_FINAL")
        if stop_requested:
            return Decision(Action.END, "stop requested")
        return RUN

    def trip(self, reason: str, t_s: float, peer_gone: bool = False, watchdog: bool = False) -> Decision:
        """Record a trip at plant time t_s (the first one of a session wins; a later one is HOLD)."""
        if self.tripped:
            return HOLD
        self.fault, self.fault_t, self.peer_gone, self.watchdog_trip = reason, t_s, peer_gone, watchdog
        return Decision(Action.TRIP, reason, watchdog, peer_gone)

    def peer_lost(self, peer_silent_ns: int) -> bool:
        """At the end of the safe reaction: is the controller gone? After a watchdog trip that depends on its
        heartbeats (silent for more than PEER_SILENT_HEARTBEATS periods); otherwise the trip said so or not."""
        if self.watchdog_trip:
            self.peer_gone = peer_silent_ns > PEER_SILENT_HEARTBEATS * HEARTBEAT_PERIOD_S * 1e9
        return self.peer_gone
