"""The scenario's timeline, shared by plant and controller: which pass, how far into it, where the
desired tool path is. Pure functions of the config and the plant time.
"""

from __future__ import annotations

from dataclasses import dataclass

from hil_core.config import Config


@dataclass(frozen=True, slots=True)
class Timeline:
    pass_duration_s: float
    passes: int
    feed_speed_mps: float
    tool_feed: bool  # True: the tool moves along the part ("tool"); False: the part moves ("workpiece")
    lead_mm: float  # the scan starts this far before the part (s = -lead_mm)
    x_d: float
    y_d: float
    tx: float
    ty: float
    # the touch-off before the first pass (control.touch_off; 0: none): pre_air_s in the air (the part at
    # -lead_mm), then pre_slot_s with the part standing at each of pre_scan_mm (model s, mm) in turn
    pre_s: float = 0.0
    pre_air_s: float = 0.0
    pre_slot_s: float = 0.0
    pre_scan_mm: tuple[float, ...] = ()

    @classmethod
    def from_config(cls, cfg: Config) -> "Timeline":
        f = cfg.workpiece.surface.frame()
        d = cfg.control.desired
        air_s, slot_s, points = touch_off_schedule(cfg)
        return cls(cfg.pass_duration_s, cfg.scenario.passes, cfg.workpiece.feed_speed_mps,
                   cfg.workpiece.feed == "tool", cfg.workpiece.lead_mm, d.x_m, d.y_m, f.tx, f.ty,
                   air_s + slot_s * len(points), air_s, slot_s, points)

    @property
    def total_s(self) -> float:
        return self.pre_s + self.pass_duration_s * self.passes

    def phase(self, t: float) -> tuple[int, float]:
        """(pass index, time into that pass); past the end: the last pass at its end. During a touch-off
        before the first pass: pass 0 at a negative time."""
        t -= self.pre_s
        if t < 0.0:
            return 0, t
        if t >= self.pass_duration_s * self.passes:
            return self.passes - 1, self.pass_duration_s
        k = int(t // self.pass_duration_s)
        return k, t - k * self.pass_duration_s

    def touch_slot(self, t: float) -> tuple[int, float] | None:
        """During the touch-off: (point index, time at it), (-1, t) in the air before the first; else None."""
        if t >= self.pre_s:
            return None
        if t < self.pre_air_s:
            return -1, t
        j = min(int((t - self.pre_air_s) // self.pre_slot_s), len(self.pre_scan_mm) - 1)
        return j, t - self.pre_air_s - j * self.pre_slot_s

    def scan_mm(self, t: float) -> float:
        """Where on the part (s, mm) the desired tool point is: -lead_mm at the start of a pass.

        Part feed: every pass runs -lead -> L + lead, starting and ending in the air beside the part
        (the part is brought back between passes). Tool feed: the path goes back and forth, so odd
        passes run the other way (no jump of the arm).
        """
        k, tp = self.phase(t)
        if tp < 0.0:  # the touch-off: the part stands at each point in turn
            j, _ = self.touch_slot(t)
            return -self.lead_mm if j < 0 else self.pre_scan_mm[j]
        travel = self.feed_speed_mps * tp * 1e3
        if self.tool_feed and k % 2 == 1:
            return self.pass_duration_s * self.feed_speed_mps * 1e3 - self.lead_mm - travel
        return travel - self.lead_mm

    def desired(self, t: float) -> tuple[float, float, float, float]:
        """(x, y, xdot, ydot) of the desired tool point (eq. 17; constant when the part moves)."""
        if not self.tool_feed:
            return self.x_d, self.y_d, 0.0, 0.0
        k, _ = self.phase(t)
        s_m = (self.scan_mm(t) + self.lead_mm) * 1e-3  # path length from the start point
        v = self.feed_speed_mps * (-1.0 if k % 2 == 1 else 1.0)
        if t >= self.total_s:
            v = 0.0
        return self.x_d + self.tx * s_m, self.y_d + self.ty * s_m, self.tx * v, self.ty * v


def touch_off_schedule(cfg: Config) -> tuple[float, float, tuple[float, ...]]:
    """control.touch_off's fixed schedule: (s in the air, s per point, the points), (0, 0, ()) when off. In the
    air the tool backs off to standoff_mm and the reading is averaged for the tare (50 ms); at each point the
    worst case: a search of max_travel_mm and the way back (max_travel_mm and 0.5 mm more)."""
    t = cfg.control.touch_off
    if not t.enabled or cfg.control.nominal_force_N is None:
        return 0.0, 0.0, ()
    ramp_s = 2.0 * t.retract_speed_mm_s * 1e-3 / TOUCH_OFF_ACCEL_MPS2  # speeding up and slowing down
    air_s = t.standoff_mm / t.retract_speed_mm_s + ramp_s + TOUCH_OFF_TARE_S + 0.01
    slot_s = t.max_travel_mm / t.speed_mm_s + (t.max_travel_mm + 0.5) / t.retract_speed_mm_s + ramp_s + 0.02
    period = cfg.control.period_s  # whole control periods, so that the plant and the controller agree exactly
    air_s, slot_s = round(air_s / period + 0.5) * period, round(slot_s / period + 0.5) * period
    return air_s, slot_s, tuple(float(x) for x in t.scan_mm)


TOUCH_OFF_TARE_S = 0.05  # the touch-off's own tare: the reading averaged over the air phase's last 50 ms
# the touch-off's moves along n speed up and slow down at most this fast (m/s^2): a step of the path's speed is an
# acceleration spike the arm's position loop answers with a ringing that grows at two cycles of command delay
TOUCH_OFF_ACCEL_MPS2 = 0.5


@dataclass(frozen=True, slots=True)
class PartCoordinates:
    """Where a tool point is relative to the part, defined once for the plant (true position) and the
    controller (its nominal model): s_mm along the part (s = 0 at the part's leading edge, as the workpiece
    profile) and the height of the tool in front of the nominal surface line, mm. (The plant's physics
    sub-step inlines the same arithmetic for speed.)"""

    nx: float
    ny: float
    tx: float
    ty: float
    x0: float  # a point of the nominal surface line, m
    y0: float
    s_origin_mm: float  # tangential coordinate (world) of the scan's start point
    part_feed: bool  # the part moves past the tool (workpiece feed)
    timeline: Timeline

    @classmethod
    def from_config(cls, cfg: Config) -> "PartCoordinates":
        f = cfg.workpiece.surface.frame()
        x0, y0 = cfg.workpiece.surface.point_m
        d = cfg.control.desired
        s_origin_mm = ((d.x_m - x0) * f.tx + (d.y_m - y0) * f.ty) * 1e3
        return cls(f.nx, f.ny, f.tx, f.ty, x0, y0, s_origin_mm, cfg.workpiece.feed == "workpiece",
                   Timeline.from_config(cfg))

    def s_mm(self, x: float, y: float, t: float) -> float:
        s = ((x - self.x0) * self.tx + (y - self.y0) * self.ty) * 1e3 - self.s_origin_mm
        return s + (self.timeline.scan_mm(t) if self.part_feed else -self.timeline.lead_mm)

    def height_mm(self, x: float, y: float) -> float:
        return -((x - self.x0) * self.nx + (y - self.y0) * self.ny) * 1e3
