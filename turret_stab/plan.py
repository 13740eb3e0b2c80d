"""The run plan: one run's loop as named, typed records, built once, read by the compiled callbacks and the batch.

A :class:`~turret_stab.loop.ClosedLoop` on the compiled backend is described by numpy structured arrays (numba
reads their fields by name: ``run.qvel``, ``axis.dof``, ``obs.kind``):

* :data:`RUN` (one record): the addresses and sizes of the MjData arrays the callbacks read and write, the
  loop's indices and sizes, the hull servo, the equilibrator, where the other records are, and the run's
  status (what a callback that cannot raise reports: :data:`STATUS_OK` or why it stopped).
* :data:`AXIS` (one per stabilized axis): its ids, sensors, friction, controller, compensation, drive, gyro
  filter and delay, the addresses of its block columns and noise, and its held torque.
* :data:`OBSERVER` (one per observer, an axis's consecutive), :data:`VEHICLE` (at most one),
  :data:`DRIVE` (the prescribed hull's three drives) and :data:`RECORDED` (the vehicle's recorded columns,
  made from :data:`turret_stab.vehicle.RECORDED`, the one description the Python loop reads too).
* two float64 pools, ``params`` (read only) and ``state`` (changed by the kernels), for the components'
  variable-length lists (observers' ``p`` and ``x``, the controller's coefficients and ``z``, LuGre's
  ``p`` and ``x``, the gyro filter and delay line); a record names where its lists start.

The equations (:mod:`turret_stab.kernels`) are those of the Python loop, which keeps its own closures (faster in
Python than field reads); this module holds what both backends share (the limits, the status errors, the
columns the control callback writes), so :mod:`turret_stab.compiled` never imports the loop. Every index is
checked against its array's size, every array is checked usable and kept alive with the plan.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Sequence
from functools import partial

import mujoco
import numpy as np

from . import kernels
from .errors import SimulationError
from .friction import LuGreFriction, MujocoFrictionloss, PaperFriction
from .observers import (
    DisturbanceObserver,
    ExtendedStateObserver,
    FriedlandParkObserver,
    ReducedOrderObserver,
    StateObserver,
)
from .sensors import CHANNELS
from .vehicle import LIFTED_COLUMN

STEP_ROUNDING = 0.25
"""The step index is ``floor(d.time / timestep + 0.25)``: MuJoCo accumulates ``d.time`` by repeated
addition, which drifts from n * timestep (by 2e-3 steps after 1e7 steps at 1e-4 s; an offset of
1e-6 steps failed after 2.86e6 steps), while RK4's half-step stages still map to their own step."""
RATE_LIMIT = 1e3
"""rad/s: a turret rate beyond this (or not finite) stops the run as diverged."""
TORQUE_LIMIT = 1e6
"""N m: a motor torque beyond this (or not finite) stops the run as diverged."""
SECANT_LIMIT = 1.0
"""rad: the elevation up to which the gun-referenced azimuth loop applies its secant ``1 / cos(el)`` (1.85 at
the limit); beyond it the run stops (a traverse drive cannot turn the bore near the zenith)."""
SECANT_MIN_COS = math.cos(SECANT_LIMIT)

SAMPLED_COLUMNS = (
    "rate", "hull_rate", "relative_rate", "angle", "control_feedback", "control_compensation", "friction",
)  # fmt: skip
"""Axis columns the control callback writes per sample; the rest are derived per block (``complete_block``)."""


def _divergence(time: float, signal: str, value: float, limit: float, unit: str) -> SimulationError:
    return SimulationError(
        f"diverged at t = {time:.6g} s: {signal} = {value:.6g} {unit} (limit {limit:g})", time=time, signal=signal
    )


def _reset_error(time: float) -> SimulationError:
    return SimulationError(
        f"MuJoCo reset the simulation after t = {time:.6g} s: the state became unstable",
        time=time,
        signal="mujoco reset",
    )


INSTABILITY = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQPOS)
"""MuJoCo's warnings that mean the simulation became unstable."""


