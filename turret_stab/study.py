"""Comparison studies: one base scenario, many variants, one table.

A study file (TOML) names a base scenario and its variants, each a set of overrides of scenario
keys. Variants come from factors (their cartesian product, named ``level-level-...``) and/or an
explicit list::

    name = "observers-vs-friction"
    base = "../paper_fig5.toml"              # relative to the study file
    reference = "feedback_alone"             # a level of the first factor: the bar charts' reference

    [factors.observer]                       # factor -> level -> overrides
    feedback_alone = { "compensation.observer" = "", "controller.feedback" = "measured" }
    obs2 = { "compensation.observer" = "obs2" }

    [factors.noise]
    noise_free = { "sensors.turret_gyro_noise" = 0.0 }

    [[variant]]                              # optional, explicit
    name = "lugre-obs2"
    overrides = { friction = { kind = "lugre" }, "compensation.observer" = "obs2" }

Override keys are dotted paths (quote them in TOML: ``"sensors.turret_gyro_noise"``); a table
value replaces the whole table (``friction = { kind = "lugre" }`` starts from LuGre's defaults).
Each variant is exactly ``turret_stab.run(load_scenario(base, overrides))``: the study layer adds
nothing to the physics.
"""

from __future__ import annotations

import csv
import itertools
import json
import multiprocessing
import tomllib
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from .runner import run
from .scenario import ScenarioError, load_scenario

STUDY_KEYS = ("name", "description", "base", "reference", "factors", "variant")


@dataclass(frozen=True)
class Variant:
    """One run of a study: a name, its factor levels and its scenario overrides."""

    name: str
    levels: dict[str, str]
    overrides: dict[str, Any]


@dataclass(frozen=True)
class Study:
    name: str
    base: Path
    variants: list[Variant]
    factors: list[str] = field(default_factory=list)
    reference: str = ""
    description: str = ""


def load_study(path: str | Path) -> Study:
    """Read a study file and validate every variant's scenario; raises ScenarioError listing all problems."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScenarioError([f"{path}: cannot read study ({exc.strerror or exc})"]) from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError([f"{path}: not valid TOML ({exc})"]) from None
    problems = [
        f"{path}: {key}: unknown key (expected one of {', '.join(STUDY_KEYS)})" for key in doc if key not in STUDY_KEYS
    ]
    if not isinstance(doc.get("name"), str):
        problems.append(f"{path}: name: missing required field (expected a string)")
    if not isinstance(doc.get("base"), str):
        problems.append(f"{path}: base: missing required field (expected the path of a scenario)")
    factors = doc.get("factors", {})
    if not isinstance(factors, dict) or not all(isinstance(v, dict) and v for v in factors.values()):
        problems.append(f"{path}: factors: expected tables of level = {{overrides}}")
        factors = {}
    variants = []
    for combo in itertools.product(*(list(levels.items()) for levels in factors.values())) if factors else []:
        overrides: dict[str, Any] = {}
        for _, level_overrides in combo:
            if not isinstance(level_overrides, dict):
                problems.append(f"{path}: factors: a level's overrides must be a table")
                continue
            overrides.update(level_overrides)
        levels = dict(zip(factors, (level for level, _ in combo), strict=True))
        variants.append(Variant("-".join(levels.values()), levels, overrides))
    for i, entry in enumerate(doc.get("variant", [])):
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            problems.append(f"{path}: variant[{i}]: expected a table with a name and overrides")
            continue
        variants.append(Variant(entry["name"], {}, dict(entry.get("overrides", {}))))
    if not variants and not problems:
        problems.append(f"{path}: no variants (expected [factors.*] tables or [[variant]] entries)")
    names = [v.name for v in variants]
    problems += [f"{path}: variant {n!r}: duplicate name" for n in sorted({n for n in names if names.count(n) > 1})]
    reference = doc.get("reference", "")
    first = next(iter(factors.values()), {})
    if reference and reference not in first and reference not in names:
        problems.append(f"{path}: reference: {reference!r} is neither a level of the first factor nor a variant")
    if problems:
        raise ScenarioError(problems)
    base = (path.parent / doc["base"]).resolve()
    for variant in variants:  # validate every variant before running any
        try:
            load_scenario(base, variant.overrides)
        except ScenarioError as exc:
            problems += [f"{path}: variant {variant.name!r}: {line}" for line in exc.problems]
    if problems:
        raise ScenarioError(problems)
    return Study(doc["name"], base, variants, list(factors), reference, doc.get("description", ""))


def run_variant(base: Path, overrides: dict[str, Any], duration: float | None = None) -> dict[str, Any]:
    """Metrics of one variant (a process-pool task: one MuJoCo run per process at a time)."""
    return run(load_scenario(base, overrides, duration=duration)).metrics


def run_study(
    study: Study,
    jobs: int = 1,
    duration: float | None = None,
    report: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every variant (in ``jobs`` spawned processes when > 1); one result row per variant, in order."""
    rows: list[dict[str, Any] | None] = [None] * len(study.variants)

    def done(i: int, metrics: dict[str, Any]) -> None:
        v = study.variants[i]
        rows[i] = {"variant": v.name, "levels": v.levels, "overrides": v.overrides, "metrics": metrics}
        if report is not None:
            report(
                f"[{sum(r is not None for r in rows)}/{len(rows)}] {v.name}: rate_rms {metrics['rate_rms']:.4g} rad/s"
            )

    if jobs <= 1:
        for i, v in enumerate(study.variants):
            done(i, run_variant(study.base, v.overrides, duration))
    else:
        # Spawned, not forked: MuJoCo callbacks are process-global and forked children inherit them.
        with ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {
                pool.submit(run_variant, study.base, v.overrides, duration): i for i, v in enumerate(study.variants)
            }
            for future in as_completed(futures):
                done(futures[future], future.result())
    return [r for r in rows if r is not None]


