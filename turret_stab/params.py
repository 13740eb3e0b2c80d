"""Typed, validated parameter tables.

Every configurable component (friction model, hull profile, observer, ...) declares its
parameters as a frozen dataclass whose fields are made with :func:`param`. :func:`build`
turns one TOML table into such a dataclass, collecting every problem as a one-line
``field: what is wrong (got X, expected Y)`` message instead of stopping at the first.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import types
import typing
from typing import Any

from .errors import short_repr

_MISSING = dataclasses.MISSING

MAX_ITEMS = 1000
"""Values an array parameter may hold (a hull profile of 10^6 harmonics took a minute per 0.2 s)."""
MAX_UNKNOWN_KEYS = 50
"""Unknown keys of one table that are reported one by one (with a suggestion); the rest are counted."""


class KeyDoc(typing.NamedTuple):
    """The reference entry of a key that a loader checks by hand rather than through :func:`param` (a study's
    keys, an axis's ``reference``): what :mod:`turret_stab.schema_doc` prints for it."""

    type: str
    """What the value is: "a string", "an integer from 1 to 10000", "a table", ..."""
    default: str
    """The default as TOML text, "required", or "" for none."""
    doc: str
    """What the key means."""
    unit: str = ""
    allowed: str = ""
    """The values accepted, in words (a range, choices)."""


class Registry(dict):
    """Component classes by ``kind``, as selected in one scenario table (``[friction] kind = ...``)."""

    def __init__(self, table: str) -> None:
        super().__init__()
        self.table = table

    def register(self, kind: str):
        """Class decorator: make ``cls`` selectable as ``kind`` (sets ``cls.kind``). A kind is registered
        once: a second class under the same kind (a user model named like a built-in) is refused."""

        def add(cls: type) -> type:
            if kind in self:
                old = self[kind]
                raise ValueError(
                    f"{self.table} kind {kind!r} is already registered by {old.__module__}.{old.__qualname__}; "
                    "choose another name"
                )
            cls.kind = kind
            self[kind] = cls
            return cls

        return add


def param(
    default: Any = _MISSING,
    *,
    unit: str = "",
    doc: str = "",
    gt: float | None = None,
    ge: float | None = None,
    choices: tuple[str, ...] | None = None,
    nonempty: bool = False,
    max_items: int = MAX_ITEMS,
) -> Any:
    """A dataclass field with a unit, a docstring and range checks (``gt``: >, ``ge``: >=; arrays hold at
    most ``max_items`` values)."""
    meta = {
        "unit": unit, "doc": doc, "gt": gt, "ge": ge, "choices": choices, "nonempty": nonempty, "max_items": max_items,
    }  # fmt: skip
    if isinstance(default, list):
        default = tuple(default)
    return dataclasses.field(default=default, metadata=meta)


class Problems:
    """Collects validation messages, each prefixed with where it was found."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def add(self, where: str, what: str) -> None:
        self.messages.append(f"{where}: {what}" if where else what)

    def __bool__(self) -> bool:
        return bool(self.messages)


def _describe(tp: Any) -> str:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return f"{_describe(args[0])} (or no value)"
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is str:
        return "a string"
    if tp is bool:
        return "true or false"
    if typing.get_origin(tp) is tuple:
        return "an array of numbers"
    return getattr(tp, "__name__", str(tp))


def is_number(value: Any) -> bool:
    """An int or a float, not a bool (TOML's numbers)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_finite_number(value: Any) -> bool:
    """A number that is neither infinite nor NaN."""
    return is_number(value) and math.isfinite(value)


def _convert(tp: Any, value: Any) -> tuple[bool, Any]:
    """Convert a TOML value to ``tp``; returns (ok, converted)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _convert(args[0], value)
    if tp is float:
        return (True, float(value)) if is_number(value) else (False, None)
    if tp is int:
        return (True, value) if isinstance(value, int) and not isinstance(value, bool) else (False, None)
    if tp is str or tp is bool:
        return (True, value) if isinstance(value, tp) else (False, None)
    if origin is tuple:
        if isinstance(value, list) and all(is_number(v) for v in value):
            return True, tuple(float(v) for v in value)
        return False, None
    raise TypeError(f"unsupported parameter type {tp!r}")


def _check_range(where: str, meta: dict, value: Any, problems: Problems) -> None:
    values = value if isinstance(value, tuple) else (value,)
    unit = f" {meta['unit']}" if meta.get("unit") else ""
    if meta.get("nonempty") and isinstance(value, tuple) and not value:
        problems.add(where, "must not be empty (got [], expected at least one value)")
    if isinstance(value, tuple) and len(value) > meta.get("max_items", MAX_ITEMS):
        problems.add(where, f"too many values (got {len(value)}, expected at most {meta.get('max_items', MAX_ITEMS)})")
        return
    for v in values:
        if isinstance(v, float) and not math.isfinite(v):
            problems.add(where, f"must be finite (got {v!r}, expected a finite number)")
            return
        if meta.get("gt") is not None and not v > meta["gt"]:
            problems.add(where, f"out of range (got {v!r}, expected > {meta['gt']}{unit})")
            return
        if meta.get("ge") is not None and not v >= meta["ge"]:
            problems.add(where, f"out of range (got {v!r}, expected >= {meta['ge']}{unit})")
            return
    choices = meta.get("choices")
    if choices and value not in choices:
        near = difflib.get_close_matches(str(value), choices, n=1, cutoff=0.5)
        hint = f"; did you mean {near[0]!r}?" if near else ""
        problems.add(where, f"unknown value (got {short_repr(value)}, expected one of {', '.join(choices)}){hint}")


@functools.cache
def type_hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints(cls)``, once per class (a study's parse validates thousands of objects)."""
    return typing.get_type_hints(cls)


def build(
    cls: type, table: Any, where: str, problems: Problems, skip: tuple[str, ...] = (), also_known: tuple[str, ...] = ()
) -> Any:
    """Build dataclass ``cls`` from TOML ``table``; returns None if anything was wrong.

    ``where`` prefixes messages (``"file.toml: friction"``); keys in ``skip`` are ignored
    (handled by the caller, e.g. ``kind``); ``also_known`` are other valid keys at this level
    (handled elsewhere), listed in messages and suggestions.
    """
    if not isinstance(table, dict):
        problems.add(where, f"must be a table (got {type(table).__name__}, expected a table)")
        return None
    hints = type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    before = len(problems.messages)
    unknown = [key for key in table if key not in skip and key not in fields]
    for key in unknown[:MAX_UNKNOWN_KEYS]:
        known = [*fields, *also_known]
        missing = [f for f in known if f not in table]  # a typo most likely stands for a key not given
        near = difflib.get_close_matches(key, missing, n=1, cutoff=0.5) or difflib.get_close_matches(
            key, known, n=1, cutoff=0.5
        )
        hint = f"; did you mean '{near[0]}'?" if near else ""
        problems.add(f"{where}.{key}" if where else key, f"unknown key (expected one of {', '.join(known)}){hint}")
    if len(unknown) > MAX_UNKNOWN_KEYS:
        problems.add(where or "(top level)", f"{len(unknown) - MAX_UNKNOWN_KEYS} more unknown keys (not listed)")
    kwargs = {}
    for name, f in fields.items():
        at = f"{where}.{name}" if where else name
        if name not in table:
            if f.default is _MISSING and f.default_factory is _MISSING:
                problems.add(at, f"missing required field (expected {_describe(hints[name])})")
            continue
        ok, value = _convert(hints[name], table[name])
        if not ok:
            problems.add(at, f"wrong type (got {short_repr(table[name])}, expected {_describe(hints[name])})")
            continue
        _check_range(at, f.metadata, value, problems)
        kwargs[name] = value
    if len(problems.messages) > before:
        return None
    return cls(**kwargs)


def check(obj: Any, where: str, problems: Problems) -> None:
    """Re-check a built parameter object (types and ranges of its ``param`` fields, then its own
    ``check``): for objects made or changed in Python, not read from TOML."""
    if not dataclasses.is_dataclass(obj):
        return
    hints = type_hints(type(obj))
    for f in dataclasses.fields(obj):
        if "unit" not in f.metadata:
            continue
        at = f"{where}.{f.name}" if where else f.name
        value = getattr(obj, f.name)
        if value is None and _optional(hints[f.name]):
            continue
        ok, converted = _convert(hints[f.name], list(value) if isinstance(value, tuple) else value)
        if not ok:
            problems.add(at, f"wrong type (got {short_repr(value)}, expected {_describe(hints[f.name])})")
            continue
        _check_range(at, f.metadata, converted, problems)
    if hasattr(obj, "check"):
        obj.check(where, problems)


def _optional(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in typing.get_args(tp)


def check_harmonic_lengths(spec: object, where: str, problems: Problems) -> None:
    """A sum of harmonics' arrays (``amplitude``, ``frequency``, ``phase``) must have one entry per harmonic."""
    n = len(spec.amplitude)  # type: ignore[attr-defined]
    for name in ("frequency", "phase"):
        got = len(getattr(spec, name))
        if got != n:
            problems.add(f"{where}.{name}", f"length differs from amplitude (got {got} values, expected {n})")
