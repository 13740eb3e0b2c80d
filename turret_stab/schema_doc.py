"""The scenario and study reference, ``docs/reference.md``, generated from the parameter tables.

Every key of a scenario file is a :func:`turret_stab.params.param` field of a component's dataclass (its
type, default, unit, range and meaning live there), and every key a loader checks by hand has a
:class:`turret_stab.params.KeyDoc` beside the check. This module prints them as Markdown tables, so the
reference cannot drift from the code::

    python -m turret_stab.schema_doc > docs/reference.md

``tests/test_docs.py`` checks that the committed file equals :func:`reference` and that every key the
loaders accept appears in it.
"""

from __future__ import annotations

import dataclasses
import inspect
import math
import re
import types
import typing
from typing import Any

from .params import KeyDoc

Row = tuple[str, str, str, str, str, str]
"""key, type, default, unit, allowed values, meaning."""

HEADER = "| key | type | default | unit | allowed | meaning |\n| --- | --- | --- | --- | --- | --- |"


def _type_name(tp: Any) -> str:
    """A field's type as a TOML user reads it."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return f"{_type_name(args[0])} or none"
    if typing.get_origin(tp) is tuple:
        return "array of numbers"
    return {float: "number", int: "integer", str: "string", bool: "boolean"}.get(tp, getattr(tp, "__name__", str(tp)))


def _toml(value: Any) -> str:
    """A default as TOML text."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, str):
        return '"' + value.replace('"', '\\"') + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return str(value)


def _allowed(meta: dict[str, Any]) -> str:
    """The range checks of a :func:`~turret_stab.params.param` field, in words."""
    parts = []
    if meta.get("gt") is not None:
        parts.append(f"> {meta['gt']:g}")
    if meta.get("ge") is not None:
        parts.append(f">= {meta['ge']:g}")
    if meta.get("choices"):
        parts.append(", ".join(_toml(c) for c in meta["choices"]))
    if meta.get("nonempty"):
        parts.append("not empty")
    return "; ".join(parts)


