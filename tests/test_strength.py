"""Every output against an independent value, every branch run: metrics by hand, controllers of
orders 1-4 against scipy, every noise channel against its own seeded stream, decimation, friction
in the closed loop, the pre-check's observer matrices, and validation generated from the tables."""

from __future__ import annotations

import dataclasses
import math
import types
import typing

import numpy as np
import pytest
from conftest import SCENARIOS, parameter_classes, scenario
from scipy import signal

from turret_stab import ScenarioError, load_scenario, run
from turret_stab.controller import ControllerSpec, DiscreteController, tustin
from turret_stab.disturbance import HULL_PROFILES, Harmonics
from turret_stab.friction import FRICTION_MODELS, LuGreFriction, PaperFriction, sign
from turret_stab.metrics import MetricsAccumulator
from turret_stab.observers import OBSERVERS, FriedlandParkSpec
from turret_stab.scenario import CompensationSpec, SimSpec, _Top, load_model
from turret_stab.sensors import CHANNELS, SensorSpec
from turret_stab.stability import axis_poles, closed_loop_poles
from turret_stab.trace import Trace
from turret_stab.vehicle import GunSpec, VehicleSpec

# --- metrics against a hand calculation on synthetic traces ----------------------------------


def synthetic_trace(n: int, period: float, observers: list[str], rng: np.random.Generator) -> Trace:
    """Random columns with non-zero means, so that RMS, std and mean differ."""
    tr = Trace.empty(n, observers)
    tr.time[:] = np.arange(n) * period
    for name, array in tr.columns():
        if name != "time":
            array[:] = rng.normal(0.3, 1.0, n) * (1e-3 if "rate" in name else 1.0)
    return tr


def test_every_metric_equals_its_hand_calculation_across_blocks_and_a_window_starting_mid_block():
    s = load_scenario(
        SCENARIOS / "paper_fig5.toml",
        {"observer": [{"name": "o2", "kind": "state", "k1": 90.0, "k2": 1800.0},
                      {"name": "d", "kind": "dob", "bandwidth": 200.0}],
         "compensation.observer": "o2", "controller.feedback": "observer:o2", "metrics_start": 0.00137},
    )  # fmt: skip
    period = s.sim.period
    rng = np.random.default_rng(11)
    full = synthetic_trace(101, period, ["o2", "d"], rng)
    acc = MetricsAccumulator(s)
    start = 0
    for size in (7, 13, 1, 40, 40):  # several blocks; the window starts inside the second
        acc.add(full.view(slice(start, start + size)), start)
        start += size
    m = acc.result()
    w = full.time >= 0.00137 - 1e-12
    assert 0 < np.flatnonzero(w)[0] < 20 and np.flatnonzero(w)[0] not in (7, 20)

    def rms(x):
        return math.sqrt(sum(v * v for v in x) / len(x))

    def std(x):
        mean = sum(x) / len(x)
        return math.sqrt(sum((v - mean) ** 2 for v in x) / len(x))

    v, hull, angle = full.rate[w], full.hull_rate[w], full.angle[w]
    noise = full.rate_measured - full.rate
    walk = np.concatenate([[0.0], np.cumsum(noise)[:-1]]) * period  # T sum_{j<k} n[j], from sample 0
    expected = {
        "rate_rms": rms(v),
        "rate_peak": max(abs(x) for x in v),
        "angle_rms": std(angle),
        "angle_peak": max(abs(x - sum(angle) / len(angle)) for x in angle),
        "control_rms": rms(full.control[w]),
        "hull_tracking_error": rms(hull - full.hull_rate_command[w]),
        "isolation_db": 20 * math.log10(rms(hull) / rms(v)),
        "gyro_noise_rms": rms(noise[w]),
        "gyro_noise_angle_rms": std(walk[w]),
    }
    for key, value in expected.items():
        assert m[key] == pytest.approx(value, rel=1e-9), key
    o2, d = m["observers"]["o2"], m["observers"]["d"]
    assert o2["estimate_mean"] == pytest.approx(np.mean(full.estimate["o2"][w]), rel=1e-9)
    assert o2["estimate_std"] == pytest.approx(std(full.estimate["o2"][w]), rel=1e-9)
    assert o2["estimate_error_rms"] == pytest.approx(rms(full.estimate["o2"][w] - 0.05), rel=1e-9)  # Coulomb
    assert d["estimate_error_rms"] == pytest.approx(rms(full.estimate["d"][w] - full.friction[w]), rel=1e-9)
    assert m["window_s"] == [0.00137, s.duration] and m["scenario"] == s.name
    assert set(m) == {*expected, "window_s", "scenario", "observers"}


def test_two_axis_metrics_by_hand_on_a_synthetic_trace():
    """Every key of a two-axis run's metrics against a hand calculation: random columns, a bore that
    wanders around a reference far from +x (azimuth 0.9 rad, elevation 0.2 rad), several blocks and a
    window that starts inside the second. The reference is the bore at the window's first sample."""
    s = load_scenario(SCENARIOS / "two_axis_terrain.toml", {"metrics_start": 0.00137})
    names = {a.name: [o.name for o in a.observers] for a in s.axes}
    n, period = 101, s.sim.period
    rng = np.random.default_rng(12)
    full = Trace.empty(n, names, vehicle=True)
    full.time[:] = np.arange(n) * period
    for name, array in full.columns():
        if name != "time":
            array[:] = rng.normal(0.3, 1.0, n) * 1e-2
    az = 0.9 + rng.normal(0.0, 0.05, n)
    el = 0.2 + rng.normal(0.0, 0.05, n)
    full.vehicle["bore_x"][:] = np.cos(el) * np.cos(az)
    full.vehicle["bore_y"][:] = np.cos(el) * np.sin(az)
    full.vehicle["bore_z"][:] = np.sin(el)
    acc = MetricsAccumulator(s)
    start = 0
    for size in (7, 13, 1, 40, 40):
        acc.add(full.view(slice(start, start + size)), start)
        start += size
    m = acc.result()
    w = full.time >= 0.00137 - 1e-12
    first = int(np.flatnonzero(w)[0])
    assert 7 < first < 20

    def rms(x):
        return math.sqrt(sum(v * v for v in x) / len(x))

    bore = np.column_stack([full.vehicle[f"bore_{c}"] for c in "xyz"])[w]
    ref = bore[0]
    angle = [math.acos(min(1.0, float(b @ ref))) for b in bore]
    traverse = [(a - az[first] + math.pi) % (2 * math.pi) - math.pi for a in az[w]]
    elevation = [e - el[first] for e in el[w]]
    across = [t * math.cos(e) for t, e in zip(traverse, el[w], strict=True)]  # azimuth change x cos(elevation)
    times = list(full.time[w])

    def std(x):
        mean = sum(x) / len(x)
        return math.sqrt(sum((v - mean) ** 2 for v in x) / len(x))

    def line(x):  # least squares by the normal equations: (slope, rms residual)
        nt, st, sx = len(x), sum(times), sum(x)
        stt, stx = sum(t * t for t in times), sum(t * v for t, v in zip(times, x, strict=True))
        slope = (nt * stx - st * sx) / (nt * stt - st * st)
        offset = (sx - slope * st) / nt
        return slope, rms([v - offset - slope * t for t, v in zip(times, x, strict=True)])

    (t_slope, t_jitter), (e_slope, e_jitter) = line(across), line(elevation)
    assert m["los"] == pytest.approx({
        "rms_mrad": 1e3 * rms(angle), "peak_mrad": 1e3 * max(angle),
        "traverse_rms_mrad": 1e3 * rms(traverse), "elevation_rms_mrad": 1e3 * rms(elevation),
        "traverse_std_mrad": 1e3 * std(across), "elevation_std_mrad": 1e3 * std(elevation),
        "std_mrad": 1e3 * math.hypot(std(across), std(elevation)),
        "traverse_jitter_mrad": 1e3 * t_jitter, "elevation_jitter_mrad": 1e3 * e_jitter,
        "traverse_drift_mrad_s": 1e3 * t_slope, "elevation_drift_mrad_s": 1e3 * e_slope,
    }, rel=1e-7)  # fmt: skip
    v, body_yaw, steering = full.vehicle, full.axes["azimuth"].hull_rate[w], full.vehicle["hull_yaw_rate"][w]
    assert m["hull"] == pytest.approx({
        "steering_rate_rms": rms(steering), "yaw_gyro_rate_rms": rms(body_yaw),
        "pitch_rate_rms": rms(v["hull_pitch_rate"][w]),
        "roll_rate_rms": rms(v["hull_roll_rate"][w]), "bounce_velocity_rms": rms(v["hull_bounce_velocity"][w]),
        "bounce_acceleration_rms": rms(v["hull_bounce_acceleration"][w]),
        "yaw_tracking_error": rms(steering - full.hull_rate_command[w]),
        "lift_off_fraction": sum(v["stations_lifted"][w]) / (len(times) * 12),  # 12 stations of the defaults
    }, rel=1e-9)  # fmt: skip
    for name, axis in full.axes.items():
        got = m["axes"][name]
        assert "hull_tracking_error" not in got
        assert got["rate_rms"] == pytest.approx(rms(axis.rate[w]), rel=1e-9)
        assert got["control_rms"] == pytest.approx(rms(axis.control[w]), rel=1e-9)
        assert got["isolation_db"] == pytest.approx(20 * math.log10(rms(axis.hull_rate[w]) / rms(axis.rate[w])))
    assert set(m) == {"scenario", "window_s", "axes", "los", "hull"}


