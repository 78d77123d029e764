"""Reading a scenario config: YAML file, `key=value` overrides, validation against the schema
(hil_core/config.py), every problem a ConfigError naming the key (the CLI prints it as one line, exit 2)."""

from __future__ import annotations

from pathlib import Path

import yaml
from pydantic import ValidationError

from hil_core.config import Config, ConfigError, check_semantics

PRESET_DIR = Path(__file__).resolve().parent.parent / "configs" / "plants"


def plant_presets() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def read_text(path: Path) -> str:
    """A config or spec file's text. YAML is UTF-8 (UnicodeDecodeError for anything else, whatever the locale)."""
    return path.read_text(encoding="utf-8")


def read_yaml_text(path: Path, key: str, error: type[ConfigError] = ConfigError) -> str:
    """read_text, a file that cannot be read or is not UTF-8 an `error(key, ...)` (a config, a preset, a campaign
    spec and its base all read so)."""
    try:
        return read_text(path)
    except OSError as e:
        raise error(key, f"cannot read {path}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise error(key, f"{path} is not UTF-8 text (a YAML file?)") from None


def parse_yaml(text: str, path: Path, key: str, error: type[ConfigError] = ConfigError):
    """yaml.safe_load of a file's text, YAML that does not parse an `error(key, ...)` naming the file."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise error(key, f"{path} is not valid YAML: {str(e).splitlines()[0]}") from None


def read_yaml(path: Path, key: str, error: type[ConfigError] = ConfigError):
    """A YAML file's content: read_yaml_text, then parse_yaml."""
    return parse_yaml(read_yaml_text(path, key, error), path, key, error)


def _merge(base: dict, over: dict) -> dict:
    """`over` on top of `base`, mappings merged key by key (over wins)."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _apply_plant_preset(data: dict, base_dir: Path | None) -> dict:
    """plant.preset: the preset's plant section under the keys the config's own plant section sets."""
    plant = data.get("plant")
    if not isinstance(plant, dict) or plant.get("preset") is None:
        return data
    name = plant["preset"]
    if not isinstance(name, str) or not name:
        raise ConfigError("plant.preset", f"expected a preset name or a path (got {name!r})")
    if name.endswith((".yaml", ".yml")) or "/" in name:
        path = Path(name) if Path(name).is_absolute() or base_dir is None else base_dir / name
    else:
        path = PRESET_DIR / f"{name}.yaml"
        if not path.is_file():
            raise ConfigError("plant.preset", f"unknown preset {name!r} (known: {', '.join(plant_presets())})")
    preset = read_yaml(path, "plant.preset") or {}
    if not isinstance(preset, dict) or set(preset) - {"plant"} or not isinstance(preset.get("plant", {}), dict):
        raise ConfigError("plant.preset", f"{path}: a preset holds one mapping, `plant:`")
    section = dict(preset.get("plant") or {})
    if "preset" in section:
        raise ConfigError("plant.preset", f"{path}: a preset cannot name another preset")
    return {**data, "plant": _merge(section, plant)}


def _format_validation_error(e: ValidationError) -> ConfigError:
    errors = e.errors()
    # a misspelt key also leaves the key it meant missing: name the misspelling, the cause
    err = next((x for x in errors if x["type"] == "extra_forbidden"), errors[0])
    loc = [str(x) for x in err["loc"]]
    key = ".".join(loc) or "<root>"
    msg = err["msg"]
    if err["type"] == "missing" and err["loc"] and isinstance(err["loc"][-1], int) \
            and isinstance(err.get("input"), list):
        # a fixed-length list (a pair per joint, a point) given too few items: one error per missing item
        missing = [x for x in errors if x["type"] == "missing" and x["loc"][:-1] == err["loc"][:-1]]
        key = ".".join(loc[:-1])
        msg = f"expected {len(err['input']) + len(missing)} items (got {err['input']!r})"
    elif err["type"] == "extra_forbidden":
        msg = "unknown key"
    elif err["type"] == "missing":
        msg = "required key is missing"
    elif "input" in err and err["type"] not in ("missing",):
        msg = f"{msg} (got {err['input']!r})"
    return ConfigError(key, msg)


def _reject_bools_as_numbers(raw, validated, key: str) -> None:
    """pydantic reads true/false as 1/0 (1.0/0.0) for a number key: name the key instead. Walks the YAML as
    given beside the validated config (every section's keys, the variant sections, list items)."""
    if isinstance(raw, bool):
        # only a number key: a key whose own validator reads YAML's off/on (security.mode: off) keeps its value
        if isinstance(validated, (int, float)) and not isinstance(validated, bool):
            kind = "an integer" if isinstance(validated, int) else "a number"
            raise ConfigError(key, f"expected {kind}, got a bool ({raw!r})")
    elif isinstance(raw, dict) and not isinstance(validated, dict):
        for k, v in raw.items():
            if isinstance(k, str) and hasattr(validated, k):
                _reject_bools_as_numbers(v, getattr(validated, k), f"{key}.{k}" if key else k)
    elif isinstance(raw, list) and isinstance(validated, (list, tuple)) and len(raw) == len(validated):
        for i, (r, v) in enumerate(zip(raw, validated, strict=True)):
            _reject_bools_as_numbers(r, v, f"{key}.{i}")


def _config_mapping(data) -> dict:
    """A config's top level as read from YAML: a mapping (an empty file: no key set)."""
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError("<root>", "the config must be a YAML mapping")
    return data


def config_from_dict(data: dict, base_dir: Path | None = None) -> Config:
    data = _config_mapping(data)
    data = _apply_plant_preset(data, base_dir)
    try:
        cfg = Config.model_validate(data)
    except ValidationError as e:
        raise _format_validation_error(e) from None
    _reject_bools_as_numbers(data, cfg, "")
    if base_dir is not None:
        # resolve sampled-profile paths relative to the config file (before the checks, which read them)
        feats = [f.resolved(base_dir) for f in cfg.workpiece.features]
        cfg = cfg.model_copy(update={"workpiece": cfg.workpiece.model_copy(update={"features": feats})})
    check_semantics(cfg)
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


def config_from_text(text: str, path: Path, overrides: list[str] | tuple = ()) -> Config:
    """load_config on a config file's text (a campaign's workers get the base file's text, not the file): `path`
    is where it came from (errors name it, relative paths resolve from its folder)."""
    data = _config_mapping(parse_yaml(text, path, "<file>"))
    for o in overrides:
        apply_override(data, o)
    return config_from_dict(data, base_dir=path.parent)


def load_config(path: str | Path, overrides: list[str] | tuple = ()) -> Config:
    """Read, apply `key=value` overrides, validate. Every problem is a ConfigError naming the key."""
    path = Path(path)
    return config_from_text(read_yaml_text(path, "<file>"), path, overrides)
