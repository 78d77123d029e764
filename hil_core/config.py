"""Scenario configuration: one YAML file describes the arm, the workpiece, the grinding process, the
control law, the plant emulator, safety limits, transports, timing budgets and telemetry.

The schema: pydantic models (extra keys forbidden, every key has a default, a unit and a range) and the
cross-key checks they cannot express. Reading a file, `--set` overrides and turning a validation error
into a ConfigError naming the key (one line, exit status 2): hil_core/config_load.py.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from hil_core.arm import ArmParams, SurfaceFrame, inverse_kinematics
from hil_core.features import FEATURES
from hil_core.laws import LAWS, LawName
from hil_core.plant_elements import ELEMENTS
from hil_core.rt import RtConfig
from hil_core.telemetry import TelemetryConfig
from hil_core.timing import TimingConfig
from hil_core.transports import TRANSPORTS
from protocol.faults import FaultConfig
from protocol.registry import SectionWithVariants
from protocol.security import SecurityConfig
from protocol.transport import InboundFilterConfig


class ConfigError(Exception):
    """Invalid configuration: `key` is the dotted path of the offending key."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


Pair = tuple[float, float]


def _direction_norm(v: Pair, key: str) -> float:
    """|v| of a key that gives a direction (unit vectors are made from it): a zero vector is no direction."""
    n = math.hypot(*v)
    if n < 1e-9:
        raise ValueError(f"{key} must be a non-zero vector")
    return n


class ArmConfig(_Strict):
    link_lengths_m: tuple[Annotated[float, Field(gt=0.01, le=5.0)], Annotated[float, Field(gt=0.01, le=5.0)]] = (
        0.4, 0.4)
    link_masses_kg: tuple[Annotated[float, Field(gt=0.0, le=500.0)], Annotated[float, Field(gt=0.0, le=500.0)]] = (
        2.0, 2.0)
    com_fractions: tuple[Annotated[float, Field(ge=0.0, le=1.0)], Annotated[float, Field(ge=0.0, le=1.0)]] = (
        0.5, 0.5)
    # null: uniform rods, m l^2 / 12 about the centre of mass
    link_inertias_kgm2: tuple[Annotated[float, Field(ge=0.0)], Annotated[float, Field(ge=0.0)]] | None = None
    gravity_mps2: float = Field(9.81, ge=0.0, le=50.0)
    # unit vector in the arm's plane; (0, -1) = gravity acts in the plane, along -y. magnitude 0 = horizontal arm
    gravity_direction: Pair = (0.0, -1.0)
    joint_damping_Nms: tuple[Annotated[float, Field(ge=0.0, le=100.0)], Annotated[float, Field(ge=0.0, le=100.0)]] = (
        0.0, 0.0)
    tau_max_Nm: float = Field(200.0, gt=0.0, le=10000.0)  # actuator saturation, each joint

    @model_validator(mode="after")
    def _unit_gravity(self):
        _direction_norm(self.gravity_direction, "gravity_direction")
        return self

    def params(self) -> ArmParams:
        gn = _direction_norm(self.gravity_direction, "gravity_direction")
        g = (self.gravity_mps2 * self.gravity_direction[0] / gn, self.gravity_mps2 * self.gravity_direction[1] / gn)
        return ArmParams.uniform_rods(
            self.link_lengths_m, self.link_masses_kg, self.com_fractions, self.link_inertias_kgm2, g,
            self.joint_damping_Nms,
        )


class SurfaceConfig(_Strict):
    point_m: Pair = (0.6, 0.0)  # a point of the nominal (flat) surface line
    normal: Pair = (1.0, 0.0)  # direction into the material; the tool scans along normal rotated +90 deg

    @model_validator(mode="after")
    def _unit_normal(self):
        _direction_norm(self.normal, "normal")
        return self

    def frame(self) -> SurfaceFrame:
        n = _direction_norm(self.normal, "normal")
        return SurfaceFrame(self.normal[0] / n, self.normal[1] / n)


# each item's `kind` picks its section from the registry (hil_core/features.py)
Feature = FEATURES.union()


class WorkpieceConfig(_Strict):
    surface: SurfaceConfig = SurfaceConfig()
    length_mm: float = Field(30.0, gt=0.0, le=5000.0)  # length of the part along the scan (s = 0 .. length)
    lead_mm: float = Field(3.0, ge=0.0, le=1000.0)  # air before and after the part: each pass starts and ends off it
    chamfer_mm: float = Field(1.0, ge=0.0, le=100.0)  # 45-degree chamfer on the part's leading and trailing edges
    resolution_um: float = Field(2.0, ge=0.1, le=100.0)  # profile sample spacing
    # "workpiece": the part moves past a fixed tool (the paper); "tool": the tool follows a path along a fixed part
    feed: Literal["workpiece", "tool"] = "workpiece"
    feed_speed_mps: float = Field(0.02, gt=0.0, le=1.0)  # v_w
    features: list[Feature] = []


