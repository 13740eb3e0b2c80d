"""Gain tuning studies: optuna's TPE over scenario keys, each trial a metric averaged over seeds.

A study of ``kind = "tune"`` names the ``metric`` to minimize, the search ``[space]`` and the budget::

    kind = "tune"
    metric = "rate_rms"              # minimized: its mean over the study's seeds (common to all trials)
    seeds = 4
    trials = 48
    batch = 4                        # trials asked together and run in parallel (not --jobs: see below)
    sampler_seed = 1
    validation_seeds = 16            # the best and the start re-run on fresh seeds, paired

    [space."observer.obs2.k1"]       # float | int: low, high, log; choice: choices
    type = "float"
    low = 10.0
    high = 1000.0
    log = true

    [start]                          # the first trial (e.g. the paper's gains)
    "observer.obs2.k1" = 90.0

Trials are asked from optuna in batches of ``batch`` (ask/tell; optuna's own ``n_jobs`` threads are
never used, MuJoCo's callbacks are process-global), their runs go to the study's executor, and they
are told in trial order: the same study gives the same trials on any executor and any ``--jobs``. A
trial that the stability pre-check refuses is recorded as ``infeasible`` (no value, so TPE learns
nothing from a made-up number); one that diverges or raises as ``failed``. Seeds are shared by all
trials (common random numbers), so trials are compared on the same noise. The best trial's mean is
optimistic (it won on those seeds): ``validation_seeds`` re-runs the best and the start trial on
fresh seeds, paired, for an unbiased comparison.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any

from .errors import ScenarioError, name_problems, short_repr
from .params import KeyDoc, is_finite_number, is_number
from .studyio import chart_unit, run_time_limit, scalar_metrics, write_csv, write_text
from .studyio import save_figure as _save
from .units import is_positive

SPACE_TYPES = ("float", "int", "choice")
TUNE_KEYS = ("space", "trials", "batch", "sampler_seed", "start", "validation_seeds")
MAX_TRIALS = 10_000
MAX_BATCH = 64
VALIDATION_SEED_OFFSET = 1_000_000
"""Validation replicates use seeds from the base seed plus this, apart from every tuning seed."""
TUNE_KEY_DOCS = {
    "space": KeyDoc("tables", "required", '[space."KEY"]: the searched scenario keys (see below)'),
    "trials": KeyDoc("integer", "32", "trials TPE runs, each over the study's seeds", allowed=f"1 to {MAX_TRIALS}"),
    "batch": KeyDoc(
        "integer",
        "2",
        "trials asked together and run in parallel (the results do not depend on --jobs)",
        allowed=f"1 to {MAX_BATCH}",
    ),
    "sampler_seed": KeyDoc("integer", "0", "the TPE sampler's seed", allowed="0 to 2^32 - 1"),
    "start": KeyDoc(
        "table",
        "{}",
        "[start]: the first trial (e.g. the paper's gains)",
        allowed="searched keys, values inside the space",
    ),
    "validation_seeds": KeyDoc(
        "integer",
        "0",
        "the best and the start trial re-run on this many fresh seeds, paired (needs [start])",
        allowed="0 to 10000",
    ),
}
"""The reference of each of :data:`TUNE_KEYS` (``kind = "tune"`` only)."""
SPACE_KEY_DOCS = {
    "type": KeyDoc("string", "required", "a number, an integer, or one of the choices", allowed=", ".join(SPACE_TYPES)),
    "low": KeyDoc("number", "required", "float, int: lower end", allowed="finite (an integer for int)"),
    "high": KeyDoc("number", "required", "float, int: upper end", allowed="above low"),
    "log": KeyDoc("boolean", "false", "float, int: sample in log space", allowed="true needs low > 0"),
    "choices": KeyDoc("array", "required", "choice: the values tried", allowed="2 or more distinct values"),
}
"""The keys of a ``[space."KEY"]`` table: float and int take type, low, high, log; choice takes type, choices."""


@dataclass(frozen=True)
class Dimension:
    """One searched key: ``float``/``int`` in [low, high] (``log``: sampled in log space) or a ``choice``."""

    key: str
    type: str
    low: float = math.nan
    high: float = math.nan
    log: bool = False
    choices: tuple[Any, ...] = ()

    def contains(self, value: Any) -> bool:
        if self.type == "choice":
            return value in self.choices
        number = is_number(value)
        return number and (self.type == "float" or isinstance(value, int)) and self.low <= value <= self.high

    def distribution(self) -> Any:
        import optuna

        if self.type == "choice":
            return optuna.distributions.CategoricalDistribution(list(self.choices))
        if self.type == "int":
            return optuna.distributions.IntDistribution(int(self.low), int(self.high), log=self.log)
        return optuna.distributions.FloatDistribution(self.low, self.high, log=self.log)


@dataclass(frozen=True)
class TuneSettings:
    space: list[Dimension]
    trials: int = 32
    batch: int = 2
    sampler_seed: int = 0
    start: dict[str, Any] = field(default_factory=dict)
    validation_seeds: int = 0


def _usable_bound(value: Any, kind: str) -> bool:
    """A finite number, and an integer for an ``int`` dimension."""
    return is_finite_number(value) and (kind != "int" or isinstance(value, int))


def _count(doc: dict, key: str, default: int, low: int, high: int, where: str, problems: list[str]) -> int:
    v = doc.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
        problems.append(f"{where}: {key}: out of range (got {short_repr(v)}, expected an integer from {low} to {high})")
        return default
    return v


def parse_tune(doc: dict[str, Any], where: str) -> tuple[TuneSettings | None, list[str]]:
    """(the tuning settings of a study document, problems as one-line ``where: key: ...`` messages)."""
    problems: list[str] = []
    table = doc.get("space")
    if not isinstance(table, dict) or not table:
        return None, [f'{where}: space: expected [space."KEY"] tables, one per searched scenario key']
    space = []
    for key, spec in table.items():
        at = f"{where}: space.{key}"
        found = name_problems(key, f"{where}: space.{short_repr(key)}", None)
        if found:
            problems += found
            continue
        if not isinstance(spec, dict):
            problems.append(f"{at}: expected a table with type and its range (got {short_repr(spec)})")
            continue
        kind = spec.get("type")
        if kind not in SPACE_TYPES:
            problems.append(f"{at}.type: unknown (got {short_repr(kind)}, expected one of {', '.join(SPACE_TYPES)})")
            continue
        allowed = ("type", "choices") if kind == "choice" else ("type", "low", "high", "log")
        problems += [f"{at}.{k}: unknown key (expected {', '.join(allowed)})" for k in spec if k not in allowed]
        if kind == "choice":
            choices = spec.get("choices")
            if not isinstance(choices, list) or len(choices) < 2 or len({repr(c) for c in choices}) < len(choices):
                problems.append(f"{at}.choices: expected 2 or more distinct values (got {short_repr(choices)})")
                continue
            bad = [c for c in choices if name_problems(c, "", None)]
            if bad:
                problems += name_problems(bad[0], f"{at}.choices", None)
                continue
            space.append(Dimension(key, kind, choices=tuple(choices)))
            continue
        low, high, log = spec.get("low"), spec.get("high"), spec.get("log", False)
        bad = [n for n, v in (("low", low), ("high", high)) if not _usable_bound(v, kind)]
        problems += [f"{at}.{n}: missing or not a finite {'integer' if kind == 'int' else 'number'}" for n in bad]
        if not isinstance(log, bool):
            problems.append(f"{at}.log: wrong type (got {short_repr(log)}, expected true or false)")
            log = False
        if bad:
            continue
        if not low < high:
            problems.append(f"{at}.high: not above low (got low {low:g}, high {high:g})")
        elif log and low <= 0:
            problems.append(f"{at}.low: a log range needs low > 0 (got {low:g})")
        space.append(Dimension(key, kind, float(low) if kind == "float" else low, float(high) if kind == "float" else
                               high, log))  # fmt: skip
    trials = _count(doc, "trials", 32, 1, MAX_TRIALS, where, problems)
    batch = _count(doc, "batch", 2, 1, MAX_BATCH, where, problems)
    sampler_seed = _count(doc, "sampler_seed", 0, 0, 2**32 - 1, where, problems)
    validation = _count(doc, "validation_seeds", 0, 0, 10_000, where, problems)
    start = doc.get("start", {})
    if not isinstance(start, dict):
        problems.append(f"{where}: start: expected a table of searched keys and their values")
        start = {}
    dims = {d.key: d for d in space}
    for key, value in start.items():
        if key not in dims:
            problems.append(f"{where}: start.{key}: not a key of the space (expected one of {', '.join(dims)})")
        elif not dims[key].contains(value):
            d = dims[key]
            expected = ", ".join(map(repr, d.choices)) if d.type == "choice" else f"{d.type} in [{d.low:g}, {d.high:g}]"
            problems.append(f"{where}: start.{key}: outside the space (got {short_repr(value)}, expected {expected})")
    if validation and not start:
        problems.append(f"{where}: validation_seeds: compares the best trial with the start: give a [start] trial")
    return TuneSettings(space, trials, batch, sampler_seed, dict(start), validation), problems


def sampler_study(settings: TuneSettings) -> Any:
    """The optuna study (TPE, seeded; the start trial enqueued), or a clear error if optuna is missing."""
    try:
        import optuna
    except ImportError:
        raise ScenarioError(["tuning needs optuna, an optional extra: pip install 'turret-stab[tune]'"]) from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # constant_liar: trials asked together (a batch) are spread out instead of piling on one point. optuna 4.x
    # marks it experimental (stable from 5.0): said once per study, it is noise, not news.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        sampler = optuna.samplers.TPESampler(seed=settings.sampler_seed, constant_liar=True)
    study = optuna.create_study(direction="minimize", sampler=sampler)
    if settings.start:
        study.enqueue_trial(settings.start)
    return study


def _trial_record(number: int, params: dict[str, Any], outcomes: list[Any], seeds: list[int], metric: str) -> dict:
    """A trial as results.json keeps it: state, the metric per seed, its summary and any failures."""
    from .stats import summarize

    failures = [{"seed": s, "status": o.status, "message": o.message} for s, o in zip(seeds, outcomes, strict=True)
                if not o.ok]  # fmt: skip
    values = [scalar_metrics(o.metrics).get(metric) if o.ok else None for o in outcomes]
    if any(f["status"] == "refused" for f in failures):
        state = "infeasible"
    elif failures or any(v is None for v in values):
        state = "failed"
    else:
        state = "complete"
    summary = summarize(values, positive=is_positive(metric)).as_dict()
    value = summary["mean"] if state == "complete" else None
    return {"number": number, "params": params, "state": state, "value": value, "values": values,
            "summary": summary, "failures": failures}  # fmt: skip


def run_tune(
    study: Any,
    runs: Any,
    duration: float | None,
    allow_unstable: bool,
    backend: str | None = None,
    run_timeout: float | None = None,
) -> dict[str, Any]:
    """Tune ``study`` (kind = "tune"): every trial's runs through ``runs`` (a JournaledRuns), told to TPE in
    trial order; then the validation of the best against the start. Returns the results document."""
    import optuna

    from .execution import RunSpec, time_limit
    from .scenario import load_scenario
    from .stats import summarize

    settings: TuneSettings = study.tune
    sampler = sampler_study(settings)
    distributions = {d.key: d.distribution() for d in settings.space}
    base_seed = load_scenario(study.base).seed
    seeds = [base_seed + i for i in range(study.seeds)]
    runs.begin(settings.trials * len(seeds) + 2 * settings.validation_seeds, len(runs.outcomes))

    limits: dict[str, float] = {}

    def spec(key: str, params: dict[str, Any], seed: int) -> RunSpec:
        text = repr(sorted(params.items()))
        if text not in limits:
            try:
                limits[text] = run_time_limit(study.base, params, duration, run_timeout)
            except ScenarioError:  # the run itself reports it
                limits[text] = run_timeout if run_timeout is not None else time_limit(0)
        return RunSpec(key, str(study.base), {**params, "seed": seed}, duration, allow_unstable, backend,
                       limits[text], plugins=getattr(study, "plugins", ()))  # fmt: skip

    trials: list[dict[str, Any]] = []
    for first in range(0, settings.trials, settings.batch):
        asked = [sampler.ask(distributions) for _ in range(min(settings.batch, settings.trials - first))]
        specs = {t.number: [spec(f"trial{t.number}/seed={s}", t.params, s) for s in seeds] for t in asked}
        outcomes = runs.run([sp for group in specs.values() for sp in group])
        for t in asked:
            record = _trial_record(t.number, t.params, [outcomes[sp.key] for sp in specs[t.number]], seeds,
                                   study.metric)  # fmt: skip
            if record["state"] == "complete":
                sampler.tell(t, record["value"])
            else:
                sampler.tell(t, state=optuna.trial.TrialState.FAIL)
            trials.append(record)
    complete = [t for t in trials if t["state"] == "complete"]
    best = min(complete, key=lambda t: (t["value"], t["number"])) if complete else None
    doc: dict[str, Any] = {"study": study.name, "base": str(study.base), "metric": study.metric, "seeds": seeds,
                           "best": best, "start": trials[0] if settings.start else None, "trials": trials}  # fmt: skip
    doc["importance"] = _importance(sampler, len(settings.space), len(complete))
    doc["validation"] = None
    if settings.validation_seeds and best is not None:
        fresh = [base_seed + VALIDATION_SEED_OFFSET + i for i in range(settings.validation_seeds)]
        pairs = {name: [spec(f"validate-{name}/seed={s}", params, s) for s in fresh]
                 for name, params in (("best", best["params"]), ("start", settings.start))}  # fmt: skip
        got = runs.run([sp for group in pairs.values() for sp in group])

        def metric_of(name: str) -> list[float | None]:
            return [scalar_metrics(got[sp.key].metrics).get(study.metric) if got[sp.key].ok else None
                    for sp in pairs[name]]  # fmt: skip

        b, s0 = metric_of("best"), metric_of("start")
        positive = is_positive(study.metric)
        doc["validation"] = {
            "seeds": fresh,
            "best": summarize(b, positive=positive).as_dict(),
            "start": summarize(s0, positive=positive).as_dict(),
            "start_over_best": summarize(
                (x / y if x is not None and y else None for x, y in zip(s0, b, strict=True)), positive=positive
            ).as_dict(),
        }
    return doc


def _importance(sampler: Any, dimensions: int, complete: int) -> dict[str, float] | None:
    """PED-ANOVA parameter importances (deterministic, no scikit-learn), or None with fewer than two
    searched keys or four complete trials."""
    import optuna

    if dimensions < 2 or complete < 4:
        return None
    with warnings.catch_warnings():  # experimental in optuna 4.x, stable from 5.0
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        evaluator = optuna.importance.PedAnovaImportanceEvaluator()
    return {k: float(v) for k, v in optuna.importance.get_param_importances(sampler, evaluator=evaluator).items()}


def best_scenario_text(study: Any, best: dict[str, Any]) -> str:
    """The base scenario with the best trial's values, as a runnable TOML file (paths made absolute)."""
    from pathlib import Path

    from .provenance import portable
    from .scenario import apply_overrides, parse_toml, read_text_file, to_toml

    doc = apply_overrides(parse_toml(read_text_file(study.base, "scenario"), str(study.base)), best["params"])
    doc = portable(doc, Path(study.base).parent, getattr(study, "plugins", ()))
    doc["name"] = f"{doc.get('name', 'scenario')}-tuned"
    values = ", ".join(f"{k} = {v:.6g}" if isinstance(v, float) else f"{k} = {v!r}" for k, v in best["params"].items())
    header = f"# Best trial {best['number']} of tuning study {study.name!r}: {values}\n"
    header += f"# {study.metric} = {best['value']:.6g} (mean over seeds {', '.join(map(str, best_seeds(study)))})\n"
    return header + to_toml(doc)


