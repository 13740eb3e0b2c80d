"""The compliant drive and the gyro's dynamics (issue 24): the two-inertia train against its closed forms,
the shaft's dead band, the pre-check on the whole plant, and both backends bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import SCENARIOS

from turret_stab import load_scenario, run
from turret_stab.errors import ScenarioError
from turret_stab.loop import ClosedLoop
from turret_stab.scenario import load_model
from turret_stab.stability import closed_loop_poles, continuous_plant

FIG5 = SCENARIOS / "paper_fig5_noisefree.toml"
IDEAL = {"friction": {"kind": "paper", "coulomb": 0.0, "viscous": 0.0, "stribeck": 0.0}}
STILL = {"kind": "harmonics", "amplitude": [0.0], "frequency": [1.0]}
OPEN = {**IDEAL, "controller.num": [0.0], "controller.den": [1.0], "compensation.observer": "",
        "controller.feedback": "measured", "hull": STILL}  # fmt: skip
JM, K = 0.25, 400.0  # kg m^2, N m/rad: on the paper's 1 kg m^2 turret, sqrt(400 (4 + 1)) = 44.7 rad/s = 7.1 Hz


def drive(**extra):
    return {"drive": {"motor_inertia": JM, "stiffness": K, **extra}}


def test_the_axis_inertia_is_the_load_and_the_rotor_and_the_rigid_model_is_untouched():
    tm = load_model(load_scenario(FIG5, drive()))
    axis = tm.axes[0]
    assert axis.compliant and axis.load_inertia == pytest.approx(1.0, rel=1e-12)
    assert axis.inertia == pytest.approx(1.0 + JM, rel=1e-12)
    rigid = load_model(load_scenario(FIG5)).axes[0]
    assert not rigid.compliant and rigid.inertia == 1.0 and rigid.rotor_dof == -1


def test_a_free_two_inertia_train_rings_at_sqrt_k_over_the_reduced_inertia():
    """The rotor given 0.1 rad/s and the load at rest, no friction, no control: the twist oscillates at
    sqrt(k (1/Jm + 1/Jl)) about the common rate 0.1 Jm / (Jm + Jl), which momentum conservation fixes."""
    s = load_scenario(FIG5, {**OPEN, **drive()}, duration=2.0)
    loop = ClosedLoop(s)
    am = loop.turret.axes[0]
    loop.data.qvel[am.rotor_dof] += 0.1
    trace_rate = []
    loop.run(sinks=[lambda block, start: trace_rate.append(block.axes["azimuth"].rate.copy())])
    rate = np.concatenate(trace_rate)
    mean = 0.1 * JM / (JM + 1.0)
    crossings = np.flatnonzero(np.diff(np.sign(rate - mean)) != 0)
    assert len(crossings) > 20
    whole = crossings[: len(crossings) - (len(crossings) - 1) % 2]  # an even number of half-periods
    assert np.mean(rate[whole[0] : whole[-1]]) == pytest.approx(mean, rel=2e-3)
    period = 2 * np.mean(np.diff(crossings)) * s.sim.period
    assert 2 * math.pi / period == pytest.approx(math.sqrt(K * (1 / JM + 1 / 1.0)), rel=2e-3)


def test_the_linear_plant_has_the_two_inertia_resonance_and_the_motor_side_antiresonance():
    s = load_scenario(FIG5, drive(damping=0.0))
    a, b, _, _ = continuous_plant(s.axes[0], 1.0, 1.0 + JM)
    modes = sorted(abs(np.linalg.eigvals(a).imag))
    assert modes[-1] == pytest.approx(math.sqrt(K * (1 / JM + 1.0)), rel=1e-12)
    # seen from the motor (its rate over its torque) the load's mode sqrt(k / Jl) cancels: a zero there
    motor = np.array([[0.0, 1.0, 0.0]])
    zeros = np.roots(_numerator(a, b, motor))
    assert max(abs(zeros.imag)) == pytest.approx(math.sqrt(K / 1.0), rel=1e-9)


def _numerator(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Numerator polynomial of c (sI - A)^-1 b, from scipy's ss2tf."""
    from scipy.signal import ss2tf

    num, _ = ss2tf(a, b, c, np.zeros((1, 1)))
    return np.trim_zeros(num[0], "f")