class GrindingConfig(_Strict):
    """Younis-Sadek-El-Wardani force model (paper eqs. 3-7), units as in the model: mm, N, s."""

    width_mm: float = Field(10.0, gt=0.0, le=1000.0)  # w
    wheel_diameter_mm: float = Field(100.0, gt=0.0, le=2000.0)  # ds
    wheel_speed_mps: float = Field(30.0, gt=0.0, le=200.0)  # vg
    loaded_area_pct: float = Field(10.0, ge=0.0, le=100.0)  # La
    k1_N_per_mm2: float = Field(29000.0, ge=0.0, le=1e7)
    KL_N_per_mm2_pct: float = Field(0.060, ge=0.0, le=100.0)
    alpha_f_N_per_mm2: float = Field(540.0, ge=0.0, le=1e6)
    mu: float = Field(0.45, ge=0.0, le=5.0)
    lambda_: float = Field(0.30, ge=0.0, le=5.0, alias="lambda")
    # +1: the tool drags the part along the scan direction t (friction-like); -1: opposite
    tangential_sign: Literal[1, -1] = 1


class DesiredConfig(_Strict):
    x_m: float = Field(0.600145, ge=-10.0, le=10.0)  # eq. 17
    y_m: float = Field(0.1, ge=-10.0, le=10.0)
    elbow: Literal[1, -1] = 1  # sign of q2 (+1 gives the paper's effective normal mass of ~0.94 kg)


class ContactModelConfig(_Strict):
    """The contact model the controller believes in: any `grinding` key set here overrides the plant's
    (empty = the plant's own model). Only the `force_limit` law and `grind analyze` use it."""

    width_mm: float | None = Field(None, gt=0.0, le=1000.0, description="mm, w; null = grinding.width_mm")
    wheel_diameter_mm: float | None = Field(None, gt=0.0, le=2000.0, description="mm, ds; null = the plant's")
    wheel_speed_mps: float | None = Field(None, gt=0.0, le=200.0, description="m/s, vg; null = the plant's")
    loaded_area_pct: float | None = Field(None, ge=0.0, le=100.0, description="%, La; null = the plant's")
    k1_N_per_mm2: float | None = Field(None, ge=0.0, le=1e7, description="N/mm^2; null = the plant's")
    KL_N_per_mm2_pct: float | None = Field(None, ge=0.0, le=100.0, description="N/(mm^2 %); null = the plant's")
    alpha_f_N_per_mm2: float | None = Field(None, ge=0.0, le=1e6, description="N/mm^2; null = the plant's")
    mu: float | None = Field(None, ge=0.0, le=5.0, description="-; null = the plant's")
    lambda_: float | None = Field(None, ge=0.0, le=5.0, alias="lambda", description="-; null = the plant's")
    tangential_sign: Literal[1, -1] | None = Field(None, description="+1 / -1; null = the plant's")

    def applied_to(self, g: GrindingConfig) -> GrindingConfig:
        upd = {k: v for k, v in self.__dict__.items() if v is not None}
        return g.model_copy(update=upd)


class TareConfig(_Strict):
    """`control.tare`: zero the F/T reading off contact during each pass's approach (the bias a sensor
    restart or temperature leaves), as every F/T driver's bias-removal call does."""

    enabled: bool = Field(False, description="average the reading in the air before the part and subtract it")
    start_s: float = Field(0.02, ge=0.0, le=10.0, description="s into each pass before the window opens "
                           "(the arm settles)")
    window_s: float = Field(0.05, gt=0.0, le=10.0, description="s, the readings averaged into the bias")
    clearance_mm: float = Field(0.5, ge=0.0, le=100.0, description="mm, the window closes at the latest when "
                                "the part's leading edge is this far from the tool (calibration errors)")


