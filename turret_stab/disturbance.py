"""Hull angular-rate profiles: the base-motion disturbance v_d(t) of the paper, in rad/s.

The profile is a command to the hull's rate servo in the MJCF model; the hull is a dynamic
body, so its motion reaches the turret only through the bearing (friction and motor torque).

To add a profile: a frozen dataclass with ``param`` fields and ``rate(time) -> rad/s``,
decorated with ``@register("kind")``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import Problems, Registry, check_harmonic_lengths, param

MAX_HULL_RATE = 10.0
"""rad/s: the largest hull rate a profile may command (a tracked vehicle yaws, pitches and rolls at
well under 1 rad/s); beyond it a scenario is most likely a units mistake."""

HULL_PROFILES = Registry("hull")
register = HULL_PROFILES.register
"""Class decorator: make a hull profile selectable as ``[hull] kind = <kind>``."""


@register("harmonics")
@dataclass(frozen=True, slots=True, kw_only=True)
class Harmonics:
    """Sum of sines: ``v_d(t) = sum_i amplitude_i sin(2 pi frequency_i t + phase_i)`` in rad/s.

    The paper (Sec. 5) builds its disturbance "by adding some harmonics so that the direction of
    the friction force changes frequently"; it gives no values, so scenarios choose them.
    """

    amplitude: tuple[float, ...] = param(unit="rad/s", doc="amplitude of each harmonic", nonempty=True)
    frequency: tuple[float, ...] = param(unit="Hz", doc="frequency of each harmonic", ge=0.0, nonempty=True)
    phase: tuple[float, ...] = param((), unit="rad", doc="phase of each harmonic (default zeros)")

    def __post_init__(self) -> None:
        if not self.phase:
            object.__setattr__(self, "phase", tuple(0.0 for _ in self.amplitude))

    def check(self, where: str, problems: Problems) -> None:
        """Cross-field checks: one entry per harmonic in every array; a hull rate a vehicle can have."""
        check_harmonic_lengths(self, where, problems)
        peak = sum(abs(a) for a in self.amplitude)
        if peak > MAX_HULL_RATE:
            problems.add(
                f"{where}.amplitude",
                f"hull rate too high (got a peak of {peak:g} rad/s, expected at most {MAX_HULL_RATE:g} rad/s)",
            )

    def check_sampling(self, timestep: float, where: str, problems: Problems) -> None:
        """Every harmonic below the Nyquist frequency of the MuJoCo step, 1 / (2 timestep)."""
        nyquist = 0.5 / timestep
        above = [f for f in self.frequency if f >= nyquist]
        if above:
            problems.add(
                f"{where}.frequency",
                f"above the Nyquist frequency of the timestep (got {max(above):g} Hz, expected < {nyquist:g} Hz)",
            )

    def rate(self, time: float) -> float:
        """Commanded hull rate v_d in rad/s at ``time`` in s."""
        total = 0.0
        for a, f, p in zip(self.amplitude, self.frequency, self.phase, strict=True):
            total += a * math.sin(2.0 * math.pi * f * time + p)
        return total

    def rates(self, times: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`rate` over an array of times in s."""
        return _harmonic_sum(self.amplitude, self.frequency, self.phase, times)


def _harmonic_sum(amplitude, frequency, phase, times: np.ndarray) -> np.ndarray:
    """``sum_i amplitude_i sin(2 pi frequency_i t + phase_i)`` at ``times`` (s); no phases: zeros."""
    out = np.zeros_like(times, dtype=float)
    for a, f, p in zip(amplitude, frequency, phase or (0.0,) * len(amplitude), strict=True):
        out += a * np.sin(2.0 * np.pi * f * times + p)
    return out


def _check_harmonics(obj, prefix: str, where: str, problems: Problems, limit: float = MAX_HULL_RATE) -> None:
    amplitude = getattr(obj, f"{prefix}amplitude")
    for name in ("frequency", "phase"):
        got = len(getattr(obj, f"{prefix}{name}"))
        if got != len(amplitude) and not (name == "phase" and got == 0):
            problems.add(f"{where}.{prefix}{name}", f"length differs from {prefix}amplitude (got {got} values, "
                         f"expected {len(amplitude)})")  # fmt: skip
    peak = sum(abs(a) for a in amplitude)
    if peak > limit:
        problems.add(f"{where}.{prefix}amplitude", f"too high (got a peak of {peak:g}, expected at most {limit:g})")


