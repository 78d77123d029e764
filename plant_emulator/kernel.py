"""The plant's physics for one control period: all sub-steps (drive, arm, contact, the workpiece cut,
joints, sensor, process) in one call over flat float arrays.

`plant_period` is written once, in plain Python over indexable floats and the element functions of
plant_emulator/elements/. It runs as it stands as the pure-Python reference (`plant.kernel: python`: the
arrays are lists, the fastest indexable floats CPython has), and compiled by numba for
`plant.kernel: compiled` (float64 arrays): `compiled_kernel()` copies each of these functions with its
globals pointing at the compiled copies of the others and jit-compiles them (`@njit(cache=True)`), so
both kernels step the same source and tests/test_kernel.py holds them together. Each copy is a variant for
one set of enabled elements: the elements' switches (WITH_DRIVE, ...) are constants in its globals, so
numba neither types nor compiles the branches, and the functions, of the elements a configuration leaves
off (the ideal plant's variant compiles in about a third of the time of the kernel with every branch).

The compiled code is cached on disk, in a directory named by a hash of the kernel's code as imported (numba's
own cache does not see a change in a function another one calls, nor in a constant) and in it one per variant,
and compiled or loaded once per variant, when a plant model is built (before a live plant says READY=1).

Arrays (index constants below and in the element modules):
    P   every parameter, one array: the arm's (ap), geometry and contact (gp), then each element's
        (dp drive, jp joints, sp sensor, pp process) at the offsets below (fewer arguments: each one
        costs the compiled call its unboxing)
    s   the arm's state and contact outputs   before/after  the workpiece profile (plant_emulator.plant)
    ds drive, js joints, ss sensor (noise: its standard normals), ps process: each element's state
    X   the compiled kernel's call (plant_period_packed): s, ds, js, ps, noise and ss, one array (the plant
        data's arrays are views of it), at the offsets below: 4 arrays for the call to unbox instead of 9
"""

from __future__ import annotations

import logging
import math
import os
import sys
import types
from contextlib import contextmanager
from pathlib import Path

from hil_core.ahead import code_fingerprint, installing, load_extension
from plant_emulator.elements import drive as drive_el
from plant_emulator.elements import joint as joint_el
from plant_emulator.elements import process as process_el
from plant_emulator.elements import sensor as sensor_el
from plant_emulator.elements.drive import drive_substep
from plant_emulator.elements.joint import (
    gear_torque,
    kinetic,
    lugre,
    motor_joint,
    motor_substep,
    rigid_friction,
    spring_torques,
    stick_slip,
)
from plant_emulator.elements.process import force_scale, wear
from plant_emulator.elements.sensor import _shape, sensor_substep

log = logging.getLogger("plant")

# ap: the arm's constants (hil_core.arm.ArmParams, folded as the equations use them)
L1, L2, M2L1LC2, M22, M11C, G_A, M2LC2, GX, GY, B1, B2 = range(11)
# gp: geometry and contact (true surface line), the sub-step, the profile's sampling, element switches
(NX, NY, SX0, SY0, S_ORIGIN, CA, CB, CAT, CBT, TSIGN, DT, S0_WP, INV_DS, N_LAST, DS_MM,
 DRIVE_ON, JOINTS_ON, SENSOR_ON, PROCESS_ON, AIR) = range(20)
# s: the arm's state (link side), the contact of the last sub-step, the cut's position, the sub-step count
(Q1, Q2, QD1, QD2, FN, FT, FX, FY, SN, HS, S_MM, FN_PEAK, LAST_INDEX, K, TAU_D1, TAU_D2) = range(16)
N_STATE = 16
# where each part of P starts
AP0 = 0
GP0 = AP0 + 11
DP0 = GP0 + 20
JP0 = DP0 + drive_el.N_PARAMS
SP0 = JP0 + joint_el.N_PARAMS
PP0 = SP0 + sensor_el.N_PARAMS
N_PARAMS = PP0 + process_el.N_PARAMS
# where each part of X starts (the sensor's state last: its length is its delay ring's, a parameter)
NOISE_BLOCK = 8192  # standard normals drawn at a time for the sensor's noise
XDS0 = N_STATE
XJS0 = XDS0 + drive_el.N_STATE
XPS0 = XJS0 + joint_el.N_STATE
XNOISE0 = XPS0 + process_el.N_STATE
XSS0 = XNOISE0 + NOISE_BLOCK


