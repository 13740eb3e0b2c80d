"""The time series of a run (one row per control sample) and the keeper of a long run's trace.

A :class:`Trace` holds the columns shared by the run (time, hull command and angle, and for the
two-axis vehicle its hull rates and the gun's bore direction) and one :class:`AxisTrace` per
stabilized axis. The first axis's columns are also reachable directly (``trace.rate`` is
``trace.axes["azimuth"].rate``), as the paper's one-axis turret has only that axis.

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

VEHICLE_COLUMNS = (
    "hull_pitch_rate", "hull_roll_rate", "hull_bounce_velocity", "hull_bounce_acceleration", "bore_x", "bore_y",
    "bore_z", "trunnion_accel_z", "hull_bounce", "hull_pitch", "hull_roll", "azimuth_joint", "elevation_joint",
    "hull_yaw_rate", "stations_lifted",
)  # fmt: skip
"""Shared columns of a two-axis run: hull joint rates (rad/s, m/s, m/s^2), the gun bore's unit vector in
the world frame, the trunnion accelerometer's reading along the gun's z (m/s^2, specific force, one
step old), the joint positions (m, rad) that pose the bodies in the recording, the steering (the
``hull_yaw`` joint's rate, rad/s), and how many road-wheel stations are off the road (0 off terrain;
with ``[vehicle] lift_off = false``, how many pull the hull down)."""


@dataclass
class AxisTrace:
    """One axis's series (SI units: rad/s, rad, N m), one value per control sample."""

    rate: np.ndarray
    """The stabilized body's inertial rate about the axis, v (true), rad/s."""
    rate_measured: np.ndarray
    """Measured rate v_m = v + n (Eq. 24), rad/s."""
    hull_rate: np.ndarray
    """The base's rate about the axis (the hull for azimuth, the turret for elevation), v_d (true), rad/s."""
    hull_rate_measured: np.ndarray
    """Measured base rate (with its gyro's noise), rad/s."""
    relative_rate: np.ndarray
    """Relative rate v_r = v - v_d across the bearing (true), rad/s."""
    relative_rate_measured: np.ndarray
    """Measured relative rate, the source of s(v_r), rad/s."""
    angle: np.ndarray
    """Angle about the axis in inertial space, rad: the absolute turret azimuth (hull yaw + joint) on the
    one-axis turret, the integral of v on the two-axis vehicle."""
    control: np.ndarray
    """Total motor torque u = u_f + compensation (after the torque limit), N m."""
    control_feedback: np.ndarray
    """Feedback torque u_f from C(s), N m."""
    control_compensation: np.ndarray
    """Compensation torque (Eq. 19: f_hat s(v_r), or d_hat), N m."""
    friction: np.ndarray
    """Friction torque Fr(v_r) applied at the bearing, N m (opposes v_r)."""
    estimate: dict[str, np.ndarray] = field(default_factory=dict)
    """Per observer: its estimate f_hat (Coulomb level, or the signed disturbance), N m."""
    rate_estimate: dict[str, np.ndarray] = field(default_factory=dict)
    """Per observer: rate estimate v_hat, rad/s (NaN where the observer has none)."""

    @classmethod
    def empty(cls, n: int, observers: list[str], nan: bool = True) -> AxisTrace:
        """``n`` rows of NaN (or, with ``nan=False``, unset values for rows about to be written)."""
        arrays = [_column(n, nan) for f in fields(cls) if f.type in ("np.ndarray", np.ndarray)]
        return cls(
            *arrays,
            estimate={name: _column(n, nan) for name in observers},
            rate_estimate={name: _column(n, nan) for name in observers},
        )


def _column(n: int, nan: bool) -> np.ndarray:
    return np.full(n, np.nan) if nan else np.empty(n)


