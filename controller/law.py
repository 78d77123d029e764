"""Control laws, chosen by name from config (`control.law`), all with libfranka's callback shape
`law(state, dt) -> ControlOutput`: a pure function of the state and the law's own small memory.
No I/O, no clock. `make_law(cfg)` builds the configured one. Each law registers in hil_core.laws.LAWS at
the end of this file (its section, its factory, its hooks); a law in another package does the same
through an entry point (examples/custom_law/), usually on PathLaw or ShiftedReferenceLaw below.

`paper`: the paper's adaptive hybrid position/force law (eqs. 8-11 with the switching rule of eq. 16).

    tau     = tau_p + tau_bar + tau_hat
    tau_p   = M(q) J^-1 (Xdd_d + kv (Xd_d - Xd) + kp (X_d - X) - Jdot qdot) + h(q, qdot)     eq. 9
    tau_bar = J^T F                       open-loop compensation of the measured contact force  eq. 10
    tau_hat = -kn J1^T (Fn - Fnd)         normal-force feedback                                 eq. 11
    kn      = 0 if Fn <= F_nmax, else kn_on                                                     eq. 16

Two options the paper does not have, off by default: a hysteresis band on the switch and a rate limit
on tau_hat (both help at real control rates, see `grind analyze`).

`admittance`: the industrial baseline (ABB Force Control, UR force mode style). eq. 9 and 10 track a
reference that a PI force loop shifts back along -n while Fn is above F_nmax (anti-windup: the shift
stays within [0, max_shift]); below the cap, with the shift back at zero, it is the plain path.

`force_limit`: holds Fn <= F_nmax by construction, no switched gain. From the measured force and the
controller's contact model the depth of cut is known, so the tool position minus that depth is where
the uncut surface is. The normal reference is the smooth minimum of the desired path and "surface +
depth at F_nmax", the surface predicted across the known command delay when it advances. While the
path is in charge, J^T F is predicted across the delay too (a stale J^T F pushes the tool into the part
when the force falls away: the gouge after a lump); while the limit is in charge it is the measured one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Literal, Protocol

import numpy as np
from pydantic import Field

from controller import law_kernel
from controller.calibration import ForceTare, NominalForceRegistration
from controller.law_kernel import task_torque
from controller.spindle_cancel import SpindleCancel
from controller.torque_scale import TorqueScaleEstimate
from controller.touch_off import TouchOff
from hil_core.arm import (
    ArmParams,
    SurfaceFrame,
    arm_constants,
    arm_terms,
    bias_forces,
    forward_kinematics,
    jacobian,
    mass_matrix,
)
from hil_core.contact import ContactParams
from hil_core.laws import LAWS
from hil_core.profiles import raised_cosine
from protocol.registry import Section

if TYPE_CHECKING:  # the config (and through it the transports) is not needed to run a law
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
    kn: float  # paper: gain in force this cycle (0 or kn_on); other laws: how much the force side is in charge (0..1)
    Fn: float  # measured normal force, N
    x: float  # tool position from the nominal model, m
    y: float
    x_d: float  # desired tool position, m
    y_d: float
    error_normal_m: float  # n . (X_d - X): > 0 when the tool stands back from the desired path
    retracting: bool
    shift_normal_m: float = 0.0  # n . (X_ref - X_d): how far the force side moved the reference (< 0: back)


class ControlLaw(Protocol):
    """What the controller (controller.cycle, the offline simulator) asks of a law."""

    F_nmax: float  # N, the force cap the telemetry and the records show

    def __call__(self, s: RobotState, dt: float) -> ControlOutput:
        """One control period: the torques for the state `s` (dt = the control period, s)."""

    def begin_retract(self, t: float, distance_m: float, duration_s: float) -> None:
        """Safe stop: back off along -n by distance_m over duration_s from time t; force feedback off."""

    @property
    def retracting(self) -> bool: ...

    def calibration_summary(self) -> dict:
        """metrics.json's calibration section (the tare, the registration); {} when there is none."""


TOUCH_OFF_FAULT_RETRACT_M = 0.005  # a touch-off that found nothing backs the tool off this far and stops


class PathLaw:
    """What every law shares: the desired path (eq. 17, from the timeline) and the safe-stop retract."""

    def __init__(self, arm: ArmParams, frame: SurfaceFrame, timeline: Timeline, *, kp: float, kv: float,
                 F_nmax: float, F_nd: float):
        self.arm = arm  # (its constants for arm_terms with it: the property below)
        self.frame = frame
        self.timeline = timeline
        self.kp, self.kv = kp, kv
        self.F_nmax, self.F_nd = F_nmax, F_nd
        self._retract = None  # (t_start, distance_m, duration_s)
        self._retract_origin = None  # desired point where the stop began
        # what the cell does about its sensor and its calibration (controller.calibration); None: nothing
        self.tare: ForceTare | None = None
        self.registration: NominalForceRegistration | None = None
        self.touch_off: TouchOff | None = None  # a touch-off before the first pass (control.touch_off)
        self._offset_m = 0.0  # the registration's offset of the path along n, m, and its rate
        self._offset_rate = 0.0

    @property
    def arm(self) -> ArmParams:
        """The controller's (nominal) arm model."""
        return self._arm

    @arm.setter
    def arm(self, p: ArmParams) -> None:
        self._arm = p
        self._arm_c = arm_constants(p)
        self._arm_ca = np.array(self._arm_c, dtype=np.float64)  # the same, for a compiled call

    def _arm_terms(self, s: RobotState) -> tuple:
        """The arm's terms at the state s (hil_core.arm.arm_terms): (x, y, J11, J12, J21, J22, xdot, ydot, Jdot
        qdot, M(q), h(q, qdot)) from the nominal model, what _tool and eq. 9 need, in one call."""
        return arm_terms(self._arm_c, s.q1, s.q2, s.qd1, s.qd2)

    def _path_in_charge(self) -> bool:
        """Whether the path (not the force side) was in charge last cycle."""
        return True

    def _sense(self, s: RobotState, dt: float) -> RobotState:
        """The state with the tared force reading; the registration's path offset for this cycle."""
        if self.tare is not None and self.tare.enabled:  # (a tare that is off returns the reading as it is)
            fx, fy = self.tare.apply(s.t, s.Fx, s.Fy)
            s = RobotState(s.t, s.q1, s.q2, s.qd1, s.qd2, fx, fy)
        if self.registration is not None and self._retract is None:
            n = self.frame
            Fn = s.Fx * n.nx + s.Fy * n.ny
            x, y = forward_kinematics(self.arm, s.q1, s.q2)
            xd, yd, _, _ = self.timeline.desired(s.t)
            lag = (xd - x) * n.nx + (yd - y) * n.ny + self._offset_m
            if self.touch_off is not None and not self.touch_off.done:
                self._touch_off(s.t, dt, Fn, lag)
                return s
            was_registered = self.registration.registered
            self._offset_m, self._offset_rate = self.registration.update(s.t, dt, Fn, self._path_in_charge(), lag)
            if self.registration.registered and not was_registered:
                self._hand_over()
        return s

    def _touch_off(self, t: float, dt: float, Fn: float, lag: float) -> None:
        """The touch-off before the first pass (controller.touch_off) sets the offset; at its end the
        registration takes over; nothing found: a safe stop."""
        to = self.touch_off
        if to.hand_over_due(t):
            to.hand_over(self.registration)
            self._touch_off_over()
            self._hand_over()
            self._offset_m, self._offset_rate = self.registration.update(t, dt, Fn, self._path_in_charge(), lag)
            return
        self._offset_m, self._offset_rate = to.update(t, dt, Fn, self._path_in_charge(), lag)
        if to.fault is not None:
            self.begin_retract(t, TOUCH_OFF_FAULT_RETRACT_M, 0.2)

    def _hand_over(self) -> None:
        """The touch-off has just ended (the part registered): what the law does at the hand-over."""

    def _touch_off_over(self) -> None:
        """The touch-off before the first pass has handed over: what the law learnt from its forces is forgotten."""

    def calibration_summary(self) -> dict:
        """For metrics.json: the tares taken and the registration's outcome (empty when neither is on)."""
        out = {}
        if self.tare is not None and self.tare.enabled:
            out["tare"] = self.tare.history
        if self.registration is not None:
            out["registration"] = self.registration.summary()
        if self.touch_off is not None:
            out["touch_off"] = self.touch_off.summary()
        ts = getattr(self, "torque_scale", None)
        if ts is not None:
            out["torque_scale"] = ts.summary()
        return out

    def begin_retract(self, t: float, distance_m: float, duration_s: float) -> None:
        """Safe stop: move the desired point back along -n (smoothly), force feedback off."""
        if self._retract is None:
            self._retract = (t, distance_m, duration_s)

    @property
    def retracting(self) -> bool:
        return self._retract is not None

    def _tool(self, s: RobotState):
        """The tool point from the nominal model: (x, y, J, xdot, ydot)."""
        p = self.arm
        x, y = forward_kinematics(p, s.q1, s.q2)
        jac = jacobian(p, s.q1, s.q2)
        j11, j12, j21, j22 = jac
        return x, y, jac, j11 * s.qd1 + j12 * s.qd2, j21 * s.qd1 + j22 * s.qd2

    def _desired(self, t: float):
        xd, yd, vxd, vyd = self.timeline.desired(t)
        axd = ayd = 0.0
        if self._offset_m != 0.0 or self._offset_rate != 0.0:
            n = self.frame
            xd, yd = xd + n.nx * self._offset_m, yd + n.ny * self._offset_m
            vxd, vyd = vxd + n.nx * self._offset_rate, vyd + n.ny * self._offset_rate
        if self._retract is not None:
            t0, dist, dur = self._retract
            if self._retract_origin is None:
                self._retract_origin = (xd, yd)
            xd, yd = self._retract_origin  # freeze the path where the stop began
            r, rv, ra = raised_cosine(t, t0, dist, dur)  # zero velocity at both ends
            n = self.frame
            xd, yd = xd - n.nx * r, yd - n.ny * r
            vxd, vyd = -n.nx * rv, -n.ny * rv
            axd, ayd = -n.nx * ra, -n.ny * ra
        return xd, yd, vxd, vyd, axd, ayd


class HybridForceLaw(PathLaw):
    """`paper`: eqs. 8-11 with the switch of eq. 16, exactly as the paper writes them."""

    name = "paper"

    def __init__(
        self, arm: ArmParams, frame: SurfaceFrame, timeline: Timeline, *, kp: float, kv: float, kn: float,
        F_nmax: float, F_nd: float, hysteresis_N: float = 0.0, tau_hat_rate_limit: float | None = None,
        kernel: Literal["python", "compiled"] = "python",
    ):
        super().__init__(arm, frame, timeline, kp=kp, kv=kv, F_nmax=F_nmax, F_nd=F_nd)
        self.kn_on = kn
        self.hysteresis_N = hysteresis_N
        self.tau_hat_rate_limit = tau_hat_rate_limit
        self.active = False
        self._tau_hat = (0.0, 0.0)
        # eqs. 9-11's arithmetic at the state (controller.law_kernel.paper_torques): the Python reference, or
        # the same compiled (control.kernel); kernel_name is the one that runs, kernel_note why not the other
        self._torques, self.kernel_name, self.kernel_note = law_kernel.select(kernel)

    @classmethod
    def from_config(cls, cfg: Config) -> "HybridForceLaw":
        """The paper's law from a config, whatever `control.law` says (see make_law for the configured one)."""
        from hil_core.scenario import Timeline

        c = cfg.control
        return cls(
            cfg.nominal_arm().params(), cfg.workpiece.surface.frame(), Timeline.from_config(cfg),
            kp=c.kp, kv=c.kv, kn=c.kn, F_nmax=c.F_nmax_N, F_nd=cfg.F_nd_N, hysteresis_N=c.hysteresis_N,
            tau_hat_rate_limit=c.tau_hat_rate_limit_Nm_per_s, kernel=c.kernel,
        )

    def _path_in_charge(self) -> bool:
        return not self.active

    def __call__(self, s: RobotState, dt: float) -> ControlOutput:
        s = self._sense(s, dt)
        xr, yr, vxr, vyr, axr, ayr = self._desired(s.t)
        fx, fy = s.Fx, s.Fy
        frame = self.frame
        nx, ny = frame.nx, frame.ny
        Fn = fx * nx + fy * ny

        # eq. 16 switch (with optional hysteresis)
        retracting = self._retract is not None
        if retracting:
            self.active = False
        elif self.active:
            self.active = Fn > self.F_nmax - self.hysteresis_N
        else:
            self.active = Fn > self.F_nmax
        kn = self.kn_on if self.active else 0.0
        g = -kn * (Fn - self.F_nd)

        # eq. 9 (computed torque in task space), eq. 10 (J^T F), eq. 11 (J1^T g along the normal row J1 = n^T J)
        # and the tool point, from the nominal arm at this state
        tau_p1, tau_p2, tau_bar1, tau_bar2, tau_hat1, tau_hat2, x, y = self._torques(
            self._arm_ca if self.kernel_name == "compiled" else self._arm_c, s.q1, s.q2, s.qd1, s.qd2, fx, fy,
            xr, yr, vxr, vyr, axr, ayr, self.kp, self.kv, nx, ny, g)
        xd, yd = xr, yr
        if self.tau_hat_rate_limit is not None:
            lim = self.tau_hat_rate_limit * dt
            prev = self._tau_hat
            tau_hat1 = min(max(tau_hat1, prev[0] - lim), prev[0] + lim)
            tau_hat2 = min(max(tau_hat2, prev[1] - lim), prev[1] + lim)
        self._tau_hat = tau_hat = (tau_hat1, tau_hat2)

        # positional (the fields' order: tau1, tau2, tau_p, tau_bar, tau_hat, kn, Fn, x, y, x_d, y_d,
        # error_normal_m, retracting): a dataclass built from keywords costs 0.6 us more per cycle
        return ControlOutput(
            tau_p1 + tau_bar1 + tau_hat1, tau_p2 + tau_bar2 + tau_hat2, (tau_p1, tau_p2), (tau_bar1, tau_bar2),
            tau_hat, kn, Fn, x, y, xd, yd, (xd - x) * nx + (yd - y) * ny, retracting,
        )