def test_a_turret_that_never_moved_has_null_isolation():
    s = load_scenario(SCENARIOS / "paper_fig3_noisefree.toml", {"metrics_start": 0.0})
    tr = Trace.empty(5, [])
    for _, array in tr.columns():
        array[:] = 0.0
    tr.time[:] = np.arange(5) * 1e-4
    tr.hull_rate[:] = 0.01
    acc = MetricsAccumulator(s)
    acc.add(tr, 0)
    assert acc.result()["isolation_db"] is None and acc.result()["rate_rms"] == 0.0


# --- controllers of every order against scipy ----------------------------------------------


@pytest.mark.parametrize(
    ("num", "den"),
    [
        ([2.0e3], [1.0, 50.0]),  # order 1
        ([1.509e5, 15633240.0], [1.0, 603.5, 0.0]),  # order 2: Eq. (23)
        ([4.0e6, 1.0e8], [1.0, 300.0, 2.0e4, 0.0]),  # order 3
        ([1.0, 2.0e2, 1.0e4, 3.0e5, 1.0e6], [1.0, 5.0e2, 8.0e4, 4.0e6, 1.0e7]),  # order 4
    ],
    ids=["order1", "order2", "order3", "order4"],
)
def test_the_difference_equation_of_every_order_equals_scipy_lfilter(num, den):
    b, a = tustin(num, den, 1e-4)
    ctl = DiscreteController(b, a)
    e = np.random.default_rng(5).normal(0.0, 1e-3, 3000)
    mine = np.array([ctl.update(float(x)) for x in e])
    bz, az, _ = signal.cont2discrete((num, den), 1e-4, method="bilinear")
    np.testing.assert_allclose(mine, signal.lfilter(np.ravel(bz), np.ravel(az), e), rtol=1e-9, atol=1e-12)


# --- hull profile: scalar and vectorized forms -----------------------------------------------


def test_harmonics_rate_and_rates_agree_with_the_formula():
    h = Harmonics(amplitude=(0.02, 0.01), frequency=(1.0, 3.3), phase=(0.0, 0.5))
    t = np.linspace(0.0, 2.0, 777)
    formula = 0.02 * np.sin(2 * np.pi * 1.0 * t) + 0.01 * np.sin(2 * np.pi * 3.3 * t + 0.5)
    np.testing.assert_allclose(h.rates(t), formula, rtol=0, atol=1e-15)
    np.testing.assert_allclose([h.rate(float(x)) for x in t], formula, rtol=0, atol=1e-15)
    assert Harmonics(amplitude=(0.1,), frequency=(2.0,)).phase == (0.0,)


def test_harmonics_built_in_python_with_mismatched_lengths_raise_instead_of_dropping_one():
    """Scenario validation names the field; a Harmonics made directly must not silently drop a term."""
    lopsided = Harmonics(amplitude=(0.02, 0.01), frequency=(1.0,))
    with pytest.raises(ValueError):
        lopsided.rate(0.3)
    with pytest.raises(ValueError):
        lopsided.rates(np.array([0.3]))


# --- noise: every channel from its own seeded stream ------------------------------------------


def expected_noise(seed: int, n: int, std: dict[str, float]) -> dict[str, np.ndarray]:
    """What the documented seeding gives: children of default_rng(seed), one per channel in order."""
    children = np.random.default_rng(seed).spawn(len(CHANNELS))
    out = {}
    for channel, child in zip(CHANNELS, children, strict=True):
        out[channel] = child.standard_normal(n) * std[channel] if std[channel] > 0 else np.zeros(n)
    return out


@pytest.mark.parametrize(
    "noise",
    [
        {"turret_gyro": 1e-3, "hull_gyro": 0.0, "relative_rate": 0.0},
        {"turret_gyro": 0.0, "hull_gyro": 2e-3, "relative_rate": 0.0},
        {"turret_gyro": 0.0, "hull_gyro": 0.0, "relative_rate": 3e-3},
        {"turret_gyro": 1e-3, "hull_gyro": 2e-3, "relative_rate": 3e-3},
    ],
    ids=["turret_gyro", "hull_gyro", "relative_rate", "all"],
)
def test_each_noise_channel_is_its_own_seeded_stream(noise):
    overrides = {f"sensors.{c}_noise": std for c, std in noise.items()}
    tr = run(scenario("paper_fig3", duration=1.5, metrics_start=0.0, seed=4, **{
        k.replace(".", "__"): v for k, v in overrides.items()})).trace  # fmt: skip
    got = {
        "turret_gyro": tr.rate_measured - tr.rate,
        "hull_gyro": tr.hull_rate_measured - tr.hull_rate,
        "relative_rate": tr.relative_rate_measured - tr.relative_rate,
    }
    want = expected_noise(4, len(tr), noise)
    for channel in CHANNELS:
        np.testing.assert_allclose(got[channel], want[channel], rtol=0, atol=1e-15, err_msg=channel)


