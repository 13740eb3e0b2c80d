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
Each run is exactly ``turret_stab.run(load_scenario(base, overrides))``, after the stability
pre-check: the study layer adds nothing to the physics. Runs go through :mod:`turret_stab.execution`
(workers, failures recorded as statuses, the results.jsonl journal, resuming).

``seeds = N`` (default 1) runs every variant with N noise seeds, ``seed = s0, s0 + 1, ...`` from the
variant's own seed s0; results give per variant and metric the mean, the sample std and a 95%
interval of the mean (:mod:`turret_stab.stats`: t for a signed metric, on the logs for a positive one,
bootstrap where a sample of 8 or more is not near-normal), and the paired ratio ``reference / variant``
of the headline metrics seed by seed (a positive quantity). Below :data:`~turret_stab.stats.MIN_SEEDS`
seeds a study warns (the progress line, the table and the charts) that its intervals are unreliable.
A variant with no noise on any channel is deterministic: it runs once and its statistics are exact.
"""

from __future__ import annotations

import contextlib
import dataclasses
import difflib
import itertools
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from .errors import ScenarioError, name_problems, short_repr
from .execution import Executor, JournaledRuns, ProgressLine, RunSpec, fingerprint, local_executor
from .inputs import MAX_MJCF_BYTES, MAX_RECORDED_BYTES, MAX_TOML_BYTES, digest, study_base
from .model import TurretModel
from .params import KeyDoc, is_finite_number
from .plugins import is_file, load_all
from .scenario import (
    MAX_NAME_CHARS,
    Scenario,
    apply_overrides,
    document_inputs,
    load_scenario,
    parse_toml,
    read_text_file,
    scenario_inputs,
)
from .shipped import other_kind, resolve
from .stats import MIN_SEEDS, Summary, summarize
from .studyio import chart_unit, run_time_limit, scalar_metrics, study_windows, write_text
from .studyio import save_figure as _save
from .studyio import write_csv as _write_csv
from .sweep import SweepAxis, draw_sweep, draw_sweep_map, key_unit, parse_sweep, sweep_variants
from .tune import TUNE_KEYS, TuneSettings, format_tune, parse_tune, run_tune, write_tune_results
from .uncertainty import Uncertain, lookup, parse_uncertain
from .units import is_positive

STUDY_KEYS = (
    "name", "description", "kind", "base", "reference", "seeds", "factors", "variant", "uncertain", "sweep", "metric",
    *TUNE_KEYS, "duration", "backend", "plugins",
)  # fmt: skip
BACKENDS = ("auto", "python", "compiled")
KINDS = ("grid", "monte_carlo", "sweep", "tune")
MAX_SEEDS = 10_000
STUDY_KEY_DOCS = {
    "name": KeyDoc("string", "required", "the study's name", allowed="printable, at most 200 characters"),
    "description": KeyDoc("string", '""', "free text"),
    "kind": KeyDoc(
        "string",
        '"grid"',
        "grid: the variants as given; monte_carlo: replicates, with [uncertain] draws; "
        "sweep: the [[sweep]] values; tune: optuna's TPE over [space]",
        allowed=", ".join(KINDS),
    ),
    "base": KeyDoc("string", "required", "the base scenario: a path relative to the study file, or a shipped name"),
    "reference": KeyDoc(
        "string",
        '""',
        "the variant (or level of the first factor) the others are compared with, seed by seed",
        allowed="a variant or a level of the first factor",
    ),
    "seeds": KeyDoc(
        "integer",
        "1",
        "noise seeds per variant, seed = s0 .. s0 + N - 1 from the variant's own; a "
        "variant without noise runs once; --seeds replaces it",
        allowed=f"1 to {MAX_SEEDS} (a Monte Carlo: at least 2)",
    ),
    "factors": KeyDoc(
        "tables",
        "",
        "[factors.NAME]: level = {overrides}; the variants are the product of the levels, named level-level",
        allowed="grid, monte_carlo",
    ),
    "variant": KeyDoc("array of tables", "", "[[variant]]: explicit variants (see below)", allowed="grid, monte_carlo"),
    "uncertain": KeyDoc(
        "tables", "", '[uncertain."KEY"]: scenario keys drawn per replicate (see below)', allowed="monte_carlo"
    ),
    "sweep": KeyDoc("array of tables", "", "[[sweep]]: the swept keys (see below)", allowed="sweep: 1 or 2 tables"),
    "metric": KeyDoc(
        "string",
        "",
        "the metric a sweep draws (absent: the first headline metric) or a tuning minimizes (required there)",
        allowed="a metric of the run: rate_rms, los.std_mrad, ...",
    ),
    "duration": KeyDoc(
        "float",
        "",
        "every run's duration, as --duration (which replaces it); absent: each run's own",
        unit="s",
        allowed="> 0",
    ),
    "backend": KeyDoc(
        "string",
        "",
        "every run's sim.backend, as --backend (which replaces it); absent: each run's own",
        allowed='"auto", "python", "compiled"',
    ),
    "plugins": KeyDoc(
        "array of strings",
        "[]",
        "modules or .py files (relative to the study file) its runs import, "
        "sent to every worker (see docs/extending.md)",
    ),
}
"""The reference of each of :data:`STUDY_KEYS` but the tuning's (:data:`turret_stab.tune.TUNE_KEY_DOCS`)."""
VARIANT_KEY_DOCS = {
    "name": KeyDoc("string", "required", "the variant's name", allowed="printable, unique in the study"),
    "overrides": KeyDoc(
        "table",
        "{}",
        'dotted scenario keys and values: { "compensation.observer" = "obs2" }; a table value replaces the whole table',
    ),
}
"""The keys of a ``[[variant]]`` table."""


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
    seeds: int = 1
    """Noise seeds per variant (replicates of a Monte Carlo)."""
    kind: str = "grid"
    uncertain: list[Uncertain] = field(default_factory=list)
    """Scenario keys drawn per replicate (``kind = "monte_carlo"``)."""
    sweep: list[SweepAxis] = field(default_factory=list)
    """The swept keys (``kind = "sweep"``)."""
    metric: str = ""
    """The metric a sweep draws (default: the first headline metric), or a tuning minimizes."""
    tune: TuneSettings | None = None
    """The search (``kind = "tune"``)."""
    inputs: tuple[tuple[str, Path], ...] = ()
    """(role, absolute path) of every file the study reads: the study file ("study"), its base ("base
    scenario"), every MJCF ("MJCF") and recorded hull CSV ("hull CSV") a run may use. No output folder may
    hold them; a journal keeps their sha256 (:func:`input_digests`)."""
    plugins: tuple[str, ...] = ()
    """Plugins its runs import (:mod:`turret_stab.plugins`): its file's ``plugins`` (and ``--plugin``), module
    names and absolute .py paths, sent to every worker in the runs' specs."""
    duration: float | None = None
    """s: every run's duration (the file's ``duration``, as ``--duration``, which replaces it); None: each its own."""
    backend: str | None = None
    """``sim.backend`` of every run (the file's ``backend``, as ``--backend``, which replaces it); None: each its
    own."""
    source: Path | None = None
    """The study file."""
    overrides: dict[str, Any] = field(default_factory=dict, compare=False)
    """What the command changed of its file (``{"seeds": 32, "duration": 5.0}``): for the charts' titles."""

    @property
    def title(self) -> str:
        """Its name and what the command changed of its file, in short: the charts' title."""
        from .provenance import title

        return title(self.name, self.overrides)

    def replicate_overrides(self, variant: Variant, seed: int) -> dict[str, Any]:
        """The overrides of replicate ``seed`` of ``variant``: its own, the seed and the drawn parameters."""
        doc = apply_overrides(_document(self.base), variant.overrides) if self.uncertain else {}
        return {**variant.overrides, "seed": seed, **{u.key: u.value(seed, doc) for u in self.uncertain}}


