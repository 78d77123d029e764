"""A touch-off (search) move before the first pass (`control.touch_off`), as a grinding cell does it: the part
stands still under the tool at each of a few points of its face in turn; at each the tool approaches along the
surface normal from a stand-off further back than any calibration error puts it, slowly, until the (tared) force
passes a threshold; the surface is registered there and the tool backs off at once (a stationary arm loaded to
the nominal force sticks in its joints' static friction and jumps free on the way back: at two cycles of command
delay that jump rang up into an instability). The deepest surface found is the face (a feature stands above it;
off the part, nothing is found). The first pass runs at the offset that holds the nominal force there: the
surface, plus the contact depth at the nominal force in the controller's contact model, plus the arm's deflection
under it (the gears' compliance as identified, control.force_limit.gear_stiffness_Nm_per_rad; none without it),
approached from just above the registered surface; the registration's drift correction holds it from there.

Unlike the touch-off on the move (controller.calibration.NominalForceRegistration's lead-in), the search starts
above the part whatever the sign of the error along n, so a tool that is further in than the model says is not
driven into the part's edge, and one further out still finds the face before a feature arrives.

The registered surface: the tool's normal position (the encoders, through the nominal kinematics) as old as the
reading when the force crossed the threshold (the crossing linear between two samples, the reading's age the
sensor chain's: latency, sample-and-hold, filter group delay), less the contact depth at the threshold in the
controller's contact model. A tool searching at v stands v x the age past that point when the reading arrives;
taking its recorded position instead of subtracting v x the age also holds when the contact stops it. Positions
are along n in the offset's coordinates: m past the model's path, > 0 into the part.
"""

from __future__ import annotations

import math

from hil_core.contact import ContactParams
from hil_core.scenario import TOUCH_OFF_ACCEL_MPS2, TOUCH_OFF_TARE_S, Timeline


