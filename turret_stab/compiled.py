"""The compiled backend: the loop's two MuJoCo callbacks as numba ``cfunc`` s, from the same equations.

Imported only when the compiled backend is asked for (``[sim] backend = "compiled"``, or ``"auto"``
with numba installed: ``pip install "turret-stab[fast]"``).

One source: the equations are :mod:`turret_stab.kernels`' plain functions. Here each is given to
``numba.njit`` as a new function object with the *same code object* and a namespace in which the
kernels it calls are their compiled versions, so numba compiles exactly what the Python backend
runs. The glue below (:func:`control_kernel`, :func:`passive_kernel`) does what
:class:`turret_stab.loop.ClosedLoop`'s callbacks do, in the same order: read the sensors, add the
noise, update the observers, the controller and the compensation, write the block's columns.

How the callbacks find their data: the two ``cfunc`` s are compiled once per process around the
address of a small table (:data:`TABLE`, allocated once and never freed). A run writes into it the
address of its ``MjData`` and of three arrays of its own (``ints``: indices, sizes and the addresses
of every MjData and trace array; ``floats``: parameters; ``state``: everything that changes), kept
alive by the :class:`CompiledCallbacks` for as long as they are installed. Each callback first checks
that it was called with that ``MjData``; every index is checked against its array's size when the
arrays are built. The kernels are cached on disk (``cache=True``, in a folder that
:func:`turret_stab.jitcache.load` locks and checks); the two small wrappers compile in every process
(under a second), so a study's worker compiles once. Import it through :func:`~turret_stab.jitcache.load`.

The callbacks cannot raise: a divergence, a reset by MuJoCo or a call with another ``MjData`` sets
a status in ``state`` and the callbacks do nothing more; :meth:`CompiledCallbacks.check` raises the
same :class:`~turret_stab.errors.SimulationError` as the Python backend after the ``mj_step`` call.
"""

from __future__ import annotations

import ctypes
import functools
import types as pytypes
from collections.abc import Iterator
from contextlib import contextmanager
from functools import partial
from math import cos

import mujoco
import numba
import numpy as np
from numba import carray, cfunc, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from . import jitcache, kernels
from .errors import SimulationError
from .friction import LuGreFriction, MujocoFrictionloss, PaperFriction
from .jitcache import cache_dir
from .loop import (
    RATE_LIMIT,
    SAMPLED_COLUMNS,
    SECANT_LIMIT,
    SECANT_MIN_COS,
    STEP_ROUNDING,
    TORQUE_LIMIT,
    _divergence,
    _reset_error,
)
from .observers import (
    DisturbanceObserver,
    ExtendedStateObserver,
    FriedlandParkObserver,
    ReducedOrderObserver,
    StateObserver,
)
from .sensors import CHANNELS
from .vehicle import LIFTED_COLUMN, RECORDED_COLUMNS

KERNEL_ORDER = (
    "sign", "paper_friction", "lugre_friction", "tdf2_update", "shaft_torque", "compensation_sign",
    "compensation_torque", "reduced_order_update", "state_update", "friedland_park_update", "dob_update",
    "eso_update", "observer_update",
)  # fmt: skip
"""The kernels compiled, callees before callers."""

JIT_OPTIONS = {"cache": jitcache.use_cache, "error_model": "numpy", "nogil": True}
"""numba options of every compiled function: cached on disk (in :func:`~turret_stab.jitcache.cache_dir`,
unless :func:`~turret_stab.jitcache.load` found it unusable); a division by zero gives inf or NaN (as the
loop's divergence checks expect) instead of an exception, which a ``cfunc`` could not raise."""

_users_cache_dir = numba.config.CACHE_DIR
numba.config.CACHE_DIR = str(cache_dir())  # for the functions defined below; restored at the end


def _compile_kernels() -> dict:
    """The kernels' compiled versions: each the same code object, resolving its callees among them."""
    namespace = dict(vars(kernels))
    for name in KERNEL_ORDER:
        f = getattr(kernels, name)
        copy = pytypes.FunctionType(f.__code__, namespace, name, f.__defaults__, f.__closure__)
        copy.__qualname__ = f.__qualname__
        namespace[name] = njit(**JIT_OPTIONS)(copy)
    return {name: namespace[name] for name in KERNEL_ORDER}


_KERNELS = _compile_kernels()
paper_friction = _KERNELS["paper_friction"]
lugre_friction = _KERNELS["lugre_friction"]
tdf2_update = _KERNELS["tdf2_update"]
shaft_torque = _KERNELS["shaft_torque"]
compensation_sign = _KERNELS["compensation_sign"]
compensation_torque = _KERNELS["compensation_torque"]
observer_update = _KERNELS["observer_update"]

FRICTION_KINDS = {type(None): 0, PaperFriction: 1, LuGreFriction: 2, MujocoFrictionloss: 3}
"""Friction models with a compiled form (by exact class), and their code in :func:`passive_kernel`."""
OBSERVER_KINDS = {ReducedOrderObserver: 0, StateObserver: 1, FriedlandParkObserver: 2, DisturbanceObserver: 3,
                  ExtendedStateObserver: 4}  # fmt: skip
