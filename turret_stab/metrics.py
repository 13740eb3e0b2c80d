"""Stabilization metrics over the window [metrics_start, duration], accumulated block by block.

All RMS values are root mean squares over the control samples in the window; means and standard
deviations are merged across blocks exactly (Chan et al.), so the metrics of a long run need no
stored trace. Non-finite values (for example ``isolation_db`` of a turret that did not move at all)
are reported as None.
"""

from __future__ import annotations

import functools
import math
import sys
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
        _add_all([(self, x)])

    def merge(self, n_b: int, mean_b: float, m2_b: float, min_b: float, max_b: float) -> None:
        """Merge a block's count, mean, M2, min and max (Chan et al.)."""
        n = self.n + n_b
        delta = mean_b - self.mean
        self.mean += delta * n_b / n
        self.m2 += m2_b + delta * delta * self.n * n_b / n
        self.n = n
        self.minimum = min(self.minimum, min_b)
        self.maximum = max(self.maximum, max_b)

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


def _reductions() -> tuple[Any, int] | None:
    """(the compiled backend's module, numpy's reduction chunk) if that backend is loaded in this process
    (:mod:`turret_stab.compiled`, whose reductions are numpy's arithmetic) and they give this numpy's numbers
    (:func:`numpy_chunk`), else None: the metrics are the same numbers either way, only faster."""
    compiled = sys.modules.get("turret_stab.compiled")
    if compiled is None or not hasattr(compiled, "block_moments"):
        return None
    chunk = numpy_chunk(compiled, np.getbufsize())
    return None if chunk is None else (compiled, chunk)


@functools.cache
def numpy_chunk(compiled: Any, bufsize: int) -> int | None:
    """How many values numpy's reductions add in one pairwise sum (its buffer size ``bufsize`` before numpy 2.3,
    all of them from 2.3), asked of numpy: the chunk with which ``compiled``'s reductions give the numpy path's
    numbers on a probe three buffers long, or None if neither does (the metrics then stay on numpy)."""
    rng = np.random.default_rng(8608)
    n = 3 * bufsize + 13
    x = rng.standard_normal(n) * 10.0 ** rng.uniform(-6, 4, n)  # magnitudes apart: orders of summation differ
    t = np.arange(n) * 1e-4
    want = numpy_moments([x, t]), _numpy_line(t, x)
    for chunk in (WHOLE, bufsize):  # (WHOLE, not n: a run's block may be longer than the probe, 100,000 samples)
        if ([compiled.block_moments(c, chunk) for c in (x, t)], _compiled_line(compiled, chunk, t, x)) == want:
            return chunk
    return None


WHOLE = 2**62
"""The chunk of a numpy that reduces a contiguous array at once (2.3 and later): longer than any array."""


def _contiguous(*arrays: np.ndarray) -> bool:
    """Whether every array is a contiguous, aligned, writeable float64 one: what the compiled reductions take (their
    signatures are of writeable arrays, a read-only one would be a TypeError) and sum as numpy does (numpy reduces
    an unaligned array in chunks of its buffer)."""
    return all(a.dtype == np.float64 and a.flags.c_contiguous and a.flags.aligned and a.flags.writeable
               for a in arrays)  # fmt: skip


def numpy_moments(columns: list[np.ndarray]) -> list[tuple[float, float, float, float]]:
    """(mean, M2, min, max) of each of the blocks ``columns`` (all of one length > 0), a handful of numpy calls for
    all of them: numpy's pairwise sums, a zero min or max as +0 (its sign is not numpy's to choose)."""
    x = np.stack(columns)
    means = x.mean(axis=1)
    m2s = np.square(x - means[:, None]).sum(axis=1)
    lows, highs = x.min(axis=1) + 0.0, x.max(axis=1) + 0.0
    return list(zip(means.tolist(), m2s.tolist(), lows.tolist(), highs.tolist(), strict=True))


