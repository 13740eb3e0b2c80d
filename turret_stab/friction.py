"""Bearing friction models applied at the turret hinge in MuJoCo's passive-force callback.

A friction model maps the relative rate across the bearing, ``v_r = v - v_d`` in rad/s, to
the friction torque ``Fr(v_r)`` in N m that opposes it (paper Eq. 1: ``dv/dt = u - Fr(v_r)``).

To add a model: write a frozen dataclass with :func:`turret_stab.params.param` fields and a
``torque(relative_rate)`` method, and decorate it with ``@register("my_kind")``; scenarios
then select it with ``[friction] kind = "my_kind"``. The loop never changes.

How the loop applies a model is set by its ``application`` class attribute:

* ``"memoryless"`` (default): ``torque(v_r)`` in the passive callback, every call.
* ``"stateful"``: ``build(timestep)`` returns ``torque(v_r, time)``; the model advances its own
  state when ``time`` moves on (so extra ``mj_forward`` calls do not advance it).
* ``"mujoco"``: ``configure(model, dof)`` sets MuJoCo's own joint friction before the run and the
  callback applies nothing; the trace's friction is read back from MuJoCo's constraint and damper
  forces.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from math import exp, sqrt
from typing import ClassVar, Protocol

from .kernels import lugre_friction, paper_friction
from .kernels import sign as sign  # s(x), re-exported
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
        return paper_friction(self.coulomb, self.viscous, self.stribeck, self.stribeck_decay, relative_rate)


@register("lugre")
@dataclass(frozen=True, slots=True, kw_only=True)
class LuGreFriction:
    """LuGre model (Canudas de Wit, Olsson, Astrom, Lischinsky 1995): friction with memory.

    Bristle deflection z (rad), with g(v) = coulomb + stribeck exp(-|v| / stribeck_velocity)::

        dz/dt = v - sigma0 |v| z / g(v)
        Fr    = sigma0 z + sigma1 dz/dt + sigma2 v

    In steady sliding Fr = g(v) sign(v) + sigma2 v: with the defaults exactly Eq. (22)
    (Fc = 0.05, Fs - Fc = 0.01, 1 / stribeck_velocity = 138 s/rad, viscous 0.01). At rest it is a
    spring of stiffness sigma0 (pre-sliding displacement), with damping sigma1.

    Integration: when the callback's time moves on by h, z is advanced over that step with the
    current v (the velocity MuJoCo's semi-implicit Euler used to advance qpos over the same step),
    by the exact solution of the linear z equation, ``z <- z_ss + (z - z_ss) exp(-a h)`` with
    ``a = sigma0 |v| / g(v)``; z starts in steady sliding at the initial relative rate, so the first
    step carries no sigma1 spike. The force enters the plant explicitly. In pre-sliding (z, v small)
    the step is then the map ``v' = v - h (k z + c v)``, ``z' = z + h v'`` with ``k = sigma0 / J``,
    ``c = (sigma1 + sigma2) / J`` (J the turret inertia), whose determinant is ``1 - h c`` and
    trace ``2 - h c - h^2 k``; by the Jury conditions it is stable for::

        h < 4 / (sqrt(c^2 + 4 k) + c)        (3.91e-3 s with the defaults and J = 1 kg m^2)

    (:meth:`max_timestep`; scenario validation refuses a longer timestep). With sigma1 = sigma2 = 0
    the pre-sliding bristle is undamped, and rings, in continuous time as well.
    """

    application: ClassVar[str] = "stateful"
    sigma0: float = param(1e5, unit="N m/rad", doc="bristle stiffness", gt=0.0)
    sigma1: float = param(316.0, unit="N m s/rad", doc="bristle damping", ge=0.0)
    sigma2: float = param(0.01, unit="N m s/rad", doc="viscous coefficient", ge=0.0)
    coulomb: float = param(0.05, unit="N m", doc="Coulomb level Fc", gt=0.0)
    stribeck: float = param(0.01, unit="N m", doc="static excess Fs - Fc", ge=0.0)
    stribeck_velocity: float = param(1.0 / 138.0, unit="rad/s", doc="Stribeck velocity vs", gt=0.0)

    @property
    def coulomb_level(self) -> float:
        return self.coulomb

    def steady_state(self, relative_rate: float) -> float:
        """Steady-sliding friction g(v) sign(v) + sigma2 v in N m (the Stribeck curve)."""
        g = self.coulomb + self.stribeck * exp(-abs(relative_rate) / self.stribeck_velocity)
        return g * sign(relative_rate) + self.sigma2 * relative_rate

    def max_timestep(self, inertia: float) -> float:
        """Longest stable MuJoCo timestep in s for a joint of ``inertia`` kg m^2 (see the class docstring)."""
        k = self.sigma0 / inertia
        c = (self.sigma1 + self.sigma2) / inertia
        return 4.0 / (sqrt(c * c + 4.0 * k) + c)

    def kernel_params(self) -> list[float]:
        """``p`` of :func:`turret_stab.kernels.lugre_friction`."""
        return [self.sigma0, self.sigma1, self.sigma2, self.coulomb, self.stribeck, self.stribeck_velocity]

    def build(self, timestep: float):
        """A ``torque(v_r, time)`` function holding the bristle state ``[z, started, last_time]``."""
        return partial(lugre_friction, self.kernel_params(), [0.0, 0.0, 0.0])


@register("mujoco_frictionloss")
@dataclass(frozen=True, slots=True, kw_only=True)
class MujocoFrictionloss:
    """MuJoCo's own dry friction: ``frictionloss`` (a constraint, so it truly sticks) and ``damping``.

    Set on the turret hinge DOF before the run; the passive callback applies nothing. Coulomb
    level ``frictionloss`` N m (no Stribeck term), viscous ``damping`` N m s/rad (integrated
    implicitly by ``implicitfast``). The friction torque in the trace is
    ``-(qfrc_constraint + qfrc_damper)`` of the hinge, the constraint part from the previous step
    (MuJoCo solves it after the control callback).

    MuJoCo's friction constraint is soft: while stuck it lets the bearing creep at
    ``v_creep = (1 - d) / d * a0 * d_max * tc / 2`` rad/s, where ``a0`` is the relative
    acceleration the net torque would cause without friction, ``tc = timeconst_steps * h`` the
    constraint time constant (``solreffriction = [tc, 1]``) and ``d = 0.9``, ``d_max = 0.95`` the
    default impedance (``solimpfriction``). With the default 2 steps at h = 1e-4 s and 0.049 N m
    against 0.05 N m on the unit-inertia turret this is 5.2e-7 rad/s (MuJoCo's own default
    ``tc = 0.02`` s would creep 100 times faster).
    """

    application: ClassVar[str] = "mujoco"
    frictionloss: float = param(0.05, unit="N m", doc="dry friction level (MuJoCo frictionloss)", ge=0.0)
    damping: float = param(0.01, unit="N m s/rad", doc="viscous damping (MuJoCo damping)", ge=0.0)
    timeconst_steps: float = param(
        2.0,
        unit="timesteps",
        doc="time constant of the soft friction constraint in timesteps (MuJoCo clamps it to >= 2)",
        ge=2.0,
    )

    @property
    def coulomb_level(self) -> float:
        return self.frictionloss

    def configure(self, model, dof: int) -> None:
        """Write the friction into the compiled MuJoCo model (level, damping and constraint stiffness)."""
        model.dof_frictionloss[dof] = self.frictionloss
        model.dof_damping[dof] = self.damping
        model.dof_solref[dof] = (self.timeconst_steps * model.opt.timestep, 1.0)
