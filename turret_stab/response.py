"""Frequency responses by stepped sines, measured on the simulation and predicted by the linear loop.

Two responses per axis, each one run per frequency (``turret-stab response``; :func:`plant`,
:func:`isolation`, :func:`measure`):

* **plant** (rad/s per N m): from the axis's motor torque to its measured rate, what the controller
  reads (the gyro on the load, its low-pass and delay included), with the loop opened: C(s) = 0, no
  compensation, no observers, the torque limit kept; the hull moves as the scenario says (a hull at
  rest gives the clean plant). A sine of torque is injected at the motor (:mod:`turret_stab.excitation`).
  The input is the motor torque as the motor applies it, held over each control period: its
  fundamental is ``U_k (1 - exp(-j w T)) / (j w T)`` for samples of phasor ``U_k``, so a rigid axis
  measures ``1 / (J j w)`` exactly (not the hold's half-sample lag ``w T / 2``). On the two-axis
  gun-referenced azimuth the input is the motor's torque (the controller's times the secant) and the
  output the bore's traverse rate, so the plant carries ``cos(el)``. The measured rate is the raw gyro
  reading of the trace put through the loop's own filter and delay (the same recursion, from rest).
* **isolation** (1): the stabilized body's rate over its base's rate with the loop closed as the
  scenario has it (friction, compensation, noise), the base driven by one sine: the hull yaw for
  azimuth (the one-axis turret's hull too), the hull pitch for elevation, the scenario's other hull
  motion removed.

Each run discards a settling time, at least :data:`SETTLE_PERIODS` periods and
:data:`SETTLE_TIME_CONSTANTS` time constants of the slowest mode of the linear loop that decays within
:data:`DRIFT_TIME` (slower ones are drift), then fits ``a + b t + c cos(w t) + d sin(w t)`` to a window
of whole periods (at least :data:`MEASURE_PERIODS` and :data:`MIN_WINDOW` s) of input and output by least
squares: the single-bin DFT with a mean and a linear drift removed (an open-loop integrator wanders). The
fit's rms residual over the output's amplitude is reported as ``residual``: the friction's distortion
and the noise, the measure of how linear the point is. The excitation starts with a raised-cosine ramp
over :data:`RAMP_PERIODS` periods, which excites a drive's resonance much less than a step.

Default torque amplitude (``amplitude=None``): per frequency, :data:`FRICTION_RATIO` times the larger of
the bearing's breakaway friction (Coulomb plus Stribeck, or MuJoCo's frictionloss) and
:data:`FLOOR_ACCELERATION` x J, divided by ``r(w) = |J_l j w G(j w)|``, the share of the motor torque
that accelerates the load (1 on a rigid axis, falling above a drive's resonance): the load's inertial
torque is then 100 times its friction, the response mostly in sliding (a Coulomb friction F lags a
rigid plant by about ``4 F / (pi A)`` rad, 0.7 degrees). At most 0.9 x the axis's torque limit.

The linear prediction (python-control, the ``control`` extra) is the pre-check's model
(:mod:`turret_stab.stability`): the plant sampled with a zero-order hold (drive, torque lag, a viscous
bearing ``b``: the friction's viscous coefficient), the gyro's low-pass and delay, the Tustin controller
times J, the observer's rate dynamics when v_hat is fed back; friction's other terms and compensation
left out. Each block is evaluated at ``z = exp(j w T)``; the base enters the load as ``b (v_base -
v_load)``; both inputs are continuous sines, so the hold's response is divided out (exact for the torque,
to ``(w T)^2 / 12`` for the base). Mass coupling of the base's motion (the gun's unbalance) is not in it.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import signal
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ScenarioError, SimulationError, short_repr
from .units import MRAD, RATE, shown

SETTLE_PERIODS = 3
"""Periods of the sine discarded before the window, at least."""
SETTLE_TIME_CONSTANTS = 5.0
"""Time constants of the slowest decaying linear mode discarded before the window, at least."""
DRIFT_TIME = 5.0
"""s: a linear mode decaying slower than this is left to the fit's drift term instead of waited for."""
MEASURE_PERIODS = 4
"""Whole periods in the window, at least..."""
MIN_WINDOW = 0.5
"""... and at least this many seconds (the noise averages out as 1 / sqrt(samples))."""
RAMP_PERIODS = 1.5
"""Periods of the excitation's raised-cosine start."""
FRICTION_RATIO = 100.0
"""The default torque amplitude makes the load's inertial torque this many times its breakaway friction."""
FLOOR_ACCELERATION = 0.05
"""rad/s^2: the default amplitude's floor is this times J (N m), for a bearing without friction."""
LIMIT_SHARE = 0.9
"""The default amplitude is at most this share of the axis's torque limit."""
DEFAULT_BASE_AMPLITUDE = 0.05
"""rad/s: the base rate's amplitude of the isolation runs (a tracked hull's yaw or pitch rate)."""
MAX_FREQUENCIES = 1000
LINE_POINTS = 400
"""Frequencies of the predicted line in the figures."""
KINDS = ("plant", "isolation")


# --- the scenario of each run --------------------------------------------------------------------------


