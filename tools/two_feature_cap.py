"""Two cap-bound features in one pass on a plant preset: what the cap's regulation learnt at the first one, carried to
the second (control.force_limit.cap_regulation_carry). The targets table's cases have one feature each, so a
correction carried from one cap to the next has nothing to carry there; this case has two.

    .venv/bin/python tools/two_feature_cap.py [--case lump_lump|lump_step] [--preset industrial] [--set KEY=VALUE ...]

The part is 50 mm long (the targets table's is 30 mm): the 1 mm lump of the targets table (10 mm wide, 3 mm flanks)
centred at 15 mm, then at 35 mm the same lump again (lump_lump) or the targets table's sharp 0.6 mm step (lump_step).
The rest is tools/law_table.py's --robust targets case (the regulated 60 N nominal, the tare, the robust keys, the
friction compensation), one pass. Prints, per feature: the peak over it / F_nmax, the cut over its middle against what
the cap allows (hil_core/metrics.py's removal metric, which judges the first feature listed: each feature is run
listed first, the same run otherwise), and the nominal, the gouge and the contact loss of the run.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tools import law_table as lt  # noqa: E402

LUMP_AT_15 = "{kind: lump, center_mm: 15, height_mm: 1.0, width_mm: 10.0, edge_mm: 3.0}"
SECOND = {
    "lump_lump": "{kind: lump, center_mm: 35, height_mm: 1.0, width_mm: 10.0, edge_mm: 3.0}",
    "lump_step": "{kind: step, at_mm: 35, height_mm: 0.6, edge_mm: 0.2}",
}
LENGTH_MM = 50.0


def overrides(case: str, second_first: bool, preset: str = "industrial", extra: list[str] | None = None) -> list[str]:
    """The case's overrides on lt.LUMP: the two features (the judged one listed first), the 50 mm part."""
    feats = [SECOND[case], LUMP_AT_15] if second_first else [LUMP_AT_15, SECOND[case]]
    return [*lt.REGULATED, *lt.preset_overrides(preset), *lt.robust_overrides(preset, 0.8),
            f"workpiece.length_mm={LENGTH_MM}", "scenario.passes=1", f"workpiece.features=[{', '.join(feats)}]",
            *(extra or [])]


def run(case: str, preset: str = "industrial", extra: list[str] | None = None) -> list[dict]:
    """The metrics with the first feature judged and with the second one judged, and each feature's peak."""
    jobs = [(lt.LUMP, overrides(case, second, preset, extra)) for second in (False, True)]
    with ProcessPoolExecutor(max_workers=2) as ex:
        results = list(ex.map(_one, jobs))
    return results


def _one(args):
    config, ov = args
    import numpy as np

    from grind.sim import simulate
    from hil_core.config_load import load_config

    cfg = load_config(ROOT / "configs" / config, ov)
    res = simulate(cfg)
    m = res.metrics
    s, fn = np.asarray(res.rec["s_mm"]), np.asarray(res.rec["Fn"])
    lo, hi = cfg.workpiece.features[0].extent_mm()
    over = (s >= lo - 1.0) & (s <= hi + 3.0)
    m["feature_peak_N"] = float(fn[over].max()) if over.any() else None
    return m


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="lump_lump", choices=sorted(SECOND))
    ap.add_argument("--preset", default="industrial")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    first, second = run(args.case, args.preset, args.set)
    F = first["config"]["control"]["F_nmax_N"]
    print("| feature | peak over it / F_nmax | removed / allowed | run: nominal [N], gouge [mm], contact loss [ms] |")
    print("|---|---|---|---|")
    for label, m in (("1 mm lump at 15 mm", first), (f"{args.case.split('_')[1]} at 35 mm", second)):
        ratio = m["feature_removed_vs_allowed"]
        print(f"| {label} | {m['feature_peak_N'] / F:.3f} | {lt.fmt(ratio, 3)} | "
              f"{lt.fmt(m['fn_nominal_settled_N'])}, {lt.fmt(m['gouge_max_mm'], 3)}, "
              f"{lt.fmt(m['contact_loss_ms'], 0)} |")
    print(f"run peak / F_nmax {first['fn_max_N'] / F:.3f} (the other listing: {second['fn_max_N'] / F:.3f})")


if __name__ == "__main__":
    main()
