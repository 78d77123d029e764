"""The targets the industrial preset misses, and what it would take to meet each: docs/shortfalls.md.

    .venv/bin/python tools/shortfalls.py [--out docs/runs/shortfalls] [--set KEY=VALUE ...]   # runs, JSON, figures
    .venv/bin/python tools/shortfalls.py --scan                          # every element made ideal, one at a time
    .venv/bin/python tools/shortfalls.py --pairs                         # every pair of them

Each shortfall's case is the targets table's (tools/law_table.py --robust --targets-only --presets industrial:
force_limit, tare, 60 N regulated, the robust keys, the friction compensated at 0.8 x and the gears' stiffness as
identified), run as shipped and then with the change its "what it would take" names (SHORTFALLS). A changed plant is
identified again as the table identifies the preset: the friction compensation 0.8 x the changed plant's Coulomb
friction, the gears' stiffness the changed plant's (none for rigid joints); nothing else in the control section
changes. A run on the ideal preset is the table's ideal column (no robust keys).

`--scan` runs every case that misses a target with each element of the preset set to its ideal value, one at a
time (ELEMENTS; and the gears 3x / 10x stiffer), `--pairs` with every pair: which element brings a target back.

Writes OUT/shortfalls.json (every run's targets, and `grind analyze`'s figures for its configuration) and
OUT/NAME.png per shortfall (the force and the surface along the feature: as shipped against the changed plant).
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace
from itertools import combinations
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tools import law_table as lt  # noqa: E402

ROOT = lt.ROOT
PRESET = "industrial"
IDENTIFIED = 0.8  # the friction compensation as a fraction of the plant's Coulomb friction (the table's default)

# each element of configs/plants/industrial.yaml at its ideal value (the element's defaults: off)
SENSOR_DELAY = ["plant.sensor.latency_s=0", "plant.sensor.lowpass_hz=null"]
TORQUE_CONSTANTS = ["plant.drive.torque_constant_error_pct=[0, 0]"]
DRIVE_DYNAMICS = ["plant.drive.bandwidth_hz=null", "plant.drive.ripple_pct=0"]
FRICTION = ["plant.joints.coulomb_Nm=[0, 0]", "plant.joints.static_Nm=null", "plant.joints.viscous_Nms=[0, 0]"]
RIGID_GEARS = ["plant.joints.stiffness_Nm_per_rad=null", "plant.joints.backlash_arcmin=[0, 0]"]
SPINDLE = ["plant.process.spindle_vibration_pct=[0, 0]"]
ELEMENTS = {
    "sensor chain": ["plant.sensor.sample_rate_hz=null", *SENSOR_DELAY, "plant.sensor.noise_std_N=0",
                     "plant.sensor.lsb_N=0", "plant.sensor.range_N=null", "plant.sensor.bias_N=[0, 0]",
                     "plant.sensor.bias_drift_N_per_s=[0, 0]"],
    "sensor latency and filter": SENSOR_DELAY,
    "drives' torque-constant error": TORQUE_CONSTANTS,
    "drives' bandwidth and ripple": DRIVE_DYNAMICS,
    "joints' friction": FRICTION,
    "gear elasticity": RIGID_GEARS,
    "calibration": ["plant.calibration.link_length_error_mm=[0, 0]", "plant.calibration.joint_offset_error_deg=[0, 0]",
                    "plant.calibration.surface_offset_mm=0", "plant.calibration.surface_tilt_deg=0"],
    "spindle vibration": SPINDLE,
    "wheel wear": ["plant.process.grinding_ratio=null"],
    "coefficient drift": ["plant.process.coefficient_drift_pct=0"],
}
# not ideal, only stiffer: the preset's gears (85000 / 28000 Nm/rad, the first mode ~100 Hz) 3 and 10 times stiffer
STIFFER = {"gears 3x stiffer": ["plant.joints.stiffness_Nm_per_rad=[255000, 84000]"],
           "gears 10x stiffer": ["plant.joints.stiffness_Nm_per_rad=[850000, 280000]"]}
LAW_AT_10_KHZ = ["control.period_s=0.0001"]


@dataclass(frozen=True)
class Variant:
    """A run of a case: the plant changed by `plant` (overrides on `preset`), the law by `control`."""
    label: str
    plant: tuple[str, ...] = ()
    preset: str = PRESET
    control: tuple[str, ...] = ()


SHIPPED = Variant("as shipped")


@dataclass(frozen=True)
class Shortfall:
    name: str  # the figure's file name
    case: str  # the targets table's case
    target: str  # peak | nominal | contact | gouge | removal
    cause: str  # one line
    takes: str  # what it would take, one line
    variants: tuple[Variant, ...]  # what it would take, as runs; each meets the target (the last meets the most)
    misses: tuple[Variant, ...] = field(default=())  # changes that do not meet it (shown, and asserted to miss)
    section: str = ""  # docs/robust_control.md's section with the detail


SHORTFALLS = (
    Shortfall(
        "lump_1mm_removal", "lump 1 mm", "removal",
        "the spindle's 95 Hz force (a 4.3 % crest) leaves the cap's mean a 0.1 N window between removal >= 0.95 and "
        "peak <= 1.03 F_nmax; the drives' torque-constant error moves the mean by more",
        "no spindle vibration (the removal back, the peak lost), and exact torque constants with it (every target)",
        (Variant("no spindle vibration", tuple(SPINDLE)),
         Variant("no spindle vibration, exact torque constants", (*SPINDLE, *TORQUE_CONSTANTS))),
        section="where-the-1-mm-lumps-cut-is-lost-2026-12-18-0125-0150-utc"),
    Shortfall(
        "lump_0p1mm_removal", "lump 0.1 mm", "removal",
        "the touch-off's transient (the integral unwinding, let loose by the spindle's 95 Hz) and the gears' unseen "
        "deflection (~2 um/N) each ride over part of the 0.1 mm",
        "no single element; rigid gears and no spindle vibration together (or gears 10x stiffer and no spindle)",
        (Variant("rigid gears, no spindle vibration", (*RIGID_GEARS, *SPINDLE)),),
        misses=(Variant("no spindle vibration", tuple(SPINDLE)), Variant("rigid gears", tuple(RIGID_GEARS))),
        section="the-01-mm-lump-again-the-spindle-the-touch-offs-transient-and-the-gears-deflection-2026-12-18-"
                "0130-0215-utc"),
    Shortfall(
        "step_removal", "sharp step 0.6 mm", "removal",
        "after the edge the tool approaches the cap through the stale J^T F's dashpot (117 ms here, 57 ms on the ideal "
        "plant) while the metric judges the 100 ms after the edge; at the cap the drives' error holds it ~40 N low",
        "no plant change alone: the ideal plant cuts 0.82 at 1 kHz; the ideal plant and the law at 10 kHz (a J^T F "
        "0.15 ms old) meet it",
        (Variant("ideal plant, law at 10 kHz", preset="ideal", control=tuple(LAW_AT_10_KHZ)),),
        misses=(Variant("ideal plant, law at 1 kHz", preset="ideal"),
                Variant("exact torque constants, no spindle, no sensor delay, ideal drive dynamics",
                        (*TORQUE_CONSTANTS, *SPINDLE, *SENSOR_DELAY, *DRIVE_DYNAMICS)),
                Variant("industrial, law at 10 kHz", control=tuple(LAW_AT_10_KHZ))),
        section="the-sharp-step-traced-2026-12-18-0125-0240-utc"),
    Shortfall(
        "sine_gouge", "sine 0.3 mm", "gouge",
        "the tool yields ~3 um/N where the flanks pass the flat's level: the gears' unseen ~2 um/N, and the motors' "
        "yield through the drives' torque-constant error and the stale reading's dashpot",
        "no single element; a sensor chain without latency or filter, ideal drives (exact torque constants, no "
        "bandwidth limit or ripple) and gears 10x stiffer together (the nominal then 56 N: the tuning)",
        (Variant("no sensor latency or filter, ideal drives, gears 10x stiffer",
                 (*SENSOR_DELAY, *TORQUE_CONSTANTS, *DRIVE_DYNAMICS, *STIFFER["gears 10x stiffer"])),),
        misses=(Variant("no sensor latency or filter, ideal drives",
                        (*SENSOR_DELAY, *TORQUE_CONSTANTS, *DRIVE_DYNAMICS)),
                Variant("no sensor latency or filter, exact torque constants", (*SENSOR_DELAY, *TORQUE_CONSTANTS)),
                Variant("gears 3x stiffer, no sensor latency or filter",
                        (*STIFFER["gears 3x stiffer"], *SENSOR_DELAY))),
        section="the-sine-traced-2026-12-18-0125-0155-utc"),
    Shortfall(
        "sine_removal", "sine 0.3 mm", "removal",
        "the same yield on the crests (up to 0.17 mm left at ~90 N): the gears' unseen deflection and the motors' "
        "stick-slip on the joints' friction",
        "gears 3x stiffer (nothing else lost); or frictionless joints (1 ms of contact lost), or no spindle "
        "vibration (over-cut, at the band's edge)",
        (Variant("gears 3x stiffer", tuple(STIFFER["gears 3x stiffer"])),
         Variant("frictionless joints", tuple(FRICTION)), Variant("no spindle vibration", tuple(SPINDLE))),
        section="the-sine-traced-2026-12-18-0125-0155-utc"),
)


def case_overrides(label: str, v: Variant) -> tuple[str, list[str]]:
    """(config, overrides) of the targets table's case `label` as run `v`: the table's --robust construction on
    v.preset, v.plant on top and the control identified from that plant as lt.robust_overrides identifies the
    preset, then v.control."""
    from hil_core.config_load import load_config

    _, config, ov = next(c for c in lt.TARGET_CASES if c[0] == label)
    out = [*lt.REGULATED, *ov, *lt.preset_overrides(v.preset), *lt.robust_overrides(v.preset, IDENTIFIED), *v.plant]
    if v.plant and v.preset != "ideal":
        j = load_config(ROOT / "configs" / config, out).plant.joints
        fc = [round(IDENTIFIED * c, 4) for c in j.coulomb_Nm]
        k = j.stiffness_Nm_per_rad
        out += [f"control.friction_compensation_Nm=[{fc[0]}, {fc[1]}]",
                "control.force_limit.gear_stiffness_Nm_per_rad=" + ("null" if k is None else f"[{k[0]}, {k[1]}]")]
    return config, [*out, *v.control]


def analyze_figures(cfg) -> dict:
    """What `grind analyze` gives for the run's configuration that bears on the shortfalls."""
    from grind.analyze import analyze

    a = analyze(cfg)
    stale, limits = a["stale_contact_compensation"], a.get("plant_limits", {})
    out = {"reading_age_s": stale["reading_age_s"], "stale_JtF_approach_time_constant_s":
           stale["approach_time_constant_s"]}
    if "friction" in limits:
        out["friction_deadband_mm"] = limits["friction"]["position_deadband_mm"]
        out["friction_deadband_N"] = limits["friction"]["force_deadband_N"]
    if "gears" in limits:
        out["gears_tool_compliance_um_per_N"] = limits["gears"]["tool_compliance_um_per_N"]
    if "spindle_vibration" in limits:
        out["spindle_peak_over_mean"] = limits["spindle_vibration"]["peak_over_mean"]
    return out