def test_the_shaft_transmits_nothing_inside_its_play_and_k_times_the_rest_beyond():
    play = 2e-3  # rad, total
    s = load_scenario(FIG5, {**OPEN, **drive(backlash=play, damping=0.0)}, duration=0.01)
    loop = ClosedLoop(s)
    am, d = loop.turret.axes[0], loop.data
    for twist, expected in ((0.0, 0.0), (0.9e-3, 0.0), (-0.99e-3, 0.0), (1.5e-3, K * 0.5e-3), (-3e-3, -K * 2e-3)):
        d.qpos[am.rotor_qpos], d.qpos[am.qpos] = twist, 0.0
        d.qfrc_passive[:] = 0.0
        loop.axes[0].shaft()
        assert d.qfrc_passive[am.dof] == pytest.approx(expected, abs=1e-15), twist  # on the load
        assert d.qfrc_passive[am.rotor_dof] == pytest.approx(-expected, abs=1e-15)  # and back on the rotor


def test_the_pre_check_refuses_the_papers_loop_on_a_resonant_drive_naming_its_mode_and_accepts_a_slow_one():
    """The paper's C(s) crosses over near 40 Hz: on a 7.1 Hz drive with a damping ratio of 0.1 (c = 0.2 omega /
    (1/Jm + 1/Jl) = 1.79 N m s/rad) its sampled loop has a pole outside the unit circle; a PI crossing over
    at 1 Hz is stable on the same drive."""
    damped = drive(damping=0.2 * math.sqrt(K * 5.0) / 5.0)
    resonant = closed_loop_poles(load_scenario(FIG5, damped))
    assert not resonant.stable and "two-inertia drive 7.118 Hz" in resonant.message()
    assert "a mode at" in resonant.message() and 0.5 < resonant.mode_frequency < 100.0
    slow = {"controller.num": [2 * math.pi * 1.0, (2 * math.pi * 1.0) ** 2 / 4], "controller.den": [1.0, 0.0]}
    assert closed_loop_poles(load_scenario(FIG5, {**damped, **slow})).stable


def test_a_gyro_delay_and_low_pass_enter_the_pre_check():
    """The paper's loop has about 45 degrees of phase margin near 40 Hz: 30 samples of delay (3 ms, 43
    degrees there) nearly exhaust it, 40 (58 degrees) make it unstable; a 20 Hz gyro low-pass too."""
    assert closed_loop_poles(load_scenario(FIG5, {"sensors.delay_samples": 20})).stable
    assert not closed_loop_poles(load_scenario(FIG5, {"sensors.delay_samples": 40})).stable
    assert not closed_loop_poles(load_scenario(FIG5, {"sensors.gyro_bandwidth": 20.0})).stable
    assert closed_loop_poles(load_scenario(FIG5, {"sensors.gyro_bandwidth": 2000.0})).stable


def test_a_shaft_too_stiff_for_the_timestep_is_refused_with_the_timestep_it_needs():
    with pytest.raises(ScenarioError, match=r"drive.stiffness: the shaft's mode .* is too fast for the timestep"):
        load_scenario(FIG5, drive() | {"drive": {"motor_inertia": 0.01, "stiffness": 1e6}})


@pytest.mark.parametrize("scenario", ["paper_fig5", "two_axis_terrain_feedback"])
def test_both_backends_give_the_same_run_bit_for_bit_with_a_drive_and_gyro_dynamics(scenario):
    pytest.importorskip("numba")
    if scenario == "paper_fig5":
        extra = {**drive(damping=0.5, backlash=1e-4, torque_bandwidth=200.0), "sensors.gyro_bandwidth": 300.0,
                 "sensors.delay_samples": 2, "controller.num": [150.0, 150.0 * 60.0],
                 "controller.den": [1.0, 0.0]}  # fmt: skip
    else:
        extra = {"azimuth.drive": {"motor_inertia": 2000.0, "stiffness": 2e7, "damping": 2e4, "backlash": 1e-4,
                                   "torque_bandwidth": 100.0},
                 "azimuth.sensors.gyro_bandwidth": 200.0, "azimuth.sensors.delay_samples": 2,
                 "elevation.drive": {"motor_inertia": 300.0, "stiffness": 5e6, "damping": 1e3}}  # fmt: skip
    runs = [run(load_scenario(SCENARIOS / f"{scenario}.toml", {**extra, "sim.backend": b}, duration=0.5))
            for b in ("python", "compiled")]  # fmt: skip
    python, compiled = (r.trace for r in runs)
    for (name, x), (_, y) in zip(python.columns(), compiled.columns(), strict=True):
        np.testing.assert_array_equal(x, y, err_msg=name)
    assert {**runs[0].metrics, "backend": ""} == {**runs[1].metrics, "backend": ""}


