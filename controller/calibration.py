"""What a grinding cell does about an imperfect sensor and an imperfectly calibrated part, in the
controller (the same offline and live): a tare of the F/T sensor off contact, and a registration of
the part that makes the nominal force a regulated one (`control.nominal_force_N`).

Tare: in each pass's approach (the tool in the air before the part), the readings of a short window are
averaged into the bias, which is subtracted from every later reading. A bias that drifts is taken out
again at the next pass's approach.

Registration: the paper's nominal force is set by a 0.145 mm interference of the path with the part, so
a calibration error of that size moves it by tens of N. With a regulated nominal the path is offset
along the surface normal by an amount the controller finds itself:
- before the touch-off the path stands `standoff_mm` back from where the model puts it;
- on the flat lead-in of the first pass (`lead_in_mm`) the offset moves towards the part (at most
  `search_speed_mm_s`) at a rate proportional to the depth error, the depth read from the measured
  force through the controller's contact model: a search at low force, then the offset that gives the
  nominal force;
- afterwards the offset is kept (the part is registered) and corrected only slowly
  (`drift_time_constant_s`), only while the path is in charge and the force is within `drift_band_N` of
  the nominal. A lump (force above the band, or the cap in charge) and a pit (no force) leave it alone,
  so the path still cuts a lump down to the path or to what the cap allows, instead of riding over it
  as a fast constant-force loop would;
- a drift that is a ramp (the wheel's wear, the grinding coefficients' drift) would accumulate while the
  correction waits on a feature: with `drift_rate_mm_s` the offset goes on moving at an estimated drift
  rate there (the identified rate, or, with `drift_rate_time_constant_s`, the correction's own rate
  averaged while it acts), within +- `drift_rate_max_mm_s`. On a ramp the first-order correction lags by
  the ramp's rate x drift_time_constant_s; a feature of duration T adds rate x T to that lag without the
  estimate, and nothing with an estimate equal to the rate. With `drift_rate_contact_fraction` the rate is
  carried only while the tool is in contact (the measured force above that fraction of the nominal): over a
  pit and in the air between passes the wheel removes nothing, so nothing drifts and the offset stands still.
  With `drift_backoff_max_mm_s` the correction backs the path off at most that fast: the process's drift lowers
  the force (wear, dulling), so a faster rise is a feature's flank or the touch-off's transient.
- a late search (`late_search_mm`): a search that has gone past the model's face line by this much without
  feeling the part is in a part further away than the model says; it goes on at `late_search_speed_mm_s`, so
  that it still meets the face before what comes after the lead-in, and a touch made that late ends the
  touch-off window `late_window_mm` of s after the contact (never later than lead_in_mm[1]): with the tool
  ahead along s (a link-length error) the fixed window would otherwise reach onto the part's first feature.
"""

from __future__ import annotations

import math

from hil_core.contact import ContactParams
from hil_core.scenario import Timeline


class ForceTare:
    """The F/T reading less the bias measured in each pass's approach (identity while disabled)."""

    def __init__(self, timeline: Timeline, *, enabled: bool, start_s: float, window_s: float, clearance_mm: float):
        self.timeline = timeline
        self.enabled = enabled
        self.start_s, self.window_s, self.clearance_mm = start_s, window_s, clearance_mm
        self.bias_N = (0.0, 0.0)
        self.history: list[dict] = []  # one entry per tare: pass, time, bias, samples, spread
        self._pass = -1
        self._sum = [0.0, 0.0, 0.0, 0.0]  # sum x, sum y, sum x^2, sum y^2
        self._n = 0
        self._open = False

    def _close(self, k: int, t: float) -> None:
        self._open = False
        n = self._n
        if n == 0:
            return
        sx, sy, sxx, syy = self._sum
        bx, by = sx / n, sy / n
        spread = max(sxx / n - bx * bx + syy / n - by * by, 0.0) ** 0.5
        self.bias_N = (bx, by)
        self.history.append({"pass": k, "t_s": round(t, 6), "bias_N": [round(bx, 6), round(by, 6)], "samples": n,
                             "spread_N": round(spread, 6)})

    def apply(self, t: float, fx: float, fy: float) -> tuple[float, float]:
        if not self.enabled:
            return fx, fy
        k, tp = self.timeline.phase(t)
        if tp < 0.0:  # a touch-off before the first pass (controller.touch_off tares for itself)
            return fx - self.bias_N[0], fy - self.bias_N[1]
        if k != self._pass:  # a new pass: a new approach, a new tare
            if self._open:
                self._close(self._pass, t)
            self._pass = k
            self._sum = [0.0, 0.0, 0.0, 0.0]
            self._n = 0
            self._open = True
        if self._open:
            in_air = self.timeline.scan_mm(t) < -self.clearance_mm
            if tp >= self.start_s + self.window_s or not in_air:
                self._close(k, t)
            elif tp >= self.start_s:
                self._sum[0] += fx
                self._sum[1] += fy
                self._sum[2] += fx * fx
                self._sum[3] += fy * fy
                self._n += 1
        return fx - self.bias_N[0], fy - self.bias_N[1]


