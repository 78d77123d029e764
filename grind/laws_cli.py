"""`grind laws [--json]`: the control laws installed (built in, or from packages through the "grind.laws"
entry points), each with where it comes from and its keys under control.<law> (default, range, meaning)."""

from __future__ import annotations

import json

from hil_core.laws import LAWS
from hil_core.node import ExitCode


def field_range(info) -> str:
    """A pydantic field's bounds as text, e.g. '> 0, <= 1e+05' (also the configuration reference's)."""
    parts = []
    for m in info.metadata:
        for attr, sym in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
            v = getattr(m, attr, None)
            if v is not None:
                parts.append(f"{sym} {v:g}" if isinstance(v, (int, float)) else f"{sym} {v}")
    return ", ".join(parts)


def section_keys(prefix: str, section) -> list[dict]:
    """A variant's section's keys [{key (prefix + name), default, range, description}] (None: no keys)."""
    if section is None:
        return []
    defaults = section().model_dump(mode="json", by_alias=True)
    keys = []
    for name, info in section.model_fields.items():
        key = info.alias or name
        keys.append({"key": prefix + key, "default": defaults.get(key), "range": field_range(info),
                     "description": info.description or ""})
    return keys


def print_keys(keys: list[dict]) -> None:
    if not keys:
        print("    (no keys of its own)")
    for k in keys:
        rng = f"  [{k['range']}]" if k["range"] else ""
        print(f"    {k['key']} = {json.dumps(k['default'])}{rng}  {k['description']}".rstrip())


def law_listing() -> list[dict]:
    """One entry per registered law: name, description, origin, keys [{key, default, range, description}]."""
    return [{"name": v.name, "description": v.description, "origin": v.origin,
             "keys": section_keys(f"control.{v.name}.", v.section)} for v in LAWS]


def cmd_laws(args) -> int:
    listing = law_listing()
    if args.json:
        print(json.dumps({"laws": listing, "load_errors": LAWS.load_errors}, indent=2))
        return ExitCode.OK
    for law in listing:
        print(f"{law['name']}: {law['description']}  [{law['origin']}]")
        print_keys(law["keys"])
    for name, why in LAWS.load_errors.items():
        print(f"{name}: NOT LOADED ({why})")
    return ExitCode.OK


def register(sub) -> None:
    sp = sub.add_parser("laws", help="the control laws installed, with their config keys")
    sp.add_argument("--json", action="store_true")
    sp.set_defaults(func=cmd_laws)
