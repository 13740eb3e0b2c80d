"""An independent plain integration of the one-axis loop, and timestep convergence.

The reference below shares no code with turret_stab's loop, friction, controller or observers:
it integrates Eq. (1) ``dv/dt = u - Fr(v - v_d)`` by semi-implicit Euler with an ideal hull
(v_d exactly as commanded), runs Eq. (23) from scipy's Tustin coefficients as its own
difference equation, and writes the observers (Eqs. 6, 10, 11) and compensation (Eq. 19) inline.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import scenario
from scipy import signal

from turret_stab import run
from turret_stab.scenario import Scenario


def reference_rate(s: Scenario) -> np.ndarray:
    """Absolute turret rate v at each control sample, by plain integration (one sample per step)."""
    assert s.sim.steps_per_control == 1
    dt, n = s.sim.timestep, round(s.duration / s.sim.timestep)
    fr = s.friction
    amp, freq, phase = (np.array(x) for x in (s.hull.amplitude, s.hull.frequency, s.hull.phase))
    b, a, _ = signal.cont2discrete((list(s.controller.num), list(s.controller.den)), dt, method="bilinear")
    b, a = np.ravel(b) / a[0], np.ravel(a) / a[0]
    specs = {o.name: o for o in s.observers}
    comp = s.compensation.observer
    fb = s.controller.feedback_observer
    assert s.sensors.turret_gyro_noise == 0.0 and s.sensors.relative_rate_noise == 0.0

    def hull(t: float) -> float:
        return float(np.sum(amp * np.sin(2 * np.pi * freq * t + phase)))

    def sgn(x: float) -> float:
        return 1.0 if x > 0 else (-1.0 if x < 0 else 0.0)

    v = 0.0
    e_hist, u_hist = [0.0] * len(b), [0.0] * len(a)  # direct form I
    f1 = {k: o.initial for k, o in specs.items() if o.kind == "reduced_order"}
    f2 = {k: o.initial for k, o in specs.items() if o.kind == "state"}
    vh = dict.fromkeys(f2, 0.0)
    v_prev = s_prev = u_prev = 0.0
    out = np.empty(n)
    for k in range(n):
        t = k * dt
        v_r = float(v - hull(t))
        sr = sgn(v_r)
        if k > 0:  # observers: forward Euler from sample k-1
            for name in f1:
                f1[name] += dt * (
                    -specs[name].gain * f1[name] + specs[name].gain * s_prev * (u_prev - (v - v_prev) / dt)
                )
            for name in f2:
                o, err = specs[name], v_prev - vh[name]
                vh_new = vh[name] + dt * (u_prev - f2[name] * s_prev + o.k1 * err)
                f2[name] += dt * (-o.k2 * s_prev * err)
                vh[name] = vh_new
        feedback = vh[fb] if fb else v
        e_hist = [-feedback, *e_hist[:-1]]
        u_f = (np.dot(b, e_hist) - np.dot(a[1:], u_hist[:-1])) / a[0]
        u_hist = [u_f, *u_hist[:-1]]
        f_hat = {**f1, **f2}.get(comp, 0.0)
        u = u_f + f_hat * sr
        out[k] = v
        friction = (fr.coulomb + fr.viscous * abs(v_r) + fr.stribeck * math.exp(-fr.stribeck_decay * abs(v_r))) * sr
        v += dt * (u - friction)
        v_prev, s_prev, u_prev = out[k], sr, u
    return out


def window_rms(x: np.ndarray, s: Scenario) -> float:
    t = np.arange(len(x)) * s.sim.period
    return float(np.sqrt(np.mean(x[t >= s.metrics_start] ** 2)))


@pytest.mark.parametrize(
    ("name", "feedback"),
    [
        ("paper_fig3_noisefree", "measured"),
        ("paper_fig5_noisefree", "measured"),
        ("paper_fig5_noisefree", "observer:obs2"),
    ],
)
def test_mujoco_loop_agrees_with_plain_integration(name, feedback):
    """Required: within 2%. Seen: 2e-5 relative; 0.5% is asserted so wiring slips show."""
    s = scenario(name, duration=4.0, metrics_start=1.0, controller__feedback=feedback)
    mujoco_rms = run(s).metrics["rate_rms"]
    reference_rms = window_rms(reference_rate(s), s)
    assert mujoco_rms == pytest.approx(reference_rms, rel=0.005)


@pytest.mark.parametrize("name", ["paper_fig3_noisefree", "paper_fig5_noisefree"])
def test_halving_the_timestep_changes_rate_rms_by_less_than_5_percent(name):
    coarse = run(scenario(name, duration=4.0, metrics_start=1.0)).metrics["rate_rms"]
    fine = run(scenario(name, duration=4.0, metrics_start=1.0, sim__timestep=5e-5)).metrics["rate_rms"]
    assert fine == pytest.approx(coarse, rel=0.05)
