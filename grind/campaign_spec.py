"""A robustness campaign's spec: the base config, distributions over config keys, the cases each draw runs
on, and pass criteria per metric (see docs/campaigns.md for the format).

Everything here runs on the client before anything is submitted: a spec that names a key that does not
exist, a distribution outside the key's valid range (read from the pydantic model in hil_core/config.py)
or a criterion naming no metric is a ConfigError naming it (the CLI: one line, exit 2).

A draw is a pure function of the spec and its seed: each sampled key gets its own random stream
(numpy PCG64 seeded with (draw seed, crc32 of the key)), so adding a key to the spec leaves the values of
the others unchanged. A draw becomes a list of `KEY=VALUE` overrides (YAML text) on the base config,
exactly what `grind sim BASE --set ...` applies: the worker loads the config through the same path, so the
printed line reruns the draw bit for bit.
"""

from __future__ import annotations

import ast
import copy
import hashlib
import json
import math
import re
import shlex
import typing
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from annotated_types import Ge, Gt, Le, Lt
from pydantic import BaseModel

from hil_core.config import Config, ConfigError
from hil_core.config_load import config_from_text, read_yaml, read_yaml_text
from protocol.registry import schema_fields

# the metrics of a run's first pass (hil_core/metrics.py pass_metrics; tests/test_campaign.py checks the
# list against a simulated run) and two of the run's own
METRICS = (
    "fn_nominal_N", "fn_max_N", "fn_feature_median_N", "fn_feature_min_N", "fn_feature_max_N", "fn_feature_std_N",
    "feature_height_mm", "feature_removed_mm", "feature_remaining_mm", "kn_active_fraction",
    "position_error_max_mm", "fn_overshoot_pct", "gouge_max_mm", "contact_loss_ms",
    # the regulated nominal force and the tare (controller/calibration.py, docs/robust_control.md)
    "first_contact_s", "fn_nominal_settled_N", "fn_nominal_settled_p5_N", "fn_nominal_settled_p95_N",
    "path_height_mm", "feature_removed_vs_allowed", "fn_measured_off_contact_N",
)
RUN_VALUES = ("sim_time_s", "realtime_factor")
# names a criterion may use besides metrics and dotted config keys: derived config values
CONFIG_SHORTHANDS = {
    "F_nmax_N": lambda cfg: cfg.control.F_nmax_N,
    "F_nd_N": lambda cfg: cfg.F_nd_N,
    "hard_force_limit_N": lambda cfg: cfg.hard_force_limit_N,
}
# keys set to the draw's seed unless the spec sets or samples them: each draw its own noise realisation
DRAW_SEED_KEYS = ("plant.sensor.seed",)
DISTRIBUTIONS = ("normal", "uniform", "loguniform", "choice")
SPEC_KEYS = ("name", "base", "plant", "seed", "samples", "set", "vary", "cases", "grid", "criteria")


class SpecError(ConfigError):
    """A bad campaign spec: `key` is the spec's own key path (vary.plant.sensor.noise_std_N)."""


# ---------------------------------------------------------------- YAML values as `--set` text

def yaml_value(v: Any) -> str:
    """A value as YAML text that yaml.safe_load reads back to the identical value (floats repr-exact;
    PyYAML's YAML 1.1 resolver needs a dot and a signed exponent to read `1e-05` as a float)."""
    if isinstance(v, bool) or v is None:
        return {True: "true", False: "false", None: "null"}[v]
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        v = float(v)
        if math.isnan(v):
            return ".nan"
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        s = repr(v)
        if "e" in s:
            mant, exp = s.split("e")
            if "." not in mant:
                mant += ".0"
            if exp[0] not in "+-":
                exp = "+" + exp
            s = f"{mant}e{exp}"
        return s
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(yaml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {yaml_value(x)}" for k, x in v.items()) + "}"
    dumped = yaml.safe_dump(str(v), default_flow_style=True, width=10**9).strip()
    return dumped.removesuffix("...").strip()


# ---------------------------------------------------------------- config keys: the model behind a path

@dataclass
class KeyInfo:
    """What the pydantic model says about one dotted config key."""

    key: str
    kind: str  # "float" | "int" | "bool" | "literal" | "str" | "section" | "tuple" | "list" | "other"
    lo: float = -math.inf  # valid range (inclusive bounds after open bounds are moved inward)
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    literals: tuple = ()
    nullable: bool = False
    # where `--set` must set a whole value rather than this key: a tuple element, or a key inside a
    # section that is null in the base (control.nominal_arm: null means "the plant's arm")
    emit_at: str | None = None

    def range_text(self) -> str:
        lo = "-inf" if self.lo == -math.inf else f"{self.lo:g}"
        hi = "inf" if self.hi == math.inf else f"{self.hi:g}"
        return f"{'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"


