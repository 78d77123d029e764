"""`grind elements [--plant PRESET] [--json]`: the plant's elements (hil_core/plant_elements.py), each with
its keys under plant.<element> (default, range, meaning); with --plant, whether that preset turns it on."""

from __future__ import annotations

import json

from grind.args import add_plant_arg
from grind.laws_cli import print_keys, section_keys
from hil_core.node import ExitCode
from hil_core.plant_elements import ELEMENTS, enabled


def element_listing(plant_cfg=None) -> list[dict]:
    """One entry per registered element: name, description, origin, kernel (has a part in the physics
    kernel), enabled (in plant_cfg; None without one), keys [{key, default, range, description}]."""
    return [{"name": v.name, "description": v.description, "origin": v.origin,
             "kernel": v.hook("params") is not None,
             "enabled": None if plant_cfg is None else enabled(v, getattr(plant_cfg, v.name)),
             "keys": section_keys(f"plant.{v.name}.", v.section)} for v in ELEMENTS]


def cmd_elements(args) -> int:
    plant_cfg = None
    if args.set:  # --plant PRESET (a bad one: ConfigError, exit 2 naming plant.preset)
        from hil_core.config_load import config_from_dict

        plant_cfg = config_from_dict({"plant": {"preset": args.set[-1].split("=", 1)[1]}}).plant
    listing = element_listing(plant_cfg)
    if args.json:
        print(json.dumps({"elements": listing}, indent=2))
        return ExitCode.OK
    for el in listing:
        state = "" if el["enabled"] is None else (" (on)" if el["enabled"] else " (off)")
        print(f"{el['name']}{state}: {el['description']}  [{el['origin']}]")
        print_keys(el["keys"])
    return ExitCode.OK


def register(sub) -> None:
    sp = sub.add_parser("elements", help="the plant's elements, with their config keys")
    add_plant_arg(sp)
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_elements, set=[])
