"""Command-line arguments shared by `grind` and the daemons' entry points (grind/cli.py, grind/live_cli.py)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from hil_core.config import ConfigError


class PlantPreset(argparse.Action):
    """`--plant NAME`: the same as `--set plant.preset=NAME` (configs/plants/NAME.yaml, or a path)."""

    def __call__(self, parser, namespace, value, option_string=None):
        sets = list(getattr(namespace, "set", None) or [])
        namespace.set = sets + [f"plant.preset={value}"]


def add_plant_arg(sp: argparse.ArgumentParser) -> None:
    sp.add_argument("--plant", action=PlantPreset, metavar="PRESET", dest="plant_preset",
                    help="plant preset: ideal | industrial | a YAML path (the same as --set plant.preset=PRESET)")


def make_out_dir(path: str | Path, flag: str = "--out") -> Path:
    """The output directory, created now, before anything runs: one that cannot be (a file of that name, no
    permission) is a usage error naming the option, not a traceback at the end of the run."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(flag, f"{path} is a file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(flag, f"cannot create the directory {path}: {e.strerror}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(flag, f"cannot write into {path}")
    return path
