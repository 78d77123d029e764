"""Grinding contact force: the Younis-Sadek-El-Wardani model as used by the paper (eqs. 3-7).

    Fn = Fnc + Fnr + Fnp,   Ft = mu*Fnc + lambda*Fnr + mu*Fnp
    Fnc = w k1 (vw/vg) Sn (1 - La/100)        cutting
    Fnr = w La KL lc                          rubbing
    Fnp = w alpha_f (vw/vg) lc (1 - La/100)   ploughing
    lc  = sqrt(Sn ds)                         geometric contact length

Units inside the model: mm, N. Eq. 4 as typeset lacks w; it is restored here (see shared notes).
Everything collapses to Fn = A*Sn + B*sqrt(Sn) and Ft = At*Sn + Bt*sqrt(Sn), precomputed once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ContactParams:
    A: float  # N/mm: cutting term
    B: float  # N/mm^0.5: rubbing + ploughing terms
    At: float
    Bt: float
    # the split, for reporting
    Bn_rub: float
    Bn_plough: float

    @classmethod
    def from_model(cls, w, ds, vg_mps, vw_mps, La_pct, k1, KL, alpha_f, mu, lam) -> "ContactParams":
        ratio = vw_mps / vg_mps  # dimensionless, same units top and bottom
        unloaded = 1.0 - La_pct / 100.0
        A = w * k1 * ratio * unloaded
        sq_ds = math.sqrt(ds)
        rub = w * La_pct * KL * sq_ds
        plough = w * alpha_f * ratio * unloaded * sq_ds
        return cls(A=A, B=rub + plough, At=mu * A, Bt=lam * rub + mu * plough, Bn_rub=rub, Bn_plough=plough)

    @classmethod
    def from_config(cls, g, feed_speed_mps: float) -> "ContactParams":
        return cls.from_model(
            g.width_mm, g.wheel_diameter_mm, g.wheel_speed_mps, feed_speed_mps, g.loaded_area_pct,
            g.k1_N_per_mm2, g.KL_N_per_mm2_pct, g.alpha_f_N_per_mm2, g.mu, g.lambda_,
        )

    def forces(self, Sn_mm: float) -> tuple[float, float]:
        """(Fn, Ft) in N for a depth of cut Sn in mm; no contact, no force."""
        if Sn_mm <= 0.0:
            return 0.0, 0.0
        r = math.sqrt(Sn_mm)
        return self.A * Sn_mm + self.B * r, self.At * Sn_mm + self.Bt * r

    def split(self, Sn_mm: float) -> dict:
        if Sn_mm <= 0.0:
            return {"cutting_N": 0.0, "rubbing_N": 0.0, "ploughing_N": 0.0}
        r = math.sqrt(Sn_mm)
        return {"cutting_N": self.A * Sn_mm, "rubbing_N": self.Bn_rub * r, "ploughing_N": self.Bn_plough * r}

    def stiffness_N_per_m(self, Sn_mm: float) -> float:
        """dFn/dSn at a depth, N/m (for the stability analysis)."""
        if Sn_mm <= 0.0:
            return 0.0
        return (self.A + 0.5 * self.B / math.sqrt(Sn_mm)) * 1e3

    def depth_for_force(self, Fn: float) -> float:
        """Inverse of Fn(Sn), mm: solve A r^2 + B r - Fn = 0 for r = sqrt(Sn)."""
        if Fn <= 0.0:
            return 0.0
        if self.A == 0.0:
            return (Fn / self.B) ** 2
        r = (-self.B + math.sqrt(self.B * self.B + 4.0 * self.A * Fn)) / (2.0 * self.A)
        return r * r
