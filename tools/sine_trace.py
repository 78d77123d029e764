"""Where the 0.3 mm sine is gouged and left uncut on a plant preset, and why: docs/robust_control.md ("The sine
traced").

    .venv/bin/python tools/sine_trace.py [--preset industrial] [--set KEY=VALUE ...] [--out docs/runs/sine_industrial]

Runs the targets table's sine case (tools/law_table.py --robust: force_limit, tare, 60 N regulated, the robust
keys) through grind.sim.simulate itself, recording per cycle what the law holds (its path, its reference, its
error from the motor-side encoders) and what the plant does (the true tool, the motors' angles), and prints:

- each flank's gouge with its parts: where the law's path lies against the level the flat was cut to, how far the
  motors stand from that path, and the gears' deflection between the motors and the tool (which the motor-side
  encoders do not see);
- the gears' deflection at the tool per N (a fit over the sine) and how much of the sine each motor stands still;
- the quasi-static floor (`quasi_static_cut`): the sine cut by a tool at level + C (F - F_nom), the force from the
  plant's contact model as drifted, for a range of compliances C: what any law that holds the motors perfectly
  still leaves, with C the gears' own compliance, and what the tool's whole yield gives.

Writes OUT/trace.png (the profile, the gouge, the force, the motors' velocities, the deflection and the error).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hil_core.contact import ContactParams  # noqa: E402
from hil_core.metrics import REMOVED_MM, cap_depth_mm, coefficient_drift_per_s  # noqa: E402

SINE = "sine 0.3 mm"


def case_config(preset: str = "industrial", extra: list[str] | None = None):
    """The targets table's sine case on `preset`, as tools/law_table.py --robust builds it."""
    from hil_core.config_load import load_config
    from tools import law_table as lt

    name, config, ov = next(c for c in lt.TARGET_CASES if c[0] == SINE)
    overrides = [*lt.REGULATED, *ov, *lt.preset_overrides(preset), *lt.robust_overrides(preset, 0.8), *(extra or [])]
    return load_config(lt.ROOT / "configs" / config, overrides)


def traced_simulate(cfg):
    """grind.sim.simulate(cfg) with, per cycle, the law's internals and the plant's motor side recorded (the run is
    the simulator's own: its law and its plant step are wrapped, nothing else changes). (SimResult, trace dict)."""
    import grind.sim as sim
    from plant_emulator.elements import joint

    rows = []
    make_law, plant_step = sim.make_law, sim.step
    nx, ny = cfg.workpiece.surface.frame().nx, cfg.workpiece.surface.frame().ny

    def wrapped_make_law(c):
        law = make_law(c)

        def call(state, dt):
            out = law(state, dt)
            rows.append([out.x * nx + out.y * ny, out.x_d * nx + out.y_d * ny, out.shift_normal_m, out.error_normal_m,
                         out.kn, law._offset_m])
            return out

        call.calibration_summary = law.calibration_summary
        call.kernel_name = getattr(law, "kernel_name", "python")
        return call

    def wrapped_step(model, data, tau1, tau2, n=None):
        js = data.js
        rows[-1] += [float(js[joint.TH1]), float(js[joint.TH2]), float(js[joint.THD1]), float(js[joint.THD2])] \
            if model.elastic else [data.q1, data.q2, data.qd1, data.qd2]
        plant_step(model, data, tau1, tau2, n)

    sim.make_law, sim.step = wrapped_make_law, wrapped_step
    try:
        res = sim.simulate(cfg)
    finally:
        sim.make_law, sim.step = make_law, plant_step
    names = ("z_law", "z_path", "shift", "error", "engaged", "offset", "th1", "th2", "thd1", "thd2")
    arr = np.array(rows[: len(res.rec["t"])])
    return res, {k: arr[:, i] for i, k in enumerate(names)}


def flat_level_mm(cfg, s_grid, before, after) -> float:
    """The level the flat was cut to (metrics.json's path_height_mm, computed as hil_core.metrics does)."""
    w = cfg.workpiece
    flat = (s_grid > w.chamfer_mm) & (s_grid < w.length_mm - w.chamfer_mm)
    flat &= s_grid > cfg.control.registration.lead_in_mm[1]
    for f in w.features:
        lo, hi = f.extent_mm()
        flat &= ~((s_grid >= lo - 1.0) & (s_grid <= hi + 1.0))
    flat &= (before - after) > REMOVED_MM
    return float(np.median(after[flat]))


