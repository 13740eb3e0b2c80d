"""Beyond the paper: friction with memory and sticking, sign sources, DOB/ESO/Friedland-Park, studies."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
from conftest import SCENARIOS, scenario
from scipy.linalg import expm

from turret_stab import run
from turret_stab.cli import main
from turret_stab.friction import LuGreFriction
from turret_stab.loop import ClosedLoop
from turret_stab.model import installed_callbacks
from turret_stab.observers import DisturbanceObserverSpec, ExtendedStateObserverSpec, FriedlandParkSpec
from turret_stab.study import load_study

# --- LuGre ---------------------------------------------------------------------------------


def lugre_steady(model: LuGreFriction, v: float, dt: float = 1e-4, steps: int = 20000) -> float:
    torque = model.build(dt)
    f = 0.0
    for k in range(steps):
        f = torque(v, k * dt)
    return f


@pytest.mark.parametrize("v", [-0.2, -0.02, -0.004, 0.001, 0.007, 0.05, 0.3])
def test_lugre_steady_sliding_follows_its_stribeck_curve_and_eq22(v):
    model = LuGreFriction()
    steady = lugre_steady(model, v)
    assert steady == pytest.approx(model.steady_state(v), rel=0.01)
    eq22 = (0.05 + 0.01 * abs(v) + 0.01 * math.exp(-138 * abs(v))) * np.sign(v)
    assert model.steady_state(v) == pytest.approx(eq22, rel=1e-12)  # defaults match Eq. (22)


def plant_with_lugre(force, model: LuGreFriction, dt: float, steps: int):
    """Unit inertia on a fixed base under an applied torque and LuGre friction (semi-implicit Euler)."""
    torque = model.build(dt)
    x = v = 0.0
    xs, fs = np.empty(steps), np.empty(steps)
    for k in range(steps):
        t = k * dt
        fr = torque(v, t)
        v += dt * (force(t) - fr)
        x += dt * v
        xs[k], fs[k] = x, fr
    return xs, fs


def test_lugre_presliding_is_a_spring_of_stiffness_sigma0():
    model = LuGreFriction()
    for f0 in (0.001, 0.003):  # small against g(0) = 0.06 N m, where z ~ x (the |v| z / g term is small)
        xs, fs = plant_with_lugre(lambda t, f0=f0: f0 * min(1.0, t / 0.05), model, 1e-5, 20000)
        assert fs[-1] == pytest.approx(f0, rel=0.01)  # static: friction balances the force
        assert xs[-1] == pytest.approx(f0 / model.sigma0, rel=0.05)


def test_lugre_has_a_hysteresis_loop_under_a_slow_periodic_force():
    model = LuGreFriction()
    dt, period = 1e-5, 0.5
    steps = int(2 * period / dt)
    xs, fs = plant_with_lugre(lambda t: 0.045 * math.sin(2 * math.pi * t / period), model, dt, steps)
    last = slice(steps // 2, steps)  # the second period
    area = abs(np.sum(fs[last][1:] * np.diff(xs[last])))  # the loop integral of F dx
    spring_energy = 0.045**2 / model.sigma0
    assert area > 0.01 * spring_energy


# --- Sign sources --------------------------------------------------------------------------


def test_sign_sources_drive_the_compensation_as_documented():
    base = {"duration": 0.5, "metrics_start": 0.0, "controller__feedback": "measured"}
    tr = run(scenario("paper_fig5_noisefree", compensation__sign="command", **base)).trace
    np.testing.assert_array_equal(tr.control_compensation, tr.estimate["obs2"] * -np.sign(tr.hull_rate_measured))
    tr = run(scenario("paper_fig5_noisefree", compensation__sign="smooth", compensation__sign_width=2e-3, **base)).trace
    smooth = np.array([math.tanh(x / 2e-3) for x in tr.relative_rate_measured])
    np.testing.assert_array_equal(tr.control_compensation, tr.estimate["obs2"] * smooth)


# --- Friedland-Park, DOB, ESO: error dynamics in the linear case --------------------------

T = 1e-4
D = 0.05  # constant disturbance / Coulomb level, N m


def synthetic(n: int, disturbance_sign: float = 1.0, inertia: float = 1.0):
    """J v' = u - D s with s fixed (v stays positive), u a sine; exact at the samples."""
    t = np.arange(n) * T
    u = 0.3 * np.sin(2 * np.pi * 3.0 * t) + D
    v = np.zeros(n)
    v[0] = 0.5
    for k in range(1, n):
        v[k] = v[k - 1] + T * (u[k - 1] - D * disturbance_sign) / inertia
    return t, u, v


