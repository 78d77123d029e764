"""The compiled physics kernel against its pure-Python reference (plant_emulator/kernel.py): the same
equations, so the same run to rounding; and the fallback when numba cannot be imported."""

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import CONFIGS, run_without_numba

from grind.sim import simulate
from hil_core.config_load import load_config
from plant_emulator import kernel as kn
from plant_emulator.plant import PlantData, PlantModel

pytest.importorskip("numba")

CASE3 = CONFIGS / "paper_case3_lump_1mm.yaml"
STATE_COLUMNS = ("q1", "q2", "qd1", "qd2", "x", "y", "s_mm", "Fn", "Ft", "Fn_peak", "Fn_measured", "tau1", "tau2",
                 "surface_mm", "tool_height_mm")


def both(config, overrides=()):
    return [simulate(load_config(config, [f"plant.kernel={k}", *overrides])) for k in ("python", "compiled")]


def assert_equivalent(py, jit):
    assert py.metrics["plant_kernel"] == "python" and jit.metrics["plant_kernel"] == "compiled"
    assert len(py.rec["t"]) == len(jit.rec["t"])
    for c in STATE_COLUMNS:
        a, b = py.rec[c], jit.rec[c]
        scale = np.maximum(np.abs(a), 1e-3 * max(np.max(np.abs(a)), 1e-12))  # relative; near zero, of the range
        assert np.all(np.abs(a - b) <= 1e-9 * scale), c
    for p, q in zip(py.metrics["passes"], jit.metrics["passes"], strict=True):
        for k, v in p.items():
            if isinstance(v, float):
                assert float(f"{v:.6g}") == float(f"{q[k]:.6g}"), k
            else:
                assert v == q[k], k
    for a, b in zip(py.profiles, jit.profiles, strict=True):
        assert np.allclose(a[1], b[1], rtol=0, atol=1e-9)


def test_case3_both_kernels_agree_every_cycle():
    assert_equivalent(*both(CASE3))


def test_industrial_preset_both_kernels_agree_every_cycle():
    assert_equivalent(*both(CONFIGS / "case3_1khz_force_limit.yaml", ["plant.preset=industrial"]))


ELEMENTS = {
    "sensor": ["plant.sensor.sample_rate_hz=500", "plant.sensor.latency_s=0.002", "plant.sensor.lowpass_hz=100",
               "plant.sensor.lowpass_order=2", "plant.sensor.noise_std_N=0.5", "plant.sensor.lsb_N=0.01",
               "plant.sensor.bias_N=[1, -1]", "plant.sensor.bias_drift_N_per_s=[0.1, 0]", "plant.sensor.range_N=140"],
    "drive": ["plant.drive.bandwidth_hz=800", "plant.drive.damping=0.5", "plant.drive.ripple_pct=2",
              "plant.drive.torque_constant_error_pct=[4, -2]"],
    "friction": ["plant.joints.coulomb_Nm=[2, 1]", "plant.joints.static_Nm=[3, 1.5]",
                 "plant.joints.viscous_Nms=[1, 1]"],
    "two_mass": ["plant.joints.stiffness_Nm_per_rad=[85000, 28000]", "plant.joints.damping_Nms_per_rad=[8, 2]",
                 "plant.joints.backlash_arcmin=[0.5, 0.5]",
                 "plant.joints.coulomb_Nm=[2, 1]", "plant.joints.static_Nm=[3, 1.5]"],
    "lugre": ["plant.joints.friction_model=lugre", "plant.joints.coulomb_Nm=[2, 1]", "plant.joints.static_Nm=[3, 1.5]",
              "plant.joints.viscous_Nms=[1, 1]"],
    "two_mass_lugre": ["plant.joints.stiffness_Nm_per_rad=[85000, 28000]", "plant.joints.damping_Nms_per_rad=[8, 2]",
                       "plant.joints.friction_model=lugre", "plant.joints.coulomb_Nm=[2, 1]",
                       "plant.joints.static_Nm=[3, 1.5]"],
    "calibration": ["plant.calibration.link_length_error_mm=[0.3, -0.2]",
                    "plant.calibration.surface_tilt_deg=0.2", "plant.calibration.surface_offset_mm=0.1",
                    "plant.calibration.joint_offset_error_deg=[0.01, -0.01]"],
    "process": ["plant.process.spindle_vibration_pct=[3, 2]", "plant.process.grinding_ratio=5",
                "plant.process.coefficient_drift_pct=-25"],
}


@pytest.mark.parametrize("element", sorted(ELEMENTS))
def test_each_element_both_kernels_agree(element):
    assert_equivalent(*both(CASE3, ELEMENTS[element]))