def quasi_static_cut(cfg, s_grid, before, t_of_s, compliance_um_per_N: float, drift: bool = True) -> dict:
    """The sine cut by a tool that yields C um per N of normal force over a level that cuts a flat at the nominal
    force: the tool at h = level + C (F - F_nom) with F = f(t) Fn(before - h) (the plant's contact model, its
    coefficients drifted by f(t) when the tool passes the sample), solved per sample. C = 0 is a rigid tool held at
    the level; C = the gears' compliance is the floor of any law that holds the motors perfectly still. Returns the
    targets' gouge and removal computed as hil_core.metrics does, and the largest force."""
    plant = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
    rate = coefficient_drift_per_s(cfg) if drift else 0.0
    F_nom = cfg.control.nominal_force_N
    C = compliance_um_per_N * 1e-3  # mm/N
    w = cfg.workpiece
    face = (s_grid > w.chamfer_mm) & (s_grid < w.length_mm - w.chamfer_mm)
    after = before.copy()
    F_max = 0.0
    for i in np.flatnonzero(face):
        f = 1.0 + rate * float(t_of_s(s_grid[i]))
        level = -plant.depth_for_force(F_nom / f)  # a flat passing now is cut at the nominal force
        h = level
        for _ in range(200):  # h = level + C (F(h) - F_nom): a contraction for C dF/dS < 1, damped by half
            F = f * plant.forces(before[i] - h)[0]
            h_new = level + C * (F - F_nom)
            if abs(h_new - h) < 1e-9:
                break
            h = 0.5 * (h + h_new)
        F_max = max(F_max, f * plant.forces(before[i] - h)[0])
        after[i] = min(before[i], h)
    h_d = flat_level_mm(cfg, s_grid, before, after)
    cut = ((before - after) > REMOVED_MM) & (before > h_d) & face
    gouge = max(float(np.max(h_d - after[cut])), 0.0) if cut.any() else 0.0
    lo, hi, _ = w.features[0].middle_mm()
    mg = (s_grid >= lo) & (s_grid <= hi)
    cap = cap_depth_mm(cfg, plant, t_of_s(s_grid[mg]))
    allowed = np.maximum(before[mg] - np.maximum(h_d, before[mg] - cap), 0.0)
    removal = float(np.maximum(before[mg] - after[mg], 0.0).sum() / allowed.sum())
    return {"gouge_mm": gouge, "removal": removal, "F_max_N": F_max, "level_mm": h_d}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="industrial")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", type=Path, default=None, help="write OUT/trace.png")
    args = ap.parse_args()

    from hil_core.arm import forward_kinematics
    from plant_emulator.plant import PlantModel

    cfg = case_config(args.preset, args.set)
    res, tr = traced_simulate(cfg)
    m, rec = res.metrics, res.rec
    s_grid, before, after = res.s_grid, res.initial, res.profiles[0][1]
    model = PlantModel.from_config(cfg)
    # heights in the part's true coordinates (the profile's): the true tool, the tool at the motors' angles (the
    # true arm with rigid gears), and the law's path mapped there through its own error
    h_tool = rec["tool_height_mm"]
    h_motor = np.array([model.part.height_mm(*forward_kinematics(model.arm, a, b)) for a, b in zip(tr["th1"], tr["th2"],
                                                                                                    strict=True)])
    h_path = h_motor - (tr["z_path"] - tr["z_law"]) * 1e3
    h_d = m["path_height_mm"]
    s, Fn = rec["s_mm"], rec["Fn"]
    print(f"sine on {args.preset}: peak {m['fn_max_N'] / cfg.control.F_nmax_N:.3f} F_nmax, nominal "
          f"{m['fn_nominal_settled_N']:.1f} N, gouge {m['gouge_max_mm']:.3f} mm, removal "
          f"{m['feature_removed_vs_allowed']:.3f}; the flat cut to {h_d:.3f} mm")

    feat = cfg.workpiece.features[0]
    lam, a0, s0 = feat.wavelength_mm, feat.amplitude_mm, feat.start_mm
    # where the sine passes the flat's level: sin(2 pi (s - s0) / lam) = h_d / a0, on each flank
    u = np.arcsin(np.clip(h_d / a0, -1.0, 1.0)) / (2.0 * np.pi)  # (< 0: the level is below the nominal surface)
    crossings = sorted(x for k in range(int((feat.end_mm - s0) / lam) + 1)
                       for x in (s0 + lam * (k + 0.5 - u), s0 + lam * (k + 1.0 + u)) if s0 < x < feat.end_mm)
    print("\nthe gouge where the sine passes the flat's level (heights mm, parts um; + = above the flat's level):")
    print("   s mm  flank    gouge | Fn N | path vs level | motors vs path | gears' deflection | motor 1, 2 rad/s")
    for x in crossings:
        win = (s_grid > x - 0.3) & (s_grid < x + 0.3)
        cut = win & ((before - after) > REMOVED_MM) & (before > h_d)
        g = float(np.max(h_d - after[cut])) if cut.any() else 0.0
        i = int(np.argmin(np.abs(s - x)))
        flank = "falling" if np.cos(2 * np.pi * (x - s0) / lam) < 0 else "rising"
        print(f"  {x:5.2f}  {flank:7s}  {g:6.3f} | {Fn[i]:5.1f} | {(h_path[i] - h_d) * 1e3:+13.1f} | "
              f"{(h_motor[i] - h_path[i]) * 1e3:+14.1f} | {(h_tool[i] - h_motor[i]) * 1e3:+17.1f} | "
              f"{tr['thd1'][i]:+.4f} {tr['thd2'][i]:+.4f}")
    after_flat = (s > feat.end_mm + 1.0) & (s < feat.end_mm + 3.0)  # the flat after the sine, which sets the level
    med = {k: float(np.median(v[after_flat])) * 1e3 for k, v in
           (("path", h_path - h_d), ("motors", h_motor - h_path), ("gears", h_tool - h_motor))}
    print(f"  the flat after ({feat.end_mm + 1:g}-{feat.end_mm + 3:g} mm):  {np.median(Fn[after_flat]):5.1f} N | "
          f"{med['path']:+13.1f} | {med['motors']:+14.1f} | {med['gears']:+17.1f}")
    on = (s > s0 + 0.5) & (s < feat.end_mm - 0.5) & (Fn > 20.0)
    C_g, _ = np.polyfit(Fn[on], (h_tool - h_motor)[on] * 1e3, 1)
    sine = (s > s0) & (s < feat.end_mm)
    print(f"\nthe gears' deflection at the tool: {C_g:.2f} um/N (fit over the sine, Fn > 20 N); the motors stand still "
          f"(|v| < 1e-4 rad/s) {100 * np.mean(np.abs(tr['thd1'][sine]) < 1e-4):.0f} % / "
          f"{100 * np.mean(np.abs(tr['thd2'][sine]) < 1e-4):.0f} % of the sine (joint 1 / 2)")

    # the motors' own yield: how far they stand past the law's path (its error from the motor-side encoders, 10 Hz
    # zero-phase low-pass) against the force and its rate over the sine (a least-squares fit)
    from scipy.signal import butter, filtfilt

    b, a = butter(2, 10.0 * 2.0 * cfg.control.period_s)
    F_lp, past = filtfilt(b, a, Fn), -filtfilt(b, a, tr["error"]) * 1e6
    mid = (s > s0 + 2.0) & (s < feat.end_mm - 1.0)
    X = np.column_stack([F_lp[mid], np.gradient(F_lp, cfg.control.period_s)[mid] * 1e-3, np.ones(mid.sum())])
    coef, *_ = np.linalg.lstsq(X, past[mid], rcond=None)
    r2 = 1.0 - np.var(past[mid] - X @ coef) / np.var(past[mid])
    print(f"the motors past the law's path: {coef[0]:+.2f} um/N x Fn {coef[1]:+.1f} um per kN/s x dFn/dt "
          f"{coef[2]:+.0f} um (R^2 {r2:.2f}; swing {np.ptp(past[mid]):.0f} um)")

    order = np.argsort(s, kind="stable")

    def t_of_s(x):
        return np.interp(x, s[order], rec["t"][order])

    print("\nquasi-static cut: a tool at level + C (F - 60 N) (C = 0: rigid and held; the gears' alone: the floor of "
          "a law that holds the motors still):")
    print("  C um/N | gouge mm | removal | largest Fn N")
    for C in (0.0, 0.5, 1.0, 1.5, round(float(C_g), 2), 3.0, 3.5):
        q = quasi_static_cut(cfg, s_grid, before, t_of_s, C)
        print(f"  {C:6.2f} | {q['gouge_mm']:8.3f} | {q['removal']:7.3f} | {q['F_max_N']:6.0f}")

    if args.out is not None:
        plot(args.out / "trace.png", s, s_grid, before, after, h_d, h_tool, h_motor, h_path, rec, tr, feat)
        print(f"\nwrote {args.out / 'trace.png'}")


