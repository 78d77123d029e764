"""plots.png laid out like the paper's figures: normal force with the F_nmax line, kn, normal position
error, and the surface profile before/after each pass."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hil_core.config import Config  # noqa: E402
from hil_core.laws import LAWS  # noqa: E402
from hil_core.workpiece import AIR_MM  # noqa: E402


def plot_run(cfg: Config, rec: dict, s_grid, initial, profiles, path) -> None:
    fig, ax = plt.subplots(4, 1, figsize=(9, 11), constrained_layout=True)
    t = rec["t"]
    ax[0].plot(t, rec["Fn"], lw=0.8, label="Fn (plant)")
    if "Fn_measured" in rec:
        ax[0].plot(t, rec["Fn_measured"], lw=0.6, alpha=0.6, label="Fn measured")
    ax[0].axhline(cfg.control.F_nmax_N, color="r", ls="--", lw=1, label=f"F_nmax = {cfg.control.F_nmax_N:g} N")
    ax[0].set_ylabel("normal force Fn [N]")
    law = LAWS.get(cfg.control.law)  # its plot hooks (hil_core/laws.py)
    title = law.hook("plot_title")
    ax[0].set_title(f"{cfg.scenario.name}: control {1 / cfg.control.period_s:g} Hz, "
                    f"delay {cfg.plant.command_delay_cycles} cycle(s), law {law.name}"
                    + (title(cfg) if title is not None else ""))
    ax[0].legend(loc="upper right", fontsize=8)
    ax[1].step(t, rec["kn"], where="post", lw=0.8)
    ax[1].set_ylabel(law.hook("plot_label", "force side in charge (0..1)"))
    ax[2].plot(t, rec["error_normal_m"] * 1e3, lw=0.8)
    ax[2].set_ylabel("normal position error [mm]")
    ax[2].set_xlabel("time [s]")
    for a in ax[:3]:
        a.grid(alpha=0.3)
    def solid(h):  # air (no material) is not drawn
        h = np.array(h, dtype=float)
        h[h <= AIR_MM + 1.0] = np.nan
        return h

    ax[3].plot(s_grid, solid(initial), "k-", lw=1, label="initial surface")
    for k, (_, after) in enumerate(profiles):
        ax[3].plot(s_grid, solid(after), lw=1, label=f"after pass {k + 1}")
    d = cfg.control.desired
    n = cfg.workpiece.surface.frame()
    px, py = cfg.workpiece.surface.point_m
    h_d = -((d.x_m - px) * n.nx + (d.y_m - py) * n.ny) * 1e3
    ax[3].axhline(h_d, color="g", ls=":", lw=1, label="desired tool path")
    ax[3].set_xlabel("position along the part s [mm]")
    ax[3].set_ylabel("surface height [mm]")
    ax[3].legend(loc="upper right", fontsize=8)
    ax[3].grid(alpha=0.3)
    lo, hi = np.nanmin(solid(initial)), np.nanmax(solid(initial))
    ax[3].set_ylim(min(lo, h_d) - 0.2, max(hi, 0.0) + 0.2)
    fig.savefig(path, dpi=90)
    plt.close(fig)
