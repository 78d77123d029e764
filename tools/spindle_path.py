"""The path's transfer at the spindle's frequency and its 2nd harmonic, from the normal force the law commands to
the one it measures (control.force_limit.spindle_cancel_path_gain / _path_phase_deg), identified offline.

    .venv/bin/python tools/spindle_path.py [--case "lump 1 mm"] [--probe-pct 2] [--set KEY=VALUE ...]

Runs the targets table's case (tools/law_table.py --robust, the industrial preset) three times: with the spindle
cancellation's command held at 0, and held at a probe of probe-pct % of the mean force at 1x and at 2x the spindle's
frequency (the LMS off). The runs are deterministic, so the difference of the measured force's demodulated component
(relative to its 10 Hz mean, over a window of the run) is the path's response to the probe alone: G = dE / U.
Prints G's gain and phase lag per window: the flat before the feature (nominal force) and the feature's top.
"""

from __future__ import annotations

import argparse
import cmath
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tools.law_table import REGULATED, ROOT, TARGET_CASES, preset_overrides, robust_overrides  # noqa: E402

WINDOWS_MM = {"flat (6-9 mm)": (6.0, 9.0), "feature top (13-17 mm)": (13.0, 17.0)}


def run(config: str, overrides: list[str], probe: tuple[int, complex] | None):
    import grind.sim as sim
    from hil_core.config_load import load_config

    cfg = load_config(ROOT / "configs" / config, overrides)
    make = sim.make_law

    def make_probed(c):
        law = make(c)
        sc = law.spindle_cancel
        sc.adapt = False
        sc.U = [0j] * sc.harmonics
        if probe is not None:
            sc.U[probe[0]] = probe[1]
        return law

    sim.make_law = make_probed
    try:
        res = sim.simulate(cfg)
    finally:
        sim.make_law = make
    return res, cfg


def component(rec, w: float, s_lo: float, s_hi: float) -> complex:
    """The measured force's relative excursion's complex amplitude at w over the window: e = Re(E e^{jwt})."""
    t, Fn, s = rec["t"], rec["Fn_measured"], rec["s_mm"]
    m = (s >= s_lo) & (s <= s_hi) & (rec["pass_index"] == rec["pass_index"].max())
    t, Fn = t[m], Fn[m]
    # the 10 Hz mean as the law takes it is slow next to w: a straight line over the window is taken out instead
    trend = np.polyval(np.polyfit(t, Fn, 2), t)
    e = (Fn - trend) / trend
    return complex(2.0 * np.mean(e * np.exp(-1j * w * t)))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="lump 1 mm")
    ap.add_argument("--preset", default="industrial")
    ap.add_argument("--probe-pct", type=float, default=2.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    from controller.law import spindle_hz

    (config, ov), = [(c, o) for label, c, o in TARGET_CASES if label == args.case]
    overrides = [*REGULATED, *ov, *preset_overrides(args.preset), *robust_overrides(args.preset, 0.8),
                 "control.force_limit.spindle_cancel=true", *args.set]
    base, cfg = run(config, overrides, None)
    w = 2.0 * math.pi * (cfg.control.force_limit.spindle_cancel_frequency_hz or spindle_hz(cfg))
    p = args.probe_pct / 100.0
    print(f"{args.case}, {args.preset}, delay {cfg.plant.command_delay_cycles} cycles, f = {w / 2 / math.pi:.2f} Hz, "
          f"probe {args.probe_pct:g} % of the mean force")
    for h in (0, 1):
        probed, _ = run(config, overrides, (h, complex(p)))
        for name, (lo, hi) in WINDOWS_MM.items():
            e0 = component(base.rec, (h + 1) * w, lo, hi)
            e1 = component(probed.rec, (h + 1) * w, lo, hi)
            G = (e1 - e0) / p
            print(f"  {h + 1}x, {name}: gain {abs(G):.3f}, phase lag {-math.degrees(cmath.phase(G)):.1f} deg; "
                  f"the spindle's component as measured {abs(e0) * 100:.2f} %")


if __name__ == "__main__":
    main()
