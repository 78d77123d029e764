"""The workpiece, a shared model (the plant's truth, the controller's estimate): a surface profile
sampled along the scan direction, with material removal.

Coordinates: s (mm) runs along the surface tangent from the start of the scanned length; the profile
h(s) (mm) is how far the material stands out of the nominal surface line towards the tool (a lump is
h > 0, a pit h < 0). The tool's own "height" h_tool is its distance in front of the nominal line, so
the depth of cut is Sn = h(s) - h_tool.

Material removal: during a pass the depth of cut is always taken against the profile as it was when
the pass began (`before`: the uncut material meeting the wheel); each sample the tool point crosses
is cut down to the tool (`after`). A pass crosses each sample once, so the two never disagree, and the
next pass starts from what this one left.
"""

from __future__ import annotations

import csv
import math

import numpy as np

from hil_core.config import (
    FileFeature,
    LumpFeature,
    PitFeature,
    RampFeature,
    SineFeature,
    StepFeature,
    WorkpieceConfig,
)


def _raised_cosine(u: np.ndarray) -> np.ndarray:
    """0 for u <= 0, 1 for u >= 1, smooth in between."""
    u = np.clip(u, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


def _plateau(s: np.ndarray, center: float, width: float, edge: float) -> np.ndarray:
    """1 on the flat top, raised-cosine flanks of length `edge` inside the full `width`."""
    half = 0.5 * width
    d = half - np.abs(s - center)  # distance inside the outer edge
    if edge <= 0.0:
        return (d >= 0.0).astype(float)
    return _raised_cosine(d / edge)


def feature_height_mm(feature, s: np.ndarray) -> np.ndarray:
    if isinstance(feature, LumpFeature):
        return feature.height_mm * _plateau(s, feature.center_mm, feature.width_mm, feature.edge_mm)
    if isinstance(feature, PitFeature):
        return -feature.depth_mm * _plateau(s, feature.center_mm, feature.width_mm, feature.edge_mm)
    if isinstance(feature, StepFeature):
        if feature.edge_mm <= 0.0:
            return feature.height_mm * (s >= feature.at_mm)
        return feature.height_mm * _raised_cosine((s - feature.at_mm) / feature.edge_mm + 0.5)
    if isinstance(feature, RampFeature):
        u = np.clip((s - feature.start_mm) / (feature.end_mm - feature.start_mm), 0.0, 1.0)
        return feature.height_mm * u
    if isinstance(feature, SineFeature):
        inside = (s >= feature.start_mm) & (s <= feature.end_mm)
        return inside * feature.amplitude_mm * np.sin(2 * np.pi * (s - feature.start_mm) / feature.wavelength_mm)
    if isinstance(feature, FileFeature):
        s_f, h_f = load_profile_csv(feature.path)
        return np.interp(s, s_f, h_f, left=h_f[0], right=h_f[-1])
    raise TypeError(f"unknown feature {feature!r}")


def load_profile_csv(path: str) -> tuple[np.ndarray, np.ndarray]:
    """A sampled profile: CSV rows `s_mm,height_mm` (a header row is allowed), s increasing."""
    s_vals, h_vals = [], []
    with open(path, newline="") as f:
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


AIR_MM = -1000.0  # "height" of empty space: far behind any tool position


class Workpiece:
    """Mutable profile state. `before`/`after` are Python lists (the pure-Python physics kernel reads single
    samples, fastest from lists) or, with `arrays`, float64 arrays (the compiled kernel's)."""

    def __init__(self, cfg: WorkpieceConfig, arrays: bool = False):
        self.ds_mm = cfg.resolution_um * 1e-3
        # samples cover the whole scan: the air before and after the part included
        self.s0_mm = -cfg.lead_mm - self.ds_mm
        n = int(math.ceil((cfg.length_mm + 2 * cfg.lead_mm) / self.ds_mm)) + 3
        self.s_mm = self.s0_mm + np.arange(n) * self.ds_mm
        h = np.zeros(n)
        for f in cfg.features:
            h += feature_height_mm(f, self.s_mm)
        # 45-degree chamfers on both edges, and no material outside the part
        c = cfg.chamfer_mm
        h = np.minimum(h, np.minimum(self.s_mm - c, cfg.length_mm - c - self.s_mm))
        h[(self.s_mm < 0.0) | (self.s_mm > cfg.length_mm)] = AIR_MM
        self.initial = h.copy()
        self.arrays = arrays
        self.before = h.copy() if arrays else h.tolist()
        self.after = h.copy() if arrays else h.tolist()
        self.n = n

    def start_pass(self) -> None:
        """What the last pass left becomes the uncut material of the next."""
        self.before = self.after.copy() if self.arrays else list(self.after)

    def height_before(self, s_mm: float) -> float:
        """Uncut profile at s (linear interpolation; outside the part: no material)."""
        u = (s_mm - self.s0_mm) / self.ds_mm
        i = int(math.floor(u))
        if i < 0 or i >= self.n - 1:
            return AIR_MM
        f = u - i
        b = self.before
        return b[i] + f * (b[i + 1] - b[i])

    def profile(self, which: str = "after") -> np.ndarray:
        return np.array(self.after if which == "after" else self.before)
