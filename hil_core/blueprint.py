"""The Rerun viewer layout of a grinding run, the series styles and the static scene (axes, workpiece).

One table (VIEWS) names every view and the entities it shows; `grind_blueprint()` builds the Rerun
blueprint from it and `blueprint_entities()` lists what a recording must hold so that no view is empty
(the .rrd read-back tests use it). The live layout:

    | Normal force (N): Fn true, Fn measured, F_nmax | Surface profile: before / after, axes, legend |
    | kn                                             |                                                |
    | Normal error (mm)                              | Arm (m): links, joints, wheel, workpiece, axes |
    | Torques (N m)                                  |                                                |
    | Tool x (m): desired, measured, true            | Timing (us), both processes                    |
    |                                                | Deadline monitor: misses, both processes       |

Offline (`grind sim`, `live=False`) there is no timing to show: the Timing and Deadline views are left out.

SERIES gives every scalar series one colour, width and legend name, in "quantity (who)" form. The
telemetry sender logs them static on the data, so they hold in whatever layout the viewer shows. Series
that coincide (the controller measures the plant's force and position exactly without sensor noise)
are drawn as a wide translucent band (the plant's truth) under a thin line (the controller's view).

Rerun's 2D views point y down and draw no axes: the scene (`scene_archetypes`) adds axis lines with
labelled ticks and the workpiece wall in the arm view; geometry negates y (see hil_core.telemetry). A
2D view keeps one scale on both axes, and a part is ~30 mm long and ~1 mm high: the surface view draws
heights SURFACE_HEIGHT_SCALE times taller (its name and its height tick say so; the tick's label is the
real height).
Only this module and the telemetry sender import rerun; `scene_params` needs nothing but the config.
"""

from __future__ import annotations

from typing import Any

# Colours (RGB or RGBA). Magenta is used for kn only: the browser test finds the kn curve by it.
RED = (230, 60, 60)
BLUE = (70, 130, 230)
GREEN = (60, 180, 90)
GREY = (150, 150, 150)
MAGENTA = (255, 0, 255)
ORANGE = (240, 150, 40)
BAND = (170, 170, 170, 110)  # wide translucent band under a thin line: both stay visible
AXIS = (200, 200, 200)
WORKPIECE = (230, 170, 100)
# the cut profiles: light enough that their legend labels (text in the point's colour on Rerun's grey
# label box) stay readable on the dark 2D background
SURFACE_BEFORE = (225, 225, 225)
SURFACE_AFTER = (90, 230, 120)
# Background of the two 2D views: chosen by the blueprint only, so a browser test can tell the project's
# layout (these two views, top and middle of the right column) from the viewer's own automatic grid.
VIEW_BACKGROUND_2D = (22, 30, 46)
SURFACE_HEIGHT_SCALE = 10.0  # the surface view's vertical exaggeration
SURFACE_VIEW = f"Surface profile (mm, height x{SURFACE_HEIGHT_SCALE:g})"