def instability_error(
    counts: Sequence[tuple[int, int]], time: float, messages: Sequence[str]
) -> SimulationError | None:
    """The error of a run whose MuJoCo warning counters of :data:`INSTABILITY` are ``counts`` ((number, last
    info) each) at ``time`` s, or None if none rose; ``messages``: MuJoCo's texts for the run, the first quoted."""
    for kind, (number, info) in zip(INSTABILITY, counts, strict=True):
        if number > 0:
            return SimulationError(
                f"MuJoCo warning {kind.name} at t = {time:.6g} s (DOF/element {info}): "
                f"the simulation became unstable{quoted(messages)}",
                time=time,
                signal=kind.name,
            )
    return None


def quoted(messages: Sequence[str]) -> str:
    """The suffix that quotes MuJoCo's first warning text of a run (none: empty)."""
    return f" (MuJoCo: {messages[0]})" if messages else ""


def quote_mujoco(exc: SimulationError, messages: Sequence[str]) -> None:
    """Add MuJoCo's first warning text of the run to ``exc``'s message, unless it has one already."""
    if messages and "(MuJoCo: " not in str(exc):
        exc.args = (f"{exc.args[0]}{quoted(messages)}",)


FRICTION_NONE, FRICTION_PAPER, FRICTION_LUGRE, FRICTION_MUJOCO = range(4)
FRICTION_KINDS = {type(None): FRICTION_NONE, PaperFriction: FRICTION_PAPER, LuGreFriction: FRICTION_LUGRE,
                  MujocoFrictionloss: FRICTION_MUJOCO}  # fmt: skip
"""Friction models with a compiled form (by exact class), and their ``AXIS.friction`` code."""
OBSERVER_KINDS = {ReducedOrderObserver: 0, StateObserver: 1, FriedlandParkObserver: 2, DisturbanceObserver: 3,
                  ExtendedStateObserver: 4}  # fmt: skip
"""Observers with a compiled form (by exact class): their ``OBSERVER.kind``, the index in
:data:`turret_stab.kernels.OBSERVER_UPDATES`."""

STATUS_OK, STATUS_RATE, STATUS_TORQUE, STATUS_RESET, STATUS_FOREIGN, STATUS_SECANT = range(6)
"""``RUN.status``: running, or why the callbacks stopped (:func:`raise_status` raises it)."""
VEHICLE_NONE, VEHICLE_TERRAIN, VEHICLE_PRESCRIBED = range(3)
"""``RUN.vehicle``: no vehicle (one axis), road forces on the suspension, or deadbeat hull drives."""
SOURCES = ("qvel", "qacc", "xmat", "sensordata", "qpos")
"""MjData arrays a recorded vehicle column copies from, by ``RECORDED.source`` code."""
BOUND = ("qvel", "qpos", "ctrl", "qfrc_passive", "sensordata", "qfrc_constraint", "qfrc_damper", "qacc",
         "qfrc_bias", "xmat", "ten_length", "ten_velocity")  # fmt: skip
"""MjData arrays whose addresses are ``RUN`` fields of the same name (the batch binds them at each call)."""

