"""The joints: friction and two-mass elasticity.

Friction per joint (Coulomb + viscous + Stribeck):  f(v) = -sign(v) (Fc + (Fs - Fc) exp(-(v/vs)^2)) - Fv v.
The Coulomb/Stribeck part is treated as a stick/slip constraint at the velocity level (implicit): over a
sub-step of length dt a joint whose velocity would be v_free without it sticks (v = 0) when the torque
that stops it, |v_free| J_eff / dt, is at most Fs, and slides with the Stribeck torque otherwise. So a
joint at rest breaks away exactly when the net torque on it exceeds Fs, and never creeps below it. The
viscous part is explicit.

Or (`friction_model: lugre`) the LuGre model (Canudas de Wit, Olsson, Astrom, Lischinsky 1995), with
pre-sliding: a bristle deflection z per joint,
    z' = v - sigma0 |v| z / g(v),   g(v) = Fc + (Fs - Fc) exp(-(v/vs)^2),   f = -(sigma0 z + sigma1 z' + Fv v).
Below breakaway the joint is a spring sigma0 (damped by sigma1): a small displacement from rest is elastic
and comes back; sliding at a constant v the torque is the Stribeck curve g(v) + Fv v. Over a sub-step, v
held, z' is linear in z and is integrated exactly (z relaxes to sign(v) g(v) / sigma0 at the rate
sigma0 |v| / g(v)), so a stiff bristle is stable at any sub-step; the torque is explicit.

Two-mass joint (per joint, link side q, motor side theta, both in joint units after the gear):
    tau_s = K (theta - q) + D (theta' - q')                the gear's spring and damper; with backlash b
                                                           the teeth touch only beyond +-b/2 of deflection:
                                                           tau_s = K (d -+ b/2) + D d', and 0 inside the gap
    M(q) q'' + h(q, q') = tau_s - J^T F                   the arm (eq. 1, the link side)
    Jm theta'' = tau_drive - tau_s + f(theta')            the motor, with the joint's friction
The encoders sit on the motors: the controller sees theta, not q (plant_emulator/plant.py).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import Field, model_validator

from hil_core.config import ConfigError
from hil_core.plant_elements import register
from protocol.registry import Section

# parameters
(FRICTION_ON, ELASTIC_ON, FC1, FC2, FS1, FS2, VS, FV1, FV2, K1, K2, D1, D2, JM1, JM2, GAP1, GAP2,
 LUGRE_ON, SIGMA0_1, SIGMA0_2, SIGMA1_1, SIGMA1_2) = range(22)
N_PARAMS = 22
# state: the motor side (two-mass joints), the LuGre bristles' deflection (rad)
TH1, TH2, THD1, THD2, Z1, Z2 = range(6)
N_STATE = 6  # the state's length


def params(j) -> list[float]:
    """From plant.joints (JointsConfig, below)."""
    fs = j.static_Nm if j.static_Nm is not None else j.coulomb_Nm
    k = j.stiffness_Nm_per_rad if j.elastic else (0.0, 0.0)
    return [1.0 if j.friction else 0.0, 1.0 if j.elastic else 0.0, j.coulomb_Nm[0], j.coulomb_Nm[1], fs[0], fs[1],
            j.stribeck_velocity_radps, j.viscous_Nms[0], j.viscous_Nms[1], k[0], k[1],
            j.damping_Nms_per_rad[0], j.damping_Nms_per_rad[1], j.motor_inertia_kgm2[0], j.motor_inertia_kgm2[1],
            math.radians(j.backlash_arcmin[0] / 60.0) / 2.0, math.radians(j.backlash_arcmin[1] / 60.0) / 2.0,
            1.0 if j.friction_model == "lugre" else 0.0, j.lugre_stiffness_Nm_per_rad[0],
            j.lugre_stiffness_Nm_per_rad[1], j.lugre_damping_Nms_per_rad[0], j.lugre_damping_Nms_per_rad[1]]


def initial_state(p, q1: float, q2: float, tau1: float, tau2: float) -> list[float]:
    """Motors at rest, the springs deflected so that they carry (tau1, tau2) (the static load; with backlash the
    teeth in contact on the loaded side)."""
    if p[ELASTIC_ON] == 0.0:
        return [q1, q2, 0.0, 0.0, 0.0, 0.0]
    return [q1 + tau1 / p[K1] + math.copysign(p[GAP1], tau1), q2 + tau2 / p[K2] + math.copysign(p[GAP2], tau2),
            0.0, 0.0, 0.0, 0.0]


def stick_slip(v_free: float, w_dt: float, v_now: float, fc: float, fs: float, vs: float) -> float:
    """The Coulomb/Stribeck torque over one sub-step: v_free is the velocity without it, w_dt = dt / J_eff,
    v_now the velocity at the sub-step's start (the Stribeck curve's argument)."""
    if fs <= 0.0:
        return 0.0
    if abs(v_free) <= w_dt * fs:
        return -v_free / w_dt  # sticks: exactly the torque that stops it, at most Fs
    mag = kinetic(v_now, fc, fs, vs)
    return -mag if v_free > 0.0 else mag


def kinetic(v: float, fc: float, fs: float, vs: float) -> float:
    """The Stribeck curve: the Coulomb/Stribeck torque's magnitude while sliding at v."""
    x = v / vs
    return fc + (fs - fc) * math.exp(-x * x)


