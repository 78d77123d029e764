"""Run metrics, computed the same way for an offline simulation and a live run, so the two can be
compared key by key.

Input: per-control-cycle records (numpy arrays) and the workpiece profile at the start and end of
every pass. Keys are documented in the README (metrics.json).
"""

from __future__ import annotations

import math

import numpy as np

from hil_core.config import Config
from hil_core.contact import ContactParams
from hil_core.scenario import touch_off_schedule

RECORD_FIELDS = ("t", "pass_index", "s_mm", "Fn", "Fn_peak", "kn", "error_normal_m")
SETTLE_S = 0.05  # initial transient excluded from the nominal force
CONTACT_N = 1.0  # Fn at or below this counts as no contact (contact_loss_ms; measured Fn is noisy live)
REMOVED_MM = 1e-4  # a profile sample counts as cut when it lost more than this (gouge_max_mm)
ABOVE_PATH_MM = 0.02  # contact_loss_ms: material standing this far above the desired path must be touched
SETTLED_AFTER_CONTACT_S = 0.2  # fn_nominal_settled_N: the flat from this long after the first contact on
TOUCHDOWN_S = 0.01  # regulated nominal: a bounce this soon after the touch-off's first contact is touch-down


def desired_height_mm(cfg: Config) -> float:
    """Height of the desired tool path in front of the nominal surface line, mm (-0.145 in the paper)."""
    d = cfg.control.desired
    f = cfg.workpiece.surface.frame()
    px, py = cfg.workpiece.surface.point_m
    return -((d.x_m - px) * f.nx + (d.y_m - py) * f.ny) * 1e3


def coefficient_drift_per_s(cfg: Config) -> float:
    """The plant's contact coefficients' relative change per second (plant.process.coefficient_drift_pct, linear
    over the whole scenario, as plant_emulator/elements/process.py applies it: the forces times 1 + this x t)."""
    p = getattr(cfg.plant, "process", None)
    if p is None or not p.coefficient_drift_pct:
        return 0.0
    return p.coefficient_drift_pct / 100.0 / (cfg.pass_duration_s * cfg.scenario.passes)


def cap_depth_mm(cfg: Config, contact: ContactParams, t_s) -> np.ndarray:
    """The depth of cut at F_nmax, mm, in the plant's true contact model at the times t_s: with the coefficients
    drifted by a factor f the same force is a deeper cut, the depth for F_nmax / f."""
    t_s = np.asarray(t_s, dtype=float)
    drift = coefficient_drift_per_s(cfg)
    F = cfg.control.F_nmax_N
    if drift == 0.0:
        return np.full(t_s.shape, contact.depth_for_force(F))
    t0 = touch_off_s(cfg)  # the coefficients drift over the passes, not over a touch-off before them
    return np.array([contact.depth_for_force(F / (1.0 + drift * max(t - t0, 0.0))) for t in t_s.ravel()]).reshape(
        t_s.shape)


def _f(x) -> float | None:
    """JSON-friendly float: None for empty/NaN, rounded to keep files readable."""
    if x is None:
        return None
    x = float(x)
    if not math.isfinite(x):
        return None
    return round(x, 6)


