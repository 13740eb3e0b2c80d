"""The time series of a run (one row per control sample) and the keeper of a long run's trace.

The loop writes samples into a fixed-size block and hands every finished block to its sinks
(metrics, recording, :class:`TraceKeeper`); memory stays bounded however long the run.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field, fields

import numpy as np

MAX_TRACE_SAMPLES = 500_000
"""Samples a run keeps in memory for its caller (50 s at 1e-4 s); a longer run keeps every n-th."""


@dataclass
class Trace:
    """Time series of a run, one value per control sample (SI units: s, rad/s, rad, N m)."""

    time: np.ndarray
    """Sample time t_k = k * control_period, s."""
    rate: np.ndarray
    """Absolute turret rate v (true), rad/s."""
    rate_measured: np.ndarray
    """Measured turret rate v_m = v + n (Eq. 24), rad/s."""
    hull_rate_command: np.ndarray
    """Commanded hull rate v_d(t), rad/s."""
    hull_rate: np.ndarray
    """Actual hull rate (true), rad/s."""
    hull_rate_measured: np.ndarray
    """Measured hull rate (hull gyro with its noise), rad/s; not used by the paper's loop."""
    relative_rate: np.ndarray
    """Relative rate v_r = v - v_d across the bearing (true), rad/s."""
    relative_rate_measured: np.ndarray
    """Measured relative rate, the source of s(v_r), rad/s."""
    angle: np.ndarray
    """Absolute turret azimuth (the integral of v), rad."""
    hull_angle: np.ndarray
    """Hull yaw angle, rad."""
    control: np.ndarray
    """Total motor torque u = u_f + compensation, N m."""
    control_feedback: np.ndarray
    """Feedback torque u_f from C(s), N m."""
    control_compensation: np.ndarray
    """Compensation torque f_hat s(v_r) (Eq. 19), N m."""
    friction: np.ndarray
    """Friction torque Fr(v_r) applied at the bearing, N m (opposes v_r)."""
    estimate: dict[str, np.ndarray] = field(default_factory=dict)
    """Per observer: Coulomb friction estimate f_hat, N m."""
    rate_estimate: dict[str, np.ndarray] = field(default_factory=dict)
    """Per observer: rate estimate v_hat, rad/s (NaN where the observer has none)."""
    sample_step: int = 1
    """Rows are every ``sample_step``-th control sample (1: every sample)."""

    @classmethod
    def empty(cls, n: int, observers: list[str]) -> Trace:
        """A trace of ``n`` rows filled with NaN."""
        arrays = [np.full(n, np.nan) for f in fields(cls) if f.type in ("np.ndarray", np.ndarray)]
        return cls(
            *arrays,
            estimate={name: np.full(n, np.nan) for name in observers},
            rate_estimate={name: np.full(n, np.nan) for name in observers},
        )

    def columns(self) -> Iterator[tuple[str, np.ndarray]]:
        """Every array as (name, array); per-observer arrays as ``estimate/<name>`` and so on."""
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                yield f.name, value
            elif isinstance(value, dict):
                for name, array in value.items():
                    yield f"{f.name}/{name}", array

    def view(self, rows: slice) -> Trace:
        """Rows ``rows`` of this trace, as views (no copy)."""
        out = Trace.empty(0, [])
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                setattr(out, f.name, value[rows])
            elif isinstance(value, dict):
                setattr(out, f.name, {name: array[rows] for name, array in value.items()})
        out.sample_step = self.sample_step
        return out

    def __len__(self) -> int:
        return len(self.time)


class TraceKeeper:
    """A sink that keeps the run's trace: every sample, or every n-th for runs over ``max_samples``."""

    def __init__(self, n_samples: int, observers: list[str], max_samples: int = MAX_TRACE_SAMPLES) -> None:
        self.step = max(1, math.ceil(n_samples / max_samples))
        self.trace = Trace.empty(math.ceil(n_samples / self.step), observers)
        self.trace.sample_step = self.step
        self.kept = 0

    def add(self, block: Trace, start: int) -> None:
        """Keep the rows of ``block`` (first row = sample ``start``) that fall on the step."""
        first = -(-start // self.step) * self.step
        local = slice(first - start, len(block), self.step)
        n = len(block.time[local])
        dest = slice(self.kept, self.kept + n)
        for (_, kept), (_, new) in zip(self.trace.columns(), block.columns(), strict=True):
            kept[dest] = new[local]
        self.kept += n

    def result(self) -> Trace:
        """The kept trace (only the rows received so far)."""
        return self.trace.view(slice(0, self.kept))