class RegistrationConfig(_Strict):
    """`control.registration`: how a regulated nominal force (`control.nominal_force_N`) is held. A
    touch-off registers the part on its flat lead-in (the path starts standoff_mm back, searches towards
    the part and is offset until the nominal force is reached there: done once the force has stayed within
    2 % of it for 30 ms, or at the end of the lead-in); afterwards a slow correction of drift
    acts only while the path is in charge and the force is near the nominal (never on a lump or a pit)."""

    lead_in_mm: tuple[Annotated[float, Field(ge=-1e4, le=1e4)], Annotated[float, Field(ge=-1e4, le=1e4)]] = Field(
        (1.5, 8.0), description="mm, the flat stretch of the part (s from its leading edge) where the first "
        "pass touches off; keep it clear of chamfers and features")
    standoff_mm: float = Field(0.5, ge=0.0, le=20.0, description="mm, the path stands this far back until the "
                               "touch-off (a few tenths: the calibration error it must cover)")
    search_speed_mm_s: float = Field(5.0, gt=0.0, le=100.0, description="mm/s, speed of the search towards the "
                                     "part (and fastest motion of the offset)")
    touch_rate_hz: float = Field(30.0, gt=0.0, le=1000.0, description="1/s, the touch-off's rate: offset "
                                 "velocity per m of depth error (through the controller's contact model)")
    drift_time_constant_s: float = Field(0.3, gt=0.0, le=1e4, description="s, time constant of the drift "
                                         "correction after the touch-off")
    drift_band_N: float = Field(6.0, ge=0.0, le=1e4, description="N, the drift correction acts only while "
                                "|Fn - nominal_force_N| is below this (a lump or a pit is no drift)")
    max_offset_mm: float = Field(2.0, gt=0.0, le=50.0, description="mm, the registered offset stays within "
                                 "+- this")
    drift_rate_mm_s: float | None = Field(None, ge=-1.0, le=1.0, description="mm/s along n (> 0: into the part), "
                                          "null = off; the drift's rate as identified (the wheel's wear and the "
                                          "grinding coefficients' drift, from earlier parts): while the drift "
                                          "correction waits (a feature, the force outside drift_band_N, the cap in "
                                          "charge) the offset goes on at the estimated rate instead of standing "
                                          "still. The estimate starts here (0: learnt from nothing)")
    drift_rate_time_constant_s: float | None = Field(None, gt=0.0, le=1e4, description="s, null = the estimate "
                                                     "stays drift_rate_mm_s; else it follows the drift "
                                                     "correction's own rate, averaged over this time while the "
                                                     "correction acts (from drift_rate_mm_s, 0 when that is null)")
    drift_rate_max_mm_s: float = Field(0.05, ge=0.0, le=1.0, description="mm/s, the estimated rate stays within "
                                       "+- this (a transient the estimate took for drift moves the path at most "
                                       "this fast over a feature)")
    drift_rate_contact_fraction: float | None = Field(None, gt=0.0, le=1.0, description="fraction of "
                                                      "nominal_force_N, null = the drift rate is carried "
                                                      "whatever the force; else only while the measured force "
                                                      "is above this fraction of the nominal (the tool in "
                                                      "contact: not over a pit, not in the air)")
    contact_window_mm: float | None = Field(None, gt=0.0, le=1e4, description="mm of s, null = the touch-off "
                                            "ends at lead_in_mm[1]; else the search goes on past it until the "
                                            "part is felt and the touch-off ends this far along s after the first "
                                            "contact (the part found where it really is along the surface)")
    late_search_mm: float | None = Field(None, ge=0.0, le=20.0, description="mm along n past the model's face line, "
                                         "null = off; a search that gets this far without feeling the part goes on "
                                         "at late_search_speed_mm_s, and a touch on the face made that late ends "
                                         "the touch-off window late_window_mm after the contact (at most at "
                                         "lead_in_mm[1]): the part further than the model says, the tool may be "
                                         "ahead along s as well (a link-length error), and the fixed window "
                                         "would reach onto the first feature")
    late_search_speed_mm_s: float = Field(15.0, gt=0.0, le=100.0, description="mm/s, the search's speed once "
                                          "late (late_search_mm)")
    late_window_mm: float = Field(1.0, gt=0.0, le=1e4, description="mm of s, the touch-off window after a "
                                  "late touch (late_search_mm)")
    handover_integral_fraction: float | None = Field(None, ge=0.0, le=1.0, description="-, null = off; at the "
                                                     "end of the touch-off the position integral's push into the "
                                                     "part (along n) is scaled by this (its pull back is kept): "
                                                     "what it wound in against friction on the slow approach "
                                                     "no longer holds the tool past its path")
    light_contact_integral_hold_N: tuple[Annotated[float, Field(ge=0.0, le=1e4)],
                                         Annotated[float, Field(ge=0.0, le=1e4)]] | None = Field(
        None, description="N, (from, to), null = off; with control.position_integral_rad_s: once the part is "
        "registered, while the measured normal force is within this range (in contact, under the nominal's "
        "band: a trough) the position integral along n only pushes in, never unwinds (what it let go there it "
        "would wind in again against friction on the next rise)")
    feature_integral_hold_N: float | None = Field(
        None, ge=0.0, le=1e4, description="N over the nominal, null = off; with control.position_integral_rad_s: "
        "once the part is registered, while the measured normal force's 20 ms mean is more than this over the "
        "nominal and the path is in charge (a feature: a lump) the position integral along n only pushes in, never "
        "unwinds, for at most feature_integral_hold_max_s at a time")
    feature_integral_hold_max_s: float = Field(0.6, gt=0.0, le=100.0, description="s, with "
                                               "feature_integral_hold_N: the longest hold; the next waits for the "
                                               "force to come back under the bound")
    touch_integral_push_N: float | None = Field(None, gt=0.0, le=1e4, description="N, null = off; with "
                                                "control.position_integral_rad_s: until the touch-off has registered "
                                                "the part the position integral's push into the part (along n) is at "
                                                "most this (its pull back as the rest): what the slow approach winds "
                                                "in against friction then holds the tool past its path after it")
    air_integral_hold: bool = Field(False, description="with control.position_integral_rad_s: until the "
                                    "touch-off first feels the part the position integral along n is held (only "
                                    "in contact is it wound in); false: it is wound in the air as well, against "
                                    "the joints' friction while the tool lags the search")
    handover_integral_bleed_per_s: float | None = Field(None, gt=0.0, le=1000.0, description="1/s (N/s per N), "
                                                        "null = off; with control.position_integral_rad_s: for "
                                                        "handover_integral_bleed_s after the touch-off's end, while "
                                                        "the path is in charge and the 20 ms mean force is over the "
                                                        "nominal by an amount within handover_integral_bleed_band_N, "
                                                        "the position integral's push into the part (along n) is let "
                                                        "go at this x that excess, never past zero: what the slow "
                                                        "approach wound in against friction, once the force says the "
                                                        "tool is deep enough")
    handover_integral_bleed_s: float = Field(0.12, gt=0.0, le=10.0, description="s after the touch-off's end that "
                                             "handover_integral_bleed_per_s acts (the flat between the lead-in's end "
                                             "and the part's first feature)")
    handover_integral_bleed_band_N: tuple[Annotated[float, Field(ge=0.0, le=1e4)],
                                          Annotated[float, Field(ge=0.0, le=1e4)]] = Field(
        (1.0, 6.0), description="N over the nominal, (from, to): handover_integral_bleed_per_s acts on the mean "
        "force's excess over nominal_force_N + from while it is below to (above it: a feature, not the touch-off's "
        "overshoot)")
    handover_integral_bleed_restore_s: float | None = Field(
        None, gt=0.0, le=10.0, description="s, null = off; with handover_integral_bleed_per_s: what the bleed let go "
        "is kept aside and given back to the integral's push at once when, within this long after the touch-off's "
        "end, the 20 ms mean force rises over the nominal by more than handover_integral_bleed_band_N[1] (a feature's "
        "flank meets the push the touch-off carried into it without the bleed; the flat before it keeps its "
        "nominal). Dropped after this long (by then the integral would have let it go on its own), when the force "
        "falls as far under the nominal (a pit, contact lost) and at the retract")
    drift_backoff_max_mm_s: float | None = Field(None, gt=0.0, le=100.0, description="mm/s, null = off; the drift "
                                                 "correction backs the path off the part at most this fast (into "
                                                 "it as before): the process's drift (the wheel's wear, the "
                                                 "coefficients dulling) lowers the force, so a force rising over the "
                                                 "nominal faster than the drift is a feature's flank or the "
                                                 "touch-off's transient, not drift")
    measured_stiffness: bool = Field(False, description="the last correction of a touch-off cut short at the end "
                                     "of the lead-in from the stiffness the touch-off measured (the force's rise "
                                     "over the tool's advance along n from 60 % of the nominal on, the arm's "
                                     "compliance included), counting the tool's return to its path; false: from "
                                     "the controller's contact model, the tool where it stands")

    @field_validator("light_contact_integral_hold_N", "handover_integral_bleed_band_N")
    @classmethod
    def _light_contact_range(cls, r):
        if r is not None and not r[0] < r[1]:
            raise ValueError("must be (from, to) with from < to")
        return r


