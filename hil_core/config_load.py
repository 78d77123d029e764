"""Reading a scenario config: YAML file, `key=value` overrides, validation against the schema
(hil_core/config.py), every problem a ConfigError naming the key (the CLI prints it as one line, exit 2)."""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import ValidationError

from hil_core.config import Config, ConfigError, check_semantics


def _format_validation_error(e: ValidationError) -> ConfigError:
    err = e.errors()[0]
    loc = [str(x) for x in err["loc"]]
    key = ".".join(loc) or "<root>"
    msg = err["msg"]
    if err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] == "missing":
        msg = "required key is missing"
    elif "input" in err and err["type"] not in ("missing",):
        msg = f"{msg} (got {err['input']!r})"
    return ConfigError(key, msg)


def config_from_dict(data: dict, base_dir: Path | None = None) -> Config:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("<root>", "the config must be a YAML mapping")
    try:
        cfg = Config.model_validate(data)
    except ValidationError as e:
        raise _format_validation_error(e) from None
    check_semantics(cfg)
    if base_dir is not None:
        # resolve sampled-profile paths relative to the config file
        feats = [f.resolved(base_dir) for f in cfg.workpiece.features]
        cfg = cfg.model_copy(update={"workpiece": cfg.workpiece.model_copy(update={"features": feats})})
    return cfg


def apply_override(data: dict, assignment: str) -> None:
    """`a.b.c=value` (value parsed as YAML; list items by index, e.g. features.0.height_mm) into `data`."""
    if "=" not in assignment:
        raise ConfigError(assignment, "an override must look like key.path=value")
    key, raw = assignment.split("=", 1)
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError:
        raise ConfigError(key, f"cannot parse value {raw!r}") from None
    node = data
    parts = key.split(".")
    for depth, p in enumerate(parts):
        last = depth == len(parts) - 1
        if isinstance(node, list):
            if not p.isdigit() or int(p) >= len(node):
                raise ConfigError(key, f"{p!r} is not an index of a list of {len(node)}")
            p = int(p)
        elif not isinstance(node, dict):
            raise ConfigError(key, f"{parts[depth - 1]} is not a section")
        elif not last and node.get(p) is None:
            node[p] = {}
        if last:
            node[p] = value
        else:
            node = node[p]


def load_config(path: str | Path, overrides: list[str] | tuple = ()) -> Config:
    """Read, apply `key=value` overrides, validate. Every problem is a ConfigError naming the key."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError("<file>", f"cannot read {path}: {e.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise ConfigError("<file>", f"{path} is not valid YAML: {str(e).splitlines()[0]}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("<root>", "the config must be a YAML mapping")
    for o in overrides:
        apply_override(data, o)
    return config_from_dict(data, base_dir=path.parent)
