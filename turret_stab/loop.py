"""The closed loop: MuJoCo callbacks, control-period sampling, and the recorded trace.

Per MuJoCo step (``mj_step``):

* ``mjcb_passive`` adds the bearing friction ``-Fr(v_r)`` to ``qfrc_passive`` at the turret hinge
  DOF; as a joint torque it acts between hull and turret, so the hull feels the reaction.
* ``mjcb_control`` sets the hull drive torque ``I_hull (v_d(t + h) - v_hull) / h`` (a deadbeat rate
  servo computed explicitly, so MuJoCo's constraint solver sees the hull's real acceleration; the
  hull rate at every step start equals v_d up to the turret's reaction), and, once per control
  sample k (derived from ``d.time``, so extra callback calls from ``mj_forward`` or multi-stage
  integrators never advance a state), it reads the sensors, adds noise (Eq. 24), updates every
  observer, runs the controller on ``0 - feedback`` and sets the motor torque
  ``u = u_f + f_hat s(v_r)`` (Eq. 19), held until the next sample.

Under the default ``implicitfast`` integrator each step calls the callbacks once, at the state of
the step's start. Under RK4 (4 calls per step) the sample of step n+1 is taken at RK4's last stage
of step n (time t + h, predictor state); the once-per-sample rule still holds.

Samples (one per control period, at ``t_k = k * control_period``) go into a block that is handed
to the run's sinks when full (see :mod:`turret_stab.trace`). A sample whose turret rate, torque or
observer estimate leaves the documented limits, or a MuJoCo instability, raises
:class:`SimulationError`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from math import tanh

import mujoco
import numpy as np

from .controller import DiscreteController
from .errors import SimulationError
from .model import TurretModel, installed_callbacks
from .scenario import Scenario
from .sensors import CHANNELS, NoiseSource
from .trace import Trace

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

STEP_ROUNDING = 0.25
"""The step index is ``floor(d.time / timestep + 0.25)``: MuJoCo accumulates ``d.time`` by repeated
addition, which drifts from n * timestep (by 2e-3 steps after 1e7 steps at 1e-4 s; an offset of
1e-6 steps failed after 2.86e6 steps), while RK4's half-step stages still map to their own step."""

RATE_LIMIT = 1e3
"""rad/s: a turret rate beyond this (or not finite) stops the run as diverged."""
TORQUE_LIMIT = 1e6
"""N m: a motor torque beyond this (or not finite) stops the run as diverged."""
ESTIMATE_LIMIT = 1e6
"""N m or rad/s: an observer estimate beyond this (or not finite) stops the run as diverged."""


def check_warnings(d: mujoco.MjData, messages: Sequence[str] = ()) -> None:
    """Raise :class:`SimulationError` if MuJoCo raised an instability warning during the run.

    ``messages`` are the warning texts MuJoCo sent to the run's handler; the first is quoted.
    """
    for kind in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQPOS):
        info = d.warning[int(kind)]
        if info.number > 0:
            said = f" (MuJoCo: {messages[0]})" if messages else ""
            raise SimulationError(
                f"MuJoCo warning {kind.name} at t = {d.time:.6g} s (DOF/element {info.lastinfo}): "
                f"the simulation became unstable{said}",
                time=d.time,
                signal=kind.name,
            )


SAMPLED_COLUMNS = (
    "rate", "hull_rate", "relative_rate", "angle", "hull_angle", "control_feedback", "control_compensation", "friction",
)  # fmt: skip
"""Columns the control callback writes per sample; the rest are derived per block (``complete_block``)."""


def hull_rates(profile, times: np.ndarray) -> np.ndarray:
    """Hull rate command v_d in rad/s at ``times``: the profile's vectorized ``rates`` if it has one."""
    if hasattr(profile, "rates"):
        return np.asarray(profile.rates(times), dtype=float)
    return np.array([profile.rate(float(t)) for t in times])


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