class NominalForceRegistration:
    """The path offset along the normal (m, > 0 into the part) that holds a regulated nominal force."""

    def __init__(self, timeline: Timeline, model: ContactParams, *, nominal_force_N: float, lead_in_mm,
                 standoff_mm: float, search_speed_mm_s: float, touch_rate_hz: float, drift_time_constant_s: float,
                 drift_band_N: float, max_offset_mm: float, contact_window_mm: float | None = None,
                 measured_stiffness: bool = False, drift_rate_mm_s: float | None = None,
                 drift_rate_time_constant_s: float | None = None, drift_rate_max_mm_s: float = 0.05,
                 late_search_mm: float | None = None, late_search_speed_mm_s: float = 15.0,
                 late_window_mm: float = 1.0, drift_rate_contact_fraction: float | None = None,
                 drift_backoff_max_mm_s: float | None = None):
        self.timeline = timeline
        self.model = model
        self.F_nom = nominal_force_N
        self.depth_nom_m = model.depth_for_force(nominal_force_N) * 1e-3
        self.lead_in_mm = lead_in_mm
        self.standoff_m = standoff_mm * 1e-3
        self.v_max = search_speed_mm_s * 1e-3
        self.touch_rate = touch_rate_hz
        self.tau_drift = drift_time_constant_s
        self.band_N = drift_band_N
        self.max_offset = max_offset_mm * 1e-3
        # the drift's rate carried across a feature (m/s along n): on when either key is set
        self.drift_rate_on = drift_rate_mm_s is not None or drift_rate_time_constant_s is not None
        self.drift_rate_max = drift_rate_max_mm_s * 1e-3
        self.drift_rate_tau = drift_rate_time_constant_s
        self.drift_rate_mps = min(max((drift_rate_mm_s or 0.0) * 1e-3, -self.drift_rate_max), self.drift_rate_max)
        # the rate carried only while the measured force is above this (N); None: whatever the force
        self.drift_rate_contact_N = (None if drift_rate_contact_fraction is None
                                     else drift_rate_contact_fraction * nominal_force_N)
        # the drift correction's rate away from the part bounded (m/s, > 0; None: unbounded): drift lowers the force
        self.drift_backoff_max = None if drift_backoff_max_mm_s is None else drift_backoff_max_mm_s * 1e-3
        self.contact_window_mm = contact_window_mm
        self.late_search_m = None if late_search_mm is None else late_search_mm * 1e-3
        self.v_late = late_search_speed_mm_s * 1e-3
        self.late_window_mm = late_window_mm
        self.searching_late = False  # the search has passed late_search_mm without a touch
        self.late_touch = False  # the part was first felt by a late search
        self.touch_scan_mm: float | None = None  # s (the model's) where the touch-off first felt the part
        self.edge_rise_s = 0.02
        self.edge_found = False
        self.offset_m = 0.0
        self.rate_mps = 0.0
        self.registered = False
        self.touch_s: float | None = None  # when the touch-off first felt the part
        self.registered_offset_m: float | None = None
        self.touch_N = 0.05 * nominal_force_N  # the search has felt the part
        self.settle_band_N = 0.02 * nominal_force_N
        self.settle_s = 0.03
        self.lag_reset = 0.5
        self._settled_s = 0.0
        self._pending_m = 0.0  # what is left of the touch-off's last correction, m
        self._Fn_avg = 0.0
        # the stiffness the touch-off sees (measured_stiffness): the 20 ms mean force against the 20 ms mean of the
        # tool's normal position (the motor-side encoders' tool, so the arm's own compliance is in it), from where
        # the mean force first passes stiffness_from x the nominal to the end of the touch-off
        self.measured_stiffness = measured_stiffness
        self.stiffness_from = 0.6
        self._z_avg: float | None = None  # m, the tool's normal position (offset less lag), the same 20 ms mean
        self._stiffness_anchor: tuple[float, float] | None = None  # (mean tool position m, mean force N)
        self.stiffness_N_per_m: float | None = None

    @property
    def mean_force_N(self) -> float:
        """The 20 ms mean of the measured normal force since the touch-off first felt the part (0 before)."""
        return self._Fn_avg

    def _depth_error_m(self, Fn: float) -> float:
        return self.depth_nom_m - self.model.depth_for_force(Fn) * 1e-3

    def update(self, t: float, dt: float, Fn: float, path_in_charge: bool, tool_lag_m: float) -> tuple[float, float]:
        """(offset m, its rate m/s) for this cycle, from the measured (tared) normal force and how far the tool
        stands back from the offset path (m, along n)."""
        k, _ = self.timeline.phase(t)
        s = self.timeline.scan_mm(t)
        lo, hi = self.lead_in_mm
        if self.contact_window_mm is not None:
            # the window follows the part as the first contact finds it along s: before it the search goes on.
            # Only an edge strike says where the part is (the force passes half the nominal within edge_rise_s of
            # the first touch: the part's edge slid into a tool already past the face); a touch on the face
            # (the force rising at the search's pace) says nothing about s, and the fixed window stays
            if self.touch_s is None:
                hi = math.inf
            elif self.edge_found:
                hi = self.touch_scan_mm + self.contact_window_mm
            elif t - self.touch_s <= self.edge_rise_s and Fn > 0.5 * self.F_nom:
                self.edge_found = True
                hi = self.touch_scan_mm + self.contact_window_mm
        if self.late_touch and not self.edge_found:
            # a touch on the face, late: the part is further than the model says, so the kinematics may put it
            # ahead along s as well; the window ends a short way after the contact, before the fixed one would
            hi = min(hi, self.touch_scan_mm + self.late_window_mm)
        if not self.registered and (k > 0 or s > hi):
            self.registered = True
            if self.touch_s is not None and path_in_charge:
                # the lead-in ended before the touch-off settled (a lag that stays: friction, a drive's
                # torque error): the rest of the depth error, as the force says it, in one move
                self._pending_m = self._depth_error_m(self._Fn_avg)
                stiffness = self._measured_stiffness()
                if stiffness is not None:
                    # through the stiffness measured: the path where the tool, once back on it, cuts at the
                    # nominal (the mean force and the mean tool position are a point of the same line)
                    self._pending_m = self._z_avg + (self.F_nom - self._Fn_avg) / stiffness - self.offset_m
            self.registered_offset_m = self.offset_m + self._pending_m
        if self.touch_s is not None:
            a = min(dt / 0.02, 1.0)
            self._Fn_avg += (Fn - self._Fn_avg) * a  # 20 ms mean: noise, vibration
            if self.measured_stiffness and not self.registered:
                z_tool = self.offset_m - tool_lag_m
                self._z_avg = z_tool if self._z_avg is None else self._z_avg + (z_tool - self._z_avg) * a
                if self._stiffness_anchor is None and self._Fn_avg > self.stiffness_from * self.F_nom:
                    self._stiffness_anchor = (self._z_avg, self._Fn_avg)
        if self.registered:
            rate = 0.0
            if self._pending_m != 0.0:
                step = min(max(self._pending_m, -self.v_max * dt), self.v_max * dt)
                self._pending_m -= step
                rate = step / dt
            elif path_in_charge and abs(Fn - self.F_nom) < self.band_N:
                rate = self._depth_error_m(Fn) / self.tau_drift
                if self.drift_backoff_max is not None:
                    rate = max(rate, -self.drift_backoff_max)
                if self.drift_rate_tau is not None:  # on a ramp the correction's rate is the ramp's
                    est = self.drift_rate_mps + (rate - self.drift_rate_mps) * min(dt / self.drift_rate_tau, 1.0)
                    self.drift_rate_mps = min(max(est, -self.drift_rate_max), self.drift_rate_max)
            elif self.drift_rate_on and (self.drift_rate_contact_N is None or Fn > self.drift_rate_contact_N):
                rate = self.drift_rate_mps  # the correction waits; the drift goes on (in contact)
        elif s >= lo:  # touch-off on the flat lead-in
            if self.touch_s is None and Fn > self.touch_N:
                self.touch_s = t
                self.touch_scan_mm = s
                self.late_touch = self.searching_late
                # the tool lags the moving search: restart from where it is, or it overshoots into the part
                self.offset_m -= self.lag_reset * tool_lag_m
            if self.touch_s is None:
                rate = self.v_max  # the search: towards the part until it is felt
                if self.late_search_m is not None and self.offset_m > self.late_search_m:
                    self.searching_late = True
                if self.searching_late:
                    rate = self.v_late
            else:
                # the depth the tool will reach once it has caught up with the path: the force's depth plus
                # how far it still lags (without it, the slow approach in contact makes the loop overshoot)
                rate = self.touch_rate * (self._depth_error_m(Fn) - tool_lag_m)
                if rate > 0.0 and not path_in_charge:
                    rate = 0.0  # the cap is in charge: never push further in
                # done once the force has stayed near the nominal for a while
                self._settled_s = self._settled_s + dt if abs(Fn - self.F_nom) < self.settle_band_N else 0.0
                if self._settled_s >= self.settle_s:
                    self.registered = True
                    self.registered_offset_m = self.offset_m
        else:  # the approach: stand back
            rate = (-self.standoff_m - self.offset_m) / dt
        v_max = self.v_late if self.searching_late and self.touch_s is None else self.v_max
        rate = min(max(rate, -v_max), v_max)
        off = min(max(self.offset_m + rate * dt, -self.max_offset), self.max_offset)
        self.rate_mps = (off - self.offset_m) / dt
        self.offset_m = off
        return self.offset_m, self.rate_mps

    def _measured_stiffness(self) -> float | None:
        """N/m along n, the mean force's rise over the mean tool's advance since the anchor; None: not measured
        (off, the anchor not reached, or too little advance or rise to say)."""
        if not self.measured_stiffness or self._stiffness_anchor is None:
            return None
        z0, F0 = self._stiffness_anchor
        dz, dF = self._z_avg - z0, self._Fn_avg - F0
        if dz < 5e-6 or dF < 0.05 * self.F_nom:
            return None
        self.stiffness_N_per_m = dF / dz
        return self.stiffness_N_per_m

    def summary(self) -> dict:
        reg = self.registered_offset_m
        return {
            "nominal_force_N": self.F_nom,
            "touch_s": None if self.touch_s is None else round(self.touch_s, 6),
            "registered_offset_mm": None if reg is None else round(reg * 1e3, 6),
            "final_offset_mm": round(self.offset_m * 1e3, 6),
            **({} if self.contact_window_mm is None else
               {"touch_scan_mm": None if self.touch_scan_mm is None else round(self.touch_scan_mm, 6),
                "edge_found": self.edge_found}),
            **({} if self.late_search_m is None else {"late_touch": self.late_touch}),
            **({} if not self.drift_rate_on else {"drift_rate_mm_s": round(self.drift_rate_mps * 1e3, 6)}),
            **({} if not self.measured_stiffness else
               {"stiffness_N_per_um": None if self.stiffness_N_per_m is None else
                round(self.stiffness_N_per_m * 1e-6, 6)}),
        }