"""Observers with a compiled form (by exact class): their ``kernel`` index of ``OBSERVER_UPDATES``."""

# --- the layout of ``ints`` (iv), ``floats`` (fv) and ``state`` (sv) ------------------------------------
# Header of I: MjData arrays (address, size), then the loop's indices and sizes.
(I_QVEL, I_NV, I_QPOS, I_NQ, I_CTRL, I_NU, I_QFRC, I_SENSOR, I_NSENSOR, I_CONSTRAINT, I_DAMPER, I_QACC, I_BIAS,
 I_XMAT, I_NXMAT, I_TIME_OFFSET, I_HULL_ACT, I_HULL_DOF, I_HULL_QPOS, I_STEPS_PER_BLOCK, I_STEPS_PER_CONTROL,
 I_N_SAMPLES, I_BLOCK_SAMPLES, I_COMMANDS, I_HULL_ANGLE, I_N_AXES, I_VEHICLE, I_VEHICLE_AT, I_EQUILIBRATOR,
 I_HEADER) = range(30)  # fmt: skip
# Per axis (at iv[I_HEADER + a]): ids, friction, controller, observers, compensation, columns.
(A_DOF, A_MOTOR, A_GYRO, A_BASE, A_RATE, A_ANGLE_QPOS, A_FRICTION, A_FRICTION_P, A_FRICTION_X, A_CONTROLLER,
 A_ORDER, A_COEFFS, A_Z, A_FEEDBACK_X, A_COMP_X, A_COMP_SIGNED, A_SIGN_MODE, A_N_OBS, A_COL_V, A_COL_VD, A_COL_VR,
 A_COL_ANGLE, A_COL_UF, A_COL_UC, A_COL_FR, A_NOISE_V, A_NOISE_VD, A_NOISE_VR, A_FLOATS, A_STATE, A_SECANT_QPOS,
 A_ROTOR_DOF, A_ROTOR_QPOS, A_LOAD_QPOS, A_SHAFT, A_GYRO_FILTERED, A_GYRO_DELAY, A_GYRO_STATE, A_GYRO_LINE,
 A_EXCITATION, A_OBS) = range(41)  # fmt: skip
O_KIND, O_P, O_NP, O_X, O_NX, O_EST, O_RATE, O_SIZE = range(8)  # per observer, from iv[axis + A_OBS]
AF_GYRO_SIGN, AF_BASE_SIGN, AF_SIGN_WIDTH, AF_LOW, AF_HIGH, AF_GYRO_ALPHA = range(
    6
)  # axis floats at iv[axis + A_FLOATS]
AX_U_PREV, AX_FRICTION_NOW = range(2)  # axis state at iv[axis + A_STATE]
F_INV_TIMESTEP, F_HULL_GAIN, F_MOMENT, F_HEADER = range(4)
X_LAST_SAMPLE, X_STATUS, X_STATUS_AXIS, X_STATUS_K, X_STATUS_VALUE, X_HEADER = range(6)
STATUS_OK, STATUS_RATE, STATUS_TORQUE, STATUS_RESET, STATUS_FOREIGN, STATUS_SECANT = range(6)
VEHICLE_NONE, VEHICLE_TERRAIN, VEHICLE_PRESCRIBED = range(3)
V_BLOCK, V_FIRST, V_WIDTH, V_DOFS, V_DRIVES, V_GAINS = 0, 1, 2, 3, 6, 9
(V_TEN_LENGTH, V_TEN_VELOCITY, V_NTENDON, V_TENDON, V_SUSPENSION, V_LIFT_OFF, V_LIFTED, V_COL_LIFTED, V_N_RECORDED,
 V_RECORDED) = range(10, 20)  # fmt: skip
"""The vehicle record at iv[I_VEHICLE_AT]: its command block, road actuators or drives, the station tendons'
MjData arrays, first tendon, spring and damper (floats), lift-off flag, lifted count (state) and its column,
recorded columns."""
SOURCES = ("qvel", "qacc", "xmat", "sensordata", "qpos")
"""MjData arrays a vehicle column copies from, by code."""

T_DATA, T_INTS, T_NINTS, T_FLOATS, T_NFLOATS, T_STATE, T_NSTATE, T_FOREIGN, T_SIZE = range(9)
TABLE = np.zeros(T_SIZE, dtype=np.int64)
"""The process's table: the installed run's MjData and arrays (0 when none is installed)."""


@intrinsic
def _as_pointer(typingctx, address):
    """An integer address as a ``void*``."""
    sig = types.voidptr(address)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return sig, codegen


road_forces = njit(**JIT_OPTIONS)(kernels.road_forces)
"""The road's station forces of a block (:func:`turret_stab.kernels.road_forces`), compiled."""


@njit(**JIT_OPTIONS)
def _doubles(address, n):
    return carray(_as_pointer(address), n, np.float64)


