"""Command-line arguments shared by `grind` and the daemons' entry points (grind/cli.py, grind/live_cli.py)."""

from __future__ import annotations

import argparse


class PlantPreset(argparse.Action):
    """`--plant NAME`: the same as `--set plant.preset=NAME` (configs/plants/NAME.yaml, or a path)."""

    def __call__(self, parser, namespace, value, option_string=None):
        sets = list(getattr(namespace, "set", None) or [])
        namespace.set = sets + [f"plant.preset={value}"]


def add_plant_arg(sp: argparse.ArgumentParser) -> None:
    sp.add_argument("--plant", action=PlantPreset, metavar="PRESET", dest="plant_preset",
                    help="plant preset: ideal | industrial | a YAML path (the same as --set plant.preset=PRESET)")
