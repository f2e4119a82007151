"""Typed settings: pydantic models whose every field carries its range, and their overrides.

A :class:`Settings` model validates when it is built in code, read from a file or changed by
assignment, and turns pydantic's errors into one :class:`ConfigError` line per problem that
names the source, the dotted key, the value and the valid range::

    train.toml: n_envs = -5 is out of range: must be in [1, 64]

Why pydantic (v2) and not draccus: ranges live on the fields (``Field(ge=1, le=64)``) and are
checked wherever a config comes from, including ``TrainConfig(n_envs=-5)`` in code and
``cfg.n_envs = -5``; draccus checks types only, so the ranges would stay hand-written. The
command line's ``--set key=value`` is :func:`apply_overrides`.

Example::

    from evovla_sb3.training.config import TrainConfig
    from evovla_sb3.settings import apply_overrides
    data = apply_overrides(TrainConfig().to_dict(), ["ppo.learning_rate=3e-4", "n_envs=8"])
    cfg = TrainConfig.from_mapping(data, source="--set")
"""

from __future__ import annotations

import copy
import json
import types
import typing
from collections.abc import Iterable
from typing import Annotated, Any, ClassVar, Literal, get_args, get_origin

import annotated_types
from pydantic import BaseModel, ConfigDict, ValidationError
from pydantic.fields import FieldInfo

from evovla_sb3.errors import InvalidConfigError
from evovla_sb3.loading import MAX_TEXT_CHARS

__all__ = ["ConfigError", "Settings", "apply_overrides", "parse_override"]


class ConfigError(InvalidConfigError):
    """A config with an unknown key, a wrong type or an out-of-range value."""


class Settings(BaseModel):
    """Base of the typed configs: unknown keys refused, types strict, assignments validated."""

    # str_max_length: no setting is a text of more than a line (names, paths, choices)
    model_config = ConfigDict(
        extra="forbid", strict=True, validate_assignment=True, str_max_length=MAX_TEXT_CHARS
    )

    #: what a problem is called in messages without a source
    _what: ClassVar[str] = "config"

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as err:
            raise ConfigError(describe(err, type(self), None)) from None

    # pydantic calls a custom __init__ for nested tables too, which would lose their errors'
    # location; marked as the base one, nested tables validate inside the outer model
    __init__.__pydantic_base_init__ = True  # type: ignore[attr-defined]

    def __setattr__(self, name: str, value: Any) -> None:
        try:
            super().__setattr__(name, value)
        except ValidationError as err:
            raise ConfigError(describe(err, type(self), None)) from None

    @classmethod
    def from_mapping(cls, data: Any, source: str | None = None):
        """Validate ``data`` (a mapping, e.g. read from ``source``) into this model."""
        if not isinstance(data, dict):
            where = source or cls._what
            raise ConfigError(f"{where} must hold a table of settings at its top level")
        try:
            return cls.model_validate(data)
        except ValidationError as err:
            raise ConfigError(describe(err, cls, source)) from None

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values, nested models as dicts (the bundles' ``train_config.json``)."""
        return self.model_dump()

    def replace(self, **changes: Any):
        """A validated copy with ``changes`` (``dataclasses.replace`` for settings; pydantic's
        ``model_copy(update=...)`` would skip validation)."""
        try:
            return type(self).model_validate({**dict(self), **changes})
        except ValidationError as err:
            raise ConfigError(describe(err, type(self), None)) from None


# ------------------------------------------------------------------------------- messages
def _field(model: type[BaseModel], loc: tuple) -> FieldInfo | None:
    """The FieldInfo at ``loc`` (nested models followed), or None."""
    info = None
    for part in loc:
        if not (isinstance(model, type) and issubclass(model, BaseModel)):
            return None
        info = model.model_fields.get(part)
        if info is None:
            return None
        model = _unwrap(info.annotation)
    return info


def _unwrap(annotation: Any) -> Any:
    """``X`` of ``X | None`` and of ``Annotated[X, ...]``."""
    if get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in get_args(annotation) if a is not type(None)]
        annotation = args[0] if len(args) == 1 else annotation
    if get_origin(annotation) is Annotated:
        annotation = get_args(annotation)[0]
    return annotation


def _metadata(info: FieldInfo) -> list:
    """The field's constraints, including those inside ``Annotated[X, Field(...)] | None``."""
    found = list(info.metadata)
    for arg in get_args(info.annotation):
        if get_origin(arg) is Annotated:
            for extra in get_args(arg)[1:]:
                found += list(getattr(extra, "metadata", []))
    return found