@njit(**JIT_OPTIONS)
def _sample_axis(iv, fv, sv, a, k, j, qvel, qpos, ctrl, sensors):
    """One control sample of axis record ``a`` (ClosedLoop's ``AxisLoop.sample``); False if it diverged."""
    n = iv[I_BLOCK_SAMPLES]
    af, ax = iv[a + A_FLOATS], iv[a + A_STATE]
    if iv[a + A_SECANT_QPOS] >= 0:  # the gun reference: u_motor = u / cos(el)
        c = cos(qpos[iv[a + A_SECANT_QPOS]])
        if not c >= SECANT_MIN_COS:
            sv[X_STATUS] = STATUS_SECANT
            sv[X_STATUS_VALUE] = qpos[iv[a + A_SECANT_QPOS]]
            return False
    else:
        c = 1.0
    v = fv[af + AF_GYRO_SIGN] * sensors[iv[a + A_GYRO]]
    v_r = sensors[iv[a + A_RATE]]
    v_m = v + _doubles(iv[a + A_NOISE_V], n)[j]
    if iv[a + A_GYRO_FILTERED] != 0:  # the gyro's low-pass, then its transport delay (AxisLoop.sample)
        g = iv[a + A_GYRO_STATE]
        sv[g] = sv[g] + fv[af + AF_GYRO_ALPHA] * (v_m - sv[g])
        v_m = sv[g]
    delay = iv[a + A_GYRO_DELAY]
    if delay > 0:
        g, line = iv[a + A_GYRO_STATE], iv[a + A_GYRO_LINE]
        slot = int(sv[g + 1])
        v_m, sv[line + slot] = sv[line + slot], v_m
        sv[g + 1] = slot + 1 if slot + 1 < delay else 0
    v_rm = v_r + _doubles(iv[a + A_NOISE_VR], n)[j]
    v_d = fv[af + AF_BASE_SIGN] * sensors[iv[a + A_BASE]]
    s = compensation_sign(iv[a + A_SIGN_MODE], v_rm, fv[af + AF_SIGN_WIDTH], v_d + _doubles(iv[a + A_NOISE_VD], n)[j])
    u_prev = sv[ax + AX_U_PREV]
    o = iv[a + A_OBS]
    for _ in range(iv[a + A_N_OBS]):
        p0, x0 = iv[o + O_P], iv[o + O_X]
        observer_update(iv[o + O_KIND], fv[p0 : p0 + iv[o + O_NP]], sv[x0 : x0 + iv[o + O_NX]], u_prev, v_m, s)
        _doubles(iv[o + O_EST], n)[j] = sv[x0]
        if iv[o + O_RATE] != 0:
            _doubles(iv[o + O_RATE], n)[j] = sv[x0 + 1]
        o += O_SIZE
    if iv[a + A_CONTROLLER] != 0:
        comp_x, fb_x = iv[a + A_COMP_X], iv[a + A_FEEDBACK_X]
        u_c = compensation_torque(sv[comp_x], s, iv[a + A_COMP_SIGNED] != 0) if comp_x >= 0 else 0.0
        order, c0 = iv[a + A_ORDER], iv[a + A_COEFFS]
        e = -(sv[fb_x + 1] if fb_x >= 0 else v_m)
        low, high = fv[af + AF_LOW], fv[af + AF_HIGH]
        if iv[a + A_EXCITATION] == 0:
            u_f = tdf2_update(fv, c0, c0 + order + 1, sv, iv[a + A_Z], order, e, low * c - u_c, high * c - u_c)
            u_prev = u_f + u_c
        else:  # the excitation at the motor, within the limit with the rest (AxisLoop.sample)
            u_x = _doubles(iv[a + A_EXCITATION], n)[j] * c
            u_f = tdf2_update(fv, c0, c0 + order + 1, sv, iv[a + A_Z], order, e, low * c - u_c - u_x,
                              high * c - u_c - u_x)  # fmt: skip
            u_prev = u_f + u_c + u_x
        u = u_prev / c
        ctrl[iv[a + A_MOTOR]] = u
    else:
        u_f = u_c = u = u_prev = 0.0
    sv[ax + AX_U_PREV] = u_prev
    _doubles(iv[a + A_COL_V], n)[j] = v
    _doubles(iv[a + A_COL_VD], n)[j] = v_d
    _doubles(iv[a + A_COL_VR], n)[j] = v_r
    if iv[a + A_ANGLE_QPOS] >= 0:
        _doubles(iv[a + A_COL_ANGLE], n)[j] = qpos[iv[a + A_ANGLE_QPOS]]
    _doubles(iv[a + A_COL_UF], n)[j] = u_f / c
    _doubles(iv[a + A_COL_UC], n)[j] = u_c / c
    _doubles(iv[a + A_COL_FR], n)[j] = sv[ax + AX_FRICTION_NOW]
    if not (-RATE_LIMIT <= v <= RATE_LIMIT):
        sv[X_STATUS] = STATUS_RATE
        sv[X_STATUS_VALUE] = v
        return False
    if not (-TORQUE_LIMIT <= u <= TORQUE_LIMIT):
        sv[X_STATUS] = STATUS_TORQUE
        sv[X_STATUS_VALUE] = u
        return False
    return True


