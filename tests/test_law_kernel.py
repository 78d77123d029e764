"""The paper law's compiled arithmetic (controller/law_kernel.py) against its pure-Python reference: the
same function compiled, so the same results to the bit, at random states and over whole runs; the module
built ahead of time runs without numba; the fallback when numba cannot be imported."""

import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import CONFIGS, run_without_numba

from controller import law_kernel
from grind.sim import COLUMNS, simulate
from hil_core.arm import ArmParams, arm_constants
from hil_core.config_load import load_config

pytest.importorskip("numba")

CASE3 = CONFIGS / "paper_case3_lump_1mm.yaml"
ARMS = [ArmParams(), ArmParams.uniform_rods(lengths=(0.5, 0.3), masses=(3.0, 1.2), gravity=(2.0, -9.81),
                                            damping=(0.4, 0.1), com_fractions=(0.4, 0.6))]


def _bits(values) -> bytes:
    return np.array(values, dtype=np.float64).tobytes()  # == would let 0.0 and -0.0 pass as equal


def test_compiled_paper_torques_are_the_python_reference_to_the_bit():
    fast = law_kernel.compiled()
    rng = np.random.default_rng(3)
    for p in ARMS:
        c = arm_constants(p)
        ca = np.array(c)
        for row in rng.uniform(-4.0, 4.0, (3000, 17)).tolist():
            row[12], row[13] = abs(row[12]) * 1e4, abs(row[13]) * 100.0  # kp, kv of the paper's size
            want = law_kernel.paper_torques(c, *row)
            assert _bits(fast(ca, *row)) == _bits(want)
    # the comparison can fail: a gain off by 1e-12 relative shows in the bits
    row = [0.3, 1.1, 0.2, -0.4, 30.0, 5.0, 0.6, 0.1, 0.01, 0.0, 0.0, 0.0, 1e4, 100.0, 1.0, 0.0, -2.0]
    off = list(row)
    off[12] *= 1.0 + 1e-12
    assert _bits(fast(np.array(arm_constants(ARMS[0])), *off)) != _bits(law_kernel.paper_torques(arm_constants(ARMS[0]),
                                                                                                  *row))


def _run(config, kernel, sets=()):
    return simulate(load_config(config, [f"control.kernel={kernel}", *sets]))


def _physics(metrics: dict) -> dict:
    m = {k: v for k, v in metrics.items() if k not in ("wall_time_s", "realtime_factor", "config", "law_kernel")}
    return m


@pytest.mark.parametrize("config,sets", [
    (CASE3, []),
    (CONFIGS / "case3_1khz_tuned.yaml", []),  # the hysteresis and the rate limit on tau_hat
    (CASE3, ["transport.kind=can"]),
], ids=["case3", "case3_1khz_tuned", "case3_can"])
def test_a_whole_run_is_the_same_with_either_law_kernel(config, sets):
    """grind sim with the compiled law is the Python reference's run: every time-series column and every
    metric equal (np.array_equal, ==), so the live pair's lockstep equality holds whichever runs."""
    py, fast = _run(config, "python", sets), _run(config, "compiled", sets)
    assert py.metrics["status"] == "ok" and len(py.rec["t"]) > 1000
    for c in COLUMNS:
        assert np.array_equal(py.rec[c], fast.rec[c]), c
    assert _physics(py.metrics) == _physics(fast.metrics)
    # and the force feedback was exercised: kn switched on in the run
    assert np.any(py.rec["kn"] > 0)


def test_the_laws_kernel_is_the_one_configured():
    from controller.law import make_law

    cfg = load_config(CASE3)
    assert cfg.control.kernel == "compiled"
    assert make_law(cfg).kernel_name == "compiled"
    assert make_law(load_config(CASE3, ["control.kernel=python"])).kernel_name == "python"


def test_the_run_and_the_start_line_say_which_law_kernel_ran():
    from controller.law import make_law

    short = ["scenario.pass_duration_s=0.02"]
    assert simulate(load_config(CASE3, short)).metrics["law_kernel"] == "compiled"
    assert simulate(load_config(CASE3, [*short, "control.kernel=python"])).metrics["law_kernel"] == "python"
    fl = load_config(CONFIGS / "case3_1khz_force_limit.yaml", short)
    assert simulate(fl).metrics["law_kernel"] == "python"  # force_limit has no compiled kernel
    line = law_kernel.kernel_line(make_law(load_config(CASE3)))
    assert line in ("law kernel: compiled (ahead of time)", "law kernel: compiled (numba JIT)"), line
    assert law_kernel.kernel_line(make_law(fl)) == "law kernel: python"


AHEAD_RUN = """
import sys
import numpy as np
from controller import law_kernel
if sys.argv[1] == "ahead":
    law_kernel.build_ahead()
    sys.modules["numba"] = None  # what is built ahead of time runs without numba
from controller.law import make_law
from grind.sim import simulate
from hil_core.config_load import load_config
cfg = load_config(sys.argv[2])
law = make_law(cfg)
print(law.kernel_name, law_kernel.how_compiled(law._torques))
r = simulate(cfg)
np.savez(sys.argv[3], **{c: r.rec[c] for c in sys.argv[4:]})
"""


@pytest.mark.parametrize("how,line", [("ahead", "compiled ahead of time"), ("jit", "compiled numba JIT")])
def test_the_ahead_of_time_module_and_the_jit_run_the_reference_to_the_bit(tmp_path, how, line):
    """The module numba.pycc builds (scripts/setup.sh) loads with numba unimportable; without it (an empty
    cache) numba's JIT compiles the same function; either run is the Python reference's to the bit."""
    out = tmp_path / f"{how}.npz"
    r = subprocess.run([sys.executable, "-c", AHEAD_RUN, how, str(CASE3), str(out), *COLUMNS],
                       capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, GRIND_KERNEL_CACHE=str(tmp_path / "cache")))
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines()[0] == line
    got = np.load(out)
    py = _run(CASE3, "python")
    for c in COLUMNS:
        assert np.array_equal(py.rec[c], got[c]), c


def test_falls_back_to_python_when_numba_cannot_be_imported(tmp_path):
    code = (
        "from controller.law import make_law\n"
        "from hil_core.config_load import load_config\n"
        f"law = make_law(load_config({str(CASE3)!r}))\n"
        "print(law.kernel_name); print(law.kernel_note)\n"
    )
    r = run_without_numba(code, tmp_path)
    lines = r.stdout.splitlines()
    assert lines[0] == "python"
    assert "control.kernel: compiled is not available" in lines[1]
    assert "running the pure-Python law" in r.stderr  # logged as a warning too