def _unwrap(ann) -> tuple[Any, bool]:
    """(the type without Optional / Annotated, nullable)."""
    nullable = False
    while True:
        origin = typing.get_origin(ann)
        if origin is typing.Annotated:
            ann = typing.get_args(ann)[0]
            continue
        if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
            args = [a for a in typing.get_args(ann) if a is not type(None)]
            nullable = nullable or len(args) < len(typing.get_args(ann))
            if len(args) == 1:
                ann = args[0]
                continue
        return ann, nullable


def _constraints(metadata) -> tuple[float, float, bool, bool]:
    lo, hi, lo_open, hi_open = -math.inf, math.inf, False, False
    for m in metadata:
        if isinstance(m, Ge):
            lo, lo_open = float(m.ge), False
        elif isinstance(m, Gt):
            lo, lo_open = float(m.gt), True
        elif isinstance(m, Le):
            hi, hi_open = float(m.le), False
        elif isinstance(m, Lt):
            hi, hi_open = float(m.lt), True
        elif hasattr(m, "metadata"):  # a FieldInfo inside Annotated
            a = _constraints(m.metadata)
            if a[0] != -math.inf:
                lo, lo_open = a[0], a[2]
            if a[1] != math.inf:
                hi, hi_open = a[1], a[3]
    return lo, hi, lo_open, hi_open


def _field_by_name(model: type[BaseModel], name: str):
    fields = schema_fields(model)  # variant sections (control.<law>, transport.<kind>) included
    if name in fields:
        return fields[name]
    for f in fields.values():
        if f.alias == name:
            return f
    return None


def _leaf_info(key: str, ann, metadata, emit_at) -> KeyInfo:
    t, nullable = _unwrap(ann)
    lo, hi, lo_open, hi_open = _constraints(list(metadata) + _annotated_meta(ann))
    info = KeyInfo(key, "other", lo, hi, lo_open, hi_open, nullable=nullable, emit_at=emit_at)
    if t is bool:
        info.kind = "bool"
    elif t is int:
        info.kind = "int"
    elif t is float:
        info.kind = "float"
    elif t is str:
        info.kind = "str"
    elif typing.get_origin(t) is typing.Literal:
        info.kind, info.literals = "literal", typing.get_args(t)
    elif isinstance(t, type) and issubclass(t, BaseModel):
        info.kind = "section"
    elif typing.get_origin(t) is tuple:
        info.kind = "tuple"
    elif typing.get_origin(t) is list:
        info.kind = "list"
    return info


def _annotated_meta(ann) -> list:
    """Constraints carried by Annotated[...] inside Optional (tuple elements, list items)."""
    out = []
    stack = [ann]
    while stack:
        a = stack.pop()
        if typing.get_origin(a) is typing.Annotated:
            out.extend(typing.get_args(a)[1:])
            stack.append(typing.get_args(a)[0])
        elif typing.get_origin(a) in (typing.Union, getattr(__import__("types"), "UnionType", None)):
            stack.extend(typing.get_args(a))
    return out


def key_info(cfg: Config, key: str) -> KeyInfo:
    """Walk `key` (dotted, list/tuple items by index) through the validated config `cfg` and its model."""
    parts = key.split(".")
    obj: Any = cfg
    model: type[BaseModel] | None = type(cfg)
    emit_at = None
    path: list[str] = []
    for depth, p in enumerate(parts):
        last = depth == len(parts) - 1
        where = ".".join(path) or "the config"
        if model is None:
            raise ConfigError(key, f"{where} is not a section")
        f = _field_by_name(model, p)
        if f is None:
            names = ", ".join(fi.alias or n for n, fi in schema_fields(model).items())
            raise ConfigError(key, f"no such config key ({where} has {names})")
        path.append(p)
        name = next(n for n, fi in schema_fields(model).items() if fi is f)
        value = getattr(obj, name) if obj is not None else None
        t, _ = _unwrap(f.annotation)
        if last:
            return _leaf_info(key, f.annotation, f.metadata, emit_at)
        if isinstance(t, type) and issubclass(t, BaseModel):
            if value is None and emit_at is None:
                if ".".join(path) != "control.nominal_arm":
                    raise ConfigError(key, f"{'.'.join(path)} is null here: set it (spec `set:`) to sample inside it")
                emit_at = ".".join(path)  # null = the plant's arm: --set the whole section
            obj, model = value, t
            continue
        origin = typing.get_origin(t)
        if origin is tuple:
            nxt = parts[depth + 1]
            args = typing.get_args(t)
            if not nxt.isdigit() or int(nxt) >= len(args):
                raise ConfigError(key, f"{'.'.join(path)} is a tuple of {len(args)}: index it 0..{len(args) - 1}")
            if depth + 1 != len(parts) - 1:
                raise ConfigError(key, f"{'.'.join(path)}.{nxt} is not a section")
            if value is None and obj is not None:
                raise ConfigError(key, f"{'.'.join(path)} is null here: set it (spec `set:`) to sample an element")
            if emit_at is None:
                emit_at = ".".join(path)
            return _leaf_info(key, args[int(nxt)], (), emit_at)
        if origin is list:
            nxt = parts[depth + 1]
            items = value or []
            if not nxt.isdigit() or int(nxt) >= len(items):
                raise ConfigError(key, f"{'.'.join(path)} has {len(items)} item(s) in this case: no index {nxt}")
            item = items[int(nxt)]
            path.append(nxt)
            rest = ".".join(parts[depth + 2:])
            if not rest:
                return KeyInfo(key, "section", emit_at=emit_at)
            sub = key_info_model(item, rest, key)
            sub.emit_at = emit_at or (sub.emit_at and f"{'.'.join(path)}.{sub.emit_at}")
            return sub
        raise ConfigError(key, f"{'.'.join(path)} is a value, not a section")
    raise ConfigError(key, "empty key")


