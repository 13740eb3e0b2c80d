"""The closed loop: MuJoCo callbacks, control-period sampling, and the recorded trace.

Per MuJoCo step (``mj_step``):

* ``mjcb_passive`` adds each axis's bearing friction ``-Fr(v_r)`` to ``qfrc_passive`` at the axis's
  joint DOF (a joint torque acts between the two bodies, so the base feels the reaction), and the
  gun's equilibrator torque.
* ``mjcb_control`` drives the hull: the steering yaw by the torque ``I_hull (v_d(t + h) - v_hull) / h``
  (a deadbeat rate servo computed explicitly, so MuJoCo's constraint solver sees the hull's real
  acceleration), and on the two-axis vehicle either the road forces on the suspension (terrain) or
  deadbeat drives of bounce, pitch and roll with their gravity and Coriolis forces fed forward
  (prescribed). Once per control sample k (derived from ``d.time``, so extra callback calls from
  ``mj_forward`` or multi-stage integrators never advance a state) every stabilized axis reads its
  sensors, adds noise (Eq. 24), updates its observers, runs its controller on ``0 - feedback`` and
  sets its motor torque ``u = u_f + compensation`` (Eq. 19), plus a known excitation if the axis has
  one (:mod:`turret_stab.excitation`), clamped to the axis's torque limit and held until the next sample.

The axes are :class:`AxisLoop` objects built from the same code; the callbacks iterate over them.

Under the default ``implicitfast`` integrator each step calls the callbacks once, at the state of
the step's start. Under RK4 (4 calls per step) the sample of step n+1 is taken at RK4's last stage
of step n (time t + h, predictor state); the once-per-sample rule still holds.

Samples (one per control period, at ``t_k = k * control_period``) go into a block that is handed
to the run's sinks when full (see :mod:`turret_stab.trace`). A sample whose turret rate, torque or
observer estimate leaves the documented limits, or a MuJoCo instability, raises
:class:`SimulationError`.
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable, Sequence
from contextlib import nullcontext

import mujoco
import numpy as np

from .controller import DiscreteController
from .errors import ScenarioError, SimulationError
from .interrupts import check, deferred
from .kernels import SIGN_COMMAND, SIGN_MEASURED, SIGN_SMOOTH, compensation_sign, compensation_torque, shaft_torque
from .model import AxisModel, TurretModel, installed_callbacks
from .plan import (  # what the loop shares with the compiled backend (which never imports the loop)
    INSTABILITY,
    RATE_LIMIT,
    SAMPLED_COLUMNS,
    SECANT_LIMIT,
    SECANT_MIN_COS,
    STEP_ROUNDING,
    TORQUE_LIMIT,
    _divergence,
    _reset_error,
    instability_error,
    quote_mujoco,
)
from .scenario import AxisSpec, Scenario, load_model
from .sensors import CHANNELS, NoiseSource, gyro_filter_gain
from .trace import AxisTrace, Trace

Progress = Callable[[float, float], None]
"""Called as ``progress(simulated_time_s, duration_s)`` during a run."""

Sink = Callable[[Trace, int], None]
"""Called as ``sink(block, start)`` with each finished block of samples; ``start`` is the index of
its first sample. The block's arrays are reused afterwards: a sink copies what it keeps."""

BLOCK_S = 1.0
"""Simulated seconds per block of samples (progress reports and sink calls)..."""
MAX_BLOCK_STEPS = 100_000
"""... but at most this many MuJoCo steps per block, so a block's arrays stay small (a few MB)
whatever the timestep."""

ESTIMATE_LIMIT = 1e6
"""N m or rad/s: an observer estimate beyond this (or not finite) stops the run as diverged."""


def check_warnings(d: mujoco.MjData, messages: Sequence[str] = ()) -> None:
    """Raise :class:`SimulationError` if MuJoCo raised an instability warning during the run.

    ``messages`` are the warning texts MuJoCo sent to the run's handler; the first is quoted.
    """
    counts = [(d.warning[int(kind)].number, d.warning[int(kind)].lastinfo) for kind in INSTABILITY]
    error = instability_error(counts, d.time, messages)
    if error is not None:
        raise error


