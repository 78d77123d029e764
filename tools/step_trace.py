"""The sharp 0.6 mm step on a plant preset, traced: the force along the pass, the depth cut against the depths at the
limit and at F_nmax (the removal metric's "what the cap allows"), and the law's own state (the limit's engagement, the
position loop's error at the cap, the position integral's push), without and with the keys given.

    .venv/bin/python tools/step_trace.py [--preset industrial] [--set KEY=VALUE ...] \
        [--out docs/runs/step_0p6mm_industrial]

The case is tools/law_table.py's (--robust: the regulated nominal, the tare, the robust keys, the friction
compensation). Writes OUT/trace.png and prints where the nominal's window and the removal's window stand.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tools import law_table as lt  # noqa: E402

STEP_LABEL = "sharp step 0.6 mm"


class _Traced:
    """The law, its state recorded after every cycle (the limit's engagement, its force F_lim, the reference's normal
    error from the tool, the integral's push along n, the registration's offset)."""

    def __init__(self, law):
        self.__dict__["_law"], self.__dict__["rows"] = law, []

    def __getattr__(self, k):
        return getattr(self._law, k)

    def __setattr__(self, k, v):
        setattr(self._law, k, v)

    def __call__(self, state, dt):
        out = self._law(state, dt)
        L = self._law
        nx, ny = L.frame.nx, L.frame.ny
        z = out.x * nx + out.y * ny
        zref = out.x_d * nx + out.y_d * ny + out.shift_normal_m
        reg = L.registration
        self.rows.append((L._engaged, L.F_lim, zref - z, (L._ix * nx + L._iy * ny) * L.ki,
                          reg.offset_m if reg is not None else 0.0))
        return out


def run(preset: str, extra: list[str]):
    """(config, SimResult, law's state columns) of the step on the preset with the table's --robust keys."""
    return run_case(STEP_LABEL, preset, extra)


def run_case(label: str, preset: str = "industrial", extra: list[str] | None = None):
    """(config, SimResult, law's state columns) of the targets table's case `label` on the preset with the table's
    --robust keys."""
    import grind.sim as gs
    from hil_core.config_load import load_config

    _, name, ov = next(c for c in lt.TARGET_CASES if c[0] == label)
    cfg = load_config(ROOT / "configs" / name, [*lt.REGULATED, *ov, *lt.preset_overrides(preset),
                                                *lt.robust_overrides(preset, 0.8), *(extra or [])])
    made = {}
    make = gs.make_law

    def traced(c):
        made["law"] = _Traced(make(c))
        return made["law"]

    gs.make_law = traced
    try:
        res = gs.simulate(cfg)
    finally:
        gs.make_law = make
    a = np.array(made["law"].rows)
    return cfg, res, dict(engaged=a[:, 0], F_lim=a[:, 1], zref_err=a[:, 2], integral=a[:, 3], offset=a[:, 4])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="industrial")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="the second run's overrides")
    ap.add_argument("--out", default=str(ROOT / "docs" / "runs" / "step_0p6mm_industrial"))
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from controller.law import _normal_mass
    from hil_core.contact import ContactParams
    from hil_core.metrics import cap_depth_mm

    runs = [("as configured", [])] + ([("with " + ", ".join(args.set), args.set)] if args.set else [])
    fig, ax = plt.subplots(4, 1, figsize=(11, 12), sharex=True)
    for label, extra in runs:
        cfg, res, law = run(args.preset, extra)
        rec, m = res.rec, res.metrics
        s, Fn, t = rec["s_mm"], rec["Fn"], rec["t"]
        before, after = res.profiles[0]
        sg = res.s_grid
        pc = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
        order = np.argsort(s, kind="stable")
        t_grid = np.interp(sg, s[order], t[order])
        ax[0].plot(s, Fn, lw=0.6, label=f"Fn, {label}")
        ax[1].plot(sg, (before - after) * 1e3, lw=1.0, label=f"cut, {label}")
        ax[2].plot(s, law["zref_err"] * 1e6, lw=0.6, label=f"reference - tool along n, {label}")
        ax[3].plot(s, law["integral"] * _normal_mass(cfg), lw=0.8,
                   label=f"the position integral's push along n, {label}")
        tc = m["first_contact_s"]
        print(f"{label}: peak {m['fn_max_N'] / cfg.control.F_nmax_N:.3f} F_nmax, "
              f"nominal {m['fn_nominal_settled_N']:.1f} N "
              f"(p5-p95 {m['fn_nominal_settled_p5_N']:.1f}-{m['fn_nominal_settled_p95_N']:.1f}), removal "
              f"{m['feature_removed_vs_allowed']:.3f}, gouge {m['gouge_max_mm']:.3f} mm")
        hi = (s >= 15.5) & (s <= cfg.workpiece.length_mm - 2)
        print(f"    first contact {tc:.3f} s; the nominal's window from s = {np.interp(tc + 0.2, t, s):.1f} mm; "
              f"after the edge the cap holds {np.median(Fn[hi]):.1f} N (median, 15.5 mm to the chamfer) against "
              f"its limit {np.median(law['F_lim'][hi]):.1f} N")
    ax[0].plot(s, law["F_lim"], "k--", lw=0.8, label="the limit F_lim")
    ax[0].axhline(cfg.control.F_nmax_N, color="r", ls=":", label="F_nmax")
    ax[0].axhspan(57, 63, color="g", alpha=0.15, label="nominal target 57-63 N")
    ax[0].axvspan(np.interp(tc + 0.2, t, s), 13.9, color="y", alpha=0.15, label="the nominal's window")
    ax[0].set_ylabel("N")
    ax[0].set_ylim(0, 165)
    cap = cap_depth_mm(cfg, pc, t_grid)
    h_d = m["path_height_mm"]
    ax[1].plot(sg, np.minimum(cap, before - h_d) * 1e3, "r:", label="what the cap allows (depth at F_nmax, drifted)")
    ax[1].axvspan(15.2, 17.2, color="y", alpha=0.2, label="the removal's window")
    ax[1].set_ylim(0, 800)
    ax[1].set_ylabel("um")
    ax[2].set_ylabel("um")
    ax[2].set_ylim(-100, 300)
    ax[3].set_ylabel("N")
    ax[3].set_xlabel("s [mm]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="upper left")
    ax[3].set_xlim(0, cfg.workpiece.length_mm)
    fig.suptitle(f"sharp 0.6 mm step, {args.preset} preset, force_limit, regulated 60 N (tools/step_trace.py)")
    fig.tight_layout()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig.savefig(out / "trace.png", dpi=72)
    print(f"wrote {out / 'trace.png'}")


if __name__ == "__main__":
    main()
