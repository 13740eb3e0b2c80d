"""The compiled backend: the loop's two MuJoCo callbacks as numba ``cfunc`` s, from the same equations.

Imported only when the compiled backend is asked for (``[sim] backend = "compiled"``, or ``"auto"``
with numba installed: ``pip install "turret-stab[fast]"``).

One source: the equations are :mod:`turret_stab.kernels`' plain functions. Here each is given to
``numba.njit`` as a new function object with the *same code object* and a namespace in which the
kernels it calls are their compiled versions, so numba compiles exactly what the Python backend
runs. The glue below (:func:`control_kernel`, :func:`passive_kernel`) does what
:class:`turret_stab.loop.ClosedLoop`'s callbacks do, in the same order: read the sensors, add the
noise, update the observers, the controller and the compensation, write the block's columns.

What the callbacks read: the run's plan (:class:`turret_stab.plan.RunPlan`), named and typed records
(``run.qvel``, ``axis.dof``, ``obs.kind``: numpy structured dtypes, read by field in numba), built once
per run from the loop. The two ``cfunc`` s are compiled once per process around the address of a small
table (:data:`TABLE`, allocated once and never freed); a run writes into it the address of its ``MjData``
and of its :data:`~turret_stab.plan.RUN` record, kept alive by the :class:`CompiledCallbacks` for as long
as they are installed. Each callback first checks that it was called with that ``MjData``; every index is
checked against its array's size when the plan is built. The kernels are cached on disk (``cache=True``,
in a folder that :func:`turret_stab.jitcache.load` locks and checks); the two small wrappers compile in
every process (under a second), so a study's worker compiles once. Import it through
:func:`~turret_stab.jitcache.load`.

The callbacks cannot raise: a divergence, a reset by MuJoCo or a call with another ``MjData`` sets
the run's status and the callbacks do nothing more; :meth:`CompiledCallbacks.check` raises the
same :class:`~turret_stab.errors.SimulationError` as the Python backend after the ``mj_step`` call.
"""

from __future__ import annotations

import functools
import types as pytypes
from collections.abc import Iterator
from contextlib import contextmanager
from math import cos

import numba
import numpy as np
from numba import carray, cfunc, njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from . import jitcache, kernels
from .errors import SimulationError
from .jitcache import cache_dir
from .plan import (
    AXIS,
    DRIVE,
    FRICTION_LUGRE,
    FRICTION_MUJOCO,
    FRICTION_PAPER,
    OBSERVER,
    RATE_LIMIT,
    RECORDED,
    RUN,
    SECANT_MIN_COS,
    STATUS_OK,
    STATUS_RATE,
    STATUS_RESET,
    STATUS_SECANT,
    STATUS_TORQUE,
    STEP_ROUNDING,
    TORQUE_LIMIT,
    VEHICLE,
    VEHICLE_NONE,
    VEHICLE_TERRAIN,
    RunPlan,
    raise_status,
)
from .plan import FRICTION_KINDS as FRICTION_KINDS  # (re-exported: the dispatch's registry)
from .plan import OBSERVER_KINDS as OBSERVER_KINDS
from .plan import _Arrays as _Arrays
from .plan import time_offset as time_offset
from .plan import unsupported as unsupported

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


def _compile_kernels(signatures: dict, inline: tuple[str, ...] = ()) -> dict:
    """The kernels named in ``signatures`` (callees before callers), compiled: each the same code object, resolving
    its callees among them. A kernel with a signature compiles (or loads) at import, before
    :func:`turret_stab.jitcache.load` writes the cache's manifest (one compiled at its first call after that would
    add files that the next process takes for a damaged cache); one without, when the callbacks that call it
    compile. Those named in ``inline`` are inlined into their callers."""
    namespace = dict(vars(kernels))
    for name, signature in signatures.items():
        f = getattr(kernels, name)
        copy = pytypes.FunctionType(f.__code__, namespace, name, f.__defaults__, f.__closure__)
        copy.__qualname__ = f.__qualname__
        options = {**JIT_OPTIONS, **({"inline": "always"} if name in inline else {})}
        namespace[name] = njit(signature, **options)(copy) if signature is not None else njit(**options)(copy)
    return {name: namespace[name] for name in signatures}


_KERNELS = _compile_kernels(dict.fromkeys(KERNEL_ORDER))
paper_friction = _KERNELS["paper_friction"]
lugre_friction = _KERNELS["lugre_friction"]
tdf2_update = _KERNELS["tdf2_update"]
shaft_torque = _KERNELS["shaft_torque"]
compensation_sign = _KERNELS["compensation_sign"]
compensation_torque = _KERNELS["compensation_torque"]
observer_update = _KERNELS["observer_update"]

