"""One scenario run: scenario -> simulate -> trace -> metrics (and, optionally, a recording)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .loop import ClosedLoop, Progress, Trace
from .metrics import compute_metrics
from .scenario import Scenario, load_scenario


@dataclass
class RunResult:
    """What a run produces: the scenario it ran, its trace and its metrics."""

    scenario: Scenario
    trace: Trace
    metrics: dict[str, Any]


def run(
    scenario: Scenario | str | Path,
    progress: Progress | None = None,
    recording: str | Path | None = None,
) -> RunResult:
    """Run a scenario (a :class:`Scenario` or the path of a TOML file) headless.

    With ``recording`` (a .rrd path) the rerun recording is written while the run goes on; if the
    run fails, the partial file is removed.
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    loop = ClosedLoop(scenario)
    if recording is None:
        trace = loop.run(progress)
        return RunResult(scenario, trace, compute_metrics(trace, scenario))

    from .recording import Recorder

    recorder = Recorder(recording, scenario)
    try:
        trace = loop.run(progress, sink=recorder.append)
        result = RunResult(scenario, trace, compute_metrics(trace, scenario))
    except BaseException:
        recorder.finish(None)
        Path(recording).unlink(missing_ok=True)
        raise
    recorder.finish(result.metrics)
    return result
