"""Registries of variants: one per kind (control laws, transports, workpiece features, faults), keyed by
the value of the config's discriminator (`control.law`, `transport.kind`, a feature's `kind`).

A variant's module declares, in one `register` call, its name, its pydantic section (the config keys it
owns), its factory (what builds the running thing from the config) and optional hooks (a description,
a plot label, stability analysis, metrics ...; each kind documents the hooks it reads). The config
schema, the dispatch in the code and the tools read the registry; nothing else lists the variants.

Validation looks the registry up when a config is validated, not when the schema classes are defined,
so a variant registered later (a test, a package found through its entry point) is validated exactly
like a built-in one:
  - `name_type()`: a `str` field holding a registered name (replaces a hand-edited Literal);
  - `union()`: a list item whose `kind` picks its section (a discriminated union over the registry);
  - `sections_model()`: one sub-section per variant that has a section, named after it (control.<law>,
    transport.<kind>); `split_sections` takes those keys out of a parent section's data.

Packages add variants through Python entry points: `Registry(kind, entry_points="grind.laws")` loads,
on first lookup, every entry point of that group, after `modules` (the project's own modules that
register the built-in variants from a layer above this one, e.g. controller.law). An entry point names
either a callable, called with the registry (it registers what it brings), or a module that registers
on import. A package that fails to load is logged and skipped (`load_errors`); a config naming its
variant then fails validation naming the key.

This module sits at the bottom of the layering (protocol <- hil_core <- controller / plant_emulator
<- grind) so every layer can declare its variants; it imports nothing of the project.
"""

from __future__ import annotations

import importlib
import logging
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from importlib import metadata
from typing import Annotated, Any, ClassVar

from pydantic import AfterValidator, BaseModel, ConfigDict, ValidationError, create_model, model_validator
from pydantic_core import PydanticCustomError, core_schema

log = logging.getLogger(__name__)


class Section(BaseModel):
    """Base of a variant's config section: unknown keys refused, immutable once validated."""

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


@dataclass(frozen=True)
class Variant:
    name: str
    section: type[BaseModel] | None  # the keys this variant owns (None: it has none)
    factory: Callable[..., Any] | None  # builds the running variant; arguments as the kind documents
    description: str = ""
    hooks: Mapping[str, Any] = field(default_factory=dict)
    origin: str = ""  # the module (or distribution) that registered it
    installed_from: str = ""  # the distribution whose entry point brought it; "" = the project's own (or a test's)

    def hook(self, name: str, default: Any = None) -> Any:
        return self.hooks.get(name, default)

    def keys(self) -> list[str]:
        """The section's keys (aliases where set), for listings."""
        if self.section is None:
            return []
        return [info.alias or n for n, info in self.section.model_fields.items()]


class UnknownVariant(KeyError):
    def __init__(self, kind: str, name: str, known: tuple[str, ...]):
        super().__init__(name)
        self.message = f"unknown {kind} {name!r} (registered: {', '.join(known) or 'none'})"

    def __str__(self) -> str:
        return self.message