def hull_rates(profile, times: np.ndarray) -> np.ndarray:
    """Hull yaw rate command v_d in rad/s at ``times``: the profile's vectorized ``rates`` if it has one."""
    if hasattr(profile, "rates"):
        return np.asarray(profile.rates(times), dtype=float)
    return np.array([profile.rate(float(t)) for t in times])


def _clamped(update):
    """A user controller's ``update_limited(e, low, high)`` with its output kept within [low, high] N m (the
    built-in :class:`~turret_stab.controller.DiscreteController` clamps its own, for its anti-windup)."""

    def limited(e: float, low: float, high: float) -> float:
        u = update(e, low, high)
        return low if u < low else high if u > high else u

    return limited


def build_observer(spec, period: float, inertia: float):
    """``spec.build(period, inertia)``; a user observer whose ``build`` takes only the period gets it alone
    (and sees the paper's unit inertia: :func:`~turret_stab.observers.with_period`)."""
    from .observers import with_period

    return with_period(spec.build, period, inertia)


def estimate_state(observer) -> tuple[Callable[[float, float, float], None], list[float]]:
    """``(update, x)`` for the loop: ``update(u_prev, v_meas, sign)`` leaves ``f_hat`` in ``x[0]`` and
    ``v_hat`` in ``x[1]``. A built-in observer's own state list; a user observer's attributes copied."""
    from .observers import KernelObserver

    if isinstance(observer, KernelObserver):
        return observer.update, observer.x
    x = [observer.f_hat, observer.v_hat]
    update_observer = observer.update

    def update(u_prev: float, v_meas: float, sign: float) -> None:
        update_observer(u_prev, v_meas, sign)
        x[0] = observer.f_hat
        x[1] = observer.v_hat

    return update, x