def lugre(z: float, v: float, fc: float, fs: float, vs: float, sigma0: float, sigma1: float,
          dt: float) -> tuple[float, float]:
    """The LuGre torque on a joint over one sub-step at velocity v from the bristle deflection z: (torque,
    the deflection at the sub-step's end). Viscous friction is not in it (the caller's, as for stick_slip)."""
    if fs <= 0.0:
        return 0.0, z
    g = kinetic(v, fc, fs, vs)
    a = sigma0 * abs(v) / g
    if a * dt < 1e-12:
        z_new = z + v * dt  # at rest: the bristles move with the joint
    else:
        z_ss = v / a  # sign(v) g / sigma0: the deflection while sliding
        z_new = z_ss + (z - z_ss) * math.exp(-a * dt)
    return -(sigma0 * z_new + sigma1 * (z_new - z) / dt), z_new


def rigid_friction(p, qd1: float, qd2: float, v1: float, v2: float, w11: float, w12: float, w22: float,
                   dt: float) -> tuple[float, float]:
    """Stick/slip of the two rigid joints, coupled by the arm's inertia: (w11, w12, w22) = M^-1, (v1, v2) the
    new velocities without the Coulomb/Stribeck torques; returns the new velocities. The cases in turn:
    both stick (the torques that stop both are within the static limits), one sticks while the other
    slides, both slide."""
    fs1, fs2, vs = p[FS1], p[FS2], p[VS]
    if fs1 <= 0.0 and fs2 <= 0.0:
        return v1, v2
    det = w11 * w22 - w12 * w12
    m11, m12, m22 = w22 / det, -w12 / det, w11 / det
    f1 = -(m11 * v1 + m12 * v2) / dt
    f2 = -(m12 * v1 + m22 * v2) / dt
    if abs(f1) <= fs1 and abs(f2) <= fs2:
        return 0.0, 0.0
    k1 = kinetic(qd1, p[FC1], fs1, vs) if fs1 > 0.0 else 0.0
    k2 = kinetic(qd2, p[FC2], fs2, vs) if fs2 > 0.0 else 0.0
    # joint 1 sticks, joint 2 slides the way it would go with joint 1 held
    f2 = -k2 if v2 - w12 / w11 * v1 > 0.0 else k2
    f1 = -(v1 + dt * w12 * f2) / (dt * w11)
    if abs(f1) <= fs1:
        return 0.0, v2 + dt * (w12 * f1 + w22 * f2)
    # joint 2 sticks, joint 1 slides
    f1 = -k1 if v1 - w12 / w22 * v2 > 0.0 else k1
    f2 = -(v2 + dt * w12 * f1) / (dt * w22)
    if abs(f2) <= fs2:
        return v1 + dt * (w11 * f1 + w12 * f2), 0.0
    f1 = -k1 if v1 > 0.0 else k1
    f2 = -k2 if v2 > 0.0 else k2
    return v1 + dt * (w11 * f1 + w12 * f2), v2 + dt * (w12 * f1 + w22 * f2)


def gear_torque(k: float, d: float, gap: float, deflection: float, rate: float) -> float:
    """The gear's torque at a deflection (motor minus link) and its rate; `gap` is half the backlash."""
    if gap > 0.0:
        if deflection > gap:
            deflection -= gap
        elif deflection < -gap:
            deflection += gap
        else:
            return 0.0  # inside the backlash: the teeth do not touch
    return k * deflection + d * rate


