"""Sweep studies: one scenario key over a range of values, optionally crossed with a second key.

A study of ``kind = "sweep"`` has one or two ``[[sweep]]`` axes, each a dotted key and its values::

    [[sweep]]
    key = "observer.obs2.k1"          # 1/s
    geomspace = [10.0, 1000.0, 9]     # start, stop, count: geometric (logspace by end values)

    [[sweep]]
    key = "sensors.turret_gyro_noise" # rad/s
    values = [0.0, 5e-4, 1.62e-3]     # or linspace = [start, stop, count]

``logspace = [a, b, count]`` follows numpy: exponents, ``10^a`` to ``10^b`` (``geomspace`` takes the end
values themselves).

The variants are every combination (``k1=10-turret_gyro_noise=0``, ...), each over the study's
seeds. ``metric`` (default: the first headline metric) is drawn against the first key with its 95%
interval, one line per value of the second key, and for two keys also as a heat map of its mean.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from .errors import short_repr
from .params import KeyDoc, is_finite_number, is_number
from .units import is_positive

MAX_SWEEP_VALUES = 1000
SPACINGS = ("values", "linspace", "geomspace", "logspace")
SWEEP_KEY_DOCS = {
    "key": KeyDoc("string", "required", 'the swept key, e.g. "observer.obs2.k1"', allowed="a dotted scenario key"),
    "values": KeyDoc("array", "", "the values as given", allowed=f"1 to {MAX_SWEEP_VALUES} distinct values"),
    "linspace": KeyDoc(
        "[start, stop, count]",
        "",
        "count values evenly spaced from start to stop",
        allowed=f"count 2 to {MAX_SWEEP_VALUES}",
    ),
    "geomspace": KeyDoc(
        "[start, stop, count]",
        "",
        "count values geometrically spaced between the end values",
        allowed=f"count 2 to {MAX_SWEEP_VALUES}",
    ),
    "logspace": KeyDoc(
        "[start, stop, count]",
        "",
        "numpy's logspace: 10^start to 10^stop (exponents)",
        allowed=f"count 2 to {MAX_SWEEP_VALUES}",
    ),
}
"""The keys of a ``[[sweep]]`` table: ``key`` and exactly one of :data:`SPACINGS`."""


@dataclass(frozen=True)
class SweepAxis:
    """A swept key and its values; ``log`` if they are geometric (the chart's axis is then logarithmic)."""

    key: str
    values: tuple[Any, ...]
    log: bool = False

    @property
    def label(self) -> str:
        """The key's last part, used in variant names."""
        return self.key.rsplit(".", 1)[-1]


def parse_sweep(table: Any, where: str) -> tuple[list[SweepAxis], list[str]]:
    """(the axes of a ``[[sweep]]`` array, problems as ``where[i].field: ...`` lines)."""
    if not isinstance(table, list) or not 1 <= len(table) <= 2:
        return [], [f"{where}: expected one or two [[sweep]] tables, each a key and its values"]
    axes, problems = [], []
    for i, entry in enumerate(table):
        at = f"{where}[{i}]"
        if not isinstance(entry, dict):
            problems.append(f"{at}: expected a table with key and one of {', '.join(SPACINGS)}")
            continue
        unknown = [k for k in entry if k not in ("key", *SPACINGS)]
        problems += [f"{at}.{k}: unknown key (expected key, {', '.join(SPACINGS)})" for k in unknown]
        key = entry.get("key")
        if not isinstance(key, str) or not key or any(not p for p in key.split(".")):
            problems.append(f"{at}.key: missing or not a dotted scenario key (got {short_repr(key)})")
        given = [k for k in SPACINGS if k in entry]
        if len(given) != 1:
            problems.append(f"{at}: expected exactly one of {', '.join(SPACINGS)} (got {', '.join(given) or 'none'})")
            continue
        spacing, spec = given[0], entry[given[0]]
        values, problem = _values(spacing, spec)
        if problem:
            problems.append(f"{at}.{spacing}: {problem}")
            continue
        axes.append(SweepAxis(key, values, spacing in ("geomspace", "logspace")))
    keys = [a.key for a in axes]
    if len(set(keys)) < len(keys):
        problems.append(f"{where}: the two axes sweep the same key {keys[0]!r}")
    elif len({a.label for a in axes}) < len(axes):
        problems.append(f"{where}: the two keys end in the same name {axes[0].label!r} (variant names would clash)")
    return axes, problems


def _values(spacing: str, spec: Any) -> tuple[tuple[Any, ...], str]:
    """(the values of one axis, a problem or "")."""
    if spacing == "values":
        if not isinstance(spec, list) or not spec:
            return (), f"expected a non-empty list of values (got {short_repr(spec)})"
        if len(spec) > MAX_SWEEP_VALUES:
            return (), f"too many values (got {len(spec)}, expected at most {MAX_SWEEP_VALUES})"
        if len({repr(v) for v in spec}) < len(spec):
            return (), "values repeat"
        return tuple(spec), ""
    ok = (
        isinstance(spec, list)
        and len(spec) == 3
        and all(is_finite_number(x) for x in spec[:2])
        and isinstance(spec[2], int)
        and not isinstance(spec[2], bool)
    )
    if not ok:
        return (), f"expected [start, stop, count] with finite numbers and an integer count (got {short_repr(spec)})"
    start, stop, count = spec
    if not 2 <= count <= MAX_SWEEP_VALUES:
        return (), f"count out of range (got {count}, expected 2 to {MAX_SWEEP_VALUES})"
    if start == stop:
        return (), f"start equals stop (got {start:g})"
    if spacing == "logspace":
        return tuple(float(x) for x in np.logspace(start, stop, count)), ""
    if spacing == "geomspace":
        if not (start > 0 and stop > 0):
            return (), f"geometric values need start > 0 and stop > 0 (got {start:g}, {stop:g})"
        return tuple(float(x) for x in np.geomspace(start, stop, count)), ""
    return tuple(float(x) for x in np.linspace(start, stop, count)), ""


def level_texts(values: tuple[Any, ...]) -> dict[str, str]:
    """The name of each value of an axis (keyed by its ``repr``): ``%g`` (6 digits), or, when two values
    would share a name that way (``1.0000001`` and ``1.0000002``, ``1`` and ``"1"``), every value's repr."""
    short = [f"{v:g}" if isinstance(v, float) else str(v) for v in values]
    texts = short if len(set(short)) == len(short) else [repr(v) for v in values]
    return {repr(v): t for v, t in zip(values, texts, strict=True)}


def sweep_variants(axes: list[SweepAxis]) -> list[tuple[str, dict[str, str], dict[str, Any]]]:
    """(name, levels, overrides) of every combination of the axes' values, the first axis slowest."""
    out: list[tuple[str, dict[str, str], dict[str, Any]]] = []
    texts = [level_texts(a.values) for a in axes]
    for combo in itertools.product(*(a.values for a in axes)) if axes else ():
        levels = {a.key: names[repr(v)] for a, v, names in zip(axes, combo, texts, strict=True)}
        name = "-".join(f"{a.label}={levels[a.key]}" for a in axes)
        out.append((name, levels, {a.key: v for a, v in zip(axes, combo, strict=True)}))
    return out


AXIS_PARTS = ("friction", "sensors", "controller", "compensation", "drive")
"""A scenario's parts that belong to an axis (the first one's in the one-axis schema's top level)."""


def key_unit(scenario: Any, key: str) -> str:
    """The unit of a scenario's dotted ``key`` (``observer.obs2.k1`` -> ``1/s``,
    ``elevation.sensors.turret_gyro_noise`` -> ``rad/s``): the ``unit`` of the parameter's field
    (:func:`turret_stab.params.param`) reached by the key's parts through ``scenario``; "" where a part
    leads nowhere or the field has no unit."""
    from .scenario import _Top

    parts = key.split(".")
    node: Any = _Top if len(parts) == 1 else scenario
    names = {a.name for a in scenario.axes}
    i = 0
    try:
        while i < len(parts) - 1:
            part = parts[i]
            if node is scenario and part in names:
                node = scenario.axis(part)
            elif node is scenario and part in (*AXIS_PARTS, "observer"):
                node = scenario.axes[0]  # the one-axis schema: the first axis's tables at the top level
                continue
            elif part == "observer":
                node = node.observer(parts[i + 1])
                i += 1
            else:
                node = getattr(node, part)
            i += 1
    except (AttributeError, KeyError, IndexError):
        return ""
    if node is None or not dataclasses.is_dataclass(node):
        return ""
    field = next((f for f in dataclasses.fields(node) if f.name == parts[-1]), None)
    return "" if field is None else str(field.metadata.get("unit", ""))


def _numeric(values: tuple[Any, ...]) -> bool:
    return all(is_number(v) for v in values)


def _axis_label(key: str, unit: str) -> str:
    return f"{key} ({unit})" if unit else key


def draw_sweep(
    axes: list[SweepAxis],
    rows: list[dict[str, Any]],
    metric: str,
    unit: str,
    scale: float,
    title: str,
    key_units: tuple[str, ...] = (),
    note: str = "",
) -> Figure:
    """``metric`` (mean over seeds, times ``scale`` in ``unit``) against the first key, with its 95% interval
    as a band, one line per value of the second key; a run-less point is left out. ``key_units``: each
    key's unit (:func:`key_unit`), on the axis labels; a metric that is never negative is drawn from 0;
    the legend is outside, right; ``note`` (a warning) goes below the chart."""
    first = axes[0]
    series = axes[1].values if len(axes) > 1 else (None,)
    numeric = _numeric(first.values)
    x = np.array(first.values, dtype=float) if numeric else np.arange(len(first.values), dtype=float)
    fig = Figure(figsize=(8.0, 5.0), layout="constrained")
    ax = fig.subplots()
    per = len(series)
    for j, value in enumerate(series):
        cells = [rows[i * per + j]["summary"].get(metric) for i in range(len(first.values))]
        mean, low, high = (
            np.array([c[part] * scale if c and c[part] is not None else np.nan for c in cells])
            for part in ("mean", "ci95_low", "ci95_high")
        )
        label = None if value is None else f"{axes[1].label} = {value:g}" if isinstance(value, float) else str(value)
        ax.plot(x, mean, "o-", color=f"C{j}", label=label)
        ax.fill_between(x, low, high, color=f"C{j}", alpha=0.2, linewidth=0)
    if first.log:
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.xaxis.set_minor_formatter(FuncFormatter(lambda v, _: ""))
    if not numeric or len(x) <= 12:  # the swept values themselves
        ax.set_xticks(x, [f"{v:g}" if isinstance(v, float) else str(v) for v in first.values])
    units = (*key_units, "", "")
    ax.set_xlabel(_axis_label(first.key, units[0]))
    ax.set_ylabel(_axis_label(metric, unit))
    if is_positive(metric):
        ax.set_ylim(bottom=0.0)
    ax.set_title(f"{title}: {metric}, mean and 95% interval over seeds", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    if per > 1:
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), title=_axis_label(axes[1].key, units[1]))
    if note:
        fig.supxlabel(f"warning: {note}", fontsize=8, color="C3")
    return fig