def run(label: str, v: Variant, traces: bool = False):
    """The case `label` as run `v`: (its targets' figures, the traces a figure needs or None)."""
    import numpy as np

    from grind.sim import simulate
    from hil_core.config import ConfigError
    from hil_core.config_load import load_config
    from hil_core.contact import ContactParams
    from hil_core.metrics import cap_depth_mm

    out = {"case": label, "variant": v.label, "preset": v.preset, "plant": list(v.plant), "control": list(v.control)}
    try:
        config, overrides = case_overrides(label, v)
        cfg = load_config(ROOT / "configs" / config, overrides)
    except ConfigError as e:
        return {**out, "status": f"config: {e}"}, None
    res = simulate(cfg)
    m = res.metrics
    out["status"] = m["status"]
    if m["status"] != "ok":
        return out, None
    out.update(peak_per_F_nmax=m["fn_max_N"] / cfg.control.F_nmax_N, nominal_N=m["fn_nominal_settled_N"],
               contact_loss_ms=m["contact_loss_ms"], gouge_mm=m["gouge_max_mm"],
               removed_per_allowed=m["feature_removed_vs_allowed"], flat_level_mm=m["path_height_mm"],
               missed=lt.targets_missed(label, m), analyze=analyze_figures(cfg))
    if not traces:
        return out, None
    rec = res.rec
    first = rec["pass_index"] == 0
    s, t = np.asarray(rec["s_mm"])[first], np.asarray(rec["t"])[first]
    order = np.argsort(s, kind="stable")
    s_grid, before = np.asarray(res.s_grid), np.asarray(res.initial)
    # what the cap allows: the surface cut to the flat's level, or F_nmax's depth below it where that is higher
    cap = cap_depth_mm(cfg, ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps),
                       np.interp(s_grid, s[order], t[order]))
    allowed = np.minimum(before, np.maximum(m["path_height_mm"], before - cap))
    return out, {"s_mm": s, "Fn_N": np.asarray(rec["Fn"])[first], "s_grid": s_grid, "before": before,
                 "after": np.asarray(res.profiles[0][1]), "allowed": allowed}


