"""`grind analyze CONFIG`: what the kn branch looks like at the configured control rate.

Along the surface normal the closed loop (paper eqs. 12-15) reduces to one degree of freedom:

    m_n x'' = u - k_c x                 arm (effective normal mass m_n) against the contact stiffness k_c
    u_k     = -m_n (kp x_k + kv v_k)    tau_p, the computed-torque position loop (eq. 9)
              + k_c x_k                 tau_bar, compensation of the measured force (eq. 10)
              - kn k_c x_k              tau_hat, the normal-force feedback when active (eq. 11)

with x the normal displacement from the operating point. In continuous time this is
x'' + kv x' + (kp + kn k_c / m_n) x = 0. Discretised here the way the controller really runs:
samples every T, the command held (ZOH) and applied d periods after its sample. The spectral radius
of the resulting discrete closed loop tells whether each branch of the switch is stable, and a
bisection over kn finds the largest stable gain.

The other laws, linearised at the cap (the limit or the force loop in charge, static surface):
- `force_limit`: the reference is the estimated surface plus the depth at F_nmax; the estimate is
  x - F/k_m with k_m the stiffness of the controller's contact model, so a deviation x moves the
  reference by x (1 - k_c/k_m) and its velocity by v (1 - k_c/k_m): the position loop acts with kp and
  kv times k_c/k_m (kp and kv themselves with a right model; the one-sided prediction is left out);
- `admittance`: the reference moves back by kf_p F + kf_i * integral of F (one integrator state).
Both keep tau_bar = J^T F as measured (a stale one with the delay), as the law does at the cap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from controller.law import plant_sensor_delay_s
from hil_core.arm import inverse_kinematics, jacobian, normal_effective_mass
from hil_core.config import Config
from hil_core.contact import ContactParams
from hil_core.laws import LAWS
from protocol.registry import resolve_hook


def sampled_loop(m: float, k_c: float, T: float, delay: int, sensor_delay: int, *, Kx: float, Kv: float,
                 Kxs: float = 0.0, KI: float = 0.0, kI: float | None = None, damping: float = 0.0) -> np.ndarray:
    """Closed-loop transition matrix of the sampled normal dynamics m x'' = u - k_c x under
    u_k = Kx x_k + Kv v_k + Kxs x_{k-ds} + KI I_k, held (ZOH) and applied `delay` periods after its sample;
    x_{k-ds} is what the force reading says (the sensor chain's delay, ds = sensor_delay periods) and
    I_{k+1} = I_k + kI x_{k-ds} an optional integrator (kI None: none); damping (N s/m) a dashpot on the tool.
    State [x, v, x_{k-1}..x_{k-ds}, I, u_{k-1}..u_{k-d}]."""
    A = np.array([[0.0, 1.0], [-k_c / m, -damping / m]])
    Maug = np.zeros((3, 3))
    Maug[:2, :2] = A
    Maug[:2, 2] = [0.0, 1.0 / m]
    E = expm(Maug * T)
    Ad, Bd = E[:2, :2], E[:2, 2]
    ds = sensor_delay
    ix_hist = list(range(2, 2 + ds))  # x_{k-1} .. x_{k-ds}
    iI = 2 + ds if kI is not None else None
    iu0 = 2 + ds + (1 if kI is not None else 0)
    n = iu0 + delay
    row = np.zeros(n)  # u_k as a function of the state
    row[0] += Kx
    row[1] += Kv
    ixs = 0 if ds == 0 else ix_hist[-1]
    row[ixs] += Kxs
    if iI is not None:
        row[iI] += KI
    M = np.zeros((n, n))
    if delay == 0:
        M[:2, :] = np.outer(Bd, row)
    else:
        M[:2, n - 1] = Bd  # the oldest pending command acts now
        M[iu0, :] = row  # the command computed now joins the queue
        for i in range(iu0 + 1, n):
            M[i, i - 1] = 1.0
    M[:2, :2] += Ad
    if ds > 0:
        M[ix_hist[0], 0] = 1.0
        for a, b in zip(ix_hist[1:], ix_hist[:-1], strict=True):
            M[a, b] = 1.0
    if iI is not None:
        M[iI, iI] = 1.0
        M[iI, ixs] += kI
    return M


def discrete_loop(m: float, k_c: float, kp: float, kv: float, kn: float, T: float, delay: int,
                  sensor_delay: int = 0) -> np.ndarray:
    """The paper's law along the normal: u = -m (kp x + kv v) + k_c x_s - kn k_c x_s, x_s the position the
    force reading reflects (sensor_delay periods old)."""
    return sampled_loop(m, k_c, T, delay, sensor_delay, Kx=-m * kp, Kv=-m * kv, Kxs=k_c * (1.0 - kn))


def shifted_reference_loop(m: float, k_c: float, kp: float, kv: float, T: float, delay: int, *,
                           ref_gain: float = 0.0, kf_p: float = 0.0, kf_i: float = 0.0,
                           vel_ref_gain: float = 0.0, sensor_delay: int = 0) -> np.ndarray:
    """Closed loop of eq. 9 + 10 tracking a reference that moves with the normal deviation x as the force
    reading sees it (x_s, sensor_delay periods old): x_ref = ref_gain x_s - kf_p k_c x_s - I,
    v_ref = vel_ref_gain v, I_{k+1} = I_k + kf_i k_c x_s T; tau_bar = k_c x_s."""
    return sampled_loop(
        m, k_c, T, delay, sensor_delay, Kx=-m * kp, Kv=-m * kv * (1.0 - vel_ref_gain),
        Kxs=m * kp * (ref_gain - kf_p * k_c) + k_c, KI=-m * kp, kI=kf_i * k_c * T if kf_i != 0.0 else None)


def butterworth_phase_deg(w: float, fc_hz: float | None, order: int) -> float:
    """Phase lag (deg, >= 0) of the sensor's low-pass at w rad/s: first order or 2nd-order Butterworth."""
    if not fc_hz:
        return 0.0
    u = w / (2.0 * math.pi * fc_hz)
    if order == 1:
        return math.degrees(math.atan(u))
    return math.degrees(math.atan2(math.sqrt(2.0) * u, 1.0 - u * u))


def position_loop_phase_deg(w: float, kp: float, kv: float, extra_damping: float = 0.0) -> float:
    """Phase lag (deg) of the tool's response to its reference (eq. 9): (kv s + kp) / (s^2 + (kv + c) s + kp),
    c (1/s) the extra damping of the stale contact compensation in contact (dashpot / m_n)."""
    num = math.atan2(kv * w, kp)
    den = math.atan2((kv + extra_damping) * w, kp - w * w)
    return math.degrees(den - num)


def force_loop_margin(name: str, w_c: float, delay_s: float, fc_hz: float | None, order: int, *,
                      kp: float | None = None, kv: float | None = None, extra_damping: float = 0.0) -> dict:
    """Phase margin of an integral force loop with crossover w_c by the rule 90 deg - w_c T (T all the
    loop's delays: command, hold, sensor latency), less the sensor filter's lag at w_c and, where the
    loop acts through the position loop, that loop's lag."""
    lag_delay = math.degrees(w_c * delay_s)
    lag_filter = butterworth_phase_deg(w_c, fc_hz, order)
    lag_pos = position_loop_phase_deg(w_c, kp, kv, extra_damping) if kp is not None else 0.0
    pm = 90.0 - lag_delay - lag_filter - lag_pos
    return {"loop": name, "crossover_rad_s": w_c, "delay_lag_deg": lag_delay, "filter_lag_deg": lag_filter,
            "position_loop_lag_deg": lag_pos, "phase_margin_deg": pm, "w_c_T": w_c * delay_s}


def spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def largest_stable_kn(m, k_c, kp, kv, T, delay, kn_hi=1e4, sensor_delay: int = 0) -> float:
    """Largest kn whose branch is stable (spectral radius < 1); 0 if even kn = 0 is not."""
    if spectral_radius(discrete_loop(m, k_c, kp, kv, 0.0, T, delay, sensor_delay)) >= 1.0:
        return 0.0
    lo, hi = 0.0, kn_hi
    if spectral_radius(discrete_loop(m, k_c, kp, kv, hi, T, delay, sensor_delay)) < 1.0:
        return hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if spectral_radius(discrete_loop(m, k_c, kp, kv, mid, T, delay, sensor_delay)) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def analyze(cfg: Config) -> dict:
    c = cfg.control
    arm = cfg.nominal_arm().params()
    frame = cfg.workpiece.surface.frame()
    q1, q2 = inverse_kinematics(arm, c.desired.x_m, c.desired.y_m, c.desired.elbow)
    m_n = normal_effective_mass(arm, frame, q1, q2)
    contact = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
    px, py = cfg.workpiece.surface.point_m
    depth_nominal_mm = ((c.desired.x_m - px) * frame.nx + (c.desired.y_m - py) * frame.ny) * 1e3
    depth_cap_mm = contact.depth_for_force(c.F_nmax_N)
    T = c.period_s
    d = cfg.plant.command_delay_cycles
    sen = cfg.plant.sensor
    sensor_s = plant_sensor_delay_s(cfg)
    ds = int(round(sensor_s / T))
    fc, order = sen.lowpass_hz, int(getattr(sen, "lowpass_order", 1) or 1)
    # everything between a force and the torque that answers it: the command delay, the hold (half a period)
    # and the sensor chain's latency; the filter's lag is counted by its own phase
    latency_s = float(getattr(sen, "latency_s", 0.0) or 0.0)
    loop_delay_s = d * T + 0.5 * T + latency_s
    out = {
        "effective_normal_mass_kg": m_n,
        "nominal_depth_mm": depth_nominal_mm,
        "Fn_nominal_N": contact.forces(depth_nominal_mm)[0] if depth_nominal_mm > 0 else 0.0,
        "depth_at_F_nmax_mm": depth_cap_mm,
        "control_period_s": T,
        "command_delay_cycles": d,
        "sensor_chain": {"latency_s": latency_s, "lowpass_hz": fc, "lowpass_order": order,
                         "reading_age_s": sensor_s, "reading_age_cycles": ds, "loop_delay_s": loop_delay_s},
        "branches": {},
    }
    for label, depth in (("nominal_cut", depth_nominal_mm), ("at_F_nmax", depth_cap_mm)):
        k_c = contact.stiffness_N_per_m(depth) if depth > 0 else 0.0
        b = {"contact_stiffness_N_per_m": k_c}
        for kn_label, kn in (("kn_off", 0.0), ("kn_on", c.kn)):
            w2 = c.kp + kn * k_c / m_n
            w = math.sqrt(w2)
            b[kn_label] = {
                "kn": kn,
                "continuous_omega_rad_s": w,
                "continuous_damping_ratio": c.kv / (2.0 * w),
                "spectral_radius": spectral_radius(discrete_loop(m_n, k_c, c.kp, c.kv, kn, T, d, ds)),
            }
            b[kn_label]["stable"] = b[kn_label]["spectral_radius"] < 1.0
        b["largest_stable_kn"] = largest_stable_kn(m_n, k_c, c.kp, c.kv, T, d, sensor_delay=ds) if k_c > 0 else None
        out["branches"][label] = b
    out["law"] = c.law
    k_cap = contact.stiffness_N_per_m(depth_cap_mm)
    loop = LoopContext(m_n=m_n, k_cap=k_cap, T=T, delay=d, sensor_delay=ds, loop_delay_s=loop_delay_s,
                       lowpass_hz=fc, lowpass_order=order)
    law_analysis = LAWS.get(c.law).hook("analysis")  # the law's own loops at the cap (hil_core/laws.py)
    law_out = resolve_hook(law_analysis)(cfg, loop) if law_analysis is not None else {}
    if "limit_loop" in law_out:
        out["limit_loop"] = law_out["limit_loop"]
    # the contact compensation J^T F (eq. 10) measured that long ago acts as a dashpot k_c T_age on the tool
    k_nom = out["branches"]["nominal_cut"]["contact_stiffness_N_per_m"]
    age = d * T + 0.5 * T + sensor_s
    out["stale_contact_compensation"] = {
        "reading_age_s": age, "dashpot_Ns_per_m": k_nom * age, "position_loop_damping_Ns_per_m": m_n * c.kv,
        "approach_time_constant_s": (m_n * c.kv + k_nom * age) / (m_n * c.kp) if c.kp > 0 else None,
        "mass_reduction_kg": 0.5 * k_nom * age * age,
    }
    # the integral force loops and their phase margins (rule of thumb 90 deg - w_c T, keep >= 45 deg); the
    # drift correction acts through the position loop in contact, slowed by that dashpot
    c_extra = out["stale_contact_compensation"]["dashpot_Ns_per_m"] / m_n
    margins = list(law_out.get("force_loops", []))
    if c.nominal_force_N is not None:
        r = c.registration
        # the touch-off predicts the depth the tool reaches once it has caught up (force depth + its lag):
        # the position loop's lag drops out of that loop, the delays and the filter stay
        margins.append(force_loop_margin("touch-off (registration)", r.touch_rate_hz, loop_delay_s, fc, order))
        margins.append(force_loop_margin("drift correction", 1.0 / r.drift_time_constant_s, loop_delay_s, fc,
                                         order, kp=c.kp, kv=c.kv, extra_damping=c_extra))
    out["force_loops"] = margins
    out["plant_limits"] = _plant_limits(cfg, arm, frame, q1, q2, m_n, contact, depth_nominal_mm)
    return out


def _plant_limits(cfg: Config, arm, frame, q1: float, q2: float, m_n: float, contact, depth_nominal_mm: float):
    """What the plant's imperfections cost a position-defined force, in the controller's terms: the tool force
    that joint static friction can hold (and the position deadband it gives the position loop, kp m_n), the
    gears' deflection at the tool (two-mass joints), the force ripple of the spindle at the cap, the drift of the
    grinding coefficients over the run."""
    c = cfg.control
    j = getattr(cfg.plant, "joints", None)
    out = {}
    if j is not None:
        static = j.static_Nm if j.static_Nm is not None else j.coulomb_Nm
        comp = c.friction_compensation_Nm if c.law != "paper" else (0.0, 0.0)
        held = [max(sv - cv, 0.0) for sv, cv in zip(static, comp, strict=True)]
        if any(held):
            # the normal tool force whose joint torques J^T n F just reach the friction each joint holds
            j11, j12, j21, j22 = jacobian(arm, q1, q2)
            t1 = abs(j11 * frame.nx + j21 * frame.ny)
            t2 = abs(j12 * frame.nx + j22 * frame.ny)
            F_hold = min(h / t for h, t in zip(held, (t1, t2), strict=True) if t > 1e-9)
            k_pos = c.kp * m_n
            k_nom = contact.stiffness_N_per_m(depth_nominal_mm) if depth_nominal_mm > 0 else 0.0
            out["friction"] = {
                "held_torque_Nm": held, "normal_force_held_N": F_hold, "position_stiffness_N_per_m": k_pos,
                "position_deadband_mm": F_hold / k_pos * 1e3 if k_pos > 0 else None,
                "force_deadband_N": F_hold / k_pos * k_nom if k_pos > 0 else None,
            }
    if j is not None and j.stiffness_Nm_per_rad is not None:
        # the gears' deflection at the tool along n per N of normal force, under the cut's force (Fn along n, the
        # tangential share r Fn along t): n^T J K^-1 J^T (n + r t). The encoders are on the motor side, so the
        # controller does not see it
        j11, j12, j21, j22 = jacobian(arm, q1, q2)
        nx, ny = frame.nx, frame.ny
        jn = (j11 * nx + j21 * ny, j12 * nx + j22 * ny)
        jt = (-j11 * ny + j21 * nx, -j12 * ny + j22 * nx)
        Fn, Ft = contact.forces(depth_nominal_mm) if depth_nominal_mm > 0 else (0.0, 0.0)
        r = cfg.grinding.tangential_sign * Ft / Fn if Fn > 0 else 0.0
        C = sum(a * (a + r * b) / k for a, b, k in zip(jn, jt, j.stiffness_Nm_per_rad, strict=True))
        out["gears"] = {"stiffness_Nm_per_rad": list(j.stiffness_Nm_per_rad), "tangential_share": r,
                        "tool_compliance_um_per_N": C * 1e6, "deflection_at_nominal_mm": C * Fn * 1e3,
                        "deflection_at_F_nmax_mm": C * c.F_nmax_N * 1e3}
    p = getattr(cfg.plant, "process", None)
    if p is not None and any(p.spindle_vibration_pct):
        amp = sum(p.spindle_vibration_pct) / 100.0
        out["spindle_vibration"] = {"peak_over_mean": amp, "peak_at_cap_N": c.F_nmax_N * (1.0 + amp)}
    if p is not None and p.coefficient_drift_pct:
        out["coefficient_drift"] = {"pct_over_run": p.coefficient_drift_pct,
                                    "pct_per_s": p.coefficient_drift_pct / (cfg.pass_duration_s * cfg.scenario.passes)}
    return out


def format_report(a: dict) -> str:
    lines = [
        f"effective mass along the normal  m_n = {a['effective_normal_mass_kg']:.4f} kg",
        f"nominal cut depth {a['nominal_depth_mm']:.4g} mm -> Fn = {a['Fn_nominal_N']:.1f} N; "
        f"Fn reaches F_nmax at {a['depth_at_F_nmax_mm']:.3f} mm",
        f"control period {a['control_period_s'] * 1e3:g} ms, command delay {a['command_delay_cycles']} cycle(s)",
    ]
    sc = a.get("sensor_chain")
    if sc is not None:
        filt = "no filter" if not sc["lowpass_hz"] else f"low-pass {sc['lowpass_hz']:g} Hz, order {sc['lowpass_order']}"
        lines.append(f"sensor chain: latency {sc['latency_s'] * 1e3:g} ms, {filt}: the force reading is "
                     f"{sc['reading_age_s'] * 1e3:.3g} ms old ({sc['reading_age_cycles']} cycle(s) in the "
                     f"discrete loops below); loop delay T = {sc['loop_delay_s'] * 1e3:.3g} ms")
    st = a.get("stale_contact_compensation")
    if st is not None:
        lines.append(f"J^T F measured {st['reading_age_s'] * 1e3:.3g} ms before it acts: a dashpot of "
                     f"{st['dashpot_Ns_per_m']:.4g} N s/m at the nominal cut (the position loop's own: "
                     f"{st['position_loop_damping_Ns_per_m']:.4g}), the tool approaches a new reference with a "
                     f"time constant of {st['approach_time_constant_s'] * 1e3:.3g} ms; the normal mass looks "
                     f"{st['mass_reduction_kg']:.3g} kg lighter")
    for label, b in a["branches"].items():
        lines.append(f"[{label}] contact stiffness k_c = {b['contact_stiffness_N_per_m']:.4g} N/m")
        for kl in ("kn_off", "kn_on"):
            r = b[kl]
            lines.append(
                f"  kn = {r['kn']:<8g} continuous: omega {r['continuous_omega_rad_s']:8.1f} rad/s, "
                f"zeta {r['continuous_damping_ratio']:.3f} | discrete: spectral radius "
                f"{r['spectral_radius']:.4f} -> {'stable' if r['stable'] else 'UNSTABLE'}"
            )
        if b["largest_stable_kn"] is not None:
            lines.append(f"  largest stable kn at this rate and delay: {b['largest_stable_kn']:.4g}")
    law = a.get("law", "paper")
    has_analysis = law in LAWS and LAWS.get(law).hook("analysis") is not None
    lines.append(f"control.law: {law}" + ("" if has_analysis else " (the kn branches above are the paper's"
                                          + (")" if law == "paper" else "; this law registers no analysis)")))
    for fl in a.get("force_loops", []):
        lines.append(
            f"{fl['loop']}: crossover {fl['crossover_rad_s']:.4g} rad/s, w_c T = {fl['w_c_T']:.3g} rad; phase "
            f"margin 90 - {fl['delay_lag_deg']:.3g} (delay) - {fl['filter_lag_deg']:.3g} (filter) - "
            f"{fl['position_loop_lag_deg']:.3g} (position loop) = {fl['phase_margin_deg']:.3g} deg"
            f"{'' if fl['phase_margin_deg'] >= 45.0 else '  (below 45 deg)'}")
    pl = a.get("plant_limits") or {}
    fr = pl.get("friction")
    if fr is not None:
        lines.append(
            f"joint static friction (less the law's compensation) {fr['held_torque_Nm'][0]:.3g} / "
            f"{fr['held_torque_Nm'][1]:.3g} Nm holds {fr['normal_force_held_N']:.3g} N along n: with the position "
            f"loop's {fr['position_stiffness_N_per_m']:.4g} N/m a deadband of {fr['position_deadband_mm']:.3g} mm, "
            f"{fr['force_deadband_N']:.3g} N at the nominal cut")
    g = pl.get("gears")
    if g is not None:
        k = g["stiffness_Nm_per_rad"]
        lines.append(f"gears ({k[0]:.4g} / {k[1]:.4g} Nm/rad): the tool "
                     f"yields {g['tool_compliance_um_per_N']:.3g} um per N of normal force (Ft / Fn "
                     f"{g['tangential_share']:+.2g}), which the motor-side "
                     f"encoders do not see: {g['deflection_at_nominal_mm']:.3g} mm at the nominal cut, "
                     f"{g['deflection_at_F_nmax_mm']:.3g} mm at F_nmax; a feature that raises the force by dF lifts "
                     "the tool by that x dF")
    sv = pl.get("spindle_vibration")
    if sv is not None:
        lines.append(f"spindle vibration: peaks {sv['peak_over_mean'] * 100:.3g} % over the mean force, "
                     f"{sv['peak_at_cap_N']:.4g} N with the mean at F_nmax (no loop at this rate rejects it: "
                     "a margin_N of that size keeps the peak at the cap)")
    cd = pl.get("coefficient_drift")
    if cd is not None:
        lines.append(f"grinding coefficients drift {cd['pct_over_run']:+.3g} % over the run "
                     f"({cd['pct_per_s']:+.3g} %/s): the nominal force of a fixed interference drifts alike")
    report = LAWS.get(law).hook("analysis_report") if law in LAWS else None
    if report is not None and a.get("limit_loop") is not None:
        lines += resolve_hook(report)(a["limit_loop"])
    return "\n".join(lines)


# ---- the built-in laws' analyses (hooks of their registrations in controller/law.py) --------------------


@dataclass(frozen=True)
class LoopContext:
    """What a law's `analysis` hook gets besides the config: the normal loop at the cap."""

    m_n: float  # kg, effective mass along the normal
    k_cap: float  # N/m, the plant's contact stiffness at F_nmax
    T: float  # s, control period
    delay: int  # command delay, periods
    sensor_delay: int  # age of the force reading, periods
    loop_delay_s: float  # s, command delay + hold + sensor latency
    lowpass_hz: float | None  # the sensor's filter (None: none)
    lowpass_order: int


def cap_loop(m: float, k_c: float, kp: float, kv: float, T: float, delay: int, sensor_delay: int, *,
             ratio: float, cap_gain: float = 1.0, prediction: float = 0.0) -> dict:
    """force_limit's normal loop at the cap, linearised, as sampled_loop's gains (u = Kx x + Kv v + Kxs x_s): the
    reference is the estimated surface x_s - S_m plus the depth at the cap, S_m = ratio x_s the depth the reading
    says (ratio = k_c / k_m), and with cap_gain G (G - 1) x (the depth at the cap - S) more, S = S_m or with
    cap_gain_prediction p the depth predicted to when the command acts, S_m + p ((x - x_s) + v (delay + 1/2) T);
    the reference's velocity (the surface's) (1 - ratio) v. tau_bar = k_c x_s is not in these gains: the caller
    adds it (the full loop) or takes it as the dashpot k_c x the reading's age on the tool (the slow loop, below
    the contact's resonance: what the cap's gain acts through)."""
    g, ahead = cap_gain - 1.0, (delay + 0.5) * T
    return {"Kx": -m * kp * (1.0 + g * prediction), "Kv": -m * kv * ratio - m * kp * g * prediction * ahead,
            "Kxs": m * kp * ((1.0 - ratio) - g * (ratio - prediction))}


def loop_phase_margin_deg(m: float, damping: float, T: float, delay: int, sensor_delay: int, *, Kx: float,
                          Kv: float, Kxs: float, n: int = 20000) -> float | None:
    """The phase margin of sampled_loop's loop (no spring, a dashpot) broken at the command, deg: L(z) = -(Kx Px +
    Kv Pv + Kxs z^-ds Px) z^-delay, (Px, Pv) = (zI - Ad)^-1 Bd the ZOH plant from the command to the sampled
    position and velocity; the smallest 180 deg + arg L over the frequencies (up to Nyquist) where |L| = 1.
    None: |L| never crosses 1."""
    A = np.array([[0.0, 1.0], [0.0, -damping / m]])
    Maug = np.zeros((3, 3))
    Maug[:2, :2] = A
    Maug[:2, 2] = [0.0, 1.0 / m]
    E = expm(Maug * T)
    Ad, Bd = E[:2, :2], E[:2, 2]
    th = np.linspace(1e-4, math.pi, n)  # w T
    z = np.exp(1j * th)
    det = (z - Ad[0, 0]) * (z - Ad[1, 1]) - Ad[0, 1] * Ad[1, 0]
    Px = ((z - Ad[1, 1]) * Bd[0] + Ad[0, 1] * Bd[1]) / det
    Pv = (Ad[1, 0] * Bd[0] + (z - Ad[0, 0]) * Bd[1]) / det
    L = -(Kx * Px + Kv * Pv + Kxs * z ** (-sensor_delay) * Px) * z ** (-delay)
    mag = np.abs(L)
    cross = np.nonzero(np.diff(np.sign(mag - 1.0)) != 0)[0]
    if len(cross) == 0:
        return None
    pm = [(math.degrees(float(np.angle(L[i]))) + 180.0 + 180.0) % 360.0 - 180.0 for i in cross]
    return float(min(pm))


def force_limit_at_cap(cfg: Config, loop: LoopContext) -> dict:
    """`force_limit` linearised at the cap (module docstring): the position loop with kp, kv scaled by k_c/k_m, and
    with cap_gain (and cap_gain_prediction) the limit's depth error taken that many times."""
    c, f = cfg.control, cfg.control.force_limit
    m_n, k_cap, T, d, ds = loop.m_n, loop.k_cap, loop.T, loop.delay, loop.sensor_delay
    model = ContactParams.from_config(cfg.contact_model(), cfg.workpiece.feed_speed_mps)
    k_m = model.stiffness_N_per_m(model.depth_for_force(c.F_nmax_N))

    def gains(ratio, G=f.cap_gain, p=f.cap_gain_prediction, delay=d):
        return cap_loop(m_n, k_cap, c.kp, c.kv, T, delay, ds, ratio=ratio, cap_gain=G, prediction=p)

    def rho(ratio, **kw):  # the full loop: J^T F of the stale reading, the contact's spring
        g = gains(ratio, **kw)
        g["Kxs"] += k_cap
        return spectral_radius(sampled_loop(m_n, k_cap, T, kw.get("delay", d), ds, **g))

    def dashpot(delay):  # the slow loop: J^T F of the reading (delay + 1/2 periods + its age old) as a dashpot
        return k_cap * ((delay + 0.5) * T + plant_sensor_delay_s(cfg))

    def rho_slow(ratio, G, p, delay):
        return spectral_radius(sampled_loop(m_n, 0.0, T, delay, ds, damping=dashpot(delay),
                                            **gains(ratio, G=G, p=p, delay=delay)))

    ratio = k_cap / k_m
    lo, hi = ratio, 1e3  # the largest k_c/k_m still stable, from the configured model up
    if rho(lo) < 1.0:
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if rho(mid) < 1.0 else (lo, mid)

    def largest_gain(p, delay, pm_min=None):  # the largest cap_gain (1-100) of the slow loop stable (or with
        # this phase margin at least) with this prediction at this delay

        def ok(G):
            if pm_min is None:
                return rho_slow(ratio, G, p, delay) < 1.0
            pm = loop_phase_margin_deg(m_n, dashpot(delay), T, delay, ds, **gains(ratio, G=G, p=p, delay=delay))
            return rho_slow(ratio, G, p, delay) < 1.0 and (pm is None or pm >= pm_min)

        if not ok(1.0):
            return None
        g_lo, g_hi = 1.0, 100.0
        if ok(g_hi):
            return g_hi
        for _ in range(40):
            mid = 0.5 * (g_lo + g_hi)
            g_lo, g_hi = (mid, g_hi) if ok(mid) else (g_lo, mid)
        return g_lo

    cap = {}
    for delay in (d, d + 1):  # as configured and one cycle more
        pm = {p: loop_phase_margin_deg(m_n, dashpot(delay), T, delay, ds, **gains(ratio, p=p, delay=delay))
              for p in (f.cap_gain_prediction, 0.0)}
        cap[f"delay_{delay}"] = {
            "spectral_radius_full": rho(ratio, delay=delay),
            "dashpot_Ns_per_m": dashpot(delay),
            "spectral_radius": rho_slow(ratio, f.cap_gain, f.cap_gain_prediction, delay),
            "phase_margin_deg": pm[f.cap_gain_prediction], "phase_margin_deg_unpredicted": pm[0.0],
            "largest_cap_gain_45deg": largest_gain(f.cap_gain_prediction, delay, 45.0),
            "largest_cap_gain_45deg_unpredicted": largest_gain(0.0, delay, 45.0),
        }
    return {"limit_loop": {
        "law": "force_limit", "contact_stiffness_N_per_m": k_cap, "model_stiffness_N_per_m": k_m,
        "effective_kp": c.kp * ratio, "effective_kv": c.kv * ratio, "spectral_radius": rho(ratio),
        "stable": rho(ratio) < 1.0,
        "stiffness_ratio": ratio, "largest_stable_stiffness_ratio": lo if rho(ratio) < 1.0 else None,
        "cap_gain": f.cap_gain, "cap_gain_prediction": f.cap_gain_prediction, "cap_loop": cap,
    }}


def force_limit_report(ll: dict) -> list[str]:
    st = "stable" if ll["stable"] else "UNSTABLE"
    lines = [
        f"  at the cap: k_c = {ll['contact_stiffness_N_per_m']:.4g} N/m, the controller's model "
        f"{ll['model_stiffness_N_per_m']:.4g} N/m (ratio {ll['stiffness_ratio']:.3g}): position loop "
        f"with kp {ll['effective_kp']:.4g}, kv {ll['effective_kv']:.4g}, spectral radius "
        f"{ll['spectral_radius']:.4f} -> {st}"]
    if ll["largest_stable_stiffness_ratio"] is not None:
        lines.append(f"  stable while the true contact is at most {ll['largest_stable_stiffness_ratio']:.3g}x "
                     "as stiff as the model")
    def fmt(x, unit=""):
        return "-" if x is None else f"{x:.3g}{unit}"

    for key, c in ll.get("cap_loop", {}).items():
        lines.append(
            f"  cap loop (J^T F as a dashpot of {c['dashpot_Ns_per_m']:.4g} N s/m), cap_gain {ll['cap_gain']:g}, "
            f"prediction {ll['cap_gain_prediction']:g}, command delay {key.split('_')[1]} cycle(s): spectral radius "
            f"{c['spectral_radius']:.4f}, phase margin {fmt(c['phase_margin_deg'], ' deg')} (without the prediction "
            f"{fmt(c['phase_margin_deg_unpredicted'], ' deg')}); the largest cap_gain with 45 deg "
            f"{fmt(c['largest_cap_gain_45deg'])} (without the prediction "
            f"{fmt(c['largest_cap_gain_45deg_unpredicted'])}); the full loop's spectral radius "
            f"{c['spectral_radius_full']:.4f}")
    return lines


def admittance_at_cap(cfg: Config, loop: LoopContext) -> dict:
    """`admittance` at the cap: the reference moved back by kf_p F + kf_i * integral of F; its force loop's
    phase margin."""
    c, a = cfg.control, cfg.control.admittance
    r = spectral_radius(shifted_reference_loop(loop.m_n, loop.k_cap, c.kp, c.kv, loop.T, loop.delay, ref_gain=0.0,
                                               kf_p=a.kp_m_per_N, kf_i=a.ki_m_per_Ns, sensor_delay=loop.sensor_delay))
    return {
        "limit_loop": {"law": "admittance", "contact_stiffness_N_per_m": loop.k_cap,
                       "force_loop_crossover_rad_s": a.ki_m_per_Ns * loop.k_cap, "spectral_radius": r,
                       "stable": r < 1.0},
        "force_loops": [force_loop_margin("admittance force loop at the cap", a.ki_m_per_Ns * loop.k_cap,
                                          loop.loop_delay_s, loop.lowpass_hz, loop.lowpass_order, kp=c.kp,
                                          kv=c.kv)],
    }


def admittance_report(ll: dict) -> list[str]:
    st = "stable" if ll["stable"] else "UNSTABLE"
    return [f"  at the cap: k_c = {ll['contact_stiffness_N_per_m']:.4g} N/m, force loop crossover "
            f"{ll['force_loop_crossover_rad_s']:.4g} rad/s, spectral radius {ll['spectral_radius']:.4f} -> {st}"]