class TouchOff:
    """The path offset along n during the touch-off, and what it registers for the passes."""

    def __init__(self, timeline: Timeline, model: ContactParams, *, nominal_force_N: float, standoff_mm: float,
                 speed_mm_s: float, threshold_N: float, max_travel_mm: float, retract_speed_mm_s: float,
                 clearance_mm: float, sensor_delay_s: float, hold_s: float, compliance_m_per_N: float = 0.0):
        self.timeline = timeline
        self.model = model
        self.F_nom = nominal_force_N
        self.depth_nom_m = model.depth_for_force(nominal_force_N) * 1e-3
        self.standoff_m = standoff_mm * 1e-3
        self.v = speed_mm_s * 1e-3
        self.threshold_N = threshold_N
        self.depth_threshold_m = model.depth_for_force(threshold_N) * 1e-3
        self.max_travel_m = max_travel_mm * 1e-3
        self.v_retract = retract_speed_mm_s * 1e-3
        self.clearance_m = clearance_mm * 1e-3
        self.approached = False  # the first pass's tare is done and the tool waits above the registered surface
        self.compliance_m_per_N = compliance_m_per_N  # the arm's deflection along n per N of normal force, m/N
        self.sensor_delay_s = sensor_delay_s
        self.hold_s = hold_s  # s into the first pass the tool waits (the pass's own tare) before it goes in
        self.offset_m = 0.0
        self.rate_mps = 0.0
        self._to_target: float | None = None  # the level a move goes to (None: a search)
        self.bias_N = 0.0  # the normal reading in the air, before the first point
        self._bias_sum, self._bias_n = 0.0, 0
        self.points: list[dict] = []  # per point: scan_mm, found, touch_s, surface_mm, offset_mm
        self.chosen: int | None = None
        self.fault: str | None = None
        self.done = False
        self._j = -1
        self._state = "air"
        self._prev: tuple[float, float] | None = None  # (t, Fn) of the last cycle in the search
        self._z_hist: list[tuple[float, float]] = []  # (t, tool position along n), the search's last cycles
        self._z_hist_n = 200  # enough for a reading 0.2 s old at 1 kHz
        self._target_m = -self.standoff_m
        self._final_m = -self.standoff_m  # where the tool waits for the pass (once the part has left the last point)

    def surface_from_crossing(self, t_before: float, F_before: float, t_after: float, F_after: float) -> float:
        """The surface (m along n) from the two samples the tared force crossed the threshold between: the tool's
        position as old as the reading (the crossing's time, linear between the samples, less the reading's age),
        less the contact depth at the threshold. (Not the search speed x the age: the contact stops a tool that
        strikes it, so the tool is not where the speed would have put it.)"""
        f = (self.threshold_N - F_before) / (F_after - F_before) if F_after > F_before else 1.0
        t_c = t_before + min(max(f, 0.0), 1.0) * (t_after - t_before)
        return self.z_at(t_c - self.sensor_delay_s) - self.depth_threshold_m

    def z_at(self, t: float) -> float:
        """The tool's normal position at t from the positions recorded in the search (linear between them)."""
        h = self._z_hist
        if t <= h[0][0]:
            return h[0][1]
        for (t0, z0), (t1, z1) in zip(h, h[1:], strict=False):
            if t <= t1:
                return z0 + (z1 - z0) * (t - t0) / (t1 - t0) if t1 > t0 else z1
        return h[-1][1]

    def update(self, t: float, dt: float, Fn: float, path_in_charge: bool, tool_lag_m: float) -> tuple[float, float]:
        """(offset m, rate m/s) for this cycle from the (untared) normal reading and the tool's lag behind the
        offset path (m along n)."""
        slot = self.timeline.touch_slot(t)
        z_tool = self.offset_m - tool_lag_m
        Fn -= self.bias_N
        if slot is None:  # the first pass: wait above the registered surface, then approach it
            rate, v_max = self._approach(t, dt)
        else:
            j, t_in = slot
            if j != self._j:  # the part stands at the next point: search from the stand-off
                self._finish_point()
                self._j, self._state, self._prev, self._z_hist = j, "search", None, []
                self.points.append({"scan_mm": self.timeline.pre_scan_mm[j], "found": False})
                if self._bias_n:
                    self.bias_N, self._bias_n = self._bias_sum / self._bias_n, 0
            self._to_target = None
            rate, v_max = self._step(t, dt, t_in, Fn, path_in_charge, tool_lag_m, z_tool)
        rate = min(max(rate, -v_max), v_max)
        if self._to_target is not None:  # a move to a level: slow down in time to stop there
            d = self._to_target - self.offset_m
            rate = math.copysign(min(abs(rate), math.sqrt(2.0 * TOUCH_OFF_ACCEL_MPS2 * abs(d))), d)
        a = TOUCH_OFF_ACCEL_MPS2 * dt
        rate = min(max(rate, self.rate_mps - a), self.rate_mps + a)
        if self._to_target is not None and abs(self._to_target - self.offset_m) <= abs(rate) * dt:
            rate = (self._to_target - self.offset_m) / dt  # arrived
        off = self.offset_m + rate * dt
        self.rate_mps = rate
        self.offset_m = off
        return off, rate

    def _step(self, t, dt, t_in, Fn, path_in_charge, tool_lag_m, z_tool) -> tuple[float, float]:
        if self._state == "air":  # back off to the stand-off; average the reading for the tare
            if t >= self.timeline.pre_air_s - TOUCH_OFF_TARE_S:
                self._bias_sum += Fn
                self._bias_n += 1
            self._to_target = -self.standoff_m
            return (-self.standoff_m - self.offset_m) / dt, self.v_retract
        p = self.points[-1]
        if self._state == "search":
            self._z_hist.append((t, z_tool))
            if len(self._z_hist) > self._z_hist_n:
                del self._z_hist[0]
            if self._prev is not None and Fn > self.threshold_N:
                t0, F0 = self._prev
                surface_m = self.surface_from_crossing(t0, F0, t, Fn)
                # the offset that holds the nominal force there: its contact depth and the arm's deflection under it
                offset_m = surface_m + self.depth_nom_m + self.compliance_m_per_N * self.F_nom
                p.update(found=True, touch_s=round(t, 6), surface_mm=round(surface_m * 1e3, 6),
                         offset_mm=round(offset_m * 1e3, 6))
                self._state, self._target_m = "retract", -self.standoff_m
                self.rate_mps = 0.0  # the search stops at once; the way back speeds up gently
            elif self.offset_m >= -self.standoff_m + self.max_travel_m:
                self._state = "retract"  # nothing here
                self._target_m = -self.standoff_m
            else:
                self._prev = (t, Fn)
                return self.v, self.v
        if self._state == "retract" and self._j == len(self.timeline.pre_scan_mm) - 1:
            self._choose()
        self._to_target = self._target_m
        return (self._target_m - self.offset_m) / dt, self.v_retract

    def _finish_point(self) -> None:
        """A point left before its search ended (the schedule is for the worst case: it should not happen)."""
        if self.points and self._state == "search":
            self.points[-1]["cut_short"] = True

    def _choose(self) -> None:
        """After the last point: the face is the deepest surface found; wait above it for the pass."""
        if self.chosen is not None or self.fault is not None:
            return
        found = [i for i, p in enumerate(self.points) if p["found"] and "offset_mm" in p]
        if not found:
            self.fault = (f"control.touch_off: nothing felt within max_travel_mm = {self.max_travel_m * 1e3:g} mm "
                          f"at any of scan_mm = {list(self.timeline.pre_scan_mm)}")
            return
        self.chosen = max(found, key=lambda i: self.points[i]["surface_mm"])
        self._final_m = self.points[self.chosen]["surface_mm"] * 1e-3 - self.clearance_m

    def _approach(self, t, dt) -> tuple[float, float]:
        """The first pass's start: to the level above the registered surface (the part has left the last point),
        and wait there for the pass's tare."""
        k, tp = self.timeline.phase(t)
        self._to_target = self._final_m
        if abs(self.offset_m - self._final_m) <= 1e-6 and (k > 0 or tp >= self.hold_s):
            self.approached = True
        return (self._final_m - self.offset_m) / dt, self.v_retract

    def hand_over_due(self, t: float) -> bool:
        """Whether the touch-off is over and the passes' registration takes the offset now."""
        return not self.done and self.approached

    def hand_over(self, registration) -> None:
        """The registration (controller.calibration.NominalForceRegistration) takes over: registered at the chosen
        point's offset, approached from where the tool waits at registration.search_speed_mm_s."""
        self.done = True
        reg = registration
        reg.registered = True
        reg.touch_s = self.points[self.chosen]["touch_s"]
        reg.registered_offset_m = self.points[self.chosen]["offset_mm"] * 1e-3
        reg.offset_m = self.offset_m
        reg._pending_m = reg.registered_offset_m - self.offset_m

    def summary(self) -> dict:
        return {"points": self.points, "chosen": self.chosen, "bias_N": round(self.bias_N, 6),
                "duration_s": round(self.timeline.pre_s, 6), **({} if self.fault is None else {"fault": self.fault})}
