"""The optimized per-step path against the readable equations, bit for bit.

A run's own inputs (u[k-1], v_m[k], s(v_r[k])) are replayed through the paper's equations written
out plainly here; the loop's recorded estimates, feedback torque and total torque must be equal to
the last bit. This pins the lean loop (memoryviews, closures, per-block derived columns) to the
definitions, so optimizing it cannot drift from the equations.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import scenario

from turret_stab import run
from turret_stab.controller import tustin


def sign(x: float) -> float:
    return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)


def eq6(k: float, dt: float, f0: float, u_prev, v_m, s) -> np.ndarray:
    """Theorem 1, Eq. (6), forward Euler: f += dt (-k f + k s[k-1] (u[k-1] - (v_m[k] - v_m[k-1]) / dt))."""
    f = np.empty(len(v_m))
    f[0] = f0
    for n in range(1, len(v_m)):
        accel = (v_m[n] - v_m[n - 1]) / dt
        f[n] = f[n - 1] + dt * (-k * f[n - 1] + k * s[n - 1] * (u_prev[n] - accel))
    return f


def eq10_11(k1: float, k2: float, dt: float, f0: float, u_prev, v_m, s) -> tuple[np.ndarray, np.ndarray]:
    """Theorem 2, Eqs. (10)-(11), forward Euler from sample k-1."""
    v_hat, f_hat = np.zeros(len(v_m)), np.empty(len(v_m))
    f_hat[0] = f0
    for n in range(1, len(v_m)):
        e = v_m[n - 1] - v_hat[n - 1]
        v_hat[n] = v_hat[n - 1] + dt * (u_prev[n] - f_hat[n - 1] * s[n - 1] + k1 * e)
        f_hat[n] = f_hat[n - 1] + dt * (-k2 * s[n - 1] * e)
    return v_hat, f_hat


def df2t(b, a, x) -> np.ndarray:
    """Transposed direct form II, the general loop."""
    n = len(a) - 1
    z = [0.0] * n
    y = np.empty(len(x))
    for i, e in enumerate(x):
        y[i] = b[0] * e + (z[0] if n else 0.0)
        for j in range(n):
            z[j] = (z[j + 1] if j + 1 < n else 0.0) + b[j + 1] * e - a[j + 1] * y[i]
    return y


@pytest.mark.parametrize(("name", "feedback"), [("paper_fig5", "observer:obs2"), ("paper_fig4", "measured")])
def test_lean_loop_equals_the_readable_equations_exactly(name, feedback):
    s = scenario(name, duration=0.8, metrics_start=0.0, controller__feedback=feedback)
    tr = run(s).trace
    dt = s.sim.period
    u_prev = np.concatenate([[0.0], tr.control[:-1]])
    signs = np.array([sign(x) for x in tr.relative_rate_measured])
    obs1, obs2 = s.observer("obs1"), s.observer("obs2")
    np.testing.assert_array_equal(
        tr.estimate["obs1"], eq6(obs1.gain, dt, obs1.initial, u_prev, tr.rate_measured, signs)
    )
    v_hat, f_hat = eq10_11(obs2.k1, obs2.k2, dt, obs2.initial, u_prev, tr.rate_measured, signs)
    np.testing.assert_array_equal(tr.estimate["obs2"], f_hat)
    np.testing.assert_array_equal(tr.rate_estimate["obs2"], v_hat)
    assert np.all(np.isnan(tr.rate_estimate["obs1"]))
    b, a = tustin(s.controller.num, s.controller.den, dt)
    fed_back = v_hat if feedback.startswith("observer:") else tr.rate_measured
    np.testing.assert_array_equal(tr.control_feedback, df2t(b, a, -fed_back))
    comp = f_hat * signs if s.compensation.observer == "obs2" else np.zeros(len(tr))
    np.testing.assert_array_equal(tr.control_compensation, comp)
    np.testing.assert_array_equal(tr.control, tr.control_feedback + comp)


def test_friction_fast_path_equals_eq22():
    from turret_stab.friction import PaperFriction

    f = PaperFriction()
    for v_r in np.linspace(-0.05, 0.05, 2001):
        v_r = float(v_r)
        plain = (0.05 + 0.01 * abs(v_r) + 0.01 * math.exp(-138.0 * abs(v_r))) * sign(v_r)
        assert f.torque(v_r) == plain


@pytest.mark.processes
def test_benchmark_quick_mode_runs(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parent.parent / "benchmarks" / "bench_loop.py"
    proc = subprocess.run([sys.executable, str(script), "--quick"], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "(a) bare mj_step" in proc.stdout and "ratio to bare" in proc.stdout
    assert "(f) two-axis terrain loop" in proc.stdout