_I, _F = np.int64, np.float64
RUN = np.dtype(
    [(name, _I) for name in BOUND]
    + [(name, _I) for name in ("nv", "nq", "nu", "nsensordata", "nxmat", "ntendon")]
    + [
        ("time_offset", _I),  # bytes from the MjData's address to mjData.time
        ("hull_actuator", _I), ("hull_dof", _I), ("hull_qpos", _I),
        ("steps_per_block", _I), ("steps_per_control", _I), ("n_samples", _I), ("block_samples", _I),
        ("commands", _I),  # the block's hull rate commands (steps_per_block + 1)
        ("hull_angle", _I),  # the block's hull angle column
        ("n_axes", _I), ("axes", _I),  # AXIS records
        ("vehicle", _I), ("vehicle_at", _I),  # VEHICLE_* kind, its VEHICLE record
        ("equilibrator_dof", _I), ("equilibrator_qpos", _I),  # -1: none
        ("params", _I), ("n_params", _I), ("state", _I), ("n_state", _I),  # the float pools
        ("inv_timestep", _F),  # 1/s
        ("hull_gain", _F),  # N m per rad/s: the hull servo's deadbeat gain
        ("equilibrator_moment", _F),  # N m at zero elevation
        ("last_sample", _I),  # state: the last control sample taken (-1: none)
        ("status", _I), ("status_axis", _I), ("status_k", _I), ("status_value", _F),
    ],
    align=True,
)  # fmt: skip
"""One run: MjData arrays (addresses), sizes, the loop's settings, the other records and the status."""
AXIS = np.dtype(
    [
        ("dof", _I), ("motor", _I), ("gyro", _I), ("base", _I), ("rate", _I),  # ids: DOF, actuator, sensors
        ("secant_qpos", _I),  # the elevation's qpos if the motor torque carries 1 / cos(el), else -1
        ("angle_qpos", _I),  # the axis's qpos if its angle is read (one axis), else -1
        ("friction", _I),  # FRICTION_* code
        ("friction_p", _I), ("friction_x", _I),  # LuGre: its p in params, its x in state
        ("controller", _I), ("order", _I), ("coeffs", _I), ("z", _I),  # built-in controller: b, a in params; z
        ("feedback_x", _I), ("comp_x", _I),  # the fed-back and the compensating observer's x in state, or -1
        ("comp_signed", _I), ("sign_mode", _I),
        ("n_observers", _I), ("observers", _I),  # OBSERVER records
        ("col_rate", _I), ("col_hull_rate", _I), ("col_relative_rate", _I), ("col_angle", _I),
        ("col_feedback", _I), ("col_compensation", _I), ("col_friction", _I),  # SAMPLED_COLUMNS' addresses
        ("noise_turret_gyro", _I), ("noise_hull_gyro", _I), ("noise_relative_rate", _I),  # sensors.CHANNELS' noise
        ("rotor_dof", _I), ("rotor_qpos", _I), ("load_qpos", _I),  # the compliant drive (rotor_dof -1: rigid)
        ("gyro_filtered", _I), ("gyro_delay", _I), ("gyro_state", _I), ("gyro_line", _I),  # state offsets
        ("excitation", _I),  # the block's excitation torques, or 0
        ("gyro_sign", _F), ("base_sign", _F), ("sign_width", _F),  # -, -, rad/s
        ("low", _F), ("high", _F),  # N m: the torque limit
        ("gyro_alpha", _F),  # the gyro low-pass's gain per sample
        ("coulomb", _F), ("viscous", _F), ("stribeck", _F), ("stribeck_decay", _F),  # the paper's friction
        ("stiffness", _F), ("damping", _F), ("half_backlash", _F),  # the shaft: N m/rad, N m s/rad, rad
        ("u_prev", _F),  # state, N m: the torque held since the last sample
        ("friction_now", _F),  # state, N m: the bearing friction of the last passive call
    ],
    align=True,
)  # fmt: skip
"""One stabilized axis (the compiled form of :class:`turret_stab.loop.AxisLoop`)."""
OBSERVER = np.dtype(
    [("kind", _I), ("p", _I), ("np", _I), ("x", _I), ("nx", _I), ("estimate", _I), ("rate_estimate", _I)],
    align=True,
)
"""One observer: its kind (:data:`OBSERVER_KINDS`), p in params and x in state (start, count), the addresses of
its estimate column and of its rate estimate's (0: it gives none)."""
VEHICLE = np.dtype(
    [
        ("block", _I),  # the block's road forces (terrain) or hull rates (prescribed), per step
        ("first", _I), ("width", _I),  # the road actuators (terrain)
        ("tendon", _I),  # the first station tendon (terrain)
        ("lift_off", _I),
        ("drives", _I),  # 3 DRIVE records (prescribed)
        ("col_lifted", _I), ("n_recorded", _I), ("recorded", _I),  # RECORDED records
        ("spring", _F), ("damper", _F),  # N/m, N s/m per station
        ("lifted", _F),  # state: stations that would pull at the last step
    ],
    align=True,
)  # fmt: skip
"""The two-axis vehicle (the compiled form of :class:`turret_stab.vehicle.VehicleLoop`)."""
DRIVE = np.dtype([("dof", _I), ("actuator", _I), ("gain", _F)], align=True)
"""A prescribed hull drive: bounce, pitch or roll, its DOF, its actuator and its deadbeat gain (N per m/s)."""
RECORDED = np.dtype([("source", _I), ("index", _I), ("column", _I)], align=True)
"""A recorded vehicle column: the MjData array (:data:`SOURCES` code), the index in it, the column's address."""

