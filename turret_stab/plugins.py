"""User components from outside the package: plugins.

A plugin is a Python module imported for its side effect: it registers components with the registries'
``register`` decorators (:data:`~turret_stab.friction.FRICTION_MODELS`, :data:`~turret_stab.observers.OBSERVERS`,
:data:`~turret_stab.controller.CONTROLLERS`, :data:`~turret_stab.disturbance.HULL_PROFILES`). It reaches every
process that reads a scenario (the CLI, each spawned local worker, each dask worker, a Python session) in three
ways:

* **Entry points** of group :data:`ENTRY_POINT_GROUP` (``turret_stab.components``), declared by an installed
  package (``[project.entry-points."turret_stab.components"] mine = "my_package.components"``). They are
  loaded the first time a scenario names a kind no registry knows, in whatever process that is (each entry
  point once per process; a failure is remembered and named in every "unknown kind" message), so a
  pip-installed plugin needs nothing else wherever the package is installed.
* ``--plugin NAME_OR_FILE`` (``run``, ``compare``, ``reproduce``; repeatable): an importable module name or the
  path of a ``.py`` file, imported before the scenario or study is read; a study sends it to its workers in
  every :class:`~turret_stab.execution.RunSpec` (a file as its absolute path: it must exist at that path on
  a dask worker).
* ``plugins = ["my_module", "components/mine.py"]`` at the top level of a scenario or study file: imported when
  the file is read, a path relative to the file. A worker reads the scenario itself; a study's list travels
  in its RunSpecs.

Each module or file is imported once per process (a file under the module name :func:`module_name` gives
it). A plugin that fails to import is one line naming it and what it raised (where, in its own code).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import re
import sys
import traceback
from pathlib import Path
from typing import Any

from .errors import ScenarioError, short_repr

ENTRY_POINT_GROUP = "turret_stab.components"
"""The entry-point group of plugin modules (``importlib.metadata.entry_points(group=...)``)."""
MAX_PLUGINS = 64
"""Plugins one scenario, study or command line may name."""
_MODULE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")

_files: dict[str, str] = {}
"""Plugin files imported in this process: absolute path -> the module name it was imported as."""
_entry_points: dict[tuple[str, str, str], str] = {}
"""Entry points tried in this process: (distribution, name, value) -> "" if loaded, else why it failed."""
_loaded: list[str] = []
"""What was imported in this process, in order (``entry point NAME = VALUE (DIST VERSION)``, ``module X``,
``file PATH``): the provenance of the components a run could use."""
_specs: list[str] = []
"""The module names and (absolute) file paths :func:`load` imported in this process, in order."""


def is_file(spec: str) -> bool:
    """A plugin given as a file path (``.py``, or any name with a ``/``), not as a module name."""
    return spec.endswith(".py") or "/" in spec or os.sep in spec


def normalize(spec: str, base: str | Path | None = None) -> str:
    """``spec`` as a worker can import it: a module name as it is, a file path made absolute (relative to the
    folder ``base``, default the working directory). Nothing is imported."""
    if not is_file(spec):
        return spec
    path = Path(spec).expanduser()
    if not path.is_absolute():
        path = Path(base if base is not None else os.getcwd()) / path
    return os.path.abspath(path)


def module_name(path: str) -> str:
    """The module name a plugin file is imported as: ``turret_stab_plugin_<stem>_<8 hex of its path>`` (never a
    name a real module has, so a plugin ``json.py`` shadows nothing)."""
    stem = re.sub(r"\W", "_", Path(path).stem) or "plugin"
    return f"turret_stab_plugin_{stem}_{hashlib.sha256(path.encode()).hexdigest()[:8]}"


def _where_in_plugin(exc: BaseException) -> str:
    """`` at FILE:LINE`` of the innermost frame of ``exc``'s traceback outside importlib and this package
    (the plugin's own line that raised), or ""."""
    if isinstance(exc, SyntaxError) and exc.filename:
        return f" at {Path(exc.filename).name}:{exc.lineno}"
    own = str(Path(__file__).resolve().parent) + os.sep
    frames = [
        f
        for f in traceback.extract_tb(exc.__traceback__)
        if "importlib" not in f.filename and not f.filename.startswith((own, "<"))
    ]
    return f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""


def _why(exc: BaseException) -> str:
    lines = str(exc.msg if isinstance(exc, SyntaxError) and exc.msg else exc).strip().splitlines()
    text = f"{type(exc).__name__}: {lines[0][:200]}" if lines else type(exc).__name__
    return text + _where_in_plugin(exc)


def _import_file(path: str) -> None:
    if path in _files:
        return
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}" if not os.path.exists(path) else f"not a file: {path}")
    name = module_name(path)
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"not a Python file: {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # first: a dataclass's type hints are looked up in sys.modules
    try:
        spec.loader.exec_module(module)
    except BaseException:
        sys.modules.pop(name, None)
        raise
    _files[path] = name


