"""What an output folder was made from: the resolved scenario or study as runnable TOML, and provenance.json.

Every output folder of ``run`` and ``response``, each run folder of ``reproduce`` and every ``compare`` study
folder gets

* ``scenario.toml`` (a run): its scenario file after every override (``--set``, ``--seed``, ``--duration``
  with the ``metrics_start`` it gave, ``--backend``), with the MJCF path, a recorded hull's CSV and plugin
  files made absolute and the ``--plugin`` modules in its ``plugins`` key: ``turret-stab run scenario.toml``
  runs it again, anywhere, to the same ``metrics.json``, byte for byte;
* the same two files for ``response``: scenario.toml, and provenance.json with the axis, the frequencies and each
  run's duration and window (``again``: the command that measures it again from scenario.toml);
* ``study.toml`` and ``base.toml`` (a study): the study with its ``seeds``, ``duration``, ``backend`` and
  ``plugins`` as the command had them, naming ``base.toml``, its base scenario made portable the same way;
* ``provenance.json``: the command line, the options that changed the run (``overrides``) and the overrides
  that changed a value of the file (``changed``), the seed, duration and metrics window, the versions of
  turret-stab, MuJoCo, numpy, numba and Python, the backend that ran, the plugins imported, the start (UTC,
  ISO 8601) and the wall time in s.
"""

from __future__ import annotations

import datetime
import json
import os
import platform
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .plugins import is_file, loaded, merged, normalize

SCENARIO_FILE = "scenario.toml"
STUDY_FILE = "study.toml"
BASE_FILE = "base.toml"
PROVENANCE_FILE = "provenance.json"
MAX_TITLE_CHARS = 110
"""Characters of the overrides a figure's title shows (the rest: "...")."""


def now_utc() -> str:
    """The time now, UTC, ISO 8601 to the second (``2025-01-31T12:00:00+00:00``)."""
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def versions() -> dict[str, str | None]:
    """The versions a run's numbers depend on (numba's: None if it is not installed)."""
    import mujoco
    import numpy

    from . import __version__

    try:
        from importlib.metadata import PackageNotFoundError, version

        numba = sys.modules["numba"].__version__ if "numba" in sys.modules else version("numba")
    except (PackageNotFoundError, AttributeError):
        numba = None
    return {"turret-stab": __version__, "mujoco": mujoco.__version__, "numpy": numpy.__version__, "numba": numba,
            "python": platform.python_version()}  # fmt: skip


def _absolute(value: str, folder: Path) -> str:
    return value if Path(value).is_absolute() else str((folder / value).resolve())


def portable(doc: dict[str, Any], folder: str | Path, plugins: Sequence[str] = ()) -> dict[str, Any]:
    """Scenario document ``doc`` (of a file in ``folder``) runnable from any folder: a path-like MJCF name and a
    recorded hull's CSV made absolute, its ``plugins`` too, with ``plugins`` (normalized) added. Changes
    ``doc`` in place and returns it."""
    folder = Path(folder)
    sim, hull = doc.get("sim"), doc.get("hull")
    if isinstance(sim, dict) and isinstance(sim.get("model"), str):
        model = sim["model"]
        if model.endswith(".xml") or "/" in model:
            sim["model"] = _absolute(model, folder)
    if isinstance(hull, dict) and hull.get("kind") == "recorded" and isinstance(hull.get("path"), str):
        base = hull.pop("base", None)
        hull["path"] = _absolute(hull["path"], Path(base) if isinstance(base, str) and base else folder)
    own = doc.get("plugins", [])
    own = [normalize(p, folder) if isinstance(p, str) else p for p in own] if isinstance(own, list) else own
    if own or plugins:
        doc["plugins"] = merged(own if isinstance(own, list) else [], plugins)
    return doc


def portable_overrides(overrides: dict[str, Any], folder: str | Path) -> dict[str, Any]:
    """A study's overrides with a relative MJCF path or hull CSV (``sim.model``, ``hull.path``, or inside a whole
    ``sim`` or ``hull`` table) made absolute against ``folder``, the base scenario's, so that they name the same
    files from a copy of the base elsewhere."""
    out = dict(overrides)
    for key, value in overrides.items():
        if key.endswith(("sim.model", "hull.path")) and isinstance(value, str) and (
            value.endswith(".xml") or "/" in value or key.endswith("hull.path")
        ):  # fmt: skip
            out[key] = _absolute(value, Path(folder))
        elif key.endswith(("sim", "hull")) and isinstance(value, dict):
            out[key] = portable({key.rpartition(".")[2]: dict(value)}, folder)[key.rpartition(".")[2]]
    return out


def scenario_text(path: str | Path, overrides: dict[str, Any], plugins: Sequence[str] = (), header: str = "") -> str:
    """The scenario file ``path`` (or shipped name) with ``overrides`` (as :func:`~turret_stab.scenario.load_scenario`
    applies them: :func:`~turret_stab.scenario.resolved_overrides`) as runnable TOML (:func:`portable`)."""
    from .scenario import _scenario_text, apply_overrides, parse_toml, to_toml

    text, source = _scenario_text(path)
    doc = portable(apply_overrides(parse_toml(text, source), overrides), Path(source).parent, plugins)
    return header + to_toml(doc)


