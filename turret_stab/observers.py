"""Coulomb-friction observers: Theorem 1 (reduced order) and Theorem 2 (state and friction).

An observer is updated once per control sample k with

* ``u_prev``: the total torque u[k-1] in N m applied over the sample interval that just ended,
* ``v_meas``: the measured absolute turret rate v_m[k] in rad/s (Eq. 24),
* ``sign``: s(v_r[k]) of the measured relative rate (+1, -1 or 0),

and then exposes ``f_hat`` and ``v_hat`` (rate estimate, rad/s; NaN for observers that have none).
``f_hat`` is the Coulomb level in N m for specs with ``estimates = "coulomb"`` (compensated as
``f_hat s(v_r)``, Eq. 19) and the signed friction/disturbance torque in N m for specs with
``estimates = "disturbance"`` (compensated as ``f_hat``). Both paper observers are discretized by
forward Euler at the control period T, using the quantities of sample k-1 (an explicit, causal
update).

The paper's plant has unit inertia. Every observer here takes the axis's inertia J
(``build(period, inertia)``) and observes ``J dv/dt = u - Fr``, scaled so that its error dynamics
are the paper's for any J (for J = 1 the equations are the paper's, to the bit).

To add an observer: a frozen dataclass spec with ``name``, ``param`` fields, a ``provides_rate``
class attribute and ``build(period, inertia=1.0) -> Observer``, decorated with ``@register("kind")``.
"""

from __future__ import annotations

import functools
import inspect
import math
from dataclasses import dataclass
from functools import partial
from typing import ClassVar, Protocol

import numpy as np

from .controller import DiscreteController, tustin
from .kernels import OBSERVER_UPDATES
from .params import Registry, param

OBSERVERS = Registry("observer")
register = OBSERVERS.register
"""Class decorator: make an observer spec selectable as ``[[observer]] kind = <kind>``."""


class Observer(Protocol):
    """Runtime interface of a friction observer (see module docstring)."""

    name: str
    f_hat: float
    v_hat: float

    def update(self, u_prev: float, v_meas: float, sign: float) -> None: ...


@register("reduced_order")
@dataclass(frozen=True, slots=True, kw_only=True)
class ReducedOrderSpec:
    """Theorem 1, Eq. (6): ``f_hat' = -k f_hat + k s(v_r) (u - J dv/dt)``; error decays as exp(-k t).

    dv/dt is the backward difference of the measured rate, so noise on v_m is amplified by k / T.
    """

    provides_rate: ClassVar[bool] = False
    estimates: ClassVar[str] = "coulomb"
    name: str = param(doc="unique observer name")
    gain: float = param(unit="1/s", doc="observer gain k", gt=0.0)
    initial: float = param(0.0, unit="N m", doc="initial friction estimate")

    def build(self, period: float, inertia: float = 1.0) -> ReducedOrderObserver:
        return ReducedOrderObserver(self.name, self.gain, self.initial, period, inertia)


class KernelObserver:
    """A built-in observer at run time: its update from :mod:`turret_stab.kernels` on a parameter list
    ``p`` and a state list ``x`` (``x[0]`` is ``f_hat``, ``x[1]`` is ``v_hat``), which the compiled
    backend copies into its arrays. ``kernel`` indexes :data:`turret_stab.kernels.OBSERVER_UPDATES`."""

    __slots__ = ("inertia", "name", "p", "period", "update", "x")
    kernel: ClassVar[int]

    def __init__(self, name: str, p: list[float], x: list[float], period: float, inertia: float) -> None:
        self.name, self.p, self.x, self.period, self.inertia = name, p, x, period, inertia
        self.update = partial(OBSERVER_UPDATES[self.kernel], p, x)
        """``update(u_prev, v_meas, sign)``: one control sample (see the module docstring)."""

    @property
    def f_hat(self) -> float:
        return self.x[0]

    @property
    def v_hat(self) -> float:
        return self.x[1]


