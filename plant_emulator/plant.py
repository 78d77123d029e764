"""The emulated hardware: the arm's true dynamics in contact with the grinding process.

MuJoCo-style split: `PlantModel` holds immutable parameters, `PlantData` the mutable state, and
`step(model, data, tau, n)` advances n physics sub-steps under a zero-order-hold torque. The same
step runs in the offline lockstep simulator and in the real-time emulator daemon.

Dynamics (eq. 1 with the contact force): M(q) qdd + h(q, qd) = tau - J^T F, where F is the force the
tool exerts on the workpiece (world frame). Integrated with semi-implicit Euler at the physics rate.
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass

from hil_core.arm import ArmParams, SurfaceFrame, forward_kinematics, inverse_kinematics
from hil_core.config import Config
from hil_core.scenario import PartCoordinates, Timeline
from hil_core.workpiece import AIR_MM, Workpiece
from plant_emulator.contact import ContactParams


@dataclass(frozen=True, slots=True)
class PlantModel:
    arm: ArmParams
    frame: SurfaceFrame
    contact: ContactParams
    timeline: Timeline
    surface_x0: float  # a point of the nominal surface line, m
    surface_y0: float
    s_origin_mm: float  # tangential coordinate (world) of s = 0 at the start of a pass
    dt: float  # physics sub-step, s
    substeps: int  # sub-steps per control period
    tau_max: float
    part_feed: bool
    tangential_sign: float
    # sensor model
    bias_x: float
    bias_y: float
    noise_std: float
    lowpass_alpha: float  # 1 = no filtering
    seed: int
    part: PartCoordinates  # s_mm and tool height, as the controller computes them (step() inlines them)

    @classmethod
    def from_config(cls, cfg: Config) -> "PlantModel":
        frame = cfg.workpiece.surface.frame()
        part = PartCoordinates.from_config(cfg)
        Ts = cfg.control.period_s
        fc = cfg.plant.sensor.lowpass_hz
        alpha = 1.0 if fc is None else 1.0 - math.exp(-2.0 * math.pi * fc * Ts)
        return cls(
            arm=cfg.arm.params(), frame=frame,
            contact=ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps),
            timeline=Timeline.from_config(cfg), surface_x0=part.x0, surface_y0=part.y0, s_origin_mm=part.s_origin_mm,
            dt=Ts / cfg.substeps, substeps=cfg.substeps, tau_max=cfg.arm.tau_max_Nm,
            part_feed=cfg.workpiece.feed == "workpiece", tangential_sign=float(cfg.grinding.tangential_sign),
            bias_x=cfg.plant.sensor.bias_N[0], bias_y=cfg.plant.sensor.bias_N[1],
            noise_std=cfg.plant.sensor.noise_std_N, lowpass_alpha=alpha, seed=cfg.plant.sensor.seed,
            part=part,
        )


class PlantData:
    """Mutable plant state."""

    __slots__ = (
        "q1", "q2", "qd1", "qd2", "t", "k", "pass_index", "workpiece", "Fn", "Ft", "Fx", "Fy", "Sn_mm",
        "h_surface_mm", "s_mm", "fn_peak", "last_index", "meas_x", "meas_y", "rng", "tau1", "tau2",
    )

    def __init__(self, model: PlantModel, cfg: Config):
        d = cfg.control.desired
        self.q1, self.q2 = inverse_kinematics(model.arm, d.x_m, d.y_m, d.elbow)
        self.qd1 = self.qd2 = 0.0
        self.t = 0.0
        self.k = 0  # sub-steps taken; t = k * dt exactly, without accumulated rounding
        self.pass_index = 0
        self.workpiece = Workpiece(cfg.workpiece)
        self.Fn = self.Ft = self.Fx = self.Fy = 0.0
        self.Sn_mm = 0.0
        self.h_surface_mm = 0.0
        self.s_mm = 0.0  # tool position along the part
        self.fn_peak = 0.0  # largest Fn inside the last step() (between two samples)
        self.last_index = None
        self.meas_x = self.meas_y = 0.0
        self.rng = random.Random(model.seed)
        self.tau1 = self.tau2 = 0.0
        evaluate_contact(model, self)


def evaluate_contact(model: PlantModel, data: PlantData) -> None:
    """Contact force at the current state without advancing time (the initial sample)."""
    x, y = forward_kinematics(model.arm, data.q1, data.q2)
    f = model.frame
    s = model.part.s_mm(x, y, data.t)
    data.s_mm = s
    data.h_surface_mm = data.workpiece.height_before(s)
    data.Sn_mm = max(data.h_surface_mm - tool_height_mm(model, x, y), 0.0)
    data.Fn, data.Ft = model.contact.forces(data.Sn_mm)
    data.Ft *= model.tangential_sign
    data.Fx = data.Fn * f.nx + data.Ft * f.tx
    data.Fy = data.Fn * f.ny + data.Ft * f.ty
    data.fn_peak = data.Fn


def tool_position(model: PlantModel, data: PlantData) -> tuple[float, float]:
    return forward_kinematics(model.arm, data.q1, data.q2)


def tool_height_mm(model: PlantModel, x: float, y: float) -> float:
    """Distance of the tool point in front of the nominal surface line, mm."""
    return model.part.height_mm(x, y)


def step(model: PlantModel, data: PlantData, tau1: float, tau2: float, n: int | None = None) -> None:
    """Advance `n` physics sub-steps (default: one control period) holding (tau1, tau2)."""
    if n is None:
        n = model.substeps
    tm = model.tau_max
    tau1 = tm if tau1 > tm else (-tm if tau1 < -tm else tau1)
    tau2 = tm if tau2 > tm else (-tm if tau2 < -tm else tau2)
    data.tau1, data.tau2 = tau1, tau2

    # hoist everything the loop touches into locals (CPython: ~2x faster than attribute access)
    p = model.arm
    l1, l2 = p.l1, p.l2
    m2l1lc2 = p.m2 * p.l1 * p.lc2
    m22 = p.m2 * p.lc2 * p.lc2 + p.I2
    m11c = p.m1 * p.lc1 * p.lc1 + p.I1 + p.m2 * p.l1 * p.l1 + m22
    g_a = p.m1 * p.lc1 + p.m2 * p.l1
    m2lc2 = p.m2 * p.lc2
    gx, gy, b1, b2 = p.gx, p.gy, p.b1, p.b2
    nx, ny = model.frame.nx, model.frame.ny
    tx, ty = -ny, nx
    sx0, sy0 = model.surface_x0, model.surface_y0
    A, B, At, Bt = model.contact.A, model.contact.B, model.contact.At, model.contact.Bt
    tsign = model.tangential_sign
    dt = model.dt
    wp = data.workpiece
    before, after = wp.before, wp.after
    inv_ds = 1.0 / wp.ds_mm
    s0_wp = wp.s0_mm
    n_last = wp.n - 1
    tl = model.timeline
    s_origin = model.s_origin_mm
    part_feed = model.part_feed
    sin, cos, sqrt, floor = math.sin, math.cos, math.sqrt, math.floor

    q1, q2, qd1, qd2 = data.q1, data.q2, data.qd1, data.qd2
    k = data.k
    last_index = data.last_index
    fn_peak = 0.0
    Fn = Ft = Fx = Fy = Sn = 0.0
    hs = AIR_MM

    # pass boundaries are handled at control-period granularity
    t0 = k * dt
    k_pass, _ = tl.phase(t0)
    if k_pass != data.pass_index:
        data.pass_index = k_pass
        wp.start_pass()
        before, after = wp.before, wp.after
        last_index = None
    if part_feed:
        scan = tl.scan_mm(t0)  # the part's travel so far in this pass, mm
        dscan = 0.0 if t0 >= tl.total_s else tl.feed_speed_mps * 1e3 * dt
    else:
        scan, dscan = -tl.lead_mm, 0.0  # the tool's own displacement carries the scan

    for _ in range(n):
        s1, c1 = sin(q1), cos(q1)
        q12 = q1 + q2
        s12, c12 = sin(q12), cos(q12)
        s2, c2 = sin(q2), cos(q2)
        x = l1 * c1 + l2 * c12
        y = l1 * s1 + l2 * s12
        # contact: depth of cut against the uncut profile at the tool's position on the part
        rx, ry = x - sx0, y - sy0
        h_tool = -(rx * nx + ry * ny) * 1e3
        s_mm = (rx * tx + ry * ty) * 1e3 - s_origin + scan
        scan += dscan
        u = (s_mm - s0_wp) * inv_ds
        i = int(floor(u))
        if 0 <= i < n_last:
            hs = before[i] + (u - i) * (before[i + 1] - before[i])
            Sn = hs - h_tool
            # material removal: samples the tool point crossed are cut down to it
            if last_index is not None and i != last_index:
                lo, hi = (last_index + 1, i) if i > last_index else (i + 1, last_index)
                for j in range(lo, hi + 1):
                    if after[j] > h_tool:
                        after[j] = h_tool
            last_index = i
        else:  # beyond the sampled scan: nothing to cut
            hs = AIR_MM
            Sn = 0.0
            last_index = None
        if Sn > 0.0:
            r = sqrt(Sn)
            Fn = A * Sn + B * r
            Ft = (At * Sn + Bt * r) * tsign
            if Fn > fn_peak:
                fn_peak = Fn
        else:
            Fn = Ft = 0.0
        Fx = Fn * nx + Ft * tx
        Fy = Fn * ny + Ft * ty
        # J^T F
        j11 = -l1 * s1 - l2 * s12
        j12 = -l2 * s12
        j21 = l1 * c1 + l2 * c12
        j22 = l2 * c12
        e1 = tau1 - (j11 * Fx + j21 * Fy)
        e2 = tau2 - (j12 * Fx + j22 * Fy)
        # h(q, qd)
        hc = m2l1lc2 * s2
        gl2 = m2lc2 * (gy * c12 - gx * s12)
        e1 -= -hc * (2.0 * qd1 * qd2 + qd2 * qd2) - g_a * (gy * c1 - gx * s1) - gl2 + b1 * qd1
        e2 -= hc * qd1 * qd1 - gl2 + b2 * qd2
        # M qdd = e, closed-form 2x2 solve
        kc = m2l1lc2 * c2
        M11 = m11c + 2.0 * kc
        M12 = m22 + kc
        det = M11 * m22 - M12 * M12
        qdd1 = (m22 * e1 - M12 * e2) / det
        qdd2 = (M11 * e2 - M12 * e1) / det
        qd1 += qdd1 * dt
        qd2 += qdd2 * dt
        q1 += qd1 * dt
        q2 += qd2 * dt
        k += 1

    data.q1, data.q2, data.qd1, data.qd2 = q1, q2, qd1, qd2
    data.k = k
    data.t = k * dt
    data.last_index = last_index
    data.Fn, data.Ft, data.Fx, data.Fy, data.Sn_mm = Fn, Ft, Fx, Fy, Sn
    data.h_surface_mm = hs
    data.s_mm = s_mm
    data.fn_peak = fn_peak


def measure_force(model: PlantModel, data: PlantData) -> tuple[float, float]:
    """The wrist F/T sensor's report of the contact force (bias, Gaussian noise, first-order low-pass)."""
    fx = data.Fx + model.bias_x
    fy = data.Fy + model.bias_y
    if model.noise_std > 0.0:
        fx += data.rng.gauss(0.0, model.noise_std)
        fy += data.rng.gauss(0.0, model.noise_std)
    a = model.lowpass_alpha
    if a >= 1.0:
        data.meas_x, data.meas_y = fx, fy
    else:
        data.meas_x += a * (fx - data.meas_x)
        data.meas_y += a * (fy - data.meas_y)
    return data.meas_x, data.meas_y