def test_ideal_preset_is_the_plant_without_elements_bit_for_bit():
    plain = simulate(load_config(CASE3))
    ideal = simulate(load_config(CASE3, ["plant.preset=ideal"]))
    for c in STATE_COLUMNS:
        assert np.array_equal(plain.rec[c], ideal.rec[c]), c


def test_falls_back_to_python_when_numba_cannot_be_imported(tmp_path):
    code = (
        "from hil_core.config_load import load_config\n"
        "from plant_emulator.plant import PlantModel, kernel_line\n"
        f"m = PlantModel.from_config(load_config({str(CASE3)!r}))\n"
        "print(m.kernel_name); print(kernel_line(m))\n"
    )
    r = run_without_numba(code, tmp_path)
    lines = r.stdout.splitlines()
    assert lines[0] == "python"
    assert "compiled is not available" in lines[1] and "pure-Python" in lines[1]
    assert "running the pure-Python kernel" in r.stderr  # logged as a warning too


# element sets the presets and the single-element cases above do not cover: each is its own compiled variant
COMBINED = {
    "drive+rigid_friction+sensor": ELEMENTS["drive"] + ELEMENTS["friction"] + ELEMENTS["sensor"],
    "elastic+force_scale": ELEMENTS["two_mass"][:3] + ["plant.process.spindle_vibration_pct=[3, 2]"],
}


@pytest.mark.parametrize("name", sorted(COMBINED))
def test_each_combined_element_set_both_kernels_agree(name):
    py, jit = both(CASE3, COMBINED[name])
    m = PlantModel.from_config(load_config(CASE3, ["plant.kernel=python", *COMBINED[name]]))
    assert kn.variant_name(kn.switches(m.params)) == name
    assert_equivalent(py, jit)


def test_a_variant_compiles_only_the_elements_it_turns_on():
    """The ideal variant compiles with every element's function left as plain Python (numba cannot call one:
    a branch that reached it would fail to type), the sensor-only variant with only the sensor's compiled."""
    import numba

    sensor_fns = {"sensor_substep", "_shape"}
    ideal = (False,) * len(kn.SWITCH_NAMES)
    sensor_only = tuple(n == "WITH_SENSOR" for n in kn.SWITCH_NAMES)
    for sw, jitted in ((ideal, set()), (sensor_only, sensor_fns)):
        fns = kn._copies(sw, lambda f, jitted=jitted: numba.njit(f) if f.__name__ in {"plant_period", *jitted} else f)
        m = PlantModel.from_config(load_config(CASE3, ["plant.kernel=compiled",
                                                       *(ELEMENTS["sensor"] if sw == sensor_only else [])]))
        assert kn.switches(m.params) == sw
        data = PlantData(m, load_config(CASE3))
        fns["plant_period"](20, 1.0, 1.0, 0.0, 0.0, data.q1, data.q2, 0.0, 0.0, 0, -1, 0.0, m.params, data.s,
                            data.workpiece.before, data.workpiece.after, data.ds, data.js, data.ss, data.noise, data.ps)
    with pytest.raises(numba.core.errors.TypingError):  # and the check can fail: the sensor variant needs it
        fns = kn._copies(sensor_only, lambda f: numba.njit(f) if f.__name__ == "plant_period" else f)
        fns["plant_period"](20, 1.0, 1.0, 0.0, 0.0, data.q1, data.q2, 0.0, 0.0, 0, -1, 0.0, m.params, data.s,
                            data.workpiece.before, data.workpiece.after, data.ds, data.js, data.ss, data.noise, data.ps)


def test_variants_are_cached_apart(tmp_path):
    """Two variants share their code and differ in their constants only: each has its own cache, so a
    process that loads them from the disk gets each one's own code."""
    code = (
        "import numpy as np\n"
        "from grind.sim import simulate\n"
        "from hil_core.config_load import load_config\n"
        f"for sets in ([], {ELEMENTS['sensor']!r}):\n"
        f"    r = simulate(load_config({str(CASE3)!r}, ['plant.kernel=compiled', *sets]))\n"
        "    print(repr(float(np.sum(r.rec['Fn_measured']))))\n"
    )
    env = dict(os.environ, GRIND_KERNEL_CACHE=str(tmp_path))
    runs = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
            for _ in range(2)]  # the first compiles both into the empty cache, the second loads them
    for r in runs:
        assert r.returncode == 0, r.stderr
    assert runs[0].stdout == runs[1].stdout
    expected = [repr(float(np.sum(simulate(load_config(CASE3, ["plant.kernel=python", *sets])).rec["Fn_measured"])))
                for sets in ([], ELEMENTS["sensor"])]
    assert runs[1].stdout.split() == expected
    assert expected[0] != expected[1]
    assert sorted(p.name for p in (tmp_path / kn.cache_dir().name).iterdir()) == ["ideal", "sensor"]


