"""The two-axis vehicle: suspension, gun unbalance and its equilibrator (the model side of a scenario).

* ``[vehicle]`` (:class:`VehicleSpec`): road-wheel stations at ``station_x`` (m, forward of the
  pitch/roll axes), the same on both sides at ``+-track_half_width``, each with a spring and a
  damper. Each station is one fixed tendon whose length is the station's vertical deflection,
  ``bounce - x_j pitch + y_j roll`` (small angles), with the spring and damper on the tendon and a
  ``general`` actuator through which the road acts (force ``k u_j + c du_j/dt`` for road height u_j,
  plus the static preload). Added to the MJCF with ``mujoco.MjSpec`` before compilation.
  ``contact_length`` L (m, default 0: a point contact): each station sees the road averaged over L
  centred on it, as road wheels and track bridge short bumps (gain ``sinc(n L)`` at n cycles/m; see
  :class:`RoadInput`). ``lift_off`` (default true): a wheel cannot pull, so a station's net force
  ``k (u_j + L0_j - L_j) + c (du_j - dL_j)`` (L_j its deflection) is never negative; where it would
  be, the road actuator cancels the tendon's spring and damper and the wheel is off the road.
* ``[gun]`` (:class:`GunSpec`): the gun's centre of mass ``unbalance`` m ahead of the trunnion (along
  the bore), the ``equilibrator`` that cancels its static moment ``m e g cos(el)`` as real guns do,
  and the initial elevation ``elevation0``.

Defaults: 6 stations per side at 2.25, 1.35, 0.45, -0.45, -1.35, -2.25 m, track half width 1.45 m
(sum of x_j^2 over the 12 stations: 28.35 m^2). With the model's pitch inertia 222,470 kg m^2 (turret
and gun held), a spring of 309,400 N/m per station gives a pitch frequency of
sqrt(309,400 x 28.35 / 222,470) / (2 pi) = 1.00 Hz, and a damper of 29,500 N s/m a pitch damping
ratio of 29,500 x 28.35 / (2 x 222,470 x 2 pi x 1.00) = 0.30. Bounce (55,000 kg) is then at 1.31 Hz
and roll (about 74,000 kg m^2) at 1.63 Hz.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .params import Problems, param

GRAVITY = 9.81
"""m/s^2, the MJCF's gravity."""

DEFAULT_STATIONS = (2.25, 1.35, 0.45, -0.45, -1.35, -2.25)

CONTACT_MIN, CONTACT_MAX = 0.05, 2.0
"""m: the range of a non-zero ``contact_length``. Below the road grid's 0.05 m spacing an average is a point
contact (and its difference of the road's running integral would lose digits); a road wheel on its track
bridges bumps up to about the road-wheel pitch (0.9 m by default, 0.7-1 m on tracked vehicles), and beyond
twice that a station would average road its neighbours ride on."""

