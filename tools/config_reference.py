"""Print the configuration reference (every key: default, unit/meaning, range) as a Markdown table.

    .venv/bin/python tools/config_reference.py > /tmp/ref.md                 # everything installed
    .venv/bin/python tools/config_reference.py --builtin-only > /tmp/ref.md  # grind-hil's own keys only

By default the reference documents every key this environment accepts: grind-hil's own, plus the sections
of variants that installed packages bring through entry points (e.g. `control.soft_cap.*` after
`pip install ./examples/custom_law`). `--builtin-only` (`table(installed=False)`) leaves those out:
docs/configuration.md holds that output (tools/update_readme.py), so the committed reference does not depend
on what is installed; tests/test_readme.py checks that every built-in key is listed there, and that the
table is exactly that output.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pydantic import BaseModel  # noqa: E402

from grind.laws_cli import field_range  # noqa: E402
from hil_core.config import Config  # noqa: E402
from hil_core.features import FEATURES  # noqa: E402
from protocol.registry import schema_fields  # noqa: E402

# one line of meaning/unit for keys whose model gives no description
NOTES = {
    "scenario.name": "scenario name (output folder name)",
    "scenario.passes": "grinding passes over the part",
    "scenario.pass_duration_s": "s per pass; null = (length + 2 lead) / feed speed",
    "arm.link_lengths_m": "m", "arm.link_masses_kg": "kg", "arm.com_fractions": "joint-to-COM / link length",
    "arm.link_inertias_kgm2": "kg m^2 about the COM; null = uniform rods",
    "arm.gravity_mps2": "m/s^2", "arm.gravity_direction": "unit vector in the arm plane",
    "arm.joint_damping_Nms": "N m s/rad (plant only)", "arm.tau_max_Nm": "N m, actuator saturation",
    "workpiece.surface.point_m": "m, a point of the nominal surface line",
    "workpiece.surface.normal": "direction into the material",
    "workpiece.length_mm": "mm, part length along the scan", "workpiece.lead_mm": "mm of air before/after the part",
    "workpiece.chamfer_mm": "mm, 45-degree edge chamfers", "workpiece.resolution_um": "um, profile sample spacing",
    "workpiece.feed": "workpiece (part moves, the paper) | tool (tool follows a path)",
    "workpiece.feed_speed_mps": "m/s, v_w", "workpiece.features": "list: " + ", ".join(FEATURES.names()),
    "grinding.width_mm": "mm, w", "grinding.wheel_diameter_mm": "mm, ds", "grinding.wheel_speed_mps": "m/s, vg",
    "grinding.loaded_area_pct": "%, La", "grinding.k1_N_per_mm2": "N/mm^2", "grinding.KL_N_per_mm2_pct": "N/(mm^2 %)",
    "grinding.alpha_f_N_per_mm2": "N/mm^2", "grinding.mu": "-", "grinding.lambda": "-",
    "grinding.tangential_sign": "+1: tool drags the part along the scan direction",
    "control.period_s": "s, control period", "control.kp": "1/s^2 (eq. 18)", "control.kv": "1/s (eq. 18)",
    "control.kn": "kn when active (eq. 16)", "control.F_nmax_N": "N", "control.F_nd_N": "N; null = F_nmax",
    "control.hysteresis_N": "N; 0 = the paper's switch", "control.tau_hat_rate_limit_Nm_per_s": "N m/s; null = none",
    "control.desired.x_m": "m (eq. 17)", "control.desired.y_m": "m (eq. 17)", "control.desired.elbow": "sign of q2",
    "control.nominal_arm": "the controller's arm model (an `arm` section); null = same as the plant",
    "plant.physics_rate_hz": "Hz, integer multiple of the control rate",
    "plant.command_delay_cycles": "control periods between a sample and its command taking effect",
    "plant.sensor.bias_N": "N (x, y)", "plant.sensor.noise_std_N": "N", "plant.sensor.lowpass_hz": "Hz; null = none",
    "plant.sensor.seed": "-", "plant.watchdog_s": "s without a valid command -> plant safe reaction",
    "plant.serve": "service mode: wait for controllers indefinitely, re-arm after each session (the systemd "
                   "unit sets it); false = one run, then exit",
    "safety.hard_force_limit_N": "N; null = 2 F_nmax",
    "safety.retract_mm": "mm", "safety.retract_time_s": "s", "safety.max_state_age_s": "s",
    "safety.runaway_position_error_m": "m (offline: stop as unstable)",
    "transport.kind": "zenoh | can", "transport.clock": "plant | controller | lockstep (docs/lockstep.md)",
    "transport.plant_sender_id": "-", "transport.controller_sender_id": "-",
    "transport.ready_timeout_s": "s",
    "telemetry.application_id": "Rerun application id (both processes)",
}


def _default(info) -> str:
    if info.default_factory is not None:
        v = info.default_factory()
    else:
        v = info.default
    if isinstance(v, BaseModel):
        return "(section)"
    try:
        return json.dumps(v)
    except TypeError:
        return str(v)


def rows(model: type[BaseModel], prefix: str = "", *, installed: bool = True):
    """(key, default, range, meaning) of every key; installed=False: without installed packages' sections."""
    # a registry's sections included (protocol/registry.py)
    for name, info in schema_fields(model, installed=installed).items():
        key = prefix + (info.alias or name)
        ann = info.annotation
        sub = None
        for cand in (ann, *getattr(ann, "__args__", ())):
            if isinstance(cand, type) and issubclass(cand, BaseModel):
                sub = cand
        if sub is not None and key not in NOTES:
            yield from rows(sub, key + ".", installed=installed)
            continue
        desc = info.description or NOTES.get(key, "")
        yield key, _default(info), field_range(info), desc


def table(installed: bool = True) -> str:
    out = ["| key | default | range | unit / meaning |", "|---|---|---|---|"]
    for key, d, r, desc in rows(Config, installed=installed):
        d = d.replace("|", "\\|")
        out.append(f"| `{key}` | `{d}` | {r} | {desc.replace('|', '/')} |")
    return "\n".join(out)


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--builtin-only", action="store_true",
                    help="grind-hil's own keys only, without installed packages' sections (docs/configuration.md)")
    print(table(installed=not ap.parse_args().builtin_only))