def _run(job):
    return run(*job)


def fmt_row(r: dict) -> str:
    if r["status"] != "ok":
        return r["status"]
    rem = "-" if r["removed_per_allowed"] is None else f"{r['removed_per_allowed']:.3f}"
    return (f"{r['peak_per_F_nmax']:.3f} / {r['nominal_N']:.1f} / {r['contact_loss_ms']:.0f} / {r['gouge_mm']:.3f} / "
            f"{rem}  missed: {', '.join(r['missed']) or 'none'}")


def scan(pairs: bool, workers: int) -> None:
    """Every case with a shortfall, with each element (or each pair) made ideal: printed."""
    cases = list(dict.fromkeys(sf.case for sf in SHORTFALLS))
    elems = {**ELEMENTS, **STIFFER}
    if pairs:  # two sensor variants or two gear variants together are one change, not a pair
        named = [(f"{a} + {b}", [*elems[a], *elems[b]]) for a, b in combinations(elems, 2)
                 if not (a.startswith("sensor") and b.startswith("sensor"))
                 and not ({a, b} <= {"gear elasticity", *STIFFER})]
    else:
        named = [("as shipped", []), *elems.items()]
    jobs = [(c, Variant(n, tuple(ov))) for c in cases for n, ov in named]
    with ProcessPoolExecutor(workers) as ex:
        rows = [r for r, _ in ex.map(_run, jobs)]
    for i, c in enumerate(cases):
        print(f"\n{c}: peak / F_nmax, nominal N, contact loss ms, gouge mm, removed / allowed")
        for j, (n, _) in enumerate(named):
            print(f"  {n:62s} {fmt_row(rows[i * len(named) + j])}")
    # the shortfalls' own figures, one column each (bold: the target met; the targets it costs in brackets)
    print("\n| made ideal | " + " | ".join(f"{s.case}: {s.target}" for s in SHORTFALLS) + " |")
    print("|---|" + "---|" * len(SHORTFALLS))
    key = {"removal": "removed_per_allowed", "gouge": "gouge_mm", "nominal": "nominal_N"}
    for j, (n, _) in enumerate(named):
        cells = []
        for s in SHORTFALLS:
            r = rows[cases.index(s.case) * len(named) + j]
            if r["status"] != "ok":
                cells.append(r["status"].split(":")[0])
                continue
            v = r[key[s.target]]
            txt = f"{v:.1f}" if s.target == "nominal" else f"{v:.3f}"
            lost = [t for t in r["missed"] if t != s.target and t not in missed_shipped(rows, cases, named, s.case)]
            txt = txt if s.target in r["missed"] else f"**{txt}**"
            cells.append(txt + (f" ({', '.join(lost)})" if lost else ""))
        print(f"| {n} | " + " | ".join(cells) + " |")