def plant_period(n, tau1, tau2, scan, dscan, q1, q2, qd1, qd2, k, last_index, s_mm, P, s, before, after, ds, js,
                 ss, noise, ps):
    """Advance n sub-steps under the (saturated) command (tau1, tau2), the part's scan at `scan` mm,
    advancing dscan mm per sub-step, from the arm's state (q1, q2, qd1, qd2) after k sub-steps (last_index:
    the profile sample the tool was at, -1 none; s_mm its position on the part). The outputs go to s.
    Semi-implicit Euler at the sub-step; M(q) q'' + h(q, q') = tau - J^T F (eq. 1, F the force of the tool
    on the part)."""
    ap, gp, dp, jp, sp, pp = P[AP0:GP0], P[GP0:DP0], P[DP0:JP0], P[JP0:SP0], P[SP0:PP0], P[PP0:N_PARAMS]
    l1, l2 = ap[L1], ap[L2]
    m2l1lc2, m22, m11c = ap[M2L1LC2], ap[M22], ap[M11C]
    g_a, m2lc2 = ap[G_A], ap[M2LC2]
    gx, gy, b1, b2 = ap[GX], ap[GY], ap[B1], ap[B2]
    nx, ny = gp[NX], gp[NY]
    tx, ty = -ny, nx
    sx0, sy0 = gp[SX0], gp[SY0]
    s_origin = gp[S_ORIGIN]
    A, B, At, Bt = gp[CA], gp[CB], gp[CAT], gp[CBT]
    tsign = gp[TSIGN]
    dt = gp[DT]
    s0_wp, inv_ds, n_last, ds_mm = gp[S0_WP], gp[INV_DS], int(gp[N_LAST]), gp[DS_MM]
    air = gp[AIR]
    sin, cos, sqrt, floor = math.sin, math.cos, math.sqrt, math.floor

    fn_peak = 0.0
    Fn = Ft = Fx = Fy = Sn = 0.0
    hs = air
    wear_mm = ps[process_el.WEAR_MM] if WITH_WEAR else 0.0
    tau_d1, tau_d2 = tau1, tau2

    for _ in range(n):
        s1, c1 = sin(q1), cos(q1)
        q12 = q1 + q2
        s12, c12 = sin(q12), cos(q12)
        s2, c2 = sin(q2), cos(q2)
        # the torque the drives deliver over this sub-step
        if WITH_DRIVE:
            if WITH_ELASTIC:
                tau_d1, tau_d2 = drive_substep(dp, ds, tau1, tau2, js[joint_el.TH1], js[joint_el.TH2])
            else:
                tau_d1, tau_d2 = drive_substep(dp, ds, tau1, tau2, q1, q2)
        x = l1 * c1 + l2 * c12
        y = l1 * s1 + l2 * s12
        # contact: depth of cut against the uncut profile at the tool's position on the part
        rx, ry = x - sx0, y - sy0
        h_tool = -(rx * nx + ry * ny) * 1e3
        if WITH_WEAR:
            h_tool += wear_mm  # the worn wheel's surface stands that much further from the part
        s_mm = (rx * tx + ry * ty) * 1e3 - s_origin + scan
        scan += dscan
        u = (s_mm - s0_wp) * inv_ds
        i = int(floor(u))
        if 0 <= i < n_last:
            hs = before[i] + (u - i) * (before[i + 1] - before[i])
            Sn = hs - h_tool
            # material removal: samples the tool point crossed are cut down to it
            if last_index >= 0 and i != last_index:
                if i > last_index:
                    lo, hi = last_index + 1, i
                else:
                    lo, hi = i + 1, last_index
                for j in range(lo, hi + 1):
                    if after[j] > h_tool:
                        if WITH_WEAR:
                            wear(pp, ps, (after[j] - h_tool) * ds_mm)
                        after[j] = h_tool
                if WITH_WEAR:
                    wear_mm = ps[process_el.WEAR_MM]
            last_index = i
        else:  # beyond the sampled scan: nothing to cut
            hs = air
            Sn = 0.0
            last_index = -1
        if Sn > 0.0:
            r = sqrt(Sn)
            Fn = A * Sn + B * r
            Ft = (At * Sn + Bt * r) * tsign
            if WITH_FORCE_SCALE:
                f = force_scale(pp, k * dt)
                Fn *= f
                Ft *= f
            if Fn > fn_peak:
                fn_peak = Fn
        else:
            Fn = Ft = 0.0
        Fx = Fn * nx + Ft * tx
        Fy = Fn * ny + Ft * ty
        if WITH_SENSOR:
            sensor_substep(sp, ss, noise, Fx, Fy, k, dt)
        # J^T F
        j11 = -l1 * s1 - l2 * s12
        j12 = -l2 * s12
        j21 = l1 * c1 + l2 * c12
        j22 = l2 * c12
        # the torque on the links: the drives' (rigid joints) or the gears' springs (two-mass joints)
        if WITH_ELASTIC:
            ts1, ts2 = spring_torques(jp, js, q1, q2, qd1, qd2)
            motor_substep(jp, js, tau_d1, tau_d2, ts1, ts2, dt)
            e1 = ts1 - (j11 * Fx + j21 * Fy)
            e2 = ts2 - (j12 * Fx + j22 * Fy)
        else:
            e1 = tau_d1 - (j11 * Fx + j21 * Fy)
            e2 = tau_d2 - (j12 * Fx + j22 * Fy)
        # h(q, qd)
        hc = m2l1lc2 * s2
        gl2 = m2lc2 * (gy * c12 - gx * s12)
        e1 -= -hc * (2.0 * qd1 * qd2 + qd2 * qd2) - g_a * (gy * c1 - gx * s1) - gl2 + b1 * qd1
        e2 -= hc * qd1 * qd1 - gl2 + b2 * qd2
        # M qdd = e, closed-form 2x2 solve
        kc = m2l1lc2 * c2
        M11 = m11c + 2.0 * kc
        M12 = m22 + kc
        det = M11 * m22 - M12 * M12
        if WITH_RIGID_FRICTION:
            e1 -= jp[joint_el.FV1] * qd1
            e2 -= jp[joint_el.FV2] * qd2
            w11, w12, w22 = m22 / det, -M12 / det, M11 / det
            if jp[joint_el.LUGRE_ON] != 0.0:  # the bristles' torque, explicit (their deflection integrated exactly)
                f1, js[joint_el.Z1] = lugre(js[joint_el.Z1], qd1, jp[joint_el.FC1], jp[joint_el.FS1], jp[joint_el.VS],
                                            jp[joint_el.SIGMA0_1], jp[joint_el.SIGMA1_1], dt)
                f2, js[joint_el.Z2] = lugre(js[joint_el.Z2], qd2, jp[joint_el.FC2], jp[joint_el.FS2], jp[joint_el.VS],
                                            jp[joint_el.SIGMA0_2], jp[joint_el.SIGMA1_2], dt)
                e1 += f1
                e2 += f2
                qd1 += (w11 * e1 + w12 * e2) * dt
                qd2 += (w12 * e1 + w22 * e2) * dt
            else:
                v1 = qd1 + (w11 * e1 + w12 * e2) * dt
                v2 = qd2 + (w12 * e1 + w22 * e2) * dt
                qd1, qd2 = rigid_friction(jp, qd1, qd2, v1, v2, w11, w12, w22, dt)
        else:
            qdd1 = (m22 * e1 - M12 * e2) / det
            qdd2 = (M11 * e2 - M12 * e1) / det
            qd1 += qdd1 * dt
            qd2 += qdd2 * dt
        q1 += qd1 * dt
        q2 += qd2 * dt
        k += 1

    s[Q1], s[Q2], s[QD1], s[QD2] = q1, q2, qd1, qd2
    s[K] = k
    s[LAST_INDEX] = last_index
    s[FN], s[FT], s[FX], s[FY], s[SN] = Fn, Ft, Fx, Fy, Sn
    s[HS] = hs
    s[S_MM] = s_mm
    s[FN_PEAK] = fn_peak
    s[TAU_D1], s[TAU_D2] = tau_d1, tau_d2


