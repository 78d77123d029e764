"""Where the 1 mm lump's cut is lost on the industrial preset (docs/robust_control.md, "Where the 1 mm lump's cut is
lost"): the force along the lump against the law's limit, the removal it buys, and the window a mean force must stay
in for the removal target (within 5 % of what the cap allows) and the peak target (<= 1.03 F_nmax) together.

    .venv/bin/python tools/lump_cap_budget.py [--out docs/runs/lump_cap_budget] [--set KEY=VALUE ...]

Offline, 1 kHz, one cycle of delay, the configuration `tools/law_table.py --robust` runs on the preset. Runs each
configuration below (the shipped one, the periodic ripple, and what else --variant names), prints one line per
millimetre of the lump and the budget, and draws lump_cap_budget.png.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import law_table as lt  # noqa: E402

from hil_core.config_load import load_config  # noqa: E402
from hil_core.contact import ContactParams  # noqa: E402
from hil_core.metrics import cap_depth_mm  # noqa: E402

PERIODIC = ["control.force_limit.ripple_periodic=true"]
NOTCH = ["control.force_limit.surface_notch_spindle=true"]
CAP_REG = ["control.force_limit.cap_regulation_per_s=20", "control.force_limit.cap_regulation_back_per_s=100",
           "control.force_limit.cap_regulation_after_s=0.05"]
VARIANTS = {
    "shipped": [],
    "periodic ripple": PERIODIC,
    "surface notch": NOTCH,
    "both, margin_N 4.5, cap regulation": [*PERIODIC, *NOTCH, "control.force_limit.margin_N=4.5", *CAP_REG],
}


def run(extra: list[str]):
    """One pass over the 1 mm lump; the law's limit recorded each cycle."""
    import grind.sim as gs

    cfg = load_config(lt.ROOT / "configs" / lt.LUMP, [*lt.REGULATED, *lt.preset_overrides("industrial"),
                                                      *lt.robust_overrides("industrial", 0.8), *extra])
    f_lim = []
    make = gs.make_law

    def recording(c):
        law = make(c)
        shift = law._shift

        def traced(s, dt, *a):
            out = shift(s, dt, *a)
            f_lim.append(law.F_lim + law.cap_correction_N if law.zs is not None else math.nan)
            return out

        law._shift = traced
        return law

    gs.make_law = recording
    try:
        res = gs.simulate(cfg)
    finally:
        gs.make_law = make
    return cfg, res, np.array(f_lim)


