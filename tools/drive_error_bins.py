"""A campaign's runs binned by the drives' net error on J^T F along the surface normal (docs/robust_control.md,
"The drives' torque constants"): e_n = n^T J^-T diag(e_1, e_2) J^T n at the configuration's working pose, the
delivered compensation's excess per newton of normal force, from each draw's torque-constant errors.

    .venv/bin/python tools/drive_error_bins.py RUNS_DIR [--config configs/case3_1khz_force_limit_industrial.yaml]

Per case: the draws in each e_n bin, the share holding the cap (peak <= 1.03 F_nmax), the gouge (<= 0.05 mm), the
nominal (within 3 N of 60 N), the removal's median; and Spearman's rho of e_n, e_1 and e_2 against the peak and gouge.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BINS = (-0.07, -0.04, -0.02, 0.0, 0.02, 0.04, 0.07)


def normal_weights(config: Path) -> tuple[float, float]:
    """(a_1, a_2): e_n = a_1 e_1 + a_2 e_2 at the config's desired point, the nominal arm."""
    from hil_core.arm import inverse_kinematics, jacobian
    from hil_core.config_load import load_config

    cfg = load_config(config)
    arm, d = cfg.nominal_arm().params(), cfg.control.desired
    q1, q2 = inverse_kinematics(arm, d.x_m, d.y_m, d.elbow)
    jt = np.array(jacobian(arm, q1, q2)).reshape(2, 2).T
    fr = cfg.workpiece.surface.frame()
    n = np.array([fr.nx, fr.ny])
    tau = jt @ n
    # the task force the delivered excess diag(e) tau stands for, along n, per unit e_i
    return tuple(float(np.linalg.solve(jt, np.eye(2)[i] * tau[i]) @ n) for i in range(2))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", type=Path, help="a campaign's --out folder (runs.parquet)")
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "case3_1khz_force_limit_industrial.yaml")
    args = ap.parse_args()
    import pyarrow.parquet as pq
    from scipy.stats import spearmanr

    t = pq.read_table(args.runs / "runs.parquet").to_pydict()
    a1, a2 = normal_weights(args.config)
    print(f"e_n = {a1:+.3f} e_1 {a2:+.3f} e_2")
    e1 = np.array(t["plant.drive.torque_constant_error_pct.0"]) / 100.0
    e2 = np.array(t["plant.drive.torque_constant_error_pct.1"]) / 100.0
    en = a1 * e1 + a2 * e2
    case = np.array(t["case"])
    peak = np.array(t["fn_max_N"]) / np.array(t["F_nmax_N"])
    gouge = np.array(t["gouge_max_mm"])
    nominal = np.array(t["fn_nominal_settled_N"])
    removal = np.array([np.nan if x is None else x for x in t["feature_removed_vs_allowed"]], float)
    for c in sorted(set(case)):
        m = case == c
        rho = {k: spearmanr(v[m], peak[m])[0] for k, v in (("e_n", en), ("e_1", e1), ("e_2", e2))}
        print(f"\n{c}: rho against the peak " + ", ".join(f"{k} {v:+.2f}" for k, v in rho.items())
              + f"; e_n against the gouge {spearmanr(en[m], gouge[m])[0]:+.2f}")
        print("| e_n | draws | cap held | gouge <= 0.05 mm | nominal within 3 N | removal, median |")
        print("|---|---|---|---|---|---|")
        for lo, hi in zip(BINS[:-1], BINS[1:], strict=True):
            k = m & (en >= lo) & (en < hi)
            if not k.any():
                continue
            rem = f"{np.nanmedian(removal[k]):.3f}" if np.isfinite(removal[k]).any() else "-"
            cap, ok_gouge = np.mean(peak[k] <= 1.03) * 100, np.mean(gouge[k] <= 0.05) * 100
            ok_nominal = np.mean(np.abs(nominal[k] - 60.0) <= 3.0) * 100
            print(f"| {lo * 100:+.0f} to {hi * 100:+.0f} % | {k.sum()} | {cap:.0f} % | {ok_gouge:.0f} % | "
                  f"{ok_nominal:.0f} % | {rem} |")


if __name__ == "__main__":
    main()
