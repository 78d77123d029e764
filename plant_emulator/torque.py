"""The torque the drive applies in cycle k (the miss policies), on top of drive.CommandMailbox / MissPolicy.

  - the command due this cycle (the mailbox's choice); before the first answer is due, the first command
    (as the simulator holds it);
  - none: the last torque for ONE cycle (FLAG_HELD_LAST), then the drive's own hold (damped joint PD +
    gravity compensation, force-capped at the last measured force, FLAG_SAFE_REACTION) until a command
    comes back;
  - after a trip: the safe reaction only (joint hold + retract along -n by safety.retract_mm over
    safety.retract_time_s, FLAG_FAULT | FLAG_SAFE_REACTION); nothing queued is applied any more.

No clock and no I/O: deterministic given the mailbox's contents and the plant's state.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from hil_core.config import Config
from plant_emulator.drive import CommandMailbox, MissPolicy
from plant_emulator.hold import JointHold
from plant_emulator.plant import PlantData, PlantModel
from protocol.messages import FLAG_FAULT, FLAG_HELD_LAST, FLAG_SAFE_REACTION, TorqueCommand


class Applied(NamedTuple):
    """What drove a cycle: kn of the applied command, its state_seq (-1: none or the start-up hold), the
    plant's flags for the state, the command's flags."""

    kn: float
    cmd_seq: int
    flags: int
    cmd_flags: int


# the cycle's Applied built as a tuple directly: a NamedTuple's own __new__ is one more Python call per cycle
_applied = tuple.__new__
SAFE_REACTION = Applied(0.0, -1, FLAG_FAULT | FLAG_SAFE_REACTION, 0)
SUBSTITUTE = Applied(0.0, -1, FLAG_SAFE_REACTION, 0)


class DriveTorque:
    """The drive's choice per cycle. `counts` is the plant's counter dict (commands_applied, held_last,
    substitute_hold, safe_reaction are counted here)."""

    def __init__(self, cfg: Config, model: PlantModel, hold_bw_hz: float, counts: dict):
        self.cfg, self.model, self.hold_bw_hz, self.counts = cfg, model, hold_bw_hz, counts
        self.mailbox = CommandMailbox(cfg.plant.command_delay_cycles, cfg.transport.clock)  # which command
        self.misses = MissPolicy()
        self.tau = (0.0, 0.0)
        self.hold: JointHold | None = None
        self.last_cmd: TorqueCommand | None = None
        self.faulted = False

    def trip(self, data: PlantData) -> None:
        """The safe reaction from now on: hold the joints and retract; forget every pending answer."""
        s = self.cfg.safety
        self.faulted = True
        self.hold = JointHold(self.model, data, s.retract_mm * 1e-3, s.retract_time_s, bandwidth_hz=self.hold_bw_hz)
        self.mailbox.clear()

    def choose(self, k: int, data: PlantData) -> tuple[tuple[float, float], Applied]:
        """(tau for cycle k, what drove it)."""
        if self.faulted:
            self.counts["safe_reaction"] += 1
            return self.hold.torque(data), SAFE_REACTION
        cmd, startup = self.mailbox.choose(k)
        if startup and cmd is not None:
            # before the first answer is due the drive holds the first command (as the simulator does)
            self.misses.hit()
            self.tau = cmd.tau
            return cmd.tau, Applied(cmd.kn, -1, 0, cmd.flags)
        if cmd is not None:  # the common case
            self.misses.miss_run = 0  # MissPolicy.hit(), inline: a Python call less every cycle
            self.hold = None
            self.tau = tau = cmd.tau
            self.counts["commands_applied"] += 1
            self.last_cmd = cmd
            return tau, _applied(Applied, (cmd.kn, cmd.state_seq, 0, cmd.flags))
        if self.misses.miss() == MissPolicy.HELD_LAST:
            self.counts["held_last"] += 1
            last = self.last_cmd
            return self.tau, Applied(last.kn if last else 0.0, -1, FLAG_HELD_LAST, last.flags if last else 0)
        if self.hold is None:
            self.hold = JointHold(self.model, data, 0.0, 1.0, force_cap_N=math.hypot(data.meas_x, data.meas_y),
                                  bandwidth_hz=self.hold_bw_hz)
        self.counts["substitute_hold"] += 1
        self.tau = self.hold.torque(data)
        return self.tau, SUBSTITUTE