def plot(path: Path, s, s_grid, before, after, h_d, h_tool, h_motor, h_path, rec, tr, feat) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lo, hi = feat.start_mm - 2.0, feat.end_mm + 3.0
    sel, mg = (s > lo) & (s < hi), (s_grid > lo) & (s_grid < hi)
    fig, ax = plt.subplots(5, 1, figsize=(12, 15), sharex=True)
    ax[0].plot(s_grid[mg], before[mg], "k", lw=1, label="surface before")
    ax[0].plot(s_grid[mg], after[mg], "b", lw=1.2, label="surface after")
    ax[0].axhline(h_d, color="g", ls="--", label=f"the level the flat was cut to ({h_d:.3f} mm)")
    ax[0].plot(s[sel], h_tool[sel], "r", lw=0.7, label="true tool")
    ax[0].plot(s[sel], h_motor[sel], "m", lw=0.7, label="the tool at the motors' angles (rigid gears)")
    ax[0].plot(s[sel], h_path[sel], "y", lw=0.9, label="the law's path (motors on it: no error)")
    ax[0].set_ylabel("height [mm]")
    ax[0].set_ylim(-0.45, 0.35)
    ax[0].legend(fontsize=7, ncol=2)
    gouge = np.where(((before - after) > REMOVED_MM) & (before > h_d), h_d - after, np.nan)
    ax[1].plot(s_grid[mg], gouge[mg] * 1e3, "b")
    ax[1].axhline(50.0, color="r", ls=":", label="the target (50 um)")
    ax[1].set_ylabel("cut below the flat's level [um]\n(where it stood above)")
    ax[1].legend(fontsize=7)
    ax[2].plot(s[sel], rec["Fn"][sel], "k", lw=0.6, label="Fn (true)")
    ax[2].plot(s[sel], rec["Fn_measured"][sel], "r", lw=0.6, label="Fn as the law reads it (tared, 1.9 ms old)")
    ax[2].axhline(60.0, color="g", ls="--")
    ax[2].set_ylabel("N")
    ax[2].legend(fontsize=7)
    ax[3].plot(s[sel], tr["thd1"][sel], "b", lw=0.6, label="motor 1")
    ax[3].plot(s[sel], tr["thd2"][sel], "r", lw=0.6, label="motor 2")
    ax[3].set_ylabel("motor velocity [rad/s]")
    ax[3].set_ylim(-0.03, 0.03)
    ax[3].legend(fontsize=7)
    ax[4].plot(s[sel], (h_tool - h_motor)[sel] * 1e3, "k", lw=0.7, label="gears' deflection: true tool - motors' tool")
    ax[4].plot(s[sel], (h_motor - h_path)[sel] * 1e3, "r", lw=0.7, label="motors' tool - the law's path")
    ax[4].plot(s[sel], (h_path - h_d)[sel] * 1e3, "y", lw=0.9, label="the law's path - the flat's level")
    ax[4].set_ylabel("um (+ = away from the part)")
    ax[4].set_xlabel("s [mm]")
    ax[4].legend(fontsize=7)
    for a in ax:
        a.grid(alpha=0.3)
    plt.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.savefig(path, dpi=70)


if __name__ == "__main__":
    main()
