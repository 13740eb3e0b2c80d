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

The trace holds one row per control sample at ``t_k = k * control_period``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import mujoco
import numpy as np

from .controller import DiscreteController
from .friction import sign
from .model import TurretModel
from .scenario import Scenario
from .sensors import noise_samples

Progress = Callable[[float, float], None]
"""Called as ``progress(simulated_time_s, duration_s)`` during a run."""

SampleSink = Callable[["Trace", int, int], None]
"""Called as ``sink(trace, start, stop)`` when trace rows ``start:stop`` are final."""

SINK_CHUNK_S = 1.0
"""Simulated seconds between progress reports and sink calls."""


@dataclass
class Trace:
    """Time series of a run, one value per control sample (SI units: s, rad/s, rad, N m)."""

    time: np.ndarray
    rate: np.ndarray
    """Absolute turret rate v (true), rad/s."""
    rate_measured: np.ndarray
    """Measured turret rate v_m = v + n (Eq. 24), rad/s."""
    hull_rate_command: np.ndarray
    """Commanded hull rate v_d(t), rad/s."""
    hull_rate: np.ndarray
    """Actual hull rate (true), rad/s."""
    hull_rate_measured: np.ndarray
    """Measured hull rate (hull gyro with its noise), rad/s; not used by the paper's loop."""
    relative_rate: np.ndarray
    """Relative rate v_r = v - v_d across the bearing (true), rad/s."""
    relative_rate_measured: np.ndarray
    """Measured relative rate, the source of s(v_r), rad/s."""
    angle: np.ndarray
    """Absolute turret azimuth (the integral of v), rad."""
    hull_angle: np.ndarray
    """Hull yaw angle, rad."""
    control: np.ndarray
    """Total motor torque u = u_f + compensation, N m."""
    control_feedback: np.ndarray
    """Feedback torque u_f from C(s), N m."""
    control_compensation: np.ndarray
    """Compensation torque f_hat s(v_r) (Eq. 19), N m."""
    friction: np.ndarray
    """Friction torque Fr(v_r) applied at the bearing, N m (opposes v_r)."""
    estimate: dict[str, np.ndarray] = field(default_factory=dict)
    """Per observer: Coulomb friction estimate f_hat, N m."""
    rate_estimate: dict[str, np.ndarray] = field(default_factory=dict)
    """Per observer: rate estimate v_hat, rad/s (NaN where the observer has none)."""

    def __len__(self) -> int:
        return len(self.time)


class SimulationError(RuntimeError):
    """MuJoCo flagged the simulation as unstable (it then resets the state): results are invalid."""


def check_warnings(d: mujoco.MjData) -> None:
    """Raise :class:`SimulationError` if MuJoCo raised an instability warning during the run."""
    for kind in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL, mujoco.mjtWarning.mjWARN_BADQPOS):
        info = d.warning[int(kind)]
        if info.number > 0:
            raise SimulationError(
                f"MuJoCo warning {kind.name} at t = {d.time:.6g} s (DOF/element {info.lastinfo}): "
                "the simulation became unstable"
            )


@contextmanager
def installed_callbacks(passive: Callable, control: Callable) -> Iterator[None]:
    """Install MuJoCo's process-global passive and control callbacks; restore the previous ones."""
    previous = (mujoco.get_mjcb_passive(), mujoco.get_mjcb_control())
    mujoco.set_mjcb_passive(passive)
    mujoco.set_mjcb_control(control)
    try:
        yield
    finally:
        mujoco.set_mjcb_passive(previous[0])
        mujoco.set_mjcb_control(previous[1])


