"""The plant's elements (plant_emulator/elements/), each against an analytic result: the sensor chain's
exact latency, its filter's -3 dB point, bias and drift, quantisation and saturation; the drive's 2nd-order
step response and ripple; the joints' breakaway torque and first resonance; calibration's geometry; the
process's vibration, wear and drift. And the plant's arm dynamics against hil_core/arm.py's."""

import math

import numpy as np
import pytest
from conftest import CONFIGS

from hil_core.arm import bias_forces, forward_kinematics, inverse_kinematics, jacobian, mass_matrix
from hil_core.config_load import load_config
from plant_emulator import kernel as kn
from plant_emulator.elements import drive, joint, process, sensor
from plant_emulator.elements.drive import DriveConfig
from plant_emulator.elements.joint import JointsConfig
from plant_emulator.elements.process import ProcessConfig
from plant_emulator.elements.sensor import SensorConfig
from plant_emulator.plant import PlantData, PlantModel, measure_force, step

CASE3 = CONFIGS / "paper_case3_lump_1mm.yaml"
PHYS_HZ = 20000.0
DT = 1.0 / PHYS_HZ


def run_sensor(cfg: SensorConfig, force, n_sub: int, noise=None):
    """Drive the sensor chain alone at the physics rate with force(k) (x axis; y = 0): its report per sub-step."""
    p = sensor.params(cfg, PHYS_HZ, 0.001)
    s = sensor.initial_state(p, force(0), 0.0)
    noise = noise if noise is not None else [0.0] * (2 * n_sub + 2)
    out = np.empty(n_sub)
    for k in range(n_sub):
        sensor.sensor_substep(p, s, noise, force(k), 0.0, k, DT)
        out[k] = s[sensor.OUT_X]
    return out


# ---- sensor chain -----------------------------------------------------------------------------------------
def test_sensor_latency_is_exact_in_samples_and_holds_between_them():
    step_at = 997  # sub-step of the force step (not on a sample boundary)
    f = lambda k: 0.0 if k < step_at else 10.0  # noqa: E731
    ideal = run_sensor(SensorConfig(sample_rate_hz=1000.0), f, 4000)
    late = run_sensor(SensorConfig(sample_rate_hz=1000.0, latency_s=0.002), f, 4000)
    # sample-and-hold at 1 kHz: the first sample after the step is taken at the end of sub-step 999
    assert np.all(ideal[:999] == 0.0) and np.all(ideal[999:] == 10.0)
    # latency 2 ms = 40 sub-steps = exactly 2 samples of the sensor
    assert np.all(late[:999 + 40] == 0.0) and np.all(late[999 + 40:] == 10.0)
    # a latency that is not a whole number of samples: still exact, in sub-steps (0.3 ms = 6)
    odd = run_sensor(SensorConfig(sample_rate_hz=1000.0, latency_s=0.0003), f, 4000)
    assert np.flatnonzero(odd)[0] == 999 + 6


@pytest.mark.parametrize("fc", [25.0, 100.0, 250.0])
def test_butterworth_is_minus_3_dB_at_its_cut_off_and_passes_dc(fc):
    fs = 1000.0
    cfg = SensorConfig(sample_rate_hz=fs, lowpass_hz=fc, lowpass_order=2)
    every = int(PHYS_HZ / fs)
    n = every * 4000
    out = run_sensor(cfg, lambda k: math.sin(2 * math.pi * fc * (k + 1) * DT), n)
    y = out[every - 1::every][2000:]  # one value per sample, after the transient
    t = (np.arange(len(y)) + 2000 + 1) / fs
    # least-squares amplitude of the steady-state sinusoid
    basis = np.column_stack([np.sin(2 * np.pi * fc * t), np.cos(2 * np.pi * fc * t)])
    a, b = np.linalg.lstsq(basis, y, rcond=None)[0]
    assert math.hypot(a, b) == pytest.approx(1.0 / math.sqrt(2.0), rel=1e-3)
    dc = run_sensor(cfg, lambda k: 3.0, n)
    assert dc[-1] == pytest.approx(3.0, rel=1e-12)


