"""The compiled kernels' disk cache is named by the code a process runs (hil_core.ahead.code_fingerprint), not
by the source files on disk: a process that imported a kernel before its files changed (an edit or a git pull
while runs start, a pool's worker forked from an older parent) must not store its code where the processes
running the new code look, and a change anywhere the compiled code reads (a callee in another module, a
constant) must give a new cache directory. Each test works on a copy of the packages with its own cache."""

import json
import os
import shutil
import subprocess
import sys
import textwrap
import types

import numpy as np
import pytest
from conftest import ROOT

from hil_core.ahead import code_fingerprint, installing

PACKAGES = ("controller", "plant_emulator", "protocol", "hil_core", "grind", "configs")

# a process started before the edit: prints the cache directories its kernels name, waits for the edit, then
# names them again, and (with "compile") builds the case's compiled plant, which compiles into its cache
OLD_PROCESS = """
import sys
import controller.law_kernel as lk
import plant_emulator.kernel as kn
print(kn.cache_dir().name, lk.cache_dir().name, flush=True)
sys.stdin.readline()
print(kn.cache_dir().name, lk.cache_dir().name, flush=True)
if sys.argv[1:] == ["compile"]:
    from hil_core.config_load import load_config
    from plant_emulator.plant import PlantModel
    PlantModel.from_config(load_config("configs/paper_case3_lump_1mm.yaml", ["plant.kernel=compiled"]))
"""


