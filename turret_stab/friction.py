"""Bearing friction models applied at the turret hinge in MuJoCo's passive-force callback.

A friction model maps the relative rate across the bearing, ``v_r = v - v_d`` in rad/s, to
the friction torque ``Fr(v_r)`` in N m that opposes it (paper Eq. 1: ``dv/dt = u - Fr(v_r)``).

To add a model: write a frozen dataclass with :func:`turret_stab.params.param` fields and a
``torque(relative_rate)`` method, and decorate it with ``@register("my_kind")``; scenarios
then select it with ``[friction] kind = "my_kind"``. The loop never changes.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import exp
from typing import Protocol

from .params import Registry, param


class FrictionModel(Protocol):
    """Interface of a friction model (memoryless in the relative rate)."""

    def torque(self, relative_rate: float) -> float:
        """Friction torque Fr(v_r) in N m for relative rate ``relative_rate`` in rad/s."""
        ...

    @property
    def coulomb_level(self) -> float:
        """The Coulomb level f_r in N m that the paper's observers estimate."""
        ...


FRICTION_MODELS = Registry("friction")
register = FRICTION_MODELS.register
"""Class decorator: make a friction model selectable as ``[friction] kind = <kind>``."""


def sign(x: float) -> float:
    """Signum s(x) of the paper: +1, -1, or 0 at exactly 0."""
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@register("paper")
@dataclass(frozen=True, slots=True, kw_only=True)
class PaperFriction:
    """Paper Eq. (2)/(22): ``Fr = (coulomb + viscous |v_r| + stribeck exp(-stribeck_decay |v_r|)) s(v_r)``.

    Defaults are Eq. (22): ``(0.05 + 0.01 |v_r| + 0.01 exp(-138 |v_r|)) s(v_r)``. The terms beyond
    ``coulomb`` are the "ignored part" Delta f_r of Eq. (3) that bounds estimate accuracy (Eq. 18).
    """

    coulomb: float = param(0.05, unit="N m", doc="Coulomb level f_r", ge=0.0)
    viscous: float = param(0.01, unit="N m s/rad", doc="viscous coefficient c_0", ge=0.0)
    stribeck: float = param(0.01, unit="N m", doc="Stribeck (static excess) level c_1", ge=0.0)
    stribeck_decay: float = param(
        138.0, unit="s/rad", doc="decay of exp(-stribeck_decay |v_r|); the paper's c_2 = -138", ge=0.0
    )

    @property
    def coulomb_level(self) -> float:
        return self.coulomb

    def torque(self, relative_rate: float) -> float:
        if relative_rate > 0.0:
            return (
                self.coulomb + self.viscous * relative_rate + self.stribeck * exp(-self.stribeck_decay * relative_rate)
            )
        if relative_rate < 0.0:
            return -(
                self.coulomb - self.viscous * relative_rate + self.stribeck * exp(self.stribeck_decay * relative_rate)
            )
        return 0.0