RECORDED = (
    ("hull_bounce_velocity", "qvel", lambda tm: tm.vehicle_dofs[0]),
    ("hull_pitch_rate", "qvel", lambda tm: tm.vehicle_dofs[1]),
    ("hull_roll_rate", "qvel", lambda tm: tm.vehicle_dofs[2]),
    ("hull_bounce_acceleration", "qacc", lambda tm: tm.vehicle_dofs[0]),  # of the step before the sample
    ("bore_x", "xmat", lambda tm: 9 * tm.extra["gun_body"]),  # the gun body's xmat row: its x axis
    ("bore_y", "xmat", lambda tm: 9 * tm.extra["gun_body"] + 3),
    ("bore_z", "xmat", lambda tm: 9 * tm.extra["gun_body"] + 6),
    # one step old: MuJoCo's accelerometer is computed after the callback
    ("trunnion_accel_z", "sensordata", lambda tm: tm.extra["trunnion_accel"] + 2),
    ("hull_bounce", "qpos", lambda tm: tm.vehicle_qpos[0]),
    ("hull_pitch", "qpos", lambda tm: tm.vehicle_qpos[1]),
    ("hull_roll", "qpos", lambda tm: tm.vehicle_qpos[2]),
    ("azimuth_joint", "qpos", lambda tm: tm.axis("azimuth").qpos),
    ("elevation_joint", "qpos", lambda tm: tm.axis("elevation").qpos),
    ("hull_yaw_rate", "qvel", lambda tm: tm.hull_dof),
)
"""The vehicle columns copied from MjData per sample, the one description both backends read: (column, MjData
array, its index in the compiled model ``tm``). :meth:`VehicleLoop.record` copies them (Python backend);
:class:`turret_stab.plan.RunPlan` makes them its RECORDED records (compiled). ``hull_yaw_rate``: the steering,
the rate of the ``hull_yaw`` joint, i.e. the hull's world yaw rate about the vertical."""
RECORDED_COLUMNS = tuple(name for name, _, _ in RECORDED)
"""The names of :data:`RECORDED`, in its order."""
LIFTED_COLUMN = "stations_lifted"
"""The vehicle column :meth:`VehicleLoop.record` writes from the drive: how many stations' spring-damper
would pull the hull toward the road at the sample's step (off the road with ``lift_off``; 0 off terrain)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleSpec:
    """Suspension of the two-axis vehicle: per road-wheel station a spring and a damper between the hull and the
    road, the same stations on both tracks (the module docstring has the model)."""

    station_x: tuple[float, ...] = param(
        DEFAULT_STATIONS, unit="m", doc="road-wheel stations forward of the pitch/roll axes (each side)", nonempty=True,
        max_items=20,
    )  # fmt: skip
    track_half_width: float = param(1.45, unit="m", doc="lateral distance of the tracks from the roll axis", gt=0.0)
    spring: float = param(309_400.0, unit="N/m", doc="suspension stiffness per station", gt=0.0)
    damper: float = param(29_500.0, unit="N s/m", doc="suspension damping per station", ge=0.0)
    contact_length: float = param(
        0.0, unit="m", doc="length of road each station averages, centred on it (0: a point contact)", ge=0.0
    )
    lift_off: bool = param(True, doc="a wheel leaves the road rather than pull the hull down (false: glued)")

    def check(self, where: str, problems: Problems) -> None:
        if self.contact_length and not CONTACT_MIN <= self.contact_length <= CONTACT_MAX:
            problems.add(
                f"{where}.contact_length",
                f"out of range (got {self.contact_length}, expected 0 or {CONTACT_MIN} to {CONTACT_MAX} m)",
            )
        if any(not abs(x) <= 10.0 for x in self.station_x):
            problems.add(f"{where}.station_x", f"out of range (got {list(self.station_x)}, expected |x| <= 10 m)")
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


def model_edit(
    hull: Any, vehicle: VehicleSpec | None, gun: GunSpec | None, drives: dict[str, Any] | None = None
) -> tuple[Callable | None, dict]:
    """(edit of the MjSpec before compilation, initial joint positions) for a scenario's vehicle and the axes'
    compliant ``drives`` (by axis name, :mod:`turret_stab.drive`).

    None when nothing changes the MJCF, so the paper's model compiles exactly as written.
    """
    suspended = getattr(hull, "kind", "") == "terrain"
    drives = drives or {}
    if not suspended and gun is None and not drives:
        return None, {}
    vehicle = vehicle or VehicleSpec()

    def edit(spec) -> None:  # a model without the vehicle's bodies is left as it is (validation says why)
        from .drive import add_drive
        from .model import ONE_AXIS, TWO_AXIS

        if gun is not None and gun.unbalance and spec.body("gun") is not None:
            spec.body("gun").ipos = [gun.unbalance, 0.0, 0.0]
        if suspended and spec.joint("hull_bounce") is not None:
            add_suspension(spec, vehicle)
        layout = TWO_AXIS if spec.joint("azimuth") is not None else ONE_AXIS
        for axis in layout.axes:
            if axis.name in drives and spec.joint(axis.joint) is not None and spec.actuator(axis.motor) is not None:
                add_drive(spec, axis.joint, axis.motor, drives[axis.name])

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
        tendon.stiffness = [vehicle.spring, 0.0, 0.0]  # MuJoCo 4: (linear, and two higher-order terms)
        tendon.damping = [vehicle.damper, 0.0, 0.0]
        actuator = spec.add_actuator()
        actuator.name = f"road_{name.removeprefix('station_')}"
        actuator.target = name
        actuator.trntype = mujoco.mjtTrn.mjTRN_TENDON
        actuator.gainprm = [1.0] + [0.0] * (len(actuator.gainprm) - 1)


def pitch_frequency(vehicle: VehicleSpec, pitch_inertia: float) -> float:
    """Hz: the linear pitch frequency of the suspension on ``pitch_inertia`` kg m^2."""
    sum_x2 = 2 * sum(x * x for x in vehicle.station_x)
    return math.sqrt(vehicle.spring * sum_x2 / pitch_inertia) / (2 * math.pi)


class VehicleLoop:
    """The two-axis vehicle's part of the loop: hull drives or road forces per step, the equilibrator in
    the passive callback, and the shared columns per sample (hull rates, bore, trunnion accelerometer).

    * prescribed hull (kinds ``prescribed``, ``recorded``, and ``harmonics``, which moves the yaw only):
      bounce, pitch and roll follow their commands by deadbeat drives
      ``tau = I_eff (v_cmd(t + h) - v) / h + qfrc_bias`` (gravity and Coriolis fed forward; I_eff from
      :meth:`~turret_stab.model.TurretModel.drive_inertia`), explicit like the steering's.
    * terrain: every station's road actuator gets ``k (u_j + L0_j) + c du_j/dt`` at the step's start,
      u_j the road height under it (averaged over ``contact_length``); the preloads L0_j hold the
      vehicle's weight at the rest pose. With ``lift_off``, a station whose net force with its tendon's
      spring and damper ``k L_j + c dL_j`` (deflection L_j, MuJoCo's ``ten_length`` and
      ``ten_velocity`` at the step's start) would be negative gets ``k L_j + c dL_j`` instead: no force
      (while every station stays on the road the results are those of the glued suspension, bit for
      bit). MuJoCo's implicitfast integrates the tendon's damper at the step's end velocity, so an
      airborne station still carries ``c h`` times its deflection's acceleration (2.95 kg of added
      mass at the defaults and 1e-4 s: 25 N rms, at most 103 N, on class G at 15 m/s, against a 45 kN
      static load).
    """

    def __init__(self, scenario, tm, d, block, steps_per_block: int) -> None:
        import mujoco

        self.scenario, self.tm, self.d = scenario, tm, d
        m = tm.model
        h = scenario.sim.timestep
        self.terrain = getattr(scenario.hull, "kind", "") == "terrain"
        self.vehicle_spec = scenario.vehicle or VehicleSpec()
        qvel, ctrl, qfrc_bias = memoryview(d.qvel), memoryview(d.ctrl), memoryview(d.qfrc_bias)
        qpos, qfrc = memoryview(d.qpos), memoryview(d.qfrc_passive)
        dofs = tm.vehicle_dofs
        n = steps_per_block + 1
        self.passives = []
        self.lifted = lifted = [0.0]  # stations out of contact (pulling, if glued) at the last step
        if self.terrain:
            stations = self.vehicle_spec.stations()
            self.road_actuators = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"road_{s[0][8:]}")
                                   for s in stations]  # fmt: skip
            first = self.road_actuators[0]
            if self.road_actuators != list(range(first, first + len(stations))):
                raise RuntimeError("road actuators must be consecutive")
            self.station_tendons = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, s[0]) for s in stations]
            tendon = self.station_tendons[0]
            if self.station_tendons != list(range(tendon, tendon + len(stations))):
                raise RuntimeError("station tendons must be consecutive")
            self.station_x = np.array([s[1] for s in stations])
            self.station_y = np.array([s[2] for s in stations])
            self.preload = static_preload(tm, self.vehicle_spec)
            self._road = RoadInput(scenario, self.vehicle_spec)
            compiled = sys.modules.get("turret_stab.compiled")  # loaded (by jitcache.load) in this process
            self.road_kernel = None if compiled is None else compiled.road_forces
            """:func:`turret_stab.kernels.road_forces` compiled if the compiled backend is loaded, or None: numpy
            (the same numbers either way, to the bit)."""
            width = len(stations)
            self.road_first, self.road_width = first, width
            self.road_block = np.zeros(n * width)
            road = memoryview(self.road_block)
            length, velocity = memoryview(d.ten_length), memoryview(d.ten_velocity)
            spring, damper = self.vehicle_spec.spring, self.vehicle_spec.damper
            lift_off = self.vehicle_spec.lift_off

            def drive(i: int) -> None:
                base = i * width
                pulling = 0.0
                for c in range(width):
                    force = road[base + c]
                    hold = spring * length[tendon + c] + damper * velocity[tendon + c]  # the tendon's spring-damper
                    if force < hold:  # k (u + L0 - L) + c (du - dL) < 0: the station would pull the hull down
                        pulling += 1.0
                        if lift_off:
                            force = hold  # the wheel is off the road: no force at all
                    ctrl[first + c] = force
                lifted[0] = pulling

        else:
            self.vehicle_block = np.zeros(n * 3)
            commands = memoryview(self.vehicle_block)
            self.drive_gains = gains = [tm.drive_inertia(dof) / h for dof in dofs]
            (d0, d1, d2), (a0, a1, a2), (g0, g1, g2) = dofs, tm.vehicle_drives, gains

            def drive(i: int) -> None:
                c = 3 * (i + 1)
                ctrl[a0] = g0 * (commands[c] - qvel[d0]) + qfrc_bias[d0]
                ctrl[a1] = g1 * (commands[c + 1] - qvel[d1]) + qfrc_bias[d1]
                ctrl[a2] = g2 * (commands[c + 2] - qvel[d2]) + qfrc_bias[d2]

        self.drive = drive
        gun = scenario.gun
        el = tm.axis("elevation")
        self.equilibrator_moment = None  # N m at zero elevation, if the equilibrator acts
        if gun is not None and gun.unbalance and gun.equilibrator:
            self.equilibrator_moment = moment = m.body_mass[tm.extra["gun_body"]] * gun.unbalance * GRAVITY
            self.equilibrator_joint = el_dof, el_qpos = el.dof, el.qpos

            def equilibrator() -> None:
                qfrc[el_dof] = qfrc[el_dof] + moment * math.cos(qpos[el_qpos])

            self.passives.append(equilibrator)
        v = block.vehicle
        self.recorded = tuple((name, source, index(tm)) for name, source, index in RECORDED)
        """(column, MjData array, index) of each of :data:`RECORDED`: what :meth:`record` copies per sample."""
        rows = tuple((memoryview(v[name]), memoryview(getattr(d, source).reshape(-1)), index)
                     for name, source, index in self.recorded)  # fmt: skip
        lifted_c = memoryview(v[LIFTED_COLUMN])

        def record(j: int) -> None:
            for column, source, index in rows:
                column[j] = source[index]
            lifted_c[j] = lifted[0]

        self.record = record

    def fill(self, times: np.ndarray) -> None:
        """The block's per-step commands at ``times`` (the block's steps and one more)."""
        if self.terrain:
            k, c = self.vehicle_spec.spring, self.vehicle_spec.damper
            self._road.forces(times, k, c, self.preload, self.road_block, self.road_kernel)
        else:
            self.vehicle_block[:] = self.scenario.hull.vehicle_rates(times).ravel() if hasattr(
                self.scenario.hull, "vehicle_rates") else 0.0  # fmt: skip

    def initial_state(self) -> None:
        """Hull at its commanded initial rates (prescribed) or at rest on its springs (terrain)."""
        if not self.terrain and hasattr(self.scenario.hull, "vehicle_rates"):
            rates = self.scenario.hull.vehicle_rates(np.array([0.0]))[0]
            for dof, value in zip(self.tm.vehicle_dofs, rates, strict=True):
                self.d.qvel[dof] = value


def static_preload(tm, vehicle: VehicleSpec) -> np.ndarray:
    """Per station, the static spring deflection L0_j (m) whose forces k L0_j hold the vehicle at its rest
    pose: ``sum_j J_j k L0_j = qfrc_bias`` (gravity) over bounce, pitch, roll, with L0_j affine in the
    station's coefficients J_j = (1, -x_j, y_j)."""
    bias = tm.rest_bias()
    gravity = np.array([bias[dof] for dof in tm.vehicle_dofs])
    jac = np.array([[1.0, -x, y] for _, x, y in vehicle.stations()])
    coefficients = np.linalg.lstsq(vehicle.spring * (jac.T @ jac), gravity, rcond=None)[0]
    return jac @ coefficients


