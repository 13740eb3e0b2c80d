"""A run's output folder: ``metrics.json``, ``recording.rrd`` and ``summary.png``."""

from __future__ import annotations

import json
from pathlib import Path

from . import figures
from .loop import Progress
from .runner import RunResult, run
from .scenario import Scenario

METRICS_FILE = "metrics.json"
RECORDING_FILE = "recording.rrd"
SUMMARY_FIGURE = "summary.png"


def write_metrics(metrics: dict, path: Path) -> Path:
    """Metrics as indented JSON with a trailing newline."""
    path.write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    return path


def run_to_dir(
    scenario: Scenario,
    out: Path,
    *,
    recording: bool = True,
    figure: bool = True,
    progress: Progress | None = None,
) -> tuple[RunResult, list[str]]:
    """Run ``scenario`` writing its outputs into folder ``out``; returns the result and file names."""
    out.mkdir(parents=True, exist_ok=True)
    result = run(scenario, progress=progress, recording=out / RECORDING_FILE if recording else None)
    write_metrics(result.metrics, out / METRICS_FILE)
    written = [METRICS_FILE] + ([RECORDING_FILE] if recording else [])
    if figure:
        figures.summary(result, out / SUMMARY_FIGURE)
        written.append(SUMMARY_FIGURE)
    return result, written