VEHICLE_DOFS = ("bounce", "pitch", "roll")
"""The hull's suspended degrees of freedom, in the order of :meth:`Prescribed.vehicle_rates`."""


@register("prescribed")
@dataclass(frozen=True, slots=True, kw_only=True)
class Prescribed:
    """Two-axis vehicle, controlled experiment: harmonics per hull degree of freedom, followed by stiff
    drives (yaw, pitch and roll rates in rad/s; bounce velocity in m/s), each
    ``sum_i amplitude_i sin(2 pi frequency_i t + phase_i)``. An empty degree of freedom is held still."""

    yaw_amplitude: tuple[float, ...] = param((), unit="rad/s", doc="amplitude of each yaw rate harmonic")
    yaw_frequency: tuple[float, ...] = param((), unit="Hz", doc="frequency of each yaw rate harmonic", ge=0.0)
    yaw_phase: tuple[float, ...] = param((), unit="rad", doc="phase of each yaw rate harmonic (default zeros)")
    pitch_amplitude: tuple[float, ...] = param((), unit="rad/s", doc="amplitude of each pitch rate harmonic")
    pitch_frequency: tuple[float, ...] = param((), unit="Hz", doc="frequency of each pitch rate harmonic", ge=0.0)
    pitch_phase: tuple[float, ...] = param((), unit="rad", doc="phase of each pitch rate harmonic (default zeros)")
    roll_amplitude: tuple[float, ...] = param((), unit="rad/s", doc="amplitude of each roll rate harmonic")
    roll_frequency: tuple[float, ...] = param((), unit="Hz", doc="frequency of each roll rate harmonic", ge=0.0)
    roll_phase: tuple[float, ...] = param((), unit="rad", doc="phase of each roll rate harmonic (default zeros)")
    bounce_amplitude: tuple[float, ...] = param((), unit="m/s", doc="amplitude of each bounce velocity harmonic")
    bounce_frequency: tuple[float, ...] = param((), unit="Hz", doc="frequency of each bounce velocity harmonic", ge=0.0)
    bounce_phase: tuple[float, ...] = param(
        (), unit="rad", doc="phase of each bounce velocity harmonic (default zeros)"
    )

    def check(self, where: str, problems: Problems) -> None:
        for prefix in ("yaw_", "pitch_", "roll_", "bounce_"):
            _check_harmonics(self, prefix, where, problems)

    def check_sampling(self, timestep: float, where: str, problems: Problems) -> None:
        nyquist = 0.5 / timestep
        for prefix in ("yaw_", "pitch_", "roll_", "bounce_"):
            above = [f for f in getattr(self, f"{prefix}frequency") if f >= nyquist]
            if above:
                problems.add(f"{where}.{prefix}frequency", f"above the Nyquist frequency of the timestep (got "
                             f"{max(above):g} Hz, expected < {nyquist:g} Hz)")  # fmt: skip

    def check_model(self, model, where: str, problems: Problems) -> None:
        if not model.vehicle_dofs and any(getattr(self, f"{p}_amplitude") for p in VEHICLE_DOFS):
            problems.add(where, 'pitch, roll and bounce need the two-axis vehicle (sim.model = "turret_two_axis")')

    def rate(self, time: float) -> float:
        return float(self.rates(np.array([time]))[0])

    def rates(self, times: np.ndarray) -> np.ndarray:
        """Yaw rate command in rad/s."""
        return _harmonic_sum(self.yaw_amplitude, self.yaw_frequency, self.yaw_phase, times)

    def vehicle_rates(self, times: np.ndarray) -> np.ndarray:
        """(len(times), 3): bounce velocity (m/s), pitch and roll rates (rad/s)."""
        return np.column_stack([
            _harmonic_sum(getattr(self, f"{p}_amplitude"), getattr(self, f"{p}_frequency"),
                          getattr(self, f"{p}_phase"), times)
            for p in VEHICLE_DOFS
        ])  # fmt: skip