_DOCUMENTS: dict[tuple[Path, int, int], dict[str, Any]] = {}


def _document(path: Path) -> dict[str, Any]:
    """The TOML document of a base scenario (read once per process and version of the file)."""
    try:
        info = os.stat(path)
        key = (path, info.st_mtime_ns, info.st_size)
    except OSError:
        key = (path, 0, -1)  # read_text_file says what is wrong
    if key not in _DOCUMENTS:
        _DOCUMENTS[key] = parse_toml(read_text_file(path, "scenario"), str(path))
    return _DOCUMENTS[key]


def _name_problems(text: Any, where: str, limit: int | None = MAX_NAME_CHARS) -> list[str]:
    return name_problems(text, where, limit)


MAX_VARIANTS = 1000
"""Variants a study may have..."""
MAX_RUNS = 10_000
"""... and runs (variants times seeds), unless ``allow_large`` (``--allow-large``) confirms it."""
MAX_VARIANT_PROBLEMS = 200
"""Variants are checked until more problems than this are found; a last line says where it stopped."""


def load_study(path: str | Path, allow_large: bool = False, seeds: int | None = None) -> Study:
    """Read a study file and validate every variant's scenario; raises ScenarioError listing all problems.

    ``seeds`` replaces the file's ``seeds``; ``allow_large`` lifts :data:`MAX_VARIANTS` and :data:`MAX_RUNS`.
    """
    if other_kind(path, "study") is not None:
        raise ScenarioError([f"{path}: this is a shipped scenario, not a study: run it with turret-stab run {path}"])
    path = resolve(path, "study")
    doc = parse_toml(read_text_file(path, "study"), str(path))
    if "duration" in doc and "base" not in doc:
        raise ScenarioError([f"{path}: this is a scenario, not a study: run it with turret-stab run {path}"])
    changed = {"seeds": seeds} if seeds is not None and doc.get("seeds", 1) != seeds else {}
    if seeds is not None:
        doc["seeds"] = seeds
    plugins: tuple[str, ...] = ()
    if "plugins" in doc:  # first: the variants' kinds may be theirs
        plugins = load_all(doc["plugins"], f"{path}: plugins", base=path.parent)
    problems = [
        f"{path}: {short_repr(key)}: unknown key (expected one of {', '.join(STUDY_KEYS)})"
        for key in list(doc)[:50]
        if key not in STUDY_KEYS
    ]
    for key, what in (("name", "a string"), ("base", "the path of a scenario")):
        if not isinstance(doc.get(key), str):
            got = f"got {short_repr(doc[key])}, " if key in doc else ""
            problems.append(f"{path}: {key}: missing or not a string ({got}expected {what})")
    problems += _name_problems(doc.get("name"), f"{path}: name")
    for key in ("description", "reference"):
        if key in doc and not isinstance(doc[key], str):
            problems.append(f"{path}: {key}: wrong type (got {short_repr(doc[key])}, expected a string)")
    seeds = doc.get("seeds", 1)
    if not isinstance(seeds, int) or isinstance(seeds, bool) or not 1 <= seeds <= MAX_SEEDS:
        problems.append(
            f"{path}: seeds: out of range (got {short_repr(seeds)}, expected an integer from 1 to {MAX_SEEDS})"
        )
    duration = doc.get("duration")
    if duration is not None and not (is_finite_number(duration) and duration > 0):
        problems.append(f"{path}: duration: out of range (got {short_repr(duration)}, expected a positive number of "
                        "seconds, as --duration)")  # fmt: skip
        duration = None
    backend = doc.get("backend")
    if backend is not None and backend not in BACKENDS:
        problems.append(f"{path}: backend: unknown (got {short_repr(backend)}, expected one of {', '.join(BACKENDS)})")
        backend = None
    kind = doc.get("kind", "grid")
    if kind not in KINDS:
        problems.append(f"{path}: kind: unknown (got {short_repr(kind)}, expected one of {', '.join(KINDS)})")
    uncertain: list[Uncertain] = []
    if "uncertain" in doc:
        if kind != "monte_carlo":
            problems.append(f'{path}: uncertain: only a kind = "monte_carlo" study draws parameters')
        else:
            uncertain, found = parse_uncertain(doc["uncertain"], f"{path}: uncertain")
            problems += found
    if kind == "monte_carlo" and isinstance(seeds, int) and seeds == 1:
        problems.append(f"{path}: seeds: a Monte Carlo needs at least 2 replicates (got 1)")
    axes: list[SweepAxis] = []
    if kind == "sweep":
        problems += [f"{path}: {k}: a sweep's variants are its [[sweep]] values" for k in ("factors", "variant")
                     if k in doc]  # fmt: skip
        axes, found = parse_sweep(doc.get("sweep"), f"{path}: sweep")
        problems += found
    elif "sweep" in doc:
        problems.append(f'{path}: sweep: only a kind = "sweep" study has [[sweep]] axes')
    settings = None
    if kind == "tune":
        problems += [f"{path}: {k}: a tuning's trials come from its [space]" for k in ("factors", "variant")
                     if k in doc]  # fmt: skip
        settings, found = parse_tune(doc, str(path))
        problems += found
        if "metric" not in doc:
            problems.append(f"{path}: metric: missing (a tuning minimizes it: rate_rms, los.std_mrad, ...)")
    else:
        problems += [f'{path}: {k}: only a kind = "tune" study has it' for k in TUNE_KEYS if k in doc]
    metric = doc.get("metric", "")
    if not isinstance(metric, str):
        problems.append(f"{path}: metric: wrong type (got {short_repr(metric)}, expected a metric name)")
    factors = doc.get("factors", {})
    if not isinstance(factors, dict) or not all(
        isinstance(levels, dict) and levels and all(isinstance(o, dict) for o in levels.values())
        for levels in factors.values()
    ):
        problems.append(f"{path}: factors: expected [factors.NAME] tables of level = {{overrides table}}")
        factors = {}
    for factor, levels in factors.items():
        problems += _name_problems(factor, f"{path}: factors.{short_repr(factor)}")
        for level in levels:
            problems += _name_problems(level, f"{path}: factors.{short_repr(factor)}.{short_repr(level)}")
    for key in [u.key for u in uncertain] + [a.key for a in axes]:
        problems += _name_problems(key, f"{path}: {short_repr(key)}", limit=None)
    explicit = doc.get("variant", [])
    if not isinstance(explicit, list):
        problems.append(f"{path}: variant: expected [[variant]] tables (got {short_repr(explicit)})")
        explicit = []
    count = math.prod(len(levels) for levels in factors.values()) * bool(factors) + len(explicit)
    count += math.prod(len(a.values) for a in axes) * bool(axes)
    if count > MAX_VARIANTS and not allow_large:
        problems.append(
            f"{path}: too many variants (got {count}, expected at most {MAX_VARIANTS}; --allow-large runs it anyway)"
        )
    elif problems == [] and count * seeds > MAX_RUNS and not allow_large:
        problems.append(
            f"{path}: too many runs (got up to {count * seeds} = {count} variants x {seeds} seeds, expected at most "
            f"{MAX_RUNS}; --allow-large runs it anyway)"
        )
    if problems == [] and settings is not None and not allow_large:
        tune_runs = settings.trials * seeds + 2 * settings.validation_seeds
        if tune_runs > MAX_RUNS:
            problems.append(
                f"{path}: too many runs (got {tune_runs} = {settings.trials} trials x {seeds} seeds + 2 x "
                f"{settings.validation_seeds} validation seeds, expected at most {MAX_RUNS}; --allow-large runs it "
                "anyway)"
            )
    if problems:
        raise ScenarioError(problems)
    variants = []
    for combo in itertools.product(*(list(levels.items()) for levels in factors.values())) if factors else []:
        overrides: dict[str, Any] = {}
        for _, level_overrides in combo:
            overrides.update(level_overrides)
        levels = dict(zip(factors, (level for level, _ in combo), strict=True))
        variants.append(Variant("-".join(levels.values()), levels, overrides))
    for i, entry in enumerate(explicit):
        if not isinstance(entry, dict) or not isinstance(entry.get("name"), str):
            problems.append(f"{path}: variant[{i}]: expected a table with a name and overrides")
            continue
        unknown = [k for k in entry if k not in ("name", "overrides")]
        if unknown:
            problems.append(f"{path}: variant[{i}].{unknown[0]}: unknown key (expected name, overrides)")
        if not isinstance(entry.get("overrides", {}), dict):
            problems.append(
                f"{path}: variant[{i}].overrides: wrong type (got {short_repr(entry['overrides'])}, expected a table)"
            )
            continue
        found = _name_problems(entry["name"], f"{path}: variant[{i}].name")
        if found:
            problems += found
            continue
        variants.append(Variant(entry["name"], {}, dict(entry.get("overrides", {}))))
    for name, levels, overrides in sweep_variants(axes):
        found = _name_problems(name, f"{path}: sweep: variant {short_repr(name)}", limit=None)
        problems += found
        if not found:
            variants.append(Variant(name, levels, overrides))
    if not variants and not problems:
        variants.append(Variant("base", {}, {}))  # the base scenario alone (over its seeds)
    names = [v.name for v in variants]
    problems += [f"{path}: variant {n!r}: duplicate name" for n in sorted({n for n in names if names.count(n) > 1})]
    reference = doc.get("reference", "")
    first = next(iter(factors.values()), {})
    if reference and reference not in first and reference not in names:
        problems.append(f"{path}: reference: {reference!r} is neither a level of the first factor nor a variant")
    if problems:
        raise ScenarioError(problems)
    base = study_base(path, doc["base"])
    try:
        _document(base)  # a base that is no scenario file is one problem, not one per variant
    except ScenarioError as exc:
        raise ScenarioError([f"{path}: base: {line}" for line in exc.problems]) from None
    keys = list(factors) or [a.key for a in axes]
    study = Study(doc["name"], base, variants, keys, reference, doc.get("description", ""), seeds, kind, uncertain,
                  axes, metric, settings, plugins=plugins, duration=float(duration) if duration is not None else None,
                  backend=backend, source=Path(os.path.abspath(path)), overrides=changed)  # fmt: skip
    files = {Path(os.path.abspath(path)): "study", base: "base scenario"}
    files.update({Path(p): "plugin" for p in plugins if is_file(p)})

    def note(found: list[tuple[str, Path]]) -> None:
        for role, file in found:
            if role != "scenario":  # the base, noted above
                files.setdefault(Path(os.path.abspath(file)), role)

    if settings is not None:  # every searched key, at its low end (first choice) and at the start
        corner = {d.key: d.choices[0] if d.type == "choice" else d.low for d in settings.space}
        for what, overrides in (("space", corner), ("start", {**corner, **settings.start})):
            try:
                note(scenario_inputs(load_scenario(base, overrides)))
            except ScenarioError as exc:
                problems += [f"{path}: {what}: {line}" for line in exc.problems]
        for d in settings.space:  # the files every choice names (a choice of sim.model or hull.path)
            for choice in d.choices:
                with contextlib.suppress(ScenarioError):  # a choice that is no table key: its trials fail
                    note(document_inputs(apply_overrides(_document(base), {d.key: choice}), str(base)))
    for checked, variant in enumerate(variants, start=1):  # every variant (its first replicate) before any runs
        try:
            found = len(problems)
            vdoc = apply_overrides(_document(base), variant.overrides)
            for u in uncertain:
                at = lookup(vdoc, u.key)
                if u.relative and not is_finite_number(at):
                    problems.append(
                        f"{path}: uncertain.{u.key}.relative: the variant {variant.name!r} sets no number there to "
                        f"scale (got {short_repr(at)}): set it in the base scenario"
                    )
            if len(problems) > found:  # its replicates cannot be drawn
                continue
            loaded = load_scenario(base, variant.overrides)
            note(scenario_inputs(loaded))  # its MJCF and hull CSV
            load_scenario(base, study.replicate_overrides(variant, loaded.seed))
        except ScenarioError as exc:
            problems += [f"{path}: variant {variant.name!r}: {line}" for line in exc.problems]
            if len(problems) > MAX_VARIANT_PROBLEMS:
                unchecked = len(variants) - checked
                stopped = f"{path}: stopped after {len(problems)} problems; {unchecked} variants not checked"
                raise ScenarioError(problems, stopped) from None
    if metric and not problems:
        known = metric_names(load_scenario(base, variants[0].overrides))
        if metric not in known:
            close = difflib.get_close_matches(metric, known, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f" (expected one of {', '.join(known)})"
            problems.append(f"{path}: metric: unknown metric {metric!r}{hint}")
    if problems:
        raise ScenarioError(problems)
    return dataclasses.replace(study, inputs=tuple((role, file) for file, role in files.items()))


INPUT_LIMITS = {"MJCF": MAX_MJCF_BYTES, "hull CSV": MAX_RECORDED_BYTES}
"""Bytes an input of each role may have (the rest: :data:`~turret_stab.inputs.MAX_TOML_BYTES`)."""


def input_digests(study: Study) -> dict[str, str]:
    """What a study's results depend on besides its runs' specs, as a journal keeps it: ``"ROLE PATH"`` ->
    the sha256 of every file of ``study.inputs`` (the study, its base, every MJCF and hull CSV), and the
    versions of turret-stab, MuJoCo and numpy. Not numba's: the backends give bit-identical results, and a
    ``--backend`` is part of the specs."""
    import mujoco

    from . import __version__

    files = study.inputs or (("base scenario", study.base),)
    out = {f"{role} {file}": digest(file, INPUT_LIMITS.get(role, MAX_TOML_BYTES)) for role, file in files}
    return {**out, "turret-stab": __version__, "mujoco": mujoco.__version__, "numpy": np.__version__}


def metrics_problem(metrics: dict[str, Any]) -> str:
    """What is wrong with ``metrics`` as a run's metrics (a journal's record), or "": the scalar metrics
    must all be there (:func:`scalar_metrics`) and each a finite number or null."""
    try:
        flat = scalar_metrics(metrics)
    except (KeyError, TypeError, AttributeError, ValueError):
        return "its metrics lack the metrics of a run"
    bad = [k for k, v in flat.items() if v is not None and not is_finite_number(v)]
    return f"{len(bad)} of its metrics are not finite numbers" if bad else ""


def metric_names(scenario: Scenario) -> list[str]:
    """The scalar metrics a run of ``scenario`` reports (:func:`scalar_metrics`' keys)."""
    from .metrics import MetricsAccumulator

    return list(scalar_metrics(MetricsAccumulator(scenario).result()))


def is_deterministic(scenario: Scenario) -> bool:
    """True if the run does not depend on its seed: no channel has noise and the road, if any, has a seed of
    its own (a terrain without ``road_seed`` drives each seed over its own road)."""
    if getattr(scenario.hull, "kind", "") == "terrain" and scenario.hull.road_seed is None:
        return False
    tm = TurretModel.load(scenario.sim.model, scenario.sim.timestep)
    for i, axis in enumerate(scenario.axes):
        noise = axis.sensors.resolved(tm.sensor_noise(i, axis.resolved_reference(tm.layout.name)))
        if any(noise.values()):
            return False
    return True


def variant_seeds(study: Study, variant: Variant) -> tuple[list[int], bool]:
    """(seeds to run, deterministic) for ``variant``: one seed if it has no noise, else ``study.seeds``."""
    scenario = load_scenario(study.base, variant.overrides)
    if is_deterministic(scenario) and not study.uncertain:
        return [scenario.seed], True
    return [scenario.seed + i for i in range(study.seeds)], False


def run_key(variant: Variant, seed: int) -> str:
    """The name of one run of a study (unique: variant names are)."""
    return f"{variant.name}/seed={seed}"


def plan_runs(
    study: Study,
    duration: float | None = None,
    allow_unstable: bool = False,
    backend: str | None = None,
    run_timeout: float | None = None,
) -> tuple[list[tuple[list[int], bool]], list[RunSpec]]:
    """(per variant: its seeds and whether it is deterministic, every run of the study as a RunSpec with its
    time limit, :func:`run_time_limit`)."""
    plan = [variant_seeds(study, v) for v in study.variants]
    limits = [run_time_limit(study.base, v.overrides, duration, run_timeout) for v in study.variants]
    specs = [
        RunSpec(
            run_key(v, seed),
            str(study.base),
            study.replicate_overrides(v, seed),
            duration,
            allow_unstable,
            backend=backend,
            time_limit=limit,
            plugins=study.plugins,
        )
        for v, (seeds, _), limit in zip(study.variants, plan, limits, strict=True)
        for seed in seeds
    ]
    return plan, specs


def run_study(
    study: Study,
    jobs: int | None = 1,
    duration: float | None = None,
    progress: ProgressLine | None = None,
    executor: Executor | None = None,
    journal: Path | None = None,
    resume: bool = False,
    allow_unstable: bool = False,
    backend: str | None = None,
    run_timeout: float | None = None,
) -> list[dict[str, Any]]:
    """Run every variant over its seeds; one row per variant, in the study's order.

    Runs go to ``executor`` (default :func:`~turret_stab.execution.local_executor` of ``jobs``); each
    outcome updates ``progress`` and is appended to ``journal`` (a results.jsonl path) as it
    arrives. With ``resume`` the runs already in the journal are not run again. A row holds the
    variant's successful ``runs`` (seed and metrics each), its ``failures`` (seed, status, message),
    ``summary`` (:func:`summaries` over the successful runs) and, when the study has a reference,
    ``vs_reference`` (paired ratios, :func:`paired_ratios`). Rows are made from the JSON the journal
    holds, so a resumed study gives the same rows as an uninterrupted one; the journal is resumed only if
    its runs and its inputs (:func:`input_digests`) are the same, and an ``ok`` record only if its metrics
    are a run's (:func:`metrics_problem`). A run on a worker that takes
    longer than its time limit (``run_timeout`` s, or :func:`run_time_limit`) is recorded ``timeout``.
    ``duration`` and ``backend`` default to the study's own (its file's ``duration`` and ``backend``).
    """
    duration = duration if duration is not None else study.duration
    backend = backend if backend is not None else study.backend
    if executor is None:
        with_own = local_executor(jobs)
        try:
            return run_study(study, jobs, duration, progress, with_own, journal, resume, allow_unstable, backend,
                             run_timeout)  # fmt: skip
        finally:
            with_own.close()
    about = {"study": study.name, "base": str(study.base)}
    book = {"inputs": input_digests(study) if journal is not None else None, "check": metrics_problem}
    if study.kind == "tune":  # the trials are not known before they run: the journal is keyed by the settings
        about.update(settings=repr(study.tune), seeds=study.seeds, metric=study.metric, duration=duration,
                     allow_unstable=allow_unstable, **({"backend": backend} if backend else {}))  # fmt: skip
        with JournaledRuns(executor, journal, fingerprint([], about), resume, progress, **book) as runs:
            return run_tune(study, runs, duration, allow_unstable, backend, run_timeout)
    plan, specs = plan_runs(study, duration, allow_unstable, backend, run_timeout)
    note = few_seeds_note(study.seeds, any(not exact for _, exact in plan))
    if note and progress is not None:
        progress.warn(note)
    with JournaledRuns(executor, journal, fingerprint(specs, about), resume, progress, **book) as runs:
        runs.begin(len(specs), sum(s.key in runs.outcomes for s in specs))
        outcomes = runs.run(specs)
    drawn = {s.key: {"parameters": {u.key: s.overrides[u.key] for u in study.uncertain}} if study.uncertain else {}
             for s in specs}  # fmt: skip
    rows = []
    for v, (seeds, exact) in zip(study.variants, plan, strict=True):
        got = [(seed, outcomes[run_key(v, seed)]) for seed in seeds]
        runs = [{"seed": seed, "metrics": o.metrics, **drawn[run_key(v, seed)]} for seed, o in got if o.ok]
        failures = [{"seed": seed, "status": o.status, "message": o.message} for seed, o in got if not o.ok]
        rows.append(
            {
                "variant": v.name,
                "levels": v.levels,
                "overrides": v.overrides,
                "deterministic": exact,
                "runs": runs,
                "failures": failures,
                "summary": {k: x.as_dict() for k, x in summaries(runs, exact).items()},
            }
        )
    if study.reference:
        table = _groups(study, rows)[2]
        for row in rows:
            ref = table.get((study.reference, _group_of(study, row)))
            row["vs_reference"] = (
                {k: x.as_dict() for k, x in paired_ratios(ref, row).items()} if ref is not None else None
            )
    return rows


def failed_runs(rows: Any) -> list[str]:
    """One line per failed run of a study's rows: ``variant seed S: status: message``. A tuning's
    infeasible and failed trials are part of its search: it fails only if no trial completed."""
    if isinstance(rows, dict):
        return [] if rows["best"] is not None else ["tuning: no trial completed (all infeasible or failed)"]
    return [f"{r['variant']} seed {x['seed']}: {x['status']}: {x['message']}" for r in rows for x in r["failures"]]


def headline_metrics(rows: list[dict[str, Any]]) -> tuple[str, ...]:
    """The metrics a study's table, charts and paired ratios show: the paper's rate_rms and angle_rms, or
    a two-axis run's line-of-sight accuracy (1-sigma, both axes) and each axis's rate_rms."""
    with_runs = [r for r in rows if r["runs"]]
    if not with_runs:
        return ("rate_rms", "angle_rms")
    metrics = with_runs[0]["runs"][0]["metrics"]
    if "axes" not in metrics:
        return ("rate_rms", "angle_rms")
    return ("los.std_mrad", *(f"{axis}.rate_rms" for axis in metrics["axes"]))


def summaries(runs: list[dict[str, Any]], exact: bool = False) -> dict[str, Summary]:
    """Per scalar metric, the :class:`~turret_stab.stats.Summary` over the runs (seeds) of a variant; a
    positive metric (:func:`~turret_stab.units.is_positive`: an rms, a peak) has its interval on the logs."""
    flat = [scalar_metrics(r["metrics"]) for r in runs]
    if not flat:
        return {}
    return {k: summarize((f[k] for f in flat), exact=exact, positive=is_positive(k)) for k in flat[0]}


def paired_ratios(reference: dict[str, Any], row: dict[str, Any]) -> dict[str, Summary]:
    """``reference / variant`` per seed (the same seeds, hence paired) for the :func:`headline_metrics`,
    summarized as a positive quantity (its interval computed on the logs, :mod:`turret_stab.stats`).

    A deterministic side is paired with every seed of the other; both deterministic gives an exact ratio.
    """
    ref = {r["seed"]: r["metrics"] for r in reference["runs"]}
    own = {r["seed"]: r["metrics"] for r in row["runs"]}
    if reference["deterministic"]:
        ref = dict.fromkeys(own, next(iter(ref.values())))
    if row["deterministic"]:
        own = dict.fromkeys(ref, next(iter(own.values())))
    seeds = [s for s in own if s in ref]
    out = {}
    for key in headline_metrics([row]):
        ratios = []
        for s in seeds:
            a, b = scalar_metrics(ref[s]).get(key), scalar_metrics(own[s]).get(key)
            ratios.append(a / b if a is not None and b else None)
        out[key] = summarize(ratios, exact=reference["deterministic"] and row["deterministic"], positive=True)
    return out


def flat_row(row: dict[str, Any], factors: list[str]) -> dict[str, Any]:
    """A results.csv row: variant, factor levels, runs, and mean/std/interval of every metric."""
    out: dict[str, Any] = {"variant": row["variant"]}
    out.update({f: row["levels"].get(f, "") for f in factors})
    out["runs"] = len(row["runs"])
    out["failed"] = len(row["failures"])
    for key, x in row["summary"].items():
        out.update({f"{key}.{part}": x[part] for part in ("mean", "std", "ci95_low", "ci95_high")})
    for key, x in (row.get("vs_reference") or {}).items():
        out.update({f"{key}.ratio_to_reference.{part}": x[part] for part in ("mean", "ci95_low", "ci95_high")})
    return out


def write_results(study: Study, rows: Any, out: Path) -> list[str]:
    """A tuning's files (:func:`~turret_stab.tune.write_tune_results`); or results.json, results.csv,
    runs.csv (failed runs included, with their status) and a chart per headline metric (``rate_rms.png``,
    ...) in ``out``. Each file is written beside its name and renamed into place, results.json last: a
    folder with results.json holds a finished study. Returns the names written, in that order."""
    if study.kind == "tune":
        return write_tune_results(study, rows, out)
    per_run = [
        {"variant": r["variant"], "seed": run_["seed"], "status": "ok",
         **{f"parameter:{k}": x for k, x in run_.get("parameters", {}).items()}, **scalar_metrics(run_["metrics"])}
        for r in rows
        for run_ in r["runs"]
    ]  # fmt: skip
    per_run += [
        {"variant": r["variant"], "seed": x["seed"], "status": x["status"], "message": x["message"]}
        for r in rows
        for x in r["failures"]
    ]
    written = ["results.csv", "runs.csv"]
    _write_csv(out / "results.csv", [flat_row(r, study.factors) for r in rows])
    _write_csv(out / "runs.csv", per_run)
    units = sweep_units(study) if study.sweep else ()
    key_units = dict(zip((a.key for a in study.sweep), units, strict=True))
    for metric in headline_metrics(rows):
        name = f"{metric.replace('.', '_')}.png"
        _save(draw_bar_chart(study, rows, metric, key_units), out / name)
        written.append(name)
    if study.sweep:
        metric = study.metric or headline_metrics(rows)[0]
        unit, scale = chart_unit(metric)
        name = f"sweep_{metric.replace('.', '_')}"
        _save(draw_sweep(study.sweep, rows, metric, unit, scale, study.title, units, _rows_note(study, rows)),
              out / f"{name}.png")  # fmt: skip
        written.append(f"{name}.png")
        if len(study.sweep) == 2:
            _save(draw_sweep_map(study.sweep, rows, metric, unit, scale, study.title, units), out / f"{name}_map.png")
            written.append(f"{name}_map.png")
    doc = {"study": study.name, "base": str(study.base), "seeds": study.seeds, "window_s": study_windows(rows),
           "rows": rows}  # fmt: skip
    write_text(out / "results.json", json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return [*written, "results.json"]


def sweep_units(study: Study) -> tuple[str, ...]:
    """The unit of each swept key (:func:`~turret_stab.sweep.key_unit`, on the first variant's scenario)."""
    try:
        scenario = load_scenario(study.base, study.variants[0].overrides)
    except ScenarioError:
        return tuple("" for _ in study.sweep)
    return tuple(key_unit(scenario, a.key) for a in study.sweep)


def _group_of(study: Study, row: dict[str, Any]) -> str:
    """The row's levels of every factor but the first, joined: its group in tables and charts."""
    first = study.factors[0] if study.factors else None
    return "-".join(v for k, v in row["levels"].items() if k != first)


def _groups(study: Study, rows: list[dict[str, Any]]) -> tuple[list[str], list[str], dict[tuple[str, str], dict]]:
    """(bar labels = levels of the first factor, groups = the other levels joined, rows by (bar, group))."""
    first = study.factors[0] if study.factors else None
    table = {(r["levels"].get(first, r["variant"]), _group_of(study, r)): r for r in rows}
    bars = list(dict.fromkeys(bar for bar, _ in table))
    groups = list(dict.fromkeys(group for _, group in table))
    return bars, groups, table


def few_seeds_note(seeds: int, noisy: bool) -> str:
    """The warning of a study with noisy variants and fewer than :data:`~turret_stab.stats.MIN_SEEDS` seeds
    (its intervals rest on an assumption nothing can test), or ""."""
    if not noisy or seeds >= MIN_SEEDS:
        return ""
    if seeds == 1:
        return f"1 seed per noisy variant: no intervals (use at least {MIN_SEEDS} seeds: --seeds {MIN_SEEDS})"
    return (f"{seeds} seeds per noisy variant: the 95% intervals are unreliable below {MIN_SEEDS} seeds "
            f"(--seeds {MIN_SEEDS})")  # fmt: skip


def _rows_note(study: Study, rows: list[dict[str, Any]]) -> str:
    return few_seeds_note(study.seeds, any(not r["deterministic"] for r in rows))


PANEL_COLUMNS = 4
"""Panels per row of a bar chart, at most."""


def draw_bar_chart(
    study: Study, rows: list[dict[str, Any]], metric: str, key_units: dict[str, str] | None = None
) -> Figure:
    """Bars of the mean of ``metric`` over seeds with their 95% intervals, one panel per combination of the
    other factors (its own linear y axis from zero: a bar's height is its value), one bar per level of the
    first factor; the reference level's mean drawn as a dashed line across its panel and each other bar
    labelled above its interval with its paired ratio to it (reference / bar: above 1 is better). The legend
    is outside the panels, on the right; below :data:`~turret_stab.stats.MIN_SEEDS` seeds a note says the
    intervals are unreliable. Each panel is titled ``factor = level`` for the other factors, the factors
    labelled with their ``key_units`` (a sweep's keys: ``observer.obs2.k1 (1/s)``); an exact (noise-free)
    bar has no interval drawn."""
    unit, scale = chart_unit(metric)
    bars, groups, table = _groups(study, rows)
    first = study.factors[0] if study.factors else "variant"
    units = key_units or {}

    def named(key: str) -> str:  # a factor with its unit
        return f"{key} ({units[key]})" if units.get(key) else key

    titles = {}  # group -> "factor = level, ..." of the other factors
    for r in rows:
        titles.setdefault(_group_of(study, r), ", ".join(f"{k} = {v}" + (f" {units[k]}" if units.get(k) else "")
                                                         for k, v in r["levels"].items() if k != first))  # fmt: skip
    panel_width = max(2.8, 0.55 * len(bars) + 1.2)
    columns = max(1, min(math.ceil(math.sqrt(len(groups))), PANEL_COLUMNS, int(18 // panel_width)))
    lines = math.ceil(len(groups) / columns)
    fig = Figure(figsize=(columns * panel_width + 2.8, 2.9 * lines + 1.2), layout="constrained")
    grid = fig.subplots(lines, columns, squeeze=False, sharex=True)
    for extra in grid.ravel()[len(groups) :]:
        extra.remove()
    x = np.arange(len(bars), dtype=float)
    handles: dict[str, Any] = {}

    def part(cell: dict[str, Any] | None, key: str) -> float:
        value = ((cell or {}).get("summary", {}).get(metric) or {}).get(key)
        return value * scale if value is not None else math.nan

    for gi, (ax, group) in enumerate(zip(grid.ravel(), groups, strict=False)):
        cells = [table.get((bar, group)) for bar in bars]
        mean, low, high = (np.array([part(c, key) for c in cells]) for key in ("mean", "ci95_low", "ci95_high"))
        for i, bar in enumerate(bars):
            if np.isfinite(mean[i]):
                handles[bar] = ax.bar(x[i], mean[i], 0.75, color=f"C{i % 10}", label=bar)
        exact = np.array([bool(((c or {}).get("summary", {}).get(metric) or {}).get("exact")) for c in cells])
        has = np.isfinite(low) & np.isfinite(high) & ~exact  # an exact value's interval is the value itself
        if has.any():  # drawn from low to high: an interval need not be symmetric about the mean
            ax.errorbar(x[has], (low[has] + high[has]) / 2, yerr=(high[has] - low[has]) / 2, fmt="none", ecolor="k",
                        elinewidth=0.9, capsize=3)  # fmt: skip
        tops = np.where(has, np.fmax(high, mean), mean)
        for i, (cell, top) in enumerate(zip(cells, tops, strict=True)):
            ratio = ((cell or {}).get("vs_reference") or {}).get(metric)
            if ratio and ratio["mean"] is not None and np.isfinite(top) and bars[i] != study.reference:
                ax.annotate(f"{ratio['mean']:.2g}x", (x[i], top), xytext=(0, 2), textcoords="offset points",
                            ha="center", va="bottom", fontsize=8,
                            bbox={"fc": "white", "ec": "none", "alpha": 0.8, "pad": 0.5})  # fmt: skip
        ref = table.get((study.reference, group))
        if ref is not None and np.isfinite(part(ref, "mean")):
            handles[f"{study.reference} (reference)"] = ax.axhline(part(ref, "mean"), color="k", ls="--", lw=1.1)
        top = float(np.nanmax(tops)) if np.isfinite(tops).any() else 1.0
        ax.set_ylim(0.0, 1.2 * top if top > 0 else 1.0)  # room for the ratio labels
        ax.set_xlim(-0.6, len(bars) - 0.4)
        if titles.get(group):
            ax.set_title(titles[group], fontsize=9)
        if gi % columns == 0:
            ax.set_ylabel(f"{metric} ({unit})")
        ax.grid(axis="y", alpha=0.3)
    for ax in grid.ravel()[: len(groups)]:
        ax.set_xticks(x, bars, rotation=30, ha="right", fontsize=8)
        ax.set_xlabel(named(first))
        ax.tick_params(axis="x", labelbottom=True)
    about = [f"mean over {study.seeds} seeds, 95% interval"] if study.seeds > 1 else []
    if study.reference:
        about.append(f"label: {study.reference} / bar, above 1 is better")
    fig.suptitle(f"{study.title}: {metric}" + (f" ({'; '.join(about)})" if about else ""), fontsize=10)
    # beside the panels, centred on them: clear of the title above
    fig.legend(list(handles.values()), list(handles), loc="outside right center", fontsize=8, title=named(first))
    note = _rows_note(study, rows)
    if note:
        fig.supxlabel(f"warning: {note}", fontsize=8, color="C3")
    return fig


def format_table(study: Study, rows: Any) -> str:
    """The printed table: per variant its successful runs (and failed ones), the headline metrics (mean ± std
    over seeds, in the units of :mod:`turret_stab.units`) and, with a reference, their paired ratios to it
    (reference / variant: mean and 95% interval); below :data:`~turret_stab.stats.MIN_SEEDS` seeds a last
    line warns that the intervals are unreliable."""
    if study.kind == "tune":
        return format_tune(study, rows)
    keys = headline_metrics(rows)
    windows = study_windows(rows)
    window = ("metrics window " + ", ".join(f"{a:g}-{b:g} s" for a, b in windows)) if windows else "no run finished"
    w = max(len("variant"), *(len(r["variant"]) for r in rows)) + 2
    heads = [f"{k} ({chart_unit(k)[0]})" for k in keys]
    cw = max(20, *(len(h) + 2 for h in heads))
    ratios_head = f"  {study.reference} / variant:" if study.reference else ""
    lines = [f"  {window}", f"  {'variant':<{w}}{'runs':>5}" + "".join(f"{h:>{cw}}" for h in heads) + ratios_head]
    if study.reference:
        lines.append(f"  {'':<{w + 5 + cw * len(keys)}}" + "".join(f"{k:<28}" for k in keys))
    for row in rows:
        values = [_summary(row["summary"][k]).format(chart_unit(k)[1]) if k in row["summary"] else "-" for k in keys]
        runs = f"{len(row['runs'])}" + (f" ({len(row['failures'])} failed)" if row["failures"] else "")
        line = f"  {row['variant']:<{w}}{runs:>5}" + "".join(f"{v:>{cw}}" for v in values)
        if study.reference:
            is_ref = row["variant"] == study.reference or (
                study.factors and row["levels"].get(study.factors[0]) == study.reference
            )
            ratios = ["(reference)"] if is_ref else [_ratio_text((row.get("vs_reference") or {}).get(k)) for k in keys]
            line += "  " + "".join(f"{r:<28}" for r in ratios)
        lines.append(line.rstrip())
    note = _rows_note(study, rows)
    if note:
        lines.append(f"  warning: {note}")
    return "\n".join(lines)


def _ratio_text(ratio: dict[str, Any] | None) -> str:
    if ratio is None or ratio["mean"] is None:
        return "-"
    if ratio["exact"] or ratio["ci95_low"] is None:
        return f"{ratio['mean']:.3g}x"
    return f"{ratio['mean']:.3g}x [{ratio['ci95_low']:.3g}, {ratio['ci95_high']:.3g}]"


def _summary(d: dict[str, Any]) -> Summary:
    return Summary(**{k: (float("nan") if v is None else v) for k, v in d.items()})