class TouchOffConfig(_Strict):
    """`control.touch_off`: a touch-off (search) move before the first pass, as a cell does it. The part stands
    still at each of `scan_mm` in turn (the model's s, mm from its leading edge); the tool, `standoff_mm` back from
    the model's path along n (further back than any calibration error puts it), approaches along n at
    `speed_mm_s` until the tared force passes `threshold_N`, registers the surface there (the reading's age and
    the contact depth at the threshold taken off) and backs off. The deepest surface found is the part's face (a
    feature stands above it, air below is not found); the pass runs at that surface plus the contact depth of
    the nominal force plus the arm's deflection under it (the gears' stiffness as identified, if set). A
    touch-off that finds nothing within `max_travel_mm` at any point is a fault: the controller stops (safe
    retract). Needs control.nominal_force_N and workpiece.feed: workpiece. The schedule (how long the part stands
    at each point) is fixed in advance, for the worst case, so that the plant and the controller share it."""

    enabled: bool = Field(False, description="touch off before the first pass (off: the touch-off on the move of "
                          "control.registration)")
    scan_mm: list[Annotated[float, Field(ge=-1e4, le=1e4)]] = Field(
        [4.0, 7.0], min_length=1, max_length=8, description="mm, the model's s (from the part's leading edge) "
        "where the part stands for each touch, in order")
    standoff_mm: float = Field(1.25, gt=0.0, le=20.0, description="mm back from the model's path along n where "
                               "each search starts (more than the calibration error along n)")
    speed_mm_s: float = Field(10.0, gt=0.0, le=100.0, description="mm/s, the search's speed along n")
    threshold_N: float = Field(5.0, gt=0.0, le=1e4, description="N, the tared normal force that stops the search "
                               "(the surface is registered there)")
    max_travel_mm: float = Field(2.5, gt=0.0, le=50.0, description="mm, how far each search goes from "
                                 "standoff_mm before that point counts as nothing found")
    retract_speed_mm_s: float = Field(20.0, gt=0.0, le=200.0, description="mm/s, backing off in the air")
    clearance_mm: float = Field(0.3, gt=0.0, le=20.0, description="mm above the registered surface the tool "
                                "waits at for the pass (it approaches the registered offset from there at "
                                "control.registration.search_speed_mm_s)")