def key_info_model(obj: BaseModel, rest: str, full_key: str) -> KeyInfo:
    """key_info inside a list item (a workpiece feature): the item's own model."""
    try:
        info = key_info(obj, rest)  # type: ignore[arg-type]
    except ConfigError as e:
        raise ConfigError(full_key, e.message) from None
    info.key = full_key
    return info


# ---------------------------------------------------------------- distributions

@dataclass
class Distribution:
    key: str
    name: str  # normal | uniform | loguniform | choice
    args: tuple
    info: KeyInfo | None = None

    def text(self) -> str:
        if self.name == "choice":
            return f"choice({yaml_value(list(self.args[0]))})"
        return f"{self.name}({', '.join(f'{a:g}' for a in self.args)})"

    def sample(self, seed: int):
        """This key's value in the draw with `seed` (its own stream: independent of the other keys)."""
        rng = np.random.default_rng([int(seed), zlib.crc32(self.key.encode())])
        if self.name == "choice":
            values = self.args[0]
            return copy.deepcopy(values[int(rng.integers(len(values)))])
        info = self.info
        if self.name == "normal":
            x = float(rng.normal(self.args[0], self.args[1]))
        elif self.name == "uniform":
            if info is not None and info.kind == "int":
                return int(rng.integers(math.ceil(self.args[0]), math.floor(self.args[1]) + 1))
            x = float(rng.uniform(self.args[0], self.args[1]))
        else:  # loguniform
            x = float(math.exp(rng.uniform(math.log(self.args[0]), math.log(self.args[1]))))
        return clip_to_range(x, info)


def clip_to_range(x: float, info: KeyInfo | None):
    """Clip to the key's valid range (an open bound: the nearest value inside it); int keys round."""
    if info is None:
        return x
    lo = float(np.nextafter(info.lo, math.inf)) if info.lo_open else info.lo
    hi = float(np.nextafter(info.hi, -math.inf)) if info.hi_open else info.hi
    if info.kind == "int":
        lo_i = math.floor(info.lo) + 1 if info.lo_open else math.ceil(info.lo) if math.isfinite(info.lo) else None
        hi_i = math.ceil(info.hi) - 1 if info.hi_open else math.floor(info.hi) if math.isfinite(info.hi) else None
        v = int(round(x))
        if lo_i is not None:
            v = max(v, lo_i)
        if hi_i is not None:
            v = min(v, hi_i)
        return v
    return min(max(x, lo), hi)


_DIST_RE = re.compile(r"^\s*([A-Za-z_]\w*)\s*\((.*)\)\s*$", re.S)


def _unbalanced_hint(raw: Any) -> str:
    """A value cut short at a comma (`{key: uniform(0, 1)}`: YAML's flow style ends the value there): why."""
    if not (isinstance(raw, str) and raw.count("(") != raw.count(")")):
        return ""
    name = raw.split("(", 1)[0].strip() or "uniform"
    return (f" (an unbalanced parenthesis: in a YAML flow mapping {{key: value, ...}} a comma ends the value; "
            f"quote it: '{name}(0, 1)')")


