"""The drives' torque scale, identified online from the F/T reading (`control.torque_scale`).

A drive delivers s_i x the commanded torque (its torque constant's error: s_i = 1 + e_i, a few %). The
law's torques are divided by the estimate s^_i before they are sent, so the arm receives what the law
meant. At the cap that matters most: J^T F compensates the contact force there, and an error e_i on it is a
push e_i (J^T F)_i on the tool that the position loop alone holds, k_c / (m kp) (~25 on this arm) times
that in force.

The estimate: quasi-static, in steady contact, each joint's torque balance is

    s_i u_i = h_i(q, qdot) + (J^T F)_i + f_i                     (1)

with u_i the torque sent, h_i the controller's model of gravity, Coriolis and viscous damping, F the
(tared) F/T reading and f_i what (1) leaves: the joint's friction and the model's errors (a link mass a few
% off), both nearly constant while the contact force changes. So y_i = h_i + (J^T F)_i regressed on u_i,
with an intercept, has the slope s_i: an exponentially weighted least-squares fit over `time_constant_s`
of both signals low-passed alike at `lowpass_hz` (the spindle's ripple and the arm's ~100 Hz mode out, the
torques' few ms of transport left immaterial):

    s^_fit = cov(u, y) / var(u)

Only where the fit has something to fit: the window's standard deviation of u at least
`min_excitation_Nm` (a change of the contact force; a flat at a steady force says nothing about the slope),
only in contact (the measured normal force above `contact_N`) and only while the tool moves slowly (the
joints' speeds below `max_speed_radps`: the acceleration torques are not in (1)). Elsewhere the estimate is
frozen. It moves towards the fit at most `rate_per_s` and stays within 1 +- `max_error_pct`.

A joint that sticks (static friction) takes whatever imbalance (1) has up to its breakaway: there the fit's
slope is the law's own (the torque sent follows J^T F divided by the estimate), so the estimate stays where
it is rather than going wrong; while the joint slides the slope is the drive's. Iterated, the estimate
converges to the drive's scale either way, faster the more the joints slide.

`initial_scale` is where the estimate starts: 1 (nothing known) or a scale identified before (a
commissioning measurement, an earlier part's estimate).
"""

from __future__ import annotations

import math


class TorqueScaleEstimate:
    """Per joint: the drive's torque scale s^ (delivered / commanded) and the division of the command by it."""

    def __init__(self, *, period_s: float, initial_scale: tuple[float, float] = (1.0, 1.0), adapt: bool = True,
                 time_constant_s: float = 1.0, lowpass_hz: float = 5.0, min_excitation_Nm: float = 0.5,
                 contact_N: float = 5.0, min_speed_radps: float = 0.002, max_speed_radps: float = 0.2,
                 rate_per_s: float = 0.05, max_error_pct: float = 10.0, force_compensation_fraction: float = 1.0):
        self.period = period_s
        self.force_compensation_fraction = force_compensation_fraction
        self.scale = [float(initial_scale[0]), float(initial_scale[1])]
        self.adapt = adapt
        self.alpha_lp = 1.0 - math.exp(-2.0 * math.pi * lowpass_hz * period_s)
        self.alpha_w = 1.0 - math.exp(-period_s / time_constant_s)
        self.min_var = min_excitation_Nm * min_excitation_Nm
        self.contact_N = contact_N
        self.max_speed = max_speed_radps
        self.max_step = rate_per_s * period_s
        self.lo, self.hi = 1.0 - max_error_pct / 100.0, 1.0 + max_error_pct / 100.0
        # the low-passed signals (two first-order stages each), per joint: u, y
        self._u = [[None, None], [None, None]]
        self._y = [[None, None], [None, None]]
        # the window's weighted moments, per joint: E[u], E[y], E[uu], E[uy]
        self._m = [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]]
        self._w = [0.0, 0.0]  # per joint: the window's total weight (0 .. 1): how full it is
        self._sign = [0, 0]  # per joint: the way it slides in the window (0: none yet)
        self.min_speed = min_speed_radps
        self._u_prev = (0.0, 0.0)  # the torque sent last cycle (what the plant applies now)
        self.fit = [None, None]  # the last fit's slope per joint (None: not enough excitation)
        self.updates = [0, 0]  # per joint: cycles on which the estimate was free to move

    def _lowpass(self, state: list, x: float) -> float:
        a = self.alpha_lp
        if state[0] is None:
            state[0] = state[1] = x
        state[0] += a * (x - state[0])
        state[1] += a * (state[0] - state[1])
        return state[1]

    def reset_window(self, i: int | None = None) -> None:
        """Joint i's fit starts again (both: None), e.g. out of contact or when the joint turns: the intercept
        (the joint's friction) differs there."""
        for j in ((0, 1) if i is None else (i,)):
            self._u[j] = [None, None]
            self._y[j] = [None, None]
            self._m[j] = [0.0, 0.0, 0.0, 0.0]
            self._w[j] = 0.0
            self._sign[j] = 0

    def update(self, Fn: float, qd1: float, qd2: float, y1: float, y2: float) -> None:
        """One cycle's measurement: the normal force, the joints' speeds and y = h + J^T F per joint (Nm)."""
        if not self.adapt:
            return
        if Fn <= self.contact_N:
            self.reset_window()
            return
        aw = self.alpha_w
        for i, (u, y, qd) in enumerate(((self._u_prev[0], y1, qd1), (self._u_prev[1], y2, qd2))):
            ul = self._lowpass(self._u[i], u)
            yl = self._lowpass(self._y[i], y)
            # the balance holds with a known friction only while the joint slides one way, slowly
            if abs(qd) < self.min_speed or abs(qd) > self.max_speed:
                self.fit[i] = None
                continue
            sign = 1 if qd > 0.0 else -1
            if sign != self._sign[i]:
                if self._sign[i] != 0:
                    self.reset_window(i)
                    ul = self._lowpass(self._u[i], u)
                    yl = self._lowpass(self._y[i], y)
                self._sign[i] = sign
            self._w[i] += aw * (1.0 - self._w[i])
            m = self._m[i]
            m[0] += aw * (ul - m[0])
            m[1] += aw * (yl - m[1])
            m[2] += aw * (ul * ul - m[2])
            m[3] += aw * (ul * yl - m[3])
            w = self._w[i]
            eu, ey = m[0] / w, m[1] / w
            var_u = m[2] / w - eu * eu
            cov = m[3] / w - eu * ey
            if var_u < self.min_var:
                self.fit[i] = None
                continue
            fit = cov / var_u
            self.fit[i] = fit
            target = min(max(fit, self.lo), self.hi)
            sc = self.scale[i]
            self.scale[i] = sc + min(max(target - sc, -self.max_step), self.max_step)
            self.updates[i] += 1

    def command(self, tau1: float, tau2: float) -> tuple[float, float]:
        """The torques to send for the law's (tau1, tau2): divided by the estimated scale."""
        u = (tau1 / self.scale[0], tau2 / self.scale[1])
        self._u_prev = u
        return u

    def summary(self) -> dict:
        return {"scale": [round(self.scale[0], 5), round(self.scale[1], 5)], "updates": list(self.updates)}
