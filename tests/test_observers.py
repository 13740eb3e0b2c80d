"""Observer error dynamics against their closed forms (Theorem 1: Eq. 8; Theorem 2: Eqs. 12-13, 17)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario
from scipy.linalg import expm

from turret_stab import run
from turret_stab.observers import ReducedOrderSpec, StateSpec

T = 1e-4
F_R = 0.05  # true Coulomb level, N m


def synthetic_plant(n: int, sign: float = 1.0):
    """Exact unit-inertia plant dv/dt = u - F_R s with a fixed sign, sampled at T; u is a sine."""
    t = np.arange(n) * T
    u = 0.3 * np.sin(2 * np.pi * 2.0 * t)
    v = np.zeros(n)
    for k in range(1, n):
        v[k] = v[k - 1] + T * (u[k - 1] - F_R * sign)
    return t, u, v


def test_reduced_order_error_decays_as_exp_minus_k_t():
    k = 20.0
    t, u, v = synthetic_plant(5000)
    obs = ReducedOrderSpec(name="o", gain=k, initial=0.0).build(T)
    est = np.empty_like(t)
    for i in range(len(t)):
        obs.update(u[i - 1] if i else 0.0, v[i], 1.0)
        est[i] = obs.f_hat
    error = F_R - est
    closed = F_R * np.exp(-k * t)
    assert np.max(np.abs(error - closed)) < 1e-3 * F_R
    assert error[-1] < 0.2 * F_R  # it really converged


def state_closed_form(t: np.ndarray, k1: float, k2: float, e0: np.ndarray, sign: float) -> np.ndarray:
    """(e_v, e_f) of Eqs. (12)-(13): d/dt e = [[-k1, -s], [k2 s, 0]] e."""
    a = np.array([[-k1, -sign], [k2 * sign, 0.0]])
    return np.array([expm(a * ti) @ e0 for ti in t])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_state_observer_error_follows_s2_k1_s_k2(sign):
    k1, k2 = 90.0, 1800.0
    t, u, v = synthetic_plant(3000, sign)
    obs = StateSpec(name="o", k1=k1, k2=k2, initial=0.0).build(T)
    est = np.empty((len(t), 2))
    for i in range(len(t)):
        obs.update(u[i - 1] if i else 0.0, v[i], sign)
        est[i] = obs.v_hat, obs.f_hat
    error = np.column_stack([v - est[:, 0], F_R - est[:, 1]])
    closed = state_closed_form(t, k1, k2, np.array([0.0, F_R]), sign)
    assert np.max(np.abs(error[:, 1] - closed[:, 1])) < 0.01 * F_R
    assert np.max(np.abs(error[:, 0] - closed[:, 0])) < 0.01 * np.max(np.abs(closed[:, 0]))
    assert abs(error[-1, 1]) < 1e-3 * F_R


def test_observers_in_the_mujoco_loop_follow_the_closed_forms():
    """Constant hull rate and pure Coulomb friction: s(v_r) fixed, Delta f_r = 0, no noise."""
    s = scenario(
        "paper_fig4_noisefree",
        duration=0.3,
        metrics_start=0.0,
        hull__amplitude=[0.1],
        hull__frequency=[0.0],
        hull__phase=[-np.pi / 2],  # v_d = -0.1 rad/s, so v_r = v + 0.1 > 0 throughout
        friction__viscous=0.0,
        friction__stribeck=0.0,
    )
    trace = run(s).trace
    assert np.all(trace.relative_rate > 0.05)
    t = trace.time
    e1 = F_R - trace.estimate["obs1"]
    closed1 = F_R * np.exp(-20.0 * t)
    assert np.max(np.abs(e1 - closed1)) < 2e-3 * F_R
    e2 = F_R - trace.estimate["obs2"]
    closed2 = state_closed_form(t[::50], 90.0, 1800.0, np.array([0.0, F_R]), 1.0)[:, 1]
    assert np.max(np.abs(e2[::50] - closed2)) < 3e-3 * F_R


def test_noise_enters_reduced_order_estimate_amplified_by_k_over_t():
    """Theorem 1 discussion: dv/dt of noisy v_m puts noise of std ~ k sqrt(2) sigma into f_hat' per step."""
    sigma = 1e-3
    rng = np.random.default_rng(3)
    n = 20000
    v = rng.normal(0.0, sigma, n)
    obs = ReducedOrderSpec(name="o", gain=20.0, initial=F_R).build(T)
    est = np.empty(n)
    for i in range(n):
        obs.update(0.0, v[i], 1.0)
        est[i] = obs.f_hat
    # f[k+1] = (1-kT) f[k] - k (v[k+1] - v[k]); differenced white noise through a first-order lag.
    a, kk = 1 - 20.0 * T, 20.0
    predicted_var = kk**2 * sigma**2 * 2 / (1 + a)  # stationary variance of this ARMA(1,1)
    assert np.std(est[5000:]) == pytest.approx(np.sqrt(predicted_var), rel=0.1)


@pytest.mark.parametrize("flip_rate", [0.0, 10.0, 40.0])
def test_observer1_noise_is_k_sigma_white_plus_a_2k_sigma_step_at_each_sign_change(flip_rate):
    """Hand derivation: with u = 0 and v_m = n (white, std sigma), Eq. (6) with the backward difference
    telescopes while s holds, leaving -k n[k] (std k sigma); each sign change of s lets one noise sample
    in with weight 2k, a step of std 2 k sigma that decays as exp(-k t). At flip rate lam the estimate's
    std is sigma sqrt(k^2 + 2 lam k). This is the structure of observer 1 in Fig. 4: a band, and steps at
    the zero crossings of v_r."""
    period, k, sigma = 1e-4, 20.0, 1.62e-3
    rng = np.random.default_rng(3)
    n = 300_000
    noise = rng.standard_normal(n) * sigma
    sign = np.where(np.cumsum(rng.random(n) < flip_rate * period) % 2 == 0, 1.0, -1.0)
    obs = ReducedOrderSpec(name="o", gain=k).build(period)
    est = np.empty(n)
    for i in range(n):
        obs.update(0.0, float(noise[i]), float(sign[i]))
        est[i] = obs.f_hat
    assert np.std(est[20_000:]) == pytest.approx(sigma * np.sqrt(k * k + 2 * flip_rate * k), rel=0.08)
