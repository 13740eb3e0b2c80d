"""Output folders: a run's ``metrics.json``, ``recording.rrd`` and ``summary.png``, written atomically.

Everything is written into a hidden temporary folder beside the target and renamed into place
only when complete, so an interrupted or failed command never leaves a folder that looks like a
result. A non-empty target is refused unless ``force`` is given (then it is replaced on success).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from . import figures
from .loop import Progress
from .runner import RunResult, run
from .scenario import Scenario

METRICS_FILE = "metrics.json"
RECORDING_FILE = "recording.rrd"
SUMMARY_FIGURE = "summary.png"


class OutputError(ValueError):
    """The output folder cannot be used (exists and is not empty, or is a file)."""


@contextmanager
def atomic_dir(out: Path, force: bool = False) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; rename it to ``out`` when the block succeeds."""
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise OutputError(f"--out {out} is a file, not a folder")
        if any(out.iterdir()) and not force:
            raise OutputError(f"--out {out} exists and is not empty (use --force to replace it)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.replaced-{os.getpid()}")
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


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
    record_every: int = 1,
) -> tuple[RunResult, list[str]]:
    """Run ``scenario`` writing its outputs into the existing folder ``out``; returns result, file names."""
    recording_path = out / RECORDING_FILE if recording else None
    result = run(scenario, progress=progress, recording=recording_path, record_every=record_every)
    write_metrics(result.metrics, out / METRICS_FILE)
    written = [METRICS_FILE] + ([RECORDING_FILE] if recording else [])
    if figure:
        figures.summary(result, out / SUMMARY_FIGURE)
        written.append(SUMMARY_FIGURE)
    return result, written
