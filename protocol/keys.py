"""Zenoh key expressions: every rig lives under "<prefix>/<rig>/", so several rigs share one network.

    <prefix>/<rig>/state                  JointState, plant -> controller (real-time path)
    <prefix>/<rig>/command                TorqueCommand, controller -> plant (real-time path)
    <prefix>/<rig>/heartbeat/plant        Heartbeat from the plant
    <prefix>/<rig>/heartbeat/controller   Heartbeat from the controller

prefix may contain "/" (e.g. "lab2/grind"); neither part may contain wildcards or Zenoh's special
characters, so a key never matches more than it names.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.messages import Role

# Chunks: non-empty, none of Zenoh's reserved characters (* $ ? #) nor whitespace.
_CHUNK = r"[A-Za-z0-9_\-.]+"
PREFIX_PATTERN = rf"^{_CHUNK}(/{_CHUNK})*$"
RIG_PATTERN = rf"^{_CHUNK}$"

ROLES = tuple(r.label for r in Role)


def _check(value: str, pattern: str, what: str) -> str:
    if not re.match(pattern, value):
        raise ValueError(f"invalid {what} {value!r}: letters, digits, '_', '-', '.' (prefix: '/'-separated)")
    return value


@dataclass(frozen=True, slots=True)
class RigKeys:
    state: str
    command: str
    heartbeat_plant: str
    heartbeat_controller: str
    all: str  # "<prefix>/<rig>/**", e.g. for an ACL or a monitoring subscriber

    def heartbeat(self, role: Role | str) -> str:
        try:
            role = Role.of(role)
        except ValueError:
            raise ValueError(f"role must be one of {ROLES}, not {role!r}") from None
        return self.heartbeat_plant if role is Role.PLANT else self.heartbeat_controller


def rig_keys(prefix: str, rig: str) -> RigKeys:
    base = f"{_check(prefix, PREFIX_PATTERN, 'prefix')}/{_check(rig, RIG_PATTERN, 'rig')}"
    return RigKeys(
        state=f"{base}/state",
        command=f"{base}/command",
        heartbeat_plant=f"{base}/heartbeat/plant",
        heartbeat_controller=f"{base}/heartbeat/controller",
        all=f"{base}/**",
    )