@register("recorded")
@dataclass(frozen=True, slots=True, kw_only=True)
class Recorded:
    """Two-axis vehicle: hull rates recorded in a CSV file (``path``, relative to the scenario), linearly
    interpolated and followed by stiff drives. Columns (a header row names them): ``time`` (s),
    ``yaw_rate``, ``pitch_rate``, ``roll_rate`` (rad/s) and optionally ``bounce_velocity`` (m/s), no other. Times
    must increase strictly and cover the run; every value must be finite."""

    path: str = param(doc="CSV file of hull rates, relative to the scenario file (its columns: above)")
    base: str = param("", doc="folder the path is relative to (set by the loader)")

    def _table(self) -> dict[str, np.ndarray]:
        return _read_recorded(self.file())

    def file(self):
        from pathlib import Path

        path = Path(self.path)
        return path if path.is_absolute() or not self.base else Path(self.base) / path

    def check(self, where: str, problems: Problems) -> None:
        try:
            table = self._table()
        except OSError as exc:
            problems.add(f"{where}.path", f"cannot use {self.path!r} ({exc.strerror or type(exc).__name__})")
            return
        except ValueError as exc:  # the reason names a line and what was expected, never the file's content
            problems.add(f"{where}.path", f"cannot use {self.path!r} ({exc})")
            return
        t = table["time"]
        if len(t) < 2 or not np.all(np.diff(t) > 0):
            problems.add(f"{where}.path", "time must increase strictly (got a non-increasing time column)")
        for name, column in table.items():
            if not np.all(np.isfinite(column)):
                problems.add(f"{where}.path", f"column {name!r} has values that are not finite")
            if name != "time" and np.max(np.abs(column), initial=0.0) > MAX_HULL_RATE:
                problems.add(f"{where}.path", f"column {name!r} exceeds {MAX_HULL_RATE:g}")

    def covers(self, duration: float) -> bool:
        t = self._table()["time"]
        return t[0] <= 0.0 and t[-1] >= duration

    def rate(self, time: float) -> float:
        return float(self.rates(np.array([time]))[0])

    def rates(self, times: np.ndarray) -> np.ndarray:
        table = self._table()
        return np.interp(times, table["time"], table["yaw_rate"])

    def vehicle_rates(self, times: np.ndarray) -> np.ndarray:
        table = self._table()
        bounce = table.get("bounce_velocity", np.zeros_like(table["time"]))
        return np.column_stack([np.interp(times, table["time"], c) for c in (bounce, table["pitch_rate"],
                                                                             table["roll_rate"])])  # fmt: skip


_RECORDED_CACHE: dict[tuple[str, int, int, int], dict[str, np.ndarray]] = {}
RECORDED_COLUMNS = ("time", "yaw_rate", "pitch_rate", "roll_rate", "bounce_velocity")
"""The columns a recorded hull CSV may have; all but the last are required."""


def _read_recorded(path) -> dict[str, np.ndarray]:
    """The CSV's columns as arrays (lines starting with # are comments; the first other line names the
    columns), cached by path, modification time, size and inode. Read as every input is
    (:func:`~turret_stab.inputs.read_bounded`): a regular file of at most 50 MiB, a FIFO or device refused
    unopened. ValueError names the first bad line and what was expected, never the file's content."""
    import csv
    import io
    import os

    from .inputs import MAX_RECORDED_BYTES, read_bounded

    info = os.stat(path)
    key = (str(path), info.st_mtime_ns, info.st_size, info.st_ino)
    if key not in _RECORDED_CACHE:
        data = read_bounded(path, MAX_RECORDED_BYTES, "a CSV file")
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"not UTF-8 text (byte {data[exc.start]:#04x} at offset {exc.start})") from None
        reader = csv.reader(io.StringIO(text, newline=""))
        try:
            lines = [(reader.line_num, row) for row in reader if row and not row[0].startswith("#")]
        except csv.Error as exc:
            raise ValueError(f"not a CSV file (line {reader.line_num}: {exc})") from None
        if not lines:
            raise ValueError("no header line (expected one naming time, yaw_rate, pitch_rate, roll_rate)")
        number, header = lines[0]
        names = [name.strip() for name in header]
        expected = f"expected a header naming {', '.join(RECORDED_COLUMNS[:-1])} and optionally {RECORDED_COLUMNS[-1]}"
        missing = [n for n in RECORDED_COLUMNS[:-1] if n not in names]
        if missing:
            raise ValueError(f"missing columns {', '.join(missing)} in line {number}, the header ({expected})")
        if any(n not in RECORDED_COLUMNS for n in names) or len(set(names)) < len(names):
            raise ValueError(f"line {number}, the header, has an unknown or repeated column ({expected})")
        values = []
        for number, row in lines[1:]:
            if len(row) != len(names):
                raise ValueError(f"line {number} has {len(row)} values, expected {len(names)}")
            try:
                values.append([float(x) for x in row])
            except ValueError:
                raise ValueError(f"line {number} is not numbers") from None
        table = np.array(values, dtype=float).reshape(-1, len(names))
        _RECORDED_CACHE.clear()
        _RECORDED_CACHE[key] = {n: table[:, i] for i, n in enumerate(names)}
    return _RECORDED_CACHE[key]