@njit(**JIT_OPTIONS)
def control_kernel(data, iv, fv, sv):
    """``mjcb_control`` of :class:`turret_stab.loop.ClosedLoop`: hull drives, then the axes' samples."""
    if sv[X_STATUS] != STATUS_OK:
        return
    time = _doubles(data + iv[I_TIME_OFFSET], 1)[0]
    qvel, qpos = _doubles(iv[I_QVEL], iv[I_NV]), _doubles(iv[I_QPOS], iv[I_NQ])
    ctrl, sensors = _doubles(iv[I_CTRL], iv[I_NU]), _doubles(iv[I_SENSOR], iv[I_NSENSOR])
    steps_per_block = iv[I_STEPS_PER_BLOCK]
    step = int(time * fv[F_INV_TIMESTEP] + STEP_ROUNDING)
    i = step % steps_per_block
    commands = _doubles(iv[I_COMMANDS], steps_per_block + 1)
    ctrl[iv[I_HULL_ACT]] = fv[F_HULL_GAIN] * (commands[i + 1] - qvel[iv[I_HULL_DOF]])
    vehicle, at = iv[I_VEHICLE], iv[I_VEHICLE_AT]
    if vehicle == VEHICLE_TERRAIN:  # the road forces of this step, one per station
        first, width = iv[at + V_FIRST], iv[at + V_WIDTH]
        road = _doubles(iv[at + V_BLOCK], (steps_per_block + 1) * width)
        length = _doubles(iv[at + V_TEN_LENGTH], iv[at + V_NTENDON])
        velocity = _doubles(iv[at + V_TEN_VELOCITY], iv[at + V_NTENDON])
        tendon, p = iv[at + V_TENDON], iv[at + V_SUSPENSION]
        spring, damper, lift_off = fv[p], fv[p + 1], iv[at + V_LIFT_OFF] != 0
        base = i * width
        pulling = 0.0
        for c in range(width):  # VehicleLoop.drive: a station's net force never pulls with lift-off
            force = road[base + c]
            hold = spring * length[tendon + c] + damper * velocity[tendon + c]
            if force < hold:
                pulling += 1.0
                if lift_off:
                    force = hold
            ctrl[first + c] = force
        sv[iv[at + V_LIFTED]] = pulling
    elif vehicle == VEHICLE_PRESCRIBED:  # deadbeat drives of bounce, pitch and roll, gravity fed forward
        bias = _doubles(iv[I_BIAS], iv[I_NV])
        rates = _doubles(iv[at + V_BLOCK], 3 * (steps_per_block + 1))
        c = 3 * (i + 1)
        for q in range(3):
            dof = iv[at + V_DOFS + q]
            ctrl[iv[at + V_DRIVES + q]] = fv[iv[at + V_GAINS] + q] * (rates[c + q] - qvel[dof]) + bias[dof]
    k = step // iv[I_STEPS_PER_CONTROL]
    last = int(sv[X_LAST_SAMPLE])
    if k == last or k >= iv[I_N_SAMPLES]:
        return
    if k < last:
        sv[X_STATUS] = STATUS_RESET
        sv[X_STATUS_K] = last
        return
    sv[X_LAST_SAMPLE] = k
    j = k % iv[I_BLOCK_SAMPLES]
    for axis in range(iv[I_N_AXES]):
        if not _sample_axis(iv, fv, sv, iv[I_HEADER + axis], k, j, qvel, qpos, ctrl, sensors):
            sv[X_STATUS_AXIS] = axis
            sv[X_STATUS_K] = k
            return
    _doubles(iv[I_HULL_ANGLE], iv[I_BLOCK_SAMPLES])[j] = qpos[iv[I_HULL_QPOS]]
    if vehicle != VEHICLE_NONE:  # the vehicle's columns (VehicleLoop.record)
        n = iv[I_BLOCK_SAMPLES]
        r = at + V_RECORDED
        for _ in range(iv[at + V_N_RECORDED]):
            source, index, column = iv[r], iv[r + 1], iv[r + 2]
            if source == 0:
                value = qvel[index]
            elif source == 1:
                value = _doubles(iv[I_QACC], iv[I_NV])[index]
            elif source == 2:
                value = _doubles(iv[I_XMAT], iv[I_NXMAT])[index]
            elif source == 3:
                value = sensors[index]
            else:
                value = qpos[index]
            _doubles(column, n)[j] = value
            r += 3
        _doubles(iv[at + V_COL_LIFTED], n)[j] = sv[iv[at + V_LIFTED]]