def plant_period_packed(n, tau1, tau2, scan, dscan, q1, q2, qd1, qd2, k, last_index, s_mm, P, X, before, after):
    """plant_period with the state arrays packed in one, X (s, ds, js, ps, noise, ss at XDS0 ...): the compiled
    kernel's entry, whose slices of X are views (numba), so the call unboxes 4 arrays instead of 9. Not for the
    Python reference (a slice of a list is a copy): it calls plant_period with the arrays themselves."""
    plant_period(n, tau1, tau2, scan, dscan, q1, q2, qd1, qd2, k, last_index, s_mm, P, X[:XDS0], before, after,
                 X[XDS0:XJS0], X[XJS0:XPS0], X[XSS0:], X[XNOISE0:XSS0], X[XPS0:XNOISE0])


# The elements' switches as the kernel reads them: module constants, set in each variant's copy of the
# functions (variant()), so the compiled kernel of a configuration holds only the branches of the elements
# it turns on (numba drops a branch on a constant before it types it: the ideal plant's kernel is the arm,
# the contact and the cut). The values here are placeholders: call a variant.
WITH_DRIVE = WITH_ELASTIC = WITH_RIGID_FRICTION = WITH_SENSOR = WITH_FORCE_SCALE = WITH_WEAR = False
SWITCH_NAMES = ("WITH_DRIVE", "WITH_ELASTIC", "WITH_RIGID_FRICTION", "WITH_SENSOR", "WITH_FORCE_SCALE", "WITH_WEAR")


