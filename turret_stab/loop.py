"""The closed loop: MuJoCo callbacks, control-period sampling, and the recorded trace.

Per MuJoCo step (``mj_step``):

* ``mjcb_passive`` adds the bearing friction ``-Fr(v_r)`` to ``qfrc_passive`` at the turret hinge
  DOF; as a joint torque it acts between hull and turret, so the hull feels the reaction.
* ``mjcb_control`` commands the hull servo with v_d(t + timestep) (the stiff servo reaches its
  command within the step, so the hull rate at every step start equals v_d), and, once per control
  sample k (derived from ``d.time``, so extra callback calls from ``mj_forward`` or multi-stage
  integrators never advance a state), it reads the sensors, adds noise (Eq. 24), updates every
  observer, runs the controller on ``0 - feedback`` and sets the motor torque
  ``u = u_f + f_hat s(v_r)`` (Eq. 19), held until the next sample.

Samples (one per control period, at ``t_k = k * control_period``) go into a block that is handed
to the run's sinks when full (see :mod:`turret_stab.trace`). A sample whose turret rate, torque or
observer estimate leaves the documented limits, or a MuJoCo instability, raises
:class:`SimulationError`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from .controller import DiscreteController
from .friction import sign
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
"""Simulated seconds per block of samples (progress reports and sink calls)."""

RATE_LIMIT = 1e3
"""rad/s: a turret rate beyond this (or not finite) stops the run as diverged."""
TORQUE_LIMIT = 1e6
"""N m: a motor torque beyond this (or not finite) stops the run as diverged."""
ESTIMATE_LIMIT = 1e6
"""N m or rad/s: an observer estimate beyond this (or not finite) stops the run as diverged."""


class SimulationError(RuntimeError):
    """The run diverged or MuJoCo flagged it unstable: its results are invalid.

    ``time`` is the simulated time in s, ``signal`` the offending signal; ``trace`` (set by
    :func:`turret_stab.run`) holds the samples up to the failure.
    """

    def __init__(self, message: str, time: float = float("nan"), signal: str = "") -> None:
        super().__init__(message)
        self.time = time
        self.signal = signal
        self.trace: Trace | None = None


def check_warnings(d: mujoco.MjData) -> None:
    """Raise :class:`SimulationError` if MuJoCo raised an instability warning during the run."""
    for kind in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQPOS):
        info = d.warning[int(kind)]
        if info.number > 0:
            raise SimulationError(
                f"MuJoCo warning {kind.name} at t = {d.time:.6g} s (DOF/element {info.lastinfo}): "
                "the simulation became unstable",
                time=d.time,
                signal=kind.name,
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
        self.block_samples = block_samples = max(1, min(n_samples, round(BLOCK_S / period)))
        self.noise = NoiseSource(scenario.sensors.resolved(tm.sensor_noise()), np.random.default_rng(scenario.seed))
        self.noise_block = {channel: np.zeros(block_samples) for channel in CHANNELS}
        self.block_start = 0

        friction_torque = scenario.friction.torque
        hull_rate = scenario.hull.rate
        self.controller = controller = DiscreteController.from_spec(scenario.controller, period)
        self.observers = observers = [spec.build(period) for spec in scenario.observers]
        names = [o.name for o in observers]
        comp = observers[names.index(scenario.compensation.observer)] if scenario.compensation.observer else None
        fb_name = scenario.controller.feedback_observer
        fb = observers[names.index(fb_name)] if fb_name else None

        self.block = block = Trace.empty(block_samples, names)
        estimate_rows = [block.estimate[n] for n in names]
        rate_rows = [block.rate_estimate[n] for n in names]

        # Cached views of MjData arrays (their memory does not move during a run).
        qvel, qpos, qfrc_passive = d.qvel, d.qpos, d.qfrc_passive
        ctrl, sensordata = d.ctrl, d.sensordata
        turret_dof, hull_qpos, turret_qpos = tm.turret_dof, tm.hull_qpos, tm.turret_qpos
        hull_act, motor_act = tm.hull_actuator, tm.motor_actuator
        gyro_v, gyro_vd, rel_vr = tm.turret_gyro_z, tm.hull_gyro_z, tm.relative_rate
        n_v, n_vd, n_vr = (self.noise_block[c] for c in CHANNELS)
        timestep = sim.timestep
        inv_period = 1.0 / period

        # Initial state: hull at its commanded rate, turret at rest in inertial space.
        v_d0 = hull_rate(0.0)
        qvel[tm.hull_dof] = v_d0
        qvel[turret_dof] = -v_d0

        friction_now = 0.0
        last_sample = -1
        u_prev = 0.0

        def passive(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            nonlocal friction_now
            f = friction_torque(float(qvel[turret_dof]))
            qfrc_passive[turret_dof] -= f
            friction_now = f

        def control(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            nonlocal last_sample, u_prev
            t = _d.time
            ctrl[hull_act] = hull_rate(t + timestep)
            k = int(t * inv_period + 1e-6)
            if k == last_sample or k >= n_samples:
                return
            if k < last_sample:
                raise SimulationError(
                    f"MuJoCo reset the simulation at sample {last_sample} (t = {last_sample * period:.6g} s): "
                    "the state became unstable",
                    time=last_sample * period,
                    signal="mujoco reset",
                )
            last_sample = k
            j = k - self.block_start
            v = float(sensordata[gyro_v])
            v_d = float(sensordata[gyro_vd])
            v_r = float(sensordata[rel_vr])
            v_m = v + float(n_v[j])
            v_rm = v_r + float(n_vr[j])
            s = sign(v_rm)
            for i, obs in enumerate(observers):
                obs.update(u_prev, v_m, s)
                estimate_rows[i][j] = obs.f_hat
                rate_rows[i][j] = obs.v_hat
            feedback = fb.v_hat if fb is not None else v_m
            u_f = controller.update(0.0 - feedback)
            u_c = comp.f_hat * s if comp is not None else 0.0
            u = u_f + u_c
            ctrl[motor_act] = u
            u_prev = u
            block.time[j] = k * period
            block.rate[j] = v
            block.rate_measured[j] = v_m
            block.hull_rate_command[j] = hull_rate(t)
            block.hull_rate[j] = v_d
            block.hull_rate_measured[j] = v_d + float(n_vd[j])
            block.relative_rate[j] = v_r
            block.relative_rate_measured[j] = v_rm
            hull_angle = float(qpos[hull_qpos])
            block.angle[j] = hull_angle + float(qpos[turret_qpos])
            block.hull_angle[j] = hull_angle
            block.control[j] = u
            block.control_feedback[j] = u_f
            block.control_compensation[j] = u_c
            block.friction[j] = friction_now
            if not (-RATE_LIMIT <= v <= RATE_LIMIT):
                raise SimulationError(
                    f"diverged at t = {t:.6g} s: turret rate v = {v:.6g} rad/s (limit {RATE_LIMIT:g})",
                    time=t,
                    signal="rate/v",
                )
            if not (-TORQUE_LIMIT <= u <= TORQUE_LIMIT):
                raise SimulationError(
                    f"diverged at t = {t:.6g} s: control torque u = {u:.6g} N m (limit {TORQUE_LIMIT:g})",
                    time=t,
                    signal="control/u",
                )
            for obs in observers:
                if not (-ESTIMATE_LIMIT <= obs.f_hat <= ESTIMATE_LIMIT):
                    raise SimulationError(
                        f"diverged at t = {t:.6g} s: observer {obs.name!r} estimate f_hat = {obs.f_hat:.6g} N m "
                        f"(limit {ESTIMATE_LIMIT:g})",
                        time=t,
                        signal=f"friction/estimate/{obs.name}",
                    )

        self.passive = passive
        self.control = control

    def run(self, progress: Progress | None = None, sinks: Sequence[Sink] = ()) -> None:
        """Step to the end of the scenario with the callbacks installed, feeding each block to ``sinks``.

        On a :class:`SimulationError` the samples up to the failure are fed to the sinks first.
        """
        m, d = self.model, self.data
        sim = self.scenario.sim
        chunk = self.block_samples * sim.steps_per_control
        with installed_callbacks(self.passive, self.control):
            done = 0
            while done < self.n_steps:
                self.noise.fill(self.noise_block)
                nstep = min(chunk, self.n_steps - done)
                try:
                    mujoco.mj_step(m, d, nstep=nstep)
                    check_warnings(d)
                except SimulationError:
                    self._flush(sinks, self._written_in_block())
                    raise
                done += nstep
                self._flush(sinks, nstep // sim.steps_per_control)
                if progress is not None:
                    progress(done * sim.timestep, self.scenario.duration)

    def _written_in_block(self) -> int:
        """Rows of the current block written so far (the time column is NaN after them)."""
        time = self.block.time
        written = np.flatnonzero(~np.isnan(time))
        return int(written[-1]) + 1 if len(written) else 0

    def _flush(self, sinks: Sequence[Sink], rows: int) -> None:
        view = self.block.view(slice(0, rows))
        for sink in sinks:
            sink(view, self.block_start)
        self.block_start += rows
        for _, array in self.block.columns():
            array.fill(np.nan)