def run_header(scenario: Any, command: Sequence[str]) -> str:
    """The comment lines at the top of a run's scenario.toml."""
    from .errors import safe_text

    source = os.path.abspath(scenario.source) if not scenario.source.startswith("<") else scenario.source
    lines = [f"# The scenario {scenario.name!r} as it ran: {source}" + override_text(scenario.overrides, ""),
             f"# written by: {safe_text(' '.join(command))}",
             "# run it again: turret-stab run scenario.toml --out DIR"]  # fmt: skip
    return "".join(f"{line}\n" for line in lines)


def override_text(overrides: dict[str, Any], empty: str = "", limit: int | None = None, bare: bool = False) -> str:
    """`` with KEY=VALUE, ...`` for the overrides (a value in TOML's inline form; with ``bare`` a plain word
    unquoted, as ``--set`` takes it), or ``empty``; cut to ``limit`` characters."""
    if not overrides:
        return empty
    from .scenario import _toml_value

    parts = []
    for key, value in overrides.items():
        if bare and isinstance(value, str) and re.fullmatch(r"[\w.+-]+", value):
            parts.append(f"{key}={value}")
            continue
        try:
            parts.append(f"{key}={_toml_value(value)}")
        except ValueError:
            parts.append(f"{key}={value!r}")
    text = ", ".join(parts)
    if limit is not None and len(text) > limit:
        text = text[: limit - 3] + "..."
    return f" with {text}"


def title(name: str, overrides: dict[str, Any]) -> str:
    """A figure's title: ``name``, and the overrides that changed it in short (``paper_fig5 (seed=3)``)."""
    shown = override_text(overrides, limit=MAX_TITLE_CHARS, bare=True).removeprefix(" with ")
    return f"{name} ({shown})" if shown else name


def run_record(scenario: Any, metrics: dict[str, Any], command: Sequence[str], options: dict[str, Any],
               started: str, wall_s: float) -> dict[str, Any]:  # fmt: skip
    """provenance.json of a run of ``scenario`` that gave ``metrics``."""
    return {
        "command": list(command),
        "options": options,
        "scenario": scenario.name,
        "source": os.path.abspath(scenario.source) if not scenario.source.startswith("<") else scenario.source,
        "changed": scenario.overrides,
        "seed": scenario.seed,
        "duration_s": scenario.duration,
        "window_s": metrics["window_s"],
        "backend": metrics["backend"],
        "versions": versions(),
        "plugins": loaded(),
        "started_utc": started,
        "wall_s": round(wall_s, 3),
    }


def write_json(path: Path, doc: dict[str, Any]) -> None:
    """``doc`` as indented JSON with a trailing newline (strict: no NaN), written beside ``path`` and renamed."""
    text = json.dumps(doc, indent=2, allow_nan=False, default=str) + "\n"
    write_text(path, text)


def write_text(path: Path, text: str) -> None:
    partial = path.with_name(f".{path.name}.partial")
    try:
        partial.write_text(text, encoding="utf-8")
        partial.replace(path)
    finally:
        partial.unlink(missing_ok=True)


def write_run(out: Path, path: str | Path, overrides: dict[str, Any], result: Any, command: Sequence[str],
              options: dict[str, Any], started: str, wall_s: float,
              plugins: Sequence[str] = ()) -> list[str]:  # fmt: skip
    """scenario.toml and provenance.json of a run (``path`` with the resolved ``overrides`` gave ``result``) in
    ``out``; returns their names."""
    scenario = result.scenario
    write_text(out / SCENARIO_FILE, scenario_text(path, overrides, plugins, run_header(scenario, command)))
    write_json(out / PROVENANCE_FILE, run_record(scenario, result.metrics, command, options, started, wall_s))
    return [SCENARIO_FILE, PROVENANCE_FILE]


