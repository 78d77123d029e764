"""Calibration: the true arm and part against the controller's model (no state: it shapes the model).

  - the true links are arm.link_lengths_m + link_length_error_mm (the controller's model keeps the
    configured lengths; control.nominal_arm can differ on top of that);
  - the true joint angle is the encoder's reading + joint_offset_error_deg;
  - the true surface line is the nominal one moved surface_offset_mm along the nominal normal and
    turned surface_tilt_deg about the foot of the desired tool point.

At the start the encoders read the controller's inverse kinematics of the desired point (the arm was
brought there by its own model), so the true tool point starts off it by what the errors make.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Annotated

from pydantic import Field

from hil_core.arm import ArmParams, SurfaceFrame, inverse_kinematics
from hil_core.plant_elements import register
from hil_core.scenario import PartCoordinates
from protocol.registry import Section


def true_arm(c, arm: ArmParams) -> ArmParams:
    """The arm the plant integrates: the configured one with its true link lengths (the centres of mass
    stay at their fractions of the length, the masses and inertias as configured)."""
    if not any(c.link_length_error_mm):
        return arm
    l1 = arm.l1 + c.link_length_error_mm[0] * 1e-3
    l2 = arm.l2 + c.link_length_error_mm[1] * 1e-3
    return dataclasses.replace(arm, l1=l1, l2=l2, lc1=arm.lc1 * l1 / arm.l1, lc2=arm.lc2 * l2 / arm.l2)


def joint_offsets_rad(c) -> tuple[float, float]:
    """True joint angle minus the encoder's reading."""
    return math.radians(c.joint_offset_error_deg[0]), math.radians(c.joint_offset_error_deg[1])


def true_part(c, part: PartCoordinates) -> PartCoordinates:
    """The part's true coordinates (same s origin convention: s along the true line from the foot of the
    desired point)."""
    if c.surface_offset_mm == 0.0 and c.surface_tilt_deg == 0.0:
        return part
    # the foot of the desired tool point on the nominal line, then the offset along the nominal normal
    tl = part.timeline
    xd, yd = tl.x_d, tl.y_d
    h = (xd - part.x0) * part.nx + (yd - part.y0) * part.ny  # signed distance along n
    fx, fy = xd - h * part.nx, yd - h * part.ny
    off = c.surface_offset_mm * 1e-3
    x0, y0 = fx + off * part.nx, fy + off * part.ny
    a = math.radians(c.surface_tilt_deg)
    nx = part.nx * math.cos(a) - part.ny * math.sin(a)
    ny = part.nx * math.sin(a) + part.ny * math.cos(a)
    tx, ty = -ny, nx
    s_origin_mm = ((xd - x0) * tx + (yd - y0) * ty) * 1e3
    return dataclasses.replace(part, nx=nx, ny=ny, tx=tx, ty=ty, x0=x0, y0=y0, s_origin_mm=s_origin_mm)


def true_frame(part: PartCoordinates) -> SurfaceFrame:
    return SurfaceFrame(part.nx, part.ny)


def start_pose(c, design_arm: ArmParams, x_d: float, y_d: float, elbow: int) -> tuple[float, float]:
    """True joint angles at the start: the encoders read the design arm's inverse kinematics of the desired
    point."""
    r1, r2 = inverse_kinematics(design_arm, x_d, y_d, elbow)
    o1, o2 = joint_offsets_rad(c)
    return r1 + o1, r2 + o2


# ---- the element's declaration: its config section (plant.calibration) and its registration ----------------------

class CalibrationConfig(Section):
    """plant.calibration: where the true arm and part differ from what the controller's model says
    (plant_emulator/elements/calibration.py). Defaults: perfectly calibrated."""

    link_length_error_mm: tuple[Annotated[float, Field(ge=-50.0, le=50.0)],
                                Annotated[float, Field(ge=-50.0, le=50.0)]] = Field(
        (0.0, 0.0), description="mm, true link lengths minus arm.link_lengths_m")
    joint_offset_error_deg: tuple[Annotated[float, Field(ge=-10.0, le=10.0)],
                                  Annotated[float, Field(ge=-10.0, le=10.0)]] = Field(
        (0.0, 0.0), description="deg, true joint angle minus the encoder's reading")
    surface_offset_mm: float = Field(0.0, ge=-50.0, le=50.0, description="mm, true surface line minus the nominal, "
                                     "along the nominal normal (+ = further into the material)")
    surface_tilt_deg: float = Field(0.0, ge=-10.0, le=10.0, description="deg, rotation of the true surface about "
                                    "the foot of the desired tool point (counter-clockwise +)")

    @property
    def active(self) -> bool:
        return (any(self.link_length_error_mm) or any(self.joint_offset_error_deg) or self.surface_offset_mm != 0.0
                or self.surface_tilt_deg != 0.0)


# no part in the physics kernel: it shapes the model (the true arm and part, the encoders' offsets, the start pose)
register("calibration", section=CalibrationConfig, enabled=lambda s: s.active,
         description="the true arm and part against the controller's model: link lengths, joint offsets, surface")