def package_copy(tmp_path):
    src = tmp_path / "src"
    for name in PACKAGES:
        shutil.copytree(ROOT / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    env = dict(os.environ, PYTHONPATH=str(src), GRIND_KERNEL_CACHE=str(tmp_path / "cache"))
    return src, env


def edit(path, old, new):
    text = path.read_text()
    assert text.count(old) >= 1, old
    path.write_text(text.replace(old, new))


def run_python(code, src, env, timeout=120):
    r = subprocess.run([sys.executable, "-c", code], cwd=src, env=env, capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def started_before_the_edit(src, env, *args):
    """The old process, started; the directories it named at import."""
    p = subprocess.Popen([sys.executable, "-c", OLD_PROCESS, *args], cwd=src, env=env, stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return p, p.stdout.readline().split()


def finish(p, timeout=300):
    out, err = p.communicate("edited\n", timeout=timeout)
    assert p.returncode == 0, err[-3000:]
    return out.split()


NAMES = ("import controller.law_kernel as lk, plant_emulator.kernel as kn; "
         "print(kn.cache_dir().name, lk.cache_dir().name)")


def test_a_callees_constant_changed_in_another_module_names_a_new_cache_and_not_for_the_old_process(tmp_path):
    src, env = package_copy(tmp_path)
    old, at_import = started_before_the_edit(src, env)
    assert len(at_import) == 2, at_import
    # constants only, in functions the kernels call from other modules: the plant's drive_substep
    # (elements/drive.py) and the law's arm_terms (hil_core/arm.py). Their bytecode stays the same, so numba's
    # own index key (a function's bytecode) would not see the change either.
    edit(src / "plant_emulator/elements/drive.py", "*= 1.0 + r * math.sin", "*= 1.5 + r * math.sin")
    edit(src / "hil_core/arm.py", "m11_0 + 2.0 * k", "m11_0 + 2.5 * k")
    # the old process still runs the old code: it keeps the directories of that code (named by the files, it
    # would now name the new code's and store its old code there)
    assert finish(old) == at_import
    new = run_python(NAMES, src, env).split()
    assert new[0] != at_import[0] and new[1] != at_import[1]
    assert run_python(NAMES, src, env).split() == new  # and every process of the new code names the same one
    # and so does the module run as a script (python -m plant_emulator.kernel: setup's build, its module __main__)
    as_script = ("import runpy; print(*(runpy.run_module(m, run_name='__main__x')['cache_dir']().name "
                 "for m in ('plant_emulator.kernel', 'controller.law_kernel')))")
    assert run_python(as_script, src, env).split() == new


def test_a_process_that_imported_before_an_edit_does_not_poison_the_new_codes_cache(tmp_path):
    """The defect end to end: a process imports the kernel, its source changes (a genuine physics edit in
    plant_period, which plant_period_packed holds inlined: numba's index key for plant_period_packed is the
    same before and after), the process compiles; a process started after the edit must run the new code,
    the compiled kernel equal to its Python reference to the bit (before the fix: 97 N apart in Fn)."""
    pytest.importorskip("numba")
    src, env = package_copy(tmp_path)
    old, _ = started_before_the_edit(src, env, "compile")
    edit(src / "plant_emulator/kernel.py", "            Fn = A * Sn + B * r", "            Fn = 1.1 * (A * Sn + B * r)")
    finish(old)
    out = run_python(textwrap.dedent("""
        import numpy as np
        from grind.sim import simulate
        from hil_core.config_load import load_config
        r = [simulate(load_config("configs/paper_case3_lump_1mm.yaml", [f"plant.kernel={k}"]))
             for k in ("python", "compiled")]
        assert r[1].metrics["plant_kernel"] == "compiled"
        np.savez("runs.npz", **{f"{k}_{c}": x.rec[c] for k, x in zip(("python", "compiled"), r)
                                for c in ("Fn", "q1", "q2", "tau1", "tau2")})
        print(max(r[0].rec["Fn"]))
    """), src, env, timeout=300)
    runs = np.load(src / "runs.npz")
    assert float(out) > 150.0  # the run cuts: the edited contact force is in it
    for c in ("Fn", "q1", "q2", "tau1", "tau2"):
        assert np.array_equal(runs[f"python_{c}"], runs[f"compiled_{c}"]), c


def module_of(source: str, name: str = "m") -> types.ModuleType:
    m = types.ModuleType(name)
    exec(textwrap.dedent(source), m.__dict__)
    return m


def test_the_fingerprint_sees_constants_callees_globals_and_module_attributes_not_comments():
    base = """
        import math
        SCALE = 2.0
        def callee(x):
            return 1.0 + x
        def f(x):
            return callee(x) * SCALE + math.pi
    """
    fp = code_fingerprint([module_of(base).f])
    assert code_fingerprint([module_of(base).f]) == fp  # the same code, the same name
    assert code_fingerprint([module_of(base.replace("return 1.0 + x", "return 1.0 + x  # a comment")).f]) == fp
    changed = {
        "a callee's constant": base.replace("1.0 + x", "1.5 + x"),
        "a global constant": base.replace("SCALE = 2.0", "SCALE = 2.5"),
        "an operation": base.replace("* SCALE", "/ SCALE"),
    }
    for what, source in changed.items():
        assert code_fingerprint([module_of(source).f]) != fp, what
    # a module's attribute (module.NAME) read by the code, and a global array (numba compiles it in)
    consts = module_of("N = 3", "consts")
    user = "def f(s):\n    return s[consts.N]\n"
    g = module_of(user)
    g.consts = consts
    fp_module = code_fingerprint([g.f])
    consts.N = 4
    assert code_fingerprint([g.f]) != fp_module
    arr = module_of("import numpy as np\nA = np.zeros(3)\ndef f(i):\n    return A[i]\n")
    fp_array = code_fingerprint([arr.f])
    arr.A[1] = 1.0
    assert code_fingerprint([arr.f]) != fp_array


def test_a_module_built_ahead_of_time_appears_whole_or_not_at_all(tmp_path):
    aot = tmp_path / "cache" / "aot"
    with installing(aot) as build:
        (build / "kernel.so").write_bytes(b"half")
        assert not (aot / "kernel.so").exists()  # a process loading now finds none, not a half-linked one
        (build / "kernel.so").write_bytes(b"half and the rest")
    assert (aot / "kernel.so").read_bytes() == b"half and the rest"
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["aot"]  # the build directory is gone
    with pytest.raises(RuntimeError), installing(aot) as build:  # a failed build leaves what was there
        (build / "kernel.so").write_bytes(b"broken")
        raise RuntimeError("the linker failed")
    assert (aot / "kernel.so").read_bytes() == b"half and the rest"
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["aot"]


# runs the named element sets' compiled plant, each after the one before it in this process, and prints for each
# whether its periods equal its Python reference's to the bit
VARIANTS_IN_ORDER = """
import json
import sys
from hil_core.config_load import load_config
from plant_emulator.plant import PlantData, PlantModel, measure_force, step

def run(kind, sets):
    cfg = load_config(sys.argv[1], [f"plant.kernel={kind}", *sets])
    m = PlantModel.from_config(cfg)
    assert m.kernel_name == kind
    d = PlantData(m, cfg)
    out = []
    for _ in range(300):
        step(m, d, 2.0, -1.0)
        out.append((d.q1, d.q2, d.qd1, d.qd2, *measure_force(m, d)))
    return out

for name, sets in json.loads(sys.argv[2]):
    print(name, "same" if run("compiled", sets) == run("python", sets) else "differs", flush=True)
"""


def test_no_variant_runs_another_variants_code_whatever_process_cached_it(tmp_path):
    """Two variants differ in their constants only. Compiled each by a process of its own (each its first
    compile), they had the same symbol names (module, name, argument types, the process's compile counter:
    plant_period_packed[abi:v1]); a process that then compiled or loaded the drive variant and loaded the
    sensor variant from the cache ran the drive variant's code for both (the sensor's readings never moved).
    Each variant, in each process and order, must run its own code: its Python reference to the bit."""
    pytest.importorskip("numba")
    from test_kernel import CASE3, ELEMENTS

    env = dict(os.environ, GRIND_KERNEL_CACHE=str(tmp_path / "cache"))
    sensor, drive = ["sensor", ELEMENTS["sensor"]], ["drive", ELEMENTS["drive"]]
    outputs = []
    for order in ([sensor], [drive, sensor], [drive, sensor], [sensor, drive]):
        # 1: compiles the sensor variant; 2: compiles the drive variant, then loads the sensor's (1's);
        # 3 and 4: load both (written by two processes), in either order
        r = subprocess.run([sys.executable, "-c", VARIANTS_IN_ORDER, str(CASE3), json.dumps(order)], cwd=ROOT,
                           env=env, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        outputs.append(r.stdout.split())
    assert outputs == [["sensor", "same"], ["drive", "same", "sensor", "same"], ["drive", "same", "sensor", "same"],
                       ["sensor", "same", "drive", "same"]]


def test_every_variants_copies_have_names_of_their_own():
    """What keeps the variants' compiled symbols apart: each copy's qualified name names its variant, one name
    per set of switches."""
    import itertools

    from plant_emulator import kernel as kn

    names = {}
    for sw in itertools.product((False, True), repeat=len(kn.SWITCH_NAMES)):
        copies = kn._copies(sw, lambda f: f)
        assert set(copies) == {f.__name__ for f in kn.KERNEL_FUNCTIONS}
        for name, f in copies.items():
            assert f.__name__ == name
            names.setdefault(f.__qualname__, set()).add(sw)
    assert len(names) == len(kn.KERNEL_FUNCTIONS) * 2 ** len(kn.SWITCH_NAMES)
