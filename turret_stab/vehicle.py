"""The two-axis vehicle: suspension, gun unbalance and its equilibrator (the model side of a scenario).

* ``[vehicle]`` (:class:`VehicleSpec`): road-wheel stations at ``station_x`` (m, forward of the
  pitch/roll axes), the same on both sides at ``+-track_half_width``, each with a spring and a
  damper. Each station is one fixed tendon whose length is the station's vertical deflection,
  ``bounce - x_j pitch + y_j roll`` (small angles), with the spring and damper on the tendon and a
  ``general`` actuator through which the road acts (force ``k u_j + c du_j/dt`` for road height u_j,
  plus the static preload). Added to the MJCF with ``mujoco.MjSpec`` before compilation.
* ``[gun]`` (:class:`GunSpec`): the gun's centre of mass ``unbalance`` m ahead of the trunnion (along
  the bore), the ``equilibrator`` that cancels its static moment ``m e g cos(el)`` as real guns do,
  and the initial elevation ``elevation0``.

Defaults: 6 stations per side at 2.25, 1.35, 0.45, -0.45, -1.35, -2.25 m, track half width 1.45 m
(sum of x_j^2 over the 12 stations: 28.35 m^2). With the model's pitch inertia 222,185 kg m^2 (turret
and gun held), a spring of 309,400 N/m per station gives a pitch frequency of
sqrt(309,400 x 28.35 / 222,185) / (2 pi) = 1.00 Hz, and a damper of 29,500 N s/m a pitch damping
ratio of 29,500 x 28.35 / (2 x 222,185 x 2 pi x 1.00) = 0.30. Bounce (55,000 kg) is then at 1.31 Hz
and roll (73,855 kg m^2) at 1.64 Hz.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .params import Problems, param

GRAVITY = 9.81
"""m/s^2, the MJCF's gravity."""

DEFAULT_STATIONS = (2.25, 1.35, 0.45, -0.45, -1.35, -2.25)


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleSpec:
    """Suspension of the two-axis vehicle (see the module docstring)."""

    station_x: tuple[float, ...] = param(
        DEFAULT_STATIONS, unit="m", doc="road-wheel stations forward of the pitch/roll axes (each side)", nonempty=True,
        max_items=20,
    )  # fmt: skip
    track_half_width: float = param(1.45, unit="m", doc="lateral distance of the tracks from the roll axis", gt=0.0)
    spring: float = param(309_400.0, unit="N/m", doc="suspension stiffness per station", gt=0.0)
    damper: float = param(29_500.0, unit="N s/m", doc="suspension damping per station", ge=0.0)

    def check(self, where: str, problems: Problems) -> None:
        if len(self.station_x) < 2 or max(self.station_x) - min(self.station_x) <= 0.0:
            problems.add(
                f"{where}.station_x",
                f"needs stations at two different x at least (got {list(self.station_x)}, expected a wheelbase)",
            )

    def stations(self) -> list[tuple[str, float, float]]:
        """(name, x, y) of every station: the left side (y > 0) first, front to back."""
        out = []
        for side, y in (("l", self.track_half_width), ("r", -self.track_half_width)):
            out += [(f"station_{side}{i + 1}", x, y) for i, x in enumerate(self.station_x)]
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class GunSpec:
    """The gun's mass distribution about its trunnion and its initial elevation."""

    unbalance: float = param(0.0, unit="m", doc="centre of mass ahead of the trunnion along the bore")
    equilibrator: bool = param(True, doc="cancel the static unbalance moment m e g cos(elevation)")
    elevation0: float = param(0.0, unit="rad", doc="initial elevation (positive raises the muzzle)")

    def check(self, where: str, problems: Problems) -> None:
        if not abs(self.unbalance) <= 1.0:
            problems.add(f"{where}.unbalance", f"out of range (got {self.unbalance}, expected |e| <= 1 m)")
        if not -0.5 <= self.elevation0 <= 0.7:
            problems.add(f"{where}.elevation0", f"out of range (got {self.elevation0}, expected -0.5 to 0.7 rad)")


def model_edit(hull: Any, vehicle: VehicleSpec | None, gun: GunSpec | None) -> tuple[Callable | None, dict]:
    """(edit of the MjSpec before compilation, initial joint positions) for a scenario's vehicle.

    None when nothing changes the MJCF, so the paper's model compiles exactly as written.
    """
    suspended = getattr(hull, "kind", "") == "terrain"
    if not suspended and gun is None:
        return None, {}
    vehicle = vehicle or VehicleSpec()

    def edit(spec) -> None:
        if gun is not None and gun.unbalance:
            body = spec.body("gun")
            body.ipos = [gun.unbalance, 0.0, 0.0]
        if suspended:
            add_suspension(spec, vehicle)

    initial = {"elevation": gun.elevation0} if gun is not None else {}
    return edit, initial


def add_suspension(spec, vehicle: VehicleSpec) -> None:
    """One tendon (spring, damper) and one road actuator per station (see the module docstring)."""
    import mujoco

    for name, x, y in vehicle.stations():
        tendon = spec.add_tendon()
        tendon.name = name
        tendon.wrap_joint("hull_bounce", 1.0)
        tendon.wrap_joint("hull_pitch", -x)
        tendon.wrap_joint("hull_roll", y)
        tendon.stiffness = vehicle.spring
        tendon.damping = vehicle.damper
        actuator = spec.add_actuator()
        actuator.name = f"road_{name.removeprefix('station_')}"
        actuator.target = name
        actuator.trntype = mujoco.mjtTrn.mjTRN_TENDON
        actuator.gainprm = [1.0] + [0.0] * (len(actuator.gainprm) - 1)


def pitch_frequency(vehicle: VehicleSpec, pitch_inertia: float) -> float:
    """Hz: the linear pitch frequency of the suspension on ``pitch_inertia`` kg m^2."""
    sum_x2 = 2 * sum(x * x for x in vehicle.station_x)
    return math.sqrt(vehicle.spring * sum_x2 / pitch_inertia) / (2 * math.pi)