def _scenario(scenario: Any) -> Any:
    from .scenario import Scenario, load_scenario

    if isinstance(scenario, (str, Path)):
        return load_scenario(scenario)
    if not isinstance(scenario, Scenario):
        raise ScenarioError([f"scenario: expected a Scenario or a scenario file (got {short_repr(scenario)})"])
    return scenario


def axis_name(scenario: Any, axis: str | None) -> str:
    """``axis``, or the scenario's first axis; a :class:`ScenarioError` naming the axes if it has no such axis."""
    names = [a.name for a in scenario.axes]
    if axis is None:
        return names[0]
    if axis not in names:
        raise ScenarioError([f"--axis: unknown axis (got {short_repr(axis)}, expected one of {', '.join(names)})"])
    return axis


def check_frequencies(frequencies_hz: Any, period: float) -> np.ndarray:
    """The frequencies (Hz) as an array, or a :class:`ScenarioError`: 1 to :data:`MAX_FREQUENCIES` finite
    values, each > 0 and below the Nyquist frequency of the control period ``period`` (s)."""
    try:
        f = np.asarray(frequencies_hz, dtype=float).ravel()
    except (TypeError, ValueError):
        raise ScenarioError([f"frequencies: expected numbers in Hz (got {short_repr(frequencies_hz)})"]) from None
    nyquist = 0.5 / period
    if not 1 <= len(f) <= MAX_FREQUENCIES:
        raise ScenarioError([f"frequencies: expected 1 to {MAX_FREQUENCIES} values (got {len(f)})"])
    bad = [x for x in f if not (math.isfinite(x) and 0.0 < x < nyquist)]
    if bad:
        raise ScenarioError([f"frequencies: out of range (got {bad[0]:g} Hz, expected > 0 and below the Nyquist "
                             f"frequency of the control period, {nyquist:g} Hz)"])  # fmt: skip
    return f


def open_loop(scenario: Any, axis: str) -> Any:
    """``scenario`` with the loop of ``axis`` opened: C(s) = 0 on the measured rate (its torque limit kept), no
    compensation, no observers. A passive axis gets the zero controller, so that a torque can be injected.

    Why a zero C(s) and not a switch of its own: it runs the loop's own code path, unchanged on both
    backends, and every model of the loop (the pre-check, the prediction) reads it as what it is."""
    from .controller import ControllerSpec
    from .scenario import CompensationSpec

    limit = getattr(scenario.axis(axis).controller, "torque_limit", None)  # of any controller kind
    opened = ControllerSpec(num=(0.0,), den=(1.0,), feedback="measured", torque_limit=limit)
    return scenario.replace_axis(axis, controller=opened, compensation=CompensationSpec(), observers=())


def base_sine(scenario: Any, axis: str, amplitude: float, frequency: float) -> Any:
    """The hull motion of an isolation run: one sine of the base rate (rad/s) about ``axis``, nothing else."""
    from .disturbance import Harmonics, Prescribed

    if scenario.vehicle is None and len(scenario.axes) == 1:
        return Harmonics(amplitude=(amplitude,), frequency=(frequency,), phase=(0.0,))
    dof = "yaw" if axis == "azimuth" else "pitch"
    return Prescribed(**{f"{dof}_amplitude": (amplitude,), f"{dof}_frequency": (frequency,), f"{dof}_phase": (0.0,)})


# --- the linear model (numpy; python-control for the prediction) ---------------------------------------


def breakaway(friction: Any) -> float:
    """N m: the friction's level at the start of sliding (Coulomb plus Stribeck, or MuJoCo's frictionloss)."""
    if friction is None:
        return 0.0
    level = getattr(friction, "coulomb", 0.0) + getattr(friction, "stribeck", 0.0)
    return float(level or getattr(friction, "frictionloss", 0.0))


def viscous_coefficient(friction: Any) -> float:
    """N m s/rad: the friction's linear part in sliding (``viscous``; LuGre's ``sigma2``; MuJoCo's ``damping``)."""
    if friction is None:
        return 0.0
    for name in ("viscous", "sigma2", "damping"):
        if hasattr(friction, name):
            return float(getattr(friction, name))
    return 0.0


