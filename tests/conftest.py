"""Shared helpers: shipped scenarios, loaded with dotted-key overrides."""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path
from typing import Any

import pytest

from turret_stab import load_scenario, run
from turret_stab.runner import RunResult
from turret_stab.scenario import Scenario

if "MUTANT_UNDER_TEST" in os.environ:  # under mutmut: numba cannot compile mutmut's trampolines
    sys.modules["numba"] = None  # type: ignore[assignment]  # "auto" runs Python; compiled-only tests skip

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"
DOCS = ROOT / "docs"


def doc(page: str) -> str:
    """The text of the manual's page ``docs/PAGE``: tests check the statements it makes."""
    return (DOCS / page).read_text(encoding="utf-8")


def scenario(name: str, **overrides: Any) -> Scenario:
    """Shipped scenario ``name`` (file stem) with overrides given as ``section__key=value``."""
    dotted = {k.replace("__", "."): v for k, v in overrides.items()}
    return load_scenario(SCENARIOS / f"{name}.toml", dotted)


def parameter_classes() -> list[type]:
    """Every dataclass of the package with a ``param`` field: the scenario's tables and components."""
    import importlib
    import pkgutil

    import turret_stab

    found = []
    for info in pkgutil.iter_modules(turret_stab.__path__):
        if info.name in ("compiled", "__main__"):  # compiled needs numba
            continue
        module = importlib.import_module(f"turret_stab.{info.name}")
        for cls in vars(module).values():
            ours = isinstance(cls, type) and dataclasses.is_dataclass(cls) and cls.__module__ == module.__name__
            if ours and any("unit" in f.metadata for f in dataclasses.fields(cls)):
                found.append(cls)
    return found


_cache: dict[str, RunResult] = {}


def paper_run(name: str) -> RunResult:
    """Run a shipped paper scenario once per test session (results are deterministic)."""
    if name not in _cache:
        _cache[name] = run(SCENARIOS / f"{name}.toml")
    return _cache[name]


@pytest.fixture
def tmp_out(tmp_path: Path) -> Path:
    return tmp_path / "out"
