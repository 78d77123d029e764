"""The paper law's arithmetic at one state (eqs. 9, 10 and 11's J1^T g), in one call, compiled.

`paper_torques` is plain Python over floats and the reference (`control.kernel: python`). `compiled()` is
the same function, and the ones it calls (hil_core.arm.arm_terms, task_torque), compiled by numba: one
source, no second copy of an equation. Compiled ahead of time (numba.pycc) into a module in the kernel
cache when scripts/setup.sh has built it (`python -m controller.law_kernel`: a controller then imports a
shared library and never numba), else numba's JIT with its disk cache. numba keeps the operations and their
order (no fast-math) and calls the same libm sines, so the two give the same results to the bit
(tests/test_law_kernel.py: random states, and a whole case-3 run column by column).

Why: in CPython the arithmetic of one cycle (six sines, ~90 operations on floats, each a Python object)
costs ~3 us; the compiled call ~0.7-0.9 us ahead of time, ~1.2 us through the JIT's dispatcher (its 18
float arguments are most of it). The law's state (the switch, the rate limit, the retract) stays in Python.
"""

from __future__ import annotations

import logging
import os
import types
from pathlib import Path

from hil_core.ahead import code_fingerprint, installing, load_extension
from hil_core.arm import arm_terms

log = logging.getLogger(__name__)


def task_torque(terms: tuple, ref: tuple, kp: float, kv: float) -> tuple[float, float]:
    """eq. 9 towards the reference ref = (x, y, vx, vy, ax, ay) in task space, from the arm's terms at this
    state (hil_core.arm.arm_terms): tau_p = M(q) J^-1 (Xdd_r + kv (Xd_r - Xd) + kp (X_r - X) - Jdot qdot) + h."""
    x, y, j11, j12, j21, j22, vx, vy, jdx, jdy, m11, m12, m22, h1, h2 = terms
    xr, yr, vxr, vyr, axr, ayr = ref
    ax = axr + kv * (vxr - vx) + kp * (xr - x) - jdx
    ay = ayr + kv * (vyr - vy) + kp * (yr - y) - jdy
    det = j11 * j22 - j12 * j21
    a1 = (j22 * ax - j12 * ay) / det
    a2 = (j11 * ay - j21 * ax) / det
    return (m11 * a1 + m12 * a2 + h1, m12 * a1 + m22 * a2 + h2)


def paper_torques(c, q1, q2, qd1, qd2, fx, fy, xr, yr, vxr, vyr, axr, ayr, kp, kv, nx, ny, g):
    """One cycle of the paper's law at the state (q, qdot) with the force reading (fx, fy): (tau_p1, tau_p2,
    tau_bar1, tau_bar2, tau_hat1, tau_hat2, x, y). c: hil_core.arm.arm_constants of the nominal arm (a tuple,
    or a float64 array for the compiled call); (xr .. ayr): the reference; g = -kn (Fn - Fnd).
    tau_p is eq. 9, tau_bar = J^T F eq. 10, tau_hat = J1^T g eq. 11 (J1 = n^T J); (x, y) the tool point."""
    terms = arm_terms(c, q1, q2, qd1, qd2)
    j11, j12, j21, j22 = terms[2], terms[3], terms[4], terms[5]
    tau_p1, tau_p2 = task_torque(terms, (xr, yr, vxr, vyr, axr, ayr), kp, kv)
    return (tau_p1, tau_p2, j11 * fx + j21 * fy, j12 * fx + j22 * fy, (nx * j11 + ny * j21) * g,
            (nx * j12 + ny * j22) * g, terms[0], terms[1])


# what paper_torques runs (callees first), for the compiled copies; their code names the cache
FUNCTIONS = (arm_terms, task_torque, paper_torques)
# the compiled call's types: the constants an array, the rest floats; 8 floats back
_F = "f8"
AHEAD_SIGNATURE = f"UniTuple(f8, 8)(f8[::1], {', '.join([_F] * 17)})"
AHEAD_NAME = "law_kernel_paper"


