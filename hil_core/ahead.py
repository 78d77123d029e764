"""Loading a C extension module built ahead of time (numba.pycc) from a cache directory, by path: the
plant's kernel variants (plant_emulator/kernel.py) and the paper law's arithmetic (controller/law_kernel.py)."""

from __future__ import annotations

import importlib.machinery
import importlib.util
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