def test_first_order_lowpass_keeps_its_exponential_form():
    fs, fc = 1000.0, 50.0
    out = run_sensor(SensorConfig(sample_rate_hz=fs, lowpass_hz=fc), lambda k: 0.0 if k < 20 else 1.0, 20 * 50)
    a = 1.0 - math.exp(-2 * math.pi * fc / fs)
    samples = out[39::20][:10]  # the samples after the step (the first at sub-step 39)
    assert samples == pytest.approx([1.0 - (1.0 - a) ** (i + 1) for i in range(10)], rel=1e-12)


def test_bias_and_drift_as_configured():
    cfg = SensorConfig(sample_rate_hz=500.0, bias_N=(1.5, -0.5), bias_drift_N_per_s=(0.2, 0.0))
    out = run_sensor(cfg, lambda k: 0.0, 20000)  # 1 s
    every = 40
    t = (np.arange(every - 1, 20000, every) + 1) * DT
    assert out[every - 1::every] == pytest.approx(1.5 + 0.2 * t, rel=1e-12)
    assert out[-1] == pytest.approx(1.7, rel=1e-9)


def test_quantisation_saturation_and_noise():
    q = run_sensor(SensorConfig(lsb_N=0.01), lambda k: 1.23456 + 1e-4 * k, 2000)
    assert np.allclose(q / 0.01, np.round(q / 0.01), atol=1e-9, rtol=0)
    assert q[-1] == pytest.approx(round((1.23456 + 1e-4 * 1999 - 0.00005) / 0.01) * 0.01, abs=0.0051)
    sat = run_sensor(SensorConfig(range_N=50.0), lambda k: 80.0 if k > 100 else -80.0, 400)
    assert sat.max() == 50.0 and sat.min() == -50.0
    rng = np.random.default_rng(1)
    noise = rng.standard_normal(2 * 20001).tolist()
    y = run_sensor(SensorConfig(sample_rate_hz=1000.0, noise_std_N=0.25), lambda k: 0.0, 400000, noise)[19::20]
    assert np.std(y) == pytest.approx(0.25, rel=0.03) and abs(np.mean(y)) < 0.01


# ---- drives ---------------------------------------------------------------------------------------------
def test_drive_step_response_is_the_2nd_order_one():
    fn, zeta = 1000.0, 0.5
    p = drive.params(DriveConfig(bandwidth_hz=fn, damping=zeta), DT)
    s = drive.initial_state(0.0, 0.0)
    y = np.array([drive.drive_substep(p, s, 10.0, 0.0, 0.0, 0.0)[0] for _ in range(400)])
    wn = 2 * math.pi * fn
    wd = wn * math.sqrt(1 - zeta * zeta)
    t = np.arange(400) * DT
    exact = 10.0 * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta * zeta) * np.sin(wd * t)))
    assert y == pytest.approx(exact, abs=1e-9)
    # the figures a step response is judged by: overshoot exp(-zeta pi / sqrt(1 - zeta^2)), peak at pi / wd
    assert (y.max() - 10.0) / 10.0 == pytest.approx(math.exp(-zeta * math.pi / math.sqrt(1 - zeta * zeta)), rel=0.01)
    assert t[np.argmax(y)] == pytest.approx(math.pi / wd, abs=DT)
    assert y[-1] == pytest.approx(10.0, rel=1e-4)