def _add_all(pairs: list[tuple[_Moments, np.ndarray]]) -> None:
    """``moments.add(x)`` for every pair (the blocks all of one length): each block's :func:`numpy_moments`,
    merged; compiled (:func:`_reductions`) when it can be, the same numbers (tests/test_kernels.py)."""
    if not pairs or len(pairs[0][1]) == 0:
        return
    n_b = len(pairs[0][1])
    columns = [column for _, column in pairs]
    compiled = _reductions() if _contiguous(*columns) else None
    if compiled is not None:
        module, chunk = compiled
        block = [module.block_moments(column, chunk) for column in columns]
    else:
        block = numpy_moments(columns)
    for (moments, _), (mean_b, m2_b, low, high) in zip(pairs, block, strict=True):
        moments.merge(n_b, mean_b, m2_b, low, high)


def _numpy_line(t: np.ndarray, x: np.ndarray) -> tuple[float, float, float, float]:
    """(mean of t, mean of x, sum of (t - its mean)^2, sum of (t - its mean) (x - its mean)) of a block, numpy."""
    mt, mx = float(np.mean(t)), float(np.mean(x))
    return mt, mx, float(np.sum(np.square(t - mt))), float(np.sum((t - mt) * (x - mx)))


def _compiled_line(module: Any, chunk: int, t: np.ndarray, x: np.ndarray) -> tuple[float, float, float, float]:
    """:func:`_numpy_line` with the compiled reductions (the same numbers)."""
    n = len(t)
    mt, mx = module.pairwise_sum(t, 0, n, chunk) / n, module.pairwise_sum(x, 0, n, chunk) / n
    return mt, mx, module.pairwise_squares(t, mt, 0, n, chunk), module.pairwise_products(t, mt, x, mx, 0, n, chunk)


class _Line:
    """The least-squares straight line through a stream of blocks of (t, x), merged exactly (the bivariate
    form of :class:`_Moments`): its ``slope`` and the ``residual_std`` about it, and ``x``'s own moments."""

    __slots__ = ("mean_t", "mean_x", "mtt", "mtx", "n", "x")

    def __init__(self) -> None:
        self.n, self.mean_t, self.mean_x, self.mtt, self.mtx = 0, 0.0, 0.0, 0.0, 0.0
        self.x = _Moments()

    def add(self, t: np.ndarray, x: np.ndarray) -> None:
        if len(x) == 0:
            return
        self.x.add(x)
        n_b = len(x)
        compiled = _reductions() if _contiguous(t, x) else None
        mt_b, mx_b, mtt_b, mtx_b = _numpy_line(t, x) if compiled is None else _compiled_line(*compiled, t, x)
        n = self.n + n_b
        dt, dx = mt_b - self.mean_t, mx_b - self.mean_x
        self.mtt += mtt_b + dt * dt * self.n * n_b / n
        self.mtx += mtx_b + dt * dx * self.n * n_b / n
        self.mean_t += dt * n_b / n
        self.mean_x += dx * n_b / n
        self.n = n

    @property
    def slope(self) -> float:
        return self.mtx / self.mtt if self.mtt > 0 else math.nan

    @property
    def residual_std(self) -> float:
        """sqrt of the mean squared residual about the line (x's variance less the line's part)."""
        if self.mtt <= 0:
            return math.nan
        return math.sqrt(max(0.0, self.x.m2 - self.mtx * self.mtx / self.mtt) / self.n)


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


