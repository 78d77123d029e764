"""The grinding process beyond the nominal contact model:

  - spindle vibration: the contact forces times 1 + a1 sin(w t) + a2 sin(2 w t), w = 2 pi x the spindle
    frequency (the wheel's run-out and unbalance; only in contact);
  - coefficient drift: the contact model's coefficients times 1 + drift t / T over the scenario (T);
  - wheel wear: the wheel's radius shrinks by the wheel volume worn, removed volume / G, spread over its
    periphery: dr = V / (G pi d_s w). The wheel's surface then stands dr further from the part (the depth
    of cut and the cut both see it). Removed volume = width x the area cut (sample spacing x depth).
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import Field

from hil_core.plant_elements import register
from protocol.registry import Section

# parameters
FORCE_ON, OMEGA, VIB1, VIB2, DRIFT_PER_S, WEAR_ON, WEAR_PER_AREA, DRIFT_FROM_S = range(8)
N_PARAMS = 8
# state: the area cut so far (mm^2, per unit width), the wheel's radius loss (mm)
AREA_MM2, WEAR_MM = range(2)
N_STATE = 2  # the state's length


def params(pr, grinding, total_s: float, drift_from_s: float = 0.0) -> list[float]:
    """From plant.process (ProcessConfig, below), the grinding section and the scenario's length; the coefficients
    drift over the passes (from drift_from_s: a touch-off before the first pass grinds nothing)."""
    f_hz = pr.spindle_speed_hz
    if f_hz is None:
        f_hz = grinding.wheel_speed_mps / (math.pi * grinding.wheel_diameter_mm * 1e-3)
    drift = pr.coefficient_drift_pct / 100.0 / (total_s - drift_from_s)
    force_on = any(pr.spindle_vibration_pct) or drift != 0.0
    wear_on = pr.grinding_ratio is not None
    # dr (mm) per mm^2 of area cut: w A / (G pi d_s w) = A / (G pi d_s)
    per_area = 1.0 / (pr.grinding_ratio * math.pi * grinding.wheel_diameter_mm) if wear_on else 0.0
    return [1.0 if force_on else 0.0, 2.0 * math.pi * f_hz, pr.spindle_vibration_pct[0] / 100.0,
            pr.spindle_vibration_pct[1] / 100.0, drift, 1.0 if wear_on else 0.0, per_area, drift_from_s]


def initial_state() -> list[float]:
    return [0.0, 0.0]


def force_scale(p, t: float) -> float:
    """The factor on (Fn, Ft) at time t: vibration and drift."""
    wt = p[OMEGA] * t
    return (1.0 + p[VIB1] * math.sin(wt) + p[VIB2] * math.sin(2.0 * wt)) * (
        1.0 + p[DRIFT_PER_S] * max(t - p[DRIFT_FROM_S], 0.0))


def wear(p, s, area_mm2: float) -> None:
    """Another `area_mm2` cut (sample spacing x depth): the wheel's radius loss grows."""
    s[AREA_MM2] += area_mm2
    s[WEAR_MM] = s[AREA_MM2] * p[WEAR_PER_AREA]


# ---- the element's declaration: its config section (plant.process) and its registration ----------------------

class ProcessConfig(Section):
    """plant.process: the grinding process beyond the nominal contact model (plant_emulator/elements/
    process.py). Defaults: a perfect wheel, constant coefficients."""

    spindle_vibration_pct: tuple[Annotated[float, Field(ge=0.0, le=50.0)], Annotated[float, Field(ge=0.0, le=50.0)]] = (
        Field((0.0, 0.0), description="%, force ripple at the spindle frequency and its 2nd harmonic, of Fn (and Ft)"))
    spindle_speed_hz: float | None = Field(None, gt=0.0, le=1e4, description="Hz, wheel revolutions per second; "
                                           "null: grinding.wheel_speed_mps / (pi x wheel_diameter_mm)")
    grinding_ratio: float | None = Field(None, gt=0.0, le=1e6, description="-, G: removed volume per volume of "
                                         "wheel worn; the wheel's radius shrinks accordingly. null: no wear")
    coefficient_drift_pct: float = Field(0.0, ge=-90.0, le=100.0, description="%, linear change of the contact "
                                         "model's coefficients over the whole scenario")

    @property
    def active(self) -> bool:
        return any(self.spindle_vibration_pct) or self.grinding_ratio is not None or self.coefficient_drift_pct != 0.0


register("process", section=ProcessConfig, enabled=lambda s: s.active,
         description="the grinding process beyond the contact model: spindle vibration, wheel wear, coefficient drift",
         params=lambda sec, cfg, timeline: params(sec, cfg.grinding, timeline.total_s, timeline.pre_s),
         n_params=N_PARAMS,
         initial_state=lambda p, start: initial_state(), data_slot="ps", kernel_order=3)