def best_seeds(study: Any) -> list[int]:
    from .scenario import load_scenario

    s0 = load_scenario(study.base).seed
    return [s0 + i for i in range(study.seeds)]


def write_tune_results(study: Any, doc: dict[str, Any], out: Any) -> list[str]:
    """trials.csv, best.toml (if a trial completed), history.png, importance.png (two or more keys and four
    complete trials) and results.json in ``out``; returns the names written, in that order."""
    import json

    keys = [d.key for d in study.tune.space]
    rows = [{"number": t["number"], "state": t["state"], **{k: t["params"].get(k) for k in keys}, "value": t["value"],
             "std": t["summary"]["std"], "message": "; ".join(f["message"] for f in t["failures"][:1])}
            for t in doc["trials"]]  # fmt: skip
    write_csv(out / "trials.csv", rows)
    written = ["trials.csv"]
    if doc["best"] is not None:
        write_text(out / "best.toml", best_scenario_text(study, doc["best"]))
        written.append("best.toml")
    unit, scale = chart_unit(study.metric)
    _save(draw_history(doc, unit, scale, getattr(study, "title", study.name)), out / "history.png")
    written.append("history.png")
    if doc["importance"]:
        _save(draw_importance(doc["importance"], study.metric), out / "importance.png")
        written.append("importance.png")
    write_text(out / "results.json", json.dumps(doc, indent=2, allow_nan=False) + "\n")
    return [*written, "results.json"]