@njit(**JIT_OPTIONS)
def passive_kernel(data, iv, fv, sv):
    """``mjcb_passive``: each axis's friction ``-Fr(v_r)`` at its DOF, then the gun's equilibrator."""
    if sv[X_STATUS] != STATUS_OK:
        return
    qvel, qfrc = _doubles(iv[I_QVEL], iv[I_NV]), _doubles(iv[I_QFRC], iv[I_NV])
    for axis in range(iv[I_N_AXES]):
        a = iv[I_HEADER + axis]
        kind, dof, ax = iv[a + A_FRICTION], iv[a + A_DOF], iv[a + A_STATE]
        if kind == 1:
            p = iv[a + A_FRICTION_P]
            f = paper_friction(fv[p], fv[p + 1], fv[p + 2], fv[p + 3], qvel[dof])
            qfrc[dof] = qfrc[dof] - f
            sv[ax + AX_FRICTION_NOW] = f
        elif kind == 2:
            time = _doubles(data + iv[I_TIME_OFFSET], 1)[0]
            p, x = iv[a + A_FRICTION_P], iv[a + A_FRICTION_X]
            f = lugre_friction(fv[p : p + 6], sv[x : x + 3], qvel[dof], time)
            qfrc[dof] = qfrc[dof] - f
            sv[ax + AX_FRICTION_NOW] = f
        elif kind == 3:
            constraint, damper = _doubles(iv[I_CONSTRAINT], iv[I_NV]), _doubles(iv[I_DAMPER], iv[I_NV])
            sv[ax + AX_FRICTION_NOW] = -(constraint[dof] + damper[dof])
        rotor = iv[a + A_ROTOR_DOF]
        if rotor >= 0:  # the compliant drive's shaft (AxisLoop.shaft)
            qpos = _doubles(iv[I_QPOS], iv[I_NQ])
            p = iv[a + A_SHAFT]
            stiffness, damping, half = fv[p], fv[p + 1], fv[p + 2]
            twist = qpos[iv[a + A_ROTOR_QPOS]] - qpos[iv[a + A_LOAD_QPOS]]
            t = shaft_torque(twist, qvel[rotor] - qvel[dof], stiffness, damping, half)
            qfrc[rotor] = qfrc[rotor] - t
            qfrc[dof] = qfrc[dof] + t
    if iv[I_EQUILIBRATOR] >= 0:
        e = iv[I_EQUILIBRATOR]
        dof, qpos_el = iv[e], iv[e + 1]
        qfrc[dof] = qfrc[dof] + fv[F_MOMENT] * cos(_doubles(iv[I_QPOS], iv[I_NQ])[qpos_el])


ENTRY = types.void(types.intp, types.intp, types.intp, types.intp, types.intp, types.intp, types.intp)
"""(mjData*, ints*, n_ints, floats*, n_floats, state*, n_state): the cached entry points' signature."""


@cfunc(ENTRY, **JIT_OPTIONS)
def control_entry(data, ints, n_ints, floats, n_floats, state, n_state):
    control_kernel(data, carray(_as_pointer(ints), n_ints, np.int64), _doubles(floats, n_floats),
                   _doubles(state, n_state))  # fmt: skip


@cfunc(ENTRY, **JIT_OPTIONS)
def passive_entry(data, ints, n_ints, floats, n_floats, state, n_state):
    passive_kernel(data, carray(_as_pointer(ints), n_ints, np.int64), _doubles(floats, n_floats),
                   _doubles(state, n_state))  # fmt: skip


def _raise_status(state: np.ndarray, loop) -> None:
    """The :class:`SimulationError` the Python backend raises for a status the kernel set."""
    status = int(state[X_STATUS])
    period = loop.scenario.sim.period
    if status == STATUS_RESET:
        raise _reset_error(state[X_STATUS_K] * period)
    axis = loop.axes[int(state[X_STATUS_AXIS])]
    label = "" if len(loop.axes) == 1 else f"{axis.spec.name}/"
    time, value = state[X_STATUS_K] * period, float(state[X_STATUS_VALUE])
    if status == STATUS_RATE:
        raise _divergence(time, f"{label}rate/v", value, RATE_LIMIT, "rad/s")
    if status == STATUS_SECANT:
        raise _divergence(time, "elevation/angle", value, SECANT_LIMIT, "rad")
    raise _divergence(time, f"{label}control/u", value, TORQUE_LIMIT, "N m")


_TIME_OFFSET: list[int] = []
SENTINELS = (1234.5678125, -8765.4321875)
"""Exact binary values written into ``d.time`` to find its place in the mjData struct."""


def time_offset(d: mujoco.MjData) -> int:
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


def _wrapper(entry):
    """A ``void(const mjModel*, mjData*)`` cfunc that calls the cached ``entry`` with the installed run's
    arrays from :data:`TABLE`, after checking that MuJoCo called it with that run's ``MjData``."""
    table, call = TABLE.ctypes.data, entry.ctypes

    @cfunc(types.void(types.intp, types.intp), nogil=True)
    def callback(model, data):
        t = carray(_as_pointer(table), T_SIZE, np.int64)
        if t[T_DATA] == 0 or data != t[T_DATA]:
            t[T_FOREIGN] += 1
            return
        call(data, t[T_INTS], t[T_NINTS], t[T_FLOATS], t[T_NFLOATS], t[T_STATE], t[T_NSTATE])

    return callback


