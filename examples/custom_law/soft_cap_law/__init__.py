"""`control.law: soft_cap`, an example of a control law that lives in its own package.

Position control along the desired path (grind-hil's computed-torque loop, eq. 9, with J^T F, eq. 10);
once the measured normal force Fn passes `onset_fraction * F_nmax`, the normal reference backs off in
proportion to the excess, through a first-order filter, by at most `max_shift_mm`:

    shift = -clip(gain_um_per_N * (Fn - onset), 0, max_shift)   filtered with time constant tau_s

Its keys sit at control.soft_cap and are validated with the rest of the config.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field

from controller.law import ShiftedReferenceLaw


class SoftCapConfig(BaseModel):
    """control.soft_cap: the keys of this law (a default, a unit and a range each)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    onset_fraction: float = Field(0.8, gt=0.0, le=1.0, description="-, the law backs off above this x F_nmax")
    gain_um_per_N: float = Field(10.0, ge=0.0, le=100.0, description="um of back-off per N above the onset")
    max_shift_mm: float = Field(2.0, gt=0.0, le=20.0, description="mm, the largest back-off")
    tau_s: float = Field(0.01, gt=0.0, le=1.0, description="s, time constant of the back-off's filter")


class SoftCapLaw(ShiftedReferenceLaw):
    def __init__(self, arm, frame, timeline, *, kp, kv, F_nmax, F_nd, config: SoftCapConfig):
        super().__init__(arm, frame, timeline, kp=kp, kv=kv, F_nmax=F_nmax, F_nd=F_nd)
        self.onset_N = config.onset_fraction * F_nmax
        self.gain_m_per_N = config.gain_um_per_N * 1e-6
        self.max_shift_m = config.max_shift_mm * 1e-3
        self.tau_s = config.tau_s
        self.shift_m = 0.0  # <= 0: towards -n, out of the part

    def _shift(self, s, dt, z, vz, zd, vzd, Fn):
        target = -min(max(self.gain_m_per_N * (Fn - self.onset_N), 0.0), self.max_shift_m)
        a = 1.0 - math.exp(-dt / self.tau_s)
        previous = self.shift_m
        self.shift_m += a * (target - self.shift_m)
        velocity = (self.shift_m - previous) / dt
        engaged = -self.shift_m / self.max_shift_m
        return self.shift_m, velocity, 0.0, engaged, Fn


def make_soft_cap(cfg) -> SoftCapLaw:
    from hil_core.scenario import Timeline

    c = cfg.control
    return SoftCapLaw(cfg.nominal_arm().params(), cfg.workpiece.surface.frame(), Timeline.from_config(cfg),
                      kp=c.kp, kv=c.kv, F_nmax=c.F_nmax_N, F_nd=cfg.F_nd_N, config=c.soft_cap)


def register(laws) -> None:
    """The entry point (pyproject.toml): grind-hil calls it with its law registry."""
    laws.register("soft_cap", section=SoftCapConfig, factory=make_soft_cap,
                  description="position control; the reference backs off in proportion to the force above "
                              "onset_fraction x F_nmax (an example law from its own package)",
                  plot_label="back-off engaged (0..1)")