def test_drive_torque_constant_error_and_ripple_amplitude():
    p = drive.params(DriveConfig(torque_constant_error_pct=(5.0, -3.0), ripple_pct=2.0, ripple_periods_per_rev=600),
                     DT)
    s = drive.initial_state(0.0, 0.0)
    w = 0.05  # rad/s, joint speed: ripple at 600 x 0.05 / (2 pi) = 4.77 Hz
    out = np.array([drive.drive_substep(p, s, 20.0, 20.0, w * k * DT, 0.0) for k in range(40000)])
    assert out[:, 0].max() == pytest.approx(21.0 * 1.02, rel=1e-5)
    assert out[:, 0].min() == pytest.approx(21.0 * 0.98, rel=1e-5)
    assert np.all(out[:, 1] == pytest.approx(19.4 * (1 + 0.02 * math.sin(0.0))))  # joint 2 at rest
    # the ripple's frequency follows the joint speed: zero crossings of the ripple over the 2 s
    r = out[:, 0] - 21.0
    crossings = np.count_nonzero(np.diff(np.sign(r)) != 0)
    assert crossings == pytest.approx(2 * 600 * w * 2.0 / (2 * math.pi), abs=1.5)


# ---- joints -------------------------------------------------------------------------------------------
def horizontal(overrides=()):
    """Case 3 on a horizontal arm (no gravity), the tool far from the part."""
    return load_config(CASE3, ["arm.gravity_mps2=0", "plant.kernel=python", "workpiece.surface.point_m=[0.9, 0.0]",
                               *overrides])


def test_rigid_joint_breaks_away_at_the_static_friction_torque():
    cfg = horizontal(["plant.joints.coulomb_Nm=[2.0, 2.0]", "plant.joints.static_Nm=[3.0, 3.0]"])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    q0 = data.q1
    moved_at = None
    for i in range(400):  # tau1 ramps 0.01 Nm per period
        tau = 0.01 * i
        step(model, data, tau, 0.0)
        if moved_at is None and data.qd1 != 0.0:
            moved_at = tau
    assert moved_at == pytest.approx(3.0, abs=0.011)  # the first torque above Fs
    assert data.q1 > q0
    # below Fs it did not creep at all
    data2 = PlantData(model, cfg)
    for _ in range(200):
        step(model, data2, 2.99, 0.0)
    assert data2.q1 == q0 and data2.qd1 == 0.0 and data2.qd2 == 0.0


def test_sliding_friction_follows_the_stribeck_curve():
    fc, fs, vs = 2.0, 3.0, 0.1
    for v in (0.05, 0.1, 0.3, -0.2):
        f = joint.stick_slip(v + 1.0, 1e-3, v, fc, fs, vs)  # far from sticking
        assert abs(f) == pytest.approx(fc + (fs - fc) * math.exp(-(v / vs) ** 2), rel=1e-12)
    assert joint.stick_slip(2e-3, 1e-3, 0.0, fc, fs, vs) == pytest.approx(-2.0)  # sticks: what stops it


def test_two_mass_motor_breaks_away_at_the_static_friction_torque():
    cfg = horizontal(["plant.joints.coulomb_Nm=[2.0, 2.0]", "plant.joints.static_Nm=[3.0, 3.0]",
                      "plant.joints.stiffness_Nm_per_rad=[85000, 28000]", "plant.joints.damping_Nms_per_rad=[8, 2]"])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    th0 = data.js[joint.TH1]
    for _ in range(100):
        step(model, data, 2.99, 0.0)
    assert data.js[joint.TH1] == th0 and data.js[joint.THD1] == 0.0  # the motor does not creep
    for _ in range(20):
        step(model, data, 3.2, 0.0)
    assert data.js[joint.THD1] > 0.0