class AxisLoop:
    """One stabilized axis of the loop: its components, ids and per-step functions.

    ``passive()`` (None for an ideal bearing or MuJoCo's own friction) is called in ``mjcb_passive``;
    ``sample(k, j)`` once per control sample k, writing row j of ``block``.
    """

    def __init__(
        self,
        spec: AxisSpec,
        am: AxisModel,
        tm: TurretModel,
        d: mujoco.MjData,
        scenario: Scenario,
        block: AxisTrace,
        noise: dict[str, np.ndarray],
        prefix: str,
    ) -> None:
        sim = scenario.sim
        period = sim.period
        self.spec, self.model = spec, am
        self.block, self.noise_block = block, noise
        m = tm.model
        qvel, qfrc, ctrl, sensors = (memoryview(a) for a in (d.qvel, d.qfrc_passive, d.ctrl, d.sensordata))
        dof, motor = am.dof, am.motor
        gyro, gyro_sign, base, base_sign, rate = am.gyro, am.gyro_sign, am.base, am.base_sign, am.rate
        self.reference = spec.resolved_reference(tm.layout.name)
        secant_qpos = -1  # the elevation joint's qpos when the motor torque carries the secant
        if self.reference == "gun":
            gyro, gyro_sign, secant_qpos = tm.extra["gun_gyro_z"], 1.0, tm.axis("elevation").qpos
        self.gyro, self.gyro_sign, self.secant_qpos = gyro, gyro_sign, secant_qpos
        inertia = am.inertia
        friction = spec.friction
        application = getattr(friction, "application", "memoryless") if friction is not None else "none"
        if application == "mujoco":
            friction.configure(m, dof)
        friction_torque = (
            friction.build(sim.timestep) if application == "stateful" else getattr(friction, "torque", None)
        )
        self.observers = observers = [build_observer(o, period, inertia) for o in spec.observers]
        names = [o.name for o in observers]
        comp_name = spec.compensation.observer
        comp = observers[names.index(comp_name)] if comp_name else None
        controller_spec = spec.controller
        self.controller = controller = (
            controller_spec.build(period, inertia) if controller_spec is not None else None
        )  # a DiscreteController for the built-in kind
        fb_name = controller_spec.feedback_observer if controller_spec is not None else None
        fb = observers[names.index(fb_name)] if fb_name else None
        limit = (controller_spec.torque_limit if controller_spec is not None else None) or math.inf
        low, high = -limit, limit

        n_v, n_vd, n_vr = (memoryview(noise[c]) for c in CHANNELS)
        v_col, vd_col, vr_col, angle_col, uf_col, uc_col, fr_col = (
            memoryview(getattr(block, name)) for name in SAMPLED_COLUMNS
        )
        estimates = [estimate_state(obs) for obs in observers]  # [f_hat, v_hat, ...] per observer
        obs_rows = tuple(
            (
                update,
                x,
                memoryview(block.estimate[obs.name]),
                memoryview(block.rate_estimate[obs.name]) if rate_ok else None,
            )
            for obs, (update, x), rate_ok in zip(
                observers, estimates, (type(o).provides_rate for o in spec.observers), strict=True
            )
        )
        comp_x = estimates[observers.index(comp)][1] if comp is not None else None
        fb_x = estimates[observers.index(fb)][1] if fb is not None else None
        update_controller = controller.update_limited if controller is not None else None
        if controller is not None and not isinstance(controller, DiscreteController):
            update_controller = _clamped(update_controller)  # a user's controller: the limit holds whatever it gives
        comp_signed = comp is not None and type(spec.observer(comp.name)).estimates == "coulomb"
        sign_mode = {"measured": SIGN_MEASURED, "smooth": SIGN_SMOOTH, "command": SIGN_COMMAND}[spec.compensation.sign]
        sign_width = spec.compensation.sign_width
        qpos = memoryview(d.qpos)
        angle_qpos = am.qpos if tm.layout.name == "one_axis" else -1  # else: v is integrated per block
        sensed = spec.sensors
        self.gyro_alpha = alpha = gyro_filter_gain(sensed.gyro_bandwidth, period)
        self.gyro_delay = delay = sensed.delay_samples
        filtered = sensed.gyro_bandwidth > 0.0
        delayed = [0.0] * delay  # the last `delay` filtered readings, oldest at `slot`
        gyro_state = [0.0, 0]  # the filter's output and the delay line's slot
        self.gyro_state, self.gyro_line = gyro_state, delayed
        label = prefix
        self.friction_now = 0.0
        state = self

        def passive() -> None:
            f = friction_torque(qvel[dof])
            qfrc[dof] = qfrc[dof] - f
            state.friction_now = f

        def passive_stateful() -> None:
            f = friction_torque(qvel[dof], d.time)
            qfrc[dof] = qfrc[dof] - f
            state.friction_now = f

        constraint, damper = memoryview(d.qfrc_constraint), memoryview(d.qfrc_damper)

        def passive_mujoco() -> None:
            state.friction_now = -(constraint[dof] + damper[dof])

        self.shaft = None
        """The compliant drive's shaft torque (``mjcb_passive``), or None for a rigid drive."""
        drive = spec.drive
        if drive is not None and am.compliant:
            rotor, rotor_q, load_q = am.rotor_dof, am.rotor_qpos, am.qpos
            stiffness, damping, half = drive.stiffness, drive.damping, 0.5 * drive.backlash

            def shaft() -> None:  # twist q_rotor - q_load through the play: -t on the rotor, +t on the load
                t = shaft_torque(qpos[rotor_q] - qpos[load_q], qvel[rotor] - qvel[dof], stiffness, damping, half)
                qfrc[rotor] = qfrc[rotor] - t
                qfrc[dof] = qfrc[dof] + t

            self.shaft = shaft

        self.excitation = None
        """The excitation torque (N m at the motor) of each sample of the block, or None (no ``[excitation]``)."""
        if spec.excitation is not None:
            self.excitation = np.zeros(len(block.rate))
        x_col = memoryview(self.excitation) if self.excitation is not None else None
        u_prev = 0.0

        def sample(k: int, j: int) -> None:
            nonlocal u_prev
            if secant_qpos >= 0:  # the loop acts on the bore's traverse rate: u_motor = u / cos(el)
                c = math.cos(qpos[secant_qpos])
                if not c >= SECANT_MIN_COS:
                    raise _divergence(k * period, "elevation/angle", qpos[secant_qpos], SECANT_LIMIT, "rad")
            else:
                c = 1.0
            v = gyro_sign * sensors[gyro]
            v_r = sensors[rate]
            v_m = v + n_v[j]
            if filtered:  # the gyro's low-pass, then its transport delay: what the loop reads
                v_m = gyro_state[0] = gyro_state[0] + alpha * (v_m - gyro_state[0])
            if delay:
                slot = gyro_state[1]
                v_m, delayed[slot] = delayed[slot], v_m
                gyro_state[1] = slot + 1 if slot + 1 < delay else 0
            v_rm = v_r + n_vr[j]
            v_d = base_sign * sensors[base]
            s = compensation_sign(sign_mode, v_rm, sign_width, v_d + n_vd[j])
            for update, x, est_col, rate_col in obs_rows:
                update(u_prev, v_m, s)
                est_col[j] = x[0]
                if rate_col is not None:
                    rate_col[j] = x[1]
            if update_controller is not None:
                u_c = compensation_torque(comp_x[0], s, comp_signed) if comp_x is not None else 0.0
                e = -(fb_x[1] if fb_x is not None else v_m)
                if x_col is None:
                    u_f = update_controller(e, low * c - u_c, high * c - u_c)
                    u_prev = u_f + u_c  # the torque about the stabilized rate's axis: what the observers' plant sees
                else:  # the excitation, at the motor, within the limit with the rest
                    u_x = x_col[j] * c
                    u_f = update_controller(e, low * c - u_c - u_x, high * c - u_c - u_x)
                    u_prev = u_f + u_c + u_x
                u = u_prev / c
                ctrl[motor] = u
            else:
                u_f = u_c = u = u_prev = 0.0
            # Columns derived from these (time, measured rates, angle, u) are filled per block.
            v_col[j] = v
            vd_col[j] = v_d
            vr_col[j] = v_r
            if angle_qpos >= 0:
                angle_col[j] = qpos[angle_qpos]  # relative; the hull angle is added per block
            uf_col[j] = u_f / c  # at the motor
            uc_col[j] = u_c / c
            fr_col[j] = state.friction_now
            if not (-RATE_LIMIT <= v <= RATE_LIMIT):
                raise _divergence(k * period, f"{label}rate/v", v, RATE_LIMIT, "rad/s")
            if not (-TORQUE_LIMIT <= u <= TORQUE_LIMIT):
                raise _divergence(k * period, f"{label}control/u", u, TORQUE_LIMIT, "N m")

        # What the compiled backend's plan reads (turret_stab.plan.RunPlan): the same components and settings.
        self.friction_application, self.friction_torque = application, friction_torque
        self.compensated, self.fed_back, self.compensation_signed = comp, fb, comp_signed
        self.sign_mode, self.sign_width, self.torque_limits = sign_mode, sign_width, (low, high)
        self.angle_qpos = angle_qpos
        self.passive = {"memoryless": passive, "stateful": passive_stateful, "mujoco": passive_mujoco}.get(application)
        self.sample = sample
        self.integrate_angle = angle_qpos < 0
        self.angle_offset = 0.0  # the integral of v up to the block's first sample (two-axis)


