"""The "Control laws at daemon rates" table and plot of docs/paper.md: every law on every case, offline.

    .venv/bin/python tools/law_table.py [--out docs/runs/laws_lump_1mm] > /tmp/laws.md

Runs in parallel (one process per simulation), prints the Markdown table, writes the three laws on the
1 mm lump (1 kHz, one cycle of delay) to OUT/plots.png.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

ROOT = Path(__file__).resolve().parent.parent
LAWS = ("paper", "admittance", "force_limit")
LUMP = "paper_case3_lump_1mm.yaml"
# (label, config, overrides); the lump cases are paper_case3_lump_1mm.yaml (1 kHz, delay 1) unless said
CASES = (
    ("case 1, pit 1 mm", "paper_case1_pit.yaml", []),
    ("case 2, lump 0.1 mm", "paper_case2_lump_0p1mm.yaml", []),
    ("case 3, lump 1 mm, law at 20 kHz", LUMP, ["control.period_s=0.00005"]),
    ("Fig. 6 config (kn = 0)", "paper_fig6_position_only.yaml", []),
    ("lump 1 mm, 1 kHz, delay 1", LUMP, []),
    ("lump 1 mm, 1 kHz, delay 2", LUMP, ["plant.command_delay_cycles=2"]),
    ("lump 1 mm, 2 kHz, delay 1", LUMP, ["control.period_s=0.0005"]),
    ("lump 1 mm, 2 kHz, delay 2", LUMP, ["control.period_s=0.0005", "plant.command_delay_cycles=2"]),
    ("sharp step 0.6 mm (0.2 mm edge)", LUMP, ["workpiece.features=[{kind: step, at_mm: 15, height_mm: 0.6, "
                                               "edge_mm: 0.2}]"]),
    ("cap 120 N", LUMP, ["control.F_nmax_N=120"]),
    ("contact model x0.5 (width 5 mm)", LUMP, ["control.contact_model.width_mm=5"]),
    ("contact model x2 (width 20 mm)", LUMP, ["control.contact_model.width_mm=20"]),
    ("sensor noise 0.3 N rms", LUMP, ["plant.sensor.noise_std_N=0.3"]),
    ("sensor noise 1 N rms", LUMP, ["plant.sensor.noise_std_N=1.0"]),
)


def _one(args):
    config, overrides = args
    from grind.sim import simulate
    from hil_core.config_load import load_config

    cfg = load_config(ROOT / "configs" / config, overrides)
    res = simulate(cfg)
    return res.metrics, (res.rec["s_mm"], res.rec["Fn"], res.s_grid, res.initial, res.profiles[0][1])


def fmt(v, nd=1):
    return "-" if v is None else f"{v:.{nd}f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "docs" / "runs" / "laws_lump_1mm"))
    args = ap.parse_args()
    jobs = [(c, [f"control.law={law}", *ov]) for _, c, ov in CASES for law in LAWS]
    with ProcessPoolExecutor() as ex:
        results = list(ex.map(_one, jobs))
    print("| case | law | peak Fn [N] | median [N] | std [N] | cut [mm] | gouge [mm] | contact loss [ms] |")
    print("|---|---|---|---|---|---|---|---|")
    i = 0
    for label, _, _ in CASES:
        for law in LAWS:
            m = results[i][0]
            i += 1
            st = "" if m["status"] == "ok" else f" ({m['status']})"
            print(f"| {label} | {law}{st} | {fmt(m['fn_max_N'])} | {fmt(m['fn_feature_median_N'])} | "
                  f"{fmt(m['fn_feature_std_N'])} | {fmt(m['feature_removed_mm'], 3)} | {fmt(m['gouge_max_mm'], 3)} | "
                  f"{fmt(m['contact_loss_ms'], 0)} |")
    plot_lump([results[4 * len(LAWS) + k][1] for k in range(len(LAWS))], Path(args.out))


def plot_lump(series, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from hil_core.workpiece import AIR_MM

    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(2, 1, figsize=(9, 7.5), constrained_layout=True, sharex=True)
    for law, (s, fn, s_grid, _initial, after) in zip(LAWS, series, strict=True):
        ax[0].plot(s, fn, lw=0.9, label=law)
        h = np.array(after, dtype=float)
        h[h <= AIR_MM + 1.0] = np.nan
        ax[1].plot(s_grid, h, lw=1.0, label=f"after the pass: {law}")
    h0 = np.array(series[0][3], dtype=float)
    h0[h0 <= AIR_MM + 1.0] = np.nan
    ax[1].plot(series[0][2], h0, "k-", lw=0.8, label="initial surface")
    ax[0].axhline(150.0, color="r", ls="--", lw=1, label="F_nmax = 150 N")
    ax[1].axhline(-0.145, color="g", ls=":", lw=1, label="desired tool path")
    ax[0].set_ylabel("normal force Fn [N] (plant)")
    ax[0].set_title("1 mm lump, control 1 kHz, one cycle of command delay, 20 kHz physics")
    ax[1].set_ylabel("surface height [mm]")
    ax[1].set_xlabel("position along the part s [mm]")
    ax[1].set_ylim(-0.4, 1.1)
    ax[0].set_xlim(0, 30)
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(loc="upper right", fontsize=8)
    fig.savefig(out / "plots.png", dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    main()