@dataclass
class Trace:
    """Time series of a run, one row per control sample (see the module docstring)."""

    time: np.ndarray
    """Sample time t_k = k * control_period, s."""
    hull_rate_command: np.ndarray
    """Commanded hull yaw rate v_d(t), rad/s."""
    hull_angle: np.ndarray
    """Hull yaw angle, rad."""
    axes: dict[str, AxisTrace]
    vehicle: dict[str, np.ndarray] = field(default_factory=dict)
    """Two-axis runs: :data:`VEHICLE_COLUMNS`."""
    sample_step: int = 1
    """Rows are every ``sample_step``-th control sample (1: every sample)."""

    @classmethod
    def empty(
        cls, n: int, observers: list[str] | dict[str, list[str]], vehicle: bool = False, nan: bool = True
    ) -> Trace:
        """A trace of ``n`` rows filled with NaN; ``observers`` per axis (a list: the one axis "azimuth").
        With ``nan=False`` the values are unset (for rows that are written before they are read)."""
        per_axis = observers if isinstance(observers, dict) else {"azimuth": list(observers)}
        return cls(
            time=_column(n, nan),
            hull_rate_command=_column(n, nan),
            hull_angle=_column(n, nan),
            axes={name: AxisTrace.empty(n, names, nan) for name, names in per_axis.items()},
            vehicle={name: _column(n, nan) for name in VEHICLE_COLUMNS} if vehicle else {},
        )

    def columns(self) -> Iterator[tuple[str, np.ndarray]]:
        """Every array as (name, array): ``time``, ..., ``axes/<axis>/<column>``,
        ``axes/<axis>/estimate/<observer>``, ``vehicle/<column>``."""
        yield "time", self.time
        yield "hull_rate_command", self.hull_rate_command
        yield "hull_angle", self.hull_angle
        for axis_name, axis in self.axes.items():
            for f in fields(axis):
                value = getattr(axis, f.name)
                if isinstance(value, np.ndarray):
                    yield f"axes/{axis_name}/{f.name}", value
                else:
                    for name, array in value.items():
                        yield f"axes/{axis_name}/{f.name}/{name}", array
        for name, array in self.vehicle.items():
            yield f"vehicle/{name}", array

    def view(self, rows: slice) -> Trace:
        """Rows ``rows`` of this trace, as views (no copy)."""

        def cut(axis: AxisTrace) -> AxisTrace:
            out = {}
            for f in fields(axis):
                value = getattr(axis, f.name)
                out[f.name] = value[rows] if isinstance(value, np.ndarray) else {k: v[rows] for k, v in value.items()}
            return AxisTrace(**out)

        return Trace(
            time=self.time[rows],
            hull_rate_command=self.hull_rate_command[rows],
            hull_angle=self.hull_angle[rows],
            axes={name: cut(axis) for name, axis in self.axes.items()},
            vehicle={name: array[rows] for name, array in self.vehicle.items()},
            sample_step=self.sample_step,
        )

    def __len__(self) -> int:
        return len(self.time)

    @property
    def first(self) -> AxisTrace:
        """The first axis (the paper's turret)."""
        return next(iter(self.axes.values()))

    # The first axis's columns, by the one-axis names.
    rate = property(lambda self: self.first.rate)
    rate_measured = property(lambda self: self.first.rate_measured)
    hull_rate = property(lambda self: self.first.hull_rate)
    hull_rate_measured = property(lambda self: self.first.hull_rate_measured)
    relative_rate = property(lambda self: self.first.relative_rate)
    relative_rate_measured = property(lambda self: self.first.relative_rate_measured)
    angle = property(lambda self: self.first.angle)
    control = property(lambda self: self.first.control)
    control_feedback = property(lambda self: self.first.control_feedback)
    control_compensation = property(lambda self: self.first.control_compensation)
    friction = property(lambda self: self.first.friction)
    estimate = property(lambda self: self.first.estimate)
    rate_estimate = property(lambda self: self.first.rate_estimate)


class TraceKeeper:
    """A sink that keeps the run's trace: every sample, or every n-th for runs over ``max_samples``."""

    def __init__(
        self,
        n_samples: int,
        observers: list[str] | dict[str, list[str]],
        max_samples: int = MAX_TRACE_SAMPLES,
        vehicle: bool = False,
    ) -> None:
        self.step = max(1, math.ceil(n_samples / max_samples))
        # unset, not NaN: result() gives only the rows written (filling 30 MB with NaN cost 7 ms per 10 s run)
        self.trace = Trace.empty(math.ceil(n_samples / self.step), observers, vehicle, nan=False)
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