class ReducedOrderObserver(KernelObserver):
    """Forward-Euler Eq. (6) with dv/dt = (v_m[k] - v_m[k-1]) / T and s(v_r[k-1])."""

    __slots__ = ()
    kernel = 0

    def __init__(self, name: str, gain: float, initial: float, period: float, inertia: float) -> None:
        super().__init__(name, [gain, period, inertia], [initial, math.nan, 0.0, 0.0, 0.0], period, inertia)


@register("state")
@dataclass(frozen=True, slots=True, kw_only=True)
class StateSpec:
    """Theorem 2, Eqs. (10)-(11): state and friction observer.

    ``v_hat' = (u - f_hat s(v_r)) / J + k1 (v - v_hat)``, ``f_hat' = -k2 J s(v_r) (v - v_hat)``.
    Error dynamics ``s^2 + k1 s + k2`` (Eq. 17) while the sign holds, for any J; ``v_hat`` is a
    filtered rate that can replace v_m as the controller's feedback (Fig. 5a).
    """

    provides_rate: ClassVar[bool] = True
    estimates: ClassVar[str] = "coulomb"
    name: str = param(doc="unique observer name")
    k1: float = param(unit="1/s", doc="rate-error gain k1", gt=0.0)
    k2: float = param(unit="1/s^2", doc="friction gain k2", gt=0.0)
    initial: float = param(0.0, unit="N m", doc="initial friction estimate")

    def build(self, period: float, inertia: float = 1.0) -> StateObserver:
        return StateObserver(self.name, self.k1, self.k2, self.initial, period, inertia)

    def rate_estimator(
        self, period: float, inertia: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B_u, B_v, C) of the v_hat update with s(v_r) = 0, for the stability pre-check.

        ``v_hat[k+1] = (1 - T k1) v_hat[k] + T u[k] / J + T k1 v[k]``; output ``v_hat``.
        """
        t = period
        return np.array([[1 - t * self.k1]]), np.array([[t / inertia]]), np.array([[t * self.k1]]), np.array([1.0])


class StateObserver(KernelObserver):
    """Forward-Euler Eqs. (10)-(11) with u[k-1], v_m[k-1], s(v_r[k-1])."""

    __slots__ = ()
    kernel = 1

    def __init__(self, name: str, k1: float, k2: float, initial: float, period: float, inertia: float) -> None:
        super().__init__(name, [k1, k2, period, inertia], [initial, 0.0, 0.0, 0.0], period, inertia)


@register("friedland_park")
@dataclass(frozen=True, slots=True, kw_only=True)
class FriedlandParkSpec:
    """Friedland & Park (1992), the fixed-base original of Theorem 1, applied as if the base were still.

    ``f_hat = z - k |v|^mu``, ``z' = k mu |v|^(mu-1) (u - f_hat s(v)) s(v) / J``: it uses the sign and
    magnitude of the absolute rate v (v_m) where the moving base needs the relative rate v_r.
    Forward Euler from sample k-1. For a fixed base (v_r = v) and mu = 1 it is Eq. (6).
    """

    provides_rate: ClassVar[bool] = False
    estimates: ClassVar[str] = "coulomb"
    name: str = param(doc="unique observer name")
    gain: float = param(unit="1/s", doc="observer gain k", gt=0.0)
    mu: float = param(1.0, doc="exponent mu of |v| (Friedland & Park use mu >= 1)", gt=0.0)
    initial: float = param(0.0, unit="N m", doc="initial friction estimate")

    def build(self, period: float, inertia: float = 1.0) -> FriedlandParkObserver:
        return FriedlandParkObserver(self.name, self.gain, self.mu, self.initial, period, inertia)


class FriedlandParkObserver(KernelObserver):
    """Forward-Euler Friedland-Park observer on the measured absolute rate."""

    __slots__ = ()
    kernel = 2

    def __init__(self, name: str, gain: float, mu: float, initial: float, period: float, inertia: float) -> None:
        super().__init__(name, [gain, mu, period, inertia], [initial, math.nan, 0.0, 0.0, 0.0], period, inertia)


def _binomial_lowpass(bandwidth: float, order: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Q(s) = (w / (s + w))^n as (num, den) in descending powers of s."""
    den = np.poly1d([1.0])
    for _ in range(order):
        den = den * np.poly1d([1.0, bandwidth])
    return (bandwidth**order,), tuple(float(c) for c in den.coeffs)