class TorqueScaleConfig(_Strict):
    """`control.torque_scale`: the drives' torque scale (delivered / commanded: 1 + the torque constant's error),
    identified and divided out of the force_limit and admittance laws' commands (controller/torque_scale.py):
    an online fit of each joint's quasi-static torque balance against the F/T reading while the contact force
    changes, frozen out of contact, while the joints move fast and where the force does not change enough."""

    enabled: bool = Field(False, description="divide the laws' torques by the estimated scale; off: sent as the "
                          "laws compute them")
    initial_scale: tuple[Annotated[float, Field(ge=0.5, le=2.0)], Annotated[float, Field(ge=0.5, le=2.0)]] = Field(
        (1.0, 1.0), description="-, (joint 1, joint 2) the scale the estimate starts from: 1 = nothing known, or "
        "one identified before (commissioning, an earlier part)")
    adapt: bool = Field(True, description="fit the scale online; false: initial_scale is used as it is")
    time_constant_s: float = Field(1.0, gt=0.0, le=1e4, description="s, the fit's memory (exponential window)")
    lowpass_hz: float = Field(5.0, gt=0.0, le=1e3, description="Hz, both sides of the fit low-passed alike "
                              "(two first-order stages): the spindle's ripple and the arm's mode out")
    min_excitation_Nm: float = Field(0.5, gt=0.0, le=1e3, description="Nm, the window's standard deviation of "
                                     "a joint's torque needed before its estimate moves")
    contact_N: float = Field(5.0, ge=0.0, le=1e4, description="N, the fit runs only while the measured normal "
                             "force is above this (its window restarts at each contact)")
    min_speed_radps: float = Field(0.002, ge=0.0, le=100.0, description="rad/s, a joint's fit runs only while it "
                                   "slides one way at least this fast (a sticking joint's friction takes any "
                                   "imbalance up to its breakaway); its window restarts when it turns")
    max_speed_radps: float = Field(0.2, gt=0.0, le=100.0, description="rad/s, frozen while a joint moves "
                                   "faster (the acceleration torques are not in the balance)")
    rate_per_s: float = Field(0.05, gt=0.0, le=100.0, description="1/s, the estimate moves towards the fit at "
                              "most this fast")
    max_error_pct: float = Field(10.0, gt=0.0, le=50.0, description="%, the estimate stays within 1 +- this")
    force_compensation_fraction: float = Field(1.0, ge=0.5, le=1.0, description="-, J^T F (eq. 10) sent as this "
                                               "fraction of the measured force, the scale divided out: what is left "
                                               "of the contact force acts on the tool as a spring (1 - f) k_c beside "
                                               "the position loop's, so the cap has a fixed point whatever the drives "
                                               "do; 1 = all of it (the paper's)")


class ControlConfig(SectionWithVariants):
    """The controller. Each registered law's own section sits here under its name (control.admittance,
    control.force_limit, a package's control.<law>: hil_core/laws.py)."""

    variant_registry = LAWS

    law: LawName = Field("paper", description="a registered law (`grind laws`): paper (eqs. 8-11 + 16) / "
                         "admittance (PI force loop on the reference) / force_limit (bounded reference)")
    period_s: float = Field(0.001, ge=1e-5, le=0.1)
    kp: float = Field(1.0e4, ge=0.0, le=1e8)  # eq. 18, 1/s^2 (times identity)
    kv: float = Field(100.0, ge=0.0, le=1e5)  # eq. 18, 1/s
    kn: float = Field(10.0, ge=0.0, le=1e4)  # eq. 16, value of kn when the branch is active
    F_nmax_N: float = Field(150.0, gt=0.0, le=1e5)
    F_nd_N: float | None = Field(None, gt=0.0, le=1e5)  # null: F_nmax_N
    hysteresis_N: float = Field(0.0, ge=0.0, le=1e4)  # kn turns off below F_nmax - hysteresis (0 = paper)
    tau_hat_rate_limit_Nm_per_s: float | None = Field(None, gt=0.0, le=1e7)  # null: no limit (paper)
    kernel: Literal["python", "compiled"] = Field("compiled", description="python | compiled: the paper law's "
                                                  "arithmetic per cycle (controller/law_kernel.py) as the "
                                                  "pure-Python reference or compiled (numba; python where "
                                                  "numba is missing)")
    desired: DesiredConfig = DesiredConfig()
    nominal_arm: ArmConfig | None = None  # the controller's model; null: same as the plant's arm (no mismatch)
    contact_model: ContactModelConfig = ContactModelConfig()
    position_integral_rad_s: float = Field(0.0, ge=0.0, le=100.0, description="rad/s, integral action of the "
                                           "position loop (ki = kp x this) of the force_limit and admittance laws, "
                                           "against joint friction; 0 = none (the paper's law never has it)")
    position_integral_limit_N: float = Field(30.0, gt=0.0, le=1e4, description="N, anti-windup: the integral's "
                                             "push at the tool stays within this")
    friction_compensation_Nm: tuple[Annotated[float, Field(ge=0.0, le=1e3)],
                                    Annotated[float, Field(ge=0.0, le=1e3)]] = Field(
        (0.0, 0.0), description="Nm, (joint 1, joint 2) the controller's model of the joints' Coulomb friction, "
        "added by the force_limit and admittance laws in the direction each joint moves or is pushed; 0 = none")
    tare: TareConfig = TareConfig()
    torque_scale: TorqueScaleConfig = TorqueScaleConfig()
    nominal_force_N: float | None = Field(None, gt=0.0, le=1e5, description="N, a regulated nominal force "
                                          "(touch-off + drift correction, see registration); null = the "
                                          "paper's, defined by the path's interference with the part")
    registration: RegistrationConfig = RegistrationConfig()
    touch_off: TouchOffConfig = TouchOffConfig()
    # the live controller, before the next state is due: the cycle's decode, law and encode run once on scratch
    # data (a law of its own, the last state's frame, the last command), so the cycle after the wake-up does not
    # meet that code cold (controller.cycle.ControllerCycle.warm_cycle). Off by default: the receive's block
    # between the warm-up and the state cools it again here (bench/bench_cold_calls.py)
    warm_cycle: bool = Field(False, description="live controller: before the next state is due, run the cycle's "
                             "decode, law and encode once on scratch data (a law of its own; nothing sent, no state "
                             "changed); off: no measurable gain in lost cycles on the 2-vCPU VM (docs/plant.md)")
    warm_lead_us: float = Field(250.0, ge=10.0, le=100000.0, description="us, how long before the next state is due "
                                "(the last state's send time + a period) the controller's warm-up runs; at most half "
                                "a period")