class _AxisMetrics:
    """The paper's metrics of one axis, accumulated block by block."""

    def __init__(self, axis, period: float, hull_tracking: bool) -> None:
        self.coulomb = axis.friction.coulomb_level if axis.friction is not None else 0.0
        keys = ("rate", "angle", "control", "hull", "tracking", "noise", "noise_angle")
        self.moments = {key: _Moments() for key in keys}
        self.period = period
        self.hull_tracking = hull_tracking
        self.noise_angle = 0.0  # integral of the gyro noise up to the next block's first sample, rad
        self.estimates = {spec.name: (_Moments(), _Moments()) for spec in axis.observers}
        # Coulomb estimators are scored against the true Coulomb level, disturbance observers
        # (signed torque estimates) against the applied friction torque.
        self.against_friction = {s.name for s in axis.observers if type(s).estimates == "disturbance"}

    def add(self, a, command: np.ndarray, window: slice) -> None:
        """Add a block's axis columns ``a``; ``window``: its rows in the metrics window (a slice: views)."""
        noise = a.rate_measured - a.rate
        # W[k] = T sum_{j<k} n[j]: the angle that integrating v_m instead of v adds by sample k
        noise_angle = self.noise_angle + self.period * (np.cumsum(noise) - noise)
        self.noise_angle += self.period * float(np.sum(noise))
        if window.start >= len(noise):
            return
        hull = a.hull_rate[window]
        m = self.moments
        pairs = [(m["rate"], a.rate[window]), (m["angle"], a.angle[window]), (m["control"], a.control[window]),
                 (m["hull"], hull), (m["tracking"], hull - command[window]), (m["noise"], noise[window]),
                 (m["noise_angle"], noise_angle[window])]  # fmt: skip
        for name, (estimate, error) in self.estimates.items():
            e = a.estimate[name][window]
            truth = a.friction[window] if name in self.against_friction else self.coulomb
            pairs += [(estimate, e), (error, e - truth)]
        _add_all(pairs)

    def result(self) -> dict[str, Any]:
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
        out = {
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
        if not self.hull_tracking:
            del out["hull_tracking_error"]
        return out


class MetricsAccumulator:
    """A sink (``add(block, start)``) that accumulates the metrics of a run.

    The paper's one-axis turret gives the keys of the table in docs/running.md ("Metrics") at the top level. A
    two-axis run gives them per axis under ``axes.<name>`` (without ``hull_tracking_error``, which moves to ``hull``),
    and ``los`` (line of sight) and ``hull`` (the hull's motion) sections.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.multi = len(scenario.axes) > 1
        self.axes = {a.name: _AxisMetrics(a, scenario.sim.period, not self.multi) for a in scenario.axes}
        self.reference: np.ndarray | None = None  # the bore at the window's first sample
        keys = ("los", "traverse", "elevation", "steering", "yaw_gyro", "pitch", "roll", "bounce", "bounce_acc",
                "tracking", "lifted")  # fmt: skip
        self.vehicle = {key: _Moments() for key in keys}
        # the road-wheel stations of a terrain hull (None: the hull rides on no suspension)
        self.stations = _stations(scenario) if getattr(scenario.hull, "kind", "") == "terrain" else None
        self.lines = {"traverse": _Line(), "elevation": _Line()}  # stabilization accuracy per axis

    def add(self, block: Trace, start: int = 0) -> None:
        # the samples at t >= metrics_start: times ascend, so they are the rows from the first such one
        first = int(np.searchsorted(block.time, self.scenario.metrics_start - 1e-12))
        window = slice(first, len(block.time))
        for name, acc in self.axes.items():
            acc.add(block.axes[name], block.hull_rate_command, window)
        if self.multi and first < len(block.time):
            self._add_vehicle(block, window)

    def _add_vehicle(self, block: Trace, window: slice) -> None:
        v = block.vehicle
        bore = np.column_stack([v["bore_x"][window], v["bore_y"][window], v["bore_z"][window]])
        if self.reference is None:
            self.reference = bore[0].copy()
        angles = _azimuth_elevation(bore)  # (shared by both)
        los, traverse, elevation = line_of_sight(bore, self.reference, angles)
        m = self.vehicle
        t = block.time[window] - self.scenario.metrics_start
        along, up = bore_angles(bore, self.reference, angles)
        self.lines["traverse"].add(t, along)
        self.lines["elevation"].add(t, up)
        steering = v["hull_yaw_rate"][window]
        _add_all([
            (m["los"], los), (m["traverse"], traverse), (m["elevation"], elevation), (m["steering"], steering),
            (m["yaw_gyro"], block.axes[self.scenario.axes[0].name].hull_rate[window]),
            (m["tracking"], steering - block.hull_rate_command[window]), (m["pitch"], v["hull_pitch_rate"][window]),
            (m["roll"], v["hull_roll_rate"][window]), (m["bounce"], v["hull_bounce_velocity"][window]),
            (m["bounce_acc"], v["hull_bounce_acceleration"][window]), (m["lifted"], v["stations_lifted"][window]),
        ])  # fmt: skip

    def result(self) -> dict[str, Any]:
        """Metrics (see docs/running.md, "Metrics"); keys and units are part of the product."""
        head = {
            "scenario": self.scenario.name,
            "window_s": [float(self.scenario.metrics_start), float(self.scenario.duration)],
        }
        if not self.multi:
            return {**head, **next(iter(self.axes.values())).result()}
        m = self.vehicle
        along, up = self.lines["traverse"], self.lines["elevation"]
        mrad = 1e3
        # station-samples out of contact over all station-samples (None without a suspension)
        lifted = m["lifted"]
        lift_off = _finite(lifted.mean / self.stations if lifted.n else math.nan) if self.stations else None
        return {
            **head,
            "axes": {name: acc.result() for name, acc in self.axes.items()},
            "los": {
                "std_mrad": _finite(math.hypot(along.x.std, up.x.std) * mrad),
                "traverse_std_mrad": _finite(along.x.std * mrad),
                "elevation_std_mrad": _finite(up.x.std * mrad),
                "traverse_jitter_mrad": _finite(along.residual_std * mrad),
                "elevation_jitter_mrad": _finite(up.residual_std * mrad),
                "traverse_drift_mrad_s": _finite(along.slope * mrad),
                "elevation_drift_mrad_s": _finite(up.slope * mrad),
                "rms_mrad": _finite(m["los"].rms * mrad),
                "peak_mrad": _finite(m["los"].peak_abs * mrad),
                "traverse_rms_mrad": _finite(m["traverse"].rms * mrad),
                "elevation_rms_mrad": _finite(m["elevation"].rms * mrad),
            },
            "hull": {
                "steering_rate_rms": _finite(m["steering"].rms),
                "yaw_gyro_rate_rms": _finite(m["yaw_gyro"].rms),
                "pitch_rate_rms": _finite(m["pitch"].rms),
                "roll_rate_rms": _finite(m["roll"].rms),
                "bounce_velocity_rms": _finite(m["bounce"].rms),
                "bounce_acceleration_rms": _finite(m["bounce_acc"].rms),
                "yaw_tracking_error": _finite(m["tracking"].rms),
                "lift_off_fraction": lift_off,
            },
        }


def _stations(scenario: Scenario) -> int:
    """How many road-wheel stations the scenario's suspension has (both sides)."""
    from .vehicle import VehicleSpec

    return len((scenario.vehicle or VehicleSpec()).stations())


def _azimuth_elevation(bore: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(world azimuth, elevation above the horizontal) in rad of the unit bore vectors ``bore`` (n, 3)."""
    return np.arctan2(bore[:, 1], bore[:, 0]), np.arcsin(np.clip(bore[:, 2], -1.0, 1.0))


def bore_angles(
    bore: np.ndarray, reference: np.ndarray, angles: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(traverse, elevation) in rad of the unit bore vectors ``bore`` (n, 3) from ``reference``, as the field
    measures stabilization accuracy: the change of the bore's world azimuth times the cosine of its
    elevation (an angle across the line of sight), and the change of its elevation above the horizontal.
    ``angles``: the bore's :func:`_azimuth_elevation` when the caller has them."""
    azimuth, elevation = angles if angles is not None else _azimuth_elevation(bore)
    change = (azimuth - math.atan2(reference[1], reference[0]) + math.pi) % (2 * math.pi) - math.pi
    return change * np.cos(elevation), elevation - math.asin(max(-1.0, min(1.0, float(reference[2]))))


def line_of_sight(
    bore: np.ndarray, reference: np.ndarray, angles: tuple[np.ndarray, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(angle, traverse, elevation) in rad of the unit bore vectors ``bore`` (n, 3) against ``reference``:
    the angle between them (a target at infinity), the difference of their azimuths in the horizontal
    plane, and the difference of their elevations above it. ``angles``: the bore's :func:`_azimuth_elevation`
    when the caller has them."""
    cross = np.cross(bore, reference)
    angle = np.arctan2(np.linalg.norm(cross, axis=1), bore @ reference)
    azimuth, bore_elevation = angles if angles is not None else _azimuth_elevation(bore)
    traverse = (azimuth - math.atan2(reference[1], reference[0]) + math.pi) % (2 * math.pi) - math.pi
    elevation = bore_elevation - math.asin(max(-1.0, min(1.0, float(reference[2]))))
    return angle, traverse, elevation