def load(spec: Any, where: str, base: str | Path | None = None) -> str:
    """Import plugin ``spec`` (a module name or a ``.py`` path, relative to ``base``) once per process; returns
    it normalized (:func:`normalize`). A failure is a one-line :class:`ScenarioError` ``where: cannot import
    ...``, naming what the plugin raised and its line."""
    from . import interrupts

    if not isinstance(spec, str) or not spec.strip() or not spec.isprintable():
        raise ScenarioError([f"{where}: expected a module name or the path of a .py file (got {short_repr(spec)})"])
    if not is_file(spec) and not _MODULE_NAME.fullmatch(spec):
        raise ScenarioError([f"{where}: not a module name (got {short_repr(spec)}, expected dotted Python "
                             "identifiers such as my_components, or the path of a .py file)"])  # fmt: skip
    normal = normalize(spec, base)
    try:
        if is_file(normal):
            _import_file(normal)
        else:
            importlib.import_module(normal)
    except Exception as exc:
        interrupts.check()  # a signal's exception that surfaced wrapped is the signal's
        hint = ""
        if isinstance(exc, ModuleNotFoundError) and exc.name == normal.split(".")[0] and Path(f"{spec}.py").is_file():
            hint = f"; for the file here give its path: ./{spec}.py"
        what = "it" if where.endswith(f" {spec}") else short_repr(spec)
        raise ScenarioError([f"{where}: cannot import {what} ({_why(exc)}){hint}"]) from None
    what = f"file {normal}" if is_file(normal) else f"module {normal}"
    if what not in _loaded:
        _loaded.append(what)
    if normal not in _specs:
        _specs.append(normal)
    return normal


def load_all(specs: Any, where: str, base: str | Path | None = None, indexed: bool = True) -> tuple[str, ...]:
    """Import every plugin of the list ``specs`` (:func:`load`); returns them normalized. Problems are
    collected (``where[i]: ...`` if ``indexed``, else ``where SPEC: ...``) and raised together."""
    if not isinstance(specs, (list, tuple)):
        raise ScenarioError([f"{where}: expected an array of module names or .py paths (got {short_repr(specs)})"])
    if len(specs) > MAX_PLUGINS:
        raise ScenarioError([f"{where}: too many plugins (got {len(specs)}, expected at most {MAX_PLUGINS})"])
    out, problems = [], []
    for i, spec in enumerate(specs):
        at = f"{where}[{i}]" if indexed else f"{where} {spec}" if isinstance(spec, str) else where
        try:
            out.append(load(spec, at, base))
        except ScenarioError as exc:
            problems += exc.problems
    if problems:
        raise ScenarioError(problems)
    return tuple(dict.fromkeys(out))


def load_entry_points() -> list[str]:
    """Load every entry point of :data:`ENTRY_POINT_GROUP` not tried yet in this process; returns one line per
    entry point that failed to load (now or before), naming it and its distribution."""
    from importlib.metadata import entry_points

    from . import interrupts

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep, "dist", None)
        label = f"{dist.name} {dist.version}" if dist is not None else "an unknown distribution"
        key = (label, ep.name, ep.value)
        if key in _entry_points:
            continue
        try:
            ep.load()
        except Exception as exc:
            interrupts.check()
            _entry_points[key] = f"entry point {ep.name} = {ep.value} of {label}: cannot import it ({_why(exc)})"
        else:
            _entry_points[key] = ""
            _loaded.append(f"entry point {ep.name} = {ep.value} ({label})")
    return [why for why in _entry_points.values() if why]


def loaded() -> list[str]:
    """What plugins this process imported, in order (for provenance)."""
    return list(_loaded)


def imported() -> tuple[str, ...]:
    """The plugins (module names, absolute file paths) :func:`load` imported in this process: what a worker
    that is handed this process's components must import first."""
    return tuple(spec for spec in _specs if not is_file(spec) or spec in _files)


def merged(*lists: Any) -> list[str]:
    """The plugins of several lists, each once, in order."""
    return list(dict.fromkeys(spec for specs in lists for spec in specs))