class PlantConfig(SectionWithVariants):
    """The plant emulator. Each registered plant element's own section sits here under its name
    (plant.sensor, plant.drive, plant.joints, plant.calibration, plant.process: hil_core/plant_elements.py);
    every one's defaults leave it off (the ideal plant)."""

    variant_registry = ELEMENTS

    physics_rate_hz: float = Field(20000.0, ge=100.0, le=1e6)
    command_delay_cycles: int = Field(1, ge=0, le=20)  # offline sim: ZOH command applied this many periods late
    # a preset of the plant's elements (configs/plants/NAME.yaml, or a path to such a file relative to the
    # config): its values are the defaults under the keys this section sets itself (--plant NAME)
    preset: str | None = Field(None, description="ideal | industrial | a path; null: none (every element off)")
    # the physics step: compiled (numba, the default; falls back to python with a note when numba is missing)
    # or the pure-Python reference of the same equations
    kernel: Literal["python", "compiled"] = Field("compiled", description="python | compiled")
    watchdog_s: float = Field(0.020, gt=0.0, le=10.0)  # no valid command for this long: plant safe reaction
    # service mode (the systemd unit sets it): wait for a controller indefinitely, and after each session
    # (run to the end, tripped, or the controller gone) hold safe, write that session's outputs and wait for
    # the next controller instead of exiting; false: one run, then exit (`grind plant`, `grind up`)
    serve: bool = False
    # a measurement aid: the live cycle's parts timed (plant_emulator/cycle_parts.py), their percentiles in
    # plant_metrics.json timing.cycle_parts; costs ~1 us a cycle
    cycle_parts: bool = Field(False, description="live plant: time the cycle's parts (plant_metrics.json "
                              "timing.cycle_parts, us); ~1 us a cycle")
    # in the timer's spin before each deadline, the cycle's code run once (the receive, its message kept for the
    # drain; the drive's choice on a scratch drive; the state encoded and sealed but not sent; the kernel's call
    # with nothing to step): after the sleep it is cold
    warm_cycle: bool = Field(True, description="live plant: in the spin before each deadline, run the cycle's "
                             "receive, torque choice, encoding and kernel call once (scratch data; what the "
                             "receive takes is kept for the cycle; nothing sent, no state changed; on CAN, with "
                             "transport faults or before a session key: no encoding)")


class SafetyConfig(_Strict):
    hard_force_limit_N: float | None = Field(None, gt=0.0, le=1e5)  # null: 2 x F_nmax
    retract_mm: float = Field(5.0, ge=0.0, le=200.0)  # safe stop: back off along -n by this much
    retract_time_s: float = Field(0.2, gt=0.0, le=10.0)
    max_state_age_s: float = Field(0.002, gt=0.0, le=1.0)  # never compute on an older state
    runaway_position_error_m: float = Field(0.05, gt=0.0, le=10.0)  # sim: stop as numerically unstable


TransportKind = TRANSPORTS.name_type()  # a registered transport's name


class TransportConfig(SectionWithVariants):
    """How the two live processes talk (the offline simulator ignores this section). Each registered
    transport's own section sits here under its name (transport.zenoh, transport.can: hil_core/transports.py)."""

    variant_registry = TRANSPORTS

    kind: TransportKind = "zenoh"
    # plant: the emulator's drive cycle is the clock (libfranka-like); controller: the daemon's own timer;
    # lockstep: no clock, the plant steps when the command answering its last state is in (docs/lockstep.md)
    clock: Literal["plant", "controller", "lockstep"] = "plant"
    plant_sender_id: int = Field(1, ge=1, le=2**16 - 1)
    controller_sender_id: int = Field(2, ge=1, le=2**16 - 1)
    inbound: InboundFilterConfig = InboundFilterConfig()
    faults: FaultConfig = FaultConfig()  # transport-side fault injection (sending side), off by default
    ready_timeout_s: float = Field(10.0, gt=0.0, le=600.0)  # wait this long for the peer at start
    # clock lockstep: the peer is lost when it sends nothing the run needs for this long (s); the one time
    # limit of that mode (every deadline is off): generous, for a loaded host or a controller in a debugger
    lockstep_timeout_s: float = Field(10.0, gt=0.0, le=86400.0, description="s; clock lockstep: the peer is "
                                      "lost after this long without the message the run waits for")

    @property
    def paced_by_command(self) -> bool:
        """The one decision between the modes: True (clock lockstep) paces the pair by the messages, with
        every deadline off (no timing budget, no state-age limit; the peer is lost after lockstep_timeout_s
        without a message); False paces it by a clock (the plant's or the controller's), deadlines on."""
        return self.clock == "lockstep"


