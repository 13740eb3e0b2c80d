"""Stabilization metrics over the window [metrics_start, duration], accumulated block by block.

All RMS values are root mean squares over the control samples in the window; means and standard
deviations are merged across blocks exactly (Chan et al.), so the metrics of a long run need no
stored trace. Non-finite values (for example ``isolation_db`` of a turret that did not move at all)
are reported as None.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .scenario import Scenario
from .trace import Trace


class _Moments:
    """Count, mean, M2 (sum of squared deviations), min and max of a stream of blocks."""

    __slots__ = ("m2", "maximum", "mean", "minimum", "n")

    def __init__(self) -> None:
        self.n, self.mean, self.m2 = 0, 0.0, 0.0
        self.minimum, self.maximum = math.inf, -math.inf

    def add(self, x: np.ndarray) -> None:
        if len(x) == 0:
            return
        n_b = len(x)
        mean_b = float(np.mean(x))
        m2_b = float(np.sum(np.square(x - mean_b)))
        n = self.n + n_b
        delta = mean_b - self.mean
        self.mean += delta * n_b / n
        self.m2 += m2_b + delta * delta * self.n * n_b / n
        self.n = n
        self.minimum = min(self.minimum, float(np.min(x)))
        self.maximum = max(self.maximum, float(np.max(x)))

    @property
    def std(self) -> float:
        return math.sqrt(self.m2 / self.n) if self.n else math.nan

    @property
    def rms(self) -> float:
        return math.sqrt(self.mean * self.mean + self.m2 / self.n) if self.n else math.nan

    @property
    def peak_deviation(self) -> float:
        """max |x - mean|."""
        return max(self.maximum - self.mean, self.mean - self.minimum) if self.n else math.nan

    @property
    def peak_abs(self) -> float:
        return max(abs(self.maximum), abs(self.minimum)) if self.n else math.nan


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class MetricsAccumulator:
    """A sink (``add(block, start)``) that accumulates the metrics of a run."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.coulomb = scenario.friction.coulomb_level
        keys = ("rate", "angle", "control", "hull", "tracking", "noise", "noise_angle")
        self.moments = {key: _Moments() for key in keys}
        self.period = scenario.sim.period
        self.noise_angle = 0.0  # integral of the gyro noise up to the next block's first sample, rad
        self.estimates = {spec.name: (_Moments(), _Moments()) for spec in scenario.observers}
        # Coulomb estimators are scored against the true Coulomb level, disturbance observers
        # (signed torque estimates) against the applied friction torque.
        self.against_friction = {s.name for s in scenario.observers if type(s).estimates == "disturbance"}

    def add(self, block: Trace, start: int = 0) -> None:
        noise = block.rate_measured - block.rate
        # W[k] = T sum_{j<k} n[j]: the angle that integrating v_m instead of v adds by sample k
        noise_angle = self.noise_angle + self.period * (np.cumsum(noise) - noise)
        self.noise_angle += self.period * float(np.sum(noise))
        window = block.time >= self.scenario.metrics_start - 1e-12
        if not window.any():
            return
        v = block.rate[window]
        hull = block.hull_rate[window]
        m = self.moments
        m["rate"].add(v)
        m["angle"].add(block.angle[window])
        m["control"].add(block.control[window])
        m["hull"].add(hull)
        m["tracking"].add(hull - block.hull_rate_command[window])
        m["noise"].add(noise[window])
        m["noise_angle"].add(noise_angle[window])
        for name, (estimate, error) in self.estimates.items():
            e = block.estimate[name][window]
            estimate.add(e)
            error.add(e - (block.friction[window] if name in self.against_friction else self.coulomb))

    def result(self) -> dict[str, Any]:
        """Metrics (see README, "Metrics"); keys and units are part of the product."""
        m = self.moments
        rate_rms = m["rate"].rms
        hull_rms = m["hull"].rms
        isolation = 20.0 * math.log10(hull_rms / rate_rms) if rate_rms > 0 and hull_rms > 0 else math.inf
        observers = {
            name: {
                "estimate_mean": _finite(estimate.mean if estimate.n else math.nan),
                "estimate_std": _finite(estimate.std),
                "estimate_error_rms": _finite(error.rms),
            }
            for name, (estimate, error) in self.estimates.items()
        }
        return {
            "scenario": self.scenario.name,
            "window": [float(self.scenario.metrics_start), float(self.scenario.duration)],
            "rate_rms": _finite(rate_rms),
            "rate_peak": _finite(m["rate"].peak_abs),
            "angle_rms": _finite(math.sqrt(m["angle"].m2 / m["angle"].n) if m["angle"].n else math.nan),
            "angle_peak": _finite(m["angle"].peak_deviation),
            "control_rms": _finite(m["control"].rms),
            "hull_tracking_error": _finite(m["tracking"].rms),
            "isolation_db": _finite(isolation),
            "gyro_noise_rms": _finite(m["noise"].rms),
            "gyro_noise_angle_rms": _finite(m["noise_angle"].std),
            "observers": observers,
        }