def test_the_first_call_leaves_scipy_out_and_importable(tmp_path):
    """Loading the compiled kernel does not import scipy.linalg (numba's BLAS probe, answered absent while the
    kernel loads), and scipy.linalg imports as usual afterwards."""
    code = (
        "import sys\n"
        "from hil_core.config_load import load_config\n"
        "from plant_emulator.plant import PlantModel\n"
        f"m = PlantModel.from_config(load_config({str(CASE3)!r}, ['plant.kernel=compiled']))\n"
        "print(m.kernel_name, 'scipy.linalg' in sys.modules)\n"
        "import scipy.linalg.cython_blas\n"
        "from scipy.linalg import expm\n"
        "print(float(expm([[0.0]])[0][0]))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, GRIND_KERNEL_CACHE=str(tmp_path)))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["compiled", "False", "1.0"]


AHEAD_RUN = """
import sys
import numpy as np
if sys.argv[1] == "ahead":
    from plant_emulator import kernel as kn
    for sw in [(False,) * 6, (True, True, False, True, True, True)]:
        kn.build_ahead(sw)
    sys.modules["numba"] = None  # what is built ahead of time runs without numba
from grind.sim import simulate
from hil_core.config_load import load_config
for i, sets in enumerate(([], ["plant.preset=industrial"])):
    r = simulate(load_config(sys.argv[2], ["plant.kernel=compiled", *sets]))
    assert r.metrics["plant_kernel"] == "compiled"
    np.savez(sys.argv[3] + str(i) + ".npz", **{c: r.rec[c] for c in sys.argv[4:]})
"""


def test_the_ahead_of_time_modules_run_the_jits_code(tmp_path):
    """The ideal and industrial variants built ahead of time (numba.pycc), run with numba unimportable: the
    same records as numba's JIT to the bit, and within 1e-9 of the Python reference."""
    out = {}
    for how in ("ahead", "jit"):
        cache = tmp_path / how
        r = subprocess.run([sys.executable, "-c", AHEAD_RUN, how, str(CASE3), str(tmp_path / how), *STATE_COLUMNS],
                           capture_output=True, text=True, timeout=600,
                           env=dict(os.environ, GRIND_KERNEL_CACHE=str(cache)))
        assert r.returncode == 0, r.stderr
        out[how] = [np.load(tmp_path / f"{how}{i}.npz") for i in range(2)]
    assert sorted(p.name for p in next((tmp_path / "ahead").iterdir()).iterdir()) == ["aot"]  # no JIT cache
    for i, sets in enumerate(([], ["plant.preset=industrial"])):
        py = simulate(load_config(CASE3, ["plant.kernel=python", *sets]))
        for c in STATE_COLUMNS:
            a, b = out["ahead"][i][c], out["jit"][i][c]
            assert np.array_equal(a, b), c
            scale = np.maximum(np.abs(py.rec[c]), 1e-3 * max(np.max(np.abs(py.rec[c])), 1e-12))
            assert np.all(np.abs(py.rec[c] - a) <= 1e-9 * scale), c


def test_the_compiled_datas_state_arrays_are_views_of_the_packed_one():
    """The compiled kernel writes the state into X (plant_period_packed); the plant reads s, ds, js, ps, the noise
    and ss: each must be a view of X at the kernel's offsets, still after steps (an array replaced by a new one
    would leave the plant reading a buffer the kernel no longer writes)."""
    from plant_emulator.plant import step

    cfg = load_config(CASE3, ["plant.kernel=compiled", "plant.preset=industrial"])
    m = PlantModel.from_config(cfg)
    data = PlantData(m, cfg)
    parts = {"s": (0, kn.XDS0), "ds": (kn.XDS0, kn.XJS0), "js": (kn.XJS0, kn.XPS0), "ps": (kn.XPS0, kn.XNOISE0),
             "noise": (kn.XNOISE0, kn.XSS0), "ss": (kn.XSS0, len(data.X))}
    for _ in range(3):
        for name, (lo, hi) in parts.items():
            a = getattr(data, name)
            assert a.base is data.X and a.ctypes.data == data.X[lo:].ctypes.data and len(a) == hi - lo, name
        step(m, data, 1.0, -1.0)
    assert data.k > 0 and data.X[kn.XJS0:kn.XPS0].tolist() == data.js.tolist()