class ClosedLoop:
    """One run's model, components, callbacks and trace; :meth:`run` steps it to the end.

    Built from a scenario; ``passive`` and ``control`` are the MuJoCo callbacks, installed only
    inside :meth:`run` (or by a caller through :func:`installed_callbacks`).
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
        rng = np.random.default_rng(scenario.seed)
        noise = noise_samples(scenario.sensors.resolved(tm.sensor_noise()), n_samples, rng)

        friction_torque = scenario.friction.torque
        hull_rate = scenario.hull.rate
        self.controller = controller = DiscreteController.from_spec(scenario.controller, period)
        self.observers = observers = [spec.build(period) for spec in scenario.observers]
        names = [o.name for o in observers]
        comp = observers[names.index(scenario.compensation.observer)] if scenario.compensation.observer else None
        fb_name = scenario.controller.feedback_observer
        fb = observers[names.index(fb_name)] if fb_name else None

        self.trace = trace = Trace(*(np.full(n_samples, np.nan) for _ in range(14)))
        trace.time[:] = np.arange(n_samples) * period
        for name in names:
            trace.estimate[name] = np.full(n_samples, np.nan)
            trace.rate_estimate[name] = np.full(n_samples, np.nan)
        estimate_rows = [trace.estimate[n] for n in names]
        rate_rows = [trace.rate_estimate[n] for n in names]

        # Cached views of MjData arrays (their memory does not move during a run).
        qvel, qpos, qfrc_passive = d.qvel, d.qpos, d.qfrc_passive
        ctrl, sensordata = d.ctrl, d.sensordata
        turret_dof, hull_qpos, turret_qpos = tm.turret_dof, tm.hull_qpos, tm.turret_qpos
        hull_act, motor_act = tm.hull_actuator, tm.motor_actuator
        gyro_v, gyro_vd, rel_vr = tm.turret_gyro_z, tm.hull_gyro_z, tm.relative_rate
        n_v, n_vd, n_vr = noise["turret_gyro"], noise["hull_gyro"], noise["relative_rate"]
        timestep = sim.timestep
        inv_period = 1.0 / period

        # Initial state: hull at its commanded rate, turret at rest in inertial space.
        v_d0 = hull_rate(0.0)
        qvel[tm.hull_dof] = v_d0
        qvel[turret_dof] = -v_d0

        state = {"friction": 0.0, "last_sample": -1, "u_prev": 0.0}

        def passive(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            f = friction_torque(float(qvel[turret_dof]))
            qfrc_passive[turret_dof] -= f
            state["friction"] = f

        def control(_m: mujoco.MjModel, _d: mujoco.MjData) -> None:
            t = _d.time
            ctrl[hull_act] = hull_rate(t + timestep)
            k = int(t * inv_period + 1e-6)
            if k == state["last_sample"] or k >= n_samples:
                return
            state["last_sample"] = k
            v = float(sensordata[gyro_v])
            v_d = float(sensordata[gyro_vd])
            v_r = float(sensordata[rel_vr])
            v_m = v + float(n_v[k])
            v_rm = v_r + float(n_vr[k])
            s = sign(v_rm)
            u_prev = state["u_prev"]
            for i, obs in enumerate(observers):
                obs.update(u_prev, v_m, s)
                estimate_rows[i][k] = obs.f_hat
                rate_rows[i][k] = obs.v_hat
            feedback = fb.v_hat if fb is not None else v_m
            u_f = controller.update(0.0 - feedback)
            u_c = comp.f_hat * s if comp is not None else 0.0
            u = u_f + u_c
            ctrl[motor_act] = u
            state["u_prev"] = u
            trace.rate[k] = v
            trace.rate_measured[k] = v_m
            trace.hull_rate_command[k] = hull_rate(t)
            trace.hull_rate[k] = v_d
            trace.hull_rate_measured[k] = v_d + float(n_vd[k])
            trace.relative_rate[k] = v_r
            trace.relative_rate_measured[k] = v_rm
            hull_angle = float(qpos[hull_qpos])
            trace.angle[k] = hull_angle + float(qpos[turret_qpos])
            trace.hull_angle[k] = hull_angle
            trace.control[k] = u
            trace.control_feedback[k] = u_f
            trace.control_compensation[k] = u_c
            trace.friction[k] = state["friction"]

        self.passive = passive
        self.control = control

    def run(self, progress: Progress | None = None, sink: SampleSink | None = None) -> Trace:
        """Step to the end of the scenario with the callbacks installed; returns the trace.

        ``progress`` is called after each chunk of steps; ``sink(trace, start, stop)`` receives
        each finished range of trace rows (for example a recording written while the run goes on).
        """
        m, d = self.model, self.data
        sim = self.scenario.sim
        samples_per_chunk = max(1, round(SINK_CHUNK_S / sim.period))
        chunk = samples_per_chunk * sim.steps_per_control
        with installed_callbacks(self.passive, self.control):
            done = 0
            while done < self.n_steps:
                nstep = min(chunk, self.n_steps - done)
                mujoco.mj_step(m, d, nstep=nstep)
                check_warnings(d)
                if sink is not None:
                    sink(self.trace, done // sim.steps_per_control, (done + nstep) // sim.steps_per_control)
                done += nstep
                if progress is not None:
                    progress(done * sim.timestep, self.scenario.duration)
        return self.trace


def simulate(scenario: Scenario, progress: Progress | None = None) -> Trace:
    """Run ``scenario`` in MuJoCo and return its trace."""
    return ClosedLoop(scenario).run(progress)
