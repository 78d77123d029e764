"""Message schema shared by the plant emulator and the controller daemon.

Plain dataclasses: the one definition every transport (Zenoh binary codec, CAN/DBC) encodes.
Units are SI. Angles in rad, torques in N*m, forces in N, times in ns.

Force convention: `force_N` is the contact force the tool exerts on the workpiece, in the world
frame (x, y), as the wrist F/T sensor reports it after the plant's sensor model (bias, noise,
low-pass). The controller projects it onto the surface normal to get Fn.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

PROTOCOL_VERSION = 1
HEARTBEAT_PERIOD_S = 0.1  # each side's heartbeat period in a run (the CAN bus budget counts it too)


class Role(IntEnum):
    """The two sides of the rig. The int is what Heartbeat.role carries on the wire; `label` is the name in
    configs, key expressions and log lines ("plant", "controller")."""

    PLANT = 1
    CONTROLLER = 2

    @property
    def label(self) -> str:
        return self.name.lower()

    @property
    def peer(self) -> Role:
        return Role.CONTROLLER if self is Role.PLANT else Role.PLANT

    @classmethod
    def of(cls, role: Role | int | str) -> Role:
        """A Role from itself, its wire number or its label; ValueError for anything else."""
        if isinstance(role, str):
            for r in cls:
                if r.label == role:
                    return r
            raise ValueError(f"role must be 'plant' or 'controller', not {role!r}")
        return cls(role)


# Plant status flags (JointState.flags)
FLAG_FAULT = 1 << 0  # plant tripped (watchdog, hard force limit, ...): commands ignored until re-armed
FLAG_SAFE_REACTION = 1 << 1  # plant is applying its own safe reaction (hold / retract)
FLAG_HELD_LAST = 1 << 2  # no fresh command this cycle: last torque held (one-cycle substitute)
FLAG_DONE = 1 << 3  # scenario finished (all passes done)

# Command flags (TorqueCommand.flags)
CMD_KN_ACTIVE = 1 << 0  # eq. 16: force-feedback branch active in this command
CMD_SAFE_STOP = 1 << 1  # controller is retracting / stopping
CMD_FINAL = 1 << 2  # last command of the run: plant may stop


@dataclass(slots=True)
class JointState:
    """Plant -> controller, once per drive cycle."""

    sender_id: int
    seq: int
    plant_time_ns: int  # plant's scenario time (starts at 0)
    send_time_ns: int  # time.monotonic_ns() at send (same-host latency measurement)
    q: tuple[float, float]
    qdot: tuple[float, float]
    force_N: tuple[float, float]
    flags: int = 0
    pass_index: int = 0


@dataclass(slots=True)
class TorqueCommand:
    """Controller -> plant, one per state received (plant clock) or per controller tick."""

    sender_id: int
    seq: int
    state_seq: int  # seq of the JointState this command was computed from
    state_send_time_ns: int  # echo of JointState.send_time_ns (round-trip measurement)
    send_time_ns: int
    tau: tuple[float, float]
    kn: float = 0.0
    flags: int = 0


@dataclass(slots=True)
class Heartbeat:
    """Either side, periodically (e.g. 10 Hz): liveness, status and the deadline monitor summary."""

    sender_id: int
    seq: int
    send_time_ns: int
    role: int  # Role: 1 = plant, 2 = controller
    status: int  # 0 ok, 1 running, 2 stopping, 3 fault
    cycles: int = 0
    misses: int = 0
    max_consecutive_misses: int = 0
    success_rate: float = 1.0  # rolling, last 100 cycles
    extra: dict = field(default_factory=dict)  # not encoded on CAN; JSON-able stats on Zenoh


@dataclass(slots=True)
class Hello:
    """Either side, in the session handshake only (protocol.session): its nonce for the session key, and the
    peer's nonce it answers (0: none). Authenticated under the rig key; everything else under the session key.
    Never delivered to a node: the transport consumes it."""

    sender_id: int
    seq: int
    role: int  # Role
    nonce: int  # NONCE_BITS random bits, never 0
    echo: int = 0  # the peer's nonce this one answers, 0: none


NONCE_BITS = 56  # session nonces (what one classic CAN frame carries beside its counter)

Message = JointState | TorqueCommand | Heartbeat

ROLE_PLANT = Role.PLANT
ROLE_CONTROLLER = Role.CONTROLLER

STATUS_OK = 0
STATUS_RUNNING = 1
STATUS_STOPPING = 2
STATUS_FAULT = 3
