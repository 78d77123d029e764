"""Workpiece features (`workpiece.features`: a list of items, each picked by its `kind`).

A feature is its config section: the section's class is registered in FEATURES and carries what the rest
of the code asks of a feature, so the workpiece, the metrics and the config checks hold no list of
kinds. What a feature answers (WorkpieceFeature's methods; the defaults mean "not defined"):
  profile_mm(s)       the profile it adds, mm, at the scan positions s (mm)       (hil_core/workpiece.py)
  extent_mm()         (lo, hi) where it changes the surface, excluded from the flat-surface statistics
  middle_mm()         (lo, hi, centre) of its middle half, where the feature metrics are taken
  signed_height_mm()  its height (> 0 towards the tool), metrics feature_height_mm
  removal_metric      whether feature_removed_mm measures it (False: reported as 0, a pit)
  remaining_metric    whether feature_remaining_mm measures it (a lump)
  check()             problems of its keys (cross-key, a file it reads) as [(key below the item, message)] (exit 2)
  resolved(base_dir)  a copy with paths made absolute against the config file's folder

A new feature: one section class here (or in any module) and one FEATURES.register call.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field

from protocol.registry import Registry, Section

FEATURES = Registry("workpiece feature")


class WorkpieceFeature(Section):
    """Base of a feature's section; see the module docstring for what each method answers."""

    kind: str
    removal_metric: ClassVar[bool] = True
    remaining_metric: ClassVar[bool] = False

    def profile_mm(self, s: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def extent_mm(self) -> tuple[float, float] | None:
        return None

    def middle_mm(self) -> tuple[float, float, float] | None:
        return None

    def signed_height_mm(self) -> float | None:
        return None

    def check(self) -> list[tuple[str, str]]:
        return []

    def resolved(self, base_dir: Path) -> WorkpieceFeature:
        return self


def raised_cosine(u: np.ndarray) -> np.ndarray:
    """0 for u <= 0, 1 for u >= 1, smooth in between."""
    u = np.clip(u, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def plateau(s: np.ndarray, center: float, width: float, edge: float) -> np.ndarray:
    """1 on the flat top, raised-cosine flanks of length `edge` inside the full `width`."""
    half = 0.5 * width
    d = half - np.abs(s - center)  # distance inside the outer edge
    if edge <= 0.0:
        return (d >= 0.0).astype(float)
    return raised_cosine(d / edge)


class _Bump(WorkpieceFeature):
    """A lump or a pit: a plateau of `width_mm` with raised-cosine flanks."""

    center_mm: float = Field(ge=-1e4, le=1e4)
    width_mm: float = Field(5.0, gt=0.0, le=1e4)  # full width at the base

    def extent_mm(self):
        return self.center_mm - self.width_mm / 2, self.center_mm + self.width_mm / 2

    def middle_mm(self):
        return self.center_mm - self.width_mm / 4, self.center_mm + self.width_mm / 4, self.center_mm

    def check(self):
        if 2 * self.edge_mm > self.width_mm:
            return [("edge_mm", "two edges must fit inside width_mm")]
        return []


class LumpFeature(_Bump):
    kind: Literal["lump"]
    height_mm: float = Field(gt=0.0, le=50.0)
    edge_mm: float = Field(1.5, ge=0.0, le=1e4)  # length of each raised-cosine flank (inside width)
    remaining_metric: ClassVar[bool] = True

    def profile_mm(self, s):
        return self.height_mm * plateau(s, self.center_mm, self.width_mm, self.edge_mm)

    def signed_height_mm(self):
        return self.height_mm


class PitFeature(_Bump):
    kind: Literal["pit"]
    depth_mm: float = Field(gt=0.0, le=50.0)
    edge_mm: float = Field(0.5, ge=0.0, le=1e4)
    removal_metric: ClassVar[bool] = False

    def profile_mm(self, s):
        return -self.depth_mm * plateau(s, self.center_mm, self.width_mm, self.edge_mm)

    def signed_height_mm(self):
        return -self.depth_mm


class StepFeature(WorkpieceFeature):
    kind: Literal["step"]
    at_mm: float = Field(ge=-1e4, le=1e4)
    height_mm: float = Field(ge=-50.0, le=50.0)  # > 0 step up (towards the tool), < 0 down
    edge_mm: float = Field(0.2, ge=0.0, le=1e4)

    def profile_mm(self, s):
        if self.edge_mm <= 0.0:
            return self.height_mm * (s >= self.at_mm)
        return self.height_mm * raised_cosine((s - self.at_mm) / self.edge_mm + 0.5)

    def extent_mm(self):
        return self.at_mm - self.edge_mm / 2, math.inf  # after a step the surface is no longer the nominal one

    def middle_mm(self):
        return self.at_mm + self.edge_mm, self.at_mm + self.edge_mm + 2.0, self.at_mm + self.edge_mm + 1.0

    def signed_height_mm(self):
        return self.height_mm


class _Span(WorkpieceFeature):
    start_mm: float = Field(ge=-1e4, le=1e4)
    end_mm: float = Field(ge=-1e4, le=1e4)

    def middle_mm(self):
        q = (self.end_mm - self.start_mm) / 4
        return self.start_mm + q, self.end_mm - q, 0.5 * (self.start_mm + self.end_mm)

    def check(self):
        return [("end_mm", "must be greater than start_mm")] if self.end_mm <= self.start_mm else []


class RampFeature(_Span):
    kind: Literal["ramp"]
    height_mm: float = Field(ge=-50.0, le=50.0)  # height reached at end_mm, kept after it

    def profile_mm(self, s):
        return self.height_mm * np.clip((s - self.start_mm) / (self.end_mm - self.start_mm), 0.0, 1.0)

    def extent_mm(self):
        return self.start_mm, math.inf

    def signed_height_mm(self):
        return self.height_mm


class SineFeature(_Span):
    kind: Literal["sine"]
    amplitude_mm: float = Field(gt=0.0, le=10.0)
    wavelength_mm: float = Field(gt=0.0, le=1e4)

    def profile_mm(self, s):
        inside = (s >= self.start_mm) & (s <= self.end_mm)
        return inside * self.amplitude_mm * np.sin(2 * np.pi * (s - self.start_mm) / self.wavelength_mm)

    def extent_mm(self):
        return self.start_mm, self.end_mm

    def signed_height_mm(self):
        return self.amplitude_mm


class FileFeature(WorkpieceFeature):
    kind: Literal["file"]
    path: str  # CSV with columns s_mm,height_mm (relative paths: relative to the config file)

    def profile_mm(self, s):
        s_f, h_f = load_profile_csv(self.path)
        return np.interp(s, s_f, h_f, left=h_f[0], right=h_f[-1])

    def extent_mm(self):
        return -math.inf, math.inf

    def check(self):
        # read now, at config load: a missing or malformed file is a config error naming this key, not a
        # traceback once the workpiece is built (in a live plant: after it started)
        try:
            load_profile_csv(self.path)
        except OSError as e:
            return [("path", f"cannot read {self.path}: {e.strerror}")]
        except UnicodeDecodeError:
            return [("path", f"{self.path} is not UTF-8 text (a CSV of s_mm,height_mm?)")]
        except ValueError as e:
            return [("path", str(e))]
        return []

    def resolved(self, base_dir):
        if Path(self.path).is_absolute():
            return self
        return self.model_copy(update={"path": str((base_dir / self.path).resolve())})


def load_profile_csv(path: str) -> tuple[np.ndarray, np.ndarray]:
    """A sampled profile: CSV rows `s_mm,height_mm` (a header row is allowed), s increasing."""
    s_vals, h_vals = [], []
    with open(path, newline="", encoding="utf-8") as f:
        for row in csv.reader(f):
            if not row or row[0].strip().startswith("#"):
                continue
            try:
                s, h = float(row[0]), float(row[1])
            except (ValueError, IndexError):
                if not s_vals:
                    continue  # header
                raise ValueError(f"{path}: bad row {row!r}") from None
            if not (math.isfinite(s) and math.isfinite(h)):
                raise ValueError(f"{path}: non-finite value in row {row!r}")
            s_vals.append(s)
            h_vals.append(h)
    if len(s_vals) < 2 or any(b <= a for a, b in zip(s_vals, s_vals[1:], strict=False)):
        raise ValueError(f"{path}: needs at least two rows with strictly increasing s_mm")
    return np.array(s_vals), np.array(h_vals)


FEATURES.register("lump", section=LumpFeature, description="a raised plateau with raised-cosine flanks")
FEATURES.register("pit", section=PitFeature, description="a sunk plateau with raised-cosine flanks")
FEATURES.register("step", section=StepFeature, description="a step up (or down) with a raised-cosine edge")
FEATURES.register("ramp", section=RampFeature, description="a linear rise from start_mm to end_mm, kept after it")
FEATURES.register("sine", section=SineFeature, description="a sine wave between start_mm and end_mm")
FEATURES.register("file", section=FileFeature, description="a sampled profile from a CSV file (s_mm,height_mm)")
