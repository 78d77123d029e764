"""The laws x cases table and plot of docs/paper.md, and the regulated-nominal targets table of
docs/robust_control.md: every law on every case, offline, one column group per plant preset.

    .venv/bin/python tools/law_table.py [--presets ideal,industrial] [--out docs/runs/laws_lump_1mm] > /tmp/laws.md
    .venv/bin/python tools/law_table.py --targets-only --robust --presets ideal,industrial,industrial_harsh

Runs in parallel (one process per simulation), prints the Markdown tables, writes the three laws on the
1 mm lump (1 kHz, one cycle of delay, the first preset) to OUT/plots.png. A preset is `plant.preset`
(configs/plants/NAME.yaml); on every preset but the ideal one the controller tares its F/T sensor
(control.tare), as a cell does. The targets table: force_limit with the tare and a regulated nominal
force of 60 N (control.nominal_force_N) on the five cases of the robustness targets. The laws are the
registry's (hil_core/laws.py).
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from hil_core.laws import LAWS as LAW_REGISTRY  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LAWS = LAW_REGISTRY.names()  # the table's columns: every law installed (`grind laws`), the built-ins first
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


TARGET_CASES = (
    ("lump 1 mm", "paper_case3_lump_1mm.yaml", []),
    ("lump 0.1 mm", "paper_case2_lump_0p1mm.yaml", []),
    ("pit 1 mm", "paper_case1_pit.yaml", []),
    ("sharp step 0.6 mm", LUMP, ["workpiece.features=[{kind: step, at_mm: 15, height_mm: 0.6, edge_mm: 0.2}]"]),
    ("sine 0.3 mm", LUMP, ["workpiece.features=[{kind: sine, start_mm: 10, end_mm: 24, amplitude_mm: 0.3, "
                           "wavelength_mm: 7}]"]),
)
REGULATED = ["control.law=force_limit", "control.tare.enabled=true", "control.nominal_force_N=60"]


# what a cell does about a non-ideal plant (configs/case3_1khz_force_limit_industrial.yaml, docs/robust_control.md):
# the law's own options; the friction compensation is the preset's Coulomb friction times --friction-identified
ROBUST = ["control.force_limit.surface_velocity_hz=20", "control.force_limit.margin_N=7.5",
          "control.force_limit.ripple_margin_gain=1.25", "control.force_limit.horizon_includes_sensor_delay=true",
          "control.registration.drift_time_constant_s=0.12", "control.registration.drift_rate_mm_s=0.024",
          "control.registration.drift_rate_contact_fraction=0.1", "control.position_integral_rad_s=20",
          "control.force_limit.release_scale=1", "control.force_limit.release_rate_N_per_s=4500",
          "control.registration.light_contact_integral_hold_N=[10, 54]",
          "control.registration.handover_integral_bleed_per_s=5",
          "control.registration.handover_integral_bleed_restore_s=0.25",
          "control.registration.drift_backoff_max_mm_s=0.06",
          "control.torque_scale.enabled=true", "control.torque_scale.adapt=false",
          "control.torque_scale.force_compensation_fraction=0.98"]


def robust_overrides(preset: str, identified: float) -> list[str]:
    """ROBUST plus a friction compensation of `identified` x the preset's Coulomb friction and the preset's gear
    stiffness (as identified); none on ideal."""
    if preset == "ideal":
        return []
    import yaml

    joints = yaml.safe_load((ROOT / "configs" / "plants" / f"{preset}.yaml").read_text())["plant"].get("joints", {})
    fc = [round(identified * c, 4) for c in joints.get("coulomb_Nm", [0.0, 0.0])]
    out = [*ROBUST, f"control.friction_compensation_Nm=[{fc[0]}, {fc[1]}]"]
    k = joints.get("stiffness_Nm_per_rad")  # null or absent: rigid joints, no gears to pull the path back by
    if k is not None:  # the gears' stiffness as identified: the path's pull-back over a pit
        out.append(f"control.force_limit.gear_stiffness_Nm_per_rad=[{k[0]}, {k[1]}]")
    return out


def preset_overrides(preset: str) -> list[str]:
    """The overrides that put a case on a plant preset (the ideal one: today's default plant)."""
    if preset == "ideal":
        return ["plant.preset=ideal"] if (ROOT / "configs" / "plants" / "ideal.yaml").is_file() else []
    return [f"plant.preset={preset}", "control.tare.enabled=true"]


def _one(args):
    config, overrides = args
    from grind.sim import simulate
    from hil_core.config import ConfigError
    from hil_core.config_load import load_config

    try:
        cfg = load_config(ROOT / "configs" / config, overrides)
    except ConfigError as e:
        return {"status": f"config: {e}"}, None
    res = simulate(cfg)
    return res.metrics, (res.rec["s_mm"], res.rec["Fn"], res.s_grid, res.initial, res.profiles[0][1],
                         res.rec["error_normal_m"])


def fmt(v, nd=1):
    return "-" if v is None else f"{v:.{nd}f}"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "docs" / "runs" / "laws_lump_1mm"))
    ap.add_argument("--presets", default="ideal,industrial", help="comma-separated plant presets, one column "
                    "group each")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an override for the targets table's runs (repeatable)")
    ap.add_argument("--targets-only", action="store_true", help="only the regulated-nominal targets table")
    ap.add_argument("--robust", action="store_true", help="the targets table with what a cell does about a "
                    "non-ideal preset (ROBUST, and the friction compensation below)")
    ap.add_argument("--friction-identified", type=float, default=0.8, help="with --robust: the friction "
                    "compensation as this fraction of the preset's Coulomb friction (default 0.8)")
    args = ap.parse_args()
    presets = [p for p in args.presets.split(",") if p]
    robust = {pr: robust_overrides(pr, args.friction_identified) if args.robust else [] for pr in presets}
    if args.targets_only:
        tjobs = [(c, [*REGULATED, *ov, *preset_overrides(pr), *robust[pr], *args.set]) for _, c, ov in TARGET_CASES
                 for pr in presets]
        with ProcessPoolExecutor() as ex:
            print_targets(presets, list(ex.map(_one, tjobs)))
        return
    jobs = [(c, [f"control.law={law}", *ov, *preset_overrides(pr)]) for _, c, ov in CASES for law in LAWS
            for pr in presets]
    tjobs = [(c, [*REGULATED, *ov, *preset_overrides(pr), *robust[pr], *args.set]) for _, c, ov in TARGET_CASES
             for pr in presets]
    with ProcessPoolExecutor() as ex:
        results = list(ex.map(_one, jobs + tjobs))
    tresults, results = results[len(jobs):], results[:len(jobs)]
    cols = ("peak Fn [N]", "median [N]", "cut [mm]", "gouge [mm]", "contact loss [ms]")
    print("| case | law | " + " | ".join(f"{pr}: {c}" for pr in presets for c in cols) + " |")
    print("|---|---|" + "---|" * (len(cols) * len(presets)))
    i = 0
    for label, _, _ in CASES:
        for law in LAWS:
            cells = []
            for _pr in presets:
                m = results[i][0]
                i += 1
                if m["status"] != "ok":
                    cells += [m["status"]] + ["-"] * (len(cols) - 1)
                    continue
                cells += [fmt(m["fn_max_N"]), fmt(m["fn_feature_median_N"]), fmt(m["feature_removed_mm"], 3),
                          fmt(m["gouge_max_mm"], 3), fmt(m["contact_loss_ms"], 0)]
            print(f"| {label} | {law} | " + " | ".join(cells) + " |")
    print()
    print_targets(presets, tresults)
    plot_lump([results[(4 * len(LAWS) + k) * len(presets)][1] for k in range(len(LAWS))], Path(args.out))
    plot_targets(presets, tresults, Path(args.out) / "targets.png")


