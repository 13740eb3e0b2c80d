"""turret_stab: a MuJoCo testbed for gun-turret motion stabilization with friction compensation.

Reproduces and extends "Adaptive Friction Compensation for Motion Stabilization" (friction
Eq. 22, controller Eq. 23, observers of Theorems 1 and 2, compensation Eq. 19): MuJoCo model in
``mjcf/``, scenarios in ``scenarios/``, ``run(scenario)`` for one run, ``turret-stab`` for the CLI.
"""

from .loop import SimulationError
from .runner import RunResult, run
from .scenario import Scenario, ScenarioError, load_scenario, parse_scenario

__all__ = ["RunResult", "Scenario", "ScenarioError", "SimulationError", "load_scenario", "parse_scenario", "run"]
__version__ = "0.1.0"