# entity -> (colour, legend name, width in ui points[, value below which the sample is left out])
SERIES: dict[str, tuple] = {
    "plant/force/Fn": (BAND, "Fn true (plant)", 6.0),
    "plant/force/Ft": (GREY, "Ft true (plant)", 1.5),
    "plant/force/Fn_peak": ((110, 110, 110), "Fn peak over sub-steps (plant)", 1.0),
    "plant/force/Fn_measured": (BLUE, "Fn measured (plant sensor)", 1.5),
    "controller/force/Fn_measured": (BLUE, "Fn measured (controller)", 1.5),
    "controller/force/Fx_measured": ((120, 160, 230), "Fx measured (controller)", 1.0),
    "controller/force/Fy_measured": ((120, 200, 230), "Fy measured (controller)", 1.0),
    "controller/force/F_nmax": (RED, "F_nmax", 2.5),
    "controller/kn": (MAGENTA, "kn (controller)", 3.0),
    "plant/kn_applied": ((200, 120, 200), "kn applied (plant)", 1.5),
    "controller/error/normal_mm": (ORANGE, "normal error (controller)", 1.5),
    "controller/s_mm": (GREY, "s (controller)", 1.0),
    "plant/s_mm": (GREY, "s (plant)", 1.0),
    # the workpiece reports AIR_MM (-1000 mm) where the tool is over air, and values interpolated towards it
    # at the part's edges; no real surface lies 100 mm below nominal (features are <= 50 mm): left out
    "plant/surface_mm": (GREEN, "surface height under the tool (plant)", 1.5, -100.0),
    "controller/tool/desired_x": (RED, "x desired", 1.5),
    "controller/tool/actual_x": (BLUE, "x measured (controller)", 1.5),
    "plant/tool/x": (BAND, "x true (plant)", 6.0),
    "controller/tool/desired_y": (RED, "y desired", 1.5),
    "controller/tool/actual_y": (BLUE, "y measured (controller)", 1.5),
    "plant/tool/y": (BAND, "y true (plant)", 6.0),
    "controller/tau_p/0": ((70, 130, 230), "tau_p joint 1", 1.5),
    "controller/tau_p/1": ((140, 180, 250), "tau_p joint 2", 1.5),
    "controller/tau_bar/0": ((60, 180, 90), "tau_bar joint 1", 1.5),
    "controller/tau_bar/1": ((140, 220, 150), "tau_bar joint 2", 1.5),
    "controller/tau_hat/0": ((170, 90, 230), "tau_hat joint 1", 1.5),
    "controller/tau_hat/1": ((205, 165, 245), "tau_hat joint 2", 1.5),
    "controller/timing/compute_us": ((70, 130, 230), "compute (controller)", 1.0),
    "controller/timing/state_to_command_us": ((140, 180, 250), "state to command (controller)", 1.0),
    "controller/timing/state_age_us": ((120, 200, 230), "state age (controller)", 1.0),
    "plant/timing/compute_us": ((240, 150, 40), "compute (plant)", 1.0),
    "plant/timing/lateness_us": ((250, 200, 90), "lateness (plant)", 1.0),
    "controller/deadline/misses": ((70, 130, 230), "misses (controller)", 2.0),
    "controller/deadline/consecutive_misses": ((140, 180, 250), "consecutive misses (controller)", 1.0),
    "controller/deadline/success_rate": ((70, 130, 230), "success rate (controller)", 1.0),
    "plant/deadline/misses": ((240, 150, 40), "misses (plant)", 2.0),
    "plant/deadline/consecutive_misses": ((250, 200, 90), "consecutive misses (plant)", 1.0),
    "plant/deadline/success_rate": ((240, 150, 40), "success rate (plant)", 1.0),
}

# (view name, kind, origin, entities shown, live only). Spatial views show their origin's subtree.
VIEWS: tuple[tuple[str, str, str, tuple[str, ...], bool], ...] = (
    ("Normal force (N)", "time", "/",
     ("plant/force/Fn", "controller/force/Fn_measured", "controller/force/F_nmax"), False),
    ("kn", "time", "/", ("controller/kn",), False),
    ("Normal error (mm)", "time", "/", ("controller/error/normal_mm",), False),
    ("Torques (N m)", "time", "/",
     tuple(f"controller/{term}/{j}" for term in ("tau_p", "tau_bar", "tau_hat") for j in (0, 1)), False),
    (SURFACE_VIEW, "2d", "plant/surface",
     ("plant/surface/before", "plant/surface/after", "plant/surface/axes", "plant/surface/ticks",
      "plant/surface/legend"), False),
    ("Arm (m)", "2d", "plant/arm",
     ("plant/arm/links", "plant/arm/joints", "plant/arm/wheel", "plant/arm/workpiece", "plant/arm/axes",
      "plant/arm/ticks"), False),
    ("Tool x (m)", "time", "/", ("controller/tool/desired_x", "controller/tool/actual_x", "plant/tool/x"), False),
    ("Timing (us)", "time", "/",
     ("controller/timing/compute_us", "controller/timing/state_to_command_us", "controller/timing/state_age_us",
      "plant/timing/compute_us", "plant/timing/lateness_us"), True),
    ("Deadline monitor (misses)", "time", "/",
     ("controller/deadline/misses", "controller/deadline/consecutive_misses", "plant/deadline/misses",
      "plant/deadline/consecutive_misses"), True),
)
LEFT_COLUMN = ("Normal force (N)", "kn", "Normal error (mm)", "Torques (N m)", "Tool x (m)")  # one time axis