def missed_shipped(rows, cases, named, case) -> list[str]:
    """What the case misses as shipped, from a scan's rows (its first row is the shipped run)."""
    if named[0][0] != "as shipped":
        return []
    return rows[cases.index(case) * len(named)]["missed"]


def plot(path: Path, sf: Shortfall, runs: list[tuple[dict, dict]]) -> None:
    """The force and the surface after the pass along the feature, as shipped against each variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from hil_core.config_load import load_config

    config, overrides = case_overrides(sf.case, SHIPPED)
    feat = load_config(ROOT / "configs" / config, overrides).workpiece.features[0]
    lo, hi = feat.extent_mm()
    if hi - lo > 20.0:  # a step's extent runs to the part's end
        hi = lo + 8.0
    if sf.target == "nominal":  # the flat before the step, where the nominal is judged
        lo, hi = 5.0, lo + 2.0
    else:
        lo, hi = lo - 2.0, hi + 3.0
    fig, ax = plt.subplots(2, 1, figsize=(8, 5.6), sharex=True, constrained_layout=True)
    shipped_tr = runs[0][1]
    mg = (shipped_tr["s_grid"] > lo) & (shipped_tr["s_grid"] < hi)
    ax[1].plot(shipped_tr["s_grid"][mg], shipped_tr["before"][mg], "k", lw=0.8, label="surface before")
    colours = ("tab:red", "tab:blue", "tab:green", "tab:purple")
    for (r, tr), col in zip(runs, colours, strict=False):
        figure = {"removal": "removed_per_allowed", "gouge": "gouge_mm", "nominal": "nominal_N"}[sf.target]
        val = r[figure]
        lab = f"{r['variant']}: {sf.target} {val:.3f}" if sf.target != "nominal" else \
            f"{r['variant']}: nominal {val:.1f} N"
        sel = (tr["s_mm"] > lo) & (tr["s_mm"] < hi)
        ax[0].plot(tr["s_mm"][sel], tr["Fn_N"][sel], color=col, lw=0.6, label=lab)
        ax[1].plot(tr["s_grid"][mg], tr["after"][mg], color=col, lw=0.9, label=f"after: {r['variant']}")
        if sf.target == "removal":
            ax[1].plot(tr["s_grid"][mg], tr["allowed"][mg], color=col, ls=":", lw=0.9,
                       label=f"what the cap allows: {r['variant']}")
        if sf.target == "gouge":
            ax[1].axhline(r["flat_level_mm"] - 0.05, color=col, ls=":", lw=0.8,
                          label=f"flat's level - 0.05 mm: {r['variant']}")
    ax[0].axhline(150.0 * 1.03, color="r", ls="--", lw=0.7, label="1.03 F_nmax")
    if sf.target == "removal":  # where the removal is judged
        w_lo, w_hi, _ = feat.middle_mm()
        for a in ax:
            a.axvspan(w_lo, w_hi, color="0.85", alpha=0.5, lw=0, label="where the removal is judged" if a is ax[1]
                      else None)
    if sf.target == "nominal":
        ax[0].axhspan(57.0, 63.0, color="g", alpha=0.15, label="nominal 60 N +-5 %")
    ax[0].set_ylabel("Fn [N] (plant)")
    ax[0].set_title(f"{sf.case}, industrial preset: {sf.target} (docs/shortfalls.md)", fontsize=10)
    ax[1].set_ylabel("surface height [mm]")
    ax[1].set_xlabel("position along the part s [mm]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=6.5, loc="best")
    ax[0].set_xlim(lo, hi)
    if sf.target != "nominal":
        top = float(np.max(shipped_tr["before"][mg]))
        bottom = min(min(r["flat_level_mm"] for r, _ in runs) - 0.12, float(np.min(shipped_tr["before"][mg])) - 0.03)
        ax[1].set_ylim(bottom, top + 0.08)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=72)
    plt.close(fig)


def explain(out: Path, workers: int, extra: list[str] | None = None) -> dict:
    """Every shortfall's runs (as shipped, its variants, the changes that do not meet it): the JSON and figures.
    `extra`: overrides put on every run last (e.g. plant.command_delay_cycles=2)."""
    jobs = [(sf.case, replace(v, control=(*v.control, *(extra or []))), True) for sf in SHORTFALLS
            for v in (SHIPPED, *sf.variants, *sf.misses)]
    with ProcessPoolExecutor(workers) as ex:
        results = list(ex.map(_run, jobs))
    report, i = {"preset": PRESET, "extra_overrides": list(extra or []), "shortfalls": []}, 0
    for sf in SHORTFALLS:
        n = 1 + len(sf.variants) + len(sf.misses)
        runs, i = results[i:i + n], i + n
        shipped, variants, misses = runs[0], runs[1:1 + len(sf.variants)], runs[1 + len(sf.variants):]
        report["shortfalls"].append({
            "name": sf.name, "case": sf.case, "target": sf.target, "cause": sf.cause, "what_it_would_take": sf.takes,
            "figure": f"{sf.name}.png", "section": f"robust_control.md#{sf.section}", "shipped": shipped[0],
            "variants": [r for r, _ in variants], "not_enough": [r for r, _ in misses]})
        plot(out / f"{sf.name}.png", sf, [shipped, *variants])
        print(f"{sf.case}, {sf.target}:\n  {'as shipped':62s} {fmt_row(shipped[0])}")
        for r, _ in variants:
            print(f"  {r['variant']:62s} {fmt_row(r)}")
        for r, _ in misses:
            print(f"  (not enough) {r['variant']:49s} {fmt_row(r)}")
    out.mkdir(parents=True, exist_ok=True)
    (out / "shortfalls.json").write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {out / 'shortfalls.json'} and {len(SHORTFALLS)} figures")
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "runs" / "shortfalls")
    ap.add_argument("--scan", action="store_true", help="each element made ideal, one at a time, on every case")
    ap.add_argument("--pairs", action="store_true", help="every pair of elements made ideal, on every case")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="an override on every run of the shortfalls (repeatable; not with --scan / --pairs)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.scan or args.pairs:
        scan(args.pairs, args.workers)
    else:
        explain(args.out, args.workers, args.set)


if __name__ == "__main__":
    main()