# --- the kept trace of a long run ----------------------------------------------------------


@pytest.mark.parametrize(("max_samples", "step"), [(3000, 5), (4500, 3)])
def test_a_decimated_trace_through_run_is_every_nth_sample_of_the_full_one(max_samples, step):
    """Step 3 does not divide the 10,000-sample block: the second block's first kept sample is its third
    (a mutant that dropped the offset lived while only step 5, which divides it, was tested)."""
    s = scenario("paper_fig5", duration=1.3, metrics_start=0.2)
    full = run(s)
    cut = run(s, max_trace_samples=max_samples)
    assert cut.trace.sample_step == step == math.ceil(13000 / max_samples)
    for (name, kept), (_, every) in zip(cut.trace.columns(), full.trace.columns(), strict=True):
        np.testing.assert_array_equal(kept, every[::step], err_msg=name)
    assert cut.metrics == full.metrics  # the metrics still come from every sample


# --- friction with memory and MuJoCo's friction in the closed loop --------------------------


def test_lugre_in_the_closed_loop_opposes_the_relative_rate_once_sliding():
    """Sliding (|v_r| > 2e-3 rad/s, past the bristle's transient) LuGre's torque has the sign of v_r and
    sits near its Stribeck curve: the loop's accelerations keep the bristle off its steady state by
    up to 2.2% of the 0.06 N m peak (measured); the bound is twice that."""
    result = run(scenario("paper_fig5_noisefree", duration=3.0, metrics_start=0.0, friction={"kind": "lugre"}))
    tr = result.trace
    model = result.scenario.friction
    sliding = np.abs(tr.relative_rate) > 2e-3
    assert sliding.mean() > 0.9
    assert np.all(np.sign(tr.friction[sliding]) == np.sign(tr.relative_rate[sliding]))
    steady = np.array([model.steady_state(float(x)) for x in tr.relative_rate[sliding]])
    assert np.max(np.abs(tr.friction[sliding] - steady)) < 0.044 * 0.06


# --- Friedland-Park beyond mu = 1 ------------------------------------------------------------


@pytest.mark.parametrize("direction", [1.0, -1.0])
@pytest.mark.parametrize("mu", [0.5, 1.0, 2.0])
def test_friedland_park_error_follows_its_closed_form_for_any_mu(mu, direction):
    """Fixed base, s(v) constant, inertia J: e = f - f_hat obeys e' = -(k mu |v|^(mu - 1) / J) e, so
    e(t) = e0 exp(-integral of k mu |v|^(mu - 1) / J dt) along the plant's own v(t), for either sign
    of v (the plant J v' = u - f s(v) mirrored). v starts at exactly 1 rad/s."""
    period, k, f, inertia = 1e-4, 20.0, 0.05, 2.5
    n = 6000
    t = np.arange(n) * period
    u = direction * (0.3 * np.sin(2 * np.pi * 3.0 * t) + f)
    v = np.empty(n)
    v[0] = direction * 1.0
    for i in range(1, n):
        v[i] = v[i - 1] + period * (u[i - 1] - f * direction) / inertia
    assert np.all(np.sign(v) == direction)
    obs = FriedlandParkSpec(name="fp", gain=k, mu=mu).build(period, inertia)
    est = np.empty(n)
    for i in range(n):
        obs.update(u[i - 1] if i else 0.0, float(v[i]), 0.0)  # F-P takes its sign from v, not from the source
        est[i] = obs.f_hat
    rate = k * mu * np.abs(v) ** (mu - 1.0) / inertia
    closed = f * np.exp(-np.concatenate([[0.0], np.cumsum(rate[:-1]) * period]))
    assert np.max(np.abs((f - est) - closed)) < 2e-3 * f
    assert closed[-1] < 0.6 * f  # it converged measurably


@pytest.mark.parametrize("mu", [0.5, 1.0, 2.0])
def test_friedland_park_holds_its_estimate_while_the_rate_is_exactly_zero(mu):
    """At v = 0 the sign is undefined (s = 0): the estimate must not move, whatever the torque, and
    |v|^(mu - 1) must not be evaluated for mu < 1 (it is infinite there)."""
    obs = FriedlandParkSpec(name="fp", gain=20.0, mu=mu, initial=0.03).build(1e-4, 2.5)
    obs.update(0.0, 0.0, 1.0)
    for _ in range(50):
        obs.update(0.7, 0.0, 1.0)
        assert obs.f_hat == 0.03


# --- the pre-check's rate estimators ---------------------------------------------------------


def test_v_hat_feedback_adds_exactly_the_observer_pole_1_minus_t_k1():
    """By hand: with v_hat of observer 2 fed back (s(v_r) = 0), v_hat / u = T / (z - 1) like the plant,
    so the closed loop's characteristic polynomial is (z - 1 + T k1)(A(z)(z - 1) + T B(z))."""
    measured = closed_loop_poles(scenario("paper_fig3")).poles
    s = scenario("paper_fig5")
    filtered = closed_loop_poles(s).poles
    expected = np.concatenate([measured, [1.0 - s.sim.period * 90.0]])
    np.testing.assert_allclose(np.sort_complex(filtered), np.sort_complex(expected), atol=1e-9)


def test_eso_feedback_adds_exactly_its_error_poles_for_any_inertia():
    """Separation principle, by hand: the ESO's error (v - z1, -d/J - z2) evolves on its own with
    [[1 - 2 T w, T], [-T w^2, 1]], a double root at z = 1 - T w, so feeding back v_hat = z1 instead
    of v_m adds exactly that pair to the measured-feedback poles, for any inertia J."""
    w = 200.0
    base = scenario("paper_fig5", observer=[{"name": "eso", "kind": "eso", "bandwidth": w}],
                    compensation__observer="eso", controller__feedback="measured")  # fmt: skip
    fed = dataclasses.replace(base.axes[0], controller=dataclasses.replace(
        base.axes[0].controller, feedback="observer:eso"))  # fmt: skip
    period = base.sim.period
    for inertia in (1.0, 2.5):
        measured = axis_poles(base.axes[0], period, inertia).poles
        poles = axis_poles(fed, period, inertia).poles
        expected = np.concatenate([measured, [1.0 - period * w] * 2])
        # a double root moves by sqrt(eps) under rounding
        np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(expected), atol=1e-6)


def test_precheck_message_names_the_verdict():
    assert " is stable: " in closed_loop_poles(scenario("paper_fig5")).message()
    unstable = closed_loop_poles(scenario("paper_fig5", controller__num=[1.509e9, 15633240.0e4]))
    assert not unstable.stable and " is UNSTABLE: " in unstable.message()


