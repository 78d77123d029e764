"""Motion profiles shared by the controller and the plant (written once)."""

from __future__ import annotations

import math


def raised_cosine(t: float, t0: float, distance: float, duration: float) -> tuple[float, float, float]:
    """(offset, velocity, acceleration) of a raised-cosine move of `distance` over `duration` from t0:
    zero velocity at both ends, the full distance held afterwards. Used for the safe-stop retract."""
    u = min(max((t - t0) / duration, 0.0), 1.0)
    r = distance * (0.5 - 0.5 * math.cos(math.pi * u))
    if u >= 1.0:
        return r, 0.0, 0.0
    w = math.pi / duration
    return r, distance * 0.5 * w * math.sin(math.pi * u), distance * 0.5 * w * w * math.cos(math.pi * u)
