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

import math

import numpy as np

from hil_core.config import WorkpieceConfig

AIR_MM = -1000.0  # "height" of empty space: far behind any tool position


class Workpiece:
    """Mutable profile state. `before`/`after` are Python lists (the pure-Python physics kernel reads single
    samples, fastest from lists) or, with `arrays`, float64 arrays (the compiled kernel's)."""

    @staticmethod
    def sampling(cfg: WorkpieceConfig) -> tuple[float, float, int]:
        """(s0_mm, ds_mm, n): the first sample, the spacing, the number of samples; they cover the whole
        scan, the air before and after the part included."""
        ds_mm = cfg.resolution_um * 1e-3
        return -cfg.lead_mm - ds_mm, ds_mm, int(math.ceil((cfg.length_mm + 2 * cfg.lead_mm) / ds_mm)) + 3

    def __init__(self, cfg: WorkpieceConfig, arrays: bool = False):
        self.s0_mm, self.ds_mm, n = self.sampling(cfg)
        self.s_mm = self.s0_mm + np.arange(n) * self.ds_mm
        h = np.zeros(n)
        for f in cfg.features:
            h += f.profile_mm(self.s_mm)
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