def draw_history(doc: dict[str, Any], unit: str, scale: float, title: str | None = None) -> Any:
    """Each complete trial's value (log scale), the best so far as a step line, infeasible and failed trials
    marked along the top, the start trial circled; ``title`` (default: the study's name) heads it."""
    import numpy as np
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, 4.8), layout="constrained")
    ax = fig.subplots()
    done = [t for t in doc["trials"] if t["state"] == "complete"]
    x = np.array([t["number"] for t in done])
    y = np.array([t["value"] * scale for t in done])
    ax.plot(x, y, "o", color="C0", ms=4, label="trial (mean over seeds)")
    if len(done):
        ax.step(x, np.minimum.accumulate(y), where="post", color="C1", label="best so far")
    top = float(np.max(y)) * 1.5 if len(done) else 1.0
    for state, marker, color in (("infeasible", "x", "C3"), ("failed", "v", "C4")):
        xs = [t["number"] for t in doc["trials"] if t["state"] == state]
        if xs:
            ax.plot(xs, [top] * len(xs), marker, color=color, label=f"{state} ({len(xs)})")
    if doc["start"] is not None and doc["start"]["state"] == "complete":
        ax.plot([0], [doc["start"]["value"] * scale], "o", mfc="none", mec="k", ms=10, label="start")
    ax.set_yscale("log")  # points, not bars: a log axis has no floor to mislead
    if (y > 0).any():  # whole decades at both ends: at least two labelled decade lines
        ax.set_ylim(10.0 ** np.floor(np.log10(np.min(y[y > 0]))), 10.0 ** np.ceil(np.log10(top * 1.01)))
    ax.set_xlabel("trial number")
    ax.set_ylabel(f"{doc['metric']} ({unit}, log scale)" if unit else f"{doc['metric']} (log scale)")
    ax.set_title(f"{title or doc['study']}: optimization history ({len(doc['trials'])} trials)", fontsize=10)
    ax.grid(alpha=0.5, which="major")  # the decades
    ax.grid(alpha=0.15, which="minor")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return fig