ROAD_CACHE = 16
"""Road profiles kept per process (their driven part: a study's variants of one seed share it)."""
_ROADS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


class RoadInput:
    """Road height u_j (m) and rate du_j/dt (m/s) under every station over time, from an ISO 8608 profile
    per track (see :class:`turret_stab.disturbance.Terrain`).

    The profile is the grid's heights interpolated linearly. A point contact (``contact_length`` 0) sees
    it at the station; a contact of length L sees its exact moving average over [s - L/2, s + L/2]
    (the difference of the profile's running integral, quadratic within a grid segment, divided by L),
    whose rate is ``speed (h(s + L/2) - h(s - L/2)) / L``, the exact derivative. A cosine of n cycles/m
    passes with the gain ``sinc(n L)`` (numpy's normalized sinc) and no phase shift.
    """

    SPACING = 0.05
    """m between the profile's grid points (the band's upper end must be below 1 / (2 spacing))."""
    SAMPLES = 1 << 20
    """Grid points of the longest road a run may drive (52.4 km; :func:`turret_stab.road.profile` has no
    end, this bounds a run's memory). A seed's road is one road: the first metres of a long run and of a short
    one are the same numbers."""
    LENGTH = SAMPLES * SPACING

    def __init__(self, scenario, vehicle: VehicleSpec) -> None:
        from .road import profile

        terrain = scenario.hull
        seed = terrain.road_seed if terrain.road_seed is not None else scenario.seed
        x = np.array(vehicle.station_x)
        self.contact_length = contact = float(vehicle.contact_length)
        half = 0.5 * contact
        self.behind = float(min(0.0, x.min())) - terrain.ramp  # the profile starts behind the rearmost station
        length = terrain.speed * scenario.duration + (x.max() - self.behind) + 1.0 + half
        used = min(self.SAMPLES, int(np.ceil(length / self.SPACING)) + 1)  # the road beyond is never driven on
        road = (terrain.road_class, self.SPACING, tuple(terrain.band), terrain.waviness)
        key = (profile, *road, seed, terrain.tracks)  # (profile: a test may replace the generator)
        cached = _ROADS.get(key)
        if cached is not None and len(cached[0]) >= used:  # the same seed's road: a study's variants share it
            left, right = cached[0][:used], cached[1][:used]
        else:
            args = (terrain.road_class, used, *road[1:], seed)
            left = profile(*args, 0)[:used].copy()
            right = left if terrain.tracks == "identical" else profile(*args, 1)[:used].copy()
            if len(_ROADS) >= ROAD_CACHE:
                _ROADS.pop(next(iter(_ROADS)))
            _ROADS[key] = (left, right)
        # a contact's rear end reaches L/2 behind the profile's start: flat road there (the fade is 0 before it)
        before = int(np.ceil(half / self.SPACING)) + 1 if contact > 0 else 0
        s = self.behind + self.SPACING * np.arange(-before, len(left))
        fade = np.clip(s / terrain.ramp, 0.0, 1.0) if terrain.ramp > 0 else (s >= 0).astype(float)
        fade = fade * fade * (3.0 - 2.0 * fade)  # smoothstep: no kink where the road begins
        self.grid = s
        flat = np.zeros(before)
        # per side (row 0 left, 1 right, as the compiled kernel reads them; heights etc. are views of the rows)
        heights = np.stack([np.concatenate([flat, left]), np.concatenate([flat, right])]) * fade
        # the exact derivative of the linear interpolation: each grid segment's slope
        slopes = np.concatenate([np.diff(heights, axis=1), np.zeros((2, 1))], axis=1) / self.SPACING
        # the interpolated profile's running integral at the grid points (m^2): trapezoids, exact for it
        integrals = (np.concatenate([np.zeros((2, 1)), np.cumsum(0.5 * self.SPACING * (heights[:, :-1]
                     + heights[:, 1:]), axis=1)], axis=1) if contact > 0 else np.zeros((2, 1)))  # fmt: skip
        self.rows = {"heights": heights, "slopes": slopes, "integrals": integrals}
        self.heights = {"l": heights[0], "r": heights[1]}
        self.slopes = {"l": slopes[0], "r": slopes[1]}
        self.integrals = {"l": integrals[0], "r": integrals[1]} if contact > 0 else {}
        self.speed = terrain.speed
        self.stations = vehicle.stations()
        # the stations as the compiled kernel reads them (side: row 0 left, 1 right)
        self.station_x = np.array([x for _, x, _ in self.stations], dtype=float)  # (float64: the kernel's signature)
        self.station_side = np.array([0 if name[8] == "l" else 1 for name, _, _ in self.stations], dtype=np.int64)

    def at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, du/dt), each (len(times), stations): the arithmetic of :func:`turret_stab.kernels.road_forces`,
        vectorized (the same operations in the same order: the same numbers to the bit)."""
        u = np.empty((len(times), len(self.stations)))
        du = np.empty_like(u)
        contact = self.contact_length
        half = 0.5 * contact
        for j, (name, x, _) in enumerate(self.stations):
            side = name[8]
            s = self.speed * times + x
            if contact > 0:
                u_a, i_a = self._interpolated(side, s + half)
                u_b, i_b = self._interpolated(side, s - half)
                u[:, j] = (i_a - i_b) / contact
                du[:, j] = self.speed * (u_a - u_b) / contact
                continue
            q = self._segment(s)
            slope = self.slopes[side][q]
            u[:, j] = self.heights[side][q] + (s - self.grid[q]) * slope
            du[:, j] = self.speed * slope
        return u, du

    def forces(self, times: np.ndarray, spring: float, damper: float, preload: np.ndarray, out: np.ndarray,
               kernel=None) -> None:  # fmt: skip
        """``out`` (len(times) x stations, row-major; N) = ``spring (u + preload) + damper du/dt``; ``kernel``:
        :func:`turret_stab.kernels.road_forces` compiled, or None for :meth:`at` (the same numbers)."""
        if kernel is None:
            u, du = self.at(times)
            out[:] = (spring * (u + preload[None, :]) + damper * du).ravel()
            return
        rows = self.rows
        kernel(times, self.speed, self.station_x, self.station_side, self.grid, rows["heights"],
               rows["slopes"], rows["integrals"], self.contact_length, spring, damper, preload, out)  # fmt: skip

    def _segment(self, s: np.ndarray) -> np.ndarray:
        """Each point's segment: the last grid point at or before it, the first and last segments extended."""
        return np.clip(np.searchsorted(self.grid, s, side="right") - 1, 0, len(self.grid) - 2)

    def _interpolated(self, side: str, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the interpolated profile in m, its integral from the grid's start in m^2) at ``s`` (on the grid)."""
        q = self._segment(s)
        tau = s - self.grid[q]
        h, slope = self.heights[side][q], self.slopes[side][q]
        return h + tau * slope, self.integrals[side][q] + tau * (h + 0.5 * tau * slope)