def numba_installed() -> bool:
    """Whether numba can be imported (the ``[fast]`` extra), without importing it (looked up once)."""
    if not _numba_found:
        try:
            _numba_found.append(importlib.util.find_spec("numba") is not None)
        except (ImportError, ValueError):  # sys.modules["numba"] = None: switched off
            _numba_found.append(False)
    return _numba_found[0]


_numba_found: list[bool] = []


def resolve_backend(requested: str, loop: ClosedLoop) -> tuple[str, str | None]:
    """``(backend, note)`` for ``[sim] backend = requested``: "python" or "compiled", and a note: why "auto"
    chose Python when it could not compile, or what was done about a numba cache that could not be used
    as it was (:func:`turret_stab.jitcache.load`); None otherwise. "compiled" that cannot be is a
    :class:`ScenarioError`."""
    if requested == "python":
        return "python", None
    if not numba_installed():
        if requested == "compiled":
            raise ScenarioError(['sim.backend: "compiled" needs numba (pip install "turret-stab[fast]")'])
        return "python", None
    from .jitcache import CompileError, load

    try:
        compiled, note = load()
    except CompileError as exc:
        if requested == "compiled":
            raise ScenarioError([f'sim.backend: "compiled" is not possible: {exc} (use "auto" or "python")']) from None
        return "python", f"Python backend: {exc}"
    reason = compiled.unsupported(loop)
    if reason is None:
        return "compiled", note
    if requested == "compiled":
        raise ScenarioError([f'sim.backend: "compiled" is not possible: {reason} (use "auto" or "python")'])
    return "python", f"Python backend: {reason}"


