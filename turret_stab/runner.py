"""One scenario run: scenario -> closed loop -> blocks of samples -> trace, metrics, recording."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .loop import ClosedLoop, Progress, SimulationError
from .metrics import MetricsAccumulator
from .scenario import Scenario, load_scenario
from .trace import MAX_TRACE_SAMPLES, Trace, TraceKeeper


@dataclass
class RunResult:
    """What a run produces: the scenario it ran, its trace and its metrics.

    The metrics always come from every sample; ``trace`` keeps every sample for runs of up to
    ``max_trace_samples`` samples and every n-th beyond (``trace.sample_step``).
    """

    scenario: Scenario
    trace: Trace
    metrics: dict[str, Any]


def run(
    scenario: Scenario | str | Path,
    progress: Progress | None = None,
    recording: str | Path | None = None,
    max_trace_samples: int = MAX_TRACE_SAMPLES,
    record_every: int = 1,
) -> RunResult:
    """Run a scenario (a :class:`Scenario` or the path of a TOML file) headless.

    With ``recording`` (a .rrd path) the rerun recording is written while the run goes on (every
    ``record_every``-th sample); if the run fails, the partial file is removed. A diverged run
    raises :class:`SimulationError` whose ``trace`` holds the samples up to the failure.
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario)
    loop = ClosedLoop(scenario)
    keeper = TraceKeeper(loop.n_samples, [spec.name for spec in scenario.observers], max_trace_samples)
    metrics = MetricsAccumulator(scenario)
    sinks = [keeper.add, metrics.add]
    recorder = None
    if recording is not None:
        from .recording import Recorder

        recorder = Recorder(recording, scenario, loop.turret, every=record_every)
        sinks.append(recorder.append)
    try:
        loop.run(progress, sinks)
        result = RunResult(scenario, keeper.result(), metrics.result())
    except BaseException as exc:
        if isinstance(exc, SimulationError):
            exc.trace = keeper.result()
        if recorder is not None:
            recorder.finish(None)
            Path(recording).unlink(missing_ok=True)
        raise
    if recorder is not None:
        recorder.finish(result.metrics)
    return result
