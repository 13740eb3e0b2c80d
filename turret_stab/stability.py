"""Stability pre-check: poles of the discrete closed loop of each axis, friction ignored.

Per axis the loop is a discrete linear system at the control period T:

* the plant (:func:`axis_plant`): from the controller's torque u, held over each period (a zero-order
  hold, exact), to the rate the axis's gyro measures. Rigid: ``J dv/dt = u``. With a compliant
  drive (:mod:`turret_stab.drive`) the two-inertia train, rotor ``Jm`` and load ``Jl`` coupled by the
  shaft's ``k`` and ``c`` (backlash taken up), the motor torque behind its first-order lag if any;
  the gyro is on the load. An optional viscous bearing ``b`` (N m s/rad, the frequency-response
  prediction's linear friction) acts on the load.
* the gyro's low-pass and transport delay (:class:`~turret_stab.sensors.SensorSpec`), as the loop runs them;
* the Tustin controller (times J when it is given per unit inertia), and, when the feedback is an
  observer's ``v_hat``, that observer's rate dynamics with s(v_r) = 0, driven by the measured rate;
* a compensation whose observer is linear (``compensation_model``: the disturbance observer, its Q on
  ``u[k-1] - J (v_m[k] - v_m[k-1]) / T`` added to the torque); a Coulomb observer's ``f_hat s(v_r)`` is
  left out (s(v_r) = 0), and the report says which.

J is the axis's (load plus rotor). Friction is left out, so a stable pre-check does not prove the
nonlinear loop stable; an unstable one means it is not. The report names the
frequency of the least stable mode, ``|arg z| / (2 pi T)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .observers import with_period
from .scenario import Scenario, load_model
from .sensors import gyro_filter_gain


@dataclass(frozen=True)
class StabilityReport:
    """Closed-loop poles (z-plane) and the largest magnitude."""

    poles: np.ndarray
    max_magnitude: float
    period: float
    feedback: str
    plant: str = "1/s"

    @property
    def stable(self) -> bool:
        return self.max_magnitude < 1.0 + 1e-9

    @property
    def mode_frequency(self) -> float:
        """Hz: the frequency of the pole of the largest magnitude (0 for a real pole)."""
        if len(self.poles) == 0:
            return 0.0
        z = self.poles[int(np.argmax(np.abs(self.poles)))]
        return abs(math.atan2(z.imag, z.real)) / (2 * math.pi * self.period)

    def message(self) -> str:
        state = "stable" if self.stable else "UNSTABLE"
        mode = f", a mode at {self.mode_frequency:.4g} Hz" if len(self.poles) else ""
        return (
            f"closed loop (plant {self.plant}, C(s) by Tustin at T = {self.period:g} s, feedback {self.feedback}, "
            f"friction ignored) is {state}: largest pole magnitude |z| = {self.max_magnitude:.6g}{mode}"
        )


@dataclass(frozen=True)
class DiscretePlant:
    """``x[k+1] = A x[k] + B u[k]``, measured ``y[k] = C x[k]`` (the load's rate) at period T."""

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray
    description: str


def continuous_plant(axis, load_inertia: float, inertia: float, viscous: float = 0.0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:  # fmt: skip
    """(A, B, C, description) of the axis's continuous plant from the commanded torque to the load's rate.

    ``load_inertia`` is the load's own J (kg m^2), ``inertia`` the axis's (load plus rotor); states:
    rigid ``[v]``; compliant ``[twist, rotor rate, load rate]`` and, with a torque lag, the motor torque.
    """
    drive = getattr(axis, "drive", None)
    if drive is None:
        return np.array([[-viscous / inertia]]), np.array([[1.0 / inertia]]), np.array([[1.0]]), "1/s"
    jm, jl, k, c = drive.motor_inertia, load_inertia, drive.stiffness, drive.damping
    a = np.array([
        [0.0, 1.0, -1.0],
        [-k / jm, -c / jm, c / jm],
        [k / jl, c / jl, -(c + viscous) / jl],
    ])  # fmt: skip
    b = np.array([[0.0], [1.0 / jm], [0.0]])
    what = f"two-inertia drive {math.sqrt(k * (1 / jm + 1 / jl)) / (2 * math.pi):.4g} Hz"
    if drive.torque_bandwidth > 0.0:
        rate = 2 * math.pi * drive.torque_bandwidth
        a = np.block([[a, b], [np.zeros((1, 3)), np.array([[-rate]])]])
        b = np.array([[0.0], [0.0], [0.0], [rate]])
        what += f", torque lag {drive.torque_bandwidth:g} Hz"
    return a, b, np.array([[0.0, 0.0, 1.0] + [0.0] * (a.shape[0] - 3)]), what


def zoh(a: np.ndarray, b: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """The zero-order-hold discretization ``(expm(A T), integral_0^T expm(A s) ds B)``."""
    from scipy.linalg import expm

    n, m = a.shape[0], b.shape[1]
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = a * period, b * period
    e = expm(block)
    return e[:n, :n], e[:n, n:]


def axis_plant(axis, period: float, load_inertia: float, inertia: float, viscous: float = 0.0) -> DiscretePlant:
    """The axis's plant (:func:`continuous_plant`) sampled at ``period`` s with a zero-order hold. The rigid
    plant without a bearing is ``v[k+1] = v[k] + T u[k] / J`` exactly."""
    a, b, c, what = continuous_plant(axis, load_inertia, inertia, viscous)
    if getattr(axis, "drive", None) is None and viscous == 0.0:
        return DiscretePlant(np.array([[1.0]]), np.array([[period / inertia]]), c, what)
    ad, bd = zoh(a, b, period)
    return DiscretePlant(ad, bd, c, what)


def closed_loop_poles(scenario: Scenario) -> StabilityReport:
    """Poles of the linear discrete closed loop of ``scenario`` at its control period: of every axis
    with a controller; the report is the axis with the largest pole magnitude."""
    model = load_model(scenario)
    reports = []
    unchecked = []
    for axis in scenario.axes:
        if axis.controller is None:
            continue
        if not hasattr(axis.controller, "discrete"):  # a user's controller without a linear form
            unchecked.append(f"{axis.name}: {type(axis.controller).__name__} has no linear form, not checked")
            continue
        am = model.axis(axis.name)
        report = axis_poles(axis, scenario.sim.period, am.inertia, am.load_inertia if am.compliant else am.inertia)
        if len(scenario.axes) > 1:
            report = dataclasses.replace(report, feedback=f"{axis.name}: {report.feedback}")
        reports.append(report)
    if not reports:
        what = "; ".join(unchecked) or "none (every axis is passive)"
        return StabilityReport(np.zeros(0), 0.0, scenario.sim.period, what)
    worst = max(reports, key=lambda r: r.max_magnitude)
    return dataclasses.replace(worst, feedback="; ".join([worst.feedback, *unchecked])) if unchecked else worst


def closed_loop_matrix(axis, period: float, inertia: float = 1.0, load_inertia: float | None = None,
                       viscous: float = 0.0) -> tuple[np.ndarray, str, str]:  # fmt: skip
    """(the closed loop's one-sample state matrix, the feedback's description, the plant's) of one axis:
    its plant (:func:`axis_plant`), the gyro's filter and delay, its controller (times J if per unit
    inertia) and, with v_hat feedback, that observer's rate dynamics with s(v_r) = 0."""
    controller = axis.controller
    b, a = (np.asarray(x, dtype=float) for x in controller.discrete(period, inertia))
    n = len(a) - 1
    plant = axis_plant(axis, period, inertia if load_inertia is None else load_inertia, inertia, viscous)
    p = plant.a.shape[0]
    sensors = axis.sensors
    alpha = gyro_filter_gain(sensors.gyro_bandwidth, period)
    filtered = sensors.gyro_bandwidth > 0.0
    delay = sensors.delay_samples
    feedback = controller.feedback
    estimator = None
    fb_name = controller.feedback_observer
    if fb_name is not None:
        spec = axis.observer(fb_name)
        if hasattr(spec, "rate_estimator"):
            estimator = with_period(spec.rate_estimator, period, inertia)
        else:
            feedback += " (treated as measured: this observer kind gives no linear model)"
    a_o, b_u, b_v, c_o = estimator if estimator is not None else (np.zeros((0, 0)),) * 4
    m = a_o.shape[0]
    compensation, what_compensation = None, ""
    comp_name = getattr(getattr(axis, "compensation", None), "observer", "") or ""
    if comp_name:
        comp_spec = axis.observer(comp_name)
        if hasattr(comp_spec, "compensation_model"):
            compensation = comp_spec.compensation_model(period, inertia)
            what_compensation = f", compensation from {comp_name} (its linear loop)"
        else:
            what_compensation = f", compensation from {comp_name} left out (s(v_r) = 0)"
    a_c, b_cu, b_cv, c_c, d_cu, d_cv = compensation if compensation is not None else (np.zeros((0, 0)),) * 6
    mc = a_c.shape[0]
    f = int(filtered)
    held = int(compensation is not None)  # the last applied torque, which the compensation's observer reads
    # plant, the filter's last output, the delay line (oldest first), C(z), v_hat's observer, the compensation's
    sizes = [p, f, delay, n, m, mc, held]
    offsets = np.cumsum([0, *sizes])

    def step(x: np.ndarray) -> np.ndarray:
        """The next states of the states ``x`` (one per column: the loop is linear, so all at once)."""
        xp, y_prev, line, z, xo, xc, u_held = (x[offsets[i] : offsets[i + 1]] for i in range(7))
        reading = plant.c[0] @ xp
        y = y_prev[0] + alpha * (reading - y_prev[0]) if filtered else reading
        measured = line[0] if delay else y
        e = -(np.ravel(c_o) @ xo if m else measured)
        u_f = b[0] * e + (z[0] if n else 0.0)
        z_next = np.zeros((n, x.shape[1]))
        for i in range(n):
            z_next[i] = (z[i + 1] if i + 1 < n else 0.0) + b[i + 1] * e - a[i + 1] * u_f
        u = u_f
        xc_next = xc
        if compensation is not None:  # observers update before the controller, from u[k-1] and v_m[k]
            u = u_f + np.ravel(c_c) @ xc + np.ravel(d_cu)[0] * u_held[0] + np.ravel(d_cv)[0] * measured
            xc_next = a_c @ xc + np.outer(b_cu[:, 0], u_held[0]) + np.outer(b_cv[:, 0], measured)
        xo_next = a_o @ xo + np.outer(b_u[:, 0], u) + np.outer(b_v[:, 0], measured) if m else xo
        line_next = np.vstack([line[1:], y]) if delay else line
        none = np.zeros((0, x.shape[1]))
        return np.vstack([plant.a @ xp + np.outer(plant.b[:, 0], u), y if filtered else none, line_next, z_next,
                          xo_next, xc_next, u if held else none])  # fmt: skip

    size = int(offsets[-1])
    matrix = step(np.eye(size))
    what = plant.description + what_compensation
    if filtered:
        what += f", gyro low-pass {sensors.gyro_bandwidth:g} Hz"
    if delay:
        what += f", {delay}-sample delay"
    return matrix, feedback, what


def axis_poles(axis, period: float, inertia: float = 1.0, load_inertia: float | None = None) -> StabilityReport:
    """Poles of one axis's loop (:func:`closed_loop_matrix`); ``load_inertia`` is the load's own J on a
    compliant drive (default: ``inertia``)."""
    matrix, feedback, plant = closed_loop_matrix(axis, period, inertia, load_inertia)
    poles = np.linalg.eigvals(matrix)
    return StabilityReport(poles, float(np.max(np.abs(poles))), period, feedback, plant)