class ClosedLoop:
    """One run's model, components and callbacks; :meth:`run` steps it to the end.

    Built from a scenario; ``passive`` and ``control`` are the MuJoCo callbacks, installed only
    inside :meth:`run` (or by a caller through :func:`installed_callbacks`). Samples are written
    into ``block`` (``BLOCK_S`` of simulated time), which is handed to the sinks when full.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        sim = scenario.sim
        self.turret = tm = TurretModel.load(sim.model, sim.timestep)
        self.model = tm.model
        self.data = d = mujoco.MjData(tm.model)

        period = sim.period
        self.n_samples = n_samples = round(scenario.duration / period)
        self.n_steps = n_samples * sim.steps_per_control
        self.block_samples = block_samples = max(
            1, min(n_samples, round(BLOCK_S / period), MAX_BLOCK_STEPS // sim.steps_per_control)
        )
        self.noise = NoiseSource(scenario.sensors.resolved(tm.sensor_noise()), np.random.default_rng(scenario.seed))
        self.noise_block = {channel: np.zeros(block_samples) for channel in CHANNELS}
        self.block_start = 0  # index of the block's first sample (the callbacks use k % block_samples)

        friction = scenario.friction
        application = getattr(friction, "application", "memoryless")
        if application == "mujoco":
            friction.configure(tm.model, tm.turret_dof)
        friction_torque = (
            friction.build(sim.timestep) if application == "stateful" else getattr(friction, "torque", None)
        )
        self.steps_per_block = steps_per_block = block_samples * sim.steps_per_control
        # Hull rate command v_d at every step of the block (and one more), filled per block.
        self.command_block = np.zeros(steps_per_block + 1)
        self.controller = controller = DiscreteController.from_spec(scenario.controller, period)
        self.observers = observers = [spec.build(period) for spec in scenario.observers]
        names = [o.name for o in observers]
        comp = observers[names.index(scenario.compensation.observer)] if scenario.compensation.observer else None
        fb_name = scenario.controller.feedback_observer
        fb = observers[names.index(fb_name)] if fb_name else None

        self.block = block = Trace.empty(block_samples, names)

        # The per-step path works on plain floats: MjData arrays, noise and the block are reached
        # through memoryviews (3x cheaper than numpy scalar indexing), with no allocation.
        qvel, qpos, qfrc = memoryview(d.qvel), memoryview(d.qpos), memoryview(d.qfrc_passive)
        ctrl, sensors = memoryview(d.ctrl), memoryview(d.sensordata)
        turret_dof, hull_qpos, turret_qpos = tm.turret_dof, tm.hull_qpos, tm.turret_qpos
        hull_act, motor_act = tm.hull_actuator, tm.motor_actuator
        hull_dof = tm.hull_dof
        hull_gain = tm.hull_inertia() / sim.timestep  # N m per rad/s of rate error: deadbeat in one step
        gyro_v, gyro_vd, rel_vr = tm.turret_gyro_z, tm.hull_gyro_z, tm.relative_rate
        n_v, n_vd, n_vr = (memoryview(self.noise_block[c]) for c in CHANNELS)
        commands = memoryview(self.command_block)
        v_col, vd_col, vr_col, angle_col, hull_angle_col, uf_col, uc_col, fr_col = (
            memoryview(getattr(block, name)) for name in SAMPLED_COLUMNS
        )
        obs_rows = tuple(
            (
                obs.update,
                obs,
                memoryview(block.estimate[obs.name]),
                memoryview(block.rate_estimate[obs.name]) if rate else None,
            )
            for obs, rate in zip(observers, (type(spec).provides_rate for spec in scenario.observers), strict=True)
        )
        update_controller = controller.update
        comp_signed = comp is not None and type(scenario.observer(comp.name)).estimates == "coulomb"
        sign_mode = ("measured", "smooth", "command").index(scenario.compensation.sign)
        sign_width = scenario.compensation.sign_width
        timestep = sim.timestep
        inv_timestep = 1.0 / timestep
        steps_per_control = sim.steps_per_control

        # Initial state: hull at its commanded rate, turret at rest in inertial space.
        self._fill_commands(0)
        v_d0 = self.command_block[0]
        qvel[tm.hull_dof] = v_d0
        qvel[turret_dof] = -v_d0

        friction_now = 0.0
        last_sample = -1
        u_prev = 0.0

        def passive(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            nonlocal friction_now
            f = friction_torque(qvel[turret_dof])
            qfrc[turret_dof] = qfrc[turret_dof] - f
            friction_now = f

        def passive_stateful(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            nonlocal friction_now
            f = friction_torque(qvel[turret_dof], _d.time)
            qfrc[turret_dof] = qfrc[turret_dof] - f
            friction_now = f

        constraint, damper = memoryview(d.qfrc_constraint), memoryview(d.qfrc_damper)

        def passive_mujoco(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            nonlocal friction_now
            friction_now = -(constraint[turret_dof] + damper[turret_dof])

        def control(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            nonlocal last_sample, u_prev
            step = int(_d.time * inv_timestep + STEP_ROUNDING)
            i = step % steps_per_block
            ctrl[hull_act] = hull_gain * (commands[i + 1] - qvel[hull_dof])  # hull at v_d(t + h) after the step
            k = step // steps_per_control
            if k == last_sample or k >= n_samples:
                return
            if k < last_sample:
                raise _reset_error(last_sample * period)
            last_sample = k
            j = k % block_samples
            v = sensors[gyro_v]
            v_r = sensors[rel_vr]
            v_m = v + n_v[j]
            v_rm = v_r + n_vr[j]
            if sign_mode == 0:
                s = 1.0 if v_rm > 0.0 else (-1.0 if v_rm < 0.0 else 0.0)
            elif sign_mode == 1:
                s = tanh(v_rm / sign_width)
            else:
                v_dm = sensors[gyro_vd] + n_vd[j]
                s = -1.0 if v_dm > 0.0 else (1.0 if v_dm < 0.0 else 0.0)
            for update, obs, est_col, rate_col in obs_rows:
                update(u_prev, v_m, s)
                est_col[j] = obs.f_hat
                if rate_col is not None:
                    rate_col[j] = obs.v_hat
            u_f = update_controller(-(fb.v_hat if fb is not None else v_m))
            u_c = (comp.f_hat * s if comp_signed else comp.f_hat) if comp is not None else 0.0
            u = u_f + u_c
            ctrl[motor_act] = u
            u_prev = u
            # Columns derived from these (time, measured rates, command, angle, u) are filled per block.
            v_col[j] = v
            vd_col[j] = sensors[gyro_vd]
            vr_col[j] = v_r
            hull_angle_col[j] = qpos[hull_qpos]
            angle_col[j] = qpos[turret_qpos]  # relative for now; the hull angle is added per block
            uf_col[j] = u_f
            uc_col[j] = u_c
            fr_col[j] = friction_now
            if not (-RATE_LIMIT <= v <= RATE_LIMIT):
                raise _divergence(k * period, "rate/v", v, RATE_LIMIT, "rad/s")
            if not (-TORQUE_LIMIT <= u <= TORQUE_LIMIT):
                raise _divergence(k * period, "control/u", u, TORQUE_LIMIT, "N m")

        self.passive = {"memoryless": passive, "stateful": passive_stateful, "mujoco": passive_mujoco}[application]
        self.control = control

    def run(self, progress: Progress | None = None, sinks: Sequence[Sink] = ()) -> None:
        """Step to the end of the scenario with the callbacks installed, feeding each block to ``sinks``.

        On a :class:`SimulationError` the samples up to the failure are fed to the sinks first.
        """
        m, d = self.model, self.data
        sim = self.scenario.sim
        chunk = self.block_samples * sim.steps_per_control
        warnings: list[str] = []
        with installed_callbacks(self.passive, self.control, warnings):
            done = 0
            while done < self.n_steps:
                self.prepare_block(done)
                nstep = min(chunk, self.n_steps - done)
                try:
                    mujoco.mj_step(m, d, nstep=nstep)
                    check_warnings(d, warnings)
                except SimulationError as exc:
                    if warnings and "(MuJoCo: " not in str(exc):
                        exc.args = (f"{exc.args[0]} (MuJoCo: {warnings[0]})",)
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

    def prepare_block(self, first_step: int = 0) -> None:
        """Draw the noise and compute the hull commands of the block that starts at step ``first_step``."""
        self.noise.fill(self.noise_block)
        self._fill_commands(first_step)

    def _fill_commands(self, first_step: int) -> None:
        times = (first_step + np.arange(self.steps_per_block + 1)) * self.scenario.sim.timestep
        self.command_block[:] = hull_rates(self.scenario.hull, times)

    def _written_in_block(self) -> int:
        """Rows of the current block written so far (the rate column is NaN after them)."""
        written = np.flatnonzero(~np.isnan(self.block.rate))
        return int(written[-1]) + 1 if len(written) else 0

    def complete_block(self, rows: int) -> None:
        """Fill the derived columns of the block's first ``rows`` samples (the same arithmetic, vectorized)."""
        b, r = self.block, slice(0, rows)
        noise = self.noise_block
        b.time[r] = (self.block_start + np.arange(rows)) * self.scenario.sim.period
        b.rate_measured[r] = b.rate[r] + noise["turret_gyro"][r]
        b.hull_rate_command[r] = self.command_block[
            0 : rows * self.scenario.sim.steps_per_control : self.scenario.sim.steps_per_control
        ]
        b.hull_rate_measured[r] = b.hull_rate[r] + noise["hull_gyro"][r]
        b.relative_rate_measured[r] = b.relative_rate[r] + noise["relative_rate"][r]
        b.angle[r] = b.hull_angle[r] + b.angle[r]
        b.control[r] = b.control_feedback[r] + b.control_compensation[r]

    def _check_block(self, rows: int) -> None:
        """Per-block checks: every sample was taken, and no observer estimate left its limit."""
        missing = np.flatnonzero(np.isnan(self.block.rate[:rows]))
        if len(missing):
            t = (self.block_start + int(missing[0])) * self.scenario.sim.period
            raise SimulationError(f"sample at t = {t:.6g} s was never taken (the loop lost track of time)", t, "time")
        for name, estimate in self.block.estimate.items():
            bad = np.flatnonzero(~(np.abs(estimate[:rows]) <= ESTIMATE_LIMIT))
            if len(bad):
                t = float(self.block.time[bad[0]])
                raise _divergence(t, f"friction/estimate/{name}", float(estimate[bad[0]]), ESTIMATE_LIMIT, "N m")

    def _flush(self, sinks: Sequence[Sink], rows: int) -> None:
        view = self.block.view(slice(0, rows))
        for sink in sinks:
            sink(view, self.block_start)
        self.block_start += rows
        for _, array in self.block.columns():
            array.fill(np.nan)