class ClosedLoop:
    """One run's model, components and callbacks; :meth:`run` steps it to the end.

    Built from a scenario; ``passive`` and ``control`` are the MuJoCo callbacks, installed only
    inside :meth:`run` (or by a caller through :func:`installed_callbacks`). Samples are written
    into ``block`` (``BLOCK_S`` of simulated time), which is handed to the sinks when full.
    """

    def __init__(self, scenario: Scenario, turret: TurretModel | None = None) -> None:
        """``turret``: the scenario's compiled model (:func:`~turret_stab.scenario.load_model`) when the caller
        has it already (the batch executor compiles a model once for its runs); None compiles it."""
        self.scenario = scenario
        sim = scenario.sim
        self.turret = tm = turret if turret is not None else load_model(scenario)
        self.model = tm.model
        self.data = d = mujoco.MjData(tm.model)
        for adr, value in tm.initial_qpos.items():
            d.qpos[adr] = value

        period = sim.period
        self.n_samples = n_samples = round(scenario.duration / period)
        self.n_steps = n_samples * sim.steps_per_control
        self.block_samples = block_samples = max(
            1, min(n_samples, round(BLOCK_S / period), MAX_BLOCK_STEPS // sim.steps_per_control)
        )
        two_axis = tm.layout.name == "two_axis"
        rng = np.random.default_rng(scenario.seed)
        self.noise_sources = [
            NoiseSource(spec.sensors.resolved(tm.sensor_noise(i, spec.resolved_reference(tm.layout.name))), rng)
            for i, spec in enumerate(scenario.axes)
        ]
        self.noise_blocks = [{channel: np.zeros(block_samples) for channel in CHANNELS} for _ in scenario.axes]
        self.block_start = 0  # index of the block's first sample (the callbacks use k % block_samples)
        self.steps_per_block = steps_per_block = block_samples * sim.steps_per_control
        # Hull yaw rate command v_d at every step of the block (and one more), filled per block.
        self.command_block = np.zeros(steps_per_block + 1)
        self._commands_from: int | None = None  # the first step of the block the commands are for
        self.block = block = Trace.empty(
            block_samples, {a.name: [o.name for o in a.observers] for a in scenario.axes}, vehicle=two_axis
        )
        one = len(scenario.axes) == 1  # the paper's turret: signal names without an axis prefix
        self.axes = [
            AxisLoop(spec, am, tm, d, scenario, block.axes[spec.name], noise, "" if one else f"{spec.name}/")
            for spec, am, noise in zip(scenario.axes, tm.axes, self.noise_blocks, strict=True)
        ]
        self.observers = [o for axis in self.axes for o in axis.observers]
        self.controller = self.axes[0].controller

        qvel, qpos, ctrl = memoryview(d.qvel), memoryview(d.qpos), memoryview(d.ctrl)
        hull_act, hull_dof, hull_qpos = tm.hull_actuator, tm.hull_dof, tm.hull_qpos
        self.hull_gain = hull_gain = tm.hull_inertia() / sim.timestep  # N m per rad/s of rate error: deadbeat
        commands = memoryview(self.command_block)
        hull_angle_col = memoryview(block.hull_angle)
        timestep = sim.timestep
        inv_timestep = 1.0 / timestep
        steps_per_control = sim.steps_per_control
        samples = tuple(axis.sample for axis in self.axes)
        passives = tuple(f for axis in self.axes for f in (axis.passive, axis.shaft) if f is not None)
        self.vehicle = drive_vehicle = record_vehicle = None
        if two_axis:
            from .vehicle import VehicleLoop

            self.vehicle = VehicleLoop(scenario, tm, d, block, steps_per_block)
            drive_vehicle, record_vehicle = self.vehicle.drive, self.vehicle.record
            passives = (*passives, *self.vehicle.passives)

        # Initial state: hull at its commanded rate, turret at rest in inertial space.
        self._fill_commands(0)
        v_d0 = self.command_block[0]
        qvel[hull_dof] = v_d0
        qvel[tm.axes[0].dof] = -v_d0
        if tm.axes[0].compliant:  # the rotor turns with its load: no twist, no twist rate
            qvel[tm.axes[0].rotor_dof] = -v_d0
        if self.vehicle is not None:
            self.vehicle.initial_state()

        last_sample = -1

        def control(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            nonlocal last_sample
            step = int(_d.time * inv_timestep + STEP_ROUNDING)
            i = step % steps_per_block
            ctrl[hull_act] = hull_gain * (commands[i + 1] - qvel[hull_dof])  # hull at v_d(t + h) after the step
            if drive_vehicle is not None:
                drive_vehicle(i)
            k = step // steps_per_control
            if k == last_sample or k >= n_samples:
                return
            if k < last_sample:
                raise _reset_error(last_sample * period)
            last_sample = k
            j = k % block_samples
            for sample in samples:
                sample(k, j)
            hull_angle_col[j] = qpos[hull_qpos]
            if record_vehicle is not None:
                record_vehicle(j)

        if len(passives) == 1:  # the paper's loop: one friction, called directly
            only = passives[0]

            def passive(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
                only()

        else:

            def passive(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
                for f in passives:
                    f()

        self.passive = passive
        self.control = control
        self.backend, self.backend_note = resolve_backend(sim.backend, self)
        self.native = None
        """The compiled callbacks (:class:`turret_stab.compiled.CompiledCallbacks`) on the compiled backend."""
        if self.backend == "compiled":
            from .jitcache import load

            self.native = load()[0].CompiledCallbacks(self)

    @property
    def noise_block(self) -> dict[str, np.ndarray]:
        """The first axis's noise of the current block."""
        return self.noise_blocks[0]

    def run(self, progress: Progress | None = None, sinks: Sequence[Sink] = ()) -> None:
        """Step to the end of the scenario with the callbacks installed, feeding each block to ``sinks``.

        On a :class:`SimulationError` the samples up to the failure are fed to the sinks first. A signal
        (:mod:`turret_stab.interrupts`) that arrives while MuJoCo steps a block is raised after the block.
        """
        m, d = self.model, self.data
        sim = self.scenario.sim
        chunk = self.block_samples * sim.steps_per_control
        warnings: list[str] = []
        native = self.native
        passive, control = (native.passive, native.control) if native is not None else (self.passive, self.control)
        with installed_callbacks(passive, control, warnings), native.active() if native else nullcontext():
            done = 0
            while done < self.n_steps:
                self.prepare_block(done)
                nstep = min(chunk, self.n_steps - done)
                try:
                    with deferred():  # a signal waits for the end of the block: the callbacks never see it
                        mujoco.mj_step(m, d, nstep=nstep)
                    if native is not None:
                        native.check()
                    check_warnings(d, warnings)
                except SimulationError as exc:
                    quote_mujoco(exc, warnings)
                    written = self._written_in_block()
                    self.complete_block(written)
                    self._flush(sinks, written)
                    raise
                done += nstep
                rows = nstep // sim.steps_per_control
                self.complete_block(rows)
                try:
                    self._check_block(rows)
                finally:
                    self._flush(sinks, rows)
                if progress is not None:
                    progress(done * sim.timestep, self.scenario.duration)
                check()  # a signal whose exception was lost in a sink or the progress report

    def prepare_block(self, first_step: int = 0) -> None:
        """Draw the noise and compute the hull commands of the block that starts at step ``first_step``."""
        for source, block in zip(self.noise_sources, self.noise_blocks, strict=True):
            source.fill(block)
        self._fill_commands(first_step)
        sim = self.scenario.sim
        for axis in self.axes:
            if axis.excitation is not None:
                times = (first_step // sim.steps_per_control + np.arange(self.block_samples)) * sim.period
                axis.excitation[:] = axis.spec.excitation.torques(times)

    def _fill_commands(self, first_step: int) -> None:
        """The hull's (and vehicle's) commands of the block from step ``first_step``: functions of time only, so
        the first block's, computed for the initial state, are not computed again for its steps."""
        if first_step == self._commands_from:
            return
        times = (first_step + np.arange(self.steps_per_block + 1)) * self.scenario.sim.timestep
        self.command_block[:] = hull_rates(self.scenario.hull, times)
        if self.vehicle is not None:
            self.vehicle.fill(times)
        self._commands_from = first_step

    def _written_in_block(self) -> int:
        """Rows of the current block written so far (the rate column is NaN after them)."""
        written = np.flatnonzero(~np.isnan(self.block.axes[self.scenario.axes[-1].name].rate))
        return int(written[-1]) + 1 if len(written) else 0

    def complete_block(self, rows: int) -> None:
        """Fill the derived columns of the block's first ``rows`` samples (the same arithmetic, vectorized)."""
        b, r = self.block, slice(0, rows)
        sim = self.scenario.sim
        b.time[r] = (self.block_start + np.arange(rows)) * sim.period
        b.hull_rate_command[r] = self.command_block[0 : rows * sim.steps_per_control : sim.steps_per_control]
        for axis, noise in zip(self.axes, self.noise_blocks, strict=True):
            a = axis.block
            a.rate_measured[r] = a.rate[r] + noise["turret_gyro"][r]
            a.hull_rate_measured[r] = a.hull_rate[r] + noise["hull_gyro"][r]
            a.relative_rate_measured[r] = a.relative_rate[r] + noise["relative_rate"][r]
            if axis.integrate_angle:  # angle[k] = T sum_{j<k} v[j]
                steps = np.concatenate([[0.0], np.cumsum(a.rate[r])[:-1]]) * sim.period
                a.angle[r] = axis.angle_offset + steps
                axis.angle_offset += sim.period * float(np.sum(a.rate[r]))
            else:
                a.angle[r] = b.hull_angle[r] + a.angle[r]
            a.control[r] = a.control_feedback[r] + a.control_compensation[r]
            if axis.excitation is not None:  # the motor torque: the excitation is added at the motor
                a.control[r] += axis.excitation[r]

    def _check_block(self, rows: int) -> None:
        """Per-block checks: every sample was taken, and no observer estimate left its limit."""
        for name, axis in self.block.axes.items():
            missing = np.flatnonzero(np.isnan(axis.rate[:rows]))
            if len(missing):
                t = (self.block_start + int(missing[0])) * self.scenario.sim.period
                raise SimulationError(
                    f"sample at t = {t:.6g} s was never taken (the loop lost track of time)", t, "time"
                )
            prefix = "" if len(self.block.axes) == 1 else f"{name}/"
            for obs, estimate in axis.estimate.items():
                bad = np.flatnonzero(~(np.abs(estimate[:rows]) <= ESTIMATE_LIMIT))
                if len(bad):
                    t = float(self.block.time[bad[0]])
                    raise _divergence(
                        t, f"{prefix}friction/estimate/{obs}", float(estimate[bad[0]]), ESTIMATE_LIMIT, "N m"
                    )

    def _flush(self, sinks: Sequence[Sink], rows: int) -> None:
        view = self.block.view(slice(0, rows))
        for sink in sinks:
            sink(view, self.block_start)
        self.block_start += rows
        for axis in self.block.axes.values():  # every other column is written before it is read (rows < this)
            axis.rate.fill(np.nan)  # NaN: not yet sampled (_written_in_block, _check_block)