RUN_T, AXIS_T, OBSERVER_T, VEHICLE_T, DRIVE_T, RECORDED_T = (
    numba.from_dtype(d) for d in (RUN, AXIS, OBSERVER, VEHICLE, DRIVE, RECORDED)
)
"""The plan's record types (:mod:`turret_stab.plan`) as numba sees them."""

PROCESS = np.dtype([("data", np.int64), ("run", np.int64), ("foreign", np.int64)], align=True)
"""The process's table: the installed run's MjData and RUN record (0 when none is installed), and the calls
made with another MjData."""
PROCESS_T = numba.from_dtype(PROCESS)
T_DATA, T_RUN, T_FOREIGN = PROCESS.names
TABLE = np.zeros(1, PROCESS)
"""The process's table (one :data:`PROCESS` record, allocated once: the callbacks are compiled around it)."""


@intrinsic
def _as_pointer(typingctx, address):
    """An integer address as a ``void*``."""
    sig = types.voidptr(address)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], cgutils.voidptr_t)

    return sig, codegen


@intrinsic
def _records(typingctx, address, record):
    """An integer address as a pointer to records of numba type ``record`` (read with ``carray(p, n)``)."""
    sig = types.CPointer(record.instance_type)(address, record)

    def codegen(context, builder, signature, args):
        return builder.inttoptr(args[0], context.get_value_type(signature.return_type))

    return sig, codegen


_F, _V, _I, _M = types.float64, types.float64[:], types.int64[:], types.float64[:, :]
_ROAD = _compile_kernels(
    {
        "_segment": types.int64(_V, types.int64, _F, types.int64),
        "road_forces": types.void(_V, _F, _V, _I, _V, _M, _M, _M, _F, _F, _F, _V, _V),
    }
)
road_forces = _ROAD["road_forces"]
"""The road's station forces of a block (:func:`turret_stab.kernels.road_forces`), compiled at import."""

_C, _EIGHT = types.float64[::1], types.UniTuple(_F, 8)  # (contiguous: the loops vectorize)
_MOMENTS = _compile_kernels({
    "_values8": _EIGHT(_C, types.int64),
    "_products8": _EIGHT(_C, types.int64, _F, _C, _F),
    "_add8": _EIGHT(_EIGHT, _EIGHT),
    "_pairwise": _F(_C, types.int64, types.int64, _F, _C, _F, types.boolean),
    "_chunked": _F(_C, types.int64, types.int64, _F, _C, _F, types.boolean, types.int64),
    "pairwise_sum": _F(_C, types.int64, types.int64, types.int64),
    "pairwise_squares": _F(_C, _F, types.int64, types.int64, types.int64),
    "pairwise_products": _F(_C, _F, _C, _F, types.int64, types.int64, types.int64),
    "_has_nan": types.boolean(_C),
    "_extremes": types.UniTuple(_F, 2)(_C),
    "block_moments": types.UniTuple(_F, 4)(_C, types.int64),
}, inline=("_values8", "_products8", "_add8"))  # fmt: skip
pairwise_sum, pairwise_squares = _MOMENTS["pairwise_sum"], _MOMENTS["pairwise_squares"]
pairwise_products, block_moments = _MOMENTS["pairwise_products"], _MOMENTS["block_moments"]
"""The metrics' reductions of a block (:func:`turret_stab.kernels.block_moments` etc.), compiled at import
like :data:`road_forces`; numpy's own arithmetic to the bit."""


@njit(**JIT_OPTIONS)
def _doubles(address, n):
    return carray(_as_pointer(address), n, np.float64)