@dataclass(frozen=True)
class Linear:
    """An axis's linear model: its spec, the control period T (s), J and the load's J_l (kg m^2), the viscous
    bearing b (N m s/rad), the output's gain (``cos(el)`` for the gun-referenced azimuth, else 1), and the
    continuous plant ``(a, b, c)`` from the motor torque to the load's rate (:func:`stability.continuous_plant`)."""

    spec: Any
    period: float
    timestep: float
    inertia: float
    load_inertia: float
    viscous: float
    gain: float
    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    description: str

    def load_response(self, w: np.ndarray) -> np.ndarray:
        """The continuous plant's ``G(j w)`` (rad/s per N m, the load's rate) at ``w`` (rad/s)."""
        n = self.a.shape[0]
        return np.array([(self.c @ np.linalg.solve(1j * x * np.eye(n) - self.a, self.b))[0, 0] for x in w])

    @property
    def base_input(self) -> np.ndarray:
        """The continuous plant's input column of the base's rate (1/s per rad/s): ``b / J`` into the rigid
        load's rate. On a compliant drive the geared rotor's rate is relative to the base (the base drags it),
        the load's is inertial: the base's rate enters the twist (``+1``), the rotor (``-c / J_m``) and the
        load (``(c + b) / J_l``)."""
        drive = self.spec.drive
        if drive is None:
            return self.c.T * (self.viscous / self.load_inertia)
        column = np.zeros((self.a.shape[0], 1))
        column[:3, 0] = (1.0, -drive.damping / drive.motor_inertia, (drive.damping + self.viscous) / self.load_inertia)
        return column

    @property
    def resonance_hz(self) -> float | None:
        """Hz: the drive's resonance ``sqrt(k (1/Jm + 1/Jl))``, None for a rigid axis."""
        drive = self.spec.drive
        return None if drive is None else drive.resonance(self.load_inertia) / (2 * math.pi)

    @property
    def antiresonance_hz(self) -> float | None:
        """Hz: the drive's antiresonance ``sqrt(k / Jl)`` (a zero of the motor side's response, not of this plant)."""
        drive = self.spec.drive
        return None if drive is None else math.sqrt(drive.stiffness / self.load_inertia) / (2 * math.pi)


def linear_model(scenario: Any, axis: str) -> Linear:
    """The linear model of ``axis`` of ``scenario`` (see :class:`Linear`)."""
    from .scenario import load_model
    from .stability import continuous_plant

    spec = scenario.axis(axis)
    tm = load_model(scenario)
    am = tm.axis(axis)
    load = am.load_inertia if am.compliant else am.inertia
    viscous = viscous_coefficient(spec.friction)
    a, b, c, what = continuous_plant(spec, load, am.inertia, viscous)
    gain = 1.0
    if spec.resolved_reference(tm.layout.name) == "gun":
        gain = math.cos(tm.initial_qpos.get(tm.axis("elevation").qpos, 0.0))
    return Linear(spec, scenario.sim.period, scenario.sim.timestep, am.inertia, load, viscous, gain, a, b, c, what)


def settling_time_constant(poles_s: np.ndarray) -> float:
    """s: the slowest time constant ``-1 / Re(p)`` among continuous poles (1/s) that decay within
    :data:`DRIFT_TIME`; 0 if none does."""
    taus = [-1.0 / p.real for p in np.atleast_1d(poles_s) if p.real < 0.0 and -1.0 / p.real <= DRIFT_TIME]
    return max(taus, default=0.0)


def _plant_poles(linear: Linear) -> np.ndarray:
    poles = list(np.linalg.eigvals(linear.a))
    bandwidth = linear.spec.sensors.gyro_bandwidth
    if bandwidth > 0.0:
        poles.append(-2 * math.pi * bandwidth)
    return np.array(poles)


def _linear_form(linear: Linear) -> None:
    """A :class:`ScenarioError` if the axis's controller (a user's) has no linear form ``discrete(period,
    inertia)``, which the closed loop's settling time and its prediction are taken from."""
    controller = linear.spec.controller
    if controller is not None and not hasattr(controller, "discrete"):
        raise ScenarioError([f"isolation: the {linear.spec.name} axis's controller {type(controller).__name__} has "
                             "no linear form (discrete(period, inertia)); measure the plant alone (--only plant) or "
                             "give it one"])  # fmt: skip


def _loop_poles(linear: Linear) -> np.ndarray:
    """The closed loop's poles (1/s), from the pre-check's matrix; the plant's for a passive axis."""
    from .stability import closed_loop_matrix

    if linear.spec.controller is None:
        return _plant_poles(linear)
    _linear_form(linear)
    matrix, _, _ = closed_loop_matrix(linear.spec, linear.period, linear.inertia, linear.load_inertia, linear.viscous)
    z = np.linalg.eigvals(matrix)
    z = z[np.abs(z) > 0.0]
    return np.log(z.astype(complex)) / linear.period


def default_amplitudes(linear: Linear, frequencies_hz: np.ndarray) -> np.ndarray:
    """N m: the default torque amplitude at each frequency (see the module docstring)."""
    w = 2 * math.pi * np.asarray(frequencies_hz, dtype=float)
    level = FRICTION_RATIO * max(breakaway(linear.spec.friction), FLOOR_ACCELERATION * linear.inertia)
    share = linear.load_inertia * w * np.abs(linear.load_response(w))
    amplitude = level / np.maximum(share, 1e-12)
    limit = linear.spec.controller.torque_limit if linear.spec.controller is not None else None
    return np.minimum(amplitude, LIMIT_SHARE * limit) if limit else amplitude


def hold(w: np.ndarray, period: float) -> np.ndarray:
    """The zero-order hold's fundamental, ``(1 - exp(-j w T)) / (j w T)``: a held sequence of phasor U is a
    continuous signal whose component at w is ``U hold(w)``."""
    x = np.asarray(w, dtype=float) * period
    return -np.expm1(-1j * x) / (1j * x)


def _python_control():
    try:
        import control
    except ImportError:
        raise ScenarioError(
            ['the linear prediction needs python-control (pip install "turret-stab[control]")']
        ) from None
    return control


