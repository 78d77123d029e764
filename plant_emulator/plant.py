"""The emulated hardware: one arm model (hil_core/arm.py's equations) with the plant's elements around it
(plant_emulator/elements/: sensor chain, drives, joints, calibration, process), in contact with the
grinding process.

MuJoCo-style split: `PlantModel` holds the immutable parameters (each element's as a flat float array),
`PlantData` the mutable state (each element's as a flat float array, plus the workpiece), and
`step(model, data, tau1, tau2, n)` advances n physics sub-steps under a zero-order-hold torque in ONE call
of the physics kernel (plant_emulator/kernel.py: compiled by numba, or its pure-Python reference). The
same step runs in the offline lockstep simulator and in the real-time emulator daemon.

Dynamics (eq. 1 with the contact force): M(q) qdd + h(q, qd) = tau - J^T F, where F is the force the
tool exerts on the workpiece (world frame). Integrated with semi-implicit Euler at the physics rate.
With every element off (the defaults, configs/plants/ideal.yaml) this is the ideal plant: rigid
frictionless joints, the commanded torque, a calibrated arm and part, the true force as the reading.

What the controller sees (`encoders`, `measure_force`): the motor-side joint angles and velocities (the
link side on rigid joints) as the encoders read them, and the F/T sensor chain's report.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from hil_core.arm import ArmParams, SurfaceFrame, bias_forces, forward_kinematics
from hil_core.config import Config
from hil_core.plant_elements import StartState, enabled, kernel_elements
from hil_core.scenario import PartCoordinates, Timeline
from hil_core.workpiece import AIR_MM, Workpiece
from plant_emulator import kernel as kn
from plant_emulator.contact import ContactParams
from plant_emulator.elements import calibration, joint, sensor

_unpack_state = struct.Struct(f"={kn.N_STATE}d").unpack_from  # the kernel's outputs (float64, native order)
NOISE_BLOCK = kn.NOISE_BLOCK  # standard normals drawn at a time for the sensor's noise
_warmed_up = set()  # the compiled kernel variants called once in this process (compiled or loaded)

@dataclass(frozen=True, slots=True)
class PlantModel:
    arm: ArmParams  # the true arm (calibration: its true link lengths)
    design_arm: ArmParams  # the arm as configured (arm:), which the encoders' start pose and the drive's hold use
    frame: SurfaceFrame  # the nominal surface frame (the controller's; records project on it)
    true_frame: SurfaceFrame  # the true surface's
    contact: ContactParams
    timeline: Timeline
    surface_x0: float  # a point of the true surface line, m
    surface_y0: float
    s_origin_mm: float  # tangential coordinate (world) of s = 0 at the start of a pass
    dt: float  # physics sub-step, s
    substeps: int  # sub-steps per control period
    tau_max: float
    part_feed: bool
    tangential_sign: float
    part: PartCoordinates  # the part's TRUE coordinates (s_mm and tool height)
    joint_offsets: tuple[float, float]  # rad, true joint angle minus the encoder's reading
    elastic: bool  # two-mass joints: the encoders read the motor side
    sensor_on: bool  # any F/T sensor imperfection (else the reading is the true force)
    seed: int
    noise_per_period: int  # standard normals one period may use
    kernel: object  # plant_emulator.kernel.plant_period's variant for this model's elements, Python or compiled
    kernel_name: str  # "python" | "compiled"
    kernel_note: str | None  # why the kernel is not the one asked for
    params: object  # every parameter, for the kernel: a list (Python kernel) or a float64 array (compiled)
    # the parts of it (lists): the arm's, the geometry's, each kernel element's (plant_elements.kernel_elements)
    ap: object
    gp: object
    element_params: dict  # element name -> its parameters
    # what step() reads of the model every period, in one tuple (one load and an unpack instead of ~15 attribute
    # loads across three objects; the products are the ones step() computed, evaluated once): made from the
    # fields above (frozen), so it cannot drift from them
    step_constants: tuple = ()

    def __post_init__(self):
        tl = self.timeline
        object.__setattr__(self, "step_constants", (
            self.substeps, self.tau_max, self.dt, tl, tl.pre_s, tl.pass_duration_s, tl.passes,
            tl.pass_duration_s * tl.passes, self.part_feed, tl.feed_speed_mps, tl.lead_mm,
            tl.feed_speed_mps * 1e3 * self.dt, self.sensor_on, self.noise_per_period, self.kernel, self.params))

    @classmethod
    def from_config(cls, cfg: Config) -> "PlantModel":
        pl = cfg.plant
        cal = pl.calibration
        design = cfg.arm.params()
        arm = calibration.true_arm(cal, design)
        part = calibration.true_part(cal, PartCoordinates.from_config(cfg))
        true_frame = calibration.true_frame(part)
        contact = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
        timeline = Timeline.from_config(cfg)
        Ts = cfg.control.period_s
        dt = Ts / cfg.substeps

        p = arm
        m22 = p.m2 * p.lc2 * p.lc2 + p.I2
        ap = [p.l1, p.l2, p.m2 * p.l1 * p.lc2, m22, p.m1 * p.lc1 * p.lc1 + p.I1 + p.m2 * p.l1 * p.l1 + m22,
              p.m1 * p.lc1 + p.m2 * p.l1, p.m2 * p.lc2, p.gx, p.gy, p.b1, p.b2]
        s0_mm, ds_mm, n_samples = Workpiece.sampling(cfg.workpiece)  # (the profile itself is the data's)
        # each element with a part in the kernel: its on/off switch (in gp) and its parameters (after gp), in
        # the kernel's order
        elements = kernel_elements()
        sections = [getattr(pl, v.name) for v in elements]
        element_params = {}
        for v, sec in zip(elements, sections, strict=True):
            element_params[v.name] = v.hook("params")(sec, cfg, timeline)
            if len(element_params[v.name]) != v.hook("n_params"):
                raise AssertionError(f"plant element {v.name}: {len(element_params[v.name])} parameters, "
                                     f"declared {v.hook('n_params')}")
        gp = [true_frame.nx, true_frame.ny, part.x0, part.y0, part.s_origin_mm, contact.A, contact.B, contact.At,
              contact.Bt, float(cfg.grinding.tangential_sign), dt, s0_mm, 1.0 / ds_mm, float(n_samples - 1), ds_mm,
              *(float(enabled(v, sec)) for v, sec in zip(elements, sections, strict=True)), AIR_MM]
        params = ap + gp + [x for v in elements for x in element_params[v.name]]
        assert len(params) == kn.N_PARAMS
        # the kernel's variant: compiled with only the branches of the elements this configuration turns on
        variant = kn.switches(params)
        fn, kernel_name, note = kn.select(pl.kernel, variant)
        sp = element_params["sensor"]
        model = cls(
            arm=arm, design_arm=design, frame=cfg.workpiece.surface.frame(), true_frame=true_frame, contact=contact,
            timeline=timeline, surface_x0=part.x0, surface_y0=part.y0, s_origin_mm=part.s_origin_mm, dt=dt,
            substeps=cfg.substeps, tau_max=cfg.arm.tau_max_Nm, part_feed=cfg.workpiece.feed == "workpiece",
            tangential_sign=float(cfg.grinding.tangential_sign), part=part,
            joint_offsets=calibration.joint_offsets_rad(cal), elastic=pl.joints.elastic, sensor_on=pl.sensor.active,
            seed=pl.sensor.seed, noise_per_period=2 * sensor.samples_per_period(sp, cfg.substeps),
            kernel=fn, kernel_name=kernel_name, kernel_note=note,
            params=np.array(params, dtype=np.float64) if kernel_name == "compiled" else params,
            ap=ap, gp=gp, element_params=element_params,
        )
        if kernel_name == "compiled" and variant not in _warmed_up:
            warm_up(model, cfg)  # once per process and variant: every model calls it with the same types
            _warmed_up.add(variant)
        return model

    def arrays(self, values):
        """State as this model's kernel takes it."""
        return np.array(values, dtype=np.float64) if self.kernel_name == "compiled" else list(values)