def draw_importance(importance: dict[str, float], metric: str) -> Any:
    """Horizontal bars of the PED-ANOVA importances (they sum to 1)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 1.0 + 0.5 * len(importance)), layout="constrained")
    ax = fig.subplots()
    keys = list(importance)[::-1]
    ax.barh(keys, [importance[k] for k in keys], color="C0")
    ax.set_xlabel(f"importance for {metric} (PED-ANOVA, fraction: sums to 1)")
    ax.set_ylabel("searched key")
    ax.set_xlim(0, 1)
    return fig


def format_tune(study: Any, doc: dict[str, Any]) -> str:
    """The printed summary: trials by state, the best trial against the start, and the validation."""

    unit, scale = chart_unit(study.metric)
    states = {s: sum(t["state"] == s for t in doc["trials"]) for s in ("complete", "infeasible", "failed")}
    lines = [f"  {len(doc['trials'])} trials: " + ", ".join(f"{n} {s}" for s, n in states.items())]

    def show(name: str, t: dict[str, Any] | None) -> None:
        if t is None:
            return
        params = ", ".join(f"{k} = {v:.4g}" if isinstance(v, float) else f"{k} = {v}" for k, v in t["params"].items())
        value = "-" if t["value"] is None else f"{t['value'] * scale:.4g} ± {(t['summary']['std'] or 0) * scale:.2g}"
        lines.append(f"  {name:<6} trial {t['number']:<4} {study.metric} {value} {unit}  ({params})")

    show("best", doc["best"])
    show("start", doc["start"])
    v = doc["validation"]
    if v is not None and v["start_over_best"]["ci95_low"] is not None:
        r = v["start_over_best"]
        lines.append(f"  on {len(v['seeds'])} fresh seeds: start / best = {r['mean']:.3g}x "
                     f"[{r['ci95_low']:.3g}, {r['ci95_high']:.3g}] ({r['interval']})")  # fmt: skip
    return "\n".join(lines)