def _sensor(linear: Linear, z: np.ndarray, ctl) -> np.ndarray:
    """The gyro's low-pass and delay at ``z``: ``alpha z / (z - (1 - alpha))`` times ``z^-n``."""
    from .sensors import gyro_filter_gain

    sensors, period = linear.spec.sensors, linear.period
    response = np.ones_like(z)
    if sensors.gyro_bandwidth > 0.0:
        alpha = gyro_filter_gain(sensors.gyro_bandwidth, period)
        response = ctl.tf([alpha, 0.0], [1.0, alpha - 1.0], dt=period)(z)
    return response * z ** (-sensors.delay_samples)


def _discrete_plant(linear: Linear, ctl) -> tuple[Any, Any]:
    """(torque, base) -> load rate, each a python-control ``ss`` sampled with a zero-order hold at T."""
    from .stability import zoh

    ad, bd = zoh(linear.a, np.hstack([linear.b, linear.base_input]), linear.period)
    torque = ctl.ss(ad, bd[:, :1], linear.c, 0.0, dt=linear.period)
    base = ctl.ss(ad, bd[:, 1:], linear.c, 0.0, dt=linear.period)
    return torque, base


def _feedback(linear: Linear, z: np.ndarray, ctl) -> np.ndarray:
    """K(z), the loop's torque per measured rate (``u = -K y_m``): the Tustin C(z) (times J if per unit inertia);
    with v_hat fed back, ``C O_v / (1 + C O_u)`` for the observer's rate dynamics ``v_hat = O_u u + O_v y_m``."""

    controller, period = linear.spec.controller, linear.period
    if controller is None:
        return np.zeros_like(z)
    _linear_form(linear)
    b, a = (np.asarray(x, dtype=float) for x in controller.discrete(period, linear.inertia))  # Tustin for C(s)
    c = ctl.tf(list(b), list(a), dt=period)(z)
    name = controller.feedback_observer
    spec = linear.spec.observer(name) if name is not None else None
    if spec is None or not hasattr(spec, "rate_estimator"):
        return c  # v_m, or an observer without a linear model: treated as measured (as the pre-check does)
    from .observers import with_period

    a_o, b_u, b_v, c_o = with_period(spec.rate_estimator, period, linear.inertia)
    o_u = ctl.ss(a_o, b_u, c_o, 0.0, dt=period)(z)
    o_v = ctl.ss(a_o, b_v, c_o, 0.0, dt=period)(z)
    return c * o_v / (1.0 + c * o_u)


def _squeeze(x: Any) -> np.ndarray:
    return np.asarray(x, dtype=complex).reshape(-1)


def predicted_plant(scenario: Any, axis: str | None, frequencies_hz: Sequence[float]) -> np.ndarray:
    """The linear model's plant (rad/s per N m) at ``frequencies_hz``, as :func:`plant` measures it."""
    scenario = _scenario(scenario)
    linear = linear_model(scenario, axis_name(scenario, axis))
    return _predicted(linear, check_frequencies(frequencies_hz, linear.period))[0]


def predicted_isolation(scenario: Any, axis: str | None, frequencies_hz: Sequence[float]) -> np.ndarray:
    """The linear model's isolation at ``frequencies_hz``, as :func:`isolation` measures it."""
    scenario = _scenario(scenario)
    linear = linear_model(scenario, axis_name(scenario, axis))
    return _predicted(linear, check_frequencies(frequencies_hz, linear.period))[1]