@register("terrain")
@dataclass(frozen=True, slots=True, kw_only=True)
class Terrain:
    """Two-axis vehicle on its suspension over an ISO 8608 road (:mod:`turret_stab.road`): bounce, pitch
    and roll are free and ride on the springs; every road-wheel station follows the road height under it
    (a point contact, or the road averaged over ``[vehicle] contact_length``; a wheel leaves the road
    rather than pull the hull down, see :class:`turret_stab.vehicle.VehicleSpec`), station j seeing the road
    x_j / speed before the pitch axis does. The yaw is steered by optional harmonics (rad/s).

    The road starts flat and reaches its full roughness over ``ramp`` m, so that the run starts at the
    suspension's static equilibrium (start the metrics after it: ramp / speed s).
    """

    road_class: str = param("E", doc="ISO 8608 class, A (smoothest) to H", choices=tuple("ABCDEFGH"))
    speed: float = param(10.0, unit="m/s", doc="forward speed", gt=0.0)
    band: tuple[float, ...] = param((0.011, 2.83), unit="cycles/m", doc="spatial-frequency band of the road")
    waviness: float = param(2.0, doc="ISO 8608 waviness w", gt=0.0)
    tracks: str = param("independent", doc="left and right profiles", choices=("independent", "identical"))
    road_seed: int | None = param(None, doc="seed of the road (default: the scenario's seed)", ge=0)
    ramp: float = param(10.0, unit="m", doc="distance over which the road's roughness fades in", ge=0.0)
    yaw_amplitude: tuple[float, ...] = param((), unit="rad/s", doc="amplitude of each steering yaw rate harmonic")
    yaw_frequency: tuple[float, ...] = param((), unit="Hz", doc="frequency of each yaw rate harmonic", ge=0.0)
    yaw_phase: tuple[float, ...] = param((), unit="rad", doc="phase of each yaw rate harmonic (default zeros)")

    def check(self, where: str, problems: Problems) -> None:
        _check_harmonics(self, "yaw_", where, problems)
        if len(self.band) != 2 or not 0.008 <= self.band[0] < self.band[1] < 10.0:  # road.MIN_BAND; its grid
            problems.add(f"{where}.band", f"expected [low, high] with 0.008 <= low < high < 10 (got {list(self.band)}: "
                         "the road's filter carries wavelengths up to 125 m, its 0.05 m grid frequencies below 10 "
                         "cycles/m)")  # fmt: skip
        if self.speed > 40.0:
            problems.add(f"{where}.speed", f"out of range (got {self.speed}, expected <= 40 m/s)")

    def check_model(self, model, where: str, problems: Problems) -> None:
        if not model.vehicle_dofs:
            problems.add(where, 'terrain needs the two-axis vehicle (sim.model = "turret_two_axis")')

    def check_duration(self, duration: float, where: str, problems: Problems) -> None:
        """Every road is 52.4 km long (:class:`turret_stab.vehicle.RoadInput`): a run must end on it."""
        from .vehicle import RoadInput

        drivable = RoadInput.LENGTH - 20.0 - self.ramp  # the stations, the ramp and a margin behind the start
        if self.speed * duration > drivable:
            problems.add(
                "duration",
                f"longer than the road (got {duration:g} s at {self.speed:g} m/s, expected at most "
                f"{drivable / self.speed:.6g} s: every road is {RoadInput.LENGTH / 1000:.1f} km long)",
            )

    def rate(self, time: float) -> float:
        return float(self.rates(np.array([time]))[0])

    def rates(self, times: np.ndarray) -> np.ndarray:
        """Steering yaw rate in rad/s."""
        return _harmonic_sum(self.yaw_amplitude, self.yaw_frequency, self.yaw_phase, times)