METRIC_COLUMNS = (
    "rate_rms", "rate_peak", "angle_rms", "angle_peak", "control_rms", "hull_tracking_error", "isolation_db",
    "gyro_noise_rms",
)  # fmt: skip


def flat_row(row: dict[str, Any], factors: list[str]) -> dict[str, Any]:
    """A CSV row: variant, factor levels, every metric, observers' metrics as ``<name>.<metric>``."""
    out: dict[str, Any] = {"variant": row["variant"]}
    out.update({f: row["levels"].get(f, "") for f in factors})
    out.update({k: row["metrics"][k] for k in METRIC_COLUMNS})
    for name, obs in row["metrics"]["observers"].items():
        out.update({f"{name}.{k}": v for k, v in obs.items()})
    return out


def write_results(study: Study, rows: list[dict[str, Any]], out: Path) -> None:
    """results.json, results.csv, rate_rms.png and angle_rms.png in folder ``out``."""
    (out / "results.json").write_text(
        json.dumps({"study": study.name, "base": str(study.base), "rows": rows}, indent=2) + "\n", encoding="utf-8"
    )
    flat = [flat_row(r, study.factors) for r in rows]
    columns = list(dict.fromkeys(k for r in flat for k in r))
    with (out / "results.csv").open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(flat)
    for metric, unit in (("rate_rms", "rad/s"), ("angle_rms", "rad")):
        bar_chart(study, rows, metric, unit, out / f"{metric}.png")


def _groups(study: Study, rows: list[dict[str, Any]]) -> tuple[list[str], list[str], dict[tuple[str, str], float]]:
    """(bar labels = levels of the first factor, groups = the other levels joined, values)."""
    if not study.factors:
        return [r["variant"] for r in rows], [""], {(r["variant"], ""): r for r in rows}
    first = study.factors[0]
    bars = list(dict.fromkeys(r["levels"].get(first, r["variant"]) for r in rows))
    groups = list(dict.fromkeys("-".join(v for k, v in r["levels"].items() if k != first) for r in rows))
    table = {
        (r["levels"].get(first, r["variant"]), "-".join(v for k, v in r["levels"].items() if k != first)): r
        for r in rows
    }
    return bars, groups, table


def bar_chart(study: Study, rows: list[dict[str, Any]], metric: str, unit: str, path: Path) -> Path:
    """Grouped bars of ``metric`` (log scale), one group per combination of the other factors; the
    reference level (feedback alone) drawn as a dashed line across its group."""
    bars, groups, table = _groups(study, rows)
    fig = Figure(figsize=(max(8.0, 1.2 * len(groups) * max(1, len(bars)) / 3), 5.5), layout="constrained")
    ax = fig.subplots()
    width = 0.8 / max(1, len(bars))
    x = np.arange(len(groups))
    for i, bar in enumerate(bars):
        values = [table[(bar, g)]["metrics"][metric] if (bar, g) in table else np.nan for g in groups]
        ax.bar(x + (i - (len(bars) - 1) / 2) * width, values, width, label=bar, color=f"C{i}")
    if study.reference in bars:
        for gi, g in enumerate(groups):
            if (study.reference, g) in table:
                ref = table[(study.reference, g)]["metrics"][metric]
                ax.hlines(ref, gi - 0.45, gi + 0.45, colors="k", linestyles="--", linewidth=1.2)
        ax.plot([], [], "k--", label=f"{study.reference} (reference)")
    ax.set_yscale("log")
    ax.set_xticks(x, groups, rotation=20, ha="right")
    ax.set_ylabel(f"{metric} ({unit}, log scale)")
    ax.set_title(f"{study.name}: {metric}")
    ax.grid(axis="y", alpha=0.3, which="both")
    ax.legend(fontsize=8, ncols=2)
    fig.savefig(path, dpi=110)
    return path


def format_table(study: Study, rows: list[dict[str, Any]]) -> str:
    """The printed table: rate_rms and angle_rms per variant, and the ratio to its reference."""
    _, _, table = _groups(study, rows)
    lines = [
        f"  {'variant':<44}{'rate_rms (rad/s)':>18}{'angle_rms (rad)':>17}{'vs ' + (study.reference or 'ref'):>22}"
    ]
    for row in rows:
        first = study.factors[0] if study.factors else None
        group = "-".join(v for k, v in row["levels"].items() if k != first)
        ref = table.get((study.reference, group))
        ratio = ref["metrics"]["rate_rms"] / row["metrics"]["rate_rms"] if ref else float("nan")
        m = row["metrics"]
        lines.append(f"  {row['variant']:<44}{m['rate_rms']:>18.4g}{m['angle_rms']:>17.4g}{ratio:>21.2f}x")
    return "\n".join(lines)