def _closed_loop_polynomial(axis, period: float, inertia: float, estimator_inertia: float | None = None):
    """Characteristic polynomial by hand, from transfer functions: plant v = (T / J) / (z - 1) u,
    controller u = -g C(z) y with g = J when per unit inertia, C by scipy's bilinear transform, and y
    either v or observer 2's v_hat[k+1] = (1 - T k1) v_hat[k] + T u[k] / J_o + T k1 v[k] (J_o the
    inertia the observer assumes):
    (z - 1 + T k1) (z - 1) a + g b (T / J_o (z - 1) + T^2 k1 / J), else (z - 1) a + g (T / J) b."""
    b, a = signal.bilinear(axis.controller.num, axis.controller.den, fs=1.0 / period)
    b = np.concatenate([np.zeros(len(a) - len(b)), b]) * (inertia if axis.controller.per_unit_inertia else 1.0)
    z_1 = np.array([1.0, -1.0])
    if axis.controller.feedback == "measured":
        return np.polyadd(np.polymul(z_1, a), period / inertia * b)
    k1 = axis.observer(axis.controller.feedback_observer).k1
    j_o = inertia if estimator_inertia is None else estimator_inertia
    pole = np.array([1.0, -1.0 + period * k1])
    return np.polyadd(np.polymul(pole, np.polymul(z_1, a)),
                      np.polymul(b, np.polyadd(period / j_o * z_1, [period**2 * k1 / inertia])))  # fmt: skip


@pytest.mark.parametrize("per_unit_inertia", [True, False])
@pytest.mark.parametrize("feedback", ["observer:obs2", "measured"])
def test_precheck_poles_of_each_vehicle_axis_match_the_polynomial_by_hand(per_unit_inertia, feedback):
    """On the rigid plant (two_axis_terrain_rigid), where the polynomial is the paper's loop's."""
    s = scenario("two_axis_terrain_rigid", azimuth__controller__per_unit_inertia=per_unit_inertia,
                 elevation__controller__per_unit_inertia=per_unit_inertia,
                 azimuth__controller__feedback=feedback, elevation__controller__feedback=feedback)  # fmt: skip
    model = load_model(s)
    largest = 0.0
    for axis in s.axes:
        inertia = model.axis(axis.name).inertia
        assert inertia > 1000.0  # kg m^2: a J != 1 case
        poles = axis_poles(axis, s.sim.period, inertia).poles
        expected = np.roots(_closed_loop_polynomial(axis, s.sim.period, inertia))
        np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(expected), atol=1e-7)
        largest = max(largest, float(np.max(np.abs(expected))))
    assert closed_loop_poles(s).max_magnitude == pytest.approx(largest, abs=1e-9)


@pytest.mark.parametrize("unstable", ["azimuth", "elevation"])
def test_precheck_reports_the_worst_axis_by_name(unstable):
    s = scenario("two_axis_terrain", **{f"{unstable}__controller__num": [1.509e9, 15633240.0e4]})
    report = closed_loop_poles(s)
    assert not report.stable and report.feedback.startswith(f"{unstable}: ")
    other = next(a for a in s.axes if a.name != unstable)
    assert axis_poles(other, s.sim.period, load_model(s).axis(other.name).inertia).stable
    assert report.max_magnitude > 1.0


def test_rate_estimators_default_to_the_papers_unit_inertia():
    for spec in (OBSERVERS["state"](name="o", k1=90.0, k2=1800.0), OBSERVERS["eso"](name="o", bandwidth=200.0)):
        for default, unit in zip(spec.rate_estimator(1e-4), spec.rate_estimator(1e-4, 1.0), strict=True):
            np.testing.assert_array_equal(default, unit)


def test_lugre_starts_in_steady_sliding_at_its_first_rate():
    """z(0) = g(v0) s(v0) / sigma0 makes dz/dt = 0, so the first torque is the Stribeck curve's."""
    model = LuGreFriction()
    for v0 in (1e-3, 0.3, 2.0):
        for v in (v0, -v0):
            assert model.build(1e-4)(v, 0.0) == pytest.approx(model.steady_state(v), rel=1e-12)
    assert model.build(1e-4)(0.0, 0.0) == 0.0


@pytest.mark.parametrize("name", ["two_axis_prescribed", "two_axis_terrain"])
def test_hull_yaw_command_follows_its_harmonics_with_their_phases(name):
    s = scenario(name, duration=0.05, metrics_start=0.0, hull__yaw_amplitude=[0.02, 0.01],
                 hull__yaw_frequency=[0.3, 7.0], hull__yaw_phase=[0.7, -1.2])  # fmt: skip
    tr = run(s).trace
    expected = 0.02 * np.sin(2 * np.pi * 0.3 * tr.time + 0.7) + 0.01 * np.sin(2 * np.pi * 7.0 * tr.time - 1.2)
    np.testing.assert_allclose(tr.hull_rate_command, expected, rtol=0, atol=1e-15)


# --- observers: the interface contract and edge cases -----------------------------------------


@pytest.mark.parametrize("kind", sorted(OBSERVERS))
def test_every_observer_keeps_its_name_and_reports_nan_v_hat_only_when_it_has_none(kind):
    cls = OBSERVERS[kind]
    fields = {f.name for f in dataclasses.fields(cls)}
    spec = cls(**{k: v for k, v in VALID.items() if k in fields})
    obs = spec.build(1e-4, 2.5)
    assert obs.name == spec.name
    for _ in range(3):
        obs.update(0.1, 0.3, 1.0)
    assert math.isfinite(obs.f_hat)
    assert math.isfinite(obs.v_hat) == spec.provides_rate


def test_dob_sees_no_disturbance_on_a_body_coasting_at_constant_rate():
    """No torque, no disturbance, v_m = 0.4 rad/s from the first sample: the backward difference is
    zero from the start (the first sample has no predecessor, not a predecessor at rest)."""
    obs = OBSERVERS["dob"](name="dob", bandwidth=200.0, order=2).build(1e-4, 2.5)
    for _ in range(100):
        obs.update(0.0, 0.4, 1.0)
        assert obs.f_hat == 0.0


# --- the sign function and friction at rest ---------------------------------------------------


def test_sign_is_zero_at_zero_and_odd():
    assert sign(0.0) == 0.0 and sign(-0.0) == 0.0
    for x in (1e-300, 0.5, 1.0, 2.0, math.inf):
        assert sign(x) == 1.0 and sign(-x) == -1.0


@pytest.mark.parametrize("kind", sorted(k for k, cls in FRICTION_MODELS.items() if hasattr(cls, "torque")))
def test_memoryless_friction_is_zero_at_zero_relative_rate_and_odd(kind):
    model = FRICTION_MODELS[kind]()
    assert model.torque(0.0) == 0.0
    for x in (1e-4, 0.01, 0.3):
        assert model.torque(-x) == -model.torque(x) != 0.0


def test_lugre_steady_state_is_zero_at_rest_and_odd():
    model = LuGreFriction()
    assert model.steady_state(0.0) == 0.0
    for x in (1e-4, 0.01, 0.3):
        assert model.steady_state(-x) == -model.steady_state(x) > -math.inf


# --- validation generated from the parameter tables -----------------------------------------

BASE = scenario("paper_fig5")
VALID = {"name": "o", "gain": 20.0, "k1": 90.0, "k2": 1800.0, "bandwidth": 200.0}