class PlantData:
    """Mutable plant state: the arm's (true, link side) as attributes, each element's in its array."""

    __slots__ = (
        "q1", "q2", "qd1", "qd2", "t", "k", "pass_index", "workpiece", "Fn", "Ft", "Fx", "Fy", "Sn_mm",
        "h_surface_mm", "s_mm", "fn_peak", "last_index", "meas_x", "meas_y", "rng", "tau1", "tau2",
        "tau_delivered", "s", "s_view", "ds", "js", "ss", "ps", "noise",  # ds .. ps: the kernel elements' data_slot
        "touch_scan_mm",
        "X",  # the compiled kernel's: s .. noise are views of it (kernel.plant_period_packed); None: Python kernel
    )

    def __init__(self, model: PlantModel, cfg: Config):
        d = cfg.control.desired
        self.q1, self.q2 = calibration.start_pose(cfg.plant.calibration, model.design_arm, d.x_m, d.y_m, d.elbow)
        self.qd1 = self.qd2 = 0.0
        self.t = 0.0
        self.k = 0  # sub-steps taken; t = k * dt exactly, without accumulated rounding
        self.pass_index = 0
        self.workpiece = Workpiece(cfg.workpiece, arrays=model.kernel_name == "compiled")
        self.Fn = self.Ft = self.Fx = self.Fy = 0.0
        self.Sn_mm = 0.0
        self.h_surface_mm = 0.0
        self.s_mm = 0.0  # tool position along the part
        self.fn_peak = 0.0  # largest Fn inside the last step() (between two samples)
        self.last_index = None
        self.touch_scan_mm = None  # where the part stands during a touch-off (control.touch_off), mm
        self.rng = np.random.Generator(np.random.PCG64(model.seed))
        self.tau1 = self.tau2 = 0.0
        evaluate_contact(model, self)
        # the static load of the start pose: the drives deliver it, the springs carry it
        g1, g2 = bias_forces(model.arm, self.q1, self.q2, 0.0, 0.0)
        self.tau_delivered = (g1, g2)
        start = StartState(self.q1, self.q2, g1, g2, self.Fx, self.Fy)
        states = {v.hook("data_slot"): v.hook("initial_state")(model.element_params[v.name], start)
                  for v in kernel_elements()}  # each element's state
        if model.kernel_name == "compiled":
            # one array, the kernel's X, and each part of it a view (s, ds, js, ps, noise, ss at kernel.XDS0 ...)
            X = np.zeros(kn.XSS0 + len(states["ss"]))
            X[kn.XDS0:kn.XJS0], X[kn.XJS0:kn.XPS0], X[kn.XPS0:kn.XNOISE0] = states["ds"], states["js"], states["ps"]
            X[kn.XSS0:] = states["ss"]
            self.X = X
            self.s, self.ds, self.js = X[:kn.XDS0], X[kn.XDS0:kn.XJS0], X[kn.XJS0:kn.XPS0]
            self.ps, self.noise, self.ss = X[kn.XPS0:kn.XNOISE0], X[kn.XNOISE0:kn.XSS0], X[kn.XSS0:]
            self.s_view = memoryview(self.s)  # step()'s read of s
        else:
            self.X = self.s_view = None
            self.s = [0.0] * kn.N_STATE
            for slot, state in states.items():
                setattr(self, slot, list(state))
            self.noise = [0.0] * NOISE_BLOCK
        self.ss[sensor.NOISE_I] = float(NOISE_BLOCK)  # empty: the first step draws a block
        self.meas_x, self.meas_y = self.ss[sensor.OUT_X], self.ss[sensor.OUT_Y]

    def encoders(self, model: PlantModel) -> tuple[float, float, float, float]:
        """(q1, q2, qd1, qd2) as the joint encoders read them: the motor side of two-mass joints (the link
        side of rigid ones), minus the calibration's joint offsets."""
        o1, o2 = model.joint_offsets
        if model.elastic:
            js = self.js
            return (float(js[joint.TH1]) - o1, float(js[joint.TH2]) - o2, float(js[joint.THD1]),
                    float(js[joint.THD2]))
        return self.q1 - o1, self.q2 - o2, self.qd1, self.qd2

