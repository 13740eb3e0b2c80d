"""Coulomb-friction observers: Theorem 1 (reduced order) and Theorem 2 (state and friction).

An observer is updated once per control sample k with

* ``u_prev``: the total torque u[k-1] in N m applied over the sample interval that just ended,
* ``v_meas``: the measured absolute turret rate v_m[k] in rad/s (Eq. 24),
* ``sign``: s(v_r[k]) of the measured relative rate (+1, -1 or 0),

and then exposes ``f_hat`` (Coulomb estimate, N m) and ``v_hat`` (rate estimate, rad/s; NaN for
observers that have none). Both paper observers are discretized by forward Euler at the control
period T, using the quantities of sample k-1 (an explicit, causal update).

To add an observer: a frozen dataclass spec with ``name``, ``param`` fields, a ``provides_rate``
class attribute and ``build(period) -> Observer``, decorated with ``@register("kind")``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np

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
    """Theorem 1, Eq. (6): ``f_hat' = -k f_hat + k s(v_r) (u - dv/dt)``; error decays as exp(-k t).

    dv/dt is the backward difference of the measured rate, so noise on v_m is amplified by k / T.
    """

    provides_rate: ClassVar[bool] = False
    name: str = param(doc="unique observer name")
    gain: float = param(unit="1/s", doc="observer gain k", gt=0.0)
    initial: float = param(0.0, unit="N m", doc="initial friction estimate")

    def build(self, period: float) -> ReducedOrderObserver:
        return ReducedOrderObserver(self.name, self.gain, self.initial, period)


class ReducedOrderObserver:
    """Forward-Euler Eq. (6) with dv/dt = (v_m[k] - v_m[k-1]) / T and s(v_r[k-1])."""

    __slots__ = ("_sign_prev", "_started", "_v_prev", "f_hat", "gain", "name", "period", "v_hat")

    def __init__(self, name: str, gain: float, initial: float, period: float) -> None:
        self.name = name
        self.gain = gain
        self.period = period
        self.f_hat = initial
        self.v_hat = math.nan
        self._v_prev = 0.0
        self._sign_prev = 0.0
        self._started = False

    def update(self, u_prev: float, v_meas: float, sign: float) -> None:
        if self._started:
            accel = (v_meas - self._v_prev) / self.period
            k = self.gain
            self.f_hat += self.period * (-k * self.f_hat + k * self._sign_prev * (u_prev - accel))
        self._started = True
        self._v_prev = v_meas
        self._sign_prev = sign


@register("state")
@dataclass(frozen=True, slots=True, kw_only=True)
class StateSpec:
    """Theorem 2, Eqs. (10)-(11): state and friction observer.

    ``v_hat' = u - f_hat s(v_r) + k1 (v - v_hat)``, ``f_hat' = -k2 s(v_r) (v - v_hat)``.
    Error dynamics ``s^2 + k1 s + k2`` (Eq. 17) while the sign holds; ``v_hat`` is a filtered rate
    that can replace v_m as the controller's feedback (Fig. 5a).
    """

    provides_rate: ClassVar[bool] = True
    name: str = param(doc="unique observer name")
    k1: float = param(unit="1/s", doc="rate-error gain k1", gt=0.0)
    k2: float = param(unit="1/s^2", doc="friction gain k2", gt=0.0)
    initial: float = param(0.0, unit="N m", doc="initial friction estimate")

    def build(self, period: float) -> StateObserver:
        return StateObserver(self.name, self.k1, self.k2, self.initial, period)

    def rate_estimator(self, period: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(A, B_u, B_v, C) of the v_hat update with s(v_r) = 0, for the stability pre-check.

        ``v_hat[k+1] = (1 - T k1) v_hat[k] + T u[k] + T k1 v[k]``; output ``v_hat``.
        """
        t = period
        return np.array([[1 - t * self.k1]]), np.array([[t]]), np.array([[t * self.k1]]), np.array([1.0])


class StateObserver:
    """Forward-Euler Eqs. (10)-(11) with u[k-1], v_m[k-1], s(v_r[k-1])."""

    __slots__ = ("_sign_prev", "_started", "_v_prev", "f_hat", "k1", "k2", "name", "period", "v_hat")

    def __init__(self, name: str, k1: float, k2: float, initial: float, period: float) -> None:
        self.name = name
        self.k1 = k1
        self.k2 = k2
        self.period = period
        self.f_hat = initial
        self.v_hat = 0.0
        self._v_prev = 0.0
        self._sign_prev = 0.0

    def update(self, u_prev: float, v_meas: float, sign: float) -> None:
        s = self._sign_prev
        rate_error = self._v_prev - self.v_hat
        v_hat_dot = u_prev - self.f_hat * s + self.k1 * rate_error
        f_hat_dot = -self.k2 * s * rate_error
        self.v_hat += self.period * v_hat_dot
        self.f_hat += self.period * f_hat_dot
        self._v_prev = v_meas
        self._sign_prev = sign
