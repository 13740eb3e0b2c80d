"""Feedback controller C(s), discretized by Tustin and run as a difference equation.

The default is the paper's lag compensator with integrator, Eq. (23):
``C(s) = 1.509e5 (s + 103.6) / (s (s + 603.5))``, acting on ``0 - feedback`` (prefilter P(s) = 1).
The paper's plant has unit inertia; with ``per_unit_inertia`` (the default) C(s) is read per unit
inertia and the torque is ``J C(s)[e]`` for the axis's inertia J, so the loop is the paper's for
any J. A ``torque_limit`` clamps the motor torque, and the controller's state is updated with the
torque actually applied (anti-windup, see :class:`DiscreteController`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import numpy as np

from .kernels import tdf2_update
from .params import Problems, param

PAPER_NUM = (1.509e5, 1.509e5 * 103.6)
PAPER_DEN = (1.0, 603.5, 0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerSpec:
    """C(s) as numerator and denominator polynomials in s, descending powers."""

    num: tuple[float, ...] = param(PAPER_NUM, doc="numerator of C(s), descending powers of s", nonempty=True)
    den: tuple[float, ...] = param(PAPER_DEN, doc="denominator of C(s), descending powers of s", nonempty=True)
    feedback: str = param("measured", doc='"measured" (v_m) or "observer:<name>" (that observer\'s v_hat)')
    per_unit_inertia: bool = param(True, doc="C(s) is per unit inertia: the torque is J C(s)[e] (J of the axis)")
    torque_limit: float | None = param(None, unit="N m", doc="motor torque limit |u| <= torque_limit", gt=0.0)

    def check(self, where: str, problems: Problems) -> None:
        """C(s) must be proper with a nonzero leading denominator coefficient."""
        if self.den and self.den[0] == 0.0:
            problems.add(f"{where}.den", "leading coefficient is zero (got 0.0, expected nonzero)")
        if len(self.num) > len(self.den):
            problems.add(
                f"{where}.num",
                f"C(s) is improper (got {len(self.num)} coefficients, expected at most {len(self.den)})",
            )
        if not (self.feedback == "measured" or self.feedback.startswith("observer:")):
            problems.add(
                f"{where}.feedback",
                f'unknown feedback (got {self.feedback!r}, expected "measured" or "observer:<name>")',
            )

    @property
    def feedback_observer(self) -> str | None:
        """Name of the observer whose v_hat is fed back, or None for the measured rate."""
        return self.feedback.split(":", 1)[1] if self.feedback.startswith("observer:") else None


def tustin(num: tuple[float, ...], den: tuple[float, ...], period: float) -> tuple[np.ndarray, np.ndarray]:
    """Tustin (bilinear) discretization of C(s) at sample period ``period`` in s.

    Returns ``(b, a)``, coefficients in powers of z^-1 with ``a[0] = 1`` and ``len(b) == len(a)`` (new arrays;
    each distinct discretization is computed once per process: a study's runs share their controllers).
    """
    key = (tuple(float(x) for x in num), tuple(float(x) for x in den), float(period))
    known = _TUSTIN.get(key)
    if known is None:
        if len(_TUSTIN) >= TUSTIN_CACHE:
            _TUSTIN.clear()
        known = _TUSTIN[key] = _tustin(num, den, period)
    return known[0].copy(), known[1].copy()


_TUSTIN: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
TUSTIN_CACHE = 256


def _tustin(num: tuple[float, ...], den: tuple[float, ...], period: float) -> tuple[np.ndarray, np.ndarray]:
    if not any(num):  # C(s) = 0: no feedback (scipy warns on an all-zero numerator)
        return np.zeros(len(den)), np.concatenate([[1.0], np.zeros(len(den) - 1)])
    from scipy import signal  # here, not at import: scipy.signal takes 0.85 s to load (every worker pays it)

    bz, az, _ = signal.cont2discrete((list(num), list(den)), period, method="bilinear")
    b = np.atleast_1d(np.squeeze(bz))
    a = np.atleast_1d(np.squeeze(az))
    b = np.concatenate([np.zeros(len(a) - len(b)), b]) if len(b) < len(a) else b
    return b / a[0], a / a[0]


class DiscreteController:
    """Difference equation of a discrete transfer function, transposed direct form II.

    With ``b``, ``a`` in powers of z^-1 (``a[0] = 1``) and order n, each sample computes
    (:func:`turret_stab.kernels.tdf2_update`, the one implementation both backends run)::

        y    = b[0] e + z[0]
        y_a  = min(max(y, low), high)                       (the output actually applied)
        z[i] = z[i+1] + b[i+1] e - a[i+1] y_a      (i = 0 .. n-1, z[n] = 0)

    ``update(e)`` (no limits) and ``update_limited(e, low, high)`` are called once per control sample
    with the error e = 0 - feedback in rad/s and return the feedback torque in N m, held until the next
    sample. Updating the state with the applied output is the anti-windup of a saturated loop: an
    integrator's state then follows what the motor really gives instead of winding up. Without
    limits (``low = -inf``, ``high = inf``) ``y_a = y`` exactly.

    ``coefficients`` (``b`` then ``a``) and ``z`` are the kernel's parameter and state lists.
    """

    def __init__(self, b: np.ndarray, a: np.ndarray) -> None:
        self.b = [float(x) for x in b]
        self.a = [float(x) for x in a]
        self.order = n = len(self.a) - 1
        self.coefficients = self.b + self.a
        self.z = [0.0] * n
        self.update_limited = partial(tdf2_update, self.coefficients, 0, n + 1, self.z, 0, n)
        """``update_limited(e, low, high)``: one sample, the output clamped to [low, high] N m."""

    def update(self, e: float) -> float:
        return self.update_limited(e, -math.inf, math.inf)

    @classmethod
    def from_spec(cls, spec: ControllerSpec, period: float, inertia: float = 1.0) -> DiscreteController:
        """C(s) of ``spec`` at ``period`` s, times the axis ``inertia`` if the spec is per unit inertia."""
        b, a = tustin(spec.num, spec.den, period)
        return cls(b * inertia if spec.per_unit_inertia else b, a)

    @property
    def state(self) -> list[float]:
        """The internal states z (a copy, for inspection)."""
        return list(self.z)