@pytest.mark.parametrize("lugre", [False, True], ids=["stribeck", "lugre"])
def test_the_second_two_mass_motor_breaks_away_at_its_own_static_friction_torque(lugre):
    """Joint 2's motor under joint 2's friction (1.5 Nm static; joint 1's is 3 Nm): held at 1.2 Nm (stick/slip: not
    a creep; LuGre: the bristles' pre-sliding x(F) = -(Fs / sigma0) ln(1 - F / Fs), a step's response within twice
    that), sliding at 1.7 Nm, while joint 1 stays held."""
    fs, s0 = 1.5, 1e4
    cfg = horizontal(["plant.joints.coulomb_Nm=[2.0, 1.0]", "plant.joints.static_Nm=[3.0, 1.5]",
                      "plant.joints.stiffness_Nm_per_rad=[85000, 28000]", "plant.joints.damping_Nms_per_rad=[8, 2]",
                      *(["plant.joints.friction_model=lugre"] if lugre else [])])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    th0 = data.js[joint.TH2]
    for _ in range(300):
        step(model, data, 0.0, 1.2)
    if lugre:
        assert 0.0 < data.js[joint.TH2] - th0 < 2.0 * -(fs / s0) * math.log(1.0 - 1.2 / fs)
    else:
        assert data.js[joint.TH2] == th0 and data.js[joint.THD2] == 0.0
    for _ in range(300):
        step(model, data, 0.0, 1.7)
    assert data.js[joint.THD2] > 0.01 and data.js[joint.TH2] - th0 > 1e-3  # past 1.5 Nm: slides
    assert abs(data.js[joint.THD1]) < 1e-3  # joint 1 (3 Nm) stays held


LUGRE = ["plant.joints.friction_model=lugre", "plant.joints.coulomb_Nm=[2.0, 2.0]", "plant.joints.static_Nm=[3.0, 3.0]"]


def test_lugre_sliding_torque_is_the_stribeck_curve():
    """At a constant velocity the bristles settle at sign(v) g(v) / sigma0 and the torque is g(v) exactly."""
    fc, fs, vs, s0, s1 = 2.0, 3.0, 0.1, 1e4, 100.0
    for v in (0.02, 0.1, 0.3, -0.2):
        z = 0.0
        for _ in range(20000):  # 1 s at 20 kHz
            f, z = joint.lugre(z, v, fc, fs, vs, s0, s1, DT)
        g = fc + (fs - fc) * math.exp(-(v / vs) ** 2)
        assert f == pytest.approx(-math.copysign(g, v), rel=1e-9)
        assert z == pytest.approx(math.copysign(g, v) / s0, rel=1e-9)
    # at rest the bristles are a spring: the torque is -sigma0 z, whatever their deflection
    assert joint.lugre(2e-4, 0.0, fc, fs, vs, s0, s1, DT) == (pytest.approx(-2.0), 2e-4)


def lugre_ramp(extra=(), motor=False):
    """Joint 1 of the horizontal arm under a slow torque ramp (1 Nm/s, to 3.3 Nm) from rest: (torque, its
    displacement) per period, the motor side's for a two-mass joint."""
    cfg = horizontal([*LUGRE, *extra])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    x0 = data.js[joint.TH1] if motor else data.q1
    out = []
    for i in range(3301):
        tau = 0.001 * i
        step(model, data, tau, 0.0)
        out.append((tau, (data.js[joint.TH1] if motor else data.q1) - x0, data.js[joint.THD1] if motor else data.qd1))
    return np.array(out)


@pytest.mark.parametrize("motor", [False, True], ids=["rigid", "two_mass_motor"])
def test_lugre_presliding_displacement_and_breakaway(motor):
    """Quasi-static loading from rest (v -> 0, g = Fs): dz/dx = 1 - sigma0 z / Fs, so the pre-sliding
    displacement at a torque F is x(F) = -(Fs / sigma0) ln(1 - F / Fs), within 2 % at a 1 Nm/s ramp; it grows
    without bound as F reaches Fs: the joint breaks away there (3 Nm). Slides: faster than vs / 10, reached
    once the torque is past Fs and by 1.05 Fs (the ramp's lag: 0.06 Nm at the link's inertia, 0.09 Nm for the
    motor that drags the link)."""
    two_mass = ["plant.joints.stiffness_Nm_per_rad=[85000, 28000]", "plant.joints.damping_Nms_per_rad=[8, 2]"]
    extra = two_mass if motor else []
    r = lugre_ramp(extra, motor)
    fs, s0 = 3.0, 1e4
    for F in (1.0, 1.5, 2.0, 2.5):
        i = int(round(F * 1000))
        assert r[i, 1] == pytest.approx(-(fs / s0) * math.log(1.0 - F / fs), rel=0.02), F
    sliding = r[:, 2] > 0.1 / 10.0
    assert sliding.any()
    broke = r[np.argmax(sliding), 0]
    assert fs <= broke < 1.05 * fs