def parse_distribution(key: str, raw: Any, where: str) -> Distribution:
    """`normal(mu, sigma)` / `uniform(a, b)` / `loguniform(a, b)` / `choice([v1, v2, ...])`, or the
    same as a mapping ({normal: [mu, sigma]}); arguments are YAML (no code is evaluated)."""
    if isinstance(raw, dict) and len(raw) == 1:
        name, args = next(iter(raw.items()))
        args = args if isinstance(args, list) else [args]
        if name == "choice" and not (len(args) == 1 and isinstance(args[0], list)):
            args = [args]
    elif isinstance(raw, str) and (m := _DIST_RE.match(raw)):
        name = m.group(1)
        try:
            args = yaml.safe_load("[" + m.group(2) + "]")
        except yaml.YAMLError:
            raise SpecError(where, f"cannot read the arguments of {raw!r}") from None
    else:
        raise SpecError(where, f"expected one of {', '.join(d + '(...)' for d in DISTRIBUTIONS)}, got {raw!r}"
                        + _unbalanced_hint(raw))
    if name not in DISTRIBUTIONS:
        raise SpecError(where, f"unknown distribution {name!r} (one of {', '.join(DISTRIBUTIONS)})")
    if name == "choice":
        if len(args) != 1 or not isinstance(args[0], list) or not args[0]:
            raise SpecError(where, "choice takes one non-empty list: choice([a, b, ...])")
        return Distribution(key, name, (args[0],))
    args = [_number(a) for a in args]  # YAML 1.1 reads 1e4 (no dot) as text
    if len(args) != 2 or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args):
        raise SpecError(where, f"{name} takes two numbers, got {raw!r}")
    a, b = float(args[0]), float(args[1])
    if name == "normal" and not b > 0:
        raise SpecError(where, f"normal(mu, sigma) needs sigma > 0, got {b:g}")
    if name in ("uniform", "loguniform") and not b > a:
        raise SpecError(where, f"{name}(a, b) needs b > a, got {a:g}, {b:g}")
    if name == "loguniform" and not a > 0:
        raise SpecError(where, f"loguniform(a, b) needs a > 0, got {a:g}")
    return Distribution(key, name, (a, b))


def _number(a):
    if isinstance(a, str):
        try:
            return float(a)
        except ValueError:
            return a
    return a


def check_distribution_range(d: Distribution, info: KeyInfo, where: str) -> None:
    """A numeric distribution on a numeric key, inside the key's range: uniform/loguniform bounds within
    it, a normal's mean within it (its tails are clipped)."""
    if d.name == "choice":
        return
    if info.kind not in ("float", "int"):
        what = f"one of {', '.join(map(str, info.literals))}" if info.kind == "literal" else f"a {info.kind}"
        raise SpecError(where, f"{d.name} needs a numeric key, this one is {what}: use choice([...])")

    def inside(x):
        return (x > info.lo if info.lo_open else x >= info.lo) and (x < info.hi if info.hi_open else x <= info.hi)

    pts = (d.args[0],) if d.name == "normal" else d.args
    for x in pts:
        if not inside(x):
            what = "mean" if d.name == "normal" else "bound"
            raise SpecError(where, f"{d.text()} is outside the key's valid range {info.range_text()} "
                            f"({what} {x:g})")


# ---------------------------------------------------------------- criteria

_CMP = {ast.Lt: "<", ast.LtE: "<=", ast.Gt: ">", ast.GtE: ">=", ast.Eq: "==", ast.NotEq: "!="}
_BIN = {ast.Add: "+", ast.Sub: "-", ast.Mult: "*", ast.Div: "/", ast.Pow: "**"}
_FUNCS = {"abs": abs, "min": min, "max": max}


class _Unknown(Exception):
    pass


