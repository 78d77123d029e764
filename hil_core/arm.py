"""Rigid-body model of the planar two-link arm (the paper's eqs. 1-2).

One implementation for both sides: the plant integrates it with its "true" parameters, the controller
uses it with its nominal ones. Functions take plain floats and return tuples: at 20 kHz physics in
CPython, scalar math is several times faster than small numpy arrays.

Conventions: q1 is measured from the world x axis, q2 relative to link 1 (counter-clockwise positive).
The tool point (wheel contact) is the end of link 2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from math import cos, sin


@dataclass(frozen=True, slots=True)
class ArmParams:
    """Immutable arm parameters (MuJoCo-style model, no state)."""

    l1: float = 0.4  # link lengths, m
    l2: float = 0.4
    m1: float = 2.0  # link masses, kg
    m2: float = 2.0
    lc1: float = 0.2  # joint-to-centre-of-mass distances, m
    lc2: float = 0.2
    I1: float = 2.0 * 0.4**2 / 12.0  # link inertias about their centre of mass, kg m^2
    I2: float = 2.0 * 0.4**2 / 12.0
    gx: float = 0.0  # gravity vector in the arm's plane, m/s^2
    gy: float = -9.81
    b1: float = 0.0  # viscous joint damping, N m s/rad
    b2: float = 0.0

    @classmethod
    def uniform_rods(
        cls,
        lengths=(0.4, 0.4),
        masses=(2.0, 2.0),
        com_fractions=(0.5, 0.5),
        inertias=None,
        gravity=(0.0, -9.81),
        damping=(0.0, 0.0),
    ) -> "ArmParams":
        l1, l2 = lengths
        m1, m2 = masses
        if inertias is None:
            # a uniform rod about its centre; exact only for com_fraction 0.5, documented as such
            inertias = (m1 * l1 * l1 / 12.0, m2 * l2 * l2 / 12.0)
        return cls(
            l1=l1, l2=l2, m1=m1, m2=m2,
            lc1=com_fractions[0] * l1, lc2=com_fractions[1] * l2,
            I1=inertias[0], I2=inertias[1],
            gx=gravity[0], gy=gravity[1], b1=damping[0], b2=damping[1],
        )


def forward_kinematics(p: ArmParams, q1: float, q2: float) -> tuple[float, float]:
    """Tool-point position (x, y) in metres."""
    q12 = q1 + q2
    l1, l2 = p.l1, p.l2
    return (l1 * cos(q1) + l2 * cos(q12), l1 * sin(q1) + l2 * sin(q12))


def inverse_kinematics(p: ArmParams, x: float, y: float, elbow: int = 1) -> tuple[float, float]:
    """Joint angles reaching (x, y); elbow = +1 or -1 picks the sign of q2.

    Raises ValueError when (x, y) is outside the annular workspace.
    """
    r2 = x * x + y * y
    c2 = (r2 - p.l1 * p.l1 - p.l2 * p.l2) / (2.0 * p.l1 * p.l2)
    if not -1.0 <= c2 <= 1.0:
        raise ValueError(
            f"({x:.6g}, {y:.6g}) m is outside the workspace (reach {abs(p.l1 - p.l2):.3g}..{p.l1 + p.l2:.3g} m)"
        )
    q2 = math.copysign(math.acos(c2), elbow)
    q1 = math.atan2(y, x) - math.atan2(p.l2 * math.sin(q2), p.l1 + p.l2 * math.cos(q2))
    return q1, q2


def jacobian(p: ArmParams, q1: float, q2: float) -> tuple[float, float, float, float]:
    """Tool-point Jacobian d(x, y)/dq as (J11, J12, J21, J22)."""
    q12 = q1 + q2
    l1, l2 = p.l1, p.l2
    s12, c12 = sin(q12), cos(q12)
    return (-l1 * sin(q1) - l2 * s12, -l2 * s12, l1 * cos(q1) + l2 * c12, l2 * c12)


def jacobian_dot_qdot(p: ArmParams, q1: float, q2: float, qd1: float, qd2: float) -> tuple[float, float]:
    """Jdot * qdot: the velocity-product part of the tool acceleration."""
    w12 = qd1 + qd2
    a = qd1 * qd1
    b = w12 * w12
    q12 = q1 + q2
    l1, l2 = p.l1, p.l2
    return (-l1 * cos(q1) * a - l2 * cos(q12) * b, -l1 * sin(q1) * a - l2 * sin(q12) * b)


def mass_matrix(p: ArmParams, q2: float) -> tuple[float, float, float]:
    """M(q) as (M11, M12, M22); symmetric, depends on q2 only."""
    m2, l1, lc2 = p.m2, p.l1, p.lc2
    k = m2 * l1 * lc2 * cos(q2)
    m22 = m2 * lc2 * lc2 + p.I2
    m12 = m22 + k
    m11 = p.m1 * p.lc1 * p.lc1 + p.I1 + m2 * l1 * l1 + m22 + 2.0 * k
    return m11, m12, m22


def bias_forces(p: ArmParams, q1: float, q2: float, qd1: float, qd2: float) -> tuple[float, float]:
    """h(q, qdot): Coriolis, centrifugal, gravity and viscous joint damping torques (eq. 1)."""
    m2, l1, lc2, gx, gy = p.m2, p.l1, p.lc2, p.gx, p.gy
    hc = m2 * l1 * lc2 * sin(q2)
    # gravity torque = -dP/dq with P = -sum m_k g . p_ck; only the in-plane gravity vector matters
    q12 = q1 + q2
    g_link2 = m2 * lc2 * (gy * cos(q12) - gx * sin(q12))
    g1 = -(p.m1 * p.lc1 + m2 * l1) * (gy * cos(q1) - gx * sin(q1)) - g_link2
    g2 = -g_link2
    return (
        -hc * (2.0 * qd1 * qd2 + qd2 * qd2) + g1 + p.b1 * qd1,
        hc * qd1 * qd1 + g2 + p.b2 * qd2,
    )


def dynamics_terms(p: ArmParams, q1: float, q2: float, qd1: float, qd2: float):
    """What computed torque (eq. 9) needs of the arm at one state, in one call: (jacobian_dot_qdot,
    mass_matrix, bias_forces) = ((jdx, jdy), (M11, M12, M22), (h1, h2)). The same expressions as those three
    functions (same results to the bit), the sines and cosines taken once instead of in each."""
    m2, l1, l2, lc2, gx, gy = p.m2, p.l1, p.l2, p.lc2, p.gx, p.gy
    q12 = q1 + q2
    s1, c1, s12, c12, s2, c2 = sin(q1), cos(q1), sin(q12), cos(q12), sin(q2), cos(q2)
    w12 = qd1 + qd2
    a = qd1 * qd1
    b = w12 * w12
    k = m2 * l1 * lc2 * c2
    m22 = m2 * lc2 * lc2 + p.I2
    hc = m2 * l1 * lc2 * s2
    g_link2 = m2 * lc2 * (gy * c12 - gx * s12)
    g1 = -(p.m1 * p.lc1 + m2 * l1) * (gy * c1 - gx * s1) - g_link2
    g2 = -g_link2
    return (
        (-l1 * c1 * a - l2 * c12 * b, -l1 * s1 * a - l2 * s12 * b),
        (p.m1 * p.lc1 * p.lc1 + p.I1 + m2 * l1 * l1 + m22 + 2.0 * k, m22 + k, m22),
        (-hc * (2.0 * qd1 * qd2 + qd2 * qd2) + g1 + p.b1 * qd1, hc * qd1 * qd1 + g2 + p.b2 * qd2),
    )


def arm_constants(p: ArmParams) -> tuple:
    """The parts of dynamics_terms that depend on the parameters only, for arm_terms: (l1, l2, m2 l1 lc2,
    M22, the constant part of M11, -(m1 lc1 + m2 l1), m2 lc2, gx, gy, b1, b2). Each is the same expression,
    grouped as Python groups it there (left to right), so arm_terms gives the same results to the bit."""
    m22 = p.m2 * p.lc2 * p.lc2 + p.I2
    return (p.l1, p.l2, p.m2 * p.l1 * p.lc2, m22, p.m1 * p.lc1 * p.lc1 + p.I1 + p.m2 * p.l1 * p.l1 + m22,
            -(p.m1 * p.lc1 + p.m2 * p.l1), p.m2 * p.lc2, p.gx, p.gy, p.b1, p.b2)


def arm_terms(c: tuple, q1: float, q2: float, qd1: float, qd2: float) -> tuple:
    """Everything a control law needs of the arm at one state, in one call, from arm_constants(p):
    (x, y, J11, J12, J21, J22, xdot, ydot, jdx, jdy, M11, M12, M22, h1, h2): forward_kinematics, jacobian,
    J qdot, jacobian_dot_qdot, mass_matrix and bias_forces, each the same expression (the same results to
    the bit, tests/test_arm.py), the six sines and cosines taken once."""
    l1, l2, k0, m22, m11_0, g1_0, g2_0, gx, gy, b1, b2 = c
    q12 = q1 + q2
    s1, c1, s12, c12, s2, c2 = sin(q1), cos(q1), sin(q12), cos(q12), sin(q2), cos(q2)
    j11, j12, j21, j22 = -l1 * s1 - l2 * s12, -l2 * s12, l1 * c1 + l2 * c12, l2 * c12
    w12 = qd1 + qd2
    a = qd1 * qd1
    b = w12 * w12
    k = k0 * c2
    hc = k0 * s2
    g_link2 = g2_0 * (gy * c12 - gx * s12)
    g1 = g1_0 * (gy * c1 - gx * s1) - g_link2
    return (
        l1 * c1 + l2 * c12, l1 * s1 + l2 * s12, j11, j12, j21, j22, j11 * qd1 + j12 * qd2, j21 * qd1 + j22 * qd2,
        -l1 * c1 * a - l2 * c12 * b, -l1 * s1 * a - l2 * s12 * b,
        m11_0 + 2.0 * k, m22 + k, m22,
        -hc * (2.0 * qd1 * qd2 + qd2 * qd2) + g1 + b1 * qd1, hc * qd1 * qd1 - g_link2 + b2 * qd2,
    )


@dataclass(frozen=True, slots=True)
class SurfaceFrame:
    """Orientation of the workpiece surface: unit normal n (pointing into the material) and tangent t.

    The tangent is n rotated by +90 degrees; it is the direction in which the tool scans the part.
    """

    nx: float = 1.0
    ny: float = 0.0

    @property
    def tx(self) -> float:
        return -self.ny

    @property
    def ty(self) -> float:
        return self.nx


def surface_jacobian(p: ArmParams, frame: SurfaceFrame, q1: float, q2: float):
    """Eq. 2: the Jacobian expressed in the surface's (normal, tangential) directions.

    Returns (J1, J2): J1 = n^T J (normal row), J2 = t^T J (tangential row), each a 2-tuple.
    """
    j11, j12, j21, j22 = jacobian(p, q1, q2)
    n = (frame.nx * j11 + frame.ny * j21, frame.nx * j12 + frame.ny * j22)
    t = (frame.tx * j11 + frame.ty * j21, frame.tx * j12 + frame.ty * j22)
    return n, t


def normal_effective_mass(p: ArmParams, frame: SurfaceFrame, q1: float, q2: float) -> float:
    """1 / (J1 M^-1 J1^T): the arm's apparent mass along the surface normal, kg."""
    (a, b), _ = surface_jacobian(p, frame, q1, q2)
    m11, m12, m22 = mass_matrix(p, q2)
    det = m11 * m22 - m12 * m12
    # J1 M^-1 J1^T with the closed-form 2x2 inverse
    quad = (a * a * m22 - 2.0 * a * b * m12 + b * b * m11) / det
    return 1.0 / quad
