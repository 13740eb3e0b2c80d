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

from .params import Problems, Registry, param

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
        n = len(self.amplitude)
        for name in ("frequency", "phase"):
            got = len(getattr(self, name))
            if got != n:
                problems.add(
                    f"{where}.{name}",
                    f"length differs from amplitude (got {got} values, expected {n})",
                )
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
        out = np.zeros_like(times, dtype=float)
        for a, f, p in zip(self.amplitude, self.frequency, self.phase, strict=True):
            out += a * np.sin(2.0 * np.pi * f * times + p)
        return out