def replay(obs, u, v) -> np.ndarray:
    out = np.empty(len(v))
    for k in range(len(v)):
        obs.update(u[k - 1] if k else 0.0, v[k], 1.0)
        out[k] = obs.f_hat
    return out


def test_friedland_park_error_decays_as_exp_minus_k_t_on_a_fixed_base():
    t, u, v = synthetic(5000)
    est = replay(FriedlandParkSpec(name="fp", gain=20.0).build(T), u, v)
    assert np.max(np.abs((D - est) - D * np.exp(-20.0 * t))) < 2e-3 * D


@pytest.mark.parametrize("inertia", [1.0, 2.5])
@pytest.mark.parametrize("order", [1, 2, 3])
def test_dob_estimate_follows_the_step_response_of_q(order, inertia):
    """Constant disturbance D on inertia J: d_hat is D times the step response of (w / (s + w))^n,
    1 - exp(-w t) sum_{i<n} (w t)^i / i!, starting one sample late (d[k-1] is seen at k)."""
    t, u, v = synthetic(4000, inertia=inertia)
    v = v - v[0]  # start at rest: the filters assume a quiet past
    for bandwidth in (50.0, 200.0):
        spec = DisturbanceObserverSpec(name="dob", bandwidth=bandwidth, order=order)
        est = replay(spec.build(T, inertia), u, v)
        wt = bandwidth * np.maximum(t - T, 0.0)
        closed = D * (1.0 - np.exp(-wt) * sum(wt**i / math.factorial(i) for i in range(order)))
        assert np.max(np.abs(est - closed)) < 0.01 * D, bandwidth
        assert est[-1] == pytest.approx(D, rel=1e-3 if order < 3 or bandwidth > 100 else 2e-2)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_dob_does_not_leak_the_known_input(order):
    """No disturbance, a rich torque (1 to 1000 Hz): the plant inverse cancels u exactly, so d_hat
    stays at rounding level. (Filtering u[k-1] with Q and v[k] with a separate Tustin sQ, as before,
    leaked 0.3% of rms(u) at 10 Hz and 1% at 100 Hz and above.)"""
    n = 20000
    t = np.arange(n) * T
    u = sum(0.1 * np.sin(2 * np.pi * f * t + f) for f in (1.0, 10.0, 100.0, 1000.0))
    v = np.concatenate([[0.0], np.cumsum(T * u[:-1])])  # v[k] = v[k-1] + T u[k-1]
    est = replay(DisturbanceObserverSpec(name="dob", bandwidth=200.0, order=order).build(T), u, v)
    assert np.max(np.abs(est)) < 1e-6 * np.sqrt(np.mean(u**2))


@pytest.mark.parametrize("inertia", [1.0, 2.5])
def test_eso_error_follows_s_plus_w_squared(inertia):
    """z1 tracks v, z2 tracks -D / J (the disturbance per unit inertia); f_hat = -J z2 is in N m."""
    t, u, v = synthetic(4000, inertia=inertia)
    w = 150.0
    obs = ExtendedStateObserverSpec(name="eso", bandwidth=w).build(T, inertia)
    v = v - v[0]  # start at rest so that z1(0) = v(0) = 0
    est = replay(obs, u, v)
    a = np.array([[-2 * w, 1.0], [-(w**2), 0.0]])  # e = (v - z1, -d / J - z2)
    e2 = np.array([(expm(a * ti) @ np.array([0.0, -D / inertia]))[1] for ti in t[::40]])
    assert np.max(np.abs(est[::40] - (D + inertia * e2))) < 0.01 * D


# --- Studies -------------------------------------------------------------------------------

STUDY = SCENARIOS / "studies" / "observers_vs_friction.toml"