@functools.cache
def callbacks() -> tuple:
    """The process's (passive, control) ``cfunc`` s around :data:`TABLE` (compiled at the first call)."""
    return _wrapper(passive_entry), _wrapper(control_entry)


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


class _Arrays:
    """The growing ints, floats and state of one run, with the arrays whose addresses they hold."""

    def __init__(self) -> None:
        self.ints: list[int] = [0] * I_HEADER
        self.floats: list[float] = [0.0] * F_HEADER
        self.state: list[float] = [0.0] * X_HEADER
        self.kept: list[np.ndarray] = []

    def address(self, array: np.ndarray, size: int | None = None) -> int:
        """Address of a C-contiguous float64 array of at least ``size`` values, kept alive with the run."""
        if array.dtype != np.float64 or not array.flags.c_contiguous or (size is not None and array.size < size):
            raise RuntimeError(f"compiled backend: unusable array ({array.dtype}, shape {array.shape})")
        self.kept.append(array)
        return array.ctypes.data

    @staticmethod
    def index(value: int, size: int, what: str) -> int:
        """``value`` if it indexes an array of ``size``, else an error naming it."""
        if not 0 <= value < size:
            raise RuntimeError(f"compiled backend: {what} index {value} outside 0..{size - 1}")
        return int(value)

    def add_floats(self, values) -> int:
        start = len(self.floats)
        self.floats += [float(v) for v in values]
        return start

    def add_state(self, values) -> int:
        start = len(self.state)
        self.state += [float(v) for v in values]
        return start


