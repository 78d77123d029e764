"""The joint drives: the torque a drive delivers for a commanded one (after the saturation at
arm.tau_max_Nm, which the plant applies to the command).

    u = (1 + e_kt) tau_cmd                         torque-constant error
    tau'' = wn^2 (u - tau) - 2 zeta wn tau'        2nd-order torque response (natural frequency wn)
    tau_out = tau (1 + r sin(p theta))             ripple: r of the torque, p periods per joint revolution

The 2nd-order response is discretised exactly for a command held over a physics sub-step (the matrix
exponential), so its samples are the continuous step response's. Ripple follows the joint angle theta
(the motor side of an elastic joint): its frequency is p |theta'| / (2 pi).
"""

from __future__ import annotations

import math
from typing import Annotated

import numpy as np
from pydantic import Field

from hil_core.plant_elements import register
from protocol.registry import Section

# parameters
BANDWIDTH_ON, KT1, KT2, RIPPLE, RIPPLE_P, AD11, AD12, AD21, AD22, BD1, BD2 = range(11)
N_PARAMS = 11
# state: (torque, its rate) per joint
TAU1, TAUD1, TAU2, TAUD2 = range(4)
N_STATE = 4  # the state's length


def params(d, dt: float) -> list[float]:
    """From plant.drive (DriveConfig, below) at the physics sub-step dt."""
    ad = np.eye(2)
    bd = np.zeros(2)
    if d.bandwidth_hz is not None:
        from scipy.linalg import expm  # here: a config is validated (this module imported) without scipy

        wn = 2.0 * math.pi * d.bandwidth_hz
        a = np.array([[0.0, 1.0], [-wn * wn, -2.0 * d.damping * wn]])
        b = np.array([0.0, wn * wn])
        # [[Ad, Bd], [0, 1]] = expm([[A, B], [0, 0]] dt): the exact zero-order-hold discretisation
        aug = np.zeros((3, 3))
        aug[:2, :2], aug[:2, 2] = a * dt, b * dt
        e = expm(aug)
        ad, bd = e[:2, :2], e[:2, 2]
    return [1.0 if d.bandwidth_hz is not None else 0.0,
            1.0 + d.torque_constant_error_pct[0] / 100.0, 1.0 + d.torque_constant_error_pct[1] / 100.0,
            d.ripple_pct / 100.0, d.ripple_periods_per_rev,  # the phase: periods per rev x the angle (rad)
            float(ad[0, 0]), float(ad[0, 1]), float(ad[1, 0]), float(ad[1, 1]), float(bd[0]), float(bd[1])]


def initial_state(tau1: float, tau2: float) -> list[float]:
    """At rest, delivering (tau1, tau2) (the torque holding the start pose)."""
    return [tau1, 0.0, tau2, 0.0]


def drive_substep(p, s, tau1: float, tau2: float, th1: float, th2: float) -> tuple[float, float]:
    """The torques delivered over this sub-step for the (saturated) command; advances the response."""
    u1 = p[KT1] * tau1
    u2 = p[KT2] * tau2
    if p[BANDWIDTH_ON] != 0.0:
        y1, v1, y2, v2 = s[TAU1], s[TAUD1], s[TAU2], s[TAUD2]
        s[TAU1] = p[AD11] * y1 + p[AD12] * v1 + p[BD1] * u1
        s[TAUD1] = p[AD21] * y1 + p[AD22] * v1 + p[BD2] * u1
        s[TAU2] = p[AD11] * y2 + p[AD12] * v2 + p[BD1] * u2
        s[TAUD2] = p[AD21] * y2 + p[AD22] * v2 + p[BD2] * u2
        u1, u2 = y1, y2  # the torque at the start of the sub-step drives it
    r = p[RIPPLE]
    if r > 0.0:
        u1 *= 1.0 + r * math.sin(p[RIPPLE_P] * th1)
        u2 *= 1.0 + r * math.sin(p[RIPPLE_P] * th2)
    return u1, u2


# ---- the element's declaration: its config section (plant.drive) and its registration ----------------------

class DriveConfig(Section):
    """plant.drive: the joint drives' torque response (plant_emulator/elements/drive.py); the saturation is
    arm.tau_max_Nm. Defaults: the ideal drive (the commanded torque, at once)."""

    bandwidth_hz: float | None = Field(None, gt=0.0, le=1e5, description="Hz, natural frequency of the 2nd-order "
                                       "torque response to the command; null: ideal (instant) torque")
    damping: float = Field(0.7, gt=0.0, le=10.0, description="-, damping ratio of that response")
    torque_constant_error_pct: tuple[Annotated[float, Field(ge=-50.0, le=50.0)],
                                     Annotated[float, Field(ge=-50.0, le=50.0)]] = Field(
        (0.0, 0.0), description="%, (joint 1, joint 2) error of the torque constant: torque = (1 + e) x command")
    ripple_pct: float = Field(0.0, ge=0.0, le=50.0, description="%, torque ripple amplitude, of the applied torque")
    ripple_periods_per_rev: float = Field(600.0, gt=0.0, le=1e5, description="ripple periods per joint "
                                          "revolution (motor poles x gear ratio): its frequency follows joint speed")

    @property
    def active(self) -> bool:
        return self.bandwidth_hz is not None or any(self.torque_constant_error_pct) or self.ripple_pct > 0.0


register("drive", section=DriveConfig, enabled=lambda s: s.active,
         description="the joint drives' torque response: 2nd-order bandwidth, torque-constant error, ripple",
         params=lambda sec, cfg, timeline: params(sec, cfg.control.period_s / cfg.substeps), n_params=N_PARAMS,
         initial_state=lambda p, start: initial_state(start.tau1, start.tau2), data_slot="ds", kernel_order=0)