@njit(**JIT_OPTIONS)
def _sample_axis(run, params, state, ax, k, j, qpos, ctrl, sensors):
    """One control sample of axis record ``ax`` (ClosedLoop's ``AxisLoop.sample``); False if it diverged."""
    n = run.block_samples
    if ax.secant_qpos >= 0:  # the gun reference: u_motor = u / cos(el)
        c = cos(qpos[ax.secant_qpos])
        if not c >= SECANT_MIN_COS:
            run.status = STATUS_SECANT
            run.status_value = qpos[ax.secant_qpos]
            return False
    else:
        c = 1.0
    v = ax.gyro_sign * sensors[ax.gyro]
    v_r = sensors[ax.rate]
    v_m = v + _doubles(ax.noise_turret_gyro, n)[j]
    if ax.gyro_filtered != 0:  # the gyro's low-pass, then its transport delay (AxisLoop.sample)
        g = ax.gyro_state
        state[g] = state[g] + ax.gyro_alpha * (v_m - state[g])
        v_m = state[g]
    delay = ax.gyro_delay
    if delay > 0:
        g, line = ax.gyro_state, ax.gyro_line
        slot = int(state[g + 1])
        v_m, state[line + slot] = state[line + slot], v_m
        state[g + 1] = slot + 1 if slot + 1 < delay else 0
    v_rm = v_r + _doubles(ax.noise_relative_rate, n)[j]
    v_d = ax.base_sign * sensors[ax.base]
    s = compensation_sign(ax.sign_mode, v_rm, ax.sign_width, v_d + _doubles(ax.noise_hull_gyro, n)[j])
    u_prev = ax.u_prev
    observers = carray(_records(ax.observers, OBSERVER_T), ax.n_observers)
    for q in range(ax.n_observers):
        o = observers[q]
        x0 = o.x
        observer_update(o.kind, params[o.p : o.p + o.np], state[x0 : x0 + o.nx], u_prev, v_m, s)
        _doubles(o.estimate, n)[j] = state[x0]
        if o.rate_estimate != 0:
            _doubles(o.rate_estimate, n)[j] = state[x0 + 1]
    if ax.controller != 0:
        comp_x, fb_x = ax.comp_x, ax.feedback_x
        u_c = compensation_torque(state[comp_x], s, ax.comp_signed != 0) if comp_x >= 0 else 0.0
        order, c0 = ax.order, ax.coeffs
        e = -(state[fb_x + 1] if fb_x >= 0 else v_m)
        low, high = ax.low, ax.high
        if ax.excitation == 0:
            u_f = tdf2_update(params, c0, c0 + order + 1, state, ax.z, order, e, low * c - u_c, high * c - u_c)
            u_prev = u_f + u_c
        else:  # the excitation at the motor, within the limit with the rest (AxisLoop.sample)
            u_x = _doubles(ax.excitation, n)[j] * c
            u_f = tdf2_update(params, c0, c0 + order + 1, state, ax.z, order, e, low * c - u_c - u_x,
                              high * c - u_c - u_x)  # fmt: skip
            u_prev = u_f + u_c + u_x
        u = u_prev / c
        ctrl[ax.motor] = u
    else:
        u_f = u_c = u = u_prev = 0.0
    ax.u_prev = u_prev
    _doubles(ax.col_rate, n)[j] = v
    _doubles(ax.col_hull_rate, n)[j] = v_d
    _doubles(ax.col_relative_rate, n)[j] = v_r
    if ax.angle_qpos >= 0:
        _doubles(ax.col_angle, n)[j] = qpos[ax.angle_qpos]
    _doubles(ax.col_feedback, n)[j] = u_f / c
    _doubles(ax.col_compensation, n)[j] = u_c / c
    _doubles(ax.col_friction, n)[j] = ax.friction_now
    if not (-RATE_LIMIT <= v <= RATE_LIMIT):
        run.status = STATUS_RATE
        run.status_value = v
        return False
    if not (-TORQUE_LIMIT <= u <= TORQUE_LIMIT):
        run.status = STATUS_TORQUE
        run.status_value = u
        return False
    return True


@njit(**JIT_OPTIONS)
def _drive_vehicle(run, i, qvel, ctrl):
    """The vehicle's part of ``mjcb_control`` at step ``i`` of the block (``VehicleLoop.drive``)."""
    veh = carray(_records(run.vehicle_at, VEHICLE_T), 1)[0]
    steps_per_block = run.steps_per_block
    if run.vehicle == VEHICLE_TERRAIN:  # the road forces of this step, one per station
        first, width = veh.first, veh.width
        road = _doubles(veh.block, (steps_per_block + 1) * width)
        length = _doubles(run.ten_length, run.ntendon)
        velocity = _doubles(run.ten_velocity, run.ntendon)
        tendon = veh.tendon
        spring, damper, lift_off = veh.spring, veh.damper, veh.lift_off != 0
        base = i * width
        pulling = 0.0
        for c in range(width):  # a station's net force never pulls with lift-off
            force = road[base + c]
            hold = spring * length[tendon + c] + damper * velocity[tendon + c]
            if force < hold:
                pulling += 1.0
                if lift_off:
                    force = hold
            ctrl[first + c] = force
        veh.lifted = pulling
    else:  # deadbeat drives of bounce, pitch and roll, gravity fed forward
        bias = _doubles(run.qfrc_bias, run.nv)
        rates = _doubles(veh.block, 3 * (steps_per_block + 1))
        drives = carray(_records(veh.drives, DRIVE_T), 3)
        c = 3 * (i + 1)
        for q in range(3):
            drive = drives[q]
            dof = drive.dof
            ctrl[drive.actuator] = drive.gain * (rates[c + q] - qvel[dof]) + bias[dof]