def test_shipped_study_has_the_full_factorial_and_validates():
    study = load_study(STUDY)
    assert len(study.variants) == 6 * 3 * 3
    assert study.factors == ["observer", "friction", "noise"]
    assert study.seeds == 8


@pytest.mark.processes
def test_compare_on_a_short_study_writes_csv_json_and_charts(tmp_path, capsys):
    text = STUDY.read_text().replace('base = "../paper_fig5.toml"', f'base = "{SCENARIOS / "paper_fig5.toml"}"')
    text = text.split("[factors.friction]")[0] + '[factors.friction]\npaper = { friction = { kind = "paper" } }\n'
    path = tmp_path / "short.toml"
    path.write_text(text)
    out = tmp_path / "out"
    assert main(["compare", str(path), "--out", str(out), "--duration", "0.5", "--jobs", "2", "--seeds", "2"]) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [r["variant"] for r in rows] == [v.name for v in load_study(path).variants]
    assert [[run_["seed"] for run_ in r["runs"]] for r in rows] == [[1, 2]] * len(rows)  # the base is noisy
    assert len((out / "results.csv").read_text().strip().splitlines()) == 1 + len(rows)
    assert len((out / "runs.csv").read_text().strip().splitlines()) == 1 + 2 * len(rows)
    for chart in ("rate_rms.png", "angle_rms.png"):
        assert (out / chart).exists()
    assert "feedback_alone-paper" in capsys.readouterr().out
    # the chart draws each level's mean (mrad/s) with its interval and the paired ratio on the bar
    from turret_stab.study import draw_bar_chart

    fig = draw_bar_chart(load_study(path, seeds=2), rows, "rate_rms")  # a panel per noise level
    heights = sorted(round(p.get_height(), 12) for ax in fig.axes for p in ax.patches)
    means = sorted(round(r["summary"]["rate_rms"]["mean"] * 1e3, 12) for r in rows)
    assert heights == means
    texts = [t.get_text() for ax in fig.axes for t in ax.texts]
    ratios = [r["vs_reference"]["rate_rms"]["mean"] for r in rows if r["levels"]["observer"] != "feedback_alone"]
    assert sorted(texts) == sorted(f"{q:.2g}x" for q in ratios)
    levels = [v.levels["observer"] for v in load_study(path).variants]
    legend = sorted(t.get_text() for t in fig.legends[0].get_texts())
    assert legend == sorted([*dict.fromkeys(levels), "feedback_alone (reference)"])  # one entry per level
    assert "mrad/s" in fig.axes[0].get_ylabel()


def test_study_variant_equals_the_core_runner_exactly():
    study = load_study(STUDY)
    from turret_stab import load_scenario
    from turret_stab.execution import perform
    from turret_stab.study import plan_runs

    _, specs = plan_runs(study, duration=1.0)
    for name in ("obs2-paper-20dB", "obs1-paper-noise_free"):
        variant = next(v for v in study.variants if v.name == name)
        spec = next(s for s in specs if s.key.startswith(f"{name}/"))  # the study's own run, seed included
        direct = run(load_scenario(study.base, {**variant.overrides, "seed": spec.overrides["seed"], "duration": 1.0,
                                                "metrics_start": 0.2}))  # fmt: skip
        assert perform(spec).metrics == direct.metrics