def test_a_geared_motors_inertia_is_dragged_by_the_base_it_sits_on():
    """The reflected inertia Jm acts on the motor's motion relative to the base (MuJoCo's armature): a hull
    yawing under a frictionless, unpowered turret drags the rotor, and through the shaft the turret. Below
    the drive's resonance rotor and load move as one, so (Jm + Jl) dw_l/dt = Jm dw_hull/dt: the turret takes
    Jm / (Jm + Jl) = 20% of the hull's rate (a rigid drive: 0, the paper's invariant). At 1 Hz, 1/7 of the
    7.1 Hz resonance, the shaft's compliance adds (f / f_r)^2 = 2% to it."""
    hull = {"kind": "harmonics", "amplitude": [0.05], "frequency": [1.0]}
    s = load_scenario(FIG5, {**OPEN, **drive(damping=1.8), "hull": hull}, duration=3.0)
    tr = run(s).trace
    late = tr.time >= 1.0
    ratio = np.std(tr.rate[late]) / np.std(tr.hull_rate[late])
    expected = JM / (JM + 1.0) / (1.0 - (1.0 / 7.118) ** 2)
    assert ratio == pytest.approx(expected, rel=0.02)
    rigid = run(load_scenario(FIG5, {**OPEN, "hull": hull}, duration=3.0)).trace
    assert np.max(np.abs(rigid.rate)) < 1e-9  # the rigid, frictionless, unpowered turret stays still


def test_an_elevated_gun_on_a_compliant_drive_starts_untwisted():
    s = load_scenario(SCENARIOS / "two_axis_terrain.toml", {"gun.elevation0": 0.3})
    tm = load_model(s)
    el = tm.axis("elevation")
    assert tm.initial_qpos[el.qpos] == tm.initial_qpos[el.rotor_qpos] == 0.3


def test_a_disturbance_observers_compensation_enters_the_pre_check():
    """On the rigid plant the DOB's inverse model is exact, so the loop keeps its poles and adds Q's Tustin pole
    (1 - w T/2) / (1 + w T/2) and two at 0 (the last reading and the last torque). On the 7.1 Hz drive under
    a 1 Hz PI, a DOB at 1 rad/s is stable and at 10 rad/s unstable (its inverse model is the rigid one), and
    MuJoCo agrees: frictionless, the 10 rad/s run grows out of bounds while the 1 rad/s run stays put."""
    from turret_stab.errors import SimulationError
    from turret_stab.stability import closed_loop_matrix

    def dob(bandwidth: float) -> dict:
        return {"observer": [{"name": "dob", "kind": "dob", "bandwidth": bandwidth}], "compensation.observer": "dob",
                "controller.feedback": "measured"}  # fmt: skip

    plain = np.linalg.eigvals(closed_loop_matrix(load_scenario(FIG5).axes[0], 1e-4, 1.0)[0])
    matrix, _, what = closed_loop_matrix(load_scenario(FIG5, dob(200.0)).axes[0], 1e-4, 1.0)
    q_pole = (1 - 200.0 * 1e-4 / 2) / (1 + 200.0 * 1e-4 / 2)
    expected = np.sort_complex(np.concatenate([plain, [q_pole, 0.0, 0.0]]))
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(matrix)), expected, atol=1e-7)
    assert "compensation from dob (its linear loop)" in what

    slow = {**drive(damping=0.2 * math.sqrt(K * 5.0) / 5.0), **IDEAL, "controller.num": [2 * math.pi, math.pi**2],
            "controller.den": [1.0, 0.0], "duration": 6.0}  # fmt: skip
    assert closed_loop_poles(load_scenario(FIG5, {**slow, **dob(1.0)})).stable
    unstable = load_scenario(FIG5, {**slow, **dob(10.0)})
    report = closed_loop_poles(unstable)
    assert not report.stable and 7.0 < report.mode_frequency < 8.0  # at the drive's 7.1 Hz
    settled = run(load_scenario(FIG5, {**slow, **dob(1.0)})).trace.rate
    assert np.max(np.abs(settled[-10000:])) < 2 * np.max(np.abs(settled[10000:20000]))
    with pytest.raises(SimulationError):
        run(unstable)