@register("dob")
@dataclass(frozen=True, slots=True, kw_only=True)
class DisturbanceObserverSpec:
    """Disturbance observer (Ohnishi): total disturbance torque from the inverse nominal plant.

    With the nominal plant 1 / (J s), J the axis's inertia, and the low-pass ``Q(s) = (w / (s + w))^n``,
    ``d_hat = Q(s) [u - J s v_m]``. Discretely, the plant from the held torque u[k-1] to v[k] is
    ``v[k] = v[k-1] + T (u[k-1] - d[k-1]) / J`` (exact for MuJoCo's semi-implicit Euler and a
    zero-order hold), so its inverse pairs u[k-1] with the backward difference ending at sample k::

        d_hat[k] = Q(z) [ u[k-1] - J (v_m[k] - v_m[k-1]) / T ]

    one signal through one Tustin-discretized Q: the known input cancels exactly. ``f_hat`` holds
    d_hat (signed, N m), compensated directly: ``u = u_f + d_hat``. For a constant disturbance d the
    estimate follows the step response of Q: ``d (1 - exp(-w t))`` for n = 1.
    """

    provides_rate: ClassVar[bool] = False
    estimates: ClassVar[str] = "disturbance"
    name: str = param(doc="unique observer name")
    bandwidth: float = param(unit="rad/s", doc="Q filter bandwidth w", gt=0.0)
    order: int = param(1, doc="Q filter order n", ge=1)

    def build(self, period: float, inertia: float = 1.0) -> DisturbanceObserver:
        return DisturbanceObserver(self.name, self.bandwidth, self.order, period, inertia)

    def compensation_model(self, period: float, inertia: float = 1.0) -> tuple[np.ndarray, ...]:
        """(A, B_u, B_v, C, D_u, D_v) of the compensated ``d_hat``, for the stability pre-check: with the state
        ``x = [z_0..z_{n-1}, v_m[k-1]]`` (Q's and the last reading), ``x[k+1] = A x + B_u u[k-1] + B_v v_m[k]``
        and ``d_hat[k] = C x + D_u u[k-1] + D_v v_m[k]`` (the update above, exactly; linear in all)."""
        b, a = tustin(*_binomial_lowpass(self.bandwidth, self.order), period)
        n, gain = len(a) - 1, inertia / period

        def update(x: np.ndarray, u: float, v: float) -> tuple[np.ndarray, float]:
            residual = u - gain * (v - x[n])
            d_hat = b[0] * residual + (x[0] if n else 0.0)
            nxt = np.zeros(n + 1)
            for i in range(n):
                nxt[i] = (x[i + 1] if i + 1 < n else 0.0) + b[i + 1] * residual - a[i + 1] * d_hat
            nxt[n] = v
            return nxt, d_hat

        columns = [update(e, 0.0, 0.0) for e in np.eye(n + 1)] + [update(np.zeros(n + 1), 1.0, 0.0),
                                                                  update(np.zeros(n + 1), 0.0, 1.0)]  # fmt: skip
        big_a = np.column_stack([c[0] for c in columns[: n + 1]])
        c_row = np.array([c[1] for c in columns[: n + 1]])
        (b_u, d_u), (b_v, d_v) = columns[n + 1], columns[n + 2]
        return big_a, b_u[:, None], b_v[:, None], c_row, np.array([d_u]), np.array([d_v])