class ShiftedReferenceLaw(PathLaw):
    """eqs. 9 and 10 tracking the desired path shifted along the normal by what `_shift` decides."""

    def _shift(self, s: RobotState, dt: float, z: float, vz: float, zd: float, vzd: float, Fn: float):
        """(shift of the normal reference [m], its velocity, its acceleration, engagement 0..1, Fn for J^T F)."""
        raise NotImplementedError

    _engaged = 0.0  # how much the force side was in charge last cycle (0..1)
    # the spindle's periodic force cancelled by an adaptive feedforward along n (control.force_limit.spindle_cancel,
    # controller/spindle_cancel.py); None: off
    spindle_cancel: SpindleCancel | None = None
    spindle_cancel_at_cap_only = False  # the command times the limit's engagement, learnt only at the cap
    # the drives' torque scale, estimated and divided out of the command (control.torque_scale); None: off
    torque_scale: TorqueScaleEstimate | None = None
    # integral action of the position loop (control.position_integral_rad_s): what an industrial servo has
    # against friction, which otherwise holds the tool a deadband of static friction / (m_n kp) off its
    # reference; ki = kp w_i, its acceleration bounded (anti-windup)
    ki = 0.0
    integral_limit_mps2 = 0.0
    _ix = _iy = 0.0

    # joint friction compensation (control.friction_compensation): the controller's model of the Coulomb
    # friction added in the direction the joint moves, or, standing still, the direction the loop pushes
    friction_Nm: tuple[float, float] | None = None
    friction_velocity_radps = 0.01
    friction_torque_band_Nm = 0.5

    def _friction_compensation(self, tau_p, q1, q2, qd1, qd2):
        h1, h2 = bias_forces(self.arm, q1, q2, qd1, qd2)
        out = []
        for tau, h, qd, fc in ((tau_p[0], h1, qd1, self.friction_Nm[0]), (tau_p[1], h2, qd2, self.friction_Nm[1])):
            push = (tau - h) / self.friction_torque_band_Nm + qd / self.friction_velocity_radps
            out.append(tau + fc * math.tanh(push))
        return (out[0], out[1])

    # while the force side is in charge its reference already follows the measured force: the integral's
    # normal part is held there, except what pulls the tool back (integrating the approach to the cap
    # would push the tool past it: the 1 mm lump peaked at 1.19 F_nmax that way)
    hold_normal_integral = False
    # at the touch-off's end the integral's push into the part (along n) scaled by this (None: kept): wound in
    # against friction while the tool lagged the slow approach, it holds the tool past its path for ~0.3 s after
    # (the force 5-10 N over the nominal); its pull back (a drive's torque-constant error) is kept
    handover_integral_fraction: float | None = None

    def _hand_over(self) -> None:
        self._handover_t = self._t_last
        f = self.handover_integral_fraction
        if f is None or self.ki <= 0.0:
            return
        nx, ny = self.frame.nx, self.frame.ny
        i_n = self._ix * nx + self._iy * ny
        i_t = -self._ix * ny + self._iy * nx
        if i_n > 0.0:
            i_n *= f
            self._ix, self._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx

    # the integral's push into the part (along n) bounded apart, m/s^2 (None: as the rest, integral_limit_mps2):
    # what it needs in is the joints' friction, what it may need back is more (a drive's torque-constant error on
    # J^T F at the cap); wound in against friction on the slow approach it pushes the tool past its path
    integral_push_limit_mps2: float | None = None

    # once the part is registered, while the measured normal force is within (lo, hi) N (in contact, under the
    # nominal's band: a trough, the surface falling away) the integral along n never unwinds, only pushes in: the
    # tool standing past its path there is the stale J^T F and the gears' spring-back, not friction, and what the
    # integral let go would have to be wound in again against friction on the next rise (the tool behind its path,
    # the force low, for ~0.2 s); None: off
    light_contact_hold_N: tuple[float, float] | None = None
    _Fn_last = 0.0  # the measured normal force of the last cycle, N

    def _light_contact_hold(self) -> bool:
        band = self.light_contact_hold_N
        return (band is not None and self.registration is not None and self.registration.registered
                and band[0] < self._Fn_last < band[1])

    # once the part is registered, while the measured normal force (its 20 ms mean: the spindle's ripple is not a
    # feature) stands more than this over the nominal (N; a feature that raises the force: a lump) and the path is
    # in charge, the integral along n never unwinds, only pushes in: the tool pushed back by the feature is not
    # friction the integral has over-wound, and what it lets go there the feature's cut loses. Each hold ends after
    # feature_hold_max_s, and the next waits for the force to come back under the bound, so a force that stays over
    # it (a touch-off that ended over the band) is not held for good; None: off
    feature_hold_over_N: float | None = None
    feature_hold_max_s = 0.6
    feature_mean_s = 0.02
    _feature_Fn: float | None = None  # the 20 ms mean of the measured normal force, N
    _feature_held_s = 0.0

    def _feature_hold(self, dt: float) -> bool:
        reg = self.registration
        if self.feature_hold_over_N is None or reg is None or not reg.registered:
            self._feature_Fn = None
            return False
        if self._feature_Fn is None:
            self._feature_Fn, self._feature_held_s = self._Fn_last, 0.0
        self._feature_Fn += (self._Fn_last - self._feature_Fn) * min(dt / self.feature_mean_s, 1.0)
        if self._feature_Fn <= reg.F_nom + self.feature_hold_over_N:
            self._feature_held_s = 0.0
            return False
        if self._engaged > 0.0 or self._feature_held_s >= self.feature_hold_max_s:
            self._feature_held_s = self.feature_hold_max_s  # over until the force comes back under the bound
            return False
        self._feature_held_s += dt
        return True

    # until the touch-off first feels the part the integral along n is held (control.registration.air_integral_hold):
    # what it would wind in against the joints' friction while the tool lags the search in the air it carries into
    # the contact, and that push then holds the tool past its path after the touch-off
    air_integral_hold = False

    def _in_air_hold(self) -> bool:
        reg = self.registration
        return (self.air_integral_hold and reg is not None and not reg.registered and reg.touch_s is None)

    # until the touch-off has registered the part the integral's push into the part (along n) bounded at this, m/s^2
    # (None: as the rest): on the slow approach in contact the tool lags its path against static friction, and what
    # the integral winds in meanwhile holds it past its path afterwards, and lets go over the next ~0.4 s of the part
    touch_push_limit_mps2: float | None = None

    def _touch_push_bound(self) -> None:
        reg = self.registration
        if self.touch_push_limit_mps2 is None or reg is None or reg.registered:
            return
        nx, ny = self.frame.nx, self.frame.ny
        i_n = self._ix * nx + self._iy * ny
        lim_in = self.touch_push_limit_mps2 / self.ki
        if i_n > lim_in:
            i_t = -self._ix * ny + self._iy * nx
            self._ix, self._iy = lim_in * nx - i_t * ny, lim_in * ny + i_t * nx

    def _cap_integral_scale(self) -> float:
        """The share of the normal error at the cap the position integral's pull-back takes (ForceLimitLaw: less
        with a predicted cap gain)."""
        return 1.0

    def _position_integral(self, ex: float, ey: float, dt: float) -> tuple[float, float]:
        if self.ki <= 0.0 or self._retract is not None:
            self._ix = self._iy = 0.0
            self._bled_aside = 0.0
            return 0.0, 0.0
        if self._in_air_hold():
            nx, ny = self.frame.nx, self.frame.ny
            et = -ex * ny + ey * nx  # along the surface as before; along n nothing until the first contact
            ex, ey = -et * ny, et * nx
        if self._feature_hold(dt) or self._light_contact_hold():
            nx, ny = self.frame.nx, self.frame.ny
            en = max(ex * nx + ey * ny, 0.0)  # only what pushes the tool in
            et = -ex * ny + ey * nx
            ex, ey = en * nx - et * ny, en * ny + et * nx
        if self.hold_normal_integral and self._engaged > 0.0:
            nx, ny = self.frame.nx, self.frame.ny
            en = ex * nx + ey * ny
            # at the cap only what pulls the tool back (the force above the limit) is integrated
            en = en * (1.0 - self._engaged) + min(en, 0.0) * self._engaged * self._cap_integral_scale()
            et = -ex * ny + ey * nx
            ex, ey = en * nx - et * ny, en * ny + et * nx
        lim = self.integral_limit_mps2 / self.ki
        if self.integral_push_limit_mps2 is None:
            self._ix = min(max(self._ix + ex * dt, -lim), lim)
            self._iy = min(max(self._iy + ey * dt, -lim), lim)
        else:  # along n: back at most lim, in at most the push limit; along the surface: lim
            nx, ny = self.frame.nx, self.frame.ny
            ix, iy = self._ix + ex * dt, self._iy + ey * dt
            # at the cap none of it pushes in: the contact force is compensated there, so a push of dF holds the
            # tool dF / (m kp) past the limit's reference, k_c / (m kp) (~25) times that in force
            lim_in = self.integral_push_limit_mps2 / self.ki * (1.0 - self._engaged)
            i_n = min(max(ix * nx + iy * ny, -lim), lim_in)
            i_t = min(max(-ix * ny + iy * nx, -lim), lim)
            self._ix, self._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx
        if self.touch_push_limit_mps2 is not None:
            self._touch_push_bound()
        if self.bleed_per_s is not None:
            self._handover_bleed(dt)
            if self.bleed_restore_s is not None:
                self._bleed_restore()
        return self.ki * self._ix, self.ki * self._iy

    # after the touch-off's end (control.registration.handover_integral_bleed_*), for bleed_s, while the path is in
    # charge and the 20 ms mean force is over the nominal by bleed_band_N[0] to bleed_band_N[1], the integral's push
    # into the part (along n) is let go at bleed_per_s x the excess over nominal + bleed_band_N[0] (N/s), never past
    # zero: wound in against friction while the tool lagged the slow approach, it holds the tool past its path once
    # the approach stops (the force 5-6 N over the nominal for ~0.25 s while it unwinds on its own); None: off
    bleed_per_s: float | None = None
    bleed_s = 0.12
    bleed_band_N = (1.0, 6.0)
    normal_mass_kg = 1.0  # the arm's effective mass along n at the desired pose (the integral's push in N per m/s^2)
    _handover_t: float | None = None  # when the touch-off ended
    _t_last = 0.0  # the time of this cycle's state

    def _handover_bleed(self, dt: float) -> None:
        reg = self.registration
        if reg is None or self._handover_t is None or self._engaged >= 0.05:
            return
        if self._t_last - self._handover_t > self.bleed_s:
            return
        over = reg.mean_force_N - reg.F_nom
        if not self.bleed_band_N[0] < over < self.bleed_band_N[1]:
            return
        nx, ny = self.frame.nx, self.frame.ny
        i_n = self._ix * nx + self._iy * ny
        if i_n <= 0.0:
            return
        i_t = -self._ix * ny + self._iy * nx
        # the push is normal_mass_kg x ki x i_n (N): let go at bleed_per_s x the excess (N/s)
        let_go = min(self.bleed_per_s * (over - self.bleed_band_N[0]) * dt / (self.normal_mass_kg * self.ki), i_n)
        self._bled_aside += let_go
        i_n -= let_go
        self._ix, self._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx

    # what the bleed let go is kept aside (control.registration.handover_integral_bleed_restore_s) and given back at
    # once when, within bleed_restore_s of the touch-off's end, the 20 ms mean force rises over the nominal by more
    # than the bleed's band (bleed_band_N[1]): a feature's flank (a lump) meets the push the touch-off would have
    # carried into it, what the path's cut on a lump and the cap's mean were set by; the flat before it gets its
    # nominal. Dropped after bleed_restore_s (the integral would have let it go on its own by then: given back to a
    # feature met later it is a push that feature never had, and a 1 mm lump 1 s on went over its cap), when the
    # force falls as far under the nominal (a pit, contact lost) and at the retract; None: off
    bleed_restore_s: float | None = None
    _bled_aside = 0.0  # the integral's units along n (m s)

    def _bleed_restore(self) -> None:
        reg = self.registration
        if self._bled_aside <= 0.0 or reg is None or self._handover_t is None:
            return
        over = reg.mean_force_N - reg.F_nom
        if over < -self.bleed_band_N[1] or self._t_last - self._handover_t > self.bleed_restore_s:
            self._bled_aside = 0.0
            return
        if over <= self.bleed_band_N[1]:
            return
        nx, ny = self.frame.nx, self.frame.ny
        lim = self.integral_limit_mps2 / self.ki
        i_n = min(self._ix * nx + self._iy * ny + self._bled_aside, lim)
        i_t = -self._ix * ny + self._iy * nx
        self._ix, self._iy = i_n * nx - i_t * ny, i_n * ny + i_t * nx
        self._bled_aside = 0.0

    def _path_in_charge(self) -> bool:
        return self._engaged < 0.05

    def __call__(self, s: RobotState, dt: float) -> ControlOutput:
        self._t_last = s.t
        s = self._sense(s, dt)
        q1, q2, qd1, qd2 = s.q1, s.q2, s.qd1, s.qd2
        terms = self._arm_terms(s)  # the nominal arm at this state: tool point, J, its velocity, M, h, ...
        x, y, j11, j12, j21, j22, vx, vy = terms[:8]
        xd, yd, vxd, vyd, axd, ayd = self._desired(s.t)
        nx, ny = self.frame.nx, self.frame.ny
        Fn = s.Fx * nx + s.Fy * ny
        z, vz = x * nx + y * ny, vx * nx + vy * ny  # along the normal (into the part), m, m/s
        zd, vzd = xd * nx + yd * ny, vxd * nx + vyd * ny
        if self._retract is None:
            dz, dv, da, engaged, Fn_comp = self._shift(s, dt, z, vz, zd, vzd, Fn)
        else:  # safe stop: the retract path only, the measured force compensated as measured
            dz = dv = da = engaged = 0.0
            Fn_comp = Fn
        self._engaged = engaged
        self._Fn_last = Fn
        xr, yr = xd + nx * dz, yd + ny * dz
        ix, iy = self._position_integral(xr - x, yr - y, dt)
        ref = (xr, yr, vxd + nx * dv, vyd + ny * dv, axd + nx * da + ix, ayd + ny * da + iy)
        tau_p = task_torque(terms, ref, self.kp, self.kv)
        if self.friction_Nm is not None:
            tau_p = self._friction_compensation(tau_p, q1, q2, qd1, qd2)
        # eq. 10 with the normal component replaced by the law's (predicted) Fn; the tangential one scaled alike
        scale = Fn_comp / Fn if Fn > 1e-9 else 1.0
        ts = self.torque_scale
        if ts is not None:  # the contact force compensated by design short of all of it (with the scale known)
            scale *= ts.force_compensation_fraction
        fx, fy = s.Fx * scale, s.Fy * scale
        sc = self.spindle_cancel
        if sc is not None and self._retract is None:  # the spindle's periodic force cancelled, a force along n
            u = sc.command(s.t, Fn, dt, engaged if self.spindle_cancel_at_cap_only else 1.0)
            fx, fy = fx + u * nx, fy + u * ny
        tau_bar = (j11 * fx + j21 * fy, j12 * fx + j22 * fy)
        tau1, tau2 = tau_p[0] + tau_bar[0], tau_p[1] + tau_bar[1]
        if ts is not None:  # the drives' scale divided out; its fit from h + J^T F as measured
            ts.update(Fn, qd1, qd2, terms[13] + j11 * s.Fx + j21 * s.Fy, terms[14] + j12 * s.Fx + j22 * s.Fy)
            tau1, tau2 = ts.command(tau1, tau2)
        # positional, in the fields' order (tau1, tau2, tau_p, tau_bar, tau_hat, kn, Fn, x, y, x_d, y_d,
        # error_normal_m, retracting, shift_normal_m): from keywords it costs 0.6 us more per cycle
        return ControlOutput(
            tau1, tau2, tau_p, tau_bar, (0.0, 0.0), engaged, Fn, x, y, xd, yd,
            (xd - x) * nx + (yd - y) * ny, self._retract is not None, dz,
        )


