"""One scenario run: scenario -> closed loop -> blocks of samples -> trace, metrics, recording."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import ScenarioError, SimulationError, short_repr
from .loop import ClosedLoop, Progress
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
    backend_note: str | None = None
    """Why ``backend = "auto"`` ran on Python although numba is installed (a user component), or what was
    done about a numba cache that could not be used as it was (:func:`turret_stab.jitcache.load`), or None."""


def _check_arguments(progress: Any, recording: Any, max_trace_samples: Any, record_every: Any) -> None:
    """ValueError naming the first argument of :func:`run` that is unusable."""
    for name, value in (("max_trace_samples", max_trace_samples), ("record_every", record_every)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name}: expected an integer >= 1 (got {short_repr(value)})")
    if progress is not None and not callable(progress):
        raise ValueError(
            f"progress: expected a callable progress(simulated_s, duration_s) (got {short_repr(progress)})"
        )
    if recording is not None and not isinstance(recording, (str, Path)):
        raise ValueError(f"recording: expected the path of a .rrd file (got {short_repr(recording)})")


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
    if isinstance(scenario, (str, Path)):
        scenario = load_scenario(scenario)
    elif not isinstance(scenario, Scenario):
        raise ScenarioError(
            [f"scenario: expected a Scenario or the path of a scenario TOML file (got {short_repr(scenario)})"]
        )
    _check_arguments(progress, recording, max_trace_samples, record_every)
    loop = ClosedLoop(scenario)
    keeper = TraceKeeper(
        loop.n_samples,
        {a.name: [o.name for o in a.observers] for a in scenario.axes},
        max_trace_samples,
        vehicle=loop.vehicle is not None,
    )
    metrics = MetricsAccumulator(scenario)
    sinks = [keeper.add, metrics.add]
    recorder = None
    if recording is not None:
        from .recording import Recorder

        recorder = Recorder(recording, scenario, loop.turret, every=record_every, backend=loop.backend)
        sinks.append(recorder.append)
    try:
        loop.run(progress, sinks)
        result = RunResult(scenario, keeper.result(), {**metrics.result(), "backend": loop.backend}, loop.backend_note)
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
