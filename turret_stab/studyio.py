"""What a study and a tuning both use: a run's scalar metrics, a run's time limit, and their files written
atomically (text, CSV, PNG), with the units their charts and tables show.

Shared by :mod:`turret_stab.study` and :mod:`turret_stab.tune` (which import it, and not each other's
helpers: ``study`` imports ``tune``, never the reverse).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .units import metric_unit

if TYPE_CHECKING:
    from matplotlib.figure import Figure

METRIC_COLUMNS = (
    "rate_rms", "rate_peak", "angle_rms", "angle_peak", "control_rms", "hull_tracking_error", "isolation_db",
    "gyro_noise_rms", "gyro_noise_angle_rms",
)  # fmt: skip
"""The top-level scalar metrics of a one-axis run."""


def scalar_metrics(metrics: dict[str, Any]) -> dict[str, float | None]:
    """Every scalar metric of a run: the top-level ones and ``<observer>.<metric>``; for a two-axis run
    ``los.<metric>``, ``hull.<metric>``, ``<axis>.<metric>`` and ``<axis>.<observer>.<metric>``."""
    if "axes" not in metrics:
        out: dict[str, float | None] = {k: metrics[k] for k in METRIC_COLUMNS}
        for name, obs in metrics["observers"].items():
            out.update({f"{name}.{k}": v for k, v in obs.items()})
        return out
    out = {f"{section}.{k}": v for section in ("los", "hull") for k, v in metrics[section].items()}
    for axis, values in metrics["axes"].items():
        for key, value in values.items():
            if key == "observers":
                for name, obs in value.items():
                    out.update({f"{axis}.{name}.{k}": v for k, v in obs.items()})
            else:
                out[f"{axis}.{key}"] = value
    return out


def study_windows(rows: list[dict[str, Any]]) -> list[list[float]]:
    """The distinct metrics windows ``[start, end]`` (s) of a study's finished runs, sorted (one for most
    studies; a variant that changes ``duration`` or ``metrics_start`` adds its own)."""
    return [list(w) for w in sorted({tuple(run_["metrics"]["window_s"]) for r in rows for run_ in r["runs"]})]


def run_time_limit(base: Path, overrides: dict[str, Any], duration: float | None, run_timeout: float | None) -> float:
    """The wall-clock limit (s) of a run of ``base`` with ``overrides``: ``run_timeout`` (``--run-timeout``) or
    :func:`~turret_stab.execution.time_limit` of its MuJoCo steps."""
    if run_timeout is not None:
        return run_timeout
    from .execution import time_limit
    from .scenario import load_scenario

    scenario = load_scenario(base, overrides)
    steps = math.ceil((duration or scenario.duration) / scenario.sim.timestep)
    return time_limit(steps)


def chart_unit(metric: str) -> tuple[str, float]:
    """(unit, scale from the stored value) a chart or table shows ``metric`` in
    (:func:`turret_stab.units.metric_unit`: mrad/s, mrad, N m, ...)."""
    return metric_unit(metric)


@contextmanager
def beside(path: Path) -> Iterator[Path]:
    """A hidden ``.NAME.partial`` beside ``path`` to write, renamed to ``path`` when the block succeeds and
    removed if it fails or is interrupted: a reader never sees half a file, and nothing is left behind."""
    partial = path.with_name(f".{path.name}.partial")
    try:
        yield partial
        partial.replace(path)
    finally:
        partial.unlink(missing_ok=True)


def write_text(path: Path, text: str) -> None:
    """``text`` written beside ``path`` and renamed into place (UTF-8, see :func:`beside`)."""
    with beside(path) as partial:
        partial.write_text(text, encoding="utf-8")


def save_figure(fig: Figure, path: Path) -> None:
    """``fig`` as a PNG (110 dpi) written beside ``path`` and renamed into place."""
    with beside(path) as partial:
        fig.savefig(partial, dpi=110, format="png")


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """``rows`` as CSV (columns: every key, in first-seen order) written beside ``path`` and renamed into place."""
    columns = list(dict.fromkeys(k for r in rows for k in r))
    with beside(path) as partial, partial.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