class Registry:
    """name -> Variant for one kind of variant, in registration order (built-ins first)."""

    def __init__(self, kind: str, *, entry_points: str | None = None, modules: tuple[str, ...] = (),
                 discriminator: str = "kind"):
        self.kind = kind
        self.entry_point_group = entry_points
        self.modules = modules  # imported on first lookup: where the built-in variants register (a layer up)
        self.discriminator = discriminator
        self._variants: dict[str, Variant] = {}
        self._entry_points_loaded = entry_points is None and not modules
        self._sections_model: tuple[tuple, type[BaseModel]] | None = None
        self.load_errors: dict[str, str] = {}  # entry point name -> why it did not load

    # ---- declaring ------------------------------------------------------------------------------
    def register(self, name: str, *, section: type[BaseModel] | None = None, factory: Callable | None = None,
                 description: str = "", replace: bool = False, origin: str = "", **hooks: Any) -> Variant:
        """Add one variant. A second registration of a name is an error unless `replace` (tests)."""
        if not name.isidentifier():
            raise ValueError(f"{self.kind} name {name!r} must be an identifier (it is a config value and key)")
        if name in self._variants and not replace:
            raise ValueError(f"{self.kind} {name!r} is registered already (by {self._variants[name].origin})")
        if section is not None and not (isinstance(section, type) and issubclass(section, BaseModel)):
            raise TypeError(f"{self.kind} {name!r}: section must be a pydantic model class")
        if not origin:
            origin = getattr(factory, "__module__", "") or getattr(section, "__module__", "")
        v = Variant(name, section, factory, description, dict(hooks), origin)
        self._variants[name] = v
        return v

    def unregister(self, name: str) -> None:
        self._variants.pop(name, None)

    # ---- looking up -----------------------------------------------------------------------------
    def _load_entry_points(self) -> None:
        if self._entry_points_loaded:
            return
        self._entry_points_loaded = True  # once, even if one fails
        for module in self.modules:
            importlib.import_module(module)  # the built-ins: an error here is the project's own, raised
        if self.entry_point_group is None:
            return
        for ep in metadata.entry_points(group=self.entry_point_group):
            if ep.name in self._variants:
                continue
            before = set(self._variants)
            try:
                obj = ep.load()
                if callable(obj):
                    obj(self)
                if ep.name not in self._variants:
                    raise RuntimeError(f"{ep.value} did not register a {self.kind} named {ep.name!r}")
                dist = ep.dist.name if ep.dist is not None else ep.value
                for name in set(self._variants) - before:
                    self._variants[name] = replace(self._variants[name], installed_from=dist)
            except Exception as e:  # a broken package must not take the built-ins down with it
                self.load_errors[ep.name] = f"{type(e).__name__}: {e}"
                log.warning("%s %r from entry point %s not loaded: %s", self.kind, ep.name, ep.value, e)

    def names(self) -> tuple[str, ...]:
        self._load_entry_points()
        return tuple(self._variants)

    def variants(self) -> list[Variant]:
        self._load_entry_points()
        return list(self._variants.values())

    def __iter__(self) -> Iterator[Variant]:
        return iter(self.variants())

    def __contains__(self, name: object) -> bool:
        return name in self.names()

    def get(self, name: str) -> Variant:
        self._load_entry_points()
        try:
            return self._variants[name]
        except KeyError:
            raise UnknownVariant(self.kind, name, tuple(self._variants)) from None

    def for_section(self, section: BaseModel) -> Variant:
        """The variant whose section `section` is an instance of (a validated list item, say)."""
        name = getattr(section, self.discriminator, None)
        if isinstance(name, str) and name in self._variants:
            return self._variants[name]
        for v in self.variants():
            if v.section is not None and type(section) is v.section:
                return v
        raise UnknownVariant(self.kind, type(section).__name__, self.names())

    def check_name(self, name: str) -> str:
        if name not in self.names():
            raise PydanticCustomError("unknown_variant", "{message}", {"message": UnknownVariant(
                self.kind, name, self.names()).message})
        return name

    # ---- schema pieces --------------------------------------------------------------------------
    def name_type(self) -> Any:
        """Type of a field holding a registered name (control.law, transport.kind)."""
        return Annotated[str, AfterValidator(self.check_name)]

    def union(self) -> Any:
        """Type of a list item whose `discriminator` key picks the registered section it validates as."""
        return Annotated[BaseModel, _RegistryUnion(self)]

    def sections_model(self) -> type[BaseModel]:
        """A model with one field per variant that has a section, named after the variant, defaulting to
        the section's defaults. Rebuilt when the registry changed."""
        sig = tuple((v.name, v.section) for v in self.variants() if v.section is not None)
        if self._sections_model is None or self._sections_model[0] != sig:
            fields: dict[str, Any] = {name: (sec, sec()) for name, sec in sig}
            model = create_model(f"{self.kind.title().replace(' ', '')}Sections", __base__=Section, **fields)
            self._sections_model = (sig, model)
        return self._sections_model[1]

    def split_sections(self, data: Any) -> tuple[Any, dict[str, BaseModel]]:
        """(the rest of `data`, {variant name: its validated section}) for a parent section's raw data.
        Errors name the key below the parent (e.g. admittance.kp_m_per_N)."""
        if not isinstance(data, Mapping):
            return data, {}
        model = self.sections_model()
        own = {k: v for k, v in data.items() if k not in model.model_fields}
        given = {k: v for k, v in data.items() if k in model.model_fields}
        sections = model.model_validate(given)
        return own, {name: getattr(sections, name) for name in model.model_fields}