def test_lugre_presliding_resonance_is_the_bristles_spring():
    """Held by friction below breakaway, the arm rings on the bristles' springs: the linear modes of
    M(q) q'' = -diag(sigma0) q, within 1 % (lightly damped, sigma1 = 0.5)."""
    s0 = (1e4, 5e3)
    cfg = horizontal([*LUGRE, f"plant.joints.lugre_stiffness_Nm_per_rad=[{s0[0]}, {s0[1]}]",
                      "plant.joints.lugre_damping_Nms_per_rad=[0.5, 0.5]"])
    model = PlantModel.from_config(cfg)
    m11, m12, m22 = mass_matrix(model.arm, PlantData(model, cfg).q2)
    w2, vec = np.linalg.eig(np.linalg.solve(np.array([[m11, m12], [m12, m22]]), np.diag(s0)))
    order = np.argsort(w2)
    f_hz, vec = np.sqrt(w2[order]) / (2 * math.pi), vec[:, order]
    assert 15.0 < f_hz[0] < f_hz[1] < 60.0
    for mode in (0, 1):
        data = PlantData(model, cfg)
        q10 = data.q1
        shape = vec[:, mode] / np.abs(vec[:, mode]).max() * 2e-5  # 0.07 sigma0 Fs: well inside pre-sliding
        data.q1 += shape[0]
        data.q2 += shape[1]
        data.js[joint.Z1], data.js[joint.Z2] = shape
        x = []
        for _ in range(300):
            step(model, data, 0.0, 0.0)
            x.append(data.q1 - q10)
        z = np.flatnonzero(np.diff(np.sign(x)) != 0)
        measured = (len(z) - 1) / 2 / ((z[-1] - z[0]) * 1e-3)
        assert measured == pytest.approx(f_hz[mode], rel=0.01)
        assert np.abs(x[-50:]).max() < 2e-5  # it rings about rest: no drift, nothing broke away


def linear_modes_hz(arm, q2, K, Jm):
    """Undamped eigenfrequencies of the linearised two-mass arm: links M(q), motors Jm, springs K."""
    m11, m12, m22 = mass_matrix(arm, q2)
    M = np.diag([0.0, 0.0, Jm[0], Jm[1]])
    M[:2, :2] = [[m11, m12], [m12, m22]]
    Kf = np.zeros((4, 4))
    for i in range(2):
        Kf[i, i] = Kf[i + 2, i + 2] = K[i]
        Kf[i, i + 2] = Kf[i + 2, i] = -K[i]
    w2, vec = np.linalg.eig(np.linalg.solve(M, Kf))
    order = np.argsort(w2.real)
    return np.sqrt(np.clip(w2.real[order], 0, None)) / (2 * math.pi), vec[:, order].real


def test_two_mass_first_resonance_matches_the_linear_model():
    K, Jm = (85000.0, 28000.0), (0.3, 0.1)
    cfg = horizontal([f"plant.joints.stiffness_Nm_per_rad=[{K[0]}, {K[1]}]",
                      f"plant.joints.motor_inertia_kgm2=[{Jm[0]}, {Jm[1]}]"])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    f_hz, vec = linear_modes_hz(model.arm, data.q2, K, Jm)
    f1 = f_hz[2]  # the first elastic mode (two rigid-body modes at 0 Hz: no controller holds the free arm)
    assert 95.0 < f1 < 105.0  # the industrial preset's stiffness puts it near 100 Hz at the start pose
    # start on that mode shape (small), free vibration, count the period from q1's zero crossings
    m = vec[:, 2] / np.abs(vec[:, 2]).max() * 1e-5
    q10 = data.q1
    data.q1 += m[0]
    data.q2 += m[1]
    data.js[joint.TH1] += m[2]
    data.js[joint.TH2] += m[3]
    x = []
    for _ in range(200):  # 0.2 s, 20 periods
        step(model, data, 0.0, 0.0)
        x.append(data.q1 - q10)
    x = np.array(x)
    z = np.flatnonzero(np.diff(np.sign(x)) != 0)
    measured = (len(z) - 1) / 2 / ((z[-1] - z[0]) * 1e-3)
    assert measured == pytest.approx(f1, rel=0.02)
    # and the single-joint figure it refines: sqrt(K / J_eff) with J_eff = Jm M11 / (Jm + M11)
    m11 = mass_matrix(model.arm, data.q2)[0]
    j_eff = Jm[0] * m11 / (Jm[0] + m11)
    assert math.sqrt(K[0] / j_eff) / (2 * math.pi) == pytest.approx(f_hz[3], rel=0.35)


