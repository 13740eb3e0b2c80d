"""Feedback controller C(s), discretized by Tustin and run as a difference equation.

The default is the paper's lag compensator with integrator, Eq. (23):
``C(s) = 1.509e5 (s + 103.6) / (s (s + 603.5))``, acting on ``0 - feedback`` (prefilter P(s) = 1).
The paper's plant has unit inertia; with ``per_unit_inertia`` (the default) C(s) is read per unit
inertia and the torque is ``J C(s)[e]`` for the axis's inertia J, so the loop is the paper's for
any J. A ``torque_limit`` clamps the motor torque, and while it is clamped the controller runs with its
integrators moved to its own zeros (anti-windup, see :class:`DiscreteController`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from functools import partial

import numpy as np

from .kernels import tdf2_update
from .params import Problems, Registry, param

PAPER_NUM = (1.509e5, 1.509e5 * 103.6)
PAPER_DEN = (1.0, 603.5, 0.0)

CONTROLLERS = Registry("controller")


def register(kind: str):
    """Class decorator: make a user's controller selectable as ``[controller] kind = <kind>`` (the default kind is
    ``"transfer_function"``, :class:`ControllerSpec`).

    A controller spec is a frozen dataclass (fields made with :func:`~turret_stab.params.param`) deriving from
    :class:`ControllerBase` (``feedback``, ``torque_limit``) with ``build(period, inertia)``: the object the loop
    runs, whose ``update_limited(e, low, high)`` is called once per control sample with the error ``e = 0 -
    feedback`` (rad/s) and returns the feedback torque in N m within ``[low, high]`` (the torque limit, net of
    the compensation; +-inf without one: a controller with an integrator uses them against windup; the loop
    clamps what it returns to them in any case). Optionally ``discrete(period, inertia) -> (b, a)``, its linear
    form in powers of z^-1 (``a[0] = 1``, N m per rad/s), which the stability pre-check analyses; without it the
    pre-check leaves the axis out and says so. Only a :class:`DiscreteController` has a compiled form.

    A class that does not derive from :class:`ControllerBase`, or has no ``build``, is refused (``TypeError``)
    when it is registered, as a kind already taken is (``ValueError``)."""
    add = CONTROLLERS.register(kind)

    def checked(cls: type) -> type:
        if not (isinstance(cls, type) and issubclass(cls, ControllerBase) and callable(getattr(cls, "build", None))):
            raise TypeError(
                f"controller kind {kind!r}: {cls.__qualname__} must derive from turret_stab.controller.ControllerBase "
                "and have build(period, inertia)"
            )
        return add(cls)

    return checked


@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerBase:
    """What every controller spec has: the feedback signal and the motor's torque limit."""

    feedback: str = param("measured", doc='"measured" (v_m) or "observer:<name>" (that observer\'s v_hat)')
    torque_limit: float | None = param(None, unit="N m", doc="motor torque limit |u| <= torque_limit", gt=0.0)

    def check(self, where: str, problems: Problems) -> None:
        """``feedback`` is "measured" or "observer:<name>"."""
        check_feedback(self.feedback, where, problems)

    @property
    def feedback_observer(self) -> str | None:
        """Name of the observer whose v_hat is fed back, or None for the measured rate."""
        return self.feedback.split(":", 1)[1] if self.feedback.startswith("observer:") else None


def check_feedback(feedback: str, where: str, problems: Problems) -> None:
    """``feedback`` must be "measured" or "observer:<name>"."""
    if not (feedback == "measured" or feedback.startswith("observer:")):
        problems.add(
            f"{where}.feedback", f'unknown feedback (got {feedback!r}, expected "measured" or "observer:<name>")'
        )