@njit(**JIT_OPTIONS)
def _record_vehicle(run, j, qvel, qpos, sensors):
    """The vehicle's columns of sample row ``j`` (``VehicleLoop.record``)."""
    veh = carray(_records(run.vehicle_at, VEHICLE_T), 1)[0]
    n = run.block_samples
    recorded = carray(_records(veh.recorded, RECORDED_T), veh.n_recorded)
    for q in range(veh.n_recorded):
        r = recorded[q]
        source, index = r.source, r.index
        if source == 0:
            value = qvel[index]
        elif source == 1:
            value = _doubles(run.qacc, run.nv)[index]
        elif source == 2:
            value = _doubles(run.xmat, run.nxmat)[index]
        elif source == 3:
            value = sensors[index]
        else:
            value = qpos[index]
        _doubles(r.column, n)[j] = value
    _doubles(veh.col_lifted, n)[j] = veh.lifted


@njit(**JIT_OPTIONS)
def _release(run, ctrl):
    """Every actuator's command set to 0 once the run has failed: the Python backend's exception ends ``mj_step``
    there, while MuJoCo steps the rest of the block here; left with the torque that diverged, those steps made
    MuJoCo warn, and its warning was quoted in this backend's error only."""
    for q in range(run.nu):
        ctrl[q] = 0.0


@njit(**JIT_OPTIONS)
def control_kernel(data, run):
    """``mjcb_control`` of :class:`turret_stab.loop.ClosedLoop`: hull drives, then the axes' samples."""
    if run.status != STATUS_OK:
        return
    time = _doubles(data + run.time_offset, 1)[0]
    qvel, qpos = _doubles(run.qvel, run.nv), _doubles(run.qpos, run.nq)
    ctrl, sensors = _doubles(run.ctrl, run.nu), _doubles(run.sensordata, run.nsensordata)
    steps_per_block = run.steps_per_block
    step = int(time * run.inv_timestep + STEP_ROUNDING)
    i = step % steps_per_block
    commands = _doubles(run.commands, steps_per_block + 1)
    ctrl[run.hull_actuator] = run.hull_gain * (commands[i + 1] - qvel[run.hull_dof])
    if run.vehicle != VEHICLE_NONE:
        _drive_vehicle(run, i, qvel, ctrl)
    k = step // run.steps_per_control
    last = run.last_sample
    if k == last or k >= run.n_samples:
        return
    if k < last:
        run.status = STATUS_RESET
        run.status_k = last
        _release(run, ctrl)
        return
    run.last_sample = k
    j = k % run.block_samples
    params, state = _doubles(run.params, run.n_params), _doubles(run.state, run.n_state)
    axes = carray(_records(run.axes, AXIS_T), run.n_axes)
    for a in range(run.n_axes):
        if not _sample_axis(run, params, state, axes[a], k, j, qpos, ctrl, sensors):
            run.status_axis = a
            run.status_k = k
            _release(run, ctrl)
            return
    _doubles(run.hull_angle, run.block_samples)[j] = qpos[run.hull_qpos]
    if run.vehicle != VEHICLE_NONE:
        _record_vehicle(run, j, qvel, qpos, sensors)