def _predicted(linear: Linear, frequencies_hz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(plant, isolation) of the linear model at ``frequencies_hz``."""
    ctl = _python_control()
    w = 2 * math.pi * frequencies_hz
    z = np.exp(1j * w * linear.period)
    torque, base = _discrete_plant(linear, ctl)
    g_u, g_b = _squeeze(torque(z)), _squeeze(base(z))
    s = _squeeze(_sensor(linear, z, ctl))
    k = _squeeze(_feedback(linear, z, ctl))
    plant = linear.gain * g_u * s / hold(w, linear.period)
    isolation = linear.gain * g_b / (1.0 + k * s * g_u) * (hold(w, linear.timestep) / hold(w, linear.period))
    return plant, isolation


# --- the measurement --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    """One stepped-sine run: ``scenario`` (already the run's: excitation or base sine, duration) and where
    its window is, in samples. ``key`` and ``time_limit`` as a :class:`~turret_stab.execution.RunSpec`'s."""

    key: str
    kind: str
    scenario: Any
    axis: str
    frequency: float
    settle: int
    window: int
    time_limit: float | None = None


def phasor(times: np.ndarray, values: np.ndarray, w: float) -> tuple[complex, float]:
    """(P, rms residual) of the least-squares fit ``a + b t + Re(P exp(j w t))`` to ``values`` at ``times``:
    the single-bin DFT with the mean and a linear drift removed."""
    t = np.asarray(times, dtype=float)
    mid, half = 0.5 * (t[0] + t[-1]), max(0.5 * (t[-1] - t[0]), 1e-300)
    basis = np.column_stack([np.ones_like(t), (t - mid) / half, np.cos(w * t), np.sin(w * t)])
    coefficients, *_ = np.linalg.lstsq(basis, values, rcond=None)
    residual = values - basis @ coefficients
    return complex(coefficients[2], -coefficients[3]), float(np.sqrt(np.mean(residual**2)))


def sensed(raw: np.ndarray, sensors: Any, period: float) -> np.ndarray:
    """The rate the loop reads from the raw gyro readings ``raw`` (from the run's first sample): the low-pass
    ``y[k] = y[k-1] + alpha (x[k] - y[k-1])`` from rest, then ``delay_samples`` of delay (zeros first)."""
    from scipy.signal import lfilter

    from .sensors import gyro_filter_gain

    out = np.asarray(raw, dtype=float)
    if sensors.gyro_bandwidth > 0.0:
        alpha = gyro_filter_gain(sensors.gyro_bandwidth, period)
        out = lfilter([alpha], [1.0, alpha - 1.0], out)
    n = sensors.delay_samples
    if n:
        out = np.concatenate([np.zeros(min(n, len(out))), out[: max(len(out) - n, 0)]])
    return out


def run_task(task: Task) -> dict[str, float]:
    """Run one task here; ``value`` (re, im) is its response, ``residual`` the fit's over the output's
    amplitude, ``input`` the input's amplitude (N m at the motor, or rad/s of the base)."""
    from .loop import ClosedLoop

    scenario, period = task.scenario, task.scenario.sim.period
    loop = ClosedLoop(scenario)
    n = loop.n_samples
    names = ("rate_measured", "control") if task.kind == "plant" else ("rate", "hull_rate")
    kept = {name: np.empty(n) for name in names}

    def keep(block, start: int) -> None:
        a = block.axes[task.axis]
        for name in names:
            kept[name][start : start + len(block)] = getattr(a, name)

    loop.run(sinks=[keep])
    window = slice(task.settle, task.settle + task.window)
    times = np.arange(n)[window] * period
    w = 2 * math.pi * task.frequency
    if task.kind == "plant":
        output = sensed(kept["rate_measured"], scenario.axis(task.axis).sensors, period)[window]
        source = kept["control"][window]
    else:
        output, source = kept["rate"][window], kept["hull_rate"][window]
    y, residual = phasor(times, output, w)
    u, _ = phasor(times, source, w)
    if task.kind == "plant":
        u = u * complex(hold(np.array([w]), period)[0])
    value = y / u if u != 0 else complex(math.nan, math.nan)
    relative = residual / abs(y) if y != 0 else (0.0 if residual == 0 else math.inf)
    return {"re": value.real, "im": value.imag, "residual": relative,
            "input": abs(u), "backend": loop.backend}  # fmt: skip


def _outcome(task: Task):
    from .execution import Outcome

    try:
        return Outcome(task.key, "ok", metrics=run_task(task))
    except SimulationError as exc:
        return Outcome(task.key, "diverged", message=str(exc))
    except Exception as exc:  # reported by the parent, which stops the measurement
        return Outcome(task.key, "error", message=f"{type(exc).__name__}: {exc}")


def _worker_main(conn: Any, plugins: Sequence[str] = ()) -> None:
    """A local worker of :func:`measure` (``LocalPool.worker_main``): a task in, its outcome out. ``plugins``
    (the parent's, :func:`~turret_stab.plugins.imported`) are imported first: a task's scenario may hold their
    components (a plugin file's module exists in a process only once it is imported)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if plugins:
        from .plugins import load_all

        load_all(list(plugins), "plugin", indexed=False)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        conn.send(_outcome(task))


def _timing(frequency: float, tau: float, period: float) -> tuple[int, int]:
    """(settling samples, window samples) of a run at ``frequency`` (Hz) whose linear loop settles with ``tau``."""
    settle = max(SETTLE_PERIODS / frequency, SETTLE_TIME_CONSTANTS * tau)
    periods = max(MEASURE_PERIODS, math.ceil(MIN_WINDOW * frequency))
    return math.ceil(settle / period), max(2, round(periods / (frequency * period)))


def _with_run(scenario: Any, samples: int, backend: str | None) -> Any:
    """``scenario`` as one run of ``samples`` control samples, measured from the start, on ``backend``."""
    sim = scenario.sim if backend is None else dataclasses.replace(scenario.sim, backend=backend)
    return dataclasses.replace(scenario, duration=samples * scenario.sim.period, metrics_start=0.0, sim=sim)


def plan(scenario: Any, axis: str, frequencies_hz: np.ndarray, kinds: Sequence[str] = KINDS,
         amplitude: float | None = None, base_amplitude: float = DEFAULT_BASE_AMPLITUDE,
         backend: str | None = None) -> tuple[list[Task], np.ndarray]:  # fmt: skip
    """The runs of a measurement and the torque amplitude (N m) of each plant run."""
    from .excitation import ExcitationSpec

    linear = linear_model(scenario, axis)
    period = linear.period
    amplitudes = (default_amplitudes(linear, frequencies_hz) if amplitude is None
                  else np.full(len(frequencies_hz), float(amplitude)))  # fmt: skip
    tasks = []
    if "plant" in kinds:
        opened = open_loop(scenario, axis)
        tau = settling_time_constant(_plant_poles(linear))
        for i, f in enumerate(frequencies_hz):
            settle, window = _timing(f, tau, period)
            excitation = ExcitationSpec(amplitude=(float(amplitudes[i]),), frequency=(float(f),),
                                        phase=(math.pi / 2,), ramp=RAMP_PERIODS / f)  # fmt: skip
            run = _with_run(opened.replace_axis(axis, excitation=excitation), settle + window, backend)
            tasks.append(Task(f"plant {i + 1}: {f:.6g} Hz", "plant", run, axis, float(f), settle, window))
    if "isolation" in kinds:
        tau = settling_time_constant(_loop_poles(linear))
        for i, f in enumerate(frequencies_hz):
            settle, window = _timing(f, tau, period)
            moved = dataclasses.replace(scenario, hull=base_sine(scenario, axis, base_amplitude, float(f)))
            run = _with_run(moved, settle + window, backend)
            tasks.append(Task(f"isolation {i + 1}: {f:.6g} Hz", "isolation", run, axis, float(f), settle, window))
    return tasks, amplitudes


@dataclass
class Response:
    """A measured frequency response (:func:`measure`): per frequency (Hz) the complex plant (rad/s per N m)
    and isolation, their linear predictions (None without python-control or when not measured), the fits'
    residuals, the torque amplitudes (N m) and the base amplitude (rad/s)."""

    scenario: str
    axis: str
    frequencies: np.ndarray
    plant: np.ndarray | None
    isolation: np.ndarray | None
    plant_predicted: np.ndarray | None
    isolation_predicted: np.ndarray | None
    plant_residual: np.ndarray | None
    isolation_residual: np.ndarray | None
    amplitudes: np.ndarray
    base_amplitude: float
    settle_s: dict[str, np.ndarray]
    window_s: dict[str, np.ndarray]
    linear: Linear
    backend: str
    prediction_note: str | None = None
    """Why there is no prediction (python-control missing), or None."""
    line_frequencies: np.ndarray | None = None
    """Hz: a dense grid over the measured range, where the prediction is drawn."""
    line_plant: np.ndarray | None = None
    line_isolation: np.ndarray | None = None


def measure(scenario: Any, axis: str | None, frequencies_hz: Sequence[float], *, kinds: Sequence[str] = KINDS,
            amplitude: float | None = None, base_amplitude: float = DEFAULT_BASE_AMPLITUDE,
            backend: str | None = None, jobs: int = 1, predict: bool = True,
            report: Callable[[str], None] | None = None) -> Response:  # fmt: skip
    """Measure the plant and/or the isolation of ``axis`` at ``frequencies_hz`` (one run per frequency and kind,
    on ``jobs`` local worker processes), and predict them when ``predict`` and python-control is installed.
    ``amplitude`` (N m) replaces the default torque schedule; ``base_amplitude`` is the base sine's (rad/s)."""
    scenario = _scenario(scenario)
    axis = axis_name(scenario, axis)
    kinds = tuple(kinds)
    if not kinds or any(k not in KINDS for k in kinds):
        raise ScenarioError([f"kinds: expected some of {', '.join(KINDS)} (got {short_repr(kinds)})"])
    frequencies = check_frequencies(frequencies_hz, scenario.sim.period)
    for name, value in (("amplitude", amplitude), ("base_amplitude", base_amplitude)):
        if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ScenarioError([f"{name}: expected a positive finite number (got {short_repr(value)})"])
    tasks, amplitudes = plan(scenario, axis, frequencies, kinds, amplitude, base_amplitude, backend)
    results = _execute(tasks, jobs, report)
    linear = linear_model(scenario, axis)

    def values(kind: str) -> tuple[np.ndarray | None, np.ndarray | None]:
        if kind not in kinds:
            return None, None
        rows = [results[t.key] for t in tasks if t.kind == kind]
        return np.array([complex(r["re"], r["im"]) for r in rows]), np.array([r["residual"] for r in rows])

    (plant_values, plant_residual), (iso_values, iso_residual) = values("plant"), values("isolation")
    predicted, line, note = (None, None), (None, None), None
    nyquist = 0.5 / linear.period
    grid = np.geomspace(frequencies.min() / 1.25, min(frequencies.max() * 1.25, 0.999 * nyquist), LINE_POINTS)
    if predict:
        try:
            predicted, line = _predicted(linear, frequencies), _predicted(linear, grid)
        except ScenarioError as exc:
            note = str(exc)
    timing = {kind: [t for t in tasks if t.kind == kind] for kind in kinds}
    return Response(
        scenario=scenario.name, axis=axis, frequencies=frequencies, plant=plant_values, isolation=iso_values,
        plant_predicted=predicted[0] if "plant" in kinds else None,
        isolation_predicted=predicted[1] if "isolation" in kinds else None,
        plant_residual=plant_residual, isolation_residual=iso_residual, amplitudes=amplitudes,
        base_amplitude=float(base_amplitude),
        settle_s={k: np.array([t.settle for t in v]) * linear.period for k, v in timing.items()},
        window_s={k: np.array([t.window for t in v]) * linear.period for k, v in timing.items()},
        linear=linear, backend=str(results[tasks[0].key]["backend"]), prediction_note=note,
        line_frequencies=grid if line[0] is not None else None,
        line_plant=line[0] if "plant" in kinds else None, line_isolation=line[1] if "isolation" in kinds else None,
    )  # fmt: skip


def _execute(tasks: list[Task], jobs: int, report: Callable[[str], None] | None) -> dict[str, dict]:
    """Every task's result by key, here (``jobs`` = 1) or on local workers; the first failure raises."""
    from .execution import LocalPool

    results: dict[str, dict] = {}

    def done(outcome) -> None:
        if outcome.status == "diverged":
            raise SimulationError(f"{outcome.key}: {outcome.message}")
        if outcome.status != "ok":
            raise ScenarioError([f"{outcome.key}: the run failed ({outcome.status}: {outcome.message})"])
        results[outcome.key] = outcome.metrics
        if report is not None:
            report(f"response: {outcome.key} done [{len(results)}/{len(tasks)}]")

    if jobs <= 1 or len(tasks) <= 1:
        for task in tasks:
            try:
                metrics = run_task(task)
            except SimulationError as exc:
                raise SimulationError(f"{task.key}: {exc}", exc.time, exc.signal) from None
            done(_Done(task.key, metrics))
        return results
    from .execution import available_cores
    from .plugins import imported

    pool = LocalPool(min(jobs, len(tasks), available_cores()))
    pool.worker_main = functools.partial(_worker_main, plugins=imported())
    with pool:
        pool.execute(tasks, done)
    return results


@dataclass(frozen=True)
class _Done:
    key: str
    metrics: dict
    status: str = "ok"
    message: str = ""


def plant(scenario: Any, axis: str | None, frequencies_hz: Sequence[float], **options: Any) -> np.ndarray:
    """The measured plant (complex, rad/s per N m) of ``axis`` at ``frequencies_hz`` (Hz): from the motor torque to
    the measured rate, the loop opened (see the module docstring). ``options`` as :func:`measure`'s."""
    return measure(scenario, axis, frequencies_hz, kinds=("plant",), predict=False, **options).plant


def isolation(scenario: Any, axis: str | None, frequencies_hz: Sequence[float], **options: Any) -> np.ndarray:
    """The measured isolation (complex, 1) of ``axis`` at ``frequencies_hz`` (Hz): the stabilized rate over the base
    rate, the loop closed, the base driven by a sine. ``options`` as :func:`measure`'s."""
    return measure(scenario, axis, frequencies_hz, kinds=("isolation",), predict=False, **options).isolation


# --- outputs -----------------------------------------------------------------------------------------

CSV_FILE, JSON_FILE, PLANT_FIGURE, ISOLATION_FIGURE = "response.csv", "response.json", "plant.png", "isolation.png"
CSV_COLUMNS = (
    "frequency_hz", "plant_magnitude", "plant_phase_deg", "plant_predicted_magnitude", "plant_predicted_phase_deg",
    "plant_residual", "torque_amplitude_nm", "isolation_magnitude", "isolation_phase_deg",
    "isolation_predicted_magnitude", "isolation_predicted_phase_deg", "isolation_residual",
)  # fmt: skip
"""response.csv: magnitudes in rad/s per N m (plant) and 1 (isolation), phases in degrees in (-180, 180],
residuals relative to the output's amplitude; an empty cell where there is no value."""


def _finite(x: Any) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _polar(values: np.ndarray | None, i: int) -> tuple[float | None, float | None]:
    if values is None:
        return None, None
    v = complex(values[i])
    return _finite(abs(v)), _finite(math.degrees(math.atan2(v.imag, v.real)))


def rows(result: Response) -> list[dict[str, float | None]]:
    """One dict per frequency with :data:`CSV_COLUMNS`."""
    out = []
    for i, f in enumerate(result.frequencies):
        row: dict[str, float | None] = {"frequency_hz": float(f)}
        for kind in KINDS:
            measured, predicted = getattr(result, kind), getattr(result, f"{kind}_predicted")
            row[f"{kind}_magnitude"], row[f"{kind}_phase_deg"] = _polar(measured, i)
            row[f"{kind}_predicted_magnitude"], row[f"{kind}_predicted_phase_deg"] = _polar(predicted, i)
            residual = getattr(result, f"{kind}_residual")
            row[f"{kind}_residual"] = _finite(residual[i]) if residual is not None else None
        row["torque_amplitude_nm"] = float(result.amplitudes[i]) if result.plant is not None else None
        out.append({name: row[name] for name in CSV_COLUMNS})
    return out


def agreement(measured: np.ndarray | None, predicted: np.ndarray | None) -> dict[str, float | None]:
    """The largest magnitude ratio error ``| |m / p| - 1 |`` and phase difference (degrees) over the points."""
    if measured is None or predicted is None:
        return {"max_magnitude_error": None, "max_phase_error_deg": None}
    ratio = measured / predicted
    return {"max_magnitude_error": _finite(np.max(np.abs(np.abs(ratio) - 1.0))),
            "max_phase_error_deg": _finite(np.max(np.abs(np.degrees(np.angle(ratio)))))}  # fmt: skip


def summary(result: Response) -> dict[str, Any]:
    """response.json: what was measured, how, and the points (see :data:`CSV_COLUMNS`)."""
    linear = result.linear
    return {
        "scenario": result.scenario, "axis": result.axis, "backend": result.backend,
        "linear_model": linear.description, "viscous_bearing_nm_s_per_rad": linear.viscous,
        "inertia_kg_m2": linear.inertia, "load_inertia_kg_m2": linear.load_inertia, "output_gain": linear.gain,
        "control_period_s": linear.period, "resonance_hz": linear.resonance_hz,
        "antiresonance_hz": linear.antiresonance_hz, "base_amplitude_rad_s": result.base_amplitude,
        "prediction": result.prediction_note or "python-control",
        "settle_s": {k: v.tolist() for k, v in result.settle_s.items()},
        "window_s": {k: v.tolist() for k, v in result.window_s.items()},
        "agreement": {kind: agreement(getattr(result, kind), getattr(result, f"{kind}_predicted")) for kind in KINDS
                      if getattr(result, kind) is not None},
        "points": rows(result),
    }  # fmt: skip


def write_outputs(result: Response, folder: Path, figures: bool = True, title: str | None = None) -> list[str]:
    """response.csv, response.json and (``figures``) plant.png and isolation.png in ``folder``, titled with
    ``title`` (default the scenario's name; the CLI gives its name and overrides); the names written."""
    import csv
    import json

    table = rows(result)
    with open(folder / CSV_FILE, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(CSV_COLUMNS)
        for row in table:
            writer.writerow(["" if row[c] is None else f"{row[c]:.10g}" for c in CSV_COLUMNS])
    (folder / JSON_FILE).write_text(json.dumps(summary(result), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    written = [CSV_FILE, JSON_FILE]
    if figures:
        from .figures import bode

        linear = result.linear
        markers = {f"drive resonance {linear.resonance_hz:.4g} Hz": linear.resonance_hz} if linear.resonance_hz else {}
        visible = {
            k: v for k, v in markers.items() if result.frequencies.min() / 2 <= v <= result.frequencies.max() * 2
        }
        label = f"linear prediction (viscous bearing {linear.viscous:g} N m s/rad, no Coulomb friction)"
        if result.plant is not None:  # in the display units: mrad/s per N m
            bode(folder / PLANT_FIGURE, result.frequencies, result.plant, result.line_frequencies, result.line_plant,
                 f"{title or result.scenario}, {result.axis}: plant, motor torque to measured rate (loop open)",
                 PLANT_UNIT, visible, label, scale=MRAD)  # fmt: skip
            written.append(PLANT_FIGURE)
        if result.isolation is not None:
            what = (f"{title or result.scenario}, {result.axis}: isolation, stabilized rate over base rate (loop "
                    f"closed, base sine {_base(result)})")  # fmt: skip
            bode(folder / ISOLATION_FIGURE, result.frequencies, result.isolation, result.line_frequencies,
                 result.line_isolation, what, "", visible, label)  # fmt: skip
            written.append(ISOLATION_FIGURE)
    return written


PLANT_UNIT = "mrad/s per N m"
"""The plant's display unit (:mod:`turret_stab.units`: rates in mrad/s) in the table and plant.png; 60 dB above
the rad/s per N m of response.csv and response.json."""


def _base(result: Response) -> str:
    """The base sine's rate amplitude in the display unit: ``50 mrad/s``."""
    return f"{shown(result.base_amplitude, 'rate_rms')} {RATE}"


def format_table(result: Response) -> str:
    """The printed table: per frequency the plant (dB re 1 mrad/s per N m: :data:`PLANT_UNIT`) and the isolation
    (dB of a ratio) in dB and degrees, measured and predicted."""

    def cell(value: float | None, fmt: str) -> str:
        return "n/a".rjust(int(fmt.split(".")[0])) if value is None else format(value, fmt)

    def db(value: float | None, kind: str) -> float | None:
        scale = MRAD if kind == "plant" else 1.0
        return None if value is None or value <= 0 else 20 * math.log10(value * scale)

    lines = [f"scenario {result.scenario}, axis {result.axis}: {result.linear.description}; backend {result.backend}",
             f"  plant dB re 1 {PLANT_UNIT} (response.csv: rad/s per N m); isolation dB of the stabilized rate over "
             f"the base's (base sine {_base(result)})",
             f"  {'Hz':>9}  {'plant dB':>9} {'deg':>7} {'pred dB':>9} {'deg':>7} {'resid':>7}   "
             f"{'isol dB':>8} {'deg':>7} {'pred dB':>8} {'deg':>7} {'resid':>7}"]  # fmt: skip
    for r in rows(result):
        cells = [f"  {r['frequency_hz']:9.4g} "]
        for kind, width in (("plant", 9), ("isolation", 8)):
            cells += [
                cell(db(r[f"{kind}_magnitude"], kind), f"{width}.2f"),
                cell(r[f"{kind}_phase_deg"], "7.1f"),
                cell(db(r[f"{kind}_predicted_magnitude"], kind), f"{width}.2f"),
                cell(r[f"{kind}_predicted_phase_deg"], "7.1f"),
                cell(r[f"{kind}_residual"], "7.2g") + "  ",
            ]
        lines.append(" ".join(cells).rstrip())
    if result.prediction_note:
        lines.append(f"  no linear prediction: {result.prediction_note}")
    return "\n".join(lines)