class AdmittanceLaw(ShiftedReferenceLaw):
    """`admittance`: PI force loop on the normal position reference, engaged above F_nmax."""

    name = "admittance"

    def __init__(self, arm, frame, timeline, *, kp, kv, F_nmax, F_nd, kf_p: float, kf_i: float, max_shift_m: float):
        super().__init__(arm, frame, timeline, kp=kp, kv=kv, F_nmax=F_nmax, F_nd=F_nd)
        self.kf_p, self.kf_i, self.max_shift = kf_p, kf_i, max_shift_m
        self.integral = 0.0  # m, the integral part of the shift back (>= 0)
        self.engaged = False
        self._prev_shift = 0.0
        self._prev_dv = 0.0

    def _shift(self, s, dt, z, vz, zd, vzd, Fn):
        e = Fn - self.F_nd
        if not self.engaged and Fn > self.F_nmax:
            self.engaged = True
        if self.engaged:
            # anti-windup: integrate only while the total shift is inside [0, max_shift]
            back = self.integral + self.kf_i * e * dt + self.kf_p * e
            if 0.0 <= back <= self.max_shift:
                self.integral += self.kf_i * e * dt
            else:
                self.integral = min(max(self.integral, 0.0), self.max_shift)
            back = min(max(self.integral + self.kf_p * e, 0.0), self.max_shift)
            if self.integral <= 0.0 and Fn <= self.F_nmax:
                self.engaged, self.integral, back = False, 0.0, 0.0
        else:
            back = 0.0
        dz = -back
        dv = (dz - self._prev_shift) / dt
        self._prev_shift = dz
        self._prev_dv = dv
        return dz, dv, 0.0, 1.0 if self.engaged else 0.0, Fn


RIPPLE_LOCKIN_HZ = 5.0  # the periodic ripple's demodulation low-pass: two stages pass 1/360 of a 95 Hz mix product


def _smooth_min(a: float, b: float, width: float) -> tuple[float, float]:
    """C1 smooth minimum: exactly min(a, b) when they differ by more than `width`; (value, weight of b)."""
    u = a - b
    if width <= 0.0 or abs(u) >= width:
        return (b, 1.0) if u > 0.0 else (a, 0.0)
    w_b = 0.5 + 0.5 * u / width
    return min(a, b) - (width - abs(u)) ** 2 / (4.0 * width), w_b