def pass_metrics(cfg: Config, rec: dict, k: int, s_grid: np.ndarray, before: np.ndarray, after: np.ndarray) -> dict:
    sel = rec["pass_index"] == k
    t = rec["t"][sel]
    s = rec["s_mm"][sel]
    Fn = rec["Fn"][sel]
    peak = rec["Fn_peak"][sel]
    kn = rec["kn"][sel]
    err = rec["error_normal_m"][sel]
    t_pass = t - touch_off_s(cfg) - k * cfg.pass_duration_s if len(t) else t
    plant_contact = ContactParams.from_config(cfg.grinding, cfg.workpiece.feed_speed_mps)
    feats = cfg.workpiece.features

    wpc = cfg.workpiece
    flat = (t_pass >= SETTLE_S) & (s >= wpc.chamfer_mm + 1.0) & (s <= wpc.length_mm - wpc.chamfer_mm - 1.0)
    for f in feats:
        ext = f.extent_mm()
        if ext is not None:
            flat &= ~((s >= ext[0] - 1.0) & (s <= ext[1] + 1.0))
    # with a regulated nominal force (control.nominal_force_N) the path is wherever the touch-off put it:
    # the level it cut the flat to stands for the desired path, and the approach before the first
    # contact (the standoff and the search) is no loss of contact
    regulated = cfg.control.nominal_force_N is not None
    touched = np.flatnonzero(Fn > CONTACT_N)
    t_contact = float(t_pass[touched[0]]) if len(touched) else None
    settled = flat & (t_pass >= t_contact + SETTLED_AFTER_CONTACT_S) if t_contact is not None else flat & False
    out = {
        "fn_nominal_N": _f(np.median(Fn[flat])) if flat.any() else None,
        "first_contact_s": _f(t_contact),
        "fn_nominal_settled_N": _f(np.median(Fn[settled])) if settled.any() else None,
        "fn_nominal_settled_p5_N": _f(np.percentile(Fn[settled], 5)) if settled.any() else None,
        "fn_nominal_settled_p95_N": _f(np.percentile(Fn[settled], 95)) if settled.any() else None,
        "fn_max_N": _f(peak.max()) if len(peak) else None,
        "fn_feature_median_N": None,
        "fn_feature_min_N": None,
        "fn_feature_max_N": None,
        "fn_feature_std_N": None,
        "feature_height_mm": None,
        "feature_removed_mm": None,
        "feature_remaining_mm": None,
        "kn_active_fraction": _f(np.mean(kn > 0)) if len(kn) else None,
        "position_error_max_mm": _f(np.abs(err).max() * 1e3) if len(err) else None,
        "feature_removed_vs_allowed": None,
        "fn_overshoot_pct": _f((peak.max() / cfg.control.F_nmax_N - 1.0) * 100.0) if len(peak) else None,
    }
    # gouge: the cut surface below the desired tool path, where this pass removed material that stood
    # above the path (the surface meant to be cut flat; pit walls below it are not), on the part's face
    # (the chamfered edges, where the tool runs off the part, are not)
    h_d = desired_height_mm(cfg)
    face = (s_grid > wpc.chamfer_mm) & (s_grid < wpc.length_mm - wpc.chamfer_mm)
    if regulated:
        flat_grid = face & (s_grid > cfg.control.registration.lead_in_mm[1])
        for f in feats:
            ext = f.extent_mm()
            if ext is not None:
                flat_grid &= ~((s_grid >= ext[0] - 1.0) & (s_grid <= ext[1] + 1.0))
        flat_grid &= (before - after) > REMOVED_MM
        if flat_grid.any():
            h_d = float(np.median(after[flat_grid]))
    out["path_height_mm"] = _f(h_d)
    cut = ((before - after) > REMOVED_MM) & (before > h_d) & face
    out["gouge_max_mm"] = _f(max(float(np.max(h_d - after[cut])), 0.0)) if cut.any() else 0.0
    # contact loss: no force while the tool is over material that stands above the desired path (pits,
    # chamfers and the air around the part stand below it and are excluded by that)
    if len(s):
        h_under = np.interp(s, s_grid, before)
        dt_cycle = cfg.control.period_s
        t_from = SETTLE_S if not regulated or t_contact is None or k > 0 else max(SETTLE_S, t_contact + TOUCHDOWN_S)
        above = (Fn <= CONTACT_N) & (h_under > h_d + ABOVE_PATH_MM)
        out["contact_loss_ms"] = _f(np.count_nonzero(above & (t_pass >= t_from)) * dt_cycle * 1e3)
        if regulated and t_contact is not None and k == 0:
            touchdown = above & (t_pass >= t_contact) & (t_pass < t_from)
            out["touchdown_bounce_ms"] = _f(np.count_nonzero(touchdown) * dt_cycle * 1e3)
    else:
        out["contact_loss_ms"] = None
    # the tare's residual: the measured normal force in the air after the part (lead-out), tared or not
    if "Fn_measured" in rec and len(s):
        air = s > wpc.length_mm + 0.5
        fm = rec["Fn_measured"][sel][air]
        out["fn_measured_off_contact_N"] = _f(np.median(fm)) if len(fm) else None
    if feats:
        f = feats[0]
        mid = f.middle_mm()
        out["feature_height_mm"] = _f(f.signed_height_mm())
        if mid is not None:
            lo, hi, c = mid
            m = (s >= lo) & (s <= hi)
            if m.any():
                out["fn_feature_median_N"] = _f(np.median(Fn[m]))
                out["fn_feature_min_N"] = _f(Fn[m].min())
                out["fn_feature_max_N"] = _f(peak[m].max())
                out["fn_feature_std_N"] = _f(Fn[m].std())
            # removal over the middle half (median: robust to the switching ripple's scallops)
            mg = (s_grid >= lo) & (s_grid <= hi)
            removed = float(np.median(before[mg] - after[mg])) if mg.any() else 0.0
            out["feature_removed_mm"] = _f(max(removed, 0.0)) if f.removal_metric else 0.0
            # against what the cap allows: down to the path, but at most the depth at F_nmax (the plant's
            # true contact model, its coefficients as drifted when the tool crossed the sample) below the uncut
            # surface
            if mg.any() and f.removal_metric:
                if len(s) > 1:
                    order = np.argsort(s, kind="stable")
                    t_cross = np.interp(s_grid[mg], s[order], t[order])
                else:
                    t_cross = np.zeros(int(mg.sum()))
                cap_mm = cap_depth_mm(cfg, plant_contact, t_cross)
                allowed = before[mg] - np.maximum(h_d, before[mg] - cap_mm)
                allowed = np.maximum(allowed, 0.0)
                if allowed.sum() > 0:
                    cut_mm = np.maximum(before[mg] - after[mg], 0.0)
                    out["feature_removed_vs_allowed"] = _f(cut_mm.sum() / allowed.sum())
            # what is left of a lump above the level the flat surface was cut to
            flat_after = after[(s_grid < f.extent_mm()[0] - 1.0) & (s_grid > wpc.chamfer_mm + 1.0)]
            if f.remaining_metric and len(flat_after) and mg.any():
                out["feature_remaining_mm"] = _f(np.median(after[mg]) - np.median(flat_after))
    return out


def touch_off_s(cfg: Config) -> float:
    """How long the touch-off before the first pass lasts (control.touch_off), s; 0 without one."""
    air_s, slot_s, points = touch_off_schedule(cfg)
    return air_s + slot_s * len(points)


def run_metrics(cfg: Config, rec: dict, s_grid, profiles: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    pre_s = touch_off_s(cfg)
    if pre_s > 0.0:  # the passes' figures: the touch-off before the first pass is not part of them
        keep = rec["t"] >= pre_s - 1e-9
        rec = {c: (v[keep] if isinstance(v, np.ndarray) and v.shape[:1] == keep.shape else v)
               for c, v in rec.items()}
    passes = [pass_metrics(cfg, rec, k, s_grid, b, a) for k, (b, a) in enumerate(profiles)]
    m = dict(passes[0]) if passes else {}
    m["passes"] = passes
    return m