@dataclass
class Criterion:
    """One pass criterion: a comparison of arithmetic over metrics and config values, read with Python's
    parser into a tree that only these nodes may appear in (numbers, names, dotted config keys, + - * /
    **, abs/min/max, comparisons, and/or/not); nothing is evaluated as code."""

    name: str
    text: str
    tree: ast.Expression
    metrics: tuple[str, ...]
    config_names: tuple[str, ...] = ()

    @classmethod
    def parse(cls, name: str, text: str, where: str) -> Criterion:
        if not isinstance(text, str):
            raise SpecError(where, f"a criterion is an expression such as 'fn_max_N <= 1.03 * F_nmax_N', got {text!r}")
        try:
            tree = ast.parse(text, mode="eval")
        except SyntaxError as e:
            raise SpecError(where, f"cannot parse {text!r}: {e.msg}") from None
        metrics: list[str] = []
        cfg_names: list[str] = []

        def walk(n, top=False):
            if isinstance(n, ast.Compare):
                if not all(type(o) in _CMP for o in n.ops):
                    raise SpecError(where, f"only < <= > >= == != compare in {text!r}")
                for x in [n.left, *n.comparators]:
                    walk(x)
            elif isinstance(n, ast.BoolOp) and isinstance(n.op, (ast.And, ast.Or)):
                for x in n.values:
                    walk(x, top=True)
            elif isinstance(n, ast.UnaryOp) and isinstance(n.op, (ast.USub, ast.UAdd, ast.Not)):
                walk(n.operand)
            elif isinstance(n, ast.BinOp) and type(n.op) in _BIN:
                walk(n.left)
                walk(n.right)
            elif isinstance(n, ast.Call):
                if not isinstance(n.func, ast.Name) or n.func.id not in _FUNCS or n.keywords or not n.args:
                    raise SpecError(where, f"only abs(), min(), max() may be called in {text!r}")
                for x in n.args:
                    walk(x)
            elif isinstance(n, ast.Constant) and isinstance(n.value, (int, float)) and not isinstance(n.value, bool):
                pass
            elif isinstance(n, ast.Name):
                if n.id in METRICS or n.id in RUN_VALUES:
                    metrics.append(n.id)
                elif n.id in CONFIG_SHORTHANDS:
                    cfg_names.append(n.id)
                else:
                    raise SpecError(where, f"{n.id!r} in {text!r} is neither a metric ({', '.join(METRICS)}) nor "
                                    f"a config value ({', '.join(CONFIG_SHORTHANDS)} or a dotted key)")
            elif isinstance(n, ast.Attribute):
                cfg_names.append(_dotted(n, where, text))
            else:
                raise SpecError(where, f"{type(n).__name__} is not allowed in a criterion ({text!r})")

        walk(tree.body, top=True)
        if not isinstance(tree.body, (ast.Compare, ast.BoolOp)) and not (
                isinstance(tree.body, ast.UnaryOp) and isinstance(tree.body.op, ast.Not)):
            raise SpecError(where, f"a criterion compares: {text!r} has no comparison")
        if not metrics:
            raise SpecError(where, f"{text!r} names no metric (one of {', '.join(METRICS)})")
        return cls(name, text, tree, tuple(dict.fromkeys(metrics)), tuple(dict.fromkeys(cfg_names)))

    def evaluate(self, values: dict, cfg: Config | None = None) -> bool | None:
        """True / False, or None where a metric it names is undefined for the run (no feature, no flat).
        `values`: the run's metrics and the config values the criterion names (else read from `cfg`)."""
        try:
            return bool(self._eval(self.tree.body, values, cfg))
        except _Unknown:
            return None

    def margin(self, values: dict, cfg: Config | None = None) -> float | None:
        """How far the run is from failing, relative (> 0 fails: (lhs - rhs) / |rhs| for <=)."""
        try:
            return self._margin(self.tree.body, values, cfg)
        except _Unknown:
            return None

    def _margin(self, n, values, cfg) -> float:
        if isinstance(n, ast.BoolOp):
            ms = [self._margin(x, values, cfg) for x in n.values]
            return max(ms) if isinstance(n.op, ast.And) else min(ms)
        if isinstance(n, ast.Compare):
            xs = [self._eval(x, values, cfg) for x in [n.left, *n.comparators]]
            out = -math.inf
            for op, a, b in zip(n.ops, xs[:-1], xs[1:], strict=True):
                scale = max(abs(b), abs(a) * 1e-9, 1e-12)
                if isinstance(op, (ast.Lt, ast.LtE)):
                    m = (a - b) / scale
                elif isinstance(op, (ast.Gt, ast.GtE)):
                    m = (b - a) / scale
                else:
                    ok = _compare(op, a, b)
                    m = -1.0 if ok else 1.0
                out = max(out, m)
            return out
        return -1.0 if self._eval(n, values, cfg) else 1.0

    def _eval(self, n, values, cfg):
        if isinstance(n, ast.Compare):
            xs = [self._eval(x, values, cfg) for x in [n.left, *n.comparators]]
            return all(_compare(op, a, b) for op, a, b in zip(n.ops, xs[:-1], xs[1:], strict=True))
        if isinstance(n, ast.BoolOp):
            rs = [self._eval(x, values, cfg) for x in n.values]
            return all(rs) if isinstance(n.op, ast.And) else any(rs)
        if isinstance(n, ast.UnaryOp):
            v = self._eval(n.operand, values, cfg)
            return (not v) if isinstance(n.op, ast.Not) else (-v if isinstance(n.op, ast.USub) else +v)
        if isinstance(n, ast.BinOp):
            a, b = self._eval(n.left, values, cfg), self._eval(n.right, values, cfg)
            op = type(n.op)
            if op is ast.Div:
                return a / b if b != 0 else math.copysign(math.inf, a) if a else math.nan
            if op is ast.Pow:
                return _power(a, b)
            return {ast.Add: a + b, ast.Sub: a - b, ast.Mult: a * b}[op]
        if isinstance(n, ast.Call):
            return _FUNCS[n.func.id](*(self._eval(x, values, cfg) for x in n.args))
        if isinstance(n, ast.Constant):
            return float(n.value)
        if isinstance(n, (ast.Name, ast.Attribute)):
            name = n.id if isinstance(n, ast.Name) else _dotted(n, "", "")
            if name in values:
                v = values[name]
            elif cfg is not None and name in CONFIG_SHORTHANDS:
                v = CONFIG_SHORTHANDS[name](cfg)
            elif cfg is not None and name not in METRICS and name not in RUN_VALUES:
                v = config_value(cfg, name)
            else:
                v = None
            if v is None or (isinstance(v, float) and math.isnan(v)):
                raise _Unknown
            return float(v)
        raise TypeError(type(n).__name__)

    def rhs_constant(self, cfg: Config | None) -> tuple[str, float] | None:
        """(metric, threshold) where the criterion is `metric <= expr` / `>=` with no metric on the right
        (a threshold line on the report's histograms)."""
        b = self.tree.body
        if (isinstance(b, ast.Compare) and len(b.ops) == 1 and isinstance(b.left, ast.Name)
                and b.left.id in METRICS):
            try:
                return b.left.id, float(self._eval(b.comparators[0], {}, cfg))
            except (_Unknown, TypeError, KeyError, AttributeError, ValueError):
                return None
        return None


