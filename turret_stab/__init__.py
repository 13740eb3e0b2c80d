"""turret_stab: a MuJoCo testbed for gun-turret motion stabilization with friction compensation.

Reproduces and extends "Adaptive Friction Compensation for Motion Stabilization" (friction
Eq. 22, controller Eq. 23, observers of Theorems 1 and 2, compensation Eq. 19): MuJoCo model in
``mjcf/``, scenarios in ``scenarios/``, ``run(scenario)`` for one run, ``turret-stab`` for the CLI.

The heavy parts (MuJoCo, numpy, scipy) are imported on first use of ``run``, ``load_scenario`` ...
"""

from __future__ import annotations

import importlib

from .errors import ConcurrentRunError, ScenarioError, SimulationError

__all__ = [
    "ConcurrentRunError",
    "RunResult",
    "Scenario",
    "ScenarioError",
    "SimulationError",
    "load_scenario",
    "parse_scenario",
    "run",
    "with_component",
]
__version__ = "0.1.0"

_LAZY = {
    "run": "runner",
    "RunResult": "runner",
    "Scenario": "scenario",
    "load_scenario": "scenario",
    "parse_scenario": "scenario",
    "with_component": "scenario",
}


def __getattr__(name: str) -> object:  # no typing import: the CLI takes the signals first
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
