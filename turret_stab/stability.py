"""Stability pre-check: poles of the discrete closed loop, friction ignored.

The loop is the unit-inertia plant sampled at the control period T (``v[k+1] = v[k] + T u[k]``,
exact for a zero-order hold), the Tustin controller, and, when the feedback is an observer's
``v_hat``, that observer's rate dynamics with s(v_r) = 0. Friction and compensation are left out,
so a stable pre-check does not prove the nonlinear loop stable; an unstable one means it is not.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .controller import tustin
from .scenario import Scenario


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
    """Poles of the linear discrete closed loop of ``scenario`` at its control period."""
    period = scenario.sim.period
    b, a = tustin(scenario.controller.num, scenario.controller.den, period)
    n = len(a) - 1
    feedback = scenario.controller.feedback
    estimator = None
    fb_name = scenario.controller.feedback_observer
    if fb_name is not None:
        spec = scenario.observer(fb_name)
        if hasattr(spec, "rate_estimator"):
            estimator = spec.rate_estimator(period)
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
        return np.concatenate([[v + period * u], z_next, np.atleast_1d(xo_next)[:m]])

    size = 1 + n + m
    matrix = np.column_stack([step(col) for col in np.eye(size)])
    poles = np.linalg.eigvals(matrix)
    return StabilityReport(poles, float(np.max(np.abs(poles))), period, feedback)