def period_mean(x: np.ndarray, n: int) -> np.ndarray:
    return np.convolve(x, np.ones(n) / n, mode="same")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=lt.ROOT / "docs" / "runs" / "lump_cap_budget")
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE on every configuration")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    from scipy.optimize import brentq

    results, summary = {}, {}
    for name, extra in VARIANTS.items():
        cfg, res, f_lim = run([*extra, *args.set])
        r, m = res.rec, res.metrics
        F_nmax = cfg.control.F_nmax_N
        contact = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
        from controller.law import spindle_hz

        n_period = max(1, round(1.0 / (spindle_hz(cfg) * cfg.control.period_s)))  # one spindle period, cycles
        s, t = r["s_mm"], r["t"]
        F_mean = period_mean(r["Fn"], 2 * n_period + 1)
        lo, hi, _ = cfg.workpiece.features[0].middle_mm()
        mid = (s >= lo) & (s <= hi)
        # the crest over the mean: the largest sub-step peak within one spindle period of each cycle, over its mean
        win = np.lib.stride_tricks.sliding_window_view(np.pad(r["Fn_peak"], n_period, mode="edge"), 2 * n_period + 1)
        envelope = win.max(axis=1)
        crest_rel = float(np.max((envelope[mid] - F_mean[mid]) / F_mean[mid]))
        # the cut against what the cap allows, along s
        sg, before, after = res.s_grid, res.profiles[0][0], res.profiles[0][1]
        order = np.argsort(s, kind="stable")
        t_cross = np.interp(sg, s[order], t[order])
        allowed = np.maximum(before - np.maximum(m["path_height_mm"], before - cap_depth_mm(cfg, contact, t_cross)), 0)
        cut = np.maximum(before - after, 0.0)
        # the mean force that cuts 0.95 of the cap's depth (the drifted part at mid-lump), and the most a mean may be
        # with this crest for a peak within 1.03 F_nmax
        t_mid = float(np.interp(0.5 * (lo + hi), s[order], t[order]))
        S_cap = float(cap_depth_mm(cfg, contact, [t_mid])[0])
        drift = 1.0 + (cfg.plant.process.coefficient_drift_pct / 100.0) * t_mid / cfg.pass_duration_s
        F95 = brentq(lambda F, c=contact, d=drift, S=S_cap: c.depth_for_force(F / d) / S - 0.95, 1.0, F_nmax)
        spindle = cfg.plant.process.spindle_vibration_pct
        w = np.linspace(0.0, 2.0 * math.pi, 20001)
        spindle_crest = float(np.max(spindle[0] / 100 * np.sin(w) + spindle[1] / 100 * np.sin(2 * w)))
        summary[name] = {
            "peak_over_F_nmax": round(m["fn_max_N"] / F_nmax, 4),
            "removed_vs_allowed": m["feature_removed_vs_allowed"],
            "limit_N_middle": round(float(np.nanmedian(f_lim[mid])), 2),
            "mean_force_N_middle_median": round(float(np.median(F_mean[mid])), 2),
            "mean_force_N_middle_range": [round(float(F_mean[mid].min()), 2), round(float(F_mean[mid].max()), 2)],
            "crest_over_mean_middle_max": round(crest_rel, 4),
            "spindle_crest_alone": round(spindle_crest, 4),
            "mean_for_95pct_N": round(F95, 2),
            "mean_at_most_N_for_peak": round(1.03 * F_nmax / (1.0 + crest_rel), 2),
            "mean_at_most_N_spindle_alone": round(1.03 * F_nmax / (1.0 + spindle_crest), 2),
        }
        results[name] = (s, r["Fn_peak"], F_mean, f_lim, sg, cut, allowed, F95, F_nmax, (lo, hi))
        print(f"== {name}: " + json.dumps(summary[name]))
        for x in np.arange(lo - 2.0, hi + 2.01, 1.0):
            i, j = int(np.argmin(abs(s - x))), int(np.argmin(abs(sg - x)))
            print(f"   s {x:5.1f} mm  limit {f_lim[i]:6.1f} N  mean {F_mean[i]:6.1f} N  cut {cut[j]:.3f} / allowed "
                  f"{allowed[j]:.3f} mm")
    (args.out / "lump_cap_budget.json").write_text(json.dumps(summary, indent=2) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(results), figsize=(5.2 * len(results), 7.5), sharex=True, squeeze=False)
    for k, (name, (s, pk, Fm, fl, sg, cut, allowed, F95, F_nmax, (lo, hi))) in enumerate(results.items()):
        a = axes[0][k]
        sel = (s > lo - 3.0) & (s < hi + 3.0)
        a.plot(s[sel], pk[sel], lw=0.5, color="0.6", label="Fn (true, sub-step peak)")
        a.plot(s[sel], Fm[sel], lw=1.5, color="C0", label="Fn over two spindle periods")
        a.plot(s[sel], fl[sel], lw=1.2, color="C3", ls="--", label="the law's limit")
        a.axhline(F_nmax, color="k", lw=0.8)
        a.axhline(1.03 * F_nmax, color="k", lw=0.8, ls=":", label="F_nmax, 1.03 F_nmax")
        a.axhspan(F95, 1.03 * F_nmax / (1.0 + summary[name]["crest_over_mean_middle_max"]), color="C2", alpha=0.25,
                  label="mean for removal >= 0.95 and peak <= 1.03")
        a.axvspan(lo, hi, color="0.9", zorder=0)
        a.set_ylim(100, 165)
        a.set_title(f"{name}\npeak {summary[name]['peak_over_F_nmax']:.3f} F_nmax, removal "
                    f"{summary[name]['removed_vs_allowed']:.3f}", fontsize=9)
        a.set_ylabel("N")
        if k == 0:
            a.legend(fontsize=7, loc="lower center")
        b = axes[1][k]
        g = (sg > lo - 3.0) & (sg < hi + 3.0)
        b.plot(sg[g], cut[g], color="C0", label="cut")
        b.plot(sg[g], allowed[g], color="C3", ls="--", label="what the cap allows (drifted part)")
        b.plot(sg[g], 0.95 * allowed[g], color="C2", ls=":", label="0.95 of it")
        b.axvspan(lo, hi, color="0.9", zorder=0)
        b.set_xlabel("s [mm] (grey: the metric's middle half)")
        b.set_ylabel("mm")
        if k == 0:
            b.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / "lump_cap_budget.png", dpi=110)
    print(f"wrote {args.out / 'lump_cap_budget.png'}")


if __name__ == "__main__":
    main()