def blueprint_entities(live: bool = True) -> set[str]:
    """Every entity path the layout shows: a recording holding all of them has no empty view."""
    return {e for _, _, _, ents, live_only in VIEWS if live or not live_only for e in ents}


def grind_blueprint(live: bool = True) -> Any:
    """The rerun.blueprint.Blueprint of VIEWS: the time series of the law left, 2D views and timing right."""
    import rerun.blueprint as rrb

    views = {}
    for name, kind, origin, ents, live_only in VIEWS:
        if live_only and not live:
            continue
        if kind == "time":
            views[name] = rrb.TimeSeriesView(name=name, origin=origin, contents=list(ents),
                                             plot_legend=rrb.PlotLegend(corner="LeftTop", visible=True))
        else:
            views[name] = rrb.Spatial2DView(name=name, origin=origin, background=list(VIEW_BACKGROUND_2D))
    left = [views[n] for n in LEFT_COLUMN]
    right_names = [n for n in views if n not in LEFT_COLUMN]
    right = [views[n] for n in right_names]
    shares = [2.0 if n in (SURFACE_VIEW, "Arm (m)") else 1.0 for n in right_names]  # 2D views taller
    # the side panels (sources and blueprint tree, selection) and the streams list collapsed: the views get
    # the whole window (at 1280x800 they had half of it); each panel opens again from the top bar
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Vertical(*left), rrb.Vertical(*right, row_shares=shares), column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed"),
    )


def blueprint_from_spec(spec: str | None) -> Any:
    """'module:function' (optionally ':function?live=0') -> the blueprint it returns; None -> None."""
    if not spec:
        return None
    import importlib

    target, _, query = spec.partition("?")
    module, _, func = target.partition(":")
    kwargs = {}
    for item in filter(None, query.split("&")):
        key, _, value = item.partition("=")
        kwargs[key] = value not in ("0", "false", "")
    return getattr(importlib.import_module(module), func)(**kwargs)


# ---- the static scene: axes, ticks, the workpiece wall ----------------------------------------------


def scene_params(cfg) -> dict:
    """Plain numbers the scene needs, from a hil_core.config.Config (JSON-able: crosses the ring)."""
    from hil_core.workpiece import AIR_MM, Workpiece

    f = cfg.workpiece.surface.frame()
    initial = Workpiece(cfg.workpiece).initial
    solid = initial[initial > AIR_MM + 1.0]
    h_lo, h_hi = (float(solid.min()), float(solid.max())) if solid.size else (0.0, 0.0)
    px, py = cfg.workpiece.surface.point_m
    return {
        "px": float(px), "py": float(py), "nx": float(f.nx), "ny": float(f.ny),
        "tx": float(f.tx), "ty": float(f.ty),
        "xd": float(cfg.control.desired.x_m), "yd": float(cfg.control.desired.y_m),
        "length_mm": float(cfg.workpiece.length_mm), "lead_mm": float(cfg.workpiece.lead_mm),
        "reach_m": float(sum(cfg.arm.link_lengths_m)), "h_lo_mm": h_lo, "h_hi_mm": h_hi,
    }


def _axes(x0: float, x1: float, y0: float, y1: float, x_ticks: list[float], y_ticks: list[float],
          unit: str, y_scale: float = 1.0) -> tuple[list, list, list]:
    """(axis strips, tick points, tick labels) in data coordinates (y up; the caller negates y; y0, y1 and
    the y ticks in real units, drawn y_scale times taller). Few labels: Rerun draws each on a box of fixed
    pixel size, and the views are small."""
    tick = 0.015 * (x1 - x0)
    strips = [[(x0, 0.0), (x1, 0.0)], [(0.0, y0 * y_scale), (0.0, y1 * y_scale)]]
    points, labels = [], []
    for v in x_ticks:
        strips.append([(v, -tick), (v, tick)])
        points.append((v, -2.5 * tick))
        labels.append(f"{v:g}" + (f" {unit}" if v == x_ticks[-1] else ""))
    for v in y_ticks:
        strips.append([(-tick, v * y_scale), (tick, v * y_scale)])
        points.append((-2.5 * tick, v * y_scale))
        labels.append(f"{v:+g} {unit}")
    return strips, points, labels