def switches(P) -> tuple[bool, ...]:
    """The switches (in SWITCH_NAMES' order) of the parameters P (plant.py's PlantModel.params): what the
    configuration turns on."""
    gp, jp, pp = P[GP0:DP0], P[JP0:SP0], P[PP0:N_PARAMS]
    joints_on = gp[JOINTS_ON] != 0.0
    process_on = gp[PROCESS_ON] != 0.0
    elastic = joints_on and jp[joint_el.ELASTIC_ON] != 0.0
    friction = joints_on and jp[joint_el.FRICTION_ON] != 0.0
    return (gp[DRIVE_ON] != 0.0, elastic, friction and not elastic, gp[SENSOR_ON] != 0.0,
            process_on and pp[process_el.FORCE_ON] != 0.0, process_on and pp[process_el.WEAR_ON] != 0.0)


def variant_name(sw: tuple[bool, ...]) -> str:
    """A variant's name: the switches it turns on ('ideal' for none), e.g. 'drive+rigid_friction+sensor'."""
    on = [n.removeprefix("WITH_").lower() for n, v in zip(SWITCH_NAMES, sw, strict=True) if v]
    return "+".join(on) or "ideal"


# every function the kernel runs, for the copies (callees first)
KERNEL_FUNCTIONS = (_shape, sensor_substep, drive_substep, kinetic, stick_slip, lugre, rigid_friction, gear_torque,
                    spring_torques, motor_joint, motor_substep, force_scale, wear, plant_period, plant_period_packed)