def _violations(cls: type) -> list[tuple[str, object, str]]:
    """(field, a violating value, words of the message) for every range rule of ``cls``."""
    out = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if "unit" not in meta:
            continue
        hint = hints[f.name]
        if typing.get_origin(hint) in (typing.Union, types.UnionType):
            hint = next(a for a in typing.get_args(hint) if a is not type(None))
        integer = hint is int
        array = typing.get_origin(hint) is tuple
        unit = f" {meta['unit']}" if meta["unit"] else ""  # the message quotes the unit, if any
        if meta.get("gt") is not None:
            bad = int(meta["gt"]) if integer else float(meta["gt"])
            out.append((f.name, [bad] if array else bad, f"expected > {meta['gt']}{unit})"))
        if meta.get("ge") is not None:
            bad = int(meta["ge"]) - 1 if integer else float(meta["ge"]) - 1.0
            out.append((f.name, [bad] if array else bad, f"expected >= {meta['ge']}{unit})"))
        if meta.get("choices"):
            out.append((f.name, "no_such_choice", "unknown value"))
        if meta.get("nonempty"):
            out.append((f.name, [], "must not be empty"))
        if array:
            out.append((f.name, [0.0] * (meta["max_items"] + 1), "too many values"))
    return out


def _cases():
    cases = [(name, {name: value}, words, "top") for name, value, words in _violations(_Top)]
    sections = {"sim": SimSpec, "sensors": SensorSpec, "compensation": CompensationSpec, "controller": ControllerSpec,
                "gun": GunSpec, "vehicle": VehicleSpec}  # fmt: skip
    for section, cls in sections.items():
        cases += [(f"{section}.{name}", {f"{section}.{name}": value}, words, section) for name, value, words in
                  _violations(cls)]  # fmt: skip
    for kind, cls in FRICTION_MODELS.items():
        for name, value, words in _violations(cls):
            cases.append((f"friction.{name}", {"friction": {"kind": kind, name: value}}, words, kind))
    bases = {
        "harmonics": {"amplitude": [0.01], "frequency": [1.0], "phase": [0.0]},
        "recorded": {"path": str(SCENARIOS / "data" / "hull_recorded.csv")},
    }
    for kind, cls in HULL_PROFILES.items():
        base = {"kind": kind, **bases.get(kind, {})}
        for name, value, words in _violations(cls):
            table = {**base, name: value}
            if kind == "harmonics" and name in ("amplitude", "frequency", "phase") and len(value) != 1:
                table = {**base, **dict.fromkeys(("amplitude", "frequency", "phase"), value)}
            cases.append((f"hull.{name}", {"hull": table}, words, kind))
    for kind, cls in OBSERVERS.items():
        fields = {f.name for f in dataclasses.fields(cls)}
        valid = {k: v for k, v in VALID.items() if k in fields}
        for name, value, words in _violations(cls):
            table = {"kind": kind, **valid, name: value}
            overrides = {"observer": [table], "compensation.observer": "", "controller.feedback": "measured"}
            cases.append((f"observer[0].{name}", overrides, words, kind))
    return cases


CASES = _cases()


def test_the_generated_cases_cover_every_component():
    covered = {case[3] for case in CASES}
    ranged = {kind for registry in (FRICTION_MODELS, HULL_PROFILES, OBSERVERS) for kind, cls in registry.items()
              if _violations(cls)}  # fmt: skip
    assert {"top", "sim", "sensors", "compensation", "controller", "vehicle", *ranged} <= covered  # the gun: check()
    assert set(FRICTION_MODELS) | set(OBSERVERS) <= ranged  # every friction model and observer has range rules


@pytest.mark.parametrize(
    ("field", "overrides", "words", "component"), CASES, ids=[f"{c[3]}-{c[0]}-{c[2][:12]}" for c in CASES]
)
def test_every_range_rule_of_every_component_refuses_a_violating_value(field, overrides, words, component):
    base = "two_axis_terrain" if component in ("gun", "vehicle") else "paper_fig5"
    with pytest.raises(ScenarioError) as exc:
        load_scenario(SCENARIOS / f"{base}.toml", overrides)
    assert any(f": {field}: " in line and words in line for line in exc.value.problems), exc.value.problems


def test_the_lugre_defaults_are_its_documented_step_bound():
    assert LuGreFriction().max_timestep(1.0) == pytest.approx(3.91e-3, rel=1e-3)
    assert BASE.observer("obs2").k1 == 90.0


# --- observer updates by hand, with J != 1 and a fractional (smooth) sign ----------------------


def test_reduced_order_update_by_hand_with_a_fractional_sign_and_inertia():
    """Eq. (6) as forward Euler: the first sample only stores v_m and s; then
    f_hat += T (-k f_hat + k s_prev (u_prev - J (v_m - v_prev) / T))."""
    from turret_stab.observers import ReducedOrderSpec

    inertia, period, k = 2.5, 1e-3, 20.0
    o = ReducedOrderSpec(name="o", gain=k, initial=0.04).build(period, inertia)
    o.update(0.3, 0.7, 0.5)
    assert o.f_hat == 0.04  # nothing to difference yet
    f1 = 0.04 + period * (-k * 0.04 + k * 0.5 * (0.2 - inertia * (0.9 - 0.7) / period))
    o.update(0.2, 0.9, -0.25)
    assert o.f_hat == pytest.approx(f1, rel=1e-14)
    f2 = f1 + period * (-k * f1 - k * 0.25 * (0.1 - inertia * (0.8 - 0.9) / period))
    o.update(0.1, 0.8, 1.0)
    assert o.f_hat == pytest.approx(f2, rel=1e-14)


def test_state_observer_update_by_hand_with_a_fractional_sign_and_inertia():
    """Eqs. (10)-(11) as forward Euler from sample k-1: v_hat' = (u - f_hat s) / J + k1 (v - v_hat),
    f_hat' = -k2 J s (v - v_hat); before the first sample v_hat = v = s = 0."""
    from turret_stab.observers import StateSpec

    inertia, period, k1, k2 = 2.5, 1e-3, 90.0, 1800.0
    o = StateSpec(name="o", k1=k1, k2=k2, initial=0.05).build(period, inertia)
    o.update(0.3, 0.7, 0.5)
    v1 = period * 0.3 / inertia  # s = 0 and no rate error yet: only the input moves v_hat
    assert (o.v_hat, o.f_hat) == (pytest.approx(v1, rel=1e-14), 0.05)
    o.update(0.2, 0.9, -0.25)
    e = 0.7 - v1
    v2 = v1 + period * ((0.2 - 0.05 * 0.5) / inertia + k1 * e)
    f2 = 0.05 + period * (-k2 * inertia * 0.5 * e)
    assert (o.v_hat, o.f_hat) == (pytest.approx(v2, rel=1e-14), pytest.approx(f2, rel=1e-14))


# --- pre-check: controllers of order 0 and 3 against the characteristic polynomial -------------


