"""The pit's near wall decomposed (docs/robust_control.md, "The near wall in figures"): tools/law_table.py --robust's
pit 1 mm on the industrial preset, offline; from the flat just before the wall to the cycle the wall's uncut surface
passes the level the flat was cut to, how far the true tool drops, how much of it the motors moved in (the true arm at
the encoders' angles) and how much the gears released (the difference).

    .venv/bin/python docs/runs/near_wall_2026-12-18/near_wall.py [KEY=VALUE ...]
"""

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

import grind.sim as gs  # noqa: E402
from hil_core.config_load import load_config  # noqa: E402
from plant_emulator.plant import PlantModel  # noqa: E402
from tools import law_table as lt  # noqa: E402


def main(extra: list[str]) -> None:
    ov = [*lt.REGULATED, *lt.preset_overrides("industrial"), *lt.robust_overrides("industrial", 0.8), *extra]
    cfg = load_config(ROOT / "configs" / "paper_case1_pit.yaml", ov)
    measured = []  # the law's measured normal force per cycle
    make = gs.make_law

    class Recording:  # the law, its measured Fn kept per cycle
        def __init__(self, law):
            self._law = law

        def __call__(self, s, dt):
            out = self._law(s, dt)
            measured.append(out.Fn)
            return out

        def __getattr__(self, name):
            return getattr(self._law, name)

    def make_recording(c):
        return Recording(make(c))
    gs.make_law = make_recording
    try:
        res = gs.simulate(cfg)
    finally:
        gs.make_law = make
    r, m = res.rec, res.metrics
    model = PlantModel.from_config(cfg)
    o1, o2, a = *model.joint_offsets, model.arm
    q1 = r["q1"] + o1
    q12 = q1 + r["q2"] + o2
    h_motor = model.part.height_mm(a.l1 * np.cos(q1) + a.l2 * np.cos(q12), a.l1 * np.sin(q1) + a.l2 * np.sin(q12))
    h_tool = r["tool_height_mm"]
    s, sg, (before, after), ph = r["s_mm"], res.s_grid, res.profiles[0], m["path_height_mm"]
    cut = ((before - after) > 1e-4) & (before > ph)
    near, far = cut & (sg > 12) & (sg < 14), cut & (sg > 16) & (sg < 18)
    i_w = np.where((sg > 12.0) & (before < ph))[0][0]  # the wall's uncut surface passes the flat's level
    j, j0 = np.argmin(abs(s - sg[i_w])), np.where(s >= 12.45)[0][0]
    print(f"gouge {m['gouge_max_mm']:.3f} mm (near wall {np.max(ph - after[near]):.3f}, far wall "
          f"{np.max(ph - after[far]) if far.any() else float('nan'):.3f}), nominal {m['fn_nominal_settled_N']:.1f} N, "
          f"contact lost {m['contact_loss_ms']:.0f} ms")
    drop, motor = h_tool[j0] - h_tool[j], h_motor[j0] - h_motor[j]
    print(f"at the wall: the tool drops {drop * 1e3:.0f} um = motors in {motor * 1e3:.0f} + gears released "
          f"{(drop - motor) * 1e3:.0f}; the flat there {(h_tool[j0] - ph) * 1e3:+.0f} um vs its median; Fn "
          f"{r['Fn'][j0]:.0f} -> {r['Fn'][j]:.0f} N (measured {measured[j]:.0f})")


if __name__ == "__main__":
    main(sys.argv[1:])