def spring_torques(p, s, q1: float, q2: float, qd1: float, qd2: float) -> tuple[float, float]:
    """tau_s of both two-mass joints."""
    return (gear_torque(p[K1], p[D1], p[GAP1], s[TH1] - q1, s[THD1] - qd1),
            gear_torque(p[K2], p[D2], p[GAP2], s[TH2] - q2, s[THD2] - qd2))


def motor_joint(p, s, i: int, tau: float, ts: float, friction: bool, bristles: bool, dt: float) -> None:
    """Joint i's (0: joint 1, 1: joint 2) motor side over one sub-step (semi-implicit Euler), with its friction.
    Each per-joint parameter and state of joint 2 sits one index after joint 1's (FC2 = FC1 + 1, ...)."""
    w = dt / p[JM1 + i]
    v = s[THD1 + i]
    e = tau - ts
    if friction:
        e -= p[FV1 + i] * v
    if bristles:
        f, s[Z1 + i] = lugre(s[Z1 + i], v, p[FC1 + i], p[FS1 + i], p[VS], p[SIGMA0_1 + i], p[SIGMA1_1 + i], dt)
        e += f
    vf = v + w * e
    if friction and not bristles:
        vf += w * stick_slip(vf, w, v, p[FC1 + i], p[FS1 + i], p[VS])
    s[THD1 + i] = vf
    s[TH1 + i] += vf * dt


def motor_substep(p, s, tau1: float, tau2: float, ts1: float, ts2: float, dt: float) -> None:
    """The motor sides over one sub-step (semi-implicit Euler), with the joints' friction."""
    friction = p[FRICTION_ON] != 0.0
    bristles = friction and p[LUGRE_ON] != 0.0
    motor_joint(p, s, 0, tau1, ts1, friction, bristles, dt)
    motor_joint(p, s, 1, tau2, ts2, friction, bristles, dt)


# ---- the element's declaration: its config section (plant.joints) and its registration ----------------------

NonNegPair = tuple[Annotated[float, Field(ge=0.0, le=1e5)], Annotated[float, Field(ge=0.0, le=1e5)]]
PosPair = tuple[Annotated[float, Field(gt=0.0, le=1e9)], Annotated[float, Field(gt=0.0, le=1e9)]]


class JointsConfig(Section):
    """plant.joints: friction and elasticity of the joints (plant_emulator/elements/joint.py). Friction acts
    on the motor side of an elastic joint. Defaults: rigid, frictionless joints."""

    coulomb_Nm: NonNegPair = Field((0.0, 0.0), description="Nm, (joint 1, joint 2) Coulomb friction")
    static_Nm: NonNegPair | None = Field(None, description="Nm, static friction (breakaway torque), >= coulomb_Nm; "
                                         "null: = coulomb_Nm (no Stribeck effect)")
    stribeck_velocity_radps: float = Field(0.1, gt=0.0, le=100.0, description="rad/s, Stribeck velocity")
    viscous_Nms: NonNegPair = Field((0.0, 0.0), description="N m s/rad, viscous friction")
    stiffness_Nm_per_rad: tuple[Annotated[float, Field(gt=0.0, le=1e9)],
                                Annotated[float, Field(gt=0.0, le=1e9)]] | None = Field(
        None, description="Nm/rad, gear stiffness of a two-mass joint; null: rigid joints")
    damping_Nms_per_rad: NonNegPair = Field((0.0, 0.0), description="N m s/rad, gear damping (two-mass joints)")
    motor_inertia_kgm2: tuple[Annotated[float, Field(gt=0.0, le=1e4)], Annotated[float, Field(gt=0.0, le=1e4)]] = (
        Field((0.5, 0.5), description="kg m^2, motor + gear inertia reflected to the joint (two-mass joints)"))
    backlash_arcmin: tuple[Annotated[float, Field(ge=0.0, le=60.0)], Annotated[float, Field(ge=0.0, le=60.0)]] = (
        Field((0.0, 0.0), description="arcmin, the gear's lost motion (two-mass joints only)"))
    friction_model: Literal["stribeck", "lugre"] = Field(
        "stribeck", description="stribeck: Coulomb + Stribeck as stick/slip (no motion below breakaway) / lugre: "
        "the LuGre model, with pre-sliding (the bristles' spring below breakaway)")
    lugre_stiffness_Nm_per_rad: PosPair = Field(
        (1.0e4, 1.0e4), description="Nm/rad, LuGre sigma0: the pre-sliding stiffness (the deflection at breakaway "
        "is static_Nm / sigma0: 1.4e-4 rad, 0.5 arcmin, for the industrial preset's joint 1)")
    lugre_damping_Nms_per_rad: NonNegPair = Field(
        (100.0, 100.0), description="N m s/rad, LuGre sigma1: the bristles' damping")

    @property
    def friction(self) -> bool:
        return any(self.coulomb_Nm) or any(self.viscous_Nms) or (self.static_Nm is not None and any(self.static_Nm))

    @property
    def elastic(self) -> bool:
        return self.stiffness_Nm_per_rad is not None

    @model_validator(mode="after")
    def _static_above_coulomb(self):
        if self.static_Nm is not None and any(s < c for s, c in zip(self.static_Nm, self.coulomb_Nm, strict=True)):
            raise ValueError("static_Nm must be >= coulomb_Nm")
        if any(self.backlash_arcmin) and self.stiffness_Nm_per_rad is None:
            raise ValueError("backlash_arcmin needs two-mass joints (stiffness_Nm_per_rad)")
        return self


