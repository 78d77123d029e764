"""One of the targets table's cases on a plant preset, traced mm by mm along the pass for the regulated nominal:
the force, the position integral's push along n, the reference's normal error from the motor-side tool (> 0: the
tool behind its path) and the registration's path offset (medians over each mm of s).

    .venv/bin/python tools/nominal_trace.py "sine 0.3 mm" [--preset industrial] [--set KEY=VALUE ...]

The case is tools/law_table.py's (--robust: the regulated nominal, the tare, the robust keys, the friction
compensation at 0.8 x the preset's Coulomb friction), run through grind.sim.simulate with the law's state recorded
after every cycle (tools/step_trace.py's recorder).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tools import step_trace as st  # noqa: E402


def run(label: str, preset: str = "industrial", extra: list[str] | None = None):
    """(config, SimResult, law's state columns) of the targets table's case `label` on the preset."""
    return st.run_case(label, preset, extra)


def table(cfg, res, law, bin_mm: float = 1.0) -> list[dict]:
    """Per bin of s (the first pass): its start, the time it is reached, the medians of Fn [N], the integral's
    push along n [N], the tool's normal error [um] and the path offset [um]."""
    from controller.law import _normal_mass

    rec = res.rec
    s, Fn, t = rec["s_mm"], rec["Fn"], rec["t"]
    first = t < cfg.pass_duration_s
    m_n = _normal_mass(cfg)
    rows = []
    for lo in np.arange(0.0, cfg.workpiece.length_mm, bin_mm):
        sel = first & (s >= lo) & (s < lo + bin_mm)
        if not sel.any():
            continue
        rows.append(dict(s_mm=float(lo), t_s=float(t[sel][0]), Fn_N=float(np.median(Fn[sel])),
                         integral_N=float(np.median(law["integral"][sel]) * m_n),
                         error_um=float(np.median(law["zref_err"][sel]) * 1e6),
                         offset_um=float(np.median(law["offset"][sel]) * 1e6)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("case", help="a label of tools/law_table.py's TARGET_CASES, e.g. 'sine 0.3 mm'")
    ap.add_argument("--preset", default="industrial")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    cfg, res, law = run(args.case, args.preset, args.set)
    m = res.metrics
    print(f"{args.case}, {args.preset}: nominal {m['fn_nominal_settled_N']:.1f} N, peak "
          f"{m['fn_max_N'] / cfg.control.F_nmax_N:.3f} F_nmax, gouge {m['gouge_max_mm']:.3f} mm, first contact "
          f"{m['first_contact_s']:.3f} s")
    print("| s [mm] | t [s] | Fn [N] | integral along n [N] | tool error [um] | offset [um] |")
    print("|---|---|---|---|---|---|")
    for r in table(cfg, res, law):
        print(f"| {r['s_mm']:.0f} | {r['t_s']:.3f} | {r['Fn_N']:.1f} | {r['integral_N']:+.2f} | "
              f"{r['error_um']:+.0f} | {r['offset_um']:.1f} |")


if __name__ == "__main__":
    main()