def evaluate_contact(model: PlantModel, data: PlantData) -> None:
    """Contact force at the current state without advancing time (the initial sample)."""
    x, y = forward_kinematics(model.arm, data.q1, data.q2)
    f = model.true_frame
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
    """The true tool point."""
    return forward_kinematics(model.arm, data.q1, data.q2)

def tool_height_mm(model: PlantModel, x: float, y: float) -> float:
    """Distance of the tool point in front of the true surface line, mm."""
    return model.part.height_mm(x, y)

def step(model: PlantModel, data: PlantData, tau1: float, tau2: float, n: int | None = None) -> None:
    """Advance `n` physics sub-steps (default: one control period) holding (tau1, tau2)."""
    (substeps, tm, dt, tl, pre_s, pass_s, passes, passes_s, part_feed, feed_speed_mps, lead_mm, dscan_feed,
     sensor_on, noise_per_period, kernel, params) = model.step_constants
    if n is None:
        n = substeps
    tau1 = tm if tau1 > tm else (-tm if tau1 < -tm else tau1)
    tau2 = tm if tau2 > tm else (-tm if tau2 < -tm else tau2)
    data.tau1, data.tau2 = tau1, tau2

    # pass boundaries are handled at control-period granularity; Timeline.phase and Timeline.scan_mm inlined
    # (the same arithmetic: this runs once per control period)
    wp = data.workpiece
    t0 = data.k * dt - pre_s
    ended = t0 >= passes_s
    if ended:
        k_pass, tp = passes - 1, pass_s
    elif t0 < 0.0:  # the touch-off before the first pass (control.touch_off): pass 0, the part standing still
        k_pass, tp = 0, t0
    else:
        k_pass = int(t0 // pass_s)
        tp = t0 - k_pass * pass_s
    if k_pass != data.pass_index:
        data.pass_index = k_pass
        wp.start_pass()
        data.last_index = None
    if part_feed and tp < 0.0:
        scan, dscan = tl.scan_mm(data.k * dt), 0.0
        if scan != data.touch_scan_mm:  # the part moved to the next point: no cut in between
            data.touch_scan_mm, data.last_index = scan, None
    elif part_feed:
        scan = feed_speed_mps * tp * 1e3 - lead_mm  # the part's travel so far in this pass, mm
        dscan = 0.0 if ended else dscan_feed  # feed_speed_mps * 1e3 * dt
    else:
        scan, dscan = -lead_mm, 0.0  # the tool's own displacement carries the scan
    ss = data.ss
    if sensor_on and ss[sensor.NOISE_I] + noise_per_period > NOISE_BLOCK:
        data.noise[:] = data.rng.standard_normal(NOISE_BLOCK).tolist()
        ss[sensor.NOISE_I] = 0.0

    li = -1 if data.last_index is None else data.last_index
    X = data.X
    if X is not None:  # compiled: the state arrays as one (kernel.plant_period_packed)
        kernel(n, tau1, tau2, scan, dscan, data.q1, data.q2, data.qd1, data.qd2, data.k, li, data.s_mm, params, X,
               wp.before, wp.after)
        # the outputs, read back in one go: s's doubles unpacked from a view held since the data was made (the
        # same floats as s.tolist() for a fraction of numpy's call)
        out = _unpack_state(data.s_view)
    else:
        kernel(n, tau1, tau2, scan, dscan, data.q1, data.q2, data.qd1, data.qd2, data.k, li, data.s_mm, params,
               data.s, wp.before, wp.after, data.ds, data.js, ss, data.noise, data.ps)
        out = data.s
    (data.q1, data.q2, data.qd1, data.qd2, data.Fn, data.Ft, data.Fx, data.Fy, data.Sn_mm, data.h_surface_mm,
     data.s_mm, data.fn_peak, li, k, td1, td2) = out
    data.k = k = int(k)
    data.t = k * dt
    li = int(li)
    data.last_index = None if li < 0 else li
    data.tau_delivered = (td1, td2)

def measure_force(model: PlantModel, data: PlantData) -> tuple[float, float]:
    """The wrist F/T sensor's report of the contact force (plant_emulator/elements/sensor.py; with the
    chain off, the true force)."""
    if model.sensor_on:
        data.meas_x, data.meas_y = float(data.ss[sensor.OUT_X]), float(data.ss[sensor.OUT_Y])
    else:
        data.meas_x, data.meas_y = data.Fx, data.Fy
    return data.meas_x, data.meas_y

def warm_up(model: PlantModel, cfg: Config) -> None:
    """One call of the compiled kernel with this model's types (n = 0: nothing moves), so it is compiled or
    loaded from the disk cache now, not in the first cycle."""
    data = PlantData(model, cfg)
    with kn.first_call():
        step(model, data, 0.0, 0.0, n=0)

def kernel_line(model: PlantModel) -> str:
    """The start line's note on the physics kernel."""
    line = f"physics kernel: {model.kernel_name}"
    if model.kernel_name == "compiled":
        line += f" ({kn.variant_name(kn.switches(model.params))}, {kn.how_compiled(model.kernel)})"
    return line + (f" ({model.kernel_note})" if model.kernel_note else "")