class DisturbanceObserver(KernelObserver):
    """Tustin Q on u[k-1] - J (v_m[k] - v_m[k-1]) / T; 0 at the first sample."""

    __slots__ = ()
    kernel = 3

    def __init__(self, name: str, bandwidth: float, order: int, period: float, inertia: float) -> None:
        b, a = tustin(*_binomial_lowpass(bandwidth, order), period)
        q = DiscreteController(b, a)
        n = q.order
        super().__init__(name, [period, inertia, float(n), *q.coefficients], [0.0, math.nan, 0.0, 0.0] + [0.0] * n,
                         period, inertia)  # fmt: skip


@register("eso")
@dataclass(frozen=True, slots=True, kw_only=True)
class ExtendedStateObserverSpec:
    """Linear extended state observer (Gao 2003, bandwidth parameterization), the core of ADRC.

    Plant ``v' = b0 u + x2`` with the total disturbance as extended state x2 (b0 = 1/J)::

        z1' = z2 + b0 u + beta1 (v_m - z1),   z2' = beta2 (v_m - z1),   beta1 = 2 w, beta2 = w^2

    Error dynamics (s + w)^2 for a constant disturbance. ``f_hat`` holds d_hat = -J z2 (friction
    torque estimate, N m), compensated directly: ``u = u_f + d_hat``; ``v_hat`` = z1 can be fed back.
    Forward Euler from sample k-1.
    """

    provides_rate: ClassVar[bool] = True
    estimates: ClassVar[str] = "disturbance"
    name: str = param(doc="unique observer name")
    bandwidth: float = param(unit="rad/s", doc="observer bandwidth w", gt=0.0)

    def build(self, period: float, inertia: float = 1.0) -> ExtendedStateObserver:
        return ExtendedStateObserver(self.name, self.bandwidth, period, inertia)

    def rate_estimator(
        self, period: float, inertia: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B_u, B_v, C) of the (z1, z2) update, for the stability pre-check."""
        t, b1, b2 = period, 2.0 * self.bandwidth, self.bandwidth**2
        a = np.array([[1.0 - t * b1, t], [-t * b2, 1.0]])
        return a, np.array([[t / inertia], [0.0]]), np.array([[t * b1], [t * b2]]), np.array([1.0, 0.0])


class ExtendedStateObserver(KernelObserver):
    """Forward-Euler linear ESO with u[k-1], v_m[k-1]."""

    __slots__ = ()
    kernel = 4

    def __init__(self, name: str, bandwidth: float, period: float, inertia: float) -> None:
        super().__init__(name, [2.0 * bandwidth, bandwidth * bandwidth, period, inertia], [0.0, 0.0, 0.0, 0.0],
                         period, inertia)  # fmt: skip


def with_period(method, period: float, inertia: float):
    """``method(period, inertia)`` (an observer spec's ``build`` or ``rate_estimator``; period in s, inertia in
    kg m^2), or ``method(period)`` for a user component whose method takes only the period: it then sees the
    paper's unit inertia. Its parameters are read once per function (``inspect.signature`` cost 80 us a call)."""
    function = getattr(method, "__func__", method)
    bound = hasattr(method, "__self__") and function is not method
    try:
        count = _parameter_count(function, bound)
    except TypeError:  # (an unhashable callable)
        count = _parameter_count.__wrapped__(function, bound)
    return method(period, inertia) if count >= 2 else method(period)


@functools.cache
def _parameter_count(function, bound: bool) -> int:
    """How many parameters ``inspect.signature`` gives ``function`` bound to an object if ``bound``: the first one
    taken by the object unless it is ``*args`` (which goes on taking the rest: a plain decorator's wrapper)."""
    parameters = list(inspect.signature(function).parameters.values())
    if bound and parameters and parameters[0].kind != inspect.Parameter.VAR_POSITIONAL:
        parameters = parameters[1:]
    return len(parameters)