class CompiledCallbacks:
    """A :class:`turret_stab.loop.ClosedLoop`'s callbacks on the compiled backend.

    Built from the loop's own components (their parameter and state lists are copied, so both
    backends start from the same values). ``passive`` and ``control`` are the ``cfunc`` s' ctypes
    pointers; install them with :meth:`active` entered inside
    :func:`turret_stab.model.installed_callbacks`, call :meth:`check` after each ``mj_step``.
    """

    def __init__(self, loop) -> None:
        self.loop = loop
        m, d = loop.model, loop.data
        arrays = _Arrays()
        ints = arrays.ints
        nv, nq, nu, nsensor = m.nv, m.nq, m.nu, m.nsensordata
        tm, sim = loop.turret, loop.scenario.sim
        for slot, size_slot, array in ((I_QVEL, I_NV, d.qvel), (I_QPOS, I_NQ, d.qpos), (I_CTRL, I_NU, d.ctrl),
                                       (I_SENSOR, I_NSENSOR, d.sensordata), (I_XMAT, I_NXMAT, d.xmat)):  # fmt: skip
            ints[slot], ints[size_slot] = arrays.address(array), array.size
        for slot, array in ((I_QFRC, d.qfrc_passive), (I_CONSTRAINT, d.qfrc_constraint), (I_DAMPER, d.qfrc_damper),
                            (I_QACC, d.qacc), (I_BIAS, d.qfrc_bias)):  # fmt: skip
            ints[slot] = arrays.address(array, nv)
        ints[I_TIME_OFFSET] = time_offset(d)
        ints[I_HULL_ACT] = arrays.index(tm.hull_actuator, nu, "hull actuator")
        ints[I_HULL_DOF] = arrays.index(tm.hull_dof, nv, "hull DOF")
        ints[I_HULL_QPOS] = arrays.index(tm.hull_qpos, nq, "hull qpos")
        ints[I_STEPS_PER_BLOCK] = loop.steps_per_block
        ints[I_STEPS_PER_CONTROL] = sim.steps_per_control
        ints[I_N_SAMPLES] = loop.n_samples
        ints[I_BLOCK_SAMPLES] = n = loop.block_samples
        ints[I_COMMANDS] = arrays.address(loop.command_block, loop.steps_per_block + 1)
        ints[I_HULL_ANGLE] = arrays.address(loop.block.hull_angle, n)
        ints[I_N_AXES] = len(loop.axes)
        arrays.floats[F_INV_TIMESTEP] = 1.0 / sim.timestep
        arrays.floats[F_HULL_GAIN] = loop.hull_gain
        arrays.state[X_LAST_SAMPLE] = -1.0
        ints += [0] * len(loop.axes)  # the axes' record offsets
        self._copied_back: list[tuple[list, int]] = []  # (a component's Python state list, its offset in state)
        self._axis_state: list[tuple] = []  # (AxisLoop, offset of its state)
        for number, axis in enumerate(loop.axes):
            ints[I_HEADER + number] = self._add_axis(arrays, axis, nv, nq, nu, nsensor, n)
        ints[I_EQUILIBRATOR] = -1
        ints[I_VEHICLE] = VEHICLE_NONE
        if loop.vehicle is not None:
            self._add_vehicle(arrays, loop.vehicle, n)
        self.ints = np.array(ints, dtype=np.int64)
        self.floats = np.array(arrays.floats, dtype=np.float64)
        self.state = np.array(arrays.state, dtype=np.float64)
        self._kept = arrays.kept
        passive, control = callbacks()
        self.passive, self.control = passive.ctypes, control.ctypes

    def _add_axis(self, arrays: _Arrays, axis, nv: int, nq: int, nu: int, nsensor: int, n: int) -> int:
        am, spec, block = axis.model, axis.spec, axis.block
        record = len(arrays.ints)
        r = [0] * (A_OBS + 1)
        r[A_DOF] = arrays.index(am.dof, nv, f"{spec.name} DOF")
        r[A_MOTOR] = arrays.index(am.motor, nu, f"{spec.name} motor")
        r[A_GYRO] = arrays.index(axis.gyro, nsensor, f"{spec.name} gyro")
        r[A_SECANT_QPOS] = arrays.index(axis.secant_qpos, nq, "elevation qpos") if axis.secant_qpos >= 0 else -1
        r[A_BASE] = arrays.index(am.base, nsensor, f"{spec.name} base gyro")
        r[A_RATE] = arrays.index(am.rate, nsensor, f"{spec.name} rate sensor")
        r[A_ANGLE_QPOS] = arrays.index(axis.angle_qpos, nq, f"{spec.name} qpos") if axis.angle_qpos >= 0 else -1
        r[A_FRICTION] = kind = FRICTION_KINDS[type(spec.friction)]
        r[A_STATE] = arrays.add_state([0.0, axis.friction_now])
        if kind == 1:
            f = spec.friction
            r[A_FRICTION_P] = arrays.add_floats([f.coulomb, f.viscous, f.stribeck, f.stribeck_decay])
        elif kind == 2:
            torque = axis.friction_torque
            if not (isinstance(torque, partial) and torque.func is kernels.lugre_friction):
                raise RuntimeError("compiled backend: the LuGre friction's state was not found")
            p, x = torque.args
            r[A_FRICTION_P], r[A_FRICTION_X] = arrays.add_floats(p), arrays.add_state(x)
            self._copied_back.append((x, r[A_FRICTION_X]))
        controller = axis.controller
        if controller is not None:
            r[A_CONTROLLER], r[A_ORDER] = 1, controller.order
            r[A_COEFFS] = arrays.add_floats(controller.coefficients)
            r[A_Z] = arrays.add_state(controller.z)
            self._copied_back.append((controller.z, r[A_Z]))
        low, high = axis.torque_limits
        r[A_FLOATS] = arrays.add_floats([axis.gyro_sign, am.base_sign, axis.sign_width, low, high, axis.gyro_alpha])
        r[A_ROTOR_DOF] = r[A_ROTOR_QPOS] = -1
        r[A_LOAD_QPOS] = arrays.index(am.qpos, nq, f"{spec.name} qpos")
        if axis.shaft is not None:
            drive = spec.drive
            r[A_ROTOR_DOF] = arrays.index(am.rotor_dof, nv, f"{spec.name} rotor DOF")
            r[A_ROTOR_QPOS] = arrays.index(am.rotor_qpos, nq, f"{spec.name} rotor qpos")
            r[A_SHAFT] = arrays.add_floats([drive.stiffness, drive.damping, 0.5 * drive.backlash])
        r[A_GYRO_FILTERED] = int(spec.sensors.gyro_bandwidth > 0.0)
        r[A_GYRO_DELAY] = axis.gyro_delay
        r[A_EXCITATION] = arrays.address(axis.excitation, n) if axis.excitation is not None else 0
        r[A_GYRO_STATE] = arrays.add_state(axis.gyro_state)
        r[A_GYRO_LINE] = arrays.add_state(axis.gyro_line)
        self._copied_back.append((axis.gyro_state, r[A_GYRO_STATE]))
        self._copied_back.append((axis.gyro_line, r[A_GYRO_LINE]))
        r[A_COMP_SIGNED] = int(bool(axis.compensation_signed))
        r[A_SIGN_MODE] = axis.sign_mode
        r[A_N_OBS] = len(axis.observers)
        columns = (A_COL_V, A_COL_VD, A_COL_VR, A_COL_ANGLE, A_COL_UF, A_COL_UC, A_COL_FR)
        for slot, name in zip(columns, SAMPLED_COLUMNS, strict=True):
            r[slot] = arrays.address(getattr(block, name), n)
        for slot, channel in zip((A_NOISE_V, A_NOISE_VD, A_NOISE_VR), CHANNELS, strict=True):
            r[slot] = arrays.address(axis.noise_block[channel], n)
        arrays.ints += r
        arrays.ints[record + A_OBS] = len(arrays.ints)
        offsets = {}
        for obs, rate_ok in zip(axis.observers, (type(o).provides_rate for o in spec.observers), strict=True):
            p0, x0 = arrays.add_floats(obs.p), arrays.add_state(obs.x)
            offsets[id(obs)] = x0
            self._copied_back.append((obs.x, x0))
            est = arrays.address(block.estimate[obs.name], n)
            rate = arrays.address(block.rate_estimate[obs.name], n) if rate_ok else 0
            arrays.ints += [OBSERVER_KINDS[type(obs)], p0, len(obs.p), x0, len(obs.x), est, rate]  # O_SIZE entries
        arrays.ints[record + A_COMP_X] = offsets[id(axis.compensated)] if axis.compensated is not None else -1
        arrays.ints[record + A_FEEDBACK_X] = offsets[id(axis.fed_back)] if axis.fed_back is not None else -1
        self._axis_state.append((axis, r[A_STATE]))
        return record

    def _add_vehicle(self, arrays: _Arrays, vehicle, n: int) -> None:
        m, d = self.loop.model, self.loop.data
        ints = arrays.ints
        at = len(ints)
        v = [0] * V_RECORDED
        steps = self.loop.steps_per_block + 1
        if vehicle.terrain:
            ints[I_VEHICLE] = VEHICLE_TERRAIN
            v[V_BLOCK] = arrays.address(vehicle.road_block, steps * vehicle.road_width)
            v[V_FIRST], v[V_WIDTH] = vehicle.road_first, vehicle.road_width
            if not (vehicle.road_first >= 0 and vehicle.road_first + vehicle.road_width <= m.nu):
                raise RuntimeError("compiled backend: road actuators outside ctrl")
            tendon = vehicle.station_tendons[0]
            if not (tendon >= 0 and tendon + vehicle.road_width <= m.ntendon):
                raise RuntimeError("compiled backend: station tendons outside the model's tendons")
            v[V_TEN_LENGTH], v[V_TEN_VELOCITY] = arrays.address(d.ten_length), arrays.address(d.ten_velocity)
            v[V_NTENDON], v[V_TENDON] = m.ntendon, tendon
            spec = vehicle.vehicle_spec
            v[V_SUSPENSION] = arrays.add_floats([spec.spring, spec.damper])
            v[V_LIFT_OFF] = int(bool(spec.lift_off))
        else:
            ints[I_VEHICLE] = VEHICLE_PRESCRIBED
            v[V_BLOCK] = arrays.address(vehicle.vehicle_block, 3 * steps)
            for q, (dof, drive) in enumerate(zip(self.loop.turret.vehicle_dofs, self.loop.turret.vehicle_drives,
                                                 strict=True)):  # fmt: skip
                v[V_DOFS + q] = arrays.index(dof, m.nv, "vehicle DOF")
                v[V_DRIVES + q] = arrays.index(drive, m.nu, "vehicle drive")
            v[V_GAINS] = arrays.add_floats(vehicle.drive_gains)
        block = self.loop.block.vehicle
        v[V_LIFTED] = arrays.add_state(vehicle.lifted)
        self._copied_back.append((vehicle.lifted, v[V_LIFTED]))
        v[V_COL_LIFTED] = arrays.address(block[LIFTED_COLUMN], n)
        v[V_N_RECORDED] = len(vehicle.recorded)
        for (source, index), name in zip(vehicle.recorded, RECORDED_COLUMNS, strict=True):
            size = getattr(d, source).size
            v += [SOURCES.index(source), arrays.index(index, size, source), arrays.address(block[name], n)]
        ints += v
        ints[I_VEHICLE_AT] = at
        if vehicle.equilibrator_moment is not None:
            dof, qpos = vehicle.equilibrator_joint
            ints[I_EQUILIBRATOR] = len(ints)
            ints += [arrays.index(dof, m.nv, "elevation DOF"), arrays.index(qpos, m.nq, "elevation qpos")]
            arrays.floats[F_MOMENT] = vehicle.equilibrator_moment

    @contextmanager
    def active(self) -> Iterator[None]:
        """Point :data:`TABLE` at this run for the block (the callbacks must be installed around it)."""
        TABLE[T_INTS], TABLE[T_NINTS] = self.ints.ctypes.data, self.ints.size
        TABLE[T_FLOATS], TABLE[T_NFLOATS] = self.floats.ctypes.data, self.floats.size
        TABLE[T_STATE], TABLE[T_NSTATE] = self.state.ctypes.data, self.state.size
        TABLE[T_FOREIGN] = 0
        TABLE[T_DATA] = self.loop.data._address
        try:
            yield
        finally:
            TABLE[T_DATA] = 0
            self.sync()

    def sync(self) -> None:
        """Copy the kernels' state back into the Python components (observers, controllers, LuGre)."""
        for values, start in self._copied_back:
            values[:] = self.state[start : start + len(values)].tolist()
        for axis, start in self._axis_state:
            axis.friction_now = float(self.state[start + AX_FRICTION_NOW])

    def check(self) -> None:
        """Raise what the Python backend would have raised during the last ``mj_step``."""
        if TABLE[T_FOREIGN]:
            raise SimulationError(
                f"the compiled callbacks were called {int(TABLE[T_FOREIGN])} times with another MjData than the "
                "run's (MuJoCo's callbacks are one per process)",
                time=self.loop.data.time,
                signal="callbacks",
            )
        if self.state[X_STATUS] != STATUS_OK:
            _raise_status(self.state, self.loop)


numba.config.CACHE_DIR = _users_cache_dir  # the locators of this module's functions are made