def field_rows(cls: type, skip: tuple[str, ...] = ()) -> list[Row]:
    """One row per init field of the parameter dataclass ``cls`` (its TOML keys)."""
    hints = typing.get_type_hints(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if not f.init or f.name in skip:
            continue
        meta = dict(f.metadata)
        default = "required" if f.default is dataclasses.MISSING else "none" if f.default is None else _toml(f.default)
        if f.default == () and "zeros" in meta.get("doc", ""):
            default = "zeros"
        rows.append((f.name, _type_name(hints[f.name]), default, meta.get("unit", ""), _allowed(meta),
                     meta.get("doc", "")))  # fmt: skip
    return rows


def keydoc_rows(docs: dict[str, KeyDoc]) -> list[Row]:
    """One row per hand-checked key."""
    return [(key, d.type, d.default, d.unit, d.allowed, d.doc) for key, d in docs.items()]


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table(rows: list[Row]) -> str:
    """A Markdown table of ``rows``; keys and defaults as code."""
    out = [HEADER]
    for key, tp, default, unit, allowed, doc in rows:
        code = default and default not in ("required", "none", "zeros") and not default.startswith("(")
        shown = f"`{default}`" if code else default
        out.append(f"| `{key}` | {_cell(tp)} | {_cell(shown)} | {_cell(unit)} | {_cell(allowed)} | {_cell(doc)} |")
    return "\n".join(out)


def markdown(text: str) -> str:
    """reStructuredText of a docstring as Markdown: ````x```` and ``:mod:`x``` become ```x```."""
    text = re.sub(r":\w+:`~?([^`]+)`", lambda m: f"`{m.group(1)}`", text)
    return text.replace("``", "`")


def summary(cls: type) -> str:
    """The first paragraph of a class's docstring, on one line, as Markdown."""
    doc = inspect.getdoc(cls) or ""
    return markdown(" ".join(doc.split("\n\n", 1)[0].split()))


def builtin(registry: dict[str, type]) -> dict[str, type]:
    """The kinds of ``registry`` that this package defines."""
    return {kind: cls for kind, cls in registry.items() if cls.__module__.split(".")[0] == __package__}


def _kinds(heading: str, registry: dict[str, type], default: str | None, level: str = "####") -> list[str]:
    """One section per built-in kind of a ``kind``-selected table (a user's or a plugin's registered kinds are
    theirs to document: the reference is the same whatever was imported)."""
    out = []
    for kind, cls in builtin(registry).items():
        mark = " (the default)" if kind == default else ""
        out += [f'{level} {heading} kind = "{kind}"', "", f'`kind = "{kind}"`{mark}: {summary(cls)}', ""]
        out += [table(field_rows(cls)), ""]
    return out


def reference() -> str:
    """The whole reference as Markdown text (ends with a newline)."""
    from .controller import ControllerSpec
    from .disturbance import HULL_PROFILES
    from .drive import DriveSpec
    from .excitation import ExcitationSpec
    from .friction import FRICTION_MODELS
    from .observers import OBSERVERS
    from .scenario import AXIS_KEY_DOCS, AXIS_TABLES, TOP_KEY_DOCS, CompensationSpec, SimSpec, _Top
    from .sensors import SensorSpec
    from .study import STUDY_KEY_DOCS, VARIANT_KEY_DOCS
    from .sweep import SPACINGS, SWEEP_KEY_DOCS
    from .tune import SPACE_KEY_DOCS, TUNE_KEY_DOCS
    from .uncertainty import DISTRIBUTIONS, UNCERTAIN_KEY_DOCS
    from .vehicle import GunSpec, VehicleSpec

    axis_tables = ", ".join(f"[[{t}]]" if t == "observer" else f"[{t}]" for t in AXIS_TABLES)
    out = [
        "# Scenario and study reference",
        "",
        "Every key of a scenario or study file, with its type, default, unit, allowed values and meaning. This page is",
        "generated from the parameter tables in the code (`python -m turret_stab.schema_doc > docs/reference.md`);",
        "`tests/test_docs.py` fails when it differs from the code or misses a key the loaders accept. The prose and",
        "examples are in [Scenarios](scenarios.md), [Two axes](two-axis.md) and [Studies](studies.md).",
        "",
        "A `none` default means the key is absent unless set; a table that is absent takes the defaults of every key,",
        "and a table with `kind` only takes that kind's defaults. Unknown keys, wrong types, missing required keys and",
        "values out of range are errors, one line each.",
        "",
        "## Scenario files",
        "",
        "### Top level",
        "",
        table(field_rows(_Top) + keydoc_rows(TOP_KEY_DOCS)),
        "",
        "### [sim]",
        "",
        summary(SimSpec),
        "",
        table(field_rows(SimSpec)),
        "",
        "### [hull]",
        "",
        f'The hull\'s motion, chosen by `kind` (one of {", ".join(builtin(HULL_PROFILES))}; default `"harmonics"`). '
        "Required. `harmonics` moves the yaw only (the paper's hull); `prescribed`, `recorded` and `terrain` need "
        "the two-axis model.",
        "",
        *_kinds("[hull]", HULL_PROFILES, "harmonics"),
        "### The axis tables",
        "",
        f"An axis's loop is the tables {axis_tables}. In a one-axis model (the paper's turret) they are at the top "
        "level; in a two-axis model under each axis: `[azimuth.friction]`, `[[elevation.observer]]`, ... An axis of "
        "a two-axis model without a table is passive (no motor, an ideal bearing).",
        "",
        "#### [azimuth] and [elevation]",
        "",
        "Two-axis models only. Besides the axis tables:",
        "",
        table(keydoc_rows(AXIS_KEY_DOCS)),
        "",
        "#### [friction]",
        "",
        f'The bearing\'s friction, chosen by `kind` (one of {", ".join(builtin(FRICTION_MODELS))}; default `"paper"`, '
        "Eq. (22)).",
        "",
        *_kinds("[friction]", FRICTION_MODELS, "paper", "#####"),
        "#### [sensors]",
        "",
        summary(SensorSpec),
        "",
        table(field_rows(SensorSpec)),
        "",
        "#### [controller]",
        "",
        summary(ControllerSpec) + " Absent: the paper's Eq. (23).",
        "",
        table(
            keydoc_rows(
                {
                    "kind": KeyDoc(
                        "string",
                        '"transfer_function"',
                        "the controller's kind: the built-in "
                        "C(s), or a registered controller of your own (docs/extending.md)",
                    )
                }
            )
            + field_rows(ControllerSpec)
        ),
        "",
        "#### [[observer]]",
        "",
        "Any number of observers side by side, each chosen by `kind` (required: one of "
        f"{', '.join(builtin(OBSERVERS))}) and named by `name`.",
        "",
        *_kinds("[[observer]]", OBSERVERS, None, "#####"),
        "#### [compensation]",
        "",
        summary(CompensationSpec),
        "",
        table(field_rows(CompensationSpec)),
        "",
        "#### [drive]",
        "",
        summary(DriveSpec) + " Absent: a rigid drive, an ideal torque source.",
        "",
        table(field_rows(DriveSpec)),
        "",
        "#### [excitation]",
        "",
        summary(ExcitationSpec) + " Absent: none.",
        "",
        table(field_rows(ExcitationSpec)),
        "",
        "### [gun]",
        "",
        "Two-axis models only. " + summary(GunSpec),
        "",
        table(field_rows(GunSpec)),
        "",
        "### [vehicle]",
        "",
        "Two-axis models only. " + summary(VehicleSpec),
        "",
        table(field_rows(VehicleSpec)),
        "",
        "## Study files",
        "",
        "A study names a base scenario and its variants, each a set of overrides of scenario keys (dotted, quoted:",
        '`"sensors.turret_gyro_noise"`; `observer.obs2.k1` names an entry of a list of tables by its name).',
        "",
        "### Top level",
        "",
        table(keydoc_rows(STUDY_KEY_DOCS)),
        "",
        'Only in a `kind = "tune"` study:',
        "",
        table(keydoc_rows(TUNE_KEY_DOCS)),
        "",
        "### [factors.NAME]",
        "",
        'Each key of the table is a level, its value a table of overrides: `obs2 = { "compensation.observer" = '
        '"obs2" }`. The variants are the product of every factor\'s levels.',
        "",
        "### [[variant]]",
        "",
        table(keydoc_rows(VARIANT_KEY_DOCS)),
        "",
        '### [uncertain."KEY"]',
        "",
        "A scenario key drawn per replicate of a Monte Carlo, from `distribution` with its two parameters ("
        + "; ".join(f"{d}: {', '.join(p)}" for d, p in DISTRIBUTIONS.items())
        + ").",
        "",
        table(keydoc_rows(UNCERTAIN_KEY_DOCS)),
        "",
        "### [[sweep]]",
        "",
        f"One or two swept keys, each with `key` and exactly one of {', '.join(SPACINGS)}.",
        "",
        table(keydoc_rows(SWEEP_KEY_DOCS)),
        "",
        '### [space."KEY"]',
        "",
        "A searched scenario key of a tuning: `float` and `int` take type, low, high, log; `choice` takes type,"
        " choices.",
        "",
        table(keydoc_rows(SPACE_KEY_DOCS)),
        "",
        "### [start]",
        "",
        'The tuning\'s first trial: each searched key (`"observer.obs2.k1" = 90.0`) and a value inside its space.',
    ]
    return "\n".join(out) + "\n"


def main() -> None:
    """Print the reference (``python -m turret_stab.schema_doc > docs/reference.md``)."""
    import sys

    sys.stdout.write(reference())


if __name__ == "__main__":
    main()