def write_response(out: Path, path: str | Path, overrides: dict[str, Any], scenario: Any, result: Any,
                   command: Sequence[str], options: dict[str, Any], started: str, wall_s: float,
                   plugins: Sequence[str] = ()) -> list[str]:  # fmt: skip
    """scenario.toml and provenance.json of ``turret-stab response`` (``path`` with ``overrides`` gave
    ``scenario``, measured as ``result``, a :class:`~turret_stab.response.Response`) in ``out``. Each of its runs
    has a duration and a window of its own: ``duration_s`` and ``window_s`` are per kind and frequency (s, the
    settling time before the window, and the window)."""
    source = os.path.abspath(scenario.source) if not scenario.source.startswith("<") else scenario.source
    again = ["turret-stab", "response", "scenario.toml", "--axis", result.axis, "--frequencies",
             ",".join(f"{f:.17g}" for f in result.frequencies), "--base-amplitude",
             f"{result.base_amplitude:.17g}"]  # fmt: skip
    if options.get("amplitude") is not None:
        again += ["--amplitude", f"{options['amplitude']:.17g}"]
    if options.get("only"):
        again += ["--only", options["only"]]
    from .errors import safe_text

    header = "".join(f"{line}\n" for line in (
        f"# The scenario {scenario.name!r} as `turret-stab response` measured it: {source}"
        + override_text(scenario.overrides, ""),
        f"# written by: {safe_text(' '.join(command))}",
        f"# measure it again: {' '.join(again)} --out DIR"))  # fmt: skip
    write_text(out / SCENARIO_FILE, scenario_text(path, overrides, plugins, header))
    record = {
        "command": list(command),
        "options": options,
        "again": again,
        "scenario": scenario.name,
        "source": source,
        "changed": scenario.overrides,
        "seed": scenario.seed,
        "axis": result.axis,
        "frequencies_hz": [float(f) for f in result.frequencies],
        "duration_s": {k: (v + result.window_s[k]).tolist() for k, v in result.settle_s.items()},
        "window_s": {
            k: [[float(a), float(a + b)] for a, b in zip(v, result.window_s[k], strict=True)]
            for k, v in result.settle_s.items()
        },
        "backend": result.backend,
        "versions": versions(),
        "plugins": loaded(),
        "started_utc": started,
        "wall_s": round(wall_s, 3),
    }
    write_json(out / PROVENANCE_FILE, record)
    return [SCENARIO_FILE, PROVENANCE_FILE]


def study_documents(study: Any, plugins: Sequence[str] = ()) -> tuple[str, str]:
    """(study.toml, base.toml) of ``study`` as it runs: its file with ``seeds``, ``duration``, ``backend`` and the
    ``plugins`` (absolute), naming base.toml, the base scenario made portable (:func:`portable`)."""
    from .scenario import parse_toml, read_text_file, to_toml
    from .shipped import resolve

    source = study.source if study.source is not None else resolve(study.name, "study")
    doc = parse_toml(read_text_file(source, "study"), str(source))
    folder = Path(study.base).parent
    base = portable(parse_toml(read_text_file(study.base, "scenario"), str(study.base)), folder)
    doc["base"] = BASE_FILE
    doc["seeds"] = study.seeds
    for key in ("duration", "backend"):
        doc.pop(key, None)
        if getattr(study, key, None) is not None:
            doc[key] = getattr(study, key)
    doc.pop("plugins", None)
    if study.plugins or plugins:
        doc["plugins"] = merged(study.plugins, plugins)
    factors = doc.get("factors")
    if isinstance(factors, dict):
        for levels in factors.values():
            if isinstance(levels, dict):
                for level, overrides in levels.items():
                    if isinstance(overrides, dict):
                        levels[level] = portable_overrides(overrides, folder)
    for entry in doc.get("variant", []) if isinstance(doc.get("variant"), list) else []:
        if isinstance(entry, dict) and isinstance(entry.get("overrides"), dict):
            entry["overrides"] = portable_overrides(entry["overrides"], folder)
    header = (f"# The study {study.name!r} as it ran: {source}\n# its base scenario, made portable: {BASE_FILE}\n"
              "# run it again: turret-stab compare study.toml --out DIR\n")  # fmt: skip
    return header + to_toml(doc), f"# The base scenario of study {study.name!r}: {study.base}\n" + to_toml(base)


def study_record(study: Any, rows: Any, command: Sequence[str], options: dict[str, Any], started: str,
                 wall_s: float, executor: str) -> dict[str, Any]:  # fmt: skip
    """provenance.json of a study."""
    runs = [r for row in (rows if isinstance(rows, list) else []) for r in row["runs"]]
    if isinstance(rows, dict):  # a tuning: its trials' runs are not kept, their backend is the command's
        backends: list[str] = []
    else:
        backends = sorted({r["metrics"].get("backend", "?") for r in runs})
    from .studyio import study_windows

    return {
        "command": list(command),
        "options": options,
        "study": study.name,
        "source": str(study.source),
        "base": str(study.base),
        "kind": study.kind,
        "seeds": study.seeds,
        "duration_s": study.duration,
        "window_s": study_windows(rows) if isinstance(rows, list) else None,
        "backend": backends,
        "executor": executor,
        "versions": versions(),
        "plugins": loaded(),
        "started_utc": started,
        "wall_s": round(wall_s, 3),
    }


def write_study(folder: Path, study: Any, rows: Any, command: Sequence[str], options: dict[str, Any], started: str,
                wall_s: float, executor: str, plugins: Sequence[str] = ()) -> list[str]:  # fmt: skip
    """study.toml, base.toml and provenance.json of a study in its folder; returns their names."""
    study_toml, base_toml = study_documents(study, plugins)
    write_text(folder / STUDY_FILE, study_toml)
    write_text(folder / BASE_FILE, base_toml)
    write_json(folder / PROVENANCE_FILE, study_record(study, rows, command, options, started, wall_s, executor))
    return [STUDY_FILE, BASE_FILE, PROVENANCE_FILE]


def plugin_files(specs: Sequence[str]) -> list[Path]:
    """The files among normalized plugin ``specs`` (inputs an output folder must not hold)."""
    return [Path(p) for p in specs if is_file(p)]