def lowpass_coefficients(order: int, fc_hz: float, fs_hz: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of y = b0 x + b1 x' + b2 x'' - a1 y' - a2 y'' (primes: earlier samples): order 1
    an exponential smoothing, order 2 a Butterworth by the bilinear transform pre-warped to -3 dB at fc."""
    if order == 1:
        alpha = 1.0 - math.exp(-2.0 * math.pi * fc_hz / fs_hz)
        return alpha, 0.0, 0.0, alpha - 1.0, 0.0
    k = math.tan(math.pi * fc_hz / fs_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm


def notch_coefficients(f0_hz: float, q: float, fs_hz: float) -> tuple[float, float, float, float, float]:
    """A notch (zero gain at f0, -3 dB width f0 / q, unit gain at DC and Nyquist), bilinear with pre-warping."""
    w0 = 2.0 * math.pi * f0_hz / fs_hz
    alpha = math.sin(w0) / (2.0 * q)
    a0 = 1.0 + alpha
    c = -2.0 * math.cos(w0)
    return 1.0 / a0, c / a0, 1.0 / a0, c / a0, (1.0 - alpha) / a0


class ForceFilter:
    """The law's own filter on the F/T reading, per axis: a cascade of biquads (transposed direct form II).
    `delay_s`: its group delay at low frequency (what the surface estimate must allow for)."""

    def __init__(self, sections: list[tuple[float, float, float, float, float]], delay_s: float):
        self.sections = sections
        self.delay_s = delay_s
        self._z = [[0.0, 0.0, 0.0, 0.0] for _ in sections]  # (x: z1, z2, y: z1, z2) per section
        self._primed = False

    @classmethod
    def from_config(cls, f, period_s: float, spindle_hz: float | None) -> ForceFilter | None:
        fs = 1.0 / period_s
        sections, delay = [], 0.0
        if f.force_lowpass_hz is not None:
            sections.append(lowpass_coefficients(f.force_lowpass_order, f.force_lowpass_hz, fs))
            wc = 2.0 * math.pi * f.force_lowpass_hz
            delay += (1.0 if f.force_lowpass_order == 1 else math.sqrt(2.0)) / wc
        notch = f.notch_hz if f.notch_hz is not None else (spindle_hz if f.notch_spindle else None)
        if notch is not None:
            for h in range(1, f.notch_harmonics + 1):
                if h * notch < 0.5 * fs:
                    sections.append(notch_coefficients(h * notch, f.notch_q, fs))
                    delay += 1.0 / (f.notch_q * 2.0 * math.pi * h * notch)  # a notch's group delay at DC
        return cls(sections, delay) if sections else None

    @classmethod
    def spindle_notch(cls, f, period_s: float, spindle_hz: float) -> ForceFilter:
        """Notches at the spindle's frequency and its harmonics (f.notch_harmonics, those below Nyquist, f.notch_q)."""
        fs = 1.0 / period_s
        sections, delay = [], 0.0
        for h in range(1, f.notch_harmonics + 1):
            if h * spindle_hz < 0.5 * fs:
                sections.append(notch_coefficients(h * spindle_hz, f.notch_q, fs))
                delay += 1.0 / (f.notch_q * 2.0 * math.pi * h * spindle_hz)
        return cls(sections, delay)

    def __call__(self, fx: float, fy: float) -> tuple[float, float]:
        if not self._primed:  # start at rest on the first reading (no step response from zero)
            self._primed = True
            for z, (b0, b1, b2, a1, a2) in zip(self._z, self.sections, strict=True):
                g = (b0 + b1 + b2) / (1.0 + a1 + a2)
                z[0], z[1] = (b1 + b2 - g * (a1 + a2)) * fx, (b2 - g * a2) * fx
                z[2], z[3] = (b1 + b2 - g * (a1 + a2)) * fy, (b2 - g * a2) * fy
                fx, fy = g * fx, g * fy
            return fx, fy
        for z, (b0, b1, b2, a1, a2) in zip(self._z, self.sections, strict=True):
            yx = b0 * fx + z[0]
            z[0] = b1 * fx - a1 * yx + z[1]
            z[1] = b2 * fx - a2 * yx
            yy = b0 * fy + z[2]
            z[2] = b1 * fy - a1 * yy + z[3]
            z[3] = b2 * fy - a2 * yy
            fx, fy = yx, yy
        return fx, fy


CAP_SETTLED_ENGAGED = 0.95  # cap_regulation_carry: the correction is learnt only where the limit is this much in charge
FALL_MEAN_HZ = 20.0  # release_rate_N_per_s: the force's own mean a fall is measured from (below the spindle's ripple)
FALL_ARM_S = 0.15  # ... and how long that mean must have been at the nominal (the limit out of charge) before a fall
# counts as a release: the way back from the cap on a lump's trailing flank is not one


class ForceLimitLaw(ShiftedReferenceLaw):
    """`force_limit`: the normal reference bounded by the predicted surface + the depth at F_nmax."""

    name = "force_limit"

    def __init__(self, arm, frame, timeline, *, kp, kv, F_nmax, F_nd, model: ContactParams, delay_cycles: int,
                 period_s: float, blend_m: float, horizon_extra_cycles: float, surface_velocity_hz: float,
                 contact_threshold_N: float, margin_N: float, delay_compensation: bool, sensor_delay_s: float = 0.0,
                 tool_motion_compensation: float = 0.0, force_filter: ForceFilter | None = None,
                 hold_normal_integral: bool = False, ripple_margin_gain: float = 0.0,
                 ripple_decay_s: float = 1.0, horizon_includes_sensor_delay: bool = False, cap_gain: float = 1.0,
                 cap_regulation_per_s: float = 0.0, cap_regulation_lowpass_hz: float = 10.0,
                 cap_regulation_push_N: float = 40.0, cap_regulation_pull_N: float = 0.0,
                 cap_regulation_back_per_s: float | None = None,
                 cap_regulation_after_s: float = 0.0, ripple_spindle_hz: float | None = None,
                 ripple_harmonics: int = 2, surface_filter: ForceFilter | None = None):
        super().__init__(arm, frame, timeline, kp=kp, kv=kv, F_nmax=F_nmax, F_nd=F_nd)
        self.hold_normal_integral = hold_normal_integral
        self.model = model
        # the law's own filter on the reading (low-pass, notch at the spindle's frequency): its group delay
        # adds to the reading's age
        self.force_filter = force_filter
        if force_filter is not None:
            sensor_delay_s += force_filter.delay_s
        # the surface estimate's own filter (surface_notch_spindle): the force the limit is placed from, notched at the
        # spindle's frequency and its harmonics, so the limit does not follow the spindle's ripple (through the
        # one-sided surface velocity it would rectify it and hold the mean low); J^T F keeps the unfiltered reading.
        # The notch's group delay is added to that force's age only (the tool position it is paired with)
        self.surface_filter = surface_filter
        self.surface_filter_delay_s = surface_filter.delay_s if surface_filter is not None else 0.0
        self.delay = delay_cycles
        self.period = period_s
        self.blend = blend_m
        self.horizon_s = (delay_cycles + horizon_extra_cycles) * period_s
        self.alpha_v = 1.0 - math.exp(-2.0 * math.pi * surface_velocity_hz * period_s)
        self.contact_N = contact_threshold_N
        self.delay_comp = delay_compensation
        self.margin_N = margin_N
        self.F_lim = max(F_nmax - margin_N, 0.0)  # the force the limit is placed at, N
        self.depth_cap_m = model.depth_for_force(self.F_lim) * 1e-3
        # the cap's own regulation (cap_regulation_per_s): at the cap the contact force is compensated by J^T F, so
        # the position loop alone holds the depth, and any push dF on the tool (the held integral, friction left
        # over, a drive's torque-constant error) moves the force it holds by k_c / (m kp) x dF (~25 on this arm).
        # The limit's force reference F_lim + cap_correction_N is moved by the low-passed force error at the cap
        # (F_lim less the mean force, weighted by how much the limit is in charge) at this rate, bounded to
        # [-pull, +push] N: the cap settles at F_lim whatever pushes the tool. The low-pass (two first-order stages)
        # keeps the spindle's ripple out of it, so the bounds do not rectify it; held while the path is in charge, 0
        # without contact
        self.cap_reg_rate = cap_regulation_per_s
        # the rate at which a force over the limit takes the correction back (None: the same): faster than it builds,
        # so what the approach wound in does not hold the cap over its limit for long
        back = cap_regulation_back_per_s
        self.cap_reg_back_rate = cap_regulation_per_s if back is None else back
        self.cap_reg_alpha = 1.0 - math.exp(-2.0 * math.pi * cap_regulation_lowpass_hz * period_s)
        self.cap_reg_push_N, self.cap_reg_pull_N = cap_regulation_push_N, cap_regulation_pull_N
        # it builds only once the limit has been in charge for cap_regulation_after_s (the approach to the cap after a
        # step or on a flank is the position loop's, ~0.1 s: what it would wind in then holds the cap over afterwards)
        self.cap_reg_after_s = cap_regulation_after_s
        self._cap_since: float | None = None  # when the limit last took charge (engagement over one half)
        self.cap_correction_N = 0.0
        # the correction carried from one cap to the next (cap_regulation_carry): what it makes up is persistent (the
        # drives' torque-constant errors on J^T F, the integral held at the cap, the friction left over), but on the
        # flat between two features the path's bound takes it to 0, and the next cap would wind it in afresh from its
        # entry. The correction the cap had settled to (the limit fully in charge, the path's bound not reached) is
        # learnt when the cap hands over, learnt += carry_gain x (that - learnt); at the next cap the correction is
        # at least carry x learnt from the limit's taking charge (within the path's bound, as the rest of it) until
        # its mean first goes over the limit, where the floor is let go and the back rate acts as before. Kept over
        # losses of contact and passes (it is the cell's, not the contact's); 0 = off
        self.cap_carry = 0.0
        self.cap_carry_gain = 1.0
        self.cap_learned_N = 0.0
        self._cap_settled_N: float | None = None  # this cap's last settled correction, N (None: not settled yet)
        self._cap_carried = False  # the carried floor let go in this cap already
        self._F_cap_mean: float | None = None
        self._F_cap_mean2 = 0.0
        # a margin from the force's own ripple (ripple_margin_gain): with the path in charge in steady contact, the
        # rms of the reading's excursion about its 10 Hz mean relative to that mean (the spindle's periodic force,
        # as much as the arm's first mode amplifies it at this draw's delays), forgotten over ripple_decay_s; the
        # limit is placed gain x that x F_nmax under F_nmax, at least margin_N under it
        self.ripple_gain = ripple_margin_gain
        self.ripple_decay = math.exp(-period_s / ripple_decay_s)
        self.alpha_mean = 1.0 - math.exp(-2.0 * math.pi * 10.0 * period_s)
        self.ripple_rel = 0.0  # the rms of (Fn - mean) / mean
        self._ms_sum = self._ms_w = 0.0
        self._F_mean = None
        # the ripple taken as the reading's periodic part only (ripple_spindle_hz): its components at the spindle's
        # frequency and its harmonics, each demodulated (the excursion about the 10 Hz mean times e^-jhwt) and
        # low-passed (two first-order stages at RIPPLE_LOCKIN_HZ); their mean square 2 |I_h|^2 is what enters the
        # rms. A feature's flank or the touch-down (slow next to the spindle) then is not ripple, the spindle's force
        # as the arm's mode amplifies it is
        self.ripple_spindle_hz = ripple_spindle_hz
        self.ripple_harmonics = ripple_harmonics
        self.alpha_lockin = 1.0 - math.exp(-2.0 * math.pi * RIPPLE_LOCKIN_HZ * period_s)
        self._lockin = [[0j, 0j] for _ in range(ripple_harmonics)]  # per harmonic: the two stages' outputs
        self.alpha_slow = 1.0 - math.exp(-2.0 * math.pi * 2.0 * period_s)
        self._F_slow = 0.0
        self.zs = None  # estimated normal position of the uncut surface under the tool, m (None: no contact)
        self.vs = 0.0  # its velocity, filtered, m/s (< 0: the surface advances towards the tool)
        self._t_prev = None  # time of the last state: a live run may skip states, the estimate must not care
        self._prev_vref = None
        # the force reading is sensor_delay_s old: the surface is the tool position then, less the depth
        self.sensor_delay_s = sensor_delay_s
        self.tool_comp = tool_motion_compensation
        # at the cap, J^T F from the force predicted across the reading's whole age from the surface's advance
        # beyond edge_deadband_mps (cap_edge_prediction): see _edge_predicted_force
        self.edge_prediction = 0.0
        self.edge_deadband_mps = 0.01
        # the surface estimate is as old as the reading: predicted across that age too (else an advancing
        # surface's force overshoots the limit by k_c x the reading's age x its speed, ~8 N on a lump's flank)
        if horizon_includes_sensor_delay:
            self.horizon_s += sensor_delay_s
        # gain scheduling at the cap (cap_gain): the contact force is compensated by J^T F there, so the position
        # loop alone holds the depth and a push dF on the tool moves the force by k_c / (m kp) x dF (~25 on this arm);
        # the limit's depth error (the depth at the cap less the measured one) taken cap_gain times stiffens it
        # there only, and shortens the stale J^T F's approach time constant (k_c T / (m kp)) by as much
        self.cap_gain = cap_gain
        # ... with the depth in that error predicted to when this command acts (cap_gain_prediction, a Smith
        # predictor): the measured depth is the tool's depth sensor_delay_s ago, and the command acts (delay + 1/2)
        # periods from now; the tool's own motion over both (the encoders see it now, the reading does not yet) is
        # added, so the gain acts on the encoders' fresh position and not through the reading's age. At rest the two
        # agree (the same fixed point as cap_gain alone); 0 = the measured depth
        self.cap_gain_prediction = 0.0
        # the surface's estimated advance over the same age predicted too, up to cap_gain_surface_mps (0: off;
        # one-sided, as the limit's): on a lump's flank the depth grows with it before the reading shows it. Bounded:
        # a step's edge (~36 mm/s in the estimate) predicted whole pulls the tool back into a limit cycle at the cap
        # at two cycles of delay and a short sensor chain, as cap_edge_prediction does
        self.cap_gain_surface_mps = 0.0
        # while the estimated surface recedes faster than cap_gain_recede_mps (None: off) the gain only pulls back:
        # where the surface drops away (a lump's far flank) it would push the tool after it, into the part
        self.cap_gain_recede_mps: float | None = None
        self._z_hist: list[tuple[float, float]] = []  # (t, z), newest last, covering sensor_delay_s
        # the gears' release where the contact goes (gear_stiffness_Nm_per_rad): the encoders are on the motor side,
        # so under the nominal force the tool stands n^T J K^-1 J^T F behind what the controller sees, and the
        # registration holds the path that much into the part. Over a pit the force goes and the tool springs
        # forward by it, to where the far wall is met below the level the flat was cut to; the path is pulled back
        # by that deflection as the measured force falls below release_below_N (0 above it: on the flat, a lump or
        # a shallow trough the path is as registered)
        self.gear_compliance: tuple[float, float] | None = None  # (1/K1, 1/K2), rad/Nm; None: off
        self.release_below_N = 10.0
        self.release_scale = 1.0  # the fraction of that deflection the path is pulled back by
        # ... times how long the force has been under release_below_N this time over release_ramp_s (at most 1):
        # over a pit (~0.2 s light) all of it, in the few-ms dips of a light contact's ringing little of it.
        # None: all of it at once
        self.release_ramp_s: float | None = None
        self._light_since: float | None = None  # when the force last went under release_below_N
        self.release_m = 0.0  # the pull-back this cycle, m along n (<= 0)
        self._ft_ratio: float | None = None  # the measured tangential over normal force in firm contact, filtered
        self._release_pass: int | None = None  # the pass in which the tool was last loaded past release_below_N
        # the surface dropping away under a loaded tool (release_rate_N_per_s): at a pit's near wall the contact
        # force goes in a few ms, faster than the reading (its age, ~3.4 ms here), so J^T F of the stale reading
        # pushes the motors into the part while the gears unwind the tool into it. While the measured force falls
        # faster than this (its rate low-passed at release_rate_lowpass_hz), under the nominal by
        # release_rate_below_N and under its own 20 Hz mean by release_rate_drop_N (a fall from a loaded contact,
        # not the spindle's ripple or the way back from the cap), the path in charge, J^T F is not compensated:
        # the gears' spring, still wound, pulls the motors back instead. None: off
        self.release_rate_N_per_s: float | None = None
        self.release_rate_alpha = 1.0 - math.exp(-2.0 * math.pi * 400.0 * period_s)
        self.release_rate_below_N = 2.0
        self.release_rate_drop_N = 5.0
        self.release_rate_fraction = 1.0  # the fraction of J^T F left out while the surface drops away
        self._fall_alpha_mean = 1.0 - math.exp(-2.0 * math.pi * FALL_MEAN_HZ * period_s)
        self._fall_prev: float | None = None  # the last reading's Fn
        self._fall_t = 0.0  # and its time
        self.fall_rate_N_per_s = 0.0  # its rate, low-passed
        self._fall_mean = 0.0  # its 20 Hz mean
        self.falling = False  # J^T F left out this cycle (the surface drops away)
        # a fall from the cap (release_cap_rate_N_per_s): where a feature the cap bounds runs off the part (a step's
        # raised level at the part's end) the force falls from the cap with the path in charge, and J^T F of the
        # reading, as old as the reading (sensor_delay_s) and acting (delay + 1/2) periods later, compensates a force
        # that is no longer there: the surplus pushes the motors past the path (~8 N at 2.5 kN/s here). While the
        # force's 20 Hz mean falls faster than this, armed by the limit having been in charge, J^T F's force is
        # lowered by that rate times the age to when the command acts (at least to 0). Disarmed by a loss of contact or
        # the mean within release_cap_drop_N of the nominal; None: off
        self.release_cap_rate_N_per_s: float | None = None
        self.release_cap_drop_N = 8.0
        self._cap_fall_mean: float | None = None  # the reading's 20 Hz mean
        self._cap_fall_t = 0.0  # and the time of the last reading
        self.cap_fall_rate_N_per_s = 0.0  # that mean's rate
        self._cap_fall_armed = False
        self.cap_falling = False  # J^T F from the extrapolated force this cycle
        # ... and at a fall's first cycle this fraction of the position integral's push along n into the part taken out
        # of it (release_cap_integral_scale): what it wound while the path was in charge on the feature's top pushes
        # the tool past the path where the surface goes; 0 = off
        self.release_cap_integral_scale = 0.0
        self.cap_fall_integral_taken_N = 0.0  # the push taken out at the last fall from the cap, N
        # the position loop's push for the contact force left uncompensated (release_uncompensated_scale, with
        # torque_scale's force_compensation_fraction f < 1): on a loaded flat the position integral carries
        # (1 - f) F_nom along n (the path's reference stands that push over the loop's stiffness along n deeper
        # than the tool), and while the force falls through light_contact_integral_hold_N it cannot unwind, so
        # where the surface drops away that push plunges the tool. At a detected fall's first cycle this fraction
        # of (1 - f) F_nom is taken out of the integral's normal push at once (not past none); 0: off
        self.release_uncompensated_scale = 0.0
        self.uncompensated_taken_N = 0.0  # the normal push taken out at the last fall, N
        self._was_falling = False
        # armed once the 20 Hz mean has been between release_rate_drop_N under the nominal and halfway to the cap for
        # FALL_ARM_S with the path in charge (a loaded flat), disarmed by a loss of contact, the limit in charge or a
        # mean over halfway to the cap: a light contact's chatter after a pit (each dip would feed it) and the way
        # back from the cap are not releases
        self._fall_band_since: float | None = None
        # the gears' deflection under the force a feature adds (deflection_compensation, with gear_compliance): the
        # tool yields n^T J K^-1 J^T (n + r t) per N more than the motor-side encoders show, so a lump that raises the
        # force by dF is cut that much short; the path is moved into the part by this fraction of it, for the force
        # over the nominal (at most deflection_max_excess_N of it), once the part is registered
        self.deflection_gain = 0.0
        self.deflection_max_excess_N = 20.0
        self.advance_m = 0.0  # the advance this cycle, m along n (>= 0)

    def _sense(self, s: RobotState, dt: float) -> RobotState:
        s = super()._sense(s, dt)
        if self.force_filter is None:
            return s
        fx, fy = self.force_filter(s.Fx, s.Fy)
        return RobotState(s.t, s.q1, s.q2, s.qd1, s.qd2, fx, fy)

    def _z_at(self, t: float, z: float) -> float:
        """The tool's normal position sensor_delay_s before t (linear between recorded states)."""
        h = self._z_hist
        h.append((t, z))
        age = self.sensor_delay_s + self.surface_filter_delay_s
        if age <= 0.0:
            h.clear()
            return z
        t_want = t - age
        while len(h) > 2 and h[1][0] <= t_want:
            h.pop(0)
        if t_want <= h[0][0]:
            return h[0][1]
        for (ta, za), (tb, zb) in zip(h, h[1:], strict=False):
            if ta <= t_want <= tb:
                return za + (zb - za) * (t_want - ta) / (tb - ta) if tb > ta else zb
        return z

    def _touch_off_over(self) -> None:
        # the touch-off's rise and fall of the force at standstill is not the spindle's ripple on the flat: the
        # margin is learnt afresh in the pass (kept, it reads ~0.5 of the mean and holds the flat at ~28 N)
        self.ripple_rel, self._ms_sum, self._ms_w, self._F_mean, self._F_slow = 0.0, 0.0, 0.0, None, 0.0
        for st in getattr(self, "_lockin", ()):
            st[0] = st[1] = 0j

    def _periodic_ms(self, x: float, t: float) -> float:
        """The mean square of the periodic part of x (N^2) at the spindle's frequency and its harmonics at time t:
        sum over h of 2 |I_h|^2, I_h the low-passed x e^-jh w t (a sinusoid of amplitude A gives |I_h| = A / 2)."""
        w, a, ms = 2.0 * math.pi * self.ripple_spindle_hz * t, self.alpha_lockin, 0.0
        for h, st in enumerate(self._lockin, start=1):
            st[0] += a * (x * complex(math.cos(h * w), -math.sin(h * w)) - st[0])
            st[1] += a * (st[0] - st[1])
            ms += 2.0 * (st[1].real ** 2 + st[1].imag ** 2)
        return ms

    def _ripple_margin(self, Fn: float, dt: float, t: float = 0.0) -> None:
        if self._F_mean is None:
            self._F_mean = self._F_slow = Fn
        self._F_mean += self.alpha_mean * (Fn - self._F_mean)
        periodic_ms = None if self.ripple_spindle_hz is None else self._periodic_ms(Fn - self._F_mean, t)
        # only in steady contact: the mean well above the contact threshold and within 20 % of its 2 Hz mean (a
        # flank's or the touch-down's rise would read as ripple)
        self._F_slow += self.alpha_slow * (Fn - self._F_slow)
        steady = abs(self._F_mean - self._F_slow) < 0.2 * self._F_slow
        if self._engaged == 0.0 and steady and self._F_mean > 10.0 * max(self.contact_N, 1.0) and self._retract is None:
            # the mean square of the relative excursion, weighted to forget over ripple_decay_s, normalised (so it
            # is the mean square from the first steady sample on, not a filter still rising from zero)
            ms = (Fn - self._F_mean) ** 2 if periodic_ms is None else periodic_ms
            self._ms_sum = self._ms_sum * self.ripple_decay + ms / self._F_mean ** 2
            self._ms_w = self._ms_w * self.ripple_decay + 1.0
            self.ripple_rel = math.sqrt(self._ms_sum / self._ms_w)
        margin = max(self.margin_N, self.ripple_gain * self.ripple_rel * self.F_nmax)
        self.F_lim = max(self.F_nmax - margin, 0.0)
        self.depth_cap_m = self.model.depth_for_force(self.F_lim) * 1e-3

    def _cap_regulation(self, Fn: float, dt: float, zd: float) -> None:
        """The limit's force reference corrected by the low-passed force error at the cap (cap_regulation_per_s);
        sets depth_cap_m for the reference F_lim + cap_correction_N."""
        if self.zs is None or self._retract is not None:  # no contact: nothing to regulate, start afresh
            self._cap_learn()
            self.cap_correction_N, self._F_cap_mean, self._cap_since = 0.0, None, None
        else:
            if self._F_cap_mean is None:
                self._F_cap_mean = self._F_cap_mean2 = Fn
            self._F_cap_mean += self.cap_reg_alpha * (Fn - self._F_cap_mean)
            self._F_cap_mean2 += self.cap_reg_alpha * (self._F_cap_mean - self._F_cap_mean2)
            e = self.F_lim - self._F_cap_mean2
            if self._engaged < 0.5:
                self._cap_learn()
                self._cap_since = None
            elif self._cap_since is None:
                self._cap_since = self._t_prev
            settled = self._cap_since is not None and self._t_prev - self._cap_since >= self.cap_reg_after_s
            if self.cap_carry > 0.0 and self._cap_since is not None and not self._cap_carried:
                if e < 0.0:  # the mean over the limit: the carried floor is let go for the rest of this cap
                    self._cap_carried = True
                else:
                    self.cap_correction_N = max(self.cap_correction_N, self.cap_carry * self.cap_learned_N)
            if e > 0.0 and not settled:  # the approach: not wound in
                e = 0.0
            # it makes up a cap that holds too little only where the limit is in charge; a force over the limit takes
            # it back wherever it is (else a correction left over would let the path push past the limit)
            rate = self.cap_reg_rate * self._engaged if e > 0.0 else self.cap_reg_back_rate
            c = self.cap_correction_N + rate * e * dt
            # and never as deep as the path (less the smooth minimum's width): a reference that reaches the path's
            # would hand the tool to the path, and the position integral no longer held, with the correction still in
            F_path = self.model.forces((zd - self.blend - self.zs) * 1e3)[0]
            upper = min(self.cap_reg_push_N, max(F_path - self.F_lim, 0.0))
            self.cap_correction_N = min(max(c, -self.cap_reg_pull_N), upper)
            if settled and self._engaged >= CAP_SETTLED_ENGAGED and F_path - self.F_lim >= self.cap_reg_push_N:
                self._cap_settled_N = self.cap_correction_N  # what this cap settles to, the path's bound out of reach
        self.depth_cap_m = self.model.depth_for_force(max(self.F_lim + self.cap_correction_N, 0.0)) * 1e-3

    def _cap_learn(self) -> None:
        """At a cap's end (the limit out of charge, or no contact): its settled correction learnt for the next cap
        (cap_regulation_carry), learnt += carry_gain x (settled - learnt); a cap that never settled teaches nothing."""
        if self._cap_settled_N is not None:
            self.cap_learned_N += self.cap_carry_gain * (self._cap_settled_N - self.cap_learned_N)
        self._cap_settled_N, self._cap_carried = None, False

    def tool_compliance_m_per_N(self, q1: float, q2: float) -> float:
        """The tool's deflection along n per N of normal force, m/N, under a force with the tangential part the
        measured proportion (the cut's Ft / Fn): n^T C (n + r t), C = J K^-1 J^T (the gears' compliance at the tool)."""
        nx, ny = self.frame.nx, self.frame.ny
        j11, j12, j21, j22 = jacobian(self.arm, q1, q2)
        jn1, jn2 = nx * j11 + ny * j21, nx * j12 + ny * j22  # n^T J
        jt1, jt2 = -ny * j11 + nx * j21, -ny * j12 + nx * j22  # t^T J
        k1, k2 = self.gear_compliance
        r = 0.0 if self._ft_ratio is None else self._ft_ratio
        return jn1 * (jn1 + r * jt1) * k1 + jn2 * (jn2 + r * jt2) * k2

    def _release(self, s: RobotState, Fn: float) -> float:
        """The path's pull-back along n, m (<= 0): release_scale x the deflection at the nominal force, ramped in
        linearly as the measured force falls from release_below_N to 0; none before the touch-off has registered the
        part."""
        reg = self.registration
        if reg is None or not reg.registered:
            return 0.0
        if Fn > 0.25 * reg.F_nom:  # the tangential proportion as the force says it in firm contact
            r = (-s.Fx * self.frame.ny + s.Fy * self.frame.nx) / Fn
            self._ft_ratio = r if self._ft_ratio is None else self._ft_ratio + 0.01 * (r - self._ft_ratio)
        k, _ = self.timeline.phase(s.t)
        if Fn >= self.release_below_N:
            self._release_pass = k  # in contact in this pass: from now on a loss of force is a release
            self._light_since = None
            return 0.0
        if self._release_pass != k:  # a pass's approach: the tool has not been loaded yet
            return 0.0
        scale = self.release_scale
        if self.release_ramp_s is not None:  # by how long the force has been light (this time)
            if self._light_since is None:
                self._light_since = s.t
            scale *= min((s.t - self._light_since) / self.release_ramp_s, 1.0)
        return -scale * self.tool_compliance_m_per_N(s.q1, s.q2) * reg.F_nom * (
            1.0 - max(Fn, 0.0) / self.release_below_N)

    def _surface_falls(self, t: float, Fn: float, dt: float, w: float) -> bool:
        """Whether the surface drops away under the loaded tool this cycle (release_rate_N_per_s): the measured
        force falling faster than that, under the nominal by release_rate_below_N and under its own 20 Hz mean by
        release_rate_drop_N, in contact with the path in charge, the part registered, and armed: the 20 Hz mean
        over the nominal less release_rate_drop_N for FALL_ARM_S since it last came there, without a loss of contact,
        the limit in charge or a mean over halfway to the cap since. Updates the rate and mean."""
        if self._fall_prev is None:
            self._fall_prev, self._fall_mean, self._fall_t = Fn, Fn, t - dt
        gap = t - self._fall_t if t > self._fall_t else dt  # a live run may skip a state: the rate over the gap
        self.fall_rate_N_per_s += self.release_rate_alpha * ((Fn - self._fall_prev) / gap - self.fall_rate_N_per_s)
        self._fall_prev, self._fall_t = Fn, t
        drop = self._fall_mean - Fn  # under the mean before this reading
        self._fall_mean += self._fall_alpha_mean * (Fn - self._fall_mean)
        reg = self.registration
        if reg is None or not reg.registered or self.zs is None:  # no contact: armed again only at the nominal
            self._fall_band_since = None
            return False
        if w > 0.0 or self._fall_mean > 0.5 * (reg.F_nom + self.F_nmax):  # the cap's, or halfway: disarmed
            self._fall_band_since = None
        elif self._fall_mean >= reg.F_nom - self.release_rate_drop_N and self._fall_band_since is None:
            self._fall_band_since = t  # the mean at the nominal from now on
        armed = self._fall_band_since is not None and t - self._fall_band_since >= FALL_ARM_S - 1e-9
        return (w < 1.0 and armed and -self.fall_rate_N_per_s > self.release_rate_N_per_s
                and Fn < reg.F_nom - self.release_rate_below_N and drop > self.release_rate_drop_N)

    def normal_stiffness_N_per_m(self, q1: float, q2: float) -> float:
        """The position loop's stiffness along n, N/m: the normal force eq. 9 commands per m of its reference moved
        along n, kp n^T Lambda n with Lambda = J^-T M J^-1 (the nominal arm's task-space inertia at q)."""
        nx, ny = self.frame.nx, self.frame.ny
        j11, j12, j21, j22 = jacobian(self.arm, q1, q2)
        det = j11 * j22 - j12 * j21
        v1, v2 = (j22 * nx - j12 * ny) / det, (j11 * ny - j21 * nx) / det  # J^-1 n
        m11, m12, m22 = mass_matrix(self.arm, q2)
        return self.kp * (m11 * v1 * v1 + 2.0 * m12 * v1 * v2 + m22 * v2 * v2)

    def integral_normal_push_N(self, q1: float, q2: float) -> float:
        """The position integral's push along n, N: n^T Lambda ki I (the force its acceleration term commands)."""
        nx, ny = self.frame.nx, self.frame.ny
        j11, j12, j21, j22 = jacobian(self.arm, q1, q2)
        det = j11 * j22 - j12 * j21
        v1, v2 = (j22 * nx - j12 * ny) / det, (j11 * ny - j21 * nx) / det  # J^-1 n
        ax, ay = self.ki * self._ix, self.ki * self._iy
        w1, w2 = (j22 * ax - j12 * ay) / det, (j11 * ay - j21 * ax) / det  # J^-1 a
        m11, m12, m22 = mass_matrix(self.arm, q2)
        return v1 * (m11 * w1 + m12 * w2) + v2 * (m12 * w1 + m22 * w2)

    def _take_uncompensated_push(self, s: RobotState) -> None:
        """At a fall's first cycle: the integral's normal push lowered by release_uncompensated_scale x (1 - f) F_nom
        (at most to none), along n only: the integral moved by -n dP / (ki n^T Lambda n)."""
        reg, ts = self.registration, self.torque_scale
        f = 1.0 if ts is None else ts.force_compensation_fraction
        if self.ki <= 0.0 or reg is None or f >= 1.0:
            return
        push = self.integral_normal_push_N(s.q1, s.q2)
        dP = min(self.release_uncompensated_scale * (1.0 - f) * reg.F_nom, max(push, 0.0))
        self.uncompensated_taken_N = dP
        if dP <= 0.0:
            return
        d = dP / (self.ki * self.normal_stiffness_N_per_m(s.q1, s.q2) / self.kp)  # along n, in the integral's units
        self._ix -= d * self.frame.nx
        self._iy -= d * self.frame.ny

    def _take_integral_push(self, q1: float, q2: float, scale: float) -> float:
        """The integral's normal push into the part lowered by scale x itself (none if it pulls back), along n only:
        the integral moved by -n dP / (ki n^T Lambda n); the push taken out, N."""
        if self.ki <= 0.0:
            return 0.0
        dP = scale * max(self.integral_normal_push_N(q1, q2), 0.0)
        if dP > 0.0:
            d = dP / (self.ki * self.normal_stiffness_N_per_m(q1, q2) / self.kp)
            self._ix -= d * self.frame.nx
            self._iy -= d * self.frame.ny
        return dP

    def _deflection_advance(self, s: RobotState, Fn: float) -> float:
        """The path's advance into the part along n, m (>= 0): deflection_gain x the tool's deflection under the
        measured force's excess over the nominal (n^T J K^-1 J^T (n + r t) x min(Fn - F_nom, max excess)); none at
        or below the nominal and none before the touch-off has registered the part."""
        reg = self.registration
        if self.deflection_gain <= 0.0 or reg is None or not reg.registered:
            return 0.0
        excess = min(max(Fn - reg.F_nom, 0.0), self.deflection_max_excess_N)
        if excess == 0.0:
            return 0.0
        return self.deflection_gain * self.tool_compliance_m_per_N(s.q1, s.q2) * excess

    def _edge_predicted_force(self, Fn: float, S_m: float, dt: float) -> float:
        """The normal force when this cycle's command acts, N, from the surface's estimated advance into the tool
        (cap_edge_prediction): the reading is sensor_delay_s old and the command acts (delay + 1/2) periods later,
        so a surface advancing at v raises the depth by v x that age before J^T F sees it. At a step's edge (0.6 mm
        in 10 ms) the stale J^T F under-compensates the rise by ~k_c v T and throws the tool back past the limit
        (the force falls to the flat's level and returns at the stale J^T F's ~0.1 s). Only the advance faster than
        edge_deadband_mps is predicted: a lump's flank (<= ~10 mm/s) keeps that push, which carries the tool back
        through the joints' friction there (without it the 1 mm lump's flank peaks at 1.2 F_nmax)."""
        v_adv = min(self.vs + self.edge_deadband_mps, 0.0)  # m/s, < 0: advancing faster than the deadband
        if v_adv == 0.0:
            return Fn
        age = (self.delay + 0.5) * dt + self.sensor_delay_s
        S_pred_mm = (S_m - self.edge_prediction * v_adv * age) * 1e3
        return Fn * self.model.forces(S_pred_mm)[0] / self.model.forces(S_m * 1e3)[0]

    def _cap_integral_scale(self) -> float:
        """The share of the normal error at the cap the position integral's pull-back takes: 1, or with the predicted
        cap gain 1 / cap_gain (the error there is the gain times the depth error: the pull-back wound during a cap's
        entry would be that many times larger, and it is held for the rest of the cap)."""
        return 1.0 / self.cap_gain if self.cap_gain_prediction > 0.0 else 1.0

    def _cap_predicted_depth_m(self, S_m: float, z: float, z_then: float, vz: float, dt: float) -> float:
        """The tool's depth when this cycle's command acts, m, as the limit's depth error with cap_gain takes it
        (cap_gain_prediction p): S_m + p ((z - z_then) + vz (delay + 1/2) dt), S_m the depth the reading says (the
        tool's at z_then, the reading's age ago), z and vz the encoders' position and velocity along n now. The
        surface is taken as still (its advance is the horizon's, in the limit itself)."""
        ahead = (self.delay + 0.5) * dt
        v_adv = min(-min(self.vs, 0.0), self.cap_gain_surface_mps)  # the advance, up to that speed
        surface = v_adv * (self.sensor_delay_s + self.surface_filter_delay_s + ahead)
        return S_m + self.cap_gain_prediction * ((z - z_then) + vz * ahead + surface)

    def _cap_fall_force(self, t: float, Fn: float, dt: float, w: float, Fn_comp: float,
                        q: tuple[float, float] | None = None) -> float:
        """The force J^T F compensates this cycle with release_cap_rate_N_per_s, N: Fn_comp, or while the force falls
        from the cap, max(Fn_comp + r (sensor_delay_s + (delay + 1/2) dt), 0), r (< 0) the rate of the reading's
        20 Hz mean (over the gap since the last reading): the fall carried on over the reading's age and the command's
        delay (on top of the delay compensation's, from the surface estimate, which lags the fall). A fall: r under
        -release_cap_rate_N_per_s, the path in charge (w < 1/2), armed by the limit in charge (w >= 1/2) since the
        last loss of contact or the mean's coming within release_cap_drop_N of the nominal. At a fall's first cycle
        (with the joint angles q) release_cap_integral_scale of the integral's push into the part is taken out.
        Updates the mean, its rate and the arming."""
        gap = t - self._cap_fall_t if self._cap_fall_mean is not None and t > self._cap_fall_t else dt
        if self._cap_fall_mean is None:
            self._cap_fall_mean = Fn
        before = self._cap_fall_mean
        self._cap_fall_mean += self._fall_alpha_mean * (Fn - before)
        self.cap_fall_rate_N_per_s = (self._cap_fall_mean - before) / gap
        self._cap_fall_t = t
        reg = self.registration
        F_nom = reg.F_nom if reg is not None else self.F_nd
        if self.zs is None or self._cap_fall_mean < F_nom + self.release_cap_drop_N:
            self._cap_fall_armed = False
        elif w >= 0.5:
            self._cap_fall_armed = True
        was = self.cap_falling
        self.cap_falling = (self._cap_fall_armed and w < 0.5
                            and -self.cap_fall_rate_N_per_s > self.release_cap_rate_N_per_s)
        if not self.cap_falling:
            return Fn_comp
        if not was and self.release_cap_integral_scale > 0.0 and q is not None:
            self.cap_fall_integral_taken_N = self._take_integral_push(q[0], q[1], self.release_cap_integral_scale)
        age = self.sensor_delay_s + (self.delay + 0.5) * dt
        return max(Fn_comp + self.cap_fall_rate_N_per_s * age, 0.0)

    def _shift(self, s, dt, z, vz, zd, vzd, Fn):
        if self.gear_compliance is None:
            out = self._shift_to(s, dt, z, vz, zd, vzd, Fn)
        else:
            self.release_m = self._release(s, Fn)
            self.advance_m = self._deflection_advance(s, Fn) if self.deflection_gain > 0.0 else 0.0
            # the path moved (the limit bounds the advanced path as it bounds the path)
            moved = self.release_m + self.advance_m
            dz, dv, a_ref, w, Fn_comp = self._shift_to(s, dt, z, vz, zd + moved, vzd, Fn)
            out = (dz + moved, dv, a_ref, w, Fn_comp)
        if self.release_rate_N_per_s is not None:
            self.falling = self._surface_falls(s.t, Fn, dt, out[3])
            if self.falling:  # J^T F (that fraction of it) left out: the gears' spring pulls the motors back
                out = (*out[:4], (1.0 - self.release_rate_fraction) * out[4])
            if self.falling and not self._was_falling and self.release_uncompensated_scale > 0.0:
                self._take_uncompensated_push(s)  # and the position loop's push for what is not compensated
            self._was_falling = self.falling
        if self.release_cap_rate_N_per_s is not None:
            out = (*out[:4], self._cap_fall_force(s.t, Fn, dt, out[3], out[4], (s.q1, s.q2)))
        return out

    def _shift_to(self, s, dt, z, vz, zd, vzd, Fn):
        """The shift of the normal reference from zd (the path, the pull-back included), as _shift returns it."""
        if self.ripple_gain > 0.0:
            self._ripple_margin(Fn, dt, s.t)
        z_then = self._z_at(s.t, z)
        Fn_s = Fn
        if self.surface_filter is not None:
            # the notched force while it is in contact too (its ringing after a force's step, a pit's edge, can take
            # it below the threshold while the reading is above it: there the reading as it is)
            Fn_s = self.surface_filter(Fn, 0.0)[0]
            if Fn_s <= self.contact_N:
                Fn_s = Fn
        if Fn > self.contact_N:
            S_m = self.model.depth_for_force(Fn_s) * 1e-3
            zs = z_then - S_m
            if self.zs is not None:
                gap = s.t - self._t_prev if self._t_prev is not None and s.t > self._t_prev else dt
                self.vs += self.alpha_v * ((zs - self.zs) / gap - self.vs)
            self.zs = zs
        else:
            self.zs, self.vs, S_m = None, 0.0, 0.0
        self._t_prev = s.t
        if self.cap_reg_rate > 0.0:
            self._cap_regulation(Fn, dt, zd)
        if self.zs is None:
            z_ref, w, v_lim = zd, 0.0, 0.0
        else:
            v_adv = min(self.vs, 0.0)
            z_lim = self.zs + v_adv * self.horizon_s + self.depth_cap_m
            if self.cap_gain != 1.0:
                S_err = S_m if self.cap_gain_prediction == 0.0 else self._cap_predicted_depth_m(S_m, z, z_then, vz, dt)
                e = self.depth_cap_m - S_err
                if self.cap_gain_recede_mps is not None and self.vs > self.cap_gain_recede_mps:
                    e = min(e, 0.0)  # the surface drops away: the gain does not push the tool after it
                z_lim += (self.cap_gain - 1.0) * e
            z_ref, w = _smooth_min(zd, z_lim, self.blend)
            v_lim = self.vs
        v_ref = (1.0 - w) * vzd + w * v_lim
        a_ref = 0.0 if self._prev_vref is None else (v_ref - self._prev_vref) / dt
        self._prev_vref = v_ref
        Fn_comp = Fn
        if self.tool_comp > 0.0 and self.zs is not None and w > 0.0:
            # at the cap: the force when this command acts, from the tool's own motion too (the stale J^T F
            # otherwise acts as a dashpot k_c T that slows the approach to the cap after a step)
            age = (self.delay + 0.5) * dt + self.sensor_delay_s
            S_pred_mm = max(S_m + self.tool_comp * (vz - self.vs) * age, 0.0) * 1e3
            Fn_at_cap = Fn * self.model.forces(S_pred_mm)[0] / self.model.forces(S_m * 1e3)[0]
            Fn_comp = w * Fn_at_cap + (1.0 - w) * Fn
        if self.edge_prediction > 0.0 and self.zs is not None and w > 0.0:
            Fn_comp += w * (self._edge_predicted_force(Fn, S_m, dt) - Fn)
        if self.delay_comp and self.zs is not None and w < 1.0:
            # the force when this command acts: depth grows with the tool's and the surface's relative motion
            # the force when this command acts, from the surface's motion only (the command is held over the
            # period after its delay: its mean age is delay + 1/2 periods). The part of the stale force due
            # to the tool's own motion is left in: it damps the tool like a dashpot k_c T (see analyze)
            S_pred_mm = max(S_m - self.vs * (self.delay + 0.5) * dt, 0.0) * 1e3
            Fn_pred = Fn * self.model.forces(S_pred_mm)[0] / self.model.forces(S_m * 1e3)[0]
            Fn_comp = (1.0 - w) * Fn_pred + w * Fn_comp
        return z_ref - zd, v_ref - vzd, a_ref, w, Fn_comp


def make_law(cfg: Config):
    """The law `control.law` names, built from its config section; the plant's delay and the control
    period come from `plant.command_delay_cycles` and `control.period_s`; the tare and the registration of a
    regulated nominal force (controller.calibration) from `control.tare` and `control.nominal_force_N`."""
    law = LAWS.get(cfg.control.law).factory(cfg)
    c = cfg.control
    tl = law.timeline
    shifted = isinstance(law, ShiftedReferenceLaw)  # the paper's law stays as written
    if shifted and any(c.friction_compensation_Nm):
        law.friction_Nm = c.friction_compensation_Nm
    if shifted and c.position_integral_rad_s > 0.0:
        law.ki = c.kp * c.position_integral_rad_s
        law.normal_mass_kg = _normal_mass(cfg)
        law.integral_limit_mps2 = c.position_integral_limit_N / law.normal_mass_kg
    ts = c.torque_scale
    if shifted and ts.enabled:
        law.torque_scale = TorqueScaleEstimate(
            period_s=c.period_s, initial_scale=ts.initial_scale, adapt=ts.adapt, time_constant_s=ts.time_constant_s,
            lowpass_hz=ts.lowpass_hz, min_excitation_Nm=ts.min_excitation_Nm, contact_N=ts.contact_N,
            min_speed_radps=ts.min_speed_radps, max_speed_radps=ts.max_speed_radps, rate_per_s=ts.rate_per_s,
            max_error_pct=ts.max_error_pct, force_compensation_fraction=ts.force_compensation_fraction)
    if not isinstance(law, PathLaw):  # a law of its own making: no calibration to fit it with
        return law
    t = c.tare
    law.tare = ForceTare(tl, enabled=t.enabled, start_s=t.start_s, window_s=t.window_s, clearance_mm=t.clearance_mm)
    if c.nominal_force_N is not None:
        r = c.registration
        model = ContactParams.from_config(cfg.contact_model(), cfg.workpiece.feed_speed_mps)
        law.registration = NominalForceRegistration(
            tl, model, nominal_force_N=c.nominal_force_N, lead_in_mm=r.lead_in_mm, standoff_mm=r.standoff_mm,
            search_speed_mm_s=r.search_speed_mm_s, touch_rate_hz=r.touch_rate_hz,
            drift_time_constant_s=r.drift_time_constant_s, drift_band_N=r.drift_band_N,
            max_offset_mm=r.max_offset_mm, contact_window_mm=r.contact_window_mm,
            measured_stiffness=r.measured_stiffness, drift_rate_mm_s=r.drift_rate_mm_s,
            drift_rate_time_constant_s=r.drift_rate_time_constant_s, drift_rate_max_mm_s=r.drift_rate_max_mm_s,
            late_search_mm=r.late_search_mm, late_search_speed_mm_s=r.late_search_speed_mm_s,
            late_window_mm=r.late_window_mm, drift_rate_contact_fraction=r.drift_rate_contact_fraction,
            drift_backoff_max_mm_s=r.drift_backoff_max_mm_s)
        if shifted:
            law.handover_integral_fraction = r.handover_integral_fraction
            law.air_integral_hold = r.air_integral_hold and law.ki > 0.0
            if r.light_contact_integral_hold_N is not None:
                law.light_contact_hold_N = tuple(r.light_contact_integral_hold_N)
            if r.handover_integral_bleed_per_s is not None and law.ki > 0.0:
                law.bleed_per_s = r.handover_integral_bleed_per_s
                law.bleed_s = r.handover_integral_bleed_s
                law.bleed_band_N = tuple(r.handover_integral_bleed_band_N)
                law.bleed_restore_s = r.handover_integral_bleed_restore_s
            law.feature_hold_over_N = r.feature_integral_hold_N
            law.feature_hold_max_s = r.feature_integral_hold_max_s
            if r.touch_integral_push_N is not None and law.ki > 0.0:
                law.touch_push_limit_mps2 = r.touch_integral_push_N / _normal_mass(cfg)
        law.touch_off = make_touch_off(cfg, law, tl, model)
    return law


def make_touch_off(cfg: Config, law, timeline: Timeline, model: ContactParams) -> TouchOff | None:
    """control.touch_off's search before the first pass; None when it is off."""
    to = cfg.control.touch_off
    if not to.enabled or not timeline.pre_scan_mm:
        return None
    c = cfg.control
    hold_s = c.tare.start_s + c.tare.window_s if c.tare.enabled else 0.0
    from hil_core.arm import inverse_kinematics

    # the arm's deflection along n per N at the desired pose (the gears' as identified), under the cut's tangential
    # proportion as the controller's contact model has it at the nominal force (the sign: the wheel's direction)
    compliance = 0.0
    if getattr(law, "gear_compliance", None) is not None:
        Fn, Ft = model.forces(model.depth_for_force(c.nominal_force_N))
        learnt, law._ft_ratio = law._ft_ratio, cfg.contact_model().tangential_sign * Ft / Fn
        compliance = law.tool_compliance_m_per_N(*inverse_kinematics(law.arm, c.desired.x_m, c.desired.y_m,
                                                                     c.desired.elbow))
        law._ft_ratio = learnt
    return TouchOff(timeline, model, nominal_force_N=c.nominal_force_N, standoff_mm=to.standoff_mm,
                    speed_mm_s=to.speed_mm_s, threshold_N=to.threshold_N, max_travel_mm=to.max_travel_mm,
                    retract_speed_mm_s=to.retract_speed_mm_s, clearance_mm=to.clearance_mm,
                    sensor_delay_s=plant_sensor_delay_s(cfg), hold_s=hold_s, compliance_m_per_N=compliance)


def _normal_mass(cfg: Config) -> float:
    from hil_core.arm import inverse_kinematics, normal_effective_mass

    arm, d = cfg.nominal_arm().params(), cfg.control.desired
    q1, q2 = inverse_kinematics(arm, d.x_m, d.y_m, d.elbow)
    return normal_effective_mass(arm, cfg.workpiece.surface.frame(), q1, q2)


def sensor_delay_s(cfg: Config) -> float:
    """How old the force reading is for the force_limit law, s: control.force_limit.sensor_delay_s, or (null)
    what the sensor's data sheet says (plant_sensor_delay_s)."""
    f = cfg.control.force_limit
    return f.sensor_delay_s if f.sensor_delay_s is not None else plant_sensor_delay_s(cfg)


def plant_sensor_delay_s(cfg: Config) -> float:
    """The age of the plant's force reading at low frequency, s, from its sensor section: the latency, half a
    sample of the sensor's own sample-and-hold beyond the control period's, and the group delay of its
    filter (first order 1/wc, 2nd-order Butterworth sqrt(2)/wc)."""
    sc = cfg.plant.sensor
    delay = float(getattr(sc, "latency_s", 0.0) or 0.0)
    fs = getattr(sc, "sample_rate_hz", None)
    if fs:
        delay += max(0.5 / fs - 0.5 * cfg.control.period_s, 0.0)
    fc = sc.lowpass_hz
    if fc:
        order = int(getattr(sc, "lowpass_order", 1) or 1)
        delay += (1.0 if order == 1 else math.sqrt(2.0)) / (2.0 * math.pi * fc)
    return delay


# ---- the laws' sections and registrations --------------------------------------------------------------


class AdmittanceConfig(Section):
    """`control.law: admittance`: the industrial baseline. Position control along the path; above F_nmax
    a PI force loop shifts the normal position reference back (admittance), with anti-windup."""

    kp_m_per_N: float = Field(2.0e-6, ge=0.0, le=1e-2, description="m/N, proportional shift of the reference "
                              "per N of force error")
    ki_m_per_Ns: float = Field(3.0e-4, ge=0.0, le=1.0, description="m/(N s), integral gain of the force loop")
    max_shift_mm: float = Field(2.0, gt=0.0, le=100.0, description="mm, anti-windup: the reference moves back by "
                                "at most this much (and never forward of the path)")


class ForceLimitConfig(Section):
    """`control.law: force_limit`: position control along the path, the normal reference bounded so the
    force cannot pass F_nmax: surface estimated from the measured force (inverse contact model) plus
    the tool position, predicted across the known command delay, smooth minimum with the path."""

    blend_mm: float = Field(0.02, ge=0.0, le=10.0, description="mm, width of the smooth minimum between the "
                            "path and the force limit (0 = a hard min)")
    horizon_extra_cycles: float = Field(1.0, ge=0.0, le=50.0, description="control periods predicted beyond "
                                        "plant.command_delay_cycles (an advancing surface only)")
    surface_velocity_hz: float = Field(100.0, gt=0.0, le=1e5, description="Hz, first-order filter on the "
                                       "estimated surface velocity")
    contact_threshold_N: float = Field(2.0, ge=0.0, le=1e4, description="N, below this measured Fn the surface "
                                       "position is unknown (no contact)")
    margin_N: float = Field(0.0, ge=0.0, le=1e4, description="N, the limit is placed at F_nmax - margin_N")
    delay_compensation: bool = Field(True, description="predict J^T F across the command delay while the path "
                                     "(not the limit) is in charge")
    sensor_delay_s: float | None = Field(None, ge=0.0, le=0.1, description="s, the force reading's age (latency "
                                         "+ filter group delay): the surface is estimated from the tool position "
                                         "that long ago; null = from the plant's sensor section (its data sheet)")
    tool_motion_compensation: float = Field(0.0, ge=0.0, le=1.5, description="-, at the cap J^T F is predicted "
                                            "across the delays from the tool's own motion by this fraction "
                                            "(0 = the measured force: a dashpot k_c T)")
    cap_edge_prediction: float = Field(0.0, ge=0.0, le=1.5, description="-, at the cap J^T F is predicted across "
                                       "the reading's whole age (sensor chain + command delay) from the surface's "
                                       "advance faster than cap_edge_deadband_mm_s, times this (0 = off): a step's "
                                       "edge then does not throw the tool back past the limit")
    cap_edge_deadband_mm_s: float = Field(10.0, ge=0.0, le=1000.0, description="mm/s, with cap_edge_prediction: "
                                          "only the surface's advance beyond this is predicted (a lump's flank "
                                          "slower than it keeps the stale J^T F's push back)")
    hold_integral_at_cap: bool = Field(True, description="with control.position_integral_rad_s: while the "
                                       "limit is in charge the integral along n only pulls back, never pushes in")
    ripple_margin_gain: float = Field(0.0, ge=0.0, le=10.0, description="-, the limit this times the force's "
                                      "measured relative ripple (rms about its 10 Hz mean, the path in charge) x "
                                      "F_nmax under F_nmax, at least margin_N; 0 = margin_N only")
    ripple_decay_s: float = Field(1.0, gt=0.0, le=100.0, description="s, the ripple rms forgets its samples over "
                                  "this time constant")
    ripple_periodic: bool = Field(False, description="with ripple_margin_gain: the ripple's rms from the reading's "
                                  "periodic part only, its components at the spindle's frequency (plant.process."
                                  "spindle_speed_hz, or the wheel speed over its circumference) and its harmonics, "
                                  "by synchronous demodulation: a feature's flank is not ripple; false = all of the "
                                  "excursion about the 10 Hz mean")
    ripple_harmonics: int = Field(2, ge=1, le=4, description="-, with ripple_periodic: the spindle's frequency "
                                  "times 1..this many (those below the control rate's Nyquist)")
    integral_push_limit_N: float | None = Field(None, gt=0.0, le=1e4, description="N, with control."
                                                "position_integral_rad_s: the integral's push into the part (along "
                                                "n) at most this, pulling back up to position_integral_limit_N; "
                                                "null: position_integral_limit_N both ways")
    gear_stiffness_Nm_per_rad: tuple[Annotated[float, Field(gt=0.0, le=1e9)],
                                     Annotated[float, Field(gt=0.0, le=1e9)]] | None = Field(
        None, description="Nm/rad, (joint 1, joint 2) the gears' stiffness as identified: as the measured force falls "
        "below release_below_N the path is pulled back by the tool's deflection at the nominal force (n^T J K^-1 J^T "
        "F), which the motor-side encoders do not see, so that over a pit the tool does not spring past the level "
        "the flat was cut to; needs control.nominal_force_N; null = off")
    release_below_N: float = Field(10.0, gt=0.0, le=1e4, description="N, with gear_stiffness_Nm_per_rad: the "
                                   "pull-back ramps in from 0 at this measured force to all of it at 0 N; below "
                                   "control.nominal_force_N")
    release_scale: float = Field(1.0, ge=0.0, le=1.0, description="-, with gear_stiffness_Nm_per_rad: the path is "
                                 "pulled back by this fraction of the tool's deflection at the nominal force (1 = "
                                 "all of it: the far wall met at the flat's level; 0 = none)")
    release_rate_N_per_s: float | None = Field(None, gt=0.0, le=1e7, description="N/s: while the measured normal "
                                               "force falls faster than this (low-passed at "
                                               "release_rate_lowpass_hz), under the nominal by release_rate_below_N "
                                               "and under its own 20 Hz mean by release_rate_drop_N, the path in "
                                               "charge, that mean over the nominal less release_rate_drop_N for "
                                               "0.15 s before (not over halfway to the cap, no loss of contact, the "
                                               "limit out of charge since), J^T F is left out, so the gears' wound "
                                               "spring pulls the motors back where the surface drops away (a pit's "
                                               "near wall) instead of the stale reading pushing them in; needs "
                                               "control.nominal_force_N; null = off")
    release_rate_lowpass_hz: float = Field(400.0, gt=0.0, le=1e5, description="Hz, with release_rate_N_per_s: the "
                                           "first-order low-pass on the measured force's rate")
    release_rate_below_N: float = Field(2.0, ge=0.0, le=1e4, description="N, with release_rate_N_per_s: only with "
                                        "the measured force at least this far under the nominal")
    release_rate_drop_N: float = Field(5.0, ge=0.0, le=1e4, description="N, with release_rate_N_per_s: only with the "
                                       "measured force at least this far under its own 20 Hz mean (a fall from a "
                                       "loaded contact)")
    release_rate_fraction: float = Field(1.0, gt=0.0, le=1.0, description="-, with release_rate_N_per_s: the "
                                         "fraction of J^T F left out while the surface drops away (1 = all of it)")
    release_uncompensated_scale: float = Field(0.0, ge=0.0, le=1.0, description="-, with release_rate_N_per_s, "
                                               "control.position_integral_rad_s and control.torque_scale."
                                               "force_compensation_fraction f < 1: at a detected fall's first cycle "
                                               "this fraction of (1 - f) F_nom, the push the position integral "
                                               "carries along n for the contact force J^T F leaves out, is taken "
                                               "out of it at once (at most all of its push in); 0 = off")
    release_cap_rate_N_per_s: float | None = Field(None, gt=0.0, le=1e7, description="N/s: a fall from the cap "
                                                   "(a feature the cap bounds running off the part): while the "
                                                   "reading's 20 Hz mean falls faster than this with the path in "
                                                   "charge, the limit in charge before (since the last loss of "
                                                   "contact or that mean's coming within release_cap_drop_N of the "
                                                   "nominal), the force J^T F compensates is lowered by that rate "
                                                   "times the reading's age and the command's delay (at least to 0), "
                                                   "not the stale reading's; needs control.nominal_force_N; "
                                                   "null = off")
    release_cap_integral_scale: float = Field(0.0, ge=0.0, le=1.0, description="-, with release_cap_rate_N_per_s "
                                              "and control.position_integral_rad_s: at a fall from the cap's first "
                                              "cycle this fraction of the position integral's push along n into "
                                              "the part is taken out of it; 0 = off")
    release_cap_drop_N: float = Field(8.0, ge=0.0, le=1e4, description="N, with release_cap_rate_N_per_s: disarmed "
                                      "once the 20 Hz mean is within this of the nominal (back on the flat)")
    release_ramp_s: float | None = Field(None, gt=0.0, le=10.0, description="s, with gear_stiffness_Nm_per_rad: "
                                         "the pull-back is scaled by how long the force has been under "
                                         "release_below_N this time over this (at most 1): all of it over a pit, "
                                         "little in the few-ms dips of a light contact's ringing; null = all of it "
                                         "at once")
    deflection_compensation: float = Field(0.0, ge=0.0, le=1.5, description="-, with gear_stiffness_Nm_per_rad: "
                                           "the path is moved into the part by this fraction of the tool's "
                                           "deflection under the measured force's excess over the nominal (n^T J "
                                           "K^-1 J^T (n + r t) (Fn - F_nom)), which the motor-side encoders do not "
                                           "see, once the part is registered; 0 = off")
    deflection_max_excess_N: float = Field(20.0, gt=0.0, le=1e4, description="N, with deflection_compensation: at "
                                           "most this much of the force over the nominal is counted")
    cap_gain: float = Field(1.0, ge=1.0, le=10.0, description="-, the limit's depth error (depth at F_nmax less "
                            "the measured depth) taken this many times: the position loop's stiffness along n this "
                            "many times at the cap only (1 = as the depth says)")
    cap_gain_prediction: float = Field(0.0, ge=0.0, le=1.5, description="-, with cap_gain > 1: the depth in the "
                                       "limit's depth error predicted to when this command acts (a Smith "
                                       "predictor): the measured depth plus this times the tool's own motion "
                                       "since the reading's time (sensor_delay_s) and over the command's delay "
                                       "(its velocity x (command_delay_cycles + 1/2) periods); 0 = the measured "
                                       "depth, as old as the reading")
    cap_gain_surface_mm_s: float = Field(0.0, ge=0.0, le=1000.0, description="mm/s, with cap_gain_prediction: the "
                                         "surface's estimated advance up to this speed, over the same age, added to "
                                         "the predicted depth (one-sided, as the limit's); 0 = off")
    cap_gain_recede_mm_s: float | None = Field(None, ge=0.0, le=1000.0, description="mm/s, with cap_gain > 1: "
                                               "while the estimated surface recedes faster than this (a lump's far "
                                               "flank, the part's end) the gain only pulls the tool back, it does "
                                               "not push it after the surface; null = off")
    horizon_includes_sensor_delay: bool = Field(False, description="the advancing surface predicted across the "
                                                "force reading's age (sensor_delay_s) as well as the command delay")
    cap_regulation_per_s: float = Field(0.0, ge=0.0, le=100.0, description="1/s, the cap's own regulation: while the "
                                        "limit is in charge its force reference is moved by this times the "
                                        "low-passed force error (F_nmax - margin less the mean force) per second, so "
                                        "the cap settles at its limit whatever pushes the tool; 0 = off")
    cap_regulation_lowpass_hz: float = Field(10.0, gt=0.0, le=1000.0, description="Hz, the corner of the low-pass "
                                             "(two first-order stages) of the force the cap's regulation compares "
                                             "with the limit; below the spindle's frequency, so the ripple stays out")
    cap_regulation_push_N: float = Field(40.0, ge=0.0, le=1e4, description="N, the cap's regulation moves the "
                                         "limit's force reference at most this much above F_nmax - margin")
    cap_regulation_pull_N: float = Field(0.0, ge=0.0, le=1e4, description="N, and at most this much below it "
                                         "(0 = it only makes up a cap that holds too little)")
    cap_regulation_back_per_s: float | None = Field(None, ge=0.0, le=1000.0, description="1/s, the rate at which a "
                                                    "mean force over the limit takes the correction back (wherever "
                                                    "the limit is in charge or not); null = cap_regulation_per_s")
    cap_regulation_after_s: float = Field(0.0, ge=0.0, le=10.0, description="s, the cap's regulation builds only "
                                          "once the limit has been in charge this long (the approach to the cap is "
                                          "not wound in)")
    cap_regulation_carry: float = Field(0.0, ge=0.0, le=1.5, description="-, with cap_regulation_per_s: the "
                                        "correction a cap settled to is carried to the next cap: from the limit's "
                                        "taking charge until its mean first goes over the limit the correction is at "
                                        "least this times it; 0 = off (each cap winds it in afresh)")
    cap_regulation_learned_N: float = Field(0.0, ge=0.0, le=1e4, description="N, with cap_regulation_carry: the "
                                            "carried correction at the run's start (what this cell's caps settled "
                                            "to on an earlier part); 0 = nothing learnt yet")
    cap_regulation_carry_gain: float = Field(1.0, gt=0.0, le=1.0, description="-, how much of each cap's settled "
                                             "correction the carried value takes up (1 = the last cap's, less: an "
                                             "average over caps)")
    force_lowpass_hz: float | None = Field(None, gt=0.0, le=1e4, description="Hz, the law's own low-pass on the "
                                           "F/T reading (its group delay is added to the reading's age); null: none")
    force_lowpass_order: Literal[1, 2] = Field(2, description="1: first-order; 2: 2nd-order Butterworth")
    notch_spindle: bool = Field(False, description="a notch on the F/T reading at the spindle's frequency "
                                "(plant.process.spindle_speed_hz, or the wheel speed over its circumference)")
    notch_hz: float | None = Field(None, gt=0.0, le=1e4, description="Hz, a notch at this frequency; null: at the "
                                   "spindle's when notch_spindle, else none")
    notch_harmonics: int = Field(2, ge=1, le=4, description="notches at 1..this many times the notch frequency "
                                 "(those below the control rate's Nyquist)")
    notch_q: float = Field(2.0, gt=0.1, le=100.0, description="-, the notch's quality factor (-3 dB width f / q)")
    surface_notch_spindle: bool = Field(False, description="the surface estimate (where the limit is placed) from the "
                                        "reading notched at the spindle's frequency and its harmonics "
                                        "(notch_harmonics, notch_q), paired with the tool position as old as the "
                                        "notch's group delay; J^T F keeps the unfiltered reading")
    spindle_cancel: bool = Field(False, description="the spindle's periodic force cancelled by an adaptive "
                                 "feedforward along n at its frequency and harmonics, learnt by LMS from the "
                                 "reading in contact (controller/spindle_cancel.py)")
    spindle_cancel_frequency_hz: float | None = Field(None, gt=0.0, le=1e4, description="Hz, with spindle_cancel: "
                                                      "the frequency cancelled; null: the spindle's (plant.process."
                                                      "spindle_speed_hz, or the wheel speed over its circumference)")
    spindle_cancel_harmonics: int = Field(2, ge=1, le=2, description="-, with spindle_cancel: the frequency times "
                                          "1..this many (those below the control rate's Nyquist)")
    spindle_cancel_gain_per_s: float = Field(20.0, gt=0.0, le=1000.0, description="1/s, with spindle_cancel: the "
                                             "LMS rate (the cancellation's time constant is 1 / this with the "
                                             "path identified exactly)")
    spindle_cancel_path_gain: tuple[Annotated[float, Field(gt=0.0, le=1e3)],
                                    Annotated[float, Field(gt=0.0, le=1e3)]] = (
        Field((1.0, 1.0), description="N/N, with spindle_cancel: the path's gain at 1x and 2x the frequency, from "
              "the normal force commanded to the one measured (tools/spindle_path.py identifies it)"))
    spindle_cancel_path_phase_deg: tuple[Annotated[float, Field(ge=-720.0, le=720.0)],
                                         Annotated[float, Field(ge=-720.0, le=720.0)]] = (
        Field((0.0, 0.0), description="deg, with spindle_cancel: the path's phase lag at 1x and 2x the frequency "
              "(the LMS converges while it is within 90 deg of the true one)"))
    spindle_cancel_at_cap_only: bool = Field(False, description="with spindle_cancel: the command only where the "
                                             "limit is in charge (times its engagement), learnt there only; on the "
                                             "path the tool's motion against the ripple would cut below the path")
    spindle_cancel_excursion_max_pct: float | None = Field(None, gt=0.0, le=1000.0, description="%, with "
                                                           "spindle_cancel: a reading further than this from its "
                                                           "10 Hz mean is a transient and not learnt from; null: "
                                                           "every reading in contact")
    spindle_cancel_max_pct: float = Field(20.0, gt=0.0, le=100.0, description="%, with spindle_cancel: each "
                                          "harmonic's command at most this of the measured mean force")


def _common(cfg: Config):
    from hil_core.scenario import Timeline

    c = cfg.control
    return (cfg.nominal_arm().params(), cfg.workpiece.surface.frame(), Timeline.from_config(cfg)), dict(
        kp=c.kp, kv=c.kv, F_nmax=c.F_nmax_N, F_nd=cfg.F_nd_N)


def _make_admittance(cfg: Config) -> AdmittanceLaw:
    a = cfg.control.admittance
    args, common = _common(cfg)
    return AdmittanceLaw(*args, kf_p=a.kp_m_per_N, kf_i=a.ki_m_per_Ns, max_shift_m=a.max_shift_mm * 1e-3, **common)


def _make_force_limit(cfg: Config) -> ForceLimitLaw:
    c, f = cfg.control, cfg.control.force_limit
    args, common = _common(cfg)
    model = ContactParams.from_config(cfg.contact_model(), cfg.workpiece.feed_speed_mps)
    law = ForceLimitLaw(
        *args, model=model, delay_cycles=cfg.plant.command_delay_cycles, period_s=c.period_s,
        blend_m=f.blend_mm * 1e-3, horizon_extra_cycles=f.horizon_extra_cycles,
        surface_velocity_hz=f.surface_velocity_hz, contact_threshold_N=f.contact_threshold_N,
        margin_N=f.margin_N, delay_compensation=f.delay_compensation, sensor_delay_s=sensor_delay_s(cfg),
        tool_motion_compensation=f.tool_motion_compensation,
        force_filter=ForceFilter.from_config(f, c.period_s, spindle_hz(cfg)),
        hold_normal_integral=f.hold_integral_at_cap, ripple_margin_gain=f.ripple_margin_gain,
        ripple_decay_s=f.ripple_decay_s, horizon_includes_sensor_delay=f.horizon_includes_sensor_delay,
        cap_gain=f.cap_gain, cap_regulation_per_s=f.cap_regulation_per_s,
        cap_regulation_lowpass_hz=f.cap_regulation_lowpass_hz, cap_regulation_push_N=f.cap_regulation_push_N,
        cap_regulation_pull_N=f.cap_regulation_pull_N, cap_regulation_back_per_s=f.cap_regulation_back_per_s,
        cap_regulation_after_s=f.cap_regulation_after_s,
        ripple_spindle_hz=spindle_hz(cfg) if f.ripple_periodic else None,
        ripple_harmonics=_harmonics_below_nyquist(spindle_hz(cfg), f.ripple_harmonics, c.period_s),
        surface_filter=ForceFilter.spindle_notch(f, c.period_s, spindle_hz(cfg)) if f.surface_notch_spindle else None,
        **common)
    law.edge_prediction = f.cap_edge_prediction
    law.cap_gain_prediction = f.cap_gain_prediction
    law.cap_gain_surface_mps = f.cap_gain_surface_mm_s * 1e-3
    law.cap_gain_recede_mps = None if f.cap_gain_recede_mm_s is None else f.cap_gain_recede_mm_s * 1e-3
    law.cap_carry, law.cap_carry_gain = f.cap_regulation_carry, f.cap_regulation_carry_gain
    law.cap_learned_N = f.cap_regulation_learned_N
    law.edge_deadband_mps = f.cap_edge_deadband_mm_s * 1e-3
    if f.integral_push_limit_N is not None:
        law.integral_push_limit_mps2 = f.integral_push_limit_N / _normal_mass(cfg)
    if f.gear_stiffness_Nm_per_rad is not None:
        law.gear_compliance = (1.0 / f.gear_stiffness_Nm_per_rad[0], 1.0 / f.gear_stiffness_Nm_per_rad[1])
        law.release_below_N = f.release_below_N
        law.release_scale = f.release_scale
        law.release_ramp_s = f.release_ramp_s
        law.deflection_gain = f.deflection_compensation
        law.deflection_max_excess_N = f.deflection_max_excess_N
    if f.spindle_cancel:
        hz = f.spindle_cancel_frequency_hz if f.spindle_cancel_frequency_hz is not None else spindle_hz(cfg)
        n = _harmonics_below_nyquist(hz, f.spindle_cancel_harmonics, c.period_s)
        if n > 0:
            law.spindle_cancel = SpindleCancel(
                hz, c.period_s, n, f.spindle_cancel_gain_per_s, f.spindle_cancel_path_gain,
                f.spindle_cancel_path_phase_deg, f.spindle_cancel_max_pct / 100.0, f.contact_threshold_N,
                excursion_max=(math.inf if f.spindle_cancel_excursion_max_pct is None
                               else f.spindle_cancel_excursion_max_pct / 100.0))
            law.spindle_cancel_at_cap_only = f.spindle_cancel_at_cap_only
    law.release_cap_rate_N_per_s = f.release_cap_rate_N_per_s
    law.release_cap_drop_N = f.release_cap_drop_N
    law.release_cap_integral_scale = f.release_cap_integral_scale
    if f.release_rate_N_per_s is not None:
        law.release_rate_N_per_s = f.release_rate_N_per_s
        law.release_rate_alpha = 1.0 - math.exp(-2.0 * math.pi * f.release_rate_lowpass_hz * c.period_s)
        law.release_rate_below_N = f.release_rate_below_N
        law.release_rate_drop_N = f.release_rate_drop_N
        law.release_rate_fraction = f.release_rate_fraction
        law.release_uncompensated_scale = f.release_uncompensated_scale
    return law


def _harmonics_below_nyquist(f_hz: float, n: int, period_s: float) -> int:
    """How many of f, 2f, ... n f lie below the control rate's Nyquist frequency (0: the reading cannot show the
    spindle's force, the periodic ripple reads 0 and margin_N stands)."""
    return max(0, min(n, int(0.5 / period_s / f_hz - 1e-9)))


def spindle_hz(cfg: Config) -> float:
    """The wheel's revolution frequency, Hz: what a cell commands its spindle to (plant.process.spindle_speed_hz,
    or the grinding section's wheel speed over its circumference)."""
    f = cfg.plant.process.spindle_speed_hz
    if f is None:
        g = cfg.grinding
        f = g.wheel_speed_mps / (math.pi * g.wheel_diameter_mm * 1e-3)
    return f


LAWS.register("paper", factory=HybridForceLaw.from_config, plot_label="kn",
              plot_title=lambda cfg: f", kn = {cfg.control.kn:g}",
              description="the paper's adaptive hybrid position/force law (eqs. 8-11, the switch of eq. 16)")
LAWS.register("admittance", section=AdmittanceConfig, factory=_make_admittance,
              analysis="grind.analyze:admittance_at_cap", analysis_report="grind.analyze:admittance_report",
              description="position control; above F_nmax a PI force loop shifts the reference back")
LAWS.register("force_limit", section=ForceLimitConfig, factory=_make_force_limit,
              analysis="grind.analyze:force_limit_at_cap", analysis_report="grind.analyze:force_limit_report",
              description="position control with the normal reference bounded so Fn cannot pass F_nmax")