@njit(**JIT_OPTIONS)
def passive_kernel(data, run):
    """``mjcb_passive``: each axis's friction ``-Fr(v_r)`` at its DOF, then the gun's equilibrator."""
    if run.status != STATUS_OK:
        return
    qvel, qfrc = _doubles(run.qvel, run.nv), _doubles(run.qfrc_passive, run.nv)
    axes = carray(_records(run.axes, AXIS_T), run.n_axes)
    for a in range(run.n_axes):
        ax = axes[a]
        kind, dof = ax.friction, ax.dof
        if kind == FRICTION_PAPER:
            f = paper_friction(ax.coulomb, ax.viscous, ax.stribeck, ax.stribeck_decay, qvel[dof])
            qfrc[dof] = qfrc[dof] - f
            ax.friction_now = f
        elif kind == FRICTION_LUGRE:
            time = _doubles(data + run.time_offset, 1)[0]
            params, state = _doubles(run.params, run.n_params), _doubles(run.state, run.n_state)
            p, x = ax.friction_p, ax.friction_x
            f = lugre_friction(params[p : p + 6], state[x : x + 3], qvel[dof], time)
            qfrc[dof] = qfrc[dof] - f
            ax.friction_now = f
        elif kind == FRICTION_MUJOCO:
            constraint, damper = _doubles(run.qfrc_constraint, run.nv), _doubles(run.qfrc_damper, run.nv)
            ax.friction_now = -(constraint[dof] + damper[dof])
        rotor = ax.rotor_dof
        if rotor >= 0:  # the compliant drive's shaft (AxisLoop.shaft)
            qpos = _doubles(run.qpos, run.nq)
            twist = qpos[ax.rotor_qpos] - qpos[ax.load_qpos]
            t = shaft_torque(twist, qvel[rotor] - qvel[dof], ax.stiffness, ax.damping, ax.half_backlash)
            qfrc[rotor] = qfrc[rotor] - t
            qfrc[dof] = qfrc[dof] + t
    if run.equilibrator_dof >= 0:
        dof = run.equilibrator_dof
        qfrc[dof] = qfrc[dof] + run.equilibrator_moment * cos(_doubles(run.qpos, run.nq)[run.equilibrator_qpos])


ENTRY = types.void(types.intp, types.intp)
"""(mjData*, RUN*): the cached entry points' signature."""


@cfunc(ENTRY, **JIT_OPTIONS)
def control_entry(data, run):
    control_kernel(data, carray(_records(run, RUN_T), 1)[0])


@cfunc(ENTRY, **JIT_OPTIONS)
def passive_entry(data, run):
    passive_kernel(data, carray(_records(run, RUN_T), 1)[0])


def _wrapper(entry):
    """A ``void(const mjModel*, mjData*)`` cfunc that calls the cached ``entry`` with the installed run's
    RUN record from :data:`TABLE`, after checking that MuJoCo called it with that run's ``MjData``."""
    table, call = TABLE.ctypes.data, entry.ctypes

    @cfunc(types.void(types.intp, types.intp), nogil=True)
    def callback(model, data):
        t = carray(_records(table, PROCESS_T), 1)[0]
        if t.data == 0 or data != t.data:
            t.foreign += 1
            return
        call(data, t.run)

    return callback


@functools.cache
def callbacks() -> tuple:
    """The process's (passive, control) ``cfunc`` s around :data:`TABLE` (compiled at the first call)."""
    return _wrapper(passive_entry), _wrapper(control_entry)


class CompiledCallbacks:
    """A :class:`turret_stab.loop.ClosedLoop`'s callbacks on the compiled backend.

    ``plan`` is the run's :class:`~turret_stab.plan.RunPlan` (built from the loop's own components: their
    parameter and state lists are copied, so both backends start from the same values). ``passive`` and
    ``control`` are the ``cfunc`` s' ctypes pointers; install them with :meth:`active` entered inside
    :func:`turret_stab.model.installed_callbacks`, call :meth:`check` after each ``mj_step``.
    """

    def __init__(self, loop) -> None:
        self.loop = loop
        self.plan = RunPlan(loop)
        passive, control = callbacks()
        self.passive, self.control = passive.ctypes, control.ctypes

    @contextmanager
    def active(self) -> Iterator[None]:
        """Point :data:`TABLE` at this run for the block (the callbacks must be installed around it)."""
        table = TABLE[0]
        table["run"], table["foreign"] = self.plan.address, 0
        table["data"] = self.loop.data._address
        try:
            yield
        finally:
            table["data"] = 0
            self.sync()

    def sync(self) -> None:
        """Copy the kernels' state back into the Python components (observers, controllers, LuGre, ...)."""
        self.plan.sync()

    def check(self) -> None:
        """Raise what the Python backend would have raised during the last ``mj_step``."""
        foreign = int(TABLE[0]["foreign"])
        if foreign:
            raise SimulationError(
                f"the compiled callbacks were called {foreign} times with another MjData than the run's (MuJoCo's "
                "callbacks are one per process)",
                time=self.loop.data.time,
                signal="callbacks",
            )
        if self.plan.status() != STATUS_OK:
            raise_status(self.plan.run[0], self.loop)


numba.config.CACHE_DIR = _users_cache_dir  # the locators of this module's functions are made
