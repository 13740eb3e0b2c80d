"""Stability pre-check: poles of the discrete closed loop, friction ignored.

Per axis, the loop is the plant of inertia J sampled at the control period T
(``v[k+1] = v[k] + T u[k] / J``, exact for a zero-order hold; J = 1 for the paper), the Tustin
controller (times J when it is given per unit inertia), and, when the feedback is an observer's
``v_hat``, that observer's rate dynamics with s(v_r) = 0. Friction and compensation are left out,
so a stable pre-check does not prove the nonlinear loop stable; an unstable one means it is not.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass

import numpy as np

from .controller import tustin
from .scenario import Scenario, load_model


@dataclass(frozen=True)
class StabilityReport:
    """Closed-loop poles (z-plane) and the largest magnitude."""

    poles: np.ndarray
    max_magnitude: float
    period: float
    feedback: str

    @property
    def stable(self) -> bool:
        return self.max_magnitude < 1.0 + 1e-9

    def message(self) -> str:
        state = "stable" if self.stable else "UNSTABLE"
        return (
            f"closed loop (plant 1/s, C(s) by Tustin at T = {self.period:g} s, feedback {self.feedback}, friction "
            f"ignored) is {state}: largest pole magnitude |z| = {self.max_magnitude:.6g}"
        )


def closed_loop_poles(scenario: Scenario) -> StabilityReport:
    """Poles of the linear discrete closed loop of ``scenario`` at its control period: of every axis
    with a controller; the report is the axis with the largest pole magnitude."""
    model = load_model(scenario)
    reports = []
    for axis in scenario.axes:
        if axis.controller is None:
            continue
        inertia = model.axis(axis.name).inertia
        report = axis_poles(axis, scenario.sim.period, inertia)
        if len(scenario.axes) > 1:
            report = dataclasses.replace(report, feedback=f"{axis.name}: {report.feedback}")
        reports.append(report)
    if not reports:
        return StabilityReport(np.zeros(0), 0.0, scenario.sim.period, "none (every axis is passive)")
    return max(reports, key=lambda r: r.max_magnitude)


def axis_poles(axis, period: float, inertia: float = 1.0) -> StabilityReport:
    """Poles of one axis's loop: plant ``v[k+1] = v[k] + T u[k] / J``, its controller (times J if per
    unit inertia) and, with v_hat feedback, that observer's rate dynamics with s(v_r) = 0."""
    controller = axis.controller
    b, a = tustin(controller.num, controller.den, period)
    if controller.per_unit_inertia:
        b = b * inertia
    n = len(a) - 1
    feedback = controller.feedback
    estimator = None
    fb_name = controller.feedback_observer
    if fb_name is not None:
        spec = axis.observer(fb_name)
        if hasattr(spec, "rate_estimator"):
            params = inspect.signature(spec.rate_estimator).parameters
            estimator = spec.rate_estimator(period, inertia) if len(params) >= 2 else spec.rate_estimator(period)
        else:
            feedback += " (treated as measured: this observer kind gives no linear model)"
    a_o, b_u, b_v, c_o = estimator if estimator is not None else (np.zeros((0, 0)),) * 4
    m = a_o.shape[0]

    def step(x: np.ndarray) -> np.ndarray:
        v, z, xo = x[0], x[1 : 1 + n], x[1 + n :]
        e = -(float(c_o @ xo) if m else v)
        u = b[0] * e + (z[0] if n else 0.0)
        z_next = np.zeros(n)
        for i in range(n):
            z_next[i] = (z[i + 1] if i + 1 < n else 0.0) + b[i + 1] * e - a[i + 1] * u
        xo_next = a_o @ xo + (b_u[:, 0] * u + b_v[:, 0] * v if m else 0.0)
        return np.concatenate([[v + period * u / inertia], z_next, np.atleast_1d(xo_next)[:m]])

    size = 1 + n + m
    matrix = np.column_stack([step(col) for col in np.eye(size)])
    poles = np.linalg.eigvals(matrix)
    return StabilityReport(poles, float(np.max(np.abs(poles))), period, feedback)
