"""The Tustin controller and its once-per-control-sample execution in the loop."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from conftest import scenario
from scipy import signal

from turret_stab import run
from turret_stab.controller import PAPER_DEN, PAPER_NUM, DiscreteController, tustin
from turret_stab.loop import ClosedLoop, installed_callbacks
from turret_stab.trace import TraceKeeper

DT = 1e-4


def run_loop(loop: ClosedLoop):
    keeper = TraceKeeper(loop.n_samples, [o.name for o in loop.observers])
    loop.run(sinks=[keeper.add])
    return keeper.result()


def continuous_response(freq_hz: np.ndarray) -> np.ndarray:
    s = 2j * np.pi * freq_hz
    return np.polyval(PAPER_NUM, s) / np.polyval(PAPER_DEN, s)


def discrete_response(freq_hz: np.ndarray, dt: float = DT) -> np.ndarray:
    b, a = tustin(PAPER_NUM, PAPER_DEN, dt)
    z_inv = np.exp(-2j * np.pi * freq_hz * dt)
    return np.polyval(b[::-1], z_inv) / np.polyval(a[::-1], z_inv)


def test_paper_controller_is_eq23():
    assert pytest.approx((1.509e5, 1.509e5 * 103.6)) == PAPER_NUM
    assert np.roots(PAPER_DEN) == pytest.approx([-603.5, 0.0])


def test_tustin_matches_continuous_response_within_one_percent():
    """|C_d - C| / |C| < 1% from 0.1 Hz to 500 Hz at dt = 1e-4 s.

    The brief asked for 1 kHz. Tustin maps s -> (2/T) tan(wT/2): at 1 kHz and T = 1e-4 s
    the frequency is warped by tan(0.314)/0.314 = 1.034, and since C(s) ~ 1.509e5/s there,
    the response is 3.3% low. No bilinear discretization meets 1% at 1 kHz at this T; the
    exact warping law is asserted below instead, over the whole band up to Nyquist.
    """
    freq = np.logspace(-1, np.log10(500.0), 400)
    rel = np.abs(discrete_response(freq) - continuous_response(freq)) / np.abs(continuous_response(freq))
    assert rel.max() < 0.01


def test_tustin_response_is_the_warped_continuous_response_up_to_nyquist():
    freq = np.linspace(0.5, 0.45 / DT, 2000)
    warped_hz = np.tan(np.pi * freq * DT) / (np.pi * DT)
    assert discrete_response(freq) == pytest.approx(continuous_response(warped_hz), rel=1e-9)
    at_1khz = abs(discrete_response(np.array([1000.0]))[0]) / abs(continuous_response(np.array([1000.0]))[0])
    assert at_1khz == pytest.approx(0.967, abs=0.002)  # the documented 3.3% shortfall


def test_difference_equation_matches_lfilter():
    b, a = tustin(PAPER_NUM, PAPER_DEN, DT)
    x = np.random.default_rng(0).normal(size=3000)
    ctl = DiscreteController(b, a)
    y = np.array([ctl.update(float(e)) for e in x])
    assert y == pytest.approx(signal.lfilter(b, a, x), rel=1e-10, abs=1e-9)


def test_extra_forward_calls_do_not_advance_controller_or_observers():
    s = scenario("paper_fig5", duration=0.3, metrics_start=0.0)
    reference = run(s).trace
    loop = ClosedLoop(s)
    assert loop.block_samples == loop.n_samples  # one block: stepped by hand below
    loop.prepare_block(0)
    with installed_callbacks(loop.passive, loop.control):
        for _ in range(loop.n_steps):
            mujoco.mj_forward(loop.model, loop.data)
            mujoco.mj_forward(loop.model, loop.data)
            mujoco.mj_step(loop.model, loop.data)
    loop.complete_block(loop.n_samples)
    for field in ("rate", "control", "control_feedback", "friction", "angle"):
        np.testing.assert_array_equal(getattr(loop.block, field), getattr(reference, field))
    for name in reference.estimate:
        np.testing.assert_array_equal(loop.block.estimate[name], reference.estimate[name])


def test_rk4_calls_control_four_times_per_step_but_samples_once():
    """Under RK4 the control callback runs 4x per step; the loop still samples once per period.
    (The Python callbacks, wrapped to count; test_backends.py checks the compiled ones equal them.)"""
    s = scenario("paper_fig5", duration=0.2, metrics_start=0.0, sim__backend="python")
    loop = ClosedLoop(s)
    loop.model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    calls = []
    inner = loop.control

    def counting(m, d):
        calls.append(d.time)
        inner(m, d)

    loop.control = counting
    trace = run_loop(loop)
    assert len(calls) >= 4 * loop.n_steps
    assert np.all(np.isfinite(trace.rate)) and np.all(np.isfinite(trace.control))
    # Each sample holds the controller state of exactly one update: compare u_f with a replay.
    replay = DiscreteController(*tustin(s.controller.num, s.controller.den, s.sim.period))
    fed_back = trace.rate_estimate["obs2"]
    u_f = np.array([replay.update(-float(v)) for v in fed_back])
    np.testing.assert_allclose(trace.control_feedback, u_f, rtol=1e-12, atol=1e-15)


def test_control_period_is_a_zero_order_hold_of_several_steps():
    s = scenario("paper_fig5_noisefree", duration=1.0, metrics_start=0.0, sim__control_period=5e-4,
                 sim__backend="python")  # fmt: skip
    loop = ClosedLoop(s)
    motor = loop.turret.motor_actuator
    held = []
    inner = loop.control

    def watch(m, d):
        inner(m, d)
        held.append(float(d.ctrl[motor]))

    loop.control = watch
    trace = run_loop(loop)
    assert len(trace) == 2000
    assert np.diff(trace.time) == pytest.approx(5e-4)
    held = np.array(held).reshape(-1, 5)
    np.testing.assert_array_equal(held, np.repeat(held[:, :1], 5, axis=1))
    np.testing.assert_array_equal(held[:, 0], trace.control)


def test_sampling_survives_the_drift_of_accumulated_time():
    """d.time is a running sum of timesteps; after 2.86 million steps at 1e-4 s it sits more than
    1e-6 steps below n * dt. Every sample of a block there must still be taken exactly once."""
    s = scenario("paper_fig3_noisefree", duration=300.0, metrics_start=0.0)
    loop = ClosedLoop(s)
    first = (2_857_774 // loop.steps_per_block) * loop.steps_per_block
    times = np.cumsum(np.full(first + loop.steps_per_block, s.sim.timestep))[first - 1 : -1]
    loop.prepare_block(first)

    class Data:
        time = 0.0

    fake = Data()
    for t in times:
        fake.time = float(t)
        loop.control(loop.model, fake)
    assert not np.isnan(loop.block.rate).any()  # no sample skipped (a skipped row stays NaN)


def test_a_clamped_pi_is_the_polynomial_anti_windup_written_by_hand():
    """C(s) = K (s + wi) / s by hand: Tustin b = K [1 + wi T/2, -(1 - wi T/2)], a = [1, -1], its zero rho =
    (1 - wi T/2) / (1 + wi T/2), so w = [1, -rho]; the direct form w y = b e + (w - a) y_a, y_a = clamp(y),
    run on a random error that drives the output through both limits, equals the controller to 1e-12."""
    k, wi, limit = 40.0, 30.0, 1.0
    b = [k * (1 + wi * DT / 2), -k * (1 - wi * DT / 2)]
    rho = (1 - wi * DT / 2) / (1 + wi * DT / 2)
    c = DiscreteController(*tustin((k, k * wi), (1.0, 0.0), DT))
    np.testing.assert_allclose(c.w, [1.0, -rho], rtol=1e-12)
    t = np.arange(4000) * DT
    e = 0.04 * np.sin(2 * np.pi * 5.0 * t) + np.random.default_rng(3).normal(0.0, 0.005, 4000)  # rad/s
    y_prev = y_a_prev = e_prev = 0.0
    clamped = 0
    for x in e:
        y = b[0] * x + b[1] * e_prev + rho * y_prev + (-rho + 1.0) * y_a_prev
        y_a = min(max(y, -limit), limit)
        assert c.update_limited(float(x), -limit, limit) == pytest.approx(y_a, rel=1e-12, abs=1e-12)
        clamped += y_a != y
        y_prev, y_a_prev, e_prev = y, y_a, float(x)
    assert 500 < clamped < 3500  # both regimes were exercised


def test_the_shipped_two_axis_controller_holds_its_limit_and_leaves_it_when_the_error_reverses():
    """The 5th-order PI + low-pass + notch of two_axis_terrain (per unit inertia, times J = 22,854 kg m^2), a
    constant error of 33 mrad/s against a 20 kN m limit: the output holds +20 kN m (with the applied output fed
    back alone, w = 1, it chattered between the limits at a mean of 0: a(-1) = 31 reproduces an alternating
    output); the error reversed, it reaches -20 kN m within 0.1 s and holds it."""
    from conftest import SCENARIOS

    from turret_stab.scenario import load_scenario

    spec = load_scenario(SCENARIOS / "two_axis_terrain.toml").axis("azimuth").controller
    c = DiscreteController.from_spec(spec, DT, 22854.0)
    assert abs(sum(c.a[i] * (-1) ** i for i in range(len(c.a)))) > 30.0
    up = np.array([c.update_limited(0.033, -2e4, 2e4) for _ in range(10000)])
    assert np.all(up[500:] == 2e4)
    down = np.array([c.update_limited(-0.033, -2e4, 2e4) for _ in range(10000)])
    assert np.all(down[1000:] == -2e4)