def test_encoders_read_the_motor_side():
    cfg = load_config(CASE3, ["plant.kernel=python", "plant.joints.stiffness_Nm_per_rad=[85000, 28000]"])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    g1, g2 = bias_forces(model.arm, data.q1, data.q2, 0.0, 0.0)
    q1, q2, _, _ = data.encoders(model)
    # at rest the springs carry the static load: the motors stand g / K ahead of the links
    assert q1 - data.q1 == pytest.approx(g1 / 85000.0, rel=1e-9)
    assert q2 - data.q2 == pytest.approx(g2 / 28000.0, rel=1e-9)


# ---- calibration ----------------------------------------------------------------------------------------
def test_calibration_moves_the_true_arm_and_part():
    cfg = load_config(CASE3, ["plant.kernel=python", "plant.calibration.link_length_error_mm=[0.3, -0.2]",
                              "plant.calibration.joint_offset_error_deg=[0.01, 0.0]",
                              "plant.calibration.surface_offset_mm=0.2"])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    assert model.arm.l1 == pytest.approx(0.4003) and model.arm.l2 == pytest.approx(0.3998)
    d = cfg.control.desired
    r1, r2 = inverse_kinematics(cfg.arm.params(), d.x_m, d.y_m, d.elbow)
    e1, e2, _, _ = data.encoders(model)
    assert (e1, e2) == pytest.approx((r1, r2), abs=1e-15)  # the encoders read the controller's pose
    assert data.q1 - e1 == pytest.approx(math.radians(0.01))
    x, y = forward_kinematics(model.arm, data.q1, data.q2)
    # the true tool point: the nominal one moved by the length and offset errors (first order: J dq)
    j11, j12, j21, j22 = jacobian(cfg.arm.params(), r1, r2)
    dq1 = math.radians(0.01)
    c1, s1, c12, s12 = math.cos(r1), math.sin(r1), math.cos(r1 + r2), math.sin(r1 + r2)
    dx = j11 * dq1 + 0.3e-3 * c1 - 0.2e-3 * c12
    dy = j21 * dq1 + 0.3e-3 * s1 - 0.2e-3 * s12
    assert (x - d.x_m, y - d.y_m) == pytest.approx((dx, dy), abs=2e-7)
    # the true surface is 0.2 mm further: the tool's height in front of it grows by 0.2 mm
    assert model.part.height_mm(d.x_m, d.y_m) == pytest.approx(-0.145 + 0.2, abs=1e-9)


def test_surface_tilt_turns_the_true_line_about_the_desired_point():
    cfg = load_config(CASE3, ["plant.kernel=python", "plant.calibration.surface_tilt_deg=1.0"])
    model = PlantModel.from_config(cfg)
    d = cfg.control.desired
    a = math.radians(1.0)
    # the desired point stays 0.145 mm into the material, measured along the turned normal
    assert model.part.height_mm(d.x_m, d.y_m) == pytest.approx(-0.145 * math.cos(a), abs=1e-12)
    # 10 mm further along the nominal scan direction the true line stands 10 mm x sin(1 deg) closer
    f = cfg.workpiece.surface.frame()
    x, y = d.x_m + 0.01 * f.tx, d.y_m + 0.01 * f.ty
    assert model.part.height_mm(x, y) == pytest.approx(-0.145 * math.cos(a) - 10.0 * math.sin(a), abs=1e-12)
    assert (model.true_frame.nx, model.true_frame.ny) == pytest.approx((math.cos(a), math.sin(a)))


