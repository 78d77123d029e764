"""Adaptive feedforward cancellation of the spindle's periodic force (control.force_limit.spindle_cancel).

The plant's contact force is the contact model's times 1 + a1 sin(w t) + a2 sin(2 w t), w the wheel's revolution
frequency, which the cell knows (it commands the spindle). Feedback cannot reject it at 1 kHz with ms of delay, but
at a known frequency it can be cancelled: the law adds a normal force command

    u(t) = F_mean x sum_h Re(U_h e^{j h w t})

(U_h the command's complex amplitude per harmonic, relative to the measured force's 10 Hz mean F_mean), and learns
U_h by LMS from the measured force's relative excursion e(t) = (Fn - F_mean) / F_mean:

    dU_h/dt = -gain x 2 e(t) e^{-j h w t} / G_h,    G_h = path_gain_h e^{-j path_phase_h}

G_h is the path's transfer at h w from the commanded normal force to the measured one (the drives, the arm and its
gears, the contact, the sensor's filter and age, the command delay): identified (tools/spindle_path.py). Averaged
over a period, E_h = D_h + G U_h (D_h the spindle's component as measured) and dU_h/dt = -gain (G / G_h)(U_h + D_h /
G): U_h goes to -D_h / G at the rate gain x Re(G / G_h), and the cancellation converges whenever the identified phase
is within 90 deg of the true one (its rate then cos of the error times gain).
"""

from __future__ import annotations

import cmath
import math


class SpindleCancel:
    """The feedforward's state and its LMS update; `command` once per control cycle."""

    def __init__(self, frequency_hz: float, period_s: float, harmonics: int, gain_per_s: float,
                 path_gain: tuple[float, ...], path_phase_deg: tuple[float, ...], max_fraction: float,
                 contact_N: float, mean_hz: float = 10.0, excursion_max: float = math.inf):
        self.w = 2.0 * math.pi * frequency_hz
        self.harmonics = harmonics
        self.gain = gain_per_s
        # 1 / G_h per harmonic: the update's direction and scale
        self.inv_path = [1.0 / (path_gain[h] * cmath.exp(-1j * math.radians(path_phase_deg[h])))
                         for h in range(harmonics)]
        self.max_fraction = max_fraction
        # a reading further than this from its mean (relative) is a transient (a feature's edge, the touch-down), not
        # the spindle's ripple: not learnt from
        self.excursion_max = excursion_max
        self.contact_N = contact_N
        self.alpha_mean = 1.0 - math.exp(-2.0 * math.pi * mean_hz * period_s)
        self.U = [0j] * harmonics  # the command's complex amplitude per harmonic, relative to the mean force
        self.F_mean: float | None = None
        self.adapt = True  # False: U held (an identification's probe)
        self.u_N = 0.0  # the command this cycle, N along n

    def command(self, t: float, Fn: float, dt: float, weight: float = 1.0) -> float:
        """The normal force command at time t, N, from the measured normal force Fn (N), times weight (0..1);
        U_h learnt in contact (Fn over contact_N) while weight is at least one half and the reading within
        excursion_max of its mean, held otherwise; no command without contact."""
        if Fn <= self.contact_N:
            self.F_mean = None
            self.u_N = 0.0
            return 0.0
        if self.F_mean is None:
            self.F_mean = Fn
        self.F_mean += self.alpha_mean * (Fn - self.F_mean)
        e = (Fn - self.F_mean) / self.F_mean
        learn = self.adapt and weight >= 0.5 and abs(e) <= self.excursion_max
        u = 0.0
        for h in range(self.harmonics):
            rot = cmath.exp(1j * (h + 1) * self.w * t)
            if learn:
                U = self.U[h] - self.gain * dt * 2.0 * e * rot.conjugate() * self.inv_path[h]
                if abs(U) > self.max_fraction:
                    U *= self.max_fraction / abs(U)
                self.U[h] = U
            u += (self.U[h] * rot).real
        self.u_N = weight * self.F_mean * u
        return self.u_N
