"""The grinding rig's telemetry calls (arm, surface, scene, series styles) over the generic producer."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from typing import Literal

import numpy as np

from hil_core.telemetry.producer import TelemetryProducer
from hil_core.telemetry.ring import K_ARM, K_SCENE, K_STYLE, K_SURFACE


class Telemetry(TelemetryProducer):
    """What the daemons log: scalar rows (TelemetryProducer.log) plus the arm, the surface profiles,
    the static scene and series styles. See hil_core.telemetry for the whole API."""

    def log_arm(
        self,
        t_s: float,
        joints_xy: Sequence[Sequence[float]] | np.ndarray,
        wheel_center_xy: Sequence[float] | None = None,
        wheel_radii_m: float | Sequence[float] | None = None,
    ) -> bool:
        """Arm in the plane: links as one line strip through the joints (base first, metres),
        the joints as points, the wheel as a circle/ellipse (radii (rx, ry) or one radius)."""
        try:
            if not self._active or (self._decimate and not self._keep("plant/arm")):
                return False
            joints = np.array(joints_xy, dtype=np.float64).reshape(-1, 2)
            parts = [joints.ravel()]
            if wheel_center_xy is not None and wheel_radii_m is not None:
                radii = np.broadcast_to(np.asarray(wheel_radii_m, dtype=np.float64), (2,))
                parts += [np.array(wheel_center_xy, dtype=np.float64).reshape(2), radii]
            payload = np.concatenate(parts).astype("<f8").tobytes()
            return self._put("plant/arm", K_ARM, len(joints), t_s, payload)
        except Exception:
            self._caller_errors += 1
            return False

    def log_surface(
        self, which: Literal["before", "after"], x_m: Sequence[float] | np.ndarray,
        height_mm: Sequence[float] | np.ndarray, t_s: float | None = None,
    ) -> bool:
        """Surface profile as a line strip at plant/surface/<which>; t_s=None logs it static."""
        try:
            if which not in ("before", "after"):
                raise ValueError(which)
            channel = f"plant/surface/{which}"
            if not self._active or (self._decimate and not self._keep(channel)):
                return False
            x = np.asarray(x_m, dtype="<f8").ravel()
            h = np.asarray(height_mm, dtype="<f8").ravel()
            if x.shape != h.shape:
                raise ValueError("x_m and height_mm differ in length")
            return self._put(channel, K_SURFACE, 0 if which == "before" else 1, t_s,
                             x.tobytes() + h.tobytes())
        except Exception:
            self._caller_errors += 1
            return False

    def log_series_style(self, entity_path: str, color_rgb: Sequence[int], name: str | None = None,
                         width_px: float = 1.5) -> bool:
        """Colour / name / width of one scalar series, static on the data (it holds in any layout).
        Series named in hil_core.blueprint.SERIES get their style there already."""
        try:
            color = [int(c) for c in color_rgb]
            if len(color) not in (3, 4):
                raise ValueError("color_rgb needs 3 (or 4) components")
            payload = json.dumps({"path": entity_path, "color": color, "name": name, "width": float(width_px)})
            return self._put_static(entity_path, K_STYLE, payload.encode())
        except Exception:
            self._caller_errors += 1
            return False

    def log_scene(self, params: Mapping[str, float]) -> bool:
        """The static scene of hil_core.blueprint.scene_archetypes (axes, ticks, workpiece wall)."""
        try:
            return self._put_static("plant/scene", K_SCENE, json.dumps(dict(params)).encode())
        except Exception:
            self._caller_errors += 1
            return False
