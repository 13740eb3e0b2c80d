"""One scenario run: scenario -> simulate -> trace -> metrics."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .loop import Progress, Trace, simulate
from .metrics import compute_metrics
from .scenario import Scenario, load_scenario


@dataclass
class RunResult:
    """What a run produces: the scenario it ran, its trace and its metrics."""

    scenario: Scenario
    trace: Trace
    metrics: dict[str, Any]


def run(scenario: Scenario | str | Path, progress: Progress | None = None) -> RunResult:
    """Run a scenario (a :class:`Scenario` or the path of a TOML file) headless."""
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    trace = simulate(scenario, progress=progress)
    return RunResult(scenario, trace, compute_metrics(trace, scenario))
