"""The plant's own hold (the drive's safe reaction and the substitute for missing commands)."""

from __future__ import annotations

import math

from hil_core.arm import bias_forces, forward_kinematics, inverse_kinematics, jacobian, mass_matrix
from hil_core.profiles import raised_cosine
from plant_emulator.plant import PlantData, PlantModel


class JointHold:
    """The plant's own hold: damped joint PD + gravity compensation from the plant's model.

    The target pose starts where the arm is and, for the safe reaction, backs the tool off along -n by
    retract_m over duration_s (raised cosine, zero velocity at both ends); the contact force is then not
    compensated, so the tool yields out of the material. As the one-cycle substitute's successor (no
    retract) it also feeds forward the measured contact force, capped at its magnitude when the hold
    began (`force_cap_N`): the arm neither jumps back from the surface nor presses harder than it did,
    and pushes into nothing once the contact is gone.
    """

    def __init__(self, model: PlantModel, data: PlantData, retract_m: float, duration_s: float,
                 force_cap_N: float | None = None, bandwidth_hz: float = 10.0):
        # the drive's own controller: the encoders' reading and the arm as configured (not the true one)
        p = self.arm = model.design_arm
        self.model = model
        q1, q2, _, _ = data.encoders(model)
        self.q_target = (q1, q2)
        self.x0, self.y0 = forward_kinematics(p, q1, q2)
        self.elbow = 1 if q2 >= 0.0 else -1
        self.t0 = data.t
        self.retract_m, self.duration_s = retract_m, duration_s
        self.force_cap_N = force_cap_N
        self.nx, self.ny = model.frame.nx, model.frame.ny
        m11, _, m22 = mass_matrix(p, q2)
        w = 2.0 * math.pi * bandwidth_hz
        self.kp = (m11 * w * w, m22 * w * w)
        self.kd = (2.0 * m11 * w, 2.0 * m22 * w)  # critically damped per joint

    def torque(self, data: PlantData) -> tuple[float, float]:
        if self.retract_m > 0.0:
            r = raised_cosine(data.t, self.t0, self.retract_m, self.duration_s)[0]
            try:
                self.q_target = inverse_kinematics(self.arm, self.x0 - self.nx * r, self.y0 - self.ny * r,
                                                   self.elbow)
            except ValueError:
                pass  # unreachable retract point: keep the last reachable target
        q1, q2, qd1, qd2 = data.encoders(self.model)
        g1, g2 = bias_forces(self.arm, q1, q2, 0.0, 0.0)
        tau1 = self.kp[0] * (self.q_target[0] - q1) - self.kd[0] * qd1 + g1
        tau2 = self.kp[1] * (self.q_target[1] - q2) - self.kd[1] * qd2 + g2
        if self.force_cap_N is not None:
            fx, fy = data.meas_x, data.meas_y  # the wrist sensor's last report
            f = math.hypot(fx, fy)
            if f > self.force_cap_N > 0.0:
                fx, fy = fx * self.force_cap_N / f, fy * self.force_cap_N / f
            elif self.force_cap_N <= 0.0:
                fx = fy = 0.0
            j11, j12, j21, j22 = jacobian(self.arm, q1, q2)
            tau1 += j11 * fx + j21 * fy
            tau2 += j12 * fx + j22 * fy
        return tau1, tau2
