"""The Rerun viewer layout for a grinding run, sent by the plant process only.

Usage: `Telemetry(config, "plant", blueprint=grind_blueprint())`; the blueprint goes with the
recording (saved into the plant's .rrd, or sent on connect), so the viewer opens on:

    | Normal force (Fn, Fn_measured, F_nmax) | Surface profile before/after (mm) |
    | kn                                     | Arm (2D, m): links, joints, wheel |
    | Normal error (mm)                      | Tool position (desired, actual)   |
    | Torques tau_p, tau_bar, tau_hat        | Timing (us), both processes       |
    |                                        | Deadline monitor (misses)         |

Entity paths are the ones agreed for hil_core.telemetry (see its docstring).
"""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

# Colours chosen so the limit line stands out against the measured/true force.
_RED = [230, 60, 60]
_BLUE = [70, 130, 230]
_GREEN = [60, 180, 90]
_GREY = [150, 150, 150]


def _series(color: list[int], name: str, width: float = 1.5) -> rr.SeriesLines:
    return rr.SeriesLines(colors=[color], names=[name], widths=[width])


def grind_blueprint() -> rrb.Blueprint:
    """Layout: normal force with the F_nmax line, kn, normal error, surface, arm, tool, torques, timing."""
    force = rrb.TimeSeriesView(
        name="Normal force (N)",
        origin="/",
        contents=["plant/force/Fn", "controller/force/Fn_measured", "controller/force/F_nmax"],
        overrides={
            "plant/force/Fn": _series(_GREY, "Fn (plant)"),
            "controller/force/Fn_measured": _series(_BLUE, "Fn measured"),
            "controller/force/F_nmax": _series(_RED, "F_nmax", width=2.5),
        },
    )
    kn = rrb.TimeSeriesView(name="kn", origin="/", contents=["controller/kn"])
    error = rrb.TimeSeriesView(
        name="Normal error (mm)", origin="/", contents=["controller/error/normal_mm"]
    )
    tool = rrb.TimeSeriesView(
        name="Tool x",
        origin="/",
        contents=["controller/tool/desired_x", "controller/tool/actual_x", "plant/tool/x"],
        overrides={
            "controller/tool/desired_x": _series(_RED, "desired x"),
            "controller/tool/actual_x": _series(_BLUE, "actual x (controller)"),
            "plant/tool/x": _series(_GREY, "x (plant)"),
        },
    )
    torques = rrb.TimeSeriesView(
        name="Torques (N m)",
        origin="/",
        contents=["controller/tau_p/**", "controller/tau_bar/**", "controller/tau_hat/**"],
    )
    timing = rrb.TimeSeriesView(name="Timing (us)", origin="/",
                                contents=["controller/timing/**", "plant/timing/**"])
    deadline = rrb.TimeSeriesView(
        name="Deadline monitor", origin="/",
        contents=["controller/deadline/misses", "controller/deadline/consecutive_misses"],
    )
    surface = rrb.Spatial2DView(
        name="Surface profile (mm)",
        origin="plant/surface",
        overrides={
            "plant/surface/before": rr.LineStrips2D.from_fields(colors=[_GREY]),
            "plant/surface/after": rr.LineStrips2D.from_fields(colors=[_GREEN]),
        },
    )
    arm = rrb.Spatial2DView(name="Arm (m)", origin="plant/arm")
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(force, kn, error, torques),
            rrb.Vertical(surface, arm, tool, timing, deadline),
            column_shares=[3, 2],
        ),
    )