# ---- process -------------------------------------------------------------------------------------------
class _G:
    wheel_speed_mps, wheel_diameter_mm = 30.0, 100.0


def test_spindle_vibration_and_drift_scale_the_force():
    p = process.params(ProcessConfig(spindle_vibration_pct=(3.0, 2.0), coefficient_drift_pct=-20.0), _G, 2.0)
    f = 30.0 / (math.pi * 0.1)  # 95.5 Hz
    assert p[process.OMEGA] == pytest.approx(2 * math.pi * f)
    t = np.arange(0, 2.0, 1e-4)
    sc = np.array([process.force_scale(p, x) for x in t])
    drift = 1.0 - 0.2 * t / 2.0
    vib = sc / drift - 1.0
    exact = 0.03 * np.sin(2 * np.pi * f * t) + 0.02 * np.sin(4 * np.pi * f * t)
    assert vib == pytest.approx(exact, abs=1e-12)
    assert 0.043 < vib.max() < 0.044  # the two harmonics add up to a 4.3 % peak
    assert process.force_scale(p, 0.0) == 1.0
    assert process.force_scale(p, 1.0 / f) == pytest.approx(1.0 - 0.1 / f, rel=1e-9)  # a whole revolution: drift


def test_wheel_wear_follows_the_grinding_ratio():
    # a fixed tool 0.2 mm deep into a flat part, the part fed 10 mm past it: the area cut is 10 x 0.2 mm^2
    cfg = load_config(CASE3, ["plant.kernel=python", "workpiece.features=[]", "plant.process.grinding_ratio=20",
                              "control.desired.x_m=0.6002"])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    tau = bias_forces(model.arm, data.q1, data.q2, 0.0, 0.0)
    # hold the arm rigidly where it is: reset its state every period (the cut is what is tested)
    q = (data.q1, data.q2)
    area = 0.0
    prev = list(data.workpiece.after)
    for _ in range(1000):
        step(model, data, *tau)
        data.q1, data.q2, data.qd1, data.qd2 = q[0], q[1], 0.0, 0.0
    now = data.workpiece.after
    area = sum(a - b for a, b in zip(prev, now, strict=True)) * cfg.workpiece.resolution_um * 1e-3
    assert area > 0.5  # it did cut
    assert data.ps[process.AREA_MM2] == pytest.approx(area, rel=1e-9)
    assert data.ps[process.WEAR_MM] == pytest.approx(area / (20 * math.pi * 100.0), rel=1e-9)


# ---- one physics source -----------------------------------------------------------------------------------
@pytest.mark.parametrize("kernel", ["python", "compiled"])
def test_plant_arm_dynamics_equals_hil_core_arm(kernel):
    """One sub-step of the plant's kernel (tool in the air) gives the accelerations of hil_core/arm.py's
    M(q) qdd + h(q, qd) = tau, at random states."""
    pytest.importorskip("numba") if kernel == "compiled" else None
    cfg = load_config(CASE3, [f"plant.kernel={kernel}", "workpiece.surface.point_m=[0.9, 0.0]",
                              "arm.joint_damping_Nms=[0.3, 0.2]", "arm.gravity_direction=[0.3, -1.0]"])
    model = PlantModel.from_config(cfg)
    rng = np.random.default_rng(7)
    for _ in range(50):
        data = PlantData(model, cfg)
        data.q1 += rng.uniform(-0.3, 0.3)
        data.q2 += rng.uniform(-0.3, 0.3)
        data.qd1, data.qd2 = rng.uniform(-2, 2, 2)
        q1, q2, qd1, qd2 = data.q1, data.q2, data.qd1, data.qd2
        tau = rng.uniform(-30, 30, 2)
        step(model, data, tau[0], tau[1], n=1)
        assert data.Fn == 0.0
        m11, m12, m22 = mass_matrix(model.arm, q2)
        h1, h2 = bias_forces(model.arm, q1, q2, qd1, qd2)
        qdd = np.linalg.solve([[m11, m12], [m12, m22]], [tau[0] - h1, tau[1] - h2])
        assert ((data.qd1 - qd1) / model.dt, (data.qd2 - qd2) / model.dt) == pytest.approx(qdd, rel=1e-9, abs=1e-9)
        assert (data.q1, data.q2) == pytest.approx((q1 + data.qd1 * model.dt, q2 + data.qd2 * model.dt), rel=1e-14)