def _power(a: float, b: float) -> float:
    """a ** b in floats: an overflow is the infinity of the true result's sign (as a * b overflows); no real
    value (a negative base to a fractional power, 0 to a negative one) leaves the criterion undefined."""
    try:
        return math.pow(a, b)
    except OverflowError:
        return -math.inf if a < 0 and b % 2 == 1 else math.inf
    except ValueError:
        raise _Unknown from None


def _compare(op, a, b) -> bool:
    return {ast.Lt: a < b, ast.LtE: a <= b, ast.Gt: a > b, ast.GtE: a >= b, ast.Eq: a == b,
            ast.NotEq: a != b}[type(op)]


def _dotted(n, where, text) -> str:
    parts = []
    while isinstance(n, ast.Attribute):
        parts.append(n.attr)
        n = n.value
    if not isinstance(n, ast.Name):
        raise SpecError(where, f"only dotted config keys may use '.' in {text!r}")
    parts.append(n.id)
    return ".".join(reversed(parts))


def config_value(cfg: Config, key: str):
    obj: Any = cfg
    for p in key.split("."):
        if isinstance(obj, (list, tuple)):
            obj = obj[int(p)]
        elif isinstance(obj, BaseModel):
            f = _field_by_name(type(obj), p)
            if f is None:
                raise KeyError(key)
            obj = getattr(obj, next(n for n, fi in schema_fields(type(obj)).items() if fi is f))
        else:
            raise KeyError(key)
    return obj


# ---------------------------------------------------------------- the spec

@dataclass
class Case:
    name: str  # e.g. "lump_1mm/law=force_limit"
    overrides: list[str]  # `KEY=VALUE` on the base config (case, then grid point)
    values: dict = field(default_factory=dict)  # the grid point's values, by key


