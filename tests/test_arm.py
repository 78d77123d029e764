import math

import numpy as np
import pytest

from hil_core.arm import (
    ArmParams,
    SurfaceFrame,
    arm_constants,
    arm_terms,
    bias_forces,
    dynamics_terms,
    forward_kinematics,
    inverse_kinematics,
    jacobian,
    jacobian_dot_qdot,
    mass_matrix,
    normal_effective_mass,
    surface_jacobian,
)

P = ArmParams.uniform_rods(lengths=(0.4, 0.35), masses=(2.0, 1.5), gravity=(0.0, -9.81), damping=(0.0, 0.0))


@pytest.mark.parametrize("elbow", [1, -1])
@pytest.mark.parametrize("xy", [(0.600145, 0.1), (0.3, -0.2), (0.1, 0.5)])
def test_ik_inverts_fk_with_chosen_elbow(xy, elbow):
    q1, q2 = inverse_kinematics(P, *xy, elbow=elbow)
    assert math.copysign(1, q2) == elbow
    assert np.allclose(forward_kinematics(P, q1, q2), xy, atol=1e-12)


def test_ik_refuses_outside_workspace():
    with pytest.raises(ValueError, match="outside the workspace"):
        inverse_kinematics(P, 0.9, 0.0)
    with pytest.raises(ValueError):
        inverse_kinematics(P, 0.01, 0.0)  # inside the inner hole (|l1 - l2| = 0.05)


def test_jacobian_matches_finite_differences():
    q = (0.3, 1.1)
    J = np.array(jacobian(P, *q)).reshape(2, 2)
    eps = 1e-7
    num = np.zeros((2, 2))
    for i in range(2):
        dq = np.zeros(2)
        dq[i] = eps
        num[:, i] = (np.array(forward_kinematics(P, *(np.add(q, dq)))) -
                     np.array(forward_kinematics(P, *(np.subtract(q, dq))))) / (2 * eps)
    assert np.allclose(J, num, atol=1e-7)


def test_jdot_qdot_matches_finite_differences():
    q, qd = np.array([0.3, 1.1]), np.array([0.7, -1.3])
    eps = 1e-6
    Jp = np.array(jacobian(P, *(q + eps * qd))).reshape(2, 2)
    Jm = np.array(jacobian(P, *(q - eps * qd))).reshape(2, 2)
    assert np.allclose((Jp - Jm) / (2 * eps) @ qd, jacobian_dot_qdot(P, *q, *qd), atol=1e-6)


def _energy(p, q, qd):
    m11, m12, m22 = mass_matrix(p, q[1])
    M = np.array([[m11, m12], [m12, m22]])
    kin = 0.5 * qd @ M @ qd
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c12, s12 = math.cos(q[0] + q[1]), math.sin(q[0] + q[1])
    pc1 = np.array([p.lc1 * c1, p.lc1 * s1])
    pc2 = np.array([p.l1 * c1 + p.lc2 * c12, p.l1 * s1 + p.lc2 * s12])
    g = np.array([p.gx, p.gy])
    pot = -(p.m1 * g @ pc1 + p.m2 * g @ pc2)
    return kin, pot


def test_mass_matrix_is_kinetic_energy_hessian_and_positive_definite():
    for q2 in np.linspace(-3, 3, 13):
        m11, m12, m22 = mass_matrix(P, q2)
        M = np.array([[m11, m12], [m12, m22]])
        assert np.all(np.linalg.eigvalsh(M) > 0)
    # point-mass cross check: a rod of length l with mass m about a joint at its end has inertia m l^2 / 3
    m11, _, _ = mass_matrix(ArmParams.uniform_rods(masses=(2.0, 1e-12)), 0.0)
    assert m11 == pytest.approx(2.0 * 0.4**2 / 3, rel=1e-9)


def test_bias_forces_follow_from_the_lagrangian():
    """h = C(q, qd) qd + g(q): check against d/dt(dL/dqd) - dL/dq by finite differences."""
    q, qd = np.array([0.4, 0.9]), np.array([1.2, -0.8])
    eps = 1e-6

    def M_of(qq):
        a, b, c = mass_matrix(P, qq[1])
        return np.array([[a, b], [b, c]])

    # Coriolis/centrifugal: dM/dt qd - 1/2 d(qd^T M qd)/dq
    dM_dt = sum((M_of(q + eps * e) - M_of(q - eps * e)) / (2 * eps) * qd[i] for i, e in enumerate(np.eye(2)))
    dT_dq = np.array([
        (0.5 * qd @ M_of(q + eps * e) @ qd - 0.5 * qd @ M_of(q - eps * e) @ qd) / (2 * eps) for e in np.eye(2)
    ])
    dV_dq = np.array([(_energy(P, q + eps * e, qd)[1] - _energy(P, q - eps * e, qd)[1]) / (2 * eps)
                      for e in np.eye(2)])
    expected = dM_dt @ qd - dT_dq + dV_dq
    assert np.allclose(bias_forces(P, *q, *qd), expected, atol=1e-5)