_TIME_OFFSET: list[int] = []
SENTINELS = (1234.5678125, -8765.4321875)
"""Exact binary values written into ``d.time`` to find its place in the mjData struct."""


def time_offset(d) -> int:
    """Byte offset of ``mjData.time`` from the MjData's address (the same for every MjData of a process).

    Found by writing two sentinel values into ``d.time`` and looking for the one 8-byte word before the
    ``qpos`` pointer (the struct's first array) that follows both; an error if there is not exactly one.
    """
    if _TIME_OFFSET:
        return _TIME_OFFSET[0]
    base, qpos = d._address, d.qpos.ctypes.data
    saved = d.time
    try:
        seen = []
        for value in SENTINELS:
            d.time = value
            words, hits = 0, set()
            while ctypes.c_uint64.from_address(base + 8 * words).value != qpos:
                if ctypes.c_double.from_address(base + 8 * words).value == value:
                    hits.add(8 * words)
                words += 1
                if words > 1 << 22:
                    raise RuntimeError("the qpos pointer was not found in mjData")
            seen.append(hits)
    finally:
        d.time = saved
    found = seen[0] & seen[1]
    if len(found) != 1:
        raise RuntimeError(f"mjData.time not found unambiguously in mjData (candidates {sorted(found)})")
    _TIME_OFFSET.append(found.pop())
    return _TIME_OFFSET[0]


def unsupported(loop) -> str | None:
    """Why ``loop``'s components have no compiled form (a user's friction model or observer), or None."""
    from .controller import DiscreteController

    for axis in loop.axes:
        friction = axis.spec.friction
        if type(friction) not in FRICTION_KINDS:
            return f"the {axis.spec.name} axis's friction model {type(friction).__name__} has no compiled form"
        if axis.controller is not None and type(axis.controller) is not DiscreteController:
            return (f"the {axis.spec.name} axis's controller {type(axis.spec.controller).__name__} has no compiled "
                    "form")  # fmt: skip
        for obs in axis.observers:
            if type(obs) not in OBSERVER_KINDS:
                return f"observer {obs.name!r} ({type(obs).__name__}) has no compiled form"
    return None


def raise_status(run: np.ndarray, loop) -> None:
    """The :class:`SimulationError` the Python backend raises for the status the kernels set in ``run``."""
    status = int(run["status"])
    period = loop.scenario.sim.period
    if status == STATUS_RESET:
        raise _reset_error(int(run["status_k"]) * period)
    axis = loop.axes[int(run["status_axis"])]
    label = "" if len(loop.axes) == 1 else f"{axis.spec.name}/"
    time, value = int(run["status_k"]) * period, float(run["status_value"])
    if status == STATUS_RATE:
        raise _divergence(time, f"{label}rate/v", value, RATE_LIMIT, "rad/s")
    if status == STATUS_SECANT:
        raise _divergence(time, "elevation/angle", value, SECANT_LIMIT, "rad")
    raise _divergence(time, f"{label}control/u", value, TORQUE_LIMIT, "N m")


class _Arrays:
    """The growing float pools of one plan, with the arrays whose addresses its records hold."""

    def __init__(self) -> None:
        self.params: list[float] = []
        self.state: list[float] = []
        self.kept: list[np.ndarray] = []

    def address(self, array: np.ndarray, size: int | None = None) -> int:
        """Address of a C-contiguous float64 array of at least ``size`` values, kept alive with the run."""
        if array.dtype != np.float64 or not array.flags.c_contiguous or (size is not None and array.size < size):
            raise RuntimeError(f"compiled backend: unusable array ({array.dtype}, shape {array.shape})")
        self.kept.append(array)
        return array.ctypes.data

    def records(self, records: np.ndarray) -> int:
        """Address of an array of records, kept alive with the run."""
        self.kept.append(records)
        return records.ctypes.data

    @staticmethod
    def index(value: int, size: int, what: str) -> int:
        """``value`` if it indexes an array of ``size``, else an error naming it."""
        if not 0 <= value < size:
            raise RuntimeError(f"compiled backend: {what} index {value} outside 0..{size - 1}")
        return int(value)

    def add_params(self, values) -> int:
        start = len(self.params)
        self.params += [float(v) for v in values]
        return start

    def add_state(self, values) -> int:
        start = len(self.state)
        self.state += [float(v) for v in values]
        return start