@pytest.mark.parametrize(
    ("num", "den"),
    [([0.0], [1.0]), ([20.0], [1.0]), ([3e5, 4e7, 1e9], [1.0, 900.0, 2e5, 0.0])],
    ids=["zero", "static", "order3"],
)
def test_precheck_poles_of_a_static_and_a_third_order_controller(num, den):
    """Measured feedback, plant T / (z - 1): the poles are the roots of A(z)(z - 1) + T B(z). C(s) = 0
    is the only order-0 controller (scipy's Tustin of a static gain is first order, with a pole-zero
    pair at z = 1); its loop is the plant's integrator alone, a pole at 1."""
    s = scenario("paper_fig3", controller__num=num, controller__den=den)
    b, a = tustin(tuple(num), tuple(den), s.sim.period)
    expected = np.sort_complex(np.roots(np.polyadd(np.polymul(a, [1.0, -1.0]), s.sim.period * b)))
    report = closed_loop_poles(s)
    assert np.sort_complex(report.poles) == pytest.approx(expected, abs=1e-9)
    assert report.max_magnitude == pytest.approx(np.max(np.abs(expected)), rel=1e-9)  # roots near 1: 3e-12 apart


def test_precheck_message_of_one_axis_names_the_feedback_without_an_axis():
    report = closed_loop_poles(scenario("paper_fig5"))
    assert report.feedback == "observer:obs2"
    assert report.message().startswith(
        "closed loop (plant 1/s, compensation from obs2 left out (s(v_r) = 0), C(s) by Tustin at T = 0.0001 s, "
        "feedback observer:obs2, friction ignored) is stable"
    )


# --- line of sight across the +-pi seam, and hull profiles on integer times ---------------------


def test_traverse_is_wrapped_across_the_azimuth_seam():
    """Reference azimuth 3.0 rad, bore azimuth -3.0 rad: 0.283 rad apart, not -6 or 3.42."""
    from turret_stab.metrics import line_of_sight

    reference = np.array([math.cos(3.0), math.sin(3.0), 0.0])
    bore = np.array([[math.cos(-3.0), math.sin(-3.0), 0.0], [math.cos(2.9), math.sin(2.9), 0.0]])
    angle, traverse, elevation = line_of_sight(bore, reference)
    np.testing.assert_allclose(traverse, [2 * math.pi - 6.0, -0.1], rtol=1e-12)
    np.testing.assert_allclose(angle, [2 * math.pi - 6.0, 0.1], rtol=1e-12)
    np.testing.assert_allclose(elevation, 0.0, atol=1e-15)
    up_down = np.array([[0.0, 0.0, 1.0 + 2e-16], [0.0, 0.0, -1.0 - 2e-16]])  # unit vectors rounded past +-1
    np.testing.assert_allclose(line_of_sight(up_down, np.array([1.0, 0.0, 0.0]))[2], [math.pi / 2, -math.pi / 2],
                               rtol=1e-15)  # fmt: skip


def test_harmonics_on_an_integer_time_array_are_floats():
    h = Harmonics(amplitude=(0.02,), frequency=(0.25,))
    np.testing.assert_allclose(h.rates(np.arange(3)), 0.02 * np.sin(2 * np.pi * 0.25 * np.arange(3)), atol=1e-17)


def test_a_problem_without_a_field_is_its_message_alone():
    from turret_stab.params import Problems

    problems = Problems()
    problems.add("", "hull: something")
    problems.add("a.b", "wrong")
    assert problems.messages == ["hull: something", "a.b: wrong"]


# --- type messages name the expected type as the docs do ----------------------------------------


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("friction.coulomb", "a", "a number"),
        ("observer.obs2.name", 3, "a string"),
        ("controller.per_unit_inertia", 1, "true or false"),
        ("controller.num", "x", "an array of numbers"),
        ("controller.torque_limit", "x", "a number (or no value)"),
        ("sensors.turret_gyro_noise", [1.0], "a number (or no value)"),
        ("seed", 1.5, "an integer"),
    ],
)
def test_a_wrong_type_names_the_expected_type(key, value, expected):
    with pytest.raises(ScenarioError) as exc:
        load_scenario(SCENARIOS / "paper_fig5.toml", {key: value})
    field = key.replace("observer.obs2", "observer[1]").rsplit(".", 1)
    ends = f"(got {value!r}, expected {expected})"
    assert any(p.endswith(ends) and field[-1] in p for p in exc.value.problems), exc.value.problems


def test_a_missing_required_field_names_its_type():
    with pytest.raises(ScenarioError) as exc:
        load_scenario(SCENARIOS / "paper_fig5.toml", {"observer.obs2.k1": None})
    assert any(p.endswith("k1: missing required field (expected a number)") for p in exc.value.problems), (
        exc.value.problems
    )


# --- the controller: per unit inertia or not, and clamping on both sides ------------------------


def test_controller_gain_scales_with_inertia_only_per_unit():
    from turret_stab.controller import ControllerSpec

    num, den = (1.509e5, 15633240.0), (1.0, 603.5, 0.0)
    b, a = tustin(num, den, 1e-4)
    for per_unit, factor in ((True, 2.5), (False, 1.0)):
        c = DiscreteController.from_spec(ControllerSpec(num=num, den=den, per_unit_inertia=per_unit), 1e-4, 2.5)
        np.testing.assert_allclose(c.b, b * factor, rtol=1e-15)
        np.testing.assert_allclose(c.a, a, rtol=1e-15)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_a_limited_controller_clamps_both_ways_and_its_state_follows_the_applied_output(order):
    """y = b0 e + z[0] clamped to [low, high]; z[i] = z[i+1] + b[i+1] e - a[i+1] y_applied + w[i+1] (y_applied
    - y), by hand; these a have no root on the unit circle, so w = a (the linear controller runs on, clamped)."""
    b = [0.5, 0.3, -0.2, 0.1][: order + 1]
    a = [1.0, -0.9, 0.2, -0.05][: order + 1]
    c = DiscreteController(np.array(b), np.array(a))
    z = [0.0] * order
    for e, low, high in [(-10.0, -1.0, 1.0), (10.0, -1.0, 1.0), (0.4, -1.0, 1.0), (-3.0, -2.0, 0.5)]:
        raw = b[0] * e + z[0]
        y = min(max(raw, low), high)
        z = [(z[i + 1] if i + 1 < order else 0.0) + b[i + 1] * e - a[i + 1] * y + a[i + 1] * (y - raw)
             for i in range(order)]  # fmt: skip
        assert c.update_limited(e, low, high) == pytest.approx(y, rel=1e-15, abs=1e-15)
        np.testing.assert_allclose(c.state, z, rtol=1e-14, atol=1e-15)
    assert c.update_limited(-100.0, -1.0, 1.0) == -1.0


def test_vehicle_harmonics_on_integer_times_are_floats_and_mismatched_lengths_raise():
    from turret_stab.disturbance import Prescribed

    p = Prescribed(yaw_amplitude=(0.02,), yaw_frequency=(0.25,), pitch_amplitude=(0.01,), pitch_frequency=(0.25,))
    t = np.arange(3)
    np.testing.assert_allclose(p.rates(t), 0.02 * np.sin(2 * np.pi * 0.25 * t), atol=1e-17)
    np.testing.assert_allclose(p.vehicle_rates(t)[:, 1], 0.01 * np.sin(2 * np.pi * 0.25 * t), atol=1e-17)
    with pytest.raises(ValueError):  # built in Python, unvalidated: a harmonic is not silently dropped
        Prescribed(yaw_amplitude=(0.02, 0.01), yaw_frequency=(0.25,)).rates(np.array([0.1]))