def check(cfg) -> None:
    """Semi-implicit Euler at the physics rate: the fastest joint mode (a two-mass joint's gear, the LuGre
    bristles' spring) must stay well below it, and the bristles' damping must not overshoot in a sub-step."""
    j = cfg.plant.joints
    lugre = j.friction and j.friction_model == "lugre"
    if not j.elastic and not lugre:
        return
    from hil_core.arm import inverse_kinematics, mass_matrix

    dt = 1.0 / cfg.plant.physics_rate_hz
    d = cfg.control.desired
    arm = cfg.arm.params()
    _, q2 = inverse_kinematics(arm, d.x_m, d.y_m, d.elbow)
    m11, m12, m22 = mass_matrix(arm, q2)
    det = m11 * m22 - m12 * m12
    w_link = (m22 / det, m11 / det)  # diagonal of M^-1
    for i in range(2):
        if j.elastic:
            K, Jm = j.stiffness_Nm_per_rad[i], j.motor_inertia_kgm2[i]
            w = math.sqrt(K * (1.0 / Jm + w_link[i]))
            if w * dt > 0.5:
                raise ConfigError("plant.joints.stiffness_Nm_per_rad", f"joint {i + 1}: a {w / (2 * math.pi):.0f} "
                                  f"Hz mode needs plant.physics_rate_hz >= {2.0 * w:.0f} Hz")
        if lugre:  # the bristles act on the motor (two-mass joints) or on the link
            inv_j = 1.0 / j.motor_inertia_kgm2[i] if j.elastic else w_link[i]
            w = math.sqrt(j.lugre_stiffness_Nm_per_rad[i] * inv_j)
            if w * dt > 0.5:
                raise ConfigError("plant.joints.lugre_stiffness_Nm_per_rad", f"joint {i + 1}: a "
                                  f"{w / (2 * math.pi):.0f} Hz pre-sliding mode needs plant.physics_rate_hz >= "
                                  f"{2.0 * w:.0f} Hz")
            if j.lugre_damping_Nms_per_rad[i] * inv_j * dt > 0.5:
                raise ConfigError("plant.joints.lugre_damping_Nms_per_rad", f"joint {i + 1}: at most "
                                  f"{0.5 / (inv_j * dt):.0f} N m s/rad at plant.physics_rate_hz "
                                  f"{cfg.plant.physics_rate_hz:.0f}")


register("joints", section=JointsConfig, enabled=lambda s: s.friction or s.elastic, check=check,
         description="joint friction (Coulomb + viscous + Stribeck: stick/slip, or LuGre with pre-sliding) and "
                     "two-mass elasticity with backlash",
         params=lambda sec, cfg, timeline: params(sec), n_params=N_PARAMS,
         initial_state=lambda p, start: initial_state(p, start.q1, start.q2, start.tau1, start.tau2), data_slot="js",
         kernel_order=1)