def scene_archetypes(p: dict) -> list[tuple[str, Any]]:
    """Static (entity, archetype) pairs: both 2D views' axes and ticks, the workpiece wall."""
    import numpy as np
    import rerun as rr

    def flip(pts):
        a = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        return a * np.array([1.0, -1.0])

    out: list[tuple[str, Any]] = []
    # surface view: s along the part (mm) and height (mm, drawn SURFACE_HEIGHT_SCALE x taller); y labelled at
    # the top of the profile only
    L = p["length_mm"]
    S = SURFACE_HEIGHT_SCALE
    top = round(p["h_hi_mm"], 2) if p["h_hi_mm"] > 0.05 else 0.5
    strips, pts, labels = _axes(-0.03 * L, 1.03 * L, min(-0.3, p["h_lo_mm"] - 0.2), top + 0.3,
                                [0.0, L], [top], "mm", y_scale=S)
    out.append(("plant/surface/axes", rr.LineStrips2D([flip(s) for s in strips], colors=[AXIS], radii=-0.75)))
    out.append(("plant/surface/ticks", rr.Points2D(flip(pts), labels=labels, colors=[AXIS], radii=-1.0,
                                                  show_labels=True)))
    # the legend: which colour is the uncut and which the cut profile, over the part's ends (features sit
    # in its middle), below the height tick: inside the view's bounds (a label on them is cut in half)
    legend_y = 0.7 * top * S
    out.append(("plant/surface/legend", rr.Points2D(flip([(0.18 * L, legend_y), (0.82 * L, legend_y)]),
                                                   labels=["uncut (before)", "cut (after)"],
                                                   colors=[list(SURFACE_BEFORE), list(SURFACE_AFTER)], radii=-3.0,
                                                   show_labels=True)))
    # arm view: x, y in m from the base
    reach = p["reach_m"]
    half_reach = round(reach / 2, 2)
    strips, pts, labels = _axes(-0.05 * reach, 1.1 * reach, -0.3 * reach, 0.6 * reach,
                                [half_reach, round(reach, 2)], [round(0.5 * half_reach, 2)], "m")
    out.append(("plant/arm/axes", rr.LineStrips2D([flip(s) for s in strips], colors=[AXIS], radii=-0.75)))
    out.append(("plant/arm/ticks", rr.Points2D(flip(pts), labels=labels, colors=[AXIS], radii=-1.0,
                                              show_labels=True)))
    # the workpiece: a wall on the nominal surface line, 20 mm deep into the material, as long as the
    # part plus its leads, centred on the desired tool point (the part moves past it, or the tool along it)
    half = (0.5 * L + p["lead_mm"]) * 1e-3
    depth = 0.02
    c = np.array([p["xd"], p["yd"]])
    n = np.array([p["nx"], p["ny"]])
    t = np.array([p["tx"], p["ty"]])
    on_surface = c - n * float(np.dot(c - np.array([p["px"], p["py"]]), n))
    corners = [on_surface - t * half, on_surface + t * half, on_surface + t * half + n * depth,
               on_surface - t * half + n * depth, on_surface - t * half]
    out.append(("plant/arm/workpiece", rr.LineStrips2D([flip(corners)], colors=[WORKPIECE], radii=-2.0,
                                                       labels=["workpiece"], show_labels=True)))
    return out


def series_archetype(entity: str) -> Any | None:
    """Static rr.SeriesLines of SERIES[entity], or None for a series the table does not know."""
    spec = SERIES.get(entity)
    if spec is None:
        return None
    import rerun as rr

    color, name, width = spec[:3]
    return rr.SeriesLines(colors=[list(color)], names=[name], widths=[width])


def absent_below(entity: str) -> float | None:
    """Samples of this series below the returned value are placeholders, left out of the recording."""
    spec = SERIES.get(entity)
    return spec[3] if spec is not None and len(spec) > 3 else None