def draw_sweep_map(
    axes: list[SweepAxis],
    rows: list[dict[str, Any]],
    metric: str,
    unit: str,
    scale: float,
    title: str,
    key_units: tuple[str, ...] = (),
) -> Figure:
    """Heat map of ``metric``'s mean over the two keys, each cell labelled with its value; the axes'
    labels with ``key_units``."""
    a, b = axes
    grid = np.full((len(b.values), len(a.values)), np.nan)
    for i in range(len(a.values)):
        for j in range(len(b.values)):
            cell = rows[i * len(b.values) + j]["summary"].get(metric)
            if cell and cell["mean"] is not None:
                grid[j, i] = cell["mean"] * scale
    fig = Figure(figsize=(max(6.0, 0.8 * len(a.values) + 3.0), max(4.0, 0.5 * len(b.values) + 2.5)),
                 layout="constrained")  # fmt: skip
    ax = fig.subplots()
    image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
    low, high = np.nanmin(grid), np.nanmax(grid)
    for (j, i), v in np.ndenumerate(grid):
        if np.isfinite(v):
            light = high > low and (v - low) / (high - low) > 0.6  # viridis turns yellow: dark text there
            ax.text(i, j, f"{v:.3g}", ha="center", va="center", fontsize=7, color="k" if light else "w")
    ax.set_xticks(range(len(a.values)), [f"{v:.3g}" if isinstance(v, float) else str(v) for v in a.values])
    ax.set_yticks(range(len(b.values)), [f"{v:.3g}" if isinstance(v, float) else str(v) for v in b.values])
    units = (*key_units, "", "")
    ax.set_xlabel(_axis_label(a.key, units[0]))
    ax.set_ylabel(_axis_label(b.key, units[1]))
    fig.colorbar(image, ax=ax, label=_axis_label(metric, unit))
    ax.set_title(f"{title}: mean {metric}", fontsize=10)
    return fig