class ScenarioConfig(_Strict):
    name: str = "unnamed"
    passes: int = Field(1, ge=1, le=50)
    # per pass; null: the time to scan workpiece.length_mm at feed_speed_mps
    pass_duration_s: float | None = Field(None, gt=0.0, le=1e5)


class Config(_Strict):
    scenario: ScenarioConfig = ScenarioConfig()
    arm: ArmConfig = ArmConfig()
    workpiece: WorkpieceConfig = WorkpieceConfig()
    grinding: GrindingConfig = GrindingConfig()
    control: ControlConfig = Field(default_factory=ControlConfig)
    plant: PlantConfig = Field(default_factory=PlantConfig)
    safety: SafetyConfig = SafetyConfig()
    transport: TransportConfig = Field(default_factory=TransportConfig)
    security: SecurityConfig = SecurityConfig()  # message authentication (protocol/security.py)
    rt: RtConfig = RtConfig()
    timing: TimingConfig = TimingConfig()
    telemetry: TelemetryConfig = TelemetryConfig()

    # ---- derived values ----
    @property
    def F_nd_N(self) -> float:
        return self.control.F_nd_N if self.control.F_nd_N is not None else self.control.F_nmax_N

    @property
    def hard_force_limit_N(self) -> float:
        s = self.safety.hard_force_limit_N
        return s if s is not None else 2.0 * self.control.F_nmax_N

    @property
    def pass_duration_s(self) -> float:
        if self.scenario.pass_duration_s is not None:
            return self.scenario.pass_duration_s
        w = self.workpiece
        return (w.length_mm + 2.0 * w.lead_mm) * 1e-3 / w.feed_speed_mps

    @property
    def substeps(self) -> int:
        return max(1, round(self.plant.physics_rate_hz * self.control.period_s))

    def contact_model(self) -> GrindingConfig:
        """The grinding model the controller believes in (control.contact_model over the plant's)."""
        return self.control.contact_model.applied_to(self.grinding)

    def nominal_arm(self) -> ArmConfig:
        return self.control.nominal_arm if self.control.nominal_arm is not None else self.arm


def check_semantics(cfg: Config) -> None:
    """Cross-key checks pydantic field constraints cannot express."""
    d = cfg.control.desired
    try:
        inverse_kinematics(cfg.arm.params(), d.x_m, d.y_m, d.elbow)
    except ValueError as e:
        raise ConfigError("control.desired", f"desired position refused: {e}") from None
    if cfg.workpiece.feed == "tool":
        # the path runs along the tangent for the whole pass: its end must be reachable too
        f = cfg.workpiece.surface.frame()
        L = cfg.pass_duration_s * cfg.workpiece.feed_speed_mps  # the whole scan, lead-in and lead-out included
        try:
            inverse_kinematics(cfg.arm.params(), d.x_m + f.tx * L, d.y_m + f.ty * L, d.elbow)
        except ValueError as e:
            raise ConfigError("workpiece.length_mm", f"end of the tool path refused: {e}") from None
    ratio = cfg.plant.physics_rate_hz * cfg.control.period_s
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise ConfigError(
            "plant.physics_rate_hz",
            f"must be an integer multiple of the control rate {1.0 / cfg.control.period_s:g} Hz (got {ratio:g} x)",
        )
    _check_control_semantics(cfg)
    for element in ELEMENTS:  # each plant element's cross-key checks
        if (check := element.hook("check")) is not None:
            check(cfg)
    if 2 * cfg.workpiece.chamfer_mm >= cfg.workpiece.length_mm:
        raise ConfigError("workpiece.chamfer_mm", "two chamfers must fit inside length_mm")
    for i, f in enumerate(cfg.workpiece.features):
        for key, problem in f.check():
            raise ConfigError(f"workpiece.features.{i}.{key}", problem)