@CONTROLLERS.register("transfer_function")
@dataclass(frozen=True, slots=True, kw_only=True)
class ControllerSpec:
    """C(s) as numerator and denominator polynomials in s, descending powers."""

    num: tuple[float, ...] = param(PAPER_NUM, doc="numerator of C(s), descending powers of s", nonempty=True)
    den: tuple[float, ...] = param(PAPER_DEN, doc="denominator of C(s), descending powers of s", nonempty=True)
    feedback: str = param("measured", doc='"measured" (v_m) or "observer:<name>" (that observer\'s v_hat)')
    per_unit_inertia: bool = param(True, doc="C(s) is per unit inertia: the torque is J C(s)[e] (J of the axis)")
    torque_limit: float | None = param(
        None, unit="N m", doc="motor torque limit |u| <= torque_limit (anti-windup); none: no limit", gt=0.0
    )

    def check(self, where: str, problems: Problems) -> None:
        """C(s) must be proper with a nonzero leading denominator coefficient."""
        if self.den and self.den[0] == 0.0:
            problems.add(f"{where}.den", "leading coefficient is zero (got 0.0, expected nonzero)")
        if len(self.num) > len(self.den):
            problems.add(
                f"{where}.num",
                f"C(s) is improper (got {len(self.num)} coefficients, expected at most {len(self.den)})",
            )
        check_feedback(self.feedback, where, problems)

    @property
    def feedback_observer(self) -> str | None:
        """Name of the observer whose v_hat is fed back, or None for the measured rate."""
        return self.feedback.split(":", 1)[1] if self.feedback.startswith("observer:") else None

    def discrete(self, period: float, inertia: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """(b, a) of C(z) by Tustin at ``period`` s, b times ``inertia`` if per unit inertia."""
        b, a = tustin(self.num, self.den, period)
        return (b * inertia if self.per_unit_inertia else b), a

    def build(self, period: float, inertia: float = 1.0) -> DiscreteController:
        """The difference equation the loop runs (:class:`DiscreteController`)."""
        return DiscreteController.from_spec(self, period, inertia)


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


def anti_windup_polynomial(b: list[float], a: list[float], tolerance: float = 1e-6) -> list[float]:
    """``w`` (powers of z^-1, ``w[0] = 1``) for :class:`DiscreteController`'s clamped output: ``a`` with each
    integrator (a root at z = 1, divided out exactly) and each other root of modulus >= 1 - ``tolerance``
    replaced by a real zero of ``b`` in (0, 1) (nearest 1 first), else by 0."""
    return list(_anti_windup(tuple(b), tuple(a), tolerance))


@functools.lru_cache(maxsize=256)
def _anti_windup(b: tuple[float, ...], a: tuple[float, ...], tolerance: float) -> tuple[float, ...]:
    """:func:`anti_windup_polynomial`, once per distinct controller (a study builds thousands of one)."""
    if len(a) == 1:
        return (1.0,)
    return tuple(_moved_poles(list(b), list(a), tolerance))


def _moved_poles(b: list[float], a: list[float], tolerance: float) -> list[float]:
    n = len(a) - 1
    if n == 0:
        return [1.0]
    rest, integrators = np.asarray(a, dtype=float), 0
    while len(rest) > 1 and abs(rest.sum()) <= 1e-12 * np.abs(rest).sum():
        rest = np.polydiv(rest, [1.0, -1.0])[0]
        integrators += 1
    zeros = np.roots(b) if len(b) > 1 else np.array([])
    spare = sorted((z.real for z in zeros if abs(z.imag) <= 1e-9 * abs(z) and 0.0 < z.real < 1.0), reverse=True)
    roots = [1.0] * integrators + list(np.roots(rest) if len(rest) > 1 else [])
    moved = [(spare.pop(0) if spare else 0.0) if abs(r) >= 1.0 - tolerance else r for r in roots]
    return [float(x) for x in np.real(np.poly(moved))]


class DiscreteController:
    """Difference equation of a discrete transfer function, transposed direct form II.

    With ``b``, ``a`` in powers of z^-1 (``a[0] = 1``) and order n, each sample computes
    (:func:`turret_stab.kernels.tdf2_update`, the one implementation both backends run)::

        y    = b[0] e + z[0]
        y_a  = min(max(y, low), high)                       (the output actually applied)
        z[i] = z[i+1] + b[i+1] e - a[i+1] y_a + w[i+1] (y_a - y)      (i = 0 .. n-1, z[n] = 0)

    ``update(e)`` (no limits) and ``update_limited(e, low, high)`` are called once per control sample
    with the error e = 0 - feedback in rad/s and return the feedback torque in N m, held until the next
    sample. While the output is inside the limits ``y_a = y`` and this is ``a y = b e`` exactly. While it
    is clamped it is ``w y = b e + (w - a) y_a`` (the polynomial anti-windup of Astrom and Wittenmark,
    *Computer-Controlled Systems*, sec. 9.4): the controller's poles are those of ``w``, which is ``a`` with
    each pole on or outside the unit circle (an integrator) moved to one of the controller's real zeros in
    (0, 1), the one nearest 1 first (a PI's zero: back-calculation with the tracking time Ti), or to 0
    where none is left (``w = 1`` for an integrator without a zero: the applied torque fed back). The
    integrator then follows the torque the motor really gives instead of winding up, and a high-order
    C(s) cannot lock into a chatter between the limits (``w = 1`` on the shipped two-axis C(s) did: an
    alternating output at the limits reproduces itself through ``a(-1) = 31``).

    ``coefficients`` (``b``, ``a`` then ``w``) and ``z`` are the kernel's parameter and state lists.
    """

    def __init__(self, b: np.ndarray, a: np.ndarray) -> None:
        self.b = [float(x) for x in b]
        self.a = [float(x) for x in a]
        self.order = n = len(self.a) - 1
        self.w = anti_windup_polynomial(self.b, self.a)
        self.coefficients = self.b + self.a + self.w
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