class SectionWithVariants(Section):
    """A config section with, besides its own keys, one sub-section per variant of `variant_registry`
    that has a section, named after the variant (control.<law>, transport.<kind>): validated as that
    variant's section whichever variant is chosen, read as an attribute (cfg.transport.can)."""

    model_config = ConfigDict(extra="allow", frozen=True, populate_by_name=True)
    variant_registry: ClassVar[Registry]

    @model_validator(mode="wrap")
    @classmethod
    def _variant_sections(cls, data: Any, handler: Any) -> Any:
        if isinstance(data, Mapping):
            own, sections = cls.variant_registry.split_sections(data)
            names = set(cls.model_fields) | {i.alias for i in cls.model_fields.values() if i.alias}
            for key, value in own.items():
                if key not in names:
                    raise ValidationError.from_exception_data(
                        cls.__name__, [{"type": "extra_forbidden", "loc": (key,), "input": value}])
            data = {**own, **sections}
        return handler(data)

    def variant_section(self, name: str) -> BaseModel:
        """The sub-section of variant `name` (its defaults if it was registered after this was validated)."""
        section = (self.__pydantic_extra__ or {}).get(name)
        return section if section is not None else self.variant_registry.get(name).section()


class _RegistryUnion:
    """Validate a mapping as the section its discriminator names, looked up at validation time."""

    def __init__(self, registry: Registry):
        self.registry = registry

    def _validate(self, value: Any) -> BaseModel:
        reg = self.registry
        if isinstance(value, BaseModel):
            reg.for_section(value)
            return value
        if not isinstance(value, Mapping):
            raise PydanticCustomError("model_type", "must be a mapping with a {key} key", {"key": reg.discriminator})
        if reg.discriminator not in value:
            raise PydanticCustomError("missing_discriminator", "needs a {key} key (one of: {known})",
                                      {"key": reg.discriminator, "known": ", ".join(reg.names())})
        name = value[reg.discriminator]
        if not isinstance(name, str) or name not in reg.names():
            err = PydanticCustomError("unknown_variant", "{message}", {"message": UnknownVariant(
                reg.kind, str(name), reg.names()).message})
            raise ValidationError.from_exception_data(
                reg.kind, [{"type": err, "loc": (reg.discriminator,), "input": name}])
        section = reg.get(name).section
        if section is None:
            raise PydanticCustomError("unknown_variant", "{kind} {name!r} has no section",
                                      {"kind": reg.kind, "name": name})
        return section.model_validate(value)  # a ValidationError here keeps its key path below the item

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> core_schema.CoreSchema:
        return core_schema.no_info_plain_validator_function(
            self._validate,
            serialization=core_schema.plain_serializer_function_ser_schema(
                lambda v, info: v.model_dump(mode=info.mode, by_alias=info.by_alias), info_arg=True),
        )

    def __get_pydantic_json_schema__(self, schema: Any, handler: Any) -> dict:
        return {"type": "object", "description": f"one of the registered {self.registry.kind}s: "
                + ", ".join(self.registry.names())}


_SECTION_FIELDS: dict[tuple, Any] = {}


def schema_fields(model: type[BaseModel], *, installed: bool = True) -> dict[str, Any]:
    """A section's keys as a schema walker sees them (the config reference, campaign specs): its own fields,
    plus one per variant section of a SectionWithVariants (control.<law>, transport.<kind>), plus the keys of
    a section that merges a registry's sections flat (transport.faults). name -> FieldInfo.
    installed=False leaves out the sections of variants that installed packages brought (entry points)."""
    from pydantic.fields import FieldInfo

    fields = dict(model.model_fields)
    if isinstance(model, type) and issubclass(model, SectionWithVariants):
        for v in model.variant_registry.variants():
            if not installed and v.installed_from:
                continue
            if v.section is not None and v.name not in fields:
                key = (model, v.name, v.section)
                if key not in _SECTION_FIELDS:  # one FieldInfo per section: callers compare them by identity
                    _SECTION_FIELDS[key] = FieldInfo(annotation=v.section, default=v.section())
                fields[v.name] = _SECTION_FIELDS[key]
    for v in getattr(model, "merged_registry", ()):
        fields.update(v.section.model_fields)
    return fields


def resolve_hook(hook: Any) -> Any:
    """A hook given as "module:attribute" (so a variant can name code in a layer above its own without
    importing it, e.g. a law's analysis in grind.analyze) imported now; any other value as it is."""
    if isinstance(hook, str) and ":" in hook:
        module, _, attr = hook.partition(":")
        obj = importlib.import_module(module)
        for part in attr.split("."):
            obj = getattr(obj, part)
        return obj
    return hook