def _check_control_semantics(cfg: Config) -> None:
    c, w = cfg.control, cfg.workpiece
    if c.tare.enabled:
        approach_s = (w.lead_mm - c.tare.clearance_mm) * 1e-3 / w.feed_speed_mps
        if c.tare.start_s + c.tare.window_s > approach_s + 1e-9:
            raise ConfigError("control.tare.window_s", f"start_s + window_s must fit in the approach off the part "
                              f"({approach_s:.3g} s: workpiece.lead_mm - clearance_mm at feed_speed_mps)")
    if c.nominal_force_N is None and c.touch_off.enabled:
        raise ConfigError("control.touch_off.enabled", "needs control.nominal_force_N (the touch-off registers the "
                          "offset that holds it)")
    if c.nominal_force_N is None and c.force_limit.gear_stiffness_Nm_per_rad is not None:
        raise ConfigError("control.force_limit.gear_stiffness_Nm_per_rad", "needs control.nominal_force_N (the "
                          "deflection it pulls the path back by is the one at the regulated nominal force)")
    if c.nominal_force_N is None and c.force_limit.release_rate_N_per_s is not None:
        raise ConfigError("control.force_limit.release_rate_N_per_s", "needs control.nominal_force_N (a fall is "
                          "a release only under the regulated nominal force)")
    if c.nominal_force_N is None and c.force_limit.release_cap_rate_N_per_s is not None:
        raise ConfigError("control.force_limit.release_cap_rate_N_per_s", "needs control.nominal_force_N (the fall "
                          "is disarmed back at the regulated nominal force)")
    if c.force_limit.release_cap_integral_scale > 0.0 and c.force_limit.release_cap_rate_N_per_s is None:
        raise ConfigError("control.force_limit.release_cap_integral_scale", "needs control.force_limit."
                          "release_cap_rate_N_per_s (the push is taken out at a detected fall from the cap)")
    if c.force_limit.release_uncompensated_scale > 0.0 and c.force_limit.release_rate_N_per_s is None:
        raise ConfigError("control.force_limit.release_uncompensated_scale", "needs control.force_limit."
                          "release_rate_N_per_s (the push is taken out at a detected fall)")
    if c.force_limit.release_uncompensated_scale > 0.0 and c.position_integral_rad_s <= 0.0:
        raise ConfigError("control.force_limit.release_uncompensated_scale", "needs control.position_integral_rad_s "
                          "> 0 (the push it takes out is the position integral's)")
    if c.force_limit.ripple_periodic and c.force_limit.ripple_margin_gain <= 0.0:
        raise ConfigError("control.force_limit.ripple_periodic", "needs control.force_limit.ripple_margin_gain > 0 "
                          "(it changes how the ripple that margin scales with is measured)")
    if c.force_limit.release_ramp_s is not None and c.force_limit.gear_stiffness_Nm_per_rad is None:
        raise ConfigError("control.force_limit.release_ramp_s", "needs control.force_limit.gear_stiffness_Nm_per_rad "
                          "(it scales the gears' pull-back)")
    if c.registration.touch_integral_push_N is not None and (c.position_integral_rad_s <= 0.0
                                                             or c.nominal_force_N is None):
        raise ConfigError("control.registration.touch_integral_push_N", "needs control.position_integral_rad_s > 0 "
                          "and control.nominal_force_N (it bounds the position integral until the touch-off registers)")
    if c.force_limit.deflection_compensation > 0.0 and c.force_limit.gear_stiffness_Nm_per_rad is None:
        raise ConfigError("control.force_limit.deflection_compensation", "needs control.force_limit."
                          "gear_stiffness_Nm_per_rad (the deflection is the identified gears')")
    if c.nominal_force_N is not None:
        if c.nominal_force_N >= c.F_nmax_N:
            raise ConfigError("control.nominal_force_N", f"must be below control.F_nmax_N = {c.F_nmax_N:g} N")
        fl = c.force_limit
        if fl.gear_stiffness_Nm_per_rad is not None and fl.release_below_N >= c.nominal_force_N:
            raise ConfigError("control.force_limit.release_below_N", f"must be below control.nominal_force_N = "
                              f"{c.nominal_force_N:g} N")
        r = c.registration
        if r.drift_rate_mm_s is not None and abs(r.drift_rate_mm_s) > r.drift_rate_max_mm_s:
            raise ConfigError("control.registration.drift_rate_mm_s", f"must be within +- drift_rate_max_mm_s = "
                              f"{r.drift_rate_max_mm_s:g} mm/s")
        _check_touch_off(cfg)
        lo, hi = c.registration.lead_in_mm
        if not (w.chamfer_mm <= lo < hi <= w.length_mm - w.chamfer_mm):
            raise ConfigError("control.registration.lead_in_mm", "must be an interval on the part's face "
                              f"(chamfer_mm .. length_mm - chamfer_mm = {w.chamfer_mm:g} .. "
                              f"{w.length_mm - w.chamfer_mm:g} mm)")


def _check_touch_off(cfg: Config) -> None:
    """control.touch_off's cross-key checks (with control.nominal_force_N set)."""
    t, w = cfg.control.touch_off, cfg.workpiece
    if not t.enabled:
        return
    if w.feed != "workpiece":
        raise ConfigError("control.touch_off.enabled", "needs workpiece.feed: workpiece (the part stands still "
                          "under the tool for each touch)")
    if t.threshold_N >= cfg.control.nominal_force_N:
        raise ConfigError("control.touch_off.threshold_N", f"must be below control.nominal_force_N = "
                          f"{cfg.control.nominal_force_N:g} N")
    for x in t.scan_mm:
        if not (0.0 <= x <= w.length_mm):
            raise ConfigError("control.touch_off.scan_mm", f"every point must lie on the part (0 .. length_mm = "
                              f"{w.length_mm:g} mm), got {x:g}")


def resolved_dict(cfg: Config) -> dict:
    """The fully resolved config as plain data (for metrics.json)."""
    return cfg.model_dump(mode="json", by_alias=True)