def test_a_reference_bore_rounded_past_a_pole_is_clamped():
    from turret_stab.metrics import line_of_sight

    bore = np.array([[1.0, 0.0, 0.0]])
    for z in (1.0 + 2e-16, -1.0 - 2e-16):
        elevation = line_of_sight(bore, np.array([0.0, 0.0, z]))[2][0]
        assert elevation == pytest.approx(-math.copysign(math.pi / 2, z), rel=1e-15)


def test_defaults_of_inertia_are_unit_inertia():
    """``axis_poles`` and the observers' ``build`` default to J = 1 (the paper's plant)."""
    from turret_stab.observers import ExtendedStateObserverSpec

    axis = scenario("paper_fig5", controller__per_unit_inertia=False).axes[0]  # per unit, J would cancel
    np.testing.assert_array_equal(axis_poles(axis, 1e-4).poles, axis_poles(axis, 1e-4, 1.0).poles)
    assert not np.allclose(
        np.sort_complex(axis_poles(axis, 1e-4, 2.0).poles), np.sort_complex(axis_poles(axis, 1e-4).poles)
    )
    assert ExtendedStateObserverSpec(name="e", bandwidth=200.0).build(1e-4).inertia == 1.0


def test_a_zero_leading_denominator_is_named_as_written():
    with pytest.raises(ScenarioError) as exc:
        load_scenario(SCENARIOS / "paper_fig5.toml", {"controller.den": [0.0, 603.5, 0.0]})
    assert any(p.endswith("controller.den: leading coefficient is zero (got 0.0, expected nonzero)")
               for p in exc.value.problems), exc.value.problems  # fmt: skip


def test_an_improper_controller_is_named_as_written():
    with pytest.raises(ScenarioError) as exc:
        load_scenario(SCENARIOS / "paper_fig5.toml", {"controller.num": [1.0, 2.0, 3.0, 4.0]})
    assert any(p.endswith("controller.num: C(s) is improper (got 4 coefficients, expected at most 3)")
               for p in exc.value.problems), exc.value.problems  # fmt: skip


def test_trace_columns_are_named_as_documented_and_each_names_its_own_array():
    """The names ``Trace.columns`` documents, written out; each name's array is the attribute it names."""
    from turret_stab.trace import Trace

    tr = Trace.empty(2, {"azimuth": ["o"]}, vehicle=True)
    axis = [
        f"axes/azimuth/{c}"
        for c in (
            "rate",
            "rate_measured",
            "hull_rate",
            "hull_rate_measured",
            "relative_rate",
            "relative_rate_measured",
            "angle",
            "control",
            "control_feedback",
            "control_compensation",
            "friction",
            "estimate/o",
            "rate_estimate/o",
        )
    ]
    vehicle = [
        f"vehicle/{c}"
        for c in (
            "hull_pitch_rate",
            "hull_roll_rate",
            "hull_bounce_velocity",
            "hull_bounce_acceleration",
            "bore_x",
            "bore_y",
            "bore_z",
            "trunnion_accel_z",
            "hull_bounce",
            "hull_pitch",
            "hull_roll",
            "azimuth_joint",
            "elevation_joint",
            "hull_yaw_rate",
            "stations_lifted",
        )
    ]
    columns = list(tr.columns())
    assert [name for name, _ in columns] == ["time", "hull_rate_command", "hull_angle", *axis, *vehicle]
    by_name = dict(columns)
    assert by_name["hull_rate_command"] is tr.hull_rate_command and by_name["hull_angle"] is tr.hull_angle
    assert by_name["axes/azimuth/estimate/o"] is tr.estimate["o"]
    assert by_name["axes/azimuth/rate_estimate/o"] is tr.rate_estimate["o"]
    assert by_name["vehicle/bore_z"] is tr.vehicle["bore_z"] and by_name["time"] is tr.time


def test_harmonic_hull_commands_equal_the_sum_of_sines_written_out_with_phases():
    """Every profile built on the sum of sines, with nonzero phases (the shipped two-axis ones have none)."""
    from turret_stab.disturbance import HULL_PROFILES

    t = np.array([0.0, 0.013, 0.37, 1.9])
    a, f, p = (0.02, 0.01), (1.0, 3.3), (0.5, -1.2)

    def by_hand(times):
        terms = list(zip(a, f, p, strict=True))
        return np.array([sum(ai * math.sin(2 * math.pi * fi * x + pi) for ai, fi, pi in terms) for x in times])

    paper = HULL_PROFILES["harmonics"](amplitude=a, frequency=f, phase=p)
    np.testing.assert_allclose(paper.rates(t), by_hand(t), rtol=1e-13, atol=1e-17)
    assert [paper.rate(float(x)) for x in t] == pytest.approx(list(by_hand(t)), rel=1e-13, abs=1e-17)
    vehicle = HULL_PROFILES["prescribed"](yaw_amplitude=a, yaw_frequency=f, yaw_phase=p, pitch_amplitude=a,
                                           pitch_frequency=f, pitch_phase=p, roll_amplitude=(0.05,),
                                           roll_frequency=(1.4,), roll_phase=(0.3,))  # fmt: skip
    np.testing.assert_allclose(vehicle.rates(t), by_hand(t), rtol=1e-13, atol=1e-17)
    rates = vehicle.vehicle_rates(t)
    assert rates.shape == (4, 3) and np.all(rates[:, 0] == 0.0)  # no bounce harmonics
    np.testing.assert_allclose(rates[:, 1], by_hand(t), rtol=1e-13, atol=1e-17)
    np.testing.assert_allclose(rates[:, 2], 0.05 * np.sin(2 * math.pi * 1.4 * t + 0.3), rtol=1e-13, atol=1e-17)


def test_isolation_of_a_hull_at_rest_is_none_not_an_error():
    """A hull exactly at rest (a synthetic trace: in MuJoCo the turret's reaction always moves it a
    little) under a moving turret: rms(v_d) / rms(v) = 0, whose dB value is reported as None."""
    s = scenario("paper_fig5", metrics_start=0.0)
    tr = synthetic_trace(50, s.sim.period, ["obs1", "obs2"], np.random.default_rng(5))
    tr.hull_rate[:] = 0.0
    acc = MetricsAccumulator(s)
    acc.add(tr, 0)
    m = acc.result()
    assert m["rate_rms"] > 0 and m["isolation_db"] is None


def test_the_pre_check_of_an_axis_defaults_to_the_papers_unit_inertia():
    from turret_stab.stability import axis_poles

    s = scenario("paper_fig5", controller__per_unit_inertia=False)  # C(s) as written: the poles move with J
    default, unit, heavy = (axis_poles(s.axes[0], s.sim.period, *j).poles for j in ((), (1.0,), (2.0,)))
    np.testing.assert_array_equal(np.sort_complex(default), np.sort_complex(unit))
    assert not np.allclose(np.sort_complex(default), np.sort_complex(heavy))