def test_a_bad_variant_is_reported_before_anything_runs(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(
        f'name = "bad"\nbase = "{SCENARIOS / "paper_fig5.toml"}"\n'
        '[factors.x]\nok = {}\nbroken = { "observer" = [{ name = "d", kind = "dob", bandwidth = -1.0 }] }\n'
    )
    assert main(["compare", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "variant 'broken'" in err and "bandwidth" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("inertia", [1.0, 4.0])
@pytest.mark.parametrize(("sigma0", "sigma1"), [(1e5, 316.0), (1e5, 0.0), (1e5, 1.5e4), (1e6, 100.0)])
def test_lugre_pre_sliding_is_stable_below_its_step_bound_and_rings_above(sigma0, sigma1, inertia):
    """Released at 1e-4 rad/s with no force on inertia J: 3% under max_timestep(J) the motion dies out
    (over at least 3 s, for the slow overdamped mode k / c of large sigma1); 3% over it a limit cycle
    remains (the bristle saturates into sliding, so it stays bounded)."""
    model = LuGreFriction(sigma0=sigma0, sigma1=sigma1)
    k, c = sigma0 / inertia, (sigma1 + model.sigma2) / inertia
    bound = model.max_timestep(inertia)
    assert bound == pytest.approx((math.sqrt(c * c + 4 * k) - c) / k, rel=1e-12)  # the Jury bound, other form

    def peaks(dt: float) -> tuple[float, float]:
        torque = model.build(dt)
        v, out = 1e-4, np.empty(max(4000, math.ceil(3.0 / dt)))
        for n in range(len(out)):
            v -= dt * torque(v, n * dt) / inertia
            out[n] = v
        return float(np.max(np.abs(out[:100]))), float(np.max(np.abs(out[-100:])))

    first, last = peaks(0.97 * bound)
    assert last < 2e-3 * first
    first, last = peaks(1.03 * bound)
    assert last > 0.05 * first


def test_lugre_in_mujoco_is_the_plain_semi_implicit_integration():
    """MuJoCo with the LuGre callback (hull held still, no control, released at 1e-4 rad/s) follows the
    plain semi-implicit Euler integration that the step bound is derived for."""
    s = scenario(
        "paper_fig3_noisefree",
        duration=0.5,
        metrics_start=0.0,
        friction={"kind": "lugre"},
        controller__num=[0.0],
        controller__den=[1.0],
        hull__amplitude=[0.0],
        hull__frequency=[0.0],
        hull__phase=[0.0],
    )
    loop = ClosedLoop(s)
    m, d, tm = loop.model, loop.data, loop.turret
    d.qvel[tm.turret_dof] = 1e-4
    mujoco_rate = np.empty(2000)
    with installed_callbacks(loop.passive, loop.control):
        for n in range(len(mujoco_rate)):
            mujoco.mj_step(m, d)
            mujoco_rate[n] = d.qvel[tm.turret_dof]
    torque, v, plain = LuGreFriction().build(1e-4), 1e-4, np.empty(2000)
    for n in range(len(plain)):
        v -= 1e-4 * torque(v, n * 1e-4)
        plain[n] = v
    # the hull's share of the bearing torque (I_turret / I_hull = 1e-5) is all that separates them
    np.testing.assert_allclose(mujoco_rate, plain, rtol=0, atol=2e-5 * 1e-4)
    assert np.max(np.abs(plain[:50])) > 1e-5 > np.max(np.abs(plain[-50:]))  # it did ring down


def test_lugre_starts_in_steady_sliding_without_a_damping_spike():
    """At the first step the bristle is at its steady deflection for the initial relative rate, so the
    friction is the Stribeck curve there (before: a sigma1 v_r spike of 2.8 N m)."""
    result = run(scenario("paper_fig3_noisefree", duration=0.05, metrics_start=0.0, friction={"kind": "lugre"}))
    first_rate = result.trace.relative_rate[0]
    assert abs(first_rate) > 5e-3
    assert result.trace.friction[0] == pytest.approx(LuGreFriction().steady_state(first_rate), rel=1e-12)
    assert np.max(np.abs(result.trace.friction)) < 0.07


def test_stability_precheck_covers_eso_feedback():
    from turret_stab.stability import closed_loop_poles

    s = scenario(
        "paper_fig5",
        observer=[{"name": "eso", "kind": "eso", "bandwidth": 200.0}],
        compensation__observer="eso",
        controller__feedback="observer:eso",
    )
    report = closed_loop_poles(s)
    assert report.stable and len(report.poles) == 1 + 2 + 2


@pytest.mark.parametrize("seeds", ["0", '"8"', "true", "100001"])
def test_a_bad_seeds_value_is_refused(tmp_path, capsys, seeds):
    path = tmp_path / "bad_seeds.toml"
    path.write_text(f'name = "s"\nbase = "{SCENARIOS / "paper_fig5.toml"}"\nseeds = {seeds}\n')
    assert main(["compare", str(path), "--out", str(tmp_path / "out")]) == 2
    assert "seeds: out of range" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
