"""The paper's adaptive hybrid position/force law (eqs. 8-11 with the switching rule of eq. 16).

    tau     = tau_p + tau_bar + tau_hat
    tau_p   = M(q) J^-1 (Xdd_d + kv (Xd_d - Xd) + kp (X_d - X) - Jdot qdot) + h(q, qdot)     eq. 9
    tau_bar = J^T F                       open-loop compensation of the measured contact force  eq. 10
    tau_hat = -kn J1^T (Fn - Fnd)         normal-force feedback                                 eq. 11
    kn      = 0 if Fn <= F_nmax, else kn_on                                                     eq. 16

Shaped like libfranka's control callback: `law(state, dt) -> ControlOutput`, a pure function of the
state and the law's own small memory (switch state, last tau_hat for the rate limit). No I/O, no clock.
Two options the paper does not have, off by default: a hysteresis band on the switch and a rate limit
on tau_hat (both help at real control rates, see `grind analyze`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from hil_core.arm import (
    ArmParams,
    SurfaceFrame,
    bias_forces,
    forward_kinematics,
    jacobian,
    jacobian_dot_qdot,
    mass_matrix,
)
from hil_core.config import Config
from hil_core.scenario import Timeline


@dataclass(slots=True)
class RobotState:
    t: float  # plant time, s
    q1: float
    q2: float
    qd1: float
    qd2: float
    Fx: float  # measured contact force (tool on workpiece), world frame, N
    Fy: float


@dataclass(slots=True)
class ControlOutput:
    tau1: float
    tau2: float
    tau_p: tuple[float, float]
    tau_bar: tuple[float, float]
    tau_hat: tuple[float, float]
    kn: float  # gain in force this cycle (0 or kn_on)
    Fn: float  # measured normal force, N
    x: float  # tool position from the nominal model, m
    y: float
    x_d: float  # desired tool position, m
    y_d: float
    error_normal_m: float  # n . (X_d - X): > 0 when the tool stands back from the desired path
    retracting: bool


class HybridForceLaw:
    def __init__(
        self, arm: ArmParams, frame: SurfaceFrame, timeline: Timeline, *, kp: float, kv: float, kn: float,
        F_nmax: float, F_nd: float, hysteresis_N: float = 0.0, tau_hat_rate_limit: float | None = None,
    ):
        self.arm = arm
        self.frame = frame
        self.timeline = timeline
        self.kp, self.kv, self.kn_on = kp, kv, kn
        self.F_nmax, self.F_nd = F_nmax, F_nd
        self.hysteresis_N = hysteresis_N
        self.tau_hat_rate_limit = tau_hat_rate_limit
        self.active = False
        self._tau_hat = (0.0, 0.0)
        self._retract = None  # (t_start, distance_m, duration_s)
        self._retract_origin = None  # desired point where the stop began

    @classmethod
    def from_config(cls, cfg: Config) -> "HybridForceLaw":
        c = cfg.control
        return cls(
            cfg.nominal_arm().params(), cfg.workpiece.surface.frame(), Timeline.from_config(cfg),
            kp=c.kp, kv=c.kv, kn=c.kn, F_nmax=c.F_nmax_N, F_nd=cfg.F_nd_N, hysteresis_N=c.hysteresis_N,
            tau_hat_rate_limit=c.tau_hat_rate_limit_Nm_per_s,
        )

    def begin_retract(self, t: float, distance_m: float, duration_s: float) -> None:
        """Safe stop: move the desired point back along -n (smoothly), force feedback off."""
        if self._retract is None:
            self._retract = (t, distance_m, duration_s)

    @property
    def retracting(self) -> bool:
        return self._retract is not None

    def _desired(self, t: float):
        xd, yd, vxd, vyd = self.timeline.desired(t)
        axd = ayd = 0.0
        if self._retract is not None:
            t0, dist, dur = self._retract
            if self._retract_origin is None:
                self._retract_origin = (xd, yd)
            xd, yd = self._retract_origin  # freeze the path where the stop began
            u = min(max((t - t0) / dur, 0.0), 1.0)
            # raised-cosine profile: zero velocity at both ends
            r = dist * (0.5 - 0.5 * math.cos(math.pi * u))
            rv = dist * 0.5 * math.pi / dur * math.sin(math.pi * u) if u < 1.0 else 0.0
            ra = dist * 0.5 * (math.pi / dur) ** 2 * math.cos(math.pi * u) if u < 1.0 else 0.0
            n = self.frame
            xd, yd = xd - n.nx * r, yd - n.ny * r
            vxd, vyd = -n.nx * rv, -n.ny * rv
            axd, ayd = -n.nx * ra, -n.ny * ra
        return xd, yd, vxd, vyd, axd, ayd

    def __call__(self, s: RobotState, dt: float) -> ControlOutput:
        p = self.arm
        q1, q2, qd1, qd2 = s.q1, s.q2, s.qd1, s.qd2
        x, y = forward_kinematics(p, q1, q2)
        j11, j12, j21, j22 = jacobian(p, q1, q2)
        vx = j11 * qd1 + j12 * qd2
        vy = j21 * qd1 + j22 * qd2
        xd, yd, vxd, vyd, axd, ayd = self._desired(s.t)

        # eq. 9: computed torque in task space
        jdx, jdy = jacobian_dot_qdot(p, q1, q2, qd1, qd2)
        ax = axd + self.kv * (vxd - vx) + self.kp * (xd - x) - jdx
        ay = ayd + self.kv * (vyd - vy) + self.kp * (yd - y) - jdy
        det = j11 * j22 - j12 * j21
        a1 = (j22 * ax - j12 * ay) / det
        a2 = (j11 * ay - j21 * ax) / det
        m11, m12, m22 = mass_matrix(p, q2)
        h1, h2 = bias_forces(p, q1, q2, qd1, qd2)
        tau_p = (m11 * a1 + m12 * a2 + h1, m12 * a1 + m22 * a2 + h2)

        # eq. 10: J^T F
        tau_bar = (j11 * s.Fx + j21 * s.Fy, j12 * s.Fx + j22 * s.Fy)

        # eq. 16 switch (with optional hysteresis), eq. 11 feedback along the normal row J1 = n^T J
        nx, ny = self.frame.nx, self.frame.ny
        Fn = s.Fx * nx + s.Fy * ny
        if self.active:
            self.active = Fn > self.F_nmax - self.hysteresis_N
        else:
            self.active = Fn > self.F_nmax
        if self._retract is not None:
            self.active = False
        kn = self.kn_on if self.active else 0.0
        J1 = (nx * j11 + ny * j21, nx * j12 + ny * j22)
        g = -kn * (Fn - self.F_nd)
        tau_hat = (J1[0] * g, J1[1] * g)
        if self.tau_hat_rate_limit is not None:
            lim = self.tau_hat_rate_limit * dt
            prev = self._tau_hat
            tau_hat = (
                min(max(tau_hat[0], prev[0] - lim), prev[0] + lim),
                min(max(tau_hat[1], prev[1] - lim), prev[1] + lim),
            )
        self._tau_hat = tau_hat

        return ControlOutput(
            tau1=tau_p[0] + tau_bar[0] + tau_hat[0],
            tau2=tau_p[1] + tau_bar[1] + tau_hat[1],
            tau_p=tau_p, tau_bar=tau_bar, tau_hat=tau_hat, kn=kn, Fn=Fn, x=x, y=y, x_d=xd, y_d=yd,
            error_normal_m=(xd - x) * nx + (yd - y) * ny, retracting=self._retract is not None,
        )