def test_sensor_chain_in_the_plant_reports_the_delayed_force():
    """The whole plant: with a 2 ms latency the reading at control instant k is the ideal plant's at k - 2."""
    base = ["plant.kernel=python", "scenario.pass_duration_s=0.6"]
    cfg0 = load_config(CASE3, base)
    cfg1 = load_config(CASE3, base + ["plant.sensor.latency_s=0.002"])
    reads = []
    for cfg in (cfg0, cfg1):
        model = PlantModel.from_config(cfg)
        data = PlantData(model, cfg)
        tau = bias_forces(model.arm, data.q1, data.q2, 0.0, 0.0)
        r = []
        for _ in range(400):
            r.append(measure_force(model, data)[0])
            step(model, data, *tau)
        reads.append(np.array(r))
    assert np.any(reads[0] != 0.0)
    assert reads[1][2:] == pytest.approx(reads[0][:-2], abs=0.0)


def test_element_params_have_the_documented_layout():
    assert len(sensor.params(SensorConfig(), PHYS_HZ, 0.001)) == sensor.N_PARAMS
    assert len(drive.params(DriveConfig(), DT)) == drive.N_PARAMS
    assert len(joint.params(JointsConfig())) == joint.N_PARAMS
    assert len(process.params(ProcessConfig(), _G, 1.0)) == process.N_PARAMS
    assert kn.N_STATE == kn.TAU_D2 + 1


def test_backlash_is_a_dead_zone_of_the_gear():
    K, D, gap = 85000.0, 8.0, math.radians(0.3 / 60) / 2
    assert joint.gear_torque(K, D, gap, 0.9 * gap, 1.0) == 0.0  # inside the lost motion: no torque, no damping
    assert joint.gear_torque(K, D, gap, -0.9 * gap, 1.0) == 0.0
    assert joint.gear_torque(K, D, gap, 3 * gap, 0.5) == pytest.approx(K * 2 * gap + D * 0.5)
    assert joint.gear_torque(K, D, gap, -3 * gap, 0.0) == pytest.approx(-K * 2 * gap)
    assert joint.gear_torque(K, D, 0.0, 3 * gap, 0.0) == pytest.approx(K * 3 * gap)
    # at rest under gravity the teeth touch on the loaded side: the motor stands g / K + b / 2 ahead
    cfg = load_config(CASE3, ["plant.kernel=python", "plant.joints.stiffness_Nm_per_rad=[85000, 28000]",
                              "plant.joints.backlash_arcmin=[0.3, 0.3]"])
    model = PlantModel.from_config(cfg)
    data = PlantData(model, cfg)
    g1, g2 = bias_forces(model.arm, data.q1, data.q2, 0.0, 0.0)
    assert data.js[joint.TH1] - data.q1 == pytest.approx(g1 / 85000.0 + math.copysign(gap, g1), rel=1e-9)
    # and it is a static state: holding the gravity torque, nothing moves
    q0 = (data.q1, data.q2)
    for _ in range(50):
        step(model, data, g1, g2)
    assert (data.q1, data.q2) == pytest.approx(q0, abs=1e-9)