def test_a_scenario_made_in_python_has_the_defaults_of_a_file_that_omits_the_same_keys():
    from turret_stab.scenario import Scenario, scenario_from_text

    text = 'name = "x"\nduration = 1.0\n[hull]\namplitude = [0.01]\nfrequency = [1.0]\n'
    parsed = scenario_from_text(text, "x.toml")
    made = Scenario(name="x", duration=1.0, hull=parsed.hull)
    for field in ("description", "seed", "metrics_start", "sim", "axes", "gun", "vehicle"):
        assert getattr(made, field) == getattr(parsed, field), field
    assert (made.seed, made.metrics_start) == (0, 0.0)  # the README's schema: seed 0, the window from t = 0
    assert made.friction == PaperFriction()  # Eq. (22), not an ideal bearing


def test_a_scenario_changed_in_python_is_checked_field_by_field_again():
    """``dataclasses.replace`` re-validates: a top-level field is named without a prefix, an observer's
    range is checked past its unit-less ``name``, a sensor's past a None (optional) one before it."""

    from turret_stab.observers import ReducedOrderSpec
    from turret_stab.sensors import SensorSpec

    s = scenario("paper_fig5")
    with pytest.raises(ScenarioError) as exc:
        dataclasses.replace(s, duration=-1.0)
    assert any(p.split(": ", 1)[1].startswith("duration: out of range") for p in exc.value.problems), exc.value
    axis = s.axes[0]
    bad_gain = dataclasses.replace(axis, observers=(ReducedOrderSpec(name="obs1", gain=-2.0), axis.observers[1]))
    with pytest.raises(ScenarioError, match=r"observer\[0\]\.gain: out of range \(got -2\.0"):
        dataclasses.replace(s, axes=(bad_gain,))
    bad_noise = dataclasses.replace(axis, sensors=SensorSpec(turret_gyro_noise=None, hull_gyro_noise=-1.0))
    with pytest.raises(ScenarioError, match=r"sensors\.hull_gyro_noise: out of range \(got -1\.0"):
        dataclasses.replace(s, axes=(bad_noise,))


def test_only_a_two_axis_trace_has_vehicle_columns_and_a_decimated_keeper_holds_just_its_rows():
    from turret_stab.trace import Trace, TraceKeeper

    assert run(scenario("paper_fig5", duration=0.01, metrics_start=0.0)).trace.vehicle == {}
    assert Trace.empty(3, ["o"]).vehicle == {} and len(Trace.empty(3, ["o"], vehicle=True).vehicle) == 15
    keeper = TraceKeeper(10_000, ["o"], max_samples=3000)
    assert keeper.step == 4 and len(keeper.trace) == 2500


def test_a_hull_rate_peak_of_exactly_the_limit_is_accepted_and_beyond_it_refused():
    from turret_stab.disturbance import MAX_HULL_RATE

    ok = scenario("paper_fig5", hull__amplitude=[MAX_HULL_RATE / 2, MAX_HULL_RATE / 4, MAX_HULL_RATE / 4])
    assert sum(ok.hull.amplitude) == MAX_HULL_RATE
    with pytest.raises(ScenarioError, match=r"hull\.amplitude: hull rate too high"):
        scenario("paper_fig5", hull__amplitude=[MAX_HULL_RATE / 2, MAX_HULL_RATE / 4, MAX_HULL_RATE / 3])


# The range of every parameter, stated here a second time from the physics (the generated cases
# above check that the code enforces its own tables; this checks the tables). ">= 0": a magnitude
# that may vanish (friction levels, damping, noise std, frequencies); "> 0": a scale that divides or
# sets a time constant (gains, bandwidths, timesteps, stiffness, speeds).
RANGES = {
    "ControllerSpec": {"torque_limit": "> 0.0"},
    "ControllerBase": {"torque_limit": "> 0.0"},  # what a user controller derives from
    "Harmonics": {"frequency": ">= 0.0"},
    "Prescribed": {f"{axis}_frequency": ">= 0.0" for axis in ("yaw", "pitch", "roll", "bounce")},
    "Terrain": {"speed": "> 0.0", "waviness": "> 0.0", "road_seed": ">= 0", "ramp": ">= 0.0",
                "yaw_frequency": ">= 0.0"},
    "PaperFriction": dict.fromkeys(("coulomb", "viscous", "stribeck", "stribeck_decay"), ">= 0.0"),
    "LuGreFriction": {"sigma0": "> 0.0", "sigma1": ">= 0.0", "sigma2": ">= 0.0", "coulomb": "> 0.0",
                      "stribeck": ">= 0.0", "stribeck_velocity": "> 0.0"},  # z_ss = g(v)/sigma0 needs g > 0
    "MujocoFrictionloss": {"frictionloss": ">= 0.0", "damping": ">= 0.0",
                           "timeconst_steps": ">= 2.0"},  # MuJoCo clamps the time constant to 2 steps
    "ReducedOrderSpec": {"gain": "> 0.0"},  # Theorem 1: k > 0
    "StateSpec": {"k1": "> 0.0", "k2": "> 0.0"},  # Theorem 2: s^2 + k1 s + k2 Hurwitz
    "FriedlandParkSpec": {"gain": "> 0.0", "mu": "> 0.0"},
    "DisturbanceObserverSpec": {"bandwidth": "> 0.0", "order": ">= 1"},
    "ExtendedStateObserverSpec": {"bandwidth": "> 0.0"},
    "_Top": {"duration": "> 0.0", "seed": ">= 0", "metrics_start": ">= 0.0"},
    "SimSpec": {"timestep": "> 0.0", "control_period": "> 0.0"},
    "CompensationSpec": {"sign_width": "> 0.0"},
    "SensorSpec": {**dict.fromkeys(("turret_gyro_noise", "hull_gyro_noise", "relative_rate_noise", "gyro_bandwidth"),
                                   ">= 0.0"), "delay_samples": ">= 0"},  # a bandwidth of 0: no filter
    "DriveSpec": {"motor_inertia": "> 0.0", "stiffness": "> 0.0", "damping": ">= 0.0", "backlash": ">= 0.0",
                  "torque_bandwidth": ">= 0.0"},  # a torque bandwidth of 0: an ideal torque source
    "ExcitationSpec": {"frequency": ">= 0.0", "ramp": ">= 0.0"},  # amplitudes of either sign; a ramp of 0: none
    "VehicleSpec": {"track_half_width": "> 0.0", "spring": "> 0.0", "damper": ">= 0.0", "contact_length": ">= 0.0"},
    "GunSpec": {},
    "Recorded": {},
}  # fmt: skip


def test_every_parameter_has_the_range_its_physics_asks_for():
    found = {
        cls.__name__: {
            f.name: f"{op} {f.metadata[key]}"
            for f in dataclasses.fields(cls)
            if "unit" in f.metadata
            for key, op in (("gt", ">"), ("ge", ">="))
            if f.metadata[key] is not None
        }
        for cls in parameter_classes()
    }
    assert found == RANGES
