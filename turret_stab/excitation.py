"""A known torque injected at an axis's motor (``[excitation]``, or ``[azimuth.excitation]`` /
``[elevation.excitation]`` on the two-axis vehicle): sums of sines, for frequency responses.

At every control sample the loop adds ``x(t_k) = e(t_k) sum_i amplitude_i sin(2 pi frequency_i t_k +
phase_i)`` (N m, at the motor) to the axis's commanded torque, inside the axis's torque limit: the
controller's output is clamped so that feedback, compensation and excitation together stay within it
(the excitation alone is clamped to it), and the controller's anti-windup sees what is applied. The
observers see it as part of the known torque. The trace's ``control`` includes it (the motor torque);
``control_feedback`` and ``control_compensation`` do not. ``e(t)`` is 1, or with ``ramp`` > 0 a
raised-cosine start ``(1 - cos(pi t / ramp)) / 2`` over the first ``ramp`` seconds (a smooth start excites
the plant's own modes, a drive's resonance, much less than a step). The samples are computed per block
(numpy), so the per-sample cost is one array read; an axis without the table runs exactly as before.

:mod:`turret_stab.response` opens the loop (C(s) = 0) and injects one sine per frequency to measure the
plant; a user can inject any torque the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import Problems, check_harmonic_lengths, param

MAX_EXCITATION = 1e6
"""N m: the largest peak torque an excitation may have (the loop's divergence limit on the motor torque)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class ExcitationSpec:
    """Motor torque harmonics added to an axis's command at every control sample, inside its torque limit (the
    module docstring has the details)."""

    amplitude: tuple[float, ...] = param(unit="N m", doc="amplitude of each harmonic, at the motor", nonempty=True)
    frequency: tuple[float, ...] = param(unit="Hz", doc="frequency of each harmonic", ge=0.0, nonempty=True)
    phase: tuple[float, ...] = param((), unit="rad", doc="phase of each harmonic (default zeros)")
    ramp: float = param(0.0, unit="s", doc="raised-cosine start over this time (0: none)", ge=0.0)

    def __post_init__(self) -> None:
        if not self.phase:
            object.__setattr__(self, "phase", tuple(0.0 for _ in self.amplitude))

    def check(self, where: str, problems: Problems) -> None:
        """One entry per harmonic in every array; a peak the loop accepts."""
        check_harmonic_lengths(self, where, problems)
        peak = sum(abs(a) for a in self.amplitude)
        if not peak <= MAX_EXCITATION:
            problems.add(f"{where}.amplitude", f"too high (got a peak of {peak:g} N m, expected at most "
                         f"{MAX_EXCITATION:g} N m)")  # fmt: skip

    def check_sampling(self, period: float, where: str, problems: Problems) -> None:
        """Every harmonic below the Nyquist frequency of the control period (the torque is held over it)."""
        nyquist = 0.5 / period
        above = [f for f in self.frequency if f >= nyquist]
        if above:
            problems.add(f"{where}.frequency", f"at or above the Nyquist frequency of the control period (got "
                         f"{max(above):g} Hz, expected < {nyquist:g} Hz)")  # fmt: skip

    def torques(self, times: np.ndarray) -> np.ndarray:
        """The excitation in N m at ``times`` (s)."""
        out = np.zeros_like(times, dtype=float)
        for a, f, p in zip(self.amplitude, self.frequency, self.phase, strict=True):
            out += a * np.sin(2.0 * math.pi * f * times + p)
        if self.ramp > 0.0:
            rising = times < self.ramp
            out[rising] *= 0.5 * (1.0 - np.cos(math.pi * np.maximum(times[rising], 0.0) / self.ramp))
        return out