def plot_targets(presets, results, path: Path) -> None:
    """The regulated nominal on each target case, one row per case: Fn on every preset, and how far the tool
    stands back from its (registered) path (> 0: behind it; what friction holds it at)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(TARGET_CASES)
    fig, ax = plt.subplots(n, 2, figsize=(12, 2.4 * n), constrained_layout=True, sharex=True)
    i = 0
    for row, (label, _, _) in enumerate(TARGET_CASES):
        for pr in presets:
            series = results[i][1]
            i += 1
            if series is None:
                continue
            s, fn, err = series[0], series[1], series[5]
            ax[row, 0].plot(s, fn, lw=0.8, label=pr)
            ax[row, 1].plot(s, err * 1e3, lw=0.8, label=pr)
        ax[row, 0].axhline(150.0, color="r", ls="--", lw=0.8)
        ax[row, 0].axhline(60.0, color="g", ls=":", lw=0.8)
        ax[row, 0].set_ylabel(f"{label}\nFn [N]")
        ax[row, 1].set_ylabel("path - tool [mm]")
        for a in ax[row]:
            a.grid(alpha=0.3)
            a.legend(loc="upper right", fontsize=7)
    ax[0, 0].set_title("force_limit, tare, nominal_force_N 60: normal force (plant)")
    ax[0, 1].set_title("how far the tool stands back from its registered path")
    ax[-1, 0].set_xlabel("position along the part s [mm]")
    ax[-1, 1].set_xlabel("position along the part s [mm]")
    ax[0, 0].set_xlim(-3, 33)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def targets_missed(label: str, m: dict) -> list[str]:
    """The issue's targets a run's metrics miss: peak <= 1.03 F_nmax, nominal 60 N +-5 % after 0.2 s of contact,
    no contact loss and removed within 5 % of what the cap allows (both except on the pit), gouge <= 0.05 mm."""
    missed = []
    if m["fn_max_N"] / m["config"]["control"]["F_nmax_N"] > 1.03:
        missed.append("peak")
    nom = m["fn_nominal_settled_N"]
    if nom is None or abs(nom - 60.0) > 3.0:
        missed.append("nominal")
    if label != "pit 1 mm" and (m["contact_loss_ms"] or 0) > 0:
        missed.append("contact")
    if m["gouge_max_mm"] > 0.05:
        missed.append("gouge")
    r = m["feature_removed_vs_allowed"]
    if label != "pit 1 mm" and (r is None or abs(r - 1.0) > 0.05):
        missed.append("removal")
    return missed


def print_targets(presets, results) -> None:
    """The regulated-nominal targets: peak <= 1.03 F_nmax, nominal 60 N +-5 % from 0.2 s after contact, no
    contact loss (but over the pit), gouge <= 0.05 mm, removed within 5 % of what the cap allows."""
    print("| case | preset | peak / F_nmax | nominal after 0.2 s [N] (p5-p95) | contact loss [ms] | gouge [mm] | "
          "removed / allowed | targets missed |")
    print("|---|---|---|---|---|---|---|---|")
    i = 0
    for label, _, _ in TARGET_CASES:
        for pr in presets:
            m = results[i][0]
            i += 1
            if m["status"] != "ok":
                print(f"| {label} | {pr} | {m['status']} | - | - | - | - | - |")
                continue
            peak = m["fn_max_N"] / m["config"]["control"]["F_nmax_N"]
            nom = m["fn_nominal_settled_N"]
            ratio = m["feature_removed_vs_allowed"]
            missed = targets_missed(label, m)
            band = (f" ({fmt(m['fn_nominal_settled_p5_N'])}-{fmt(m['fn_nominal_settled_p95_N'])})"
                    if nom is not None else "")
            print(f"| {label} | {pr} | {peak:.3f} | {fmt(nom)}{band} | {fmt(m['contact_loss_ms'], 0)} | "
                  f"{fmt(m['gouge_max_mm'], 3)} | {fmt(ratio, 3)} | {', '.join(missed) or 'none'} |")


def plot_lump(series, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from hil_core.workpiece import AIR_MM

    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(2, 1, figsize=(9, 7.5), constrained_layout=True, sharex=True)
    for law, (s, fn, s_grid, _initial, after, _err) in zip(LAWS, series, strict=True):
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
