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

import numpy as np
from scipy.linalg import expm

from hil_core.arm import inverse_kinematics, normal_effective_mass
from hil_core.config import Config
from hil_core.contact import ContactParams


def discrete_loop(m: float, k_c: float, kp: float, kv: float, kn: float, T: float, delay: int) -> np.ndarray:
    """Closed-loop transition matrix of the sampled normal dynamics, state [x, v, u_{k-1}..u_{k-d}]."""
    A = np.array([[0.0, 1.0], [-k_c / m, 0.0]])
    B = np.array([[0.0], [1.0 / m]])
    # ZOH discretisation via the augmented exponential [[A, B], [0, 0]]
    Maug = np.zeros((3, 3))
    Maug[:2, :2] = A
    Maug[:2, 2:] = B
    E = expm(Maug * T)
    Ad, Bd = E[:2, :2], E[:2, 2:]
    K = np.array([[-m * kp + k_c * (1.0 - kn), -m * kv]])
    n = 2 + delay
    Acl = np.zeros((n, n))
    if delay == 0:
        Acl[:2, :2] = Ad + Bd @ K
        return Acl
    Acl[:2, :2] = Ad
    Acl[:2, n - 1:n] = Bd  # the oldest pending command acts now
    Acl[2, :2] = K[0]  # the command computed now joins the queue
    for i in range(3, n):
        Acl[i, i - 1] = 1.0
    return Acl


def shifted_reference_loop(m: float, k_c: float, kp: float, kv: float, T: float, delay: int, *,
                           ref_gain: float = 0.0, kf_p: float = 0.0, kf_i: float = 0.0,
                           vel_ref_gain: float = 0.0) -> np.ndarray:
    """Closed loop of eq. 9 + 10 tracking a reference that moves with the normal deviation x:
    x_ref = ref_gain x - kf_p k_c x - I, v_ref = vel_ref_gain v, I_{k+1} = I_k + kf_i k_c x_k T.
    State [x, v, I, u_{k-1}..u_{k-d}]."""
    A = np.array([[0.0, 1.0], [-k_c / m, 0.0]])
    Maug = np.zeros((3, 3))
    Maug[:2, :2] = A
    Maug[:2, 2] = [0.0, 1.0 / m]
    E = expm(Maug * T)
    Ad, Bd = E[:2, :2], E[:2, 2]
    # u = m (kp (x_ref - x) - kv v) + k_c x
    Kx = m * kp * (ref_gain - kf_p * k_c - 1.0) + k_c
    Kv = -m * kv * (1.0 - vel_ref_gain)
    KI = -m * kp
    n = 3 + delay
    M = np.zeros((n, n))
    row_u = np.array([Kx, Kv, KI])
    if delay == 0:
        M[:2, :3] = np.column_stack([Ad, np.zeros(2)]) + np.outer(Bd, row_u)
    else:
        M[:2, :2] = Ad
        M[:2, n - 1] = Bd
        M[3, :3] = row_u
        for i in range(4, n):
            M[i, i - 1] = 1.0
    M[2, 0] = kf_i * k_c * T
    M[2, 2] = 1.0
    if kf_i == 0.0:  # no integrator: drop its (decoupled, marginal) state
        M = np.delete(np.delete(M, 2, axis=0), 2, axis=1)
    return M


def spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def largest_stable_kn(m, k_c, kp, kv, T, delay, kn_hi=1e4) -> float:
    """Largest kn whose branch is stable (spectral radius < 1); 0 if even kn = 0 is not."""
    if spectral_radius(discrete_loop(m, k_c, kp, kv, 0.0, T, delay)) >= 1.0:
        return 0.0
    lo, hi = 0.0, kn_hi
    if spectral_radius(discrete_loop(m, k_c, kp, kv, hi, T, delay)) < 1.0:
        return hi
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if spectral_radius(discrete_loop(m, k_c, kp, kv, mid, T, delay)) < 1.0:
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
    out = {
        "effective_normal_mass_kg": m_n,
        "nominal_depth_mm": depth_nominal_mm,
        "Fn_nominal_N": contact.forces(depth_nominal_mm)[0] if depth_nominal_mm > 0 else 0.0,
        "depth_at_F_nmax_mm": depth_cap_mm,
        "control_period_s": T,
        "command_delay_cycles": d,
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
                "spectral_radius": spectral_radius(discrete_loop(m_n, k_c, c.kp, c.kv, kn, T, d)),
            }
            b[kn_label]["stable"] = b[kn_label]["spectral_radius"] < 1.0
        b["largest_stable_kn"] = largest_stable_kn(m_n, k_c, c.kp, c.kv, T, d) if k_c > 0 else None
        out["branches"][label] = b
    out["law"] = c.law
    k_cap = contact.stiffness_N_per_m(depth_cap_mm)
    if c.law == "force_limit":
        model = ContactParams.from_config(cfg.contact_model(), cfg.workpiece.feed_speed_mps)
        k_m = model.stiffness_N_per_m(model.depth_for_force(c.F_nmax_N))

        def rho(ratio):  # the estimated surface's velocity is fed forward too: both gains scale with the ratio
            return spectral_radius(shifted_reference_loop(m_n, k_cap, c.kp, c.kv, T, d, ref_gain=1.0 - ratio,
                                                          vel_ref_gain=1.0 - ratio))

        ratio = k_cap / k_m
        lo, hi = ratio, 1e3  # the largest k_c/k_m still stable, from the configured model up
        if rho(lo) < 1.0:
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if rho(mid) < 1.0 else (lo, mid)
        out["limit_loop"] = {
            "law": "force_limit", "contact_stiffness_N_per_m": k_cap, "model_stiffness_N_per_m": k_m,
            "effective_kp": c.kp * ratio, "effective_kv": c.kv * ratio, "spectral_radius": rho(ratio),
            "stable": rho(ratio) < 1.0,
            "stiffness_ratio": ratio, "largest_stable_stiffness_ratio": lo if rho(ratio) < 1.0 else None,
        }
    elif c.law == "admittance":
        a = c.admittance
        r = spectral_radius(shifted_reference_loop(m_n, k_cap, c.kp, c.kv, T, d, ref_gain=0.0,
                                                   kf_p=a.kp_m_per_N, kf_i=a.ki_m_per_Ns))
        out["limit_loop"] = {
            "law": "admittance", "contact_stiffness_N_per_m": k_cap, "force_loop_crossover_rad_s":
            a.ki_m_per_Ns * k_cap, "spectral_radius": r, "stable": r < 1.0,
        }
    return out


def format_report(a: dict) -> str:
    lines = [
        f"effective mass along the normal  m_n = {a['effective_normal_mass_kg']:.4f} kg",
        f"nominal cut depth {a['nominal_depth_mm']:.4g} mm -> Fn = {a['Fn_nominal_N']:.1f} N; "
        f"Fn reaches F_nmax at {a['depth_at_F_nmax_mm']:.3f} mm",
        f"control period {a['control_period_s'] * 1e3:g} ms, command delay {a['command_delay_cycles']} cycle(s)",
    ]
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
    lines.append(f"control.law: {a.get('law', 'paper')}" + (" (the kn branches above are the paper's)"
                                                              if a.get("law", "paper") == "paper" else ""))
    ll = a.get("limit_loop")
    if ll is not None:
        st = "stable" if ll["stable"] else "UNSTABLE"
        if ll["law"] == "force_limit":
            lines.append(
                f"  at the cap: k_c = {ll['contact_stiffness_N_per_m']:.4g} N/m, the controller's model "
                f"{ll['model_stiffness_N_per_m']:.4g} N/m (ratio {ll['stiffness_ratio']:.3g}): position loop "
                f"with kp {ll['effective_kp']:.4g}, kv {ll['effective_kv']:.4g}, spectral radius "
                f"{ll['spectral_radius']:.4f} -> {st}")
            if ll["largest_stable_stiffness_ratio"] is not None:
                lines.append(f"  stable while the true contact is at most {ll['largest_stable_stiffness_ratio']:.3g}x "
                             "as stiff as the model")
        else:
            lines.append(
                f"  at the cap: k_c = {ll['contact_stiffness_N_per_m']:.4g} N/m, force loop crossover "
                f"{ll['force_loop_crossover_rad_s']:.4g} rad/s, spectral radius {ll['spectral_radius']:.4f} -> {st}")
    return "\n".join(lines)