def range_text(info: FieldInfo | None) -> str:
    """``>= 1``, ``in [16, 256]``, ``in (0, 1)``: the field's numeric range, or ''."""
    if info is None:
        return ""
    low = high = None
    for item in _metadata(info):
        if isinstance(item, annotated_types.Ge):
            low = ("[", item.ge)
        elif isinstance(item, annotated_types.Gt):
            low = ("(", item.gt)
        elif isinstance(item, annotated_types.Le):
            high = ("]", item.le)
        elif isinstance(item, annotated_types.Lt):
            high = (")", item.lt)
    if low and high:
        return f"in {low[0]}{low[1]:g}, {high[1]:g}{high[0]}"
    if low:
        return f"{'>=' if low[0] == '[' else '>'} {low[1]:g}"
    if high:
        return f"{'<=' if high[0] == ']' else '<'} {high[1]:g}"
    return ""


def choices(info: FieldInfo | None) -> tuple:
    """The values of a ``Literal[...]`` field (``X | None`` and ``list[...]`` included), else
    ()."""
    if info is None:
        return ()
    annotation = _unwrap(info.annotation)
    if get_origin(annotation) in (list, tuple):  # list[Literal[...]]: the items' choices
        annotation = _unwrap(get_args(annotation)[0])
    return get_args(annotation) if get_origin(annotation) is Literal else ()


def _problem(model: type[BaseModel], error: dict) -> str:
    loc = tuple(str(p) for p in error["loc"] if not isinstance(p, int))
    key, value, kind = ".".join(loc), error.get("input"), error["type"]
    info = _field(model, loc)
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        return f"{key} = {value} is out of range: must be {range_text(info)}"
    if kind == "literal_error":
        return f"{key} = {value!r}; choose one of {', '.join(map(str, choices(info)))}"
    if kind == "bool_type":
        return f"{key} = {value!r} must be true or false"
    if kind in ("int_type", "int_from_float"):
        return f"{key} = {value!r} must be an integer"
    if kind in ("float_type", "finite_number"):
        return f"{key} = {value!r} must be a finite number"
    if kind in ("string_type", "string_too_short"):
        return f"{key} = {value!r} must be a non-empty string"
    if kind == "string_too_long":
        return f"{key} is {len(value):,} characters long; the limit is {MAX_TEXT_CHARS:,}"
    if kind in ("model_type", "dict_type"):
        return f"{key} must be a table of settings"
    if kind == "value_error":  # our validators write the sentence; a nested table's is placed
        text = str(error["ctx"]["error"]) if "ctx" in error else error["msg"]
        return f"{key}: {text}" if key and not text.startswith(f"{loc[-1]}") else text
    return f"{key} = {value!r}: {error['msg']}"


def describe(err: ValidationError, model: type[BaseModel], source: str | None) -> str:
    """One line for every problem of ``err``: unknown keys grouped by table, then the rest."""
    unknown: dict[tuple, list[str]] = {}
    problems: list[str] = []
    for error in err.errors():
        if error["type"] == "extra_forbidden":
            *parent, name = (str(p) for p in error["loc"])
            unknown.setdefault(tuple(parent), []).append(name)
        else:
            problems.append(_problem(model, error))
    for parent, names in unknown.items():
        table = model
        for part in parent:
            table = _unwrap(table.model_fields[part].annotation)
        where = ".".join(parent)
        valid = sorted(table.model_fields)
        problems.insert(
            0,
            f"{where + ': ' if where else ''}unknown key(s) {sorted(names)}; valid keys: {valid}",
        )
    prefix = f"{source}: " if source else ""
    return prefix + "; ".join(problems)


# ------------------------------------------------------------------------------ overrides
def parse_override(text: str) -> tuple[list[str], Any]:
    """``"ppo.learning_rate=1e-4"`` -> (["ppo", "learning_rate"], 0.0001).

    The value is read as JSON (numbers, ``true``/``false``, ``null``, ``["a", "b"]``,
    ``"quoted"``), and as a plain string when it is not JSON (``device=cuda``).
    """
    key, sep, raw = text.partition("=")
    path = key.strip().split(".")
    if not sep or not all(path):
        raise ConfigError(f"--set {text!r}: write KEY=VALUE, e.g. --set ppo.learning_rate=1e-4")
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = raw
    return path, value


def apply_overrides(data: dict, overrides: Iterable[str]) -> dict:
    """A copy of ``data`` with each ``KEY=VALUE`` of ``overrides`` set (dotted keys nest)."""
    out = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        table = out
        for depth, part in enumerate(path[:-1]):
            table = table.setdefault(part, {})
            if not isinstance(table, dict):
                where = ".".join(path[: depth + 1])
                raise ConfigError(f"--set {text!r}: {where} is a value, not a table of settings")
        table[path[-1]] = value
    return out