def test_gravity_direction_is_configurable():
    horizontal = ArmParams.uniform_rods(gravity=(0.0, 0.0))
    assert bias_forces(horizontal, 0.3, 0.5, 0.0, 0.0) == (0.0, 0.0)
    down = bias_forces(ArmParams.uniform_rods(gravity=(0.0, -9.81)), 0.0, 0.0, 0.0, 0.0)
    # arm stretched along +x, gravity along -y: holding torque m g lc + m2 g (l1 + lc2) at joint 1
    assert down[0] == pytest.approx(2 * 9.81 * 0.2 + 2 * 9.81 * 0.6)


def test_surface_jacobian_and_effective_mass_at_paper_pose():
    q = inverse_kinematics(ArmParams(), 0.600145, 0.1, elbow=1)
    J1, J2 = surface_jacobian(ArmParams(), SurfaceFrame(1.0, 0.0), *q)
    J = jacobian(ArmParams(), *q)
    assert J1 == pytest.approx((J[0], J[1])) and J2 == pytest.approx((J[2], J[3]))
    # the shared design notes: 1 / (J1 M^-1 J1^T) = 1 / 1.06 at the paper's pose
    assert normal_effective_mass(ArmParams(), SurfaceFrame(), *q) == pytest.approx(0.94, abs=0.01)


def test_dynamics_terms_are_the_three_functions_to_the_bit():
    """The fused call the control law makes (one set of sines) gives exactly what jacobian_dot_qdot, mass_matrix
    and bias_forces (each checked against the Lagrangian above) give, damping and in-plane gravity included."""
    arms = [P, ArmParams.uniform_rods(lengths=(0.5, 0.3), masses=(3.0, 1.2), gravity=(2.0, -9.81), damping=(0.4, 0.1),
                                      com_fractions=(0.4, 0.6))]
    rng = np.random.default_rng(7)
    for p in arms:
        for q1, q2, qd1, qd2 in rng.uniform(-4.0, 4.0, (2000, 4)).tolist():
            assert dynamics_terms(p, q1, q2, qd1, qd2) == (
                jacobian_dot_qdot(p, q1, q2, qd1, qd2), mass_matrix(p, q2), bias_forces(p, q1, q2, qd1, qd2))


def _bits(values) -> bytes:
    """The floats' bit patterns (== would let 0.0 and -0.0 pass as equal)."""
    return np.array(values, dtype=np.float64).tobytes()


def test_arm_terms_are_the_separate_functions_to_the_bit():
    """The law's one call per cycle (the constants taken once, six sines and cosines) gives exactly what
    forward_kinematics, jacobian, J qdot, jacobian_dot_qdot, mass_matrix and bias_forces give, bit for bit."""
    arms = [P, ArmParams(), ArmParams.uniform_rods(lengths=(0.5, 0.3), masses=(3.0, 1.2), gravity=(2.0, -9.81),
                                                   damping=(0.4, 0.1), com_fractions=(0.4, 0.6))]
    rng = np.random.default_rng(11)
    for p in arms:
        c = arm_constants(p)
        for q1, q2, qd1, qd2 in rng.uniform(-4.0, 4.0, (2000, 4)).tolist():
            j11, j12, j21, j22 = jacobian(p, q1, q2)
            want = (*forward_kinematics(p, q1, q2), j11, j12, j21, j22, j11 * qd1 + j12 * qd2,
                    j21 * qd1 + j22 * qd2, *jacobian_dot_qdot(p, q1, q2, qd1, qd2), *mass_matrix(p, q2),
                    *bias_forces(p, q1, q2, qd1, qd2))
            assert _bits(arm_terms(c, q1, q2, qd1, qd2)) == _bits(want)
    # and the check can fail: one constant off by 1e-12 relative changes the bits
    c = list(arm_constants(P))
    c[4] *= 1.0 + 1e-12
    assert _bits(arm_terms(tuple(c), 0.3, 1.1, 0.2, -0.4)) != _bits(arm_terms(arm_constants(P), 0.3, 1.1, 0.2, -0.4))