class RunPlan:
    """One run's records (:data:`RUN`, :data:`AXIS`, ...) and float pools, built once from its loop.

    Built from the loop's own components (their parameter and state lists are copied, so both backends start
    from the same values); :meth:`sync` copies the kernels' state back into them. ``run`` is a one-record array;
    :attr:`address` is what the compiled entry points are called with.
    """

    def __init__(self, loop) -> None:
        self.loop = loop
        m, d = loop.model, loop.data
        arrays = self._arrays = _Arrays()
        tm, sim = loop.turret, loop.scenario.sim
        self.run = runs = np.zeros(1, RUN)
        run = runs[0]
        per_dof = ("qvel", "qfrc_passive", "qfrc_constraint", "qfrc_damper", "qacc", "qfrc_bias")
        for name in BOUND:
            run[name] = arrays.address(getattr(d, name), m.nv if name in per_dof else None)
        run["nv"], run["nq"], run["nu"], run["nsensordata"] = d.qvel.size, d.qpos.size, d.ctrl.size, d.sensordata.size
        run["nxmat"], run["ntendon"] = d.xmat.size, m.ntendon
        run["time_offset"] = time_offset(d)
        run["hull_actuator"] = arrays.index(tm.hull_actuator, m.nu, "hull actuator")
        run["hull_dof"] = arrays.index(tm.hull_dof, m.nv, "hull DOF")
        run["hull_qpos"] = arrays.index(tm.hull_qpos, m.nq, "hull qpos")
        run["steps_per_block"] = loop.steps_per_block
        run["steps_per_control"] = sim.steps_per_control
        run["n_samples"] = loop.n_samples
        run["block_samples"] = n = loop.block_samples
        run["commands"] = arrays.address(loop.command_block, loop.steps_per_block + 1)
        run["hull_angle"] = arrays.address(loop.block.hull_angle, n)
        run["inv_timestep"] = 1.0 / sim.timestep
        run["hull_gain"] = loop.hull_gain
        run["last_sample"] = -1
        run["status"] = STATUS_OK
        self._copied_back: list[tuple[list, int]] = []  # (a component's Python state list, its offset in state)
        self.axes = np.zeros(len(loop.axes), AXIS)
        for record, axis in zip(self.axes, loop.axes, strict=True):
            self._add_axis(arrays, record, axis, m, n)
        run["n_axes"], run["axes"] = len(loop.axes), arrays.records(self.axes)
        run["equilibrator_dof"] = run["equilibrator_qpos"] = -1
        run["vehicle"] = VEHICLE_NONE
        self.vehicle = None
        if loop.vehicle is not None:
            self._add_vehicle(arrays, run, loop.vehicle, n)
        self.params = np.array(arrays.params or [0.0], dtype=np.float64)
        self.state = np.array(arrays.state or [0.0], dtype=np.float64)
        run["params"], run["n_params"] = self.params.ctypes.data, self.params.size
        run["state"], run["n_state"] = self.state.ctypes.data, self.state.size
        self._kept = arrays.kept

    @property
    def address(self) -> int:
        """The address of the :data:`RUN` record (valid while this plan lives)."""
        return self.run.ctypes.data

    def _add_axis(self, arrays: _Arrays, r: np.void, axis, m, n: int) -> None:
        am, spec, block = axis.model, axis.spec, axis.block
        nv, nq, nu, nsensor = m.nv, m.nq, m.nu, m.nsensordata
        r["dof"] = arrays.index(am.dof, nv, f"{spec.name} DOF")
        r["motor"] = arrays.index(am.motor, nu, f"{spec.name} motor")
        r["gyro"] = arrays.index(axis.gyro, nsensor, f"{spec.name} gyro")
        r["secant_qpos"] = arrays.index(axis.secant_qpos, nq, "elevation qpos") if axis.secant_qpos >= 0 else -1
        r["base"] = arrays.index(am.base, nsensor, f"{spec.name} base gyro")
        r["rate"] = arrays.index(am.rate, nsensor, f"{spec.name} rate sensor")
        r["angle_qpos"] = arrays.index(axis.angle_qpos, nq, f"{spec.name} qpos") if axis.angle_qpos >= 0 else -1
        r["friction"] = kind = FRICTION_KINDS[type(spec.friction)]
        r["friction_now"] = axis.friction_now
        if kind == FRICTION_PAPER:
            f = spec.friction
            r["coulomb"], r["viscous"], r["stribeck"], r["stribeck_decay"] = (
                f.coulomb, f.viscous, f.stribeck, f.stribeck_decay)  # fmt: skip
        elif kind == FRICTION_LUGRE:
            torque = axis.friction_torque
            if not (isinstance(torque, partial) and torque.func is kernels.lugre_friction):
                raise RuntimeError("compiled backend: the LuGre friction's state was not found")
            p, x = torque.args
            r["friction_p"], r["friction_x"] = arrays.add_params(p), arrays.add_state(x)
            self._copied_back.append((x, int(r["friction_x"])))
        controller = axis.controller
        if controller is not None:
            r["controller"], r["order"] = 1, controller.order
            r["coeffs"] = arrays.add_params(controller.coefficients)
            r["z"] = arrays.add_state(controller.z)
            self._copied_back.append((controller.z, int(r["z"])))
        r["low"], r["high"] = axis.torque_limits
        r["gyro_sign"], r["base_sign"], r["sign_width"] = axis.gyro_sign, am.base_sign, axis.sign_width
        r["gyro_alpha"] = axis.gyro_alpha
        r["rotor_dof"] = r["rotor_qpos"] = -1
        r["load_qpos"] = arrays.index(am.qpos, nq, f"{spec.name} qpos")
        if axis.shaft is not None:
            drive = spec.drive
            r["rotor_dof"] = arrays.index(am.rotor_dof, nv, f"{spec.name} rotor DOF")
            r["rotor_qpos"] = arrays.index(am.rotor_qpos, nq, f"{spec.name} rotor qpos")
            r["stiffness"], r["damping"], r["half_backlash"] = drive.stiffness, drive.damping, 0.5 * drive.backlash
        r["gyro_filtered"] = int(spec.sensors.gyro_bandwidth > 0.0)
        r["gyro_delay"] = axis.gyro_delay
        r["excitation"] = arrays.address(axis.excitation, n) if axis.excitation is not None else 0
        r["gyro_state"] = arrays.add_state(axis.gyro_state)
        r["gyro_line"] = arrays.add_state(axis.gyro_line)
        self._copied_back.append((axis.gyro_state, int(r["gyro_state"])))
        self._copied_back.append((axis.gyro_line, int(r["gyro_line"])))
        r["comp_signed"] = int(bool(axis.compensation_signed))
        r["sign_mode"] = axis.sign_mode
        columns = ("col_rate", "col_hull_rate", "col_relative_rate", "col_angle", "col_feedback", "col_compensation",
                   "col_friction")  # fmt: skip
        for field, name in zip(columns, SAMPLED_COLUMNS, strict=True):
            r[field] = arrays.address(getattr(block, name), n)
        for channel in CHANNELS:
            r[f"noise_{channel}"] = arrays.address(axis.noise_block[channel], n)
        observers = np.zeros(len(axis.observers), OBSERVER)
        offsets = {}
        for o, obs, rate_ok in zip(observers, axis.observers, (type(s).provides_rate for s in spec.observers),
                                   strict=True):  # fmt: skip
            o["kind"] = OBSERVER_KINDS[type(obs)]
            o["p"], o["np"] = arrays.add_params(obs.p), len(obs.p)
            o["x"], o["nx"] = offsets[id(obs)] = arrays.add_state(obs.x), len(obs.x)
            self._copied_back.append((obs.x, int(o["x"])))
            o["estimate"] = arrays.address(block.estimate[obs.name], n)
            o["rate_estimate"] = arrays.address(block.rate_estimate[obs.name], n) if rate_ok else 0
        r["n_observers"], r["observers"] = len(observers), arrays.records(observers)
        r["comp_x"] = offsets[id(axis.compensated)][0] if axis.compensated is not None else -1
        r["feedback_x"] = offsets[id(axis.fed_back)][0] if axis.fed_back is not None else -1

    def _add_vehicle(self, arrays: _Arrays, run: np.void, vehicle, n: int) -> None:
        loop = self.loop
        m, d = loop.model, loop.data
        self.vehicle = records = np.zeros(1, VEHICLE)
        v = records[0]
        steps = loop.steps_per_block + 1
        if vehicle.terrain:
            run["vehicle"] = VEHICLE_TERRAIN
            v["block"] = arrays.address(vehicle.road_block, steps * vehicle.road_width)
            v["first"], v["width"] = vehicle.road_first, vehicle.road_width
            if not (vehicle.road_first >= 0 and vehicle.road_first + vehicle.road_width <= m.nu):
                raise RuntimeError("compiled backend: road actuators outside ctrl")
            tendon = vehicle.station_tendons[0]
            if not (tendon >= 0 and tendon + vehicle.road_width <= m.ntendon):
                raise RuntimeError("compiled backend: station tendons outside the model's tendons")
            v["tendon"] = tendon
            spec = vehicle.vehicle_spec
            v["spring"], v["damper"] = spec.spring, spec.damper
            v["lift_off"] = int(bool(spec.lift_off))
        else:
            run["vehicle"] = VEHICLE_PRESCRIBED
            v["block"] = arrays.address(vehicle.vehicle_block, 3 * steps)
            drives = np.zeros(3, DRIVE)
            for r, dof, actuator, gain in zip(drives, loop.turret.vehicle_dofs, loop.turret.vehicle_drives,
                                              vehicle.drive_gains, strict=True):  # fmt: skip
                r["dof"] = arrays.index(dof, m.nv, "vehicle DOF")
                r["actuator"] = arrays.index(actuator, m.nu, "vehicle drive")
                r["gain"] = gain
            v["drives"] = arrays.records(drives)
        block = loop.block.vehicle
        v["lifted"] = vehicle.lifted[0]
        v["col_lifted"] = arrays.address(block[LIFTED_COLUMN], n)
        recorded = np.zeros(len(vehicle.recorded), RECORDED)
        for r, (name, source, index) in zip(recorded, vehicle.recorded, strict=True):
            r["source"] = SOURCES.index(source)
            r["index"] = arrays.index(index, getattr(d, source).size, source)
            r["column"] = arrays.address(block[name], n)
        v["n_recorded"], v["recorded"] = len(recorded), arrays.records(recorded)
        run["vehicle_at"] = arrays.records(records)
        if vehicle.equilibrator_moment is not None:
            dof, qpos = vehicle.equilibrator_joint
            run["equilibrator_dof"] = arrays.index(dof, m.nv, "elevation DOF")
            run["equilibrator_qpos"] = arrays.index(qpos, m.nq, "elevation qpos")
            run["equilibrator_moment"] = vehicle.equilibrator_moment

    def sync(self) -> None:
        """Copy the kernels' state back into the Python components (observers, controllers, LuGre, the gyro's
        filter and delay, the held friction and the vehicle's lifted count)."""
        for values, start in self._copied_back:
            values[:] = self.state[start : start + len(values)].tolist()
        for axis, record in zip(self.loop.axes, self.axes, strict=True):
            axis.friction_now = float(record["friction_now"])
        if self.vehicle is not None:
            self.loop.vehicle.lifted[0] = float(self.vehicle[0]["lifted"])

    def status(self) -> int:
        """``RUN.status``: :data:`STATUS_OK` while the kernels run."""
        return int(self.run[0]["status"])

    def last_sample(self) -> int:
        """The last control sample the kernels took (-1: none)."""
        return int(self.run[0]["last_sample"])