def cache_dir() -> Path:
    """Where the compiled kernel is cached: one directory per version of the kernel's code as this process
    imported it (hil_core.ahead.code_fingerprint: not the files on disk, which may have changed since; _copies
    too, whose naming of the copies is part of the code compiled), and in it one per variant (numba's cache
    tells the copies apart by their code, not by their constants)."""
    root = os.environ.get("GRIND_KERNEL_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "grind-hil", "kernel")
    return Path(root) / code_fingerprint((*KERNEL_FUNCTIONS, _copies))


def _copies(sw: tuple[bool, ...], wrap) -> dict:
    """Each kernel function copied with its globals holding the switches sw and, for each function it calls,
    that function's copy; wrap (identity, or numba's njit) applied to each copy.

    Each copy's qualified name carries the variant (plant_period_packed__drive__sensor): numba names a compiled
    function's symbols by module, qualified name, argument types and a counter of the process that compiled it
    (plant_period_packed[abi:v1]), and one process's machine code resolves a symbol by name to the first
    definition loaded. Two variants compiled by two processes (each its first compile) had the same names for
    different code, and a process that loaded or compiled one of them first ran its code for the other too."""
    consts = dict(zip(SWITCH_NAMES, sw, strict=True))
    tag = variant_name(sw).replace("+", "__")
    copies = {}
    for fn in KERNEL_FUNCTIONS:
        g = dict(fn.__globals__)
        g.update(consts)
        f = types.FunctionType(fn.__code__, g, fn.__name__, fn.__defaults__)
        f.__qualname__ = f"{fn.__qualname__}__{tag}"
        copies[fn.__name__] = (f, g)
    wrapped = {name: wrap(f) for name, (f, _) in copies.items()}
    for _, g in copies.values():
        for name, w in wrapped.items():
            if name in g:
                g[name] = w
    return wrapped


_python = {}
_compiled = {}


def python_kernel(sw: tuple[bool, ...]):
    """plant_period with the switches sw, as pure Python."""
    if sw not in _python:
        _python[sw] = _copies(sw, lambda f: f)["plant_period"]
    return _python[sw]


def compiled_kernel(sw: tuple[bool, ...]):
    """plant_period_packed with the switches sw, compiled (ImportError when it cannot be: numba missing, and no
    module built ahead of time); once per process and variant. The variant's ahead-of-time module when
    build_ahead() made one (its import needs no numba: a warm start imports a shared library), else numba's
    JIT with its disk cache: only what the variant calls is compiled (numba compiles a function at its first
    call, or when a compiled caller is typed)."""
    if sw in _compiled:
        return _compiled[sw]
    aot = _load_ahead(sw)
    if aot is not None:
        _compiled[sw] = aot
        return aot
    import numba

    numba.config.CACHE_DIR = str(cache_dir() / variant_name(sw))  # read as each dispatcher sets up its cache
    _compiled[sw] = _copies(sw, numba.njit(cache=True))["plant_period_packed"]
    return _compiled[sw]


def how_compiled(fn) -> str:
    """'ahead of time' (a module build_ahead() made) or 'numba JIT', for a compiled kernel's start line."""
    return "numba JIT" if hasattr(fn, "signatures") else "ahead of time"


# plant_period_packed's argument types, for the ahead-of-time build: n, k and last_index integers, arrays float64
_F = "f8[::1]"
AHEAD_SIGNATURE = f"void(i8, f8, f8, f8, f8, f8, f8, f8, f8, i8, i8, f8, {', '.join([_F] * 4)})"


def _ahead_name(sw: tuple[bool, ...]) -> str:
    """The ahead-of-time module's name (an identifier): the switches as bits."""
    return "plant_kernel_" + "".join("1" if v else "0" for v in sw)


def _load_ahead(sw: tuple[bool, ...]):
    """The variant's plant_period from its ahead-of-time module in the cache, or None where none is built."""
    mod = load_extension(cache_dir() / "aot", _ahead_name(sw))
    return None if mod is None else getattr(mod, "plant_period_packed", None)


def build_ahead(sw: tuple[bool, ...]) -> Path:
    """Compile the variant ahead of time (numba.pycc: a C extension module in the cache, the same typed code
    as the JIT's) so that a plant with this set of elements starts without importing numba. Needs numba and
    a C compiler; scripts/setup.sh builds those of the shipped presets."""
    import warnings

    import numba
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", numba.NumbaPendingDeprecationWarning)  # pycc: announced, not gone
        from numba.pycc import CC

        fns = _copies(sw, lambda f: f if f.__name__ == "plant_period_packed" else numba.njit(f))
        aot = cache_dir() / "aot"
        cc = CC(_ahead_name(sw))
        cc.verbose = False
        cc.export("plant_period_packed", AHEAD_SIGNATURE)(fns["plant_period_packed"])
        with installing(aot) as build:  # built beside, then moved in whole
            cc.output_dir = str(build)
            cc.compile()
    _compiled.pop(sw, None)
    return aot


@contextmanager
def first_call():
    """Around a process's first call of a compiled variant (its compile, or its load from the disk cache).
    That call loads numba's CPU target, whose numpy registry probes for scipy's BLAS by importing
    scipy.linalg: ~0.45 s of a warm start's ~0.7 s where nothing else has imported scipy. The kernel uses
    no BLAS, so the probe is answered "absent" while the target loads (numba then takes its own loop for
    np.dot of vectors in this process; nothing here uses it). Where scipy.linalg is imported already the
    probe costs nothing and is left alone."""
    name = "scipy.linalg.cython_blas"
    if "scipy.linalg" in sys.modules:
        yield
        return
    sys.modules[name] = None  # an import of it raises ImportError
    try:
        yield
    finally:
        if sys.modules.get(name, 0) is None:
            del sys.modules[name]


def select(kind: str, sw: tuple[bool, ...]):
    """(the kernel function for the switches sw, the kernel actually used, a note when it is not the one
    asked for)."""
    if kind == "python":
        return python_kernel(sw), "python", None
    try:
        return compiled_kernel(sw), "compiled", None
    except ImportError as e:
        note = f"plant.kernel: compiled is not available ({e}); running the pure-Python kernel"
        log.warning("%s", note)
        return python_kernel(sw), "python", note


# the plant presets scripts/setup.sh compiles (configs/plants/): one cached variant each
SHIPPED_PRESETS = (None, "ideal", "industrial", "industrial_harsh")


def warm_cache(presets=SHIPPED_PRESETS, ahead: bool = True) -> list[str]:
    """Compile the kernel's variants for the plant presets (None: no preset, every element off) into the
    disk cache (scripts/setup.sh runs this: the first `grind plant` after an install then loads its variant
    instead of compiling it): numba's JIT cache, and with `ahead` the ahead-of-time module too (where it
    fails, the JIT cache serves). Returns what was built, a line per variant."""
    from hil_core.config_load import config_from_dict
    from plant_emulator.plant import PlantModel

    lines = []
    done = set()
    for preset in presets:
        m = PlantModel.from_config(config_from_dict({"plant": {"kernel": "compiled", "preset": preset}}))
        sw = switches(m.params)
        if sw in done:
            continue
        done.add(sw)
        line = f"{variant_name(sw)}: cached in {cache_dir() / variant_name(sw)}"
        if ahead and _load_ahead(sw) is not None:
            line += f", ahead of time in {cache_dir() / 'aot'} (built before)"
        elif ahead:
            try:
                line += f", ahead of time in {build_ahead(sw)}"
            except Exception as e:  # no C compiler, or numba without pycc: the JIT cache is there
                line += f" (no ahead-of-time module: {type(e).__name__}: {e})"
        lines.append(line)
    return lines


if __name__ == "__main__":
    try:
        for line in warm_cache():
            print(f"plant kernel {line}")
    except ImportError as e:
        print(f"plant kernel: numba is not importable ({e}); the pure-Python kernel will run")
