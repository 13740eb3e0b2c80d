"""A plain-Python integration of the one-axis loop, without MuJoCo: the independent reference.

It integrates Eq. (1) ``dv/dt = u - Fr(v - v_d)`` by semi-implicit Euler with an ideal hull (v_d
exactly as commanded), with Eq. (22) friction, Eq. (23) by scipy's Tustin coefficients run as a
direct-form-I difference equation, the observers of Eqs. (6), (10)-(11) and the compensation of
Eq. (19) written out inline. It shares no code with the MuJoCo loop, the friction, controller or
observer modules; only the measurement noise comes from the same seeded
:class:`turret_stab.sensors.NoiseSource`, so a noisy scenario sees the same noise sequence.

It is what a user could write without MuJoCo: the tests compare it with the MuJoCo loop, and the
benchmark times it against MuJoCo.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import signal

from .scenario import Scenario
from .sensors import CHANNELS, NoiseSource

BLOCK = 10_000  # noise is drawn per block of samples, like the MuJoCo loop's 1 s blocks at 1e-4 s


def integrate(scenario: Scenario) -> np.ndarray:
    """Absolute turret rate v in rad/s at each control sample (control period = timestep only).

    Supports the ``paper`` friction, ``harmonics`` hull, ``reduced_order`` and ``state`` observers.
    """
    s = scenario
    if s.sim.steps_per_control != 1:
        raise ValueError("the reference integrates with control_period = timestep only")
    dt = s.sim.timestep
    n = round(s.duration / dt)
    fr = s.friction
    coulomb, viscous, stribeck, decay = fr.coulomb, fr.viscous, fr.stribeck, fr.stribeck_decay
    harmonics = [
        (a, 2.0 * math.pi * f, p) for a, f, p in zip(s.hull.amplitude, s.hull.frequency, s.hull.phase, strict=True)
    ]
    bz, az, _ = signal.cont2discrete((list(s.controller.num), list(s.controller.den)), dt, method="bilinear")
    b = [float(x) / float(az[0]) for x in np.ravel(bz)]
    a = [float(x) / float(az[0]) for x in np.ravel(az)]
    b = [0.0] * (len(a) - len(b)) + b
    e_hist, u_hist = [0.0] * len(b), [0.0] * len(a)

    rom = [(o.name, o.gain) for o in s.observers if o.kind == "reduced_order"]
    sto = [(o.name, o.k1, o.k2) for o in s.observers if o.kind == "state"]
    f_hat = {o.name: o.initial for o in s.observers}
    v_hat = dict.fromkeys(f_hat, 0.0)
    comp = s.compensation.observer
    fb = s.controller.feedback_observer

    mjcf_noise = dict.fromkeys(CHANNELS, 0.0)
    noise = NoiseSource(s.sensors.resolved(mjcf_noise), np.random.default_rng(s.seed))
    block = {c: np.zeros(min(BLOCK, n)) for c in CHANNELS}

    v = 0.0
    v_m_prev = s_prev = u_prev = 0.0
    out = np.empty(n)
    for k in range(n):
        j = k % BLOCK
        if j == 0:
            noise.fill(block)
        t = k * dt
        v_d = 0.0
        for amp, omega, phase in harmonics:
            v_d += amp * math.sin(omega * t + phase)
        v_r = v - v_d
        v_m = v + float(block["turret_gyro"][j])
        v_rm = v_r + float(block["relative_rate"][j])
        sr = 1.0 if v_rm > 0.0 else (-1.0 if v_rm < 0.0 else 0.0)
        if k > 0:  # observers: forward Euler from sample k-1
            for name, gain in rom:  # Eq. (6), dv/dt by backward difference
                f_hat[name] += dt * (-gain * f_hat[name] + gain * s_prev * (u_prev - (v_m - v_m_prev) / dt))
            for name, k1, k2 in sto:  # Eqs. (10)-(11)
                err = v_m_prev - v_hat[name]
                v_hat[name] += dt * (u_prev - f_hat[name] * s_prev + k1 * err)
                f_hat[name] += dt * (-k2 * s_prev * err)
        feedback = v_hat[fb] if fb else v_m
        e_hist = [-feedback, *e_hist[:-1]]
        u_f = sum(bi * ei for bi, ei in zip(b, e_hist, strict=True))
        u_f -= sum(ai * ui for ai, ui in zip(a[1:], u_hist[:-1], strict=True))
        u_hist = [u_f, *u_hist[:-1]]
        u = u_f + (f_hat[comp] * sr if comp else 0.0)  # Eq. (19)
        out[k] = v
        speed = abs(v_r)
        friction = (coulomb + viscous * speed + stribeck * math.exp(-decay * speed)) * (
            1.0 if v_r > 0.0 else (-1.0 if v_r < 0.0 else 0.0)
        )  # Eq. (22)
        v += dt * (u - friction)  # Eq. (1), unit inertia
        v_m_prev, s_prev, u_prev = v_m, sr, u
    return out