def cache_dir() -> Path:
    """Where the compiled law is cached: beside the plant kernel's (`$GRIND_KERNEL_CACHE` or
    ~/.cache/grind-hil/kernel), one directory per version of its code as this process imported it
    (hil_core.ahead.code_fingerprint)."""
    root = os.environ.get("GRIND_KERNEL_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "grind-hil", "kernel")
    return Path(root) / f"law-{code_fingerprint(FUNCTIONS)}"


def _copies(wrap) -> dict:
    """Each function copied with its globals pointing at the copies of those it calls, wrap (numba's njit)
    applied to each copy."""
    copies = {}
    for fn in FUNCTIONS:
        g = dict(fn.__globals__)
        copies[fn.__name__] = (types.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__), g)
    wrapped = {name: wrap(f) for name, (f, _) in copies.items()}
    for _, g in copies.values():
        for name, w in wrapped.items():
            if name in g:
                g[name] = w
    return wrapped


def _load_ahead():
    """paper_torques from the module built ahead of time in the cache, or None where there is none."""
    mod = load_extension(cache_dir() / "aot", AHEAD_NAME)
    return None if mod is None else mod.paper_torques


_compiled = []


def compiled():
    """paper_torques compiled (ImportError when it cannot be: numba missing and no module built ahead of
    time); once per process. Called once here, so a JIT compiles (or loads its cache) now, not in a cycle."""
    if _compiled:
        return _compiled[0]
    fn = _load_ahead()
    if fn is None:
        import numba

        numba.config.CACHE_DIR = str(cache_dir() / "jit")
        fn = _copies(numba.njit(cache=True))["paper_torques"]
    import numpy as np

    fn(np.ones(11), 0.0, 1.0, *([0.0] * 15))  # a pose away from the straight arm (J invertible)
    _compiled.append(fn)
    return fn


def how_compiled(fn) -> str:
    """'ahead of time' (the module build_ahead() made) or 'numba JIT'."""
    return "numba JIT" if hasattr(fn, "signatures") else "ahead of time"


def kernel_line(law) -> str:
    """The start line's note on the law's arithmetic: which kernel runs it (the laws without a compiled
    kernel, force_limit and admittance, run their Python)."""
    name = getattr(law, "kernel_name", "python")
    line = f"law kernel: {name}"
    if name == "compiled":
        line += f" ({how_compiled(law._torques)})"
    note = getattr(law, "kernel_note", None)
    return line + (f" ({note})" if note else "")


def select(kind: str):
    """(the paper_torques to run, the kernel actually used, a note when it is not the one asked for)."""
    if kind == "python":
        return paper_torques, "python", None
    try:
        return compiled(), "compiled", None
    except ImportError as e:
        note = f"control.kernel: compiled is not available ({e}); running the pure-Python law"
        log.warning("%s", note)
        return paper_torques, "python", note


def build_ahead() -> Path:
    """Compile paper_torques ahead of time (numba.pycc: a C extension module in the cache, the JIT's typed
    code) so that a controller runs it without importing numba. Needs numba and a C compiler."""
    import warnings

    import numba

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", numba.NumbaPendingDeprecationWarning)  # pycc: announced, not gone
        from numba.pycc import CC

        fns = _copies(lambda f: f if f.__name__ == "paper_torques" else numba.njit(f))
        aot = cache_dir() / "aot"
        cc = CC(AHEAD_NAME)
        cc.verbose = False
        cc.export("paper_torques", AHEAD_SIGNATURE)(fns["paper_torques"])
        with installing(aot) as build:  # built beside, then moved in whole
            cc.output_dir = str(build)
            cc.compile()
    _compiled.clear()
    return aot


def warm_cache(ahead: bool = True) -> str:
    """Compile into the disk cache (scripts/setup.sh runs this): the module ahead of time, or where that
    fails the JIT's cache. Returns a line saying what was built."""
    if ahead and _load_ahead() is not None:
        return f"ahead of time in {cache_dir() / 'aot'} (built before)"
    if ahead:
        try:
            return f"ahead of time in {build_ahead()}"
        except Exception as e:  # no C compiler, or numba without pycc: the JIT's cache serves
            note = f" (no ahead-of-time module: {type(e).__name__}: {e})"
    else:
        note = ""
    import numba

    numba.config.CACHE_DIR = str(cache_dir() / "jit")
    fn = _copies(numba.njit(cache=True))["paper_torques"]
    import numpy as np

    fn(np.ones(11), 0.0, 1.0, *([0.0] * 15))
    return f"numba JIT cached in {cache_dir() / 'jit'}{note}"


if __name__ == "__main__":
    try:
        print(f"control law kernel: {warm_cache()}")
    except ImportError as e:
        print(f"control law kernel: numba is not importable ({e}); the pure-Python law will run")
