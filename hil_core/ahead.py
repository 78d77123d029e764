"""The compiled kernels' cache: loading a C extension module built ahead of time (numba.pycc) from a cache
directory, by path, and the fingerprint of the code that names that directory; for the plant's kernel variants
(plant_emulator/kernel.py) and the paper law's arithmetic (controller/law_kernel.py)."""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import tempfile
import types
from contextlib import contextmanager
from pathlib import Path


def load_extension(directory: Path, name: str):
    """The module `name` built into `directory` (any of this interpreter's extension suffixes), or None where
    none is there."""
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        f = directory / (name + suffix)
        if f.exists():
            spec = importlib.util.spec_from_file_location(name, f)
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            return mod
    return None




@contextmanager
def installing(directory: Path):
    """A fresh directory beside `directory` for a build to write its modules into; when the build is done, each
    file is moved into `directory` (os.replace: a process loading a module meanwhile finds the whole file or
    the one before, never a half-linked one). The build directory is removed whatever happens."""
    directory.mkdir(parents=True, exist_ok=True)
    build = Path(tempfile.mkdtemp(prefix=".build-", dir=directory.parent))
    try:
        yield build
        for f in build.iterdir():
            os.replace(f, directory / f.name)
    finally:
        shutil.rmtree(build, ignore_errors=True)


_PLAIN = (bool, int, float, complex, str, bytes, type(None))


def code_fingerprint(functions) -> str:
    """A hash of the code `functions` compile to, as this process holds it: each function's bytecode, its
    constants and names, and the values of the module-level numbers, strings and tuples it reads (a global, or
    module.NAME), following the Python functions it calls. It names a compiled kernel's cache directory.

    Not a hash of the source files: a process compiles the code it imported, and the files may have changed
    since (an edit or a `git pull` while it starts, a pool's worker forked from a parent that imported the
    older code). Named by the files, that process would store the old code under the new sources' name, and
    every later process would load it. numba's own index does not catch it: its key hashes a function's own
    bytecode only (not its constants, nor the functions it calls, which the compiled caller holds inlined)."""
    h = hashlib.sha256()
    seen = set()
    todo = list(functions)
    while todo:
        fn = todo.pop(0)
        fn = getattr(fn, "py_func", fn)  # a numba dispatcher: the Python function it compiles
        if fn in seen:
            continue
        seen.add(fn)
        # not its module's name: run as a script (python -m plant_emulator.kernel, as setup builds it) the
        # same code is __main__'s
        h.update(f"{fn.__qualname__} {_value(fn.__defaults__, todo)}\n".encode())
        codes = [fn.__code__]
        while codes:
            code = codes.pop(0)
            h.update(code.co_code)
            h.update(repr((code.co_name, code.co_names, code.co_varnames, code.co_freevars, code.co_cellvars,
                           code.co_argcount, code.co_kwonlyargcount, code.co_flags)).encode())
            for c in code.co_consts:
                if isinstance(c, types.CodeType):
                    codes.append(c)
                else:
                    h.update(f"const {_value(c, todo)}\n".encode())
            for name in code.co_names:
                if name.startswith("__") and name.endswith("__"):
                    continue  # an attribute such as f.__name__, not the module's own __name__ (the module's name)
                v = fn.__globals__.get(name)
                if isinstance(v, types.ModuleType):
                    attrs = {a: getattr(v, a) for a in code.co_names if hasattr(v, a)}
                    h.update(f"module {name}={v.__name__}\n".encode())
                    for a, av in attrs.items():
                        h.update(f"{name}.{a}={_value(av, todo)}\n".encode())
                elif name in fn.__globals__:
                    h.update(f"global {name}={_value(v, todo)}\n".encode())
    return h.hexdigest()[:16]


def _value(v, todo: list) -> str:
    """A global's or a constant's part of the fingerprint: a plain value itself, a Python function by name (its
    code is queued in todo), anything else (a builtin such as math.sin, a class, Ellipsis) by its type and name."""
    if isinstance(v, types.FunctionType) or hasattr(v, "py_func"):
        todo.append(v)
        return f"function {getattr(v, '__qualname__', '?')}"
    if hasattr(v, "tobytes") and hasattr(v, "dtype"):  # a numpy array: numba compiles a global one in as a constant
        return f"array {v.dtype} {getattr(v, 'shape', '')} {hashlib.sha256(v.tobytes()).hexdigest()}"
    try:
        return _plain_repr(v)
    except TypeError:
        return f"{type(v).__qualname__} {getattr(v, '__module__', '')}.{getattr(v, '__qualname__', '')}"


def _plain_repr(v) -> str:
    """repr of a plain constant (numbers, strings, and tuples or frozensets of them; a frozenset's members sorted,
    so the text does not depend on the process's hash seed); TypeError for anything else."""
    if isinstance(v, _PLAIN):
        return repr(v)
    if isinstance(v, tuple):
        return "(" + ", ".join(_plain_repr(x) for x in v) + ",)"
    if isinstance(v, frozenset):
        return "frozenset(" + ", ".join(sorted(_plain_repr(x) for x in v)) + ")"
    raise TypeError(type(v).__name__)