@dataclass
class Spec:
    path: Path
    name: str
    base: Path
    base_text: str
    plant: str | None
    seed: int
    samples: int
    set_overrides: list[str]
    vary: dict[str, Distribution]
    cases: list[Case]
    grid_keys: list[str]
    criteria: list[Criterion]
    base_configs: dict[str, Config]  # per case: the config with no draw applied
    seed_keys: tuple[str, ...] = ()

    def draw_seed(self, draw: int) -> int:
        """Draw i's seed: a pure function of the campaign's seed and i (fits plant.sensor.seed)."""
        return int(np.random.SeedSequence([self.seed, draw]).generate_state(1, np.uint32)[0]) & 0x7FFFFFFF

    def draw_values(self, seed: int) -> dict:
        return {k: d.sample(seed) for k, d in self.vary.items()}

    def draw_overrides(self, case: Case, values: dict, seed: int | None) -> list[str]:
        """The `KEY=VALUE` list that makes the config of (draw, case): fixed sets, the case, the sampled
        values (a tuple element or a key in a null section sets the whole value), the draw's seed."""
        out = list(self.set_overrides) + list(case.overrides)
        whole: dict[str, Any] = {}
        cfg = self.base_configs[case.name]
        for k, v in values.items():
            info = self.vary[k].info
            at = info.emit_at if info is not None else None
            if at is None:
                out.append(f"{k}={yaml_value(v)}")
                continue
            if at not in whole:
                obj = _resolved_value(cfg, at)
                whole[at] = (obj, _plain(obj))
            _set_in(whole[at][1], k[len(at) + 1:].split("."), v)
        for at, (obj, v) in whole.items():
            out.append(f"{at}={yaml_value(_minimal(obj, v))}")
        if seed is not None:
            for k in self.seed_keys:
                out.append(f"{k}={seed}")
        return out

    def load_draw(self, overrides: list[str]) -> Config:
        """The config of a run from its overrides (a row's `overrides` column)."""
        return config_from_text(self.base_text, self.base, overrides)

    def rerun_line(self, overrides: list[str]) -> str:
        base = str(self.base)
        try:
            rel = self.base.relative_to(Path.cwd())
            base = str(rel)
        except ValueError:
            pass
        plant = ""
        if overrides and overrides[0].startswith("plant.preset=") and self.plant is not None:
            plant = f" --plant {shlex.quote(overrides[0].split('=', 1)[1])}"  # the same as --set plant.preset=
            overrides = overrides[1:]
        return "grind sim " + shlex.quote(base) + plant + "".join(
            f" --set {shlex.quote(o)}" for o in overrides) + " --out runs/rerun"

    def identity_hash(self) -> str:
        """What the rows depend on (not the criteria: re-judging rows with new criteria is a resume)."""
        blob = json.dumps({"base": self.base_text, "plant": self.plant, "seed": self.seed,
                           "set": self.set_overrides, "vary": {k: d.text() for k, d in self.vary.items()},
                           "cases": [(c.name, c.overrides) for c in self.cases]}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _minimal(obj, d):
    """A section's plain data without the keys at their defaults (what `--set SECTION={...}` must say)."""
    if not isinstance(obj, BaseModel) or not isinstance(d, dict):
        return d
    try:
        defaults = type(obj)().model_dump(mode="json", by_alias=True)
    except ValueError:  # a section with required keys: say everything
        return d
    return {k: x for k, x in d.items() if defaults.get(k, object()) != x}


def _plain(v):
    if isinstance(v, BaseModel):
        return v.model_dump(mode="json", by_alias=True)
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    if isinstance(v, list):
        return [_plain(x) for x in v]
    return v


def _resolved_value(cfg: Config, at: str):
    """The value at `at` as the base resolves it; control.nominal_arm null means the plant's arm."""
    if (at == "control.nominal_arm" or at.startswith("control.nominal_arm.")) and cfg.control.nominal_arm is None:
        rest = at[len("control.nominal_arm"):].lstrip(".")
        return config_value(cfg.arm, rest) if rest else cfg.arm
    return config_value(cfg, at)


def _set_in(node, parts: list[str], v) -> None:
    for i, p in enumerate(parts):
        key: Any = int(p) if isinstance(node, list) else p
        if i == len(parts) - 1:
            node[key] = v
        else:
            node = node[key]


def _override_text(key: str, value: Any) -> str:
    return f"{key}={yaml_value(value)}"


def _mapping(raw, where: str) -> dict:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise SpecError(where, f"expected a mapping, got {type(raw).__name__}")
    return raw


def load_spec(path: str | Path) -> Spec:
    path = Path(path)
    return spec_from_dict(read_yaml(path, "<file>", SpecError), path)


def spec_from_dict(raw: Any, path: Path) -> Spec:
    if not isinstance(raw, dict):
        raise SpecError("<root>", "a campaign spec is a YAML mapping")
    for k in raw:
        if k not in SPEC_KEYS:
            raise SpecError(str(k), f"unknown spec key (one of {', '.join(SPEC_KEYS)})")
    if "base" not in raw:
        raise SpecError("base", "required: the base config file (relative to the spec)")
    base = Path(str(raw["base"]))
    if not base.is_absolute():
        base = (path.parent / base).resolve()
    base_text = read_yaml_text(base, "base", SpecError)
    plant = raw.get("plant")
    if plant is not None:
        if not isinstance(plant, str) or not plant:
            raise SpecError("plant", f"a plant preset name (ideal, industrial) or a path, got {plant!r}")
        if _field_by_name(type(Config().plant), "preset") is None:
            raise SpecError("plant", "plant presets are not available in this build")
    seed = raw.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise SpecError("seed", f"a non-negative integer, got {seed!r}")
    samples = raw.get("samples", 100)
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        raise SpecError("samples", f"a positive integer, got {samples!r}")

    # the plant preset first (the config's own plant keys and the spec's win over it, as with --plant)
    set_overrides = [_override_text("plant.preset", plant)] if plant is not None else []
    set_overrides += [_override_text(str(k), v) for k, v in _mapping(raw.get("set"), "set").items()]
    try:
        base_cfg = config_from_text(base_text, base, set_overrides)
    except ConfigError as e:
        where = ("plant" if e.key == "plant.preset" and plant is not None else f"set.{e.key}"
                 if any(o.startswith(e.key + "=") for o in set_overrides) else f"base: {e.key}")
        raise SpecError(where, e.message) from None

    # cases x grid
    raw_cases = _mapping(raw.get("cases"), "cases") or {"base": {}}
    grid = _mapping(raw.get("grid"), "grid")
    grid_keys = [str(k) for k in grid]
    for k, vals in grid.items():
        if not isinstance(vals, list) or not vals:
            raise SpecError(f"grid.{k}", "a non-empty list of values")
    points: list[dict] = [{}]
    for k, vals in grid.items():
        points = [{**p, str(k): v} for p in points for v in vals]
    cases: list[Case] = []
    base_configs: dict[str, Config] = {}
    for cname, cov in raw_cases.items():
        cov = _mapping(cov, f"cases.{cname}")
        c_over = [_override_text(str(k), v) for k, v in cov.items()]
        for p in points:
            g_over = [_override_text(k, v) for k, v in p.items()]
            label = [] if (cname == "base" and p and len(raw_cases) == 1) else [str(cname)]
            label += [f"{k.rsplit('.', 1)[-1]}={yaml_value(v)}" for k, v in p.items()]
            case = Case("/".join(label), c_over + g_over, dict(p))
            try:
                base_configs[case.name] = config_from_text(base_text, base, set_overrides + case.overrides)
            except ConfigError as e:
                gk = next((k for k in p if e.key == k or e.key.startswith(k + ".")), None)
                where = f"grid.{gk}" if gk else f"cases.{cname}.{e.key}"
                raise SpecError(where, e.message) from None
            cases.append(case)

    # distributions: the key exists in every case, the distribution fits its range, every choice loads
    vary: dict[str, Distribution] = {}
    for k, rd in _mapping(raw.get("vary"), "vary").items():
        k = str(k)
        where = f"vary.{k}"
        if k in grid_keys:
            raise SpecError(where, "is a grid key too: sample it or grid it")
        d = parse_distribution(k, rd, where)
        for case in cases:
            try:
                info = key_info(base_configs[case.name], k)
            except ConfigError as e:
                raise SpecError(where, e.message) from None
            if info.kind in ("section", "list", "tuple") and d.name != "choice":
                raise SpecError(where, f"{k} is a {info.kind}: sample one of its values, or use choice([...])")
            check_distribution_range(d, info, where)
            d.info = info
        vary[k] = d

    crit_raw = _mapping(raw.get("criteria"), "criteria")
    criteria = [Criterion.parse(str(n), t, f"criteria.{n}") for n, t in crit_raw.items()]
    for c in criteria:
        for name in c.config_names:
            if name in CONFIG_SHORTHANDS:
                continue
            try:
                key_info(base_cfg, name)
            except ConfigError as e:
                raise SpecError(f"criteria.{c.name}", f"{name}: {e.message}") from None

    seed_keys = tuple(k for k in DRAW_SEED_KEYS if k not in vary and not any(
        o.startswith(k + "=") for o in set_overrides))
    spec = Spec(path=path, name=str(raw.get("name", path.stem)), base=base, base_text=base_text, plant=plant,
                seed=seed, samples=samples, set_overrides=set_overrides, vary=vary, cases=cases,
                grid_keys=grid_keys, criteria=criteria, base_configs=base_configs,
                seed_keys=seed_keys if vary else ())
    # every choice value and both ends of every range load (so a bad value fails here, not on a worker)
    for k, d in vary.items():
        probes = d.args[0] if d.name == "choice" else ([d.args[0]] if d.name == "normal" else list(d.args))
        for v in probes:
            v = clip_to_range(v, d.info) if d.name != "choice" else v
            for case in cases:
                ov = spec.draw_overrides(case, {k: v}, None)
                try:
                    spec.load_draw(ov)
                except ConfigError as e:
                    raise SpecError(f"vary.{k}", f"value {yaml_value(v)} refused: {e}") from None
    return spec


def config_value_of(cfg: Config, name: str):
    """A config value a criterion names: a shorthand (F_nmax_N) or a dotted key."""
    v = CONFIG_SHORTHANDS[name](cfg) if name in CONFIG_SHORTHANDS else config_value(cfg, name)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
