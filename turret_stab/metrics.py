"""Stabilization metrics of a trace over the window [metrics_start, duration].

All RMS values are root mean squares over the control samples in the window. Non-finite
values (for example ``isolation_db`` of a turret that did not move at all) are reported as None.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .loop import Trace
from .scenario import Scenario


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else math.nan


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def compute_metrics(trace: Trace, scenario: Scenario) -> dict[str, Any]:
    """Metrics of ``trace`` (see README, "Metrics"); keys and units are part of the product."""
    window = trace.time >= scenario.metrics_start - 1e-12
    v = trace.rate[window]
    angle = trace.angle[window]
    hull = trace.hull_rate[window]
    rate_rms = _rms(v)
    angle_dev = angle - np.mean(angle)
    with np.errstate(divide="ignore"):
        isolation = 20.0 * math.log10(_rms(hull) / rate_rms) if rate_rms > 0 else math.inf
    coulomb = scenario.friction.coulomb_level
    observers = {}
    for name, est in trace.estimate.items():
        e = est[window]
        observers[name] = {
            "estimate_mean": _finite(float(np.mean(e))),
            "estimate_std": _finite(float(np.std(e))),
            "estimate_error_rms": _finite(_rms(e - coulomb)),
        }
    return {
        "scenario": scenario.name,
        "window": [float(scenario.metrics_start), float(scenario.duration)],
        "rate_rms": _finite(rate_rms),
        "rate_peak": _finite(float(np.max(np.abs(v)))),
        "angle_rms": _finite(_rms(angle_dev)),
        "angle_peak": _finite(float(np.max(np.abs(angle_dev)))),
        "control_rms": _finite(_rms(trace.control[window])),
        "hull_tracking_error": _finite(_rms(hull - trace.hull_rate_command[window])),
        "isolation_db": _finite(isolation),
        "gyro_noise_rms": _finite(_rms(trace.rate_measured[window] - v)),
        "observers": observers,
    }
