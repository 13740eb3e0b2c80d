"""Frequency responses (issue 24): the motor-torque excitation on both backends, and the stepped-sine plant and
isolation against closed forms that share no code with them: the rigid plant 1/(J j w), the two-inertia drive's
load-side transfer and its resonance, the gyro delay's phase -w n T, the rigid loop's isolation b / (J s + b +
J C(s)) with a viscous bearing; the python-control prediction against the pre-check's own closed-loop matrix;
and the command's files and refusals. The drive's motor-side antiresonance sqrt(k / Jl) is a zero of the rotor's
rate, which the loop does not measure (its gyro is on the load): tests/test_drive.py checks it in the linear model.
"""

from __future__ import annotations

import csv
import json
import math
import sys

import numpy as np
import pytest
from conftest import SCENARIOS

from turret_stab import load_scenario, run
from turret_stab.cli import main
from turret_stab.errors import ScenarioError
from turret_stab.response import (
    CSV_COLUMNS,
    default_amplitudes,
    linear_model,
    measure,
    phasor,
    predicted_isolation,
    sensed,
)
from turret_stab.response import isolation as measured_isolation
from turret_stab.response import plant as measured_plant

FIG3 = SCENARIOS / "paper_fig3_noisefree.toml"  # the paper's C(s), feedback alone, no noise
FIG5 = SCENARIOS / "paper_fig5_noisefree.toml"
IDEAL = {"friction": {"kind": "paper", "coulomb": 0.0, "viscous": 0.0, "stribeck": 0.0}}
STILL = {"kind": "harmonics", "amplitude": [0.0], "frequency": [1.0]}
OPEN = {**IDEAL, "controller.num": [0.0], "controller.den": [1.0], "compensation.observer": "",
        "controller.feedback": "measured", "hull": STILL}  # fmt: skip
JM, K, C = 0.25, 400.0, 1.8  # kg m^2, N m/rad, N m s/rad on the 1 kg m^2 turret: 7.12 Hz, damping ratio 0.1
T = 1e-4  # s: the paper scenarios' timestep and control period


def paper_c(s: np.ndarray) -> np.ndarray:
    """Eq. (23) per unit inertia, in s."""
    return 1.509e5 * (s + 103.6) / (s * (s + 603.5))


def two_inertia(s: np.ndarray, jm: float = JM, jl: float = 1.0, k: float = K, c: float = C) -> np.ndarray:
    """Motor torque to the load's rate of two inertias on a spring and damper."""
    return (c * s + k) / (s * (jm * jl * s**2 + c * (jm + jl) * s + k * (jm + jl)))


def degrees(x: np.ndarray) -> np.ndarray:
    return np.degrees(np.angle(x))


# --- the excitation ----------------------------------------------------------------------------------------


def test_an_excitation_is_added_at_the_motor_held_per_sample_and_clamped_by_the_torque_limit():
    """Loop open, ideal bearing, hull still: the motor torque is the excitation at every sample (sum of sines,
    its ramp), clipped to the limit, and the rigid turret integrates it: v[k] = T / J sum_{i<k} u[i]."""
    table = {"amplitude": [0.4, 0.15], "frequency": [3.0, 17.0], "phase": [0.2, 1.0], "ramp": 0.05}
    s = load_scenario(FIG5, {**OPEN, "excitation": table, "controller.torque_limit": 0.5}, duration=0.3)
    tr = run(s).trace
    t = np.arange(len(tr.time)) * T
    wanted = [sum(a * math.sin(2 * math.pi * f * x + p) for a, f, p in zip(*(table[k] for k in
              ("amplitude", "frequency", "phase")), strict=True)) for x in t]  # fmt: skip
    ramp = [0.5 * (1 - math.cos(math.pi * x / 0.05)) if x < 0.05 else 1.0 for x in t]
    wanted = np.clip(np.array(wanted) * ramp, -0.5, 0.5)
    assert np.max(np.abs(wanted)) == 0.5  # the limit was reached
    np.testing.assert_allclose(tr.control, wanted, rtol=0, atol=1e-12)
    np.testing.assert_allclose(tr.rate[1:], T / 1.0 * np.cumsum(tr.control)[:-1], rtol=0, atol=1e-12)
    assert np.all(tr.control_compensation == 0.0)  # the excitation is not the compensation


def test_the_closed_loop_sees_the_excitation_as_a_disturbance_it_rejects_within_the_limit():
    """The loop closed: the controller's torque opposes the injected one (their sum is the motor torque, within
    the limit); the trace's control is that sum."""
    excitation = {"amplitude": [0.3], "frequency": [2.0]}
    tr = run(load_scenario(FIG3, {**IDEAL, "excitation": excitation, "controller.torque_limit": 0.35},
                           duration=1.0)).trace  # fmt: skip
    x = 0.3 * np.sin(2 * math.pi * 2.0 * np.arange(len(tr.time)) * T)
    np.testing.assert_allclose(tr.control, tr.control_feedback + tr.control_compensation + x, rtol=0, atol=1e-12)
    assert np.max(np.abs(tr.control)) <= 0.35
    assert np.corrcoef(tr.control_feedback[2000:], x[2000:])[0, 1] < -0.99  # rejected
    w = 2 * math.pi * 2.0
    rate = np.linalg.lstsq(np.column_stack([np.sin(w * tr.time), np.cos(w * tr.time)])[5000:], tr.rate[5000:],
                           rcond=None)[0]  # fmt: skip
    assert abs(complex(*rate)) == pytest.approx(abs(0.3 / (1j * w + paper_c(1j * w))), rel=0.02)


@pytest.mark.parametrize("scenario", ["paper_fig5", "two_axis_terrain_feedback"])
def test_both_backends_run_an_excitation_bit_for_bit(scenario):
    pytest.importorskip("numba")
    if scenario == "paper_fig5":
        extra = {"excitation": {"amplitude": [0.5, 0.2], "frequency": [3.0, 17.0], "ramp": 0.1},
                 "controller.torque_limit": 0.3}  # fmt: skip
    else:
        extra = {"azimuth.excitation": {"amplitude": [3000.0], "frequency": [5.0], "phase": [0.3]},
                 "elevation.excitation": {"amplitude": [500.0], "frequency": [11.0], "ramp": 0.2}}  # fmt: skip
    runs = [run(load_scenario(SCENARIOS / f"{scenario}.toml", {**extra, "sim.backend": b}, duration=0.5))
            for b in ("python", "compiled")]  # fmt: skip
    assert runs[1].metrics["backend"] == "compiled"
    for (name, x), (_, y) in zip(runs[0].trace.columns(), runs[1].trace.columns(), strict=True):
        assert x.tobytes() == y.tobytes(), name
    assert {**runs[0].metrics, "backend": ""} == {**runs[1].metrics, "backend": ""}


@pytest.mark.parametrize(
    ("table", "words"),
    [
        ({"amplitude": [1.0, 2.0], "frequency": [1.0]}, "excitation.frequency: length differs from amplitude"),
        ({"amplitude": [1.0], "frequency": [5000.0]}, "excitation.frequency: at or above the Nyquist frequency"),
        ({"amplitude": [1.0], "frequency": [-1.0]}, "excitation.frequency: out of range"),
        ({"amplitude": [2e6], "frequency": [1.0]}, "excitation.amplitude: too high"),
        ({"amplitude": [1.0], "frequency": [1.0], "ramp": -1.0}, "excitation.ramp: out of range"),
        ({"amplitude": [1.0], "frequncy": [1.0]}, "did you mean 'frequency'?"),
    ],
)
def test_an_excitation_table_is_validated(table, words):
    with pytest.raises(ScenarioError, match=words.replace("?", r"\?")):
        load_scenario(FIG5, {"excitation": table})


def test_a_passive_axis_has_no_motor_to_excite():
    from turret_stab.excitation import ExcitationSpec

    passive = load_scenario(SCENARIOS / "two_axis_prescribed.toml", {"elevation": None})
    assert passive.axis("elevation").passive
    with pytest.raises(ScenarioError, match=r"elevation.excitation: a passive axis .* has no motor to excite"):
        passive.replace_axis("elevation", excitation=ExcitationSpec(amplitude=(1.0,), frequency=(1.0,)))


# --- the measured plant against closed forms ---------------------------------------------------------------


def test_the_phasor_fit_removes_a_mean_and_a_drift_and_needs_no_whole_periods():
    w = 2 * math.pi * 3.7
    t = np.arange(12345) * 1e-4  # 4.57 periods
    y = 0.3 - 2.0 * t + 1.5 * np.cos(w * t + 0.4)
    p, residual = phasor(t, y, w)
    assert p == pytest.approx(1.5 * np.exp(0.4j), abs=1e-10) and residual < 1e-10


def test_a_rigid_axis_measures_one_over_j_j_w_from_the_held_motor_torque():
    """Ideal bearing, hull at rest: -90 degrees within 0.1 degree, at 200 Hz too, where the torque held over
    T = 1e-4 s lags its samples by 3.6 degrees (the input is the held torque), and |G| = 1 / (J w) but for the
    sampling's (w T)^2 / 12 (0.13% at 200 Hz: the held torque's images alias onto w)."""
    f = np.array([2.0, 20.0, 200.0])
    g = measured_plant(load_scenario(FIG5, {**IDEAL, "hull": STILL}), None, f)
    w = 2 * math.pi * f
    assert np.all(np.abs(np.abs(g) * 1.0 * w - 1.0) <= (w * T) ** 2 / 12 + 1e-5)
    np.testing.assert_allclose(degrees(g), -90.0, atol=0.1)


def test_the_default_torque_is_a_hundred_times_the_breakaway_friction_on_a_rigid_axis_and_within_the_limit():
    s = load_scenario(FIG5)  # Eq. (22): 0.05 + 0.01 N m at the start of sliding
    np.testing.assert_allclose(default_amplitudes(linear_model(s, "azimuth"), np.array([1.0, 50.0])), 6.0, rtol=1e-3)
    limited = load_scenario(FIG5, {"controller.torque_limit": 2.0})
    np.testing.assert_allclose(default_amplitudes(linear_model(limited, "azimuth"), np.array([1.0])), 1.8)


def test_a_compliant_drive_measures_the_two_inertia_transfer_and_its_resonance_through_the_bearing_friction():
    """The paper's friction on the bearing, the hull at rest (the clean plant), the default torques: at 8
    frequencies from 1 to 80 Hz (the resonance sqrt(k (1/Jm + 1/Jl)) = 7.12 Hz among them) the measured plant
    is (c s + k) / (s (Jm Jl s^2 + c (Jm + Jl) s + k (Jm + Jl))) within 3% and 2 degrees; at the resonance it
    peaks (1.4 and 3 times its value at 0.8 and 1.25 times the frequency; the closed form: 1.55 and 3.7) with
    the phase of the closed form near -180. (A moving hull is a second input: the geared rotor is dragged by
    the base, so the hull's acceleration rings the shaft mode; frictionless, it moves the fit at the
    resonance by 1.7 degrees and 2%.)"""
    resonance = math.sqrt(K * (1 / JM + 1 / 1.0)) / (2 * math.pi)
    f = np.array([1.0, 2.2, resonance / 1.25, resonance, resonance * 1.25, 15.0, 35.0, 80.0])
    s = load_scenario(FIG5, {"drive": {"motor_inertia": JM, "stiffness": K, "damping": C}, "hull": STILL})
    g = measured_plant(s, "azimuth", f)
    expected = two_inertia(2j * math.pi * f)
    np.testing.assert_allclose(np.abs(g / expected), 1.0, atol=0.03)
    np.testing.assert_allclose(degrees(g / expected), 0.0, atol=2.0)
    assert abs(g[3]) > 1.4 * abs(g[2]) and abs(g[3]) > 3 * abs(g[4])
    assert degrees(g[3:4])[0] % 360 == pytest.approx(degrees(expected[3:4])[0] % 360, abs=2.0)
    assert abs(degrees(expected[3:4])[0]) > 165.0  # -180 + atan(c w / k): the shaft damping's zero


def test_a_ten_sample_gyro_delay_lags_the_plant_by_w_n_t_and_the_low_pass_is_its_sampled_lag():
    f = np.array([5.0, 50.0, 150.0])
    w = 2 * math.pi * f
    g = measured_plant(load_scenario(FIG5, {**IDEAL, "hull": STILL, "sensors.delay_samples": 10}), None, f)
    np.testing.assert_allclose((degrees(g) + 90.0 + np.degrees(w * 10 * T) + 180) % 360 - 180, 0.0, atol=0.1)
    np.testing.assert_allclose(np.abs(g), 1.0 / w, rtol=1e-3)
    low_pass = measured_plant(load_scenario(FIG5, {**IDEAL, "hull": STILL, "sensors.gyro_bandwidth": 100.0}), None, f)
    alpha = 1 - math.exp(-2 * math.pi * 100.0 * T)  # the README's y[k] = y[k-1] + alpha (x[k] - y[k-1])
    lag = alpha / (1 - (1 - alpha) * np.exp(-1j * w * T))
    np.testing.assert_allclose(low_pass * 1j * w, lag, rtol=2e-3, atol=0)


def test_the_sensed_rate_is_what_the_loops_controller_reads():
    """A pure gain C = 2 (per unit inertia, J = 1) on the Python backend: its torque is -2 v_m, v_m the rate the
    loop read through its low-pass and delay; :func:`sensed` rebuilds it from the trace's raw gyro reading."""
    s = load_scenario(SCENARIOS / "paper_fig5.toml", {"controller.num": [2.0], "controller.den": [1.0],
                      "controller.feedback": "measured", "compensation.observer": "", "sensors.gyro_bandwidth": 80.0,
                      "sensors.delay_samples": 7, "sim.backend": "python"}, duration=0.3)  # fmt: skip
    tr = run(s).trace
    np.testing.assert_allclose(-tr.control_feedback / 2.0, sensed(tr.rate_measured, s.sensors, T), rtol=0,
                               atol=1e-15)  # fmt: skip


# --- the isolation and the prediction ----------------------------------------------------------------------


def test_the_rigid_loops_isolation_with_a_viscous_bearing_is_b_over_j_s_plus_b_plus_j_c():
    """The paper's C(s), a bearing of viscous friction only (Eq. 22's c_0 = 0.01 N m s/rad), noise-free: the
    measured isolation is b / (J s + b + J C(s)) within 3% (and 2 degrees) from 1 Hz to the crossover region."""
    f = np.array([1.0, 10.0, 40.0, 80.0])
    s = load_scenario(FIG3, {"friction": {"kind": "paper", "coulomb": 0.0, "viscous": 0.01, "stribeck": 0.0}})
    g = measured_isolation(s, None, f)
    sj = 2j * math.pi * f
    expected = 0.01 / (1.0 * sj + 0.01 + 1.0 * paper_c(sj))
    np.testing.assert_allclose(np.abs(g / expected), 1.0, atol=0.03)
    np.testing.assert_allclose(degrees(g / expected), 0.0, atol=2.0)


def test_the_prediction_is_the_pre_checks_closed_loop_driven_by_the_base():
    """python-control's blocks against the pre-check's one-sample closed-loop matrix M (observer 2's v_hat fed
    back, a drive, a gyro low-pass and delay, a viscous bearing): the base's rate v_d, held over the step, enters
    the twist (the geared rotor turns with the base), the rotor as -c v_d / Jm and the load as (c + b) v_d / Jl,
    so v / v_d = c (zI - M)^-1 [B_b; 0]; equal to 1e-6."""
    from turret_stab.stability import closed_loop_matrix, zoh

    s = load_scenario(FIG5, {"friction.viscous": 0.7, "drive": {"motor_inertia": 0.1, "stiffness": 3e4,
                      "damping": 5.0}, "sensors.gyro_bandwidth": 900.0, "sensors.delay_samples": 2,
                      "controller.feedback": "observer:obs2"})  # fmt: skip
    linear = linear_model(s, "azimuth")
    f = np.array([0.7, 9.0, 55.0, 260.0])
    matrix, _, _ = closed_loop_matrix(s.axes[0], T, linear.inertia, linear.load_inertia, 0.7)
    p = linear.a.shape[0]
    _, b_base = zoh(linear.a, np.array([[1.0], [-5.0 / 0.1], [(5.0 + 0.7) / linear.load_inertia]]), T)
    column = np.zeros(matrix.shape[0])
    column[:p] = b_base[:, 0]
    out = np.zeros(matrix.shape[0])
    out[:p] = linear.c[0]
    z = np.exp(2j * math.pi * f * T)
    expected = np.array([out @ np.linalg.solve(x * np.eye(len(out)) - matrix, column) for x in z])
    np.testing.assert_allclose(predicted_isolation(s, None, f), expected, rtol=1e-6)


def test_measured_and_predicted_agree_within_5_percent_and_5_degrees_where_friction_is_linear():
    """A PI loop on the drive (with its torque lag), gyro low-pass and delay, the paper's gyro noise, a viscous-only
    bearing, the base at 2 rad/s (the isolated rate stands out of the noise): both responses. (The measured plant
    lags the prediction by 2 degrees at 70 Hz: MuJoCo's explicit coupling of the shaft, half of it at half the
    timestep.)"""
    s = load_scenario(SCENARIOS / "paper_fig5.toml", {
        "friction": {"kind": "paper", "coulomb": 0.0, "viscous": 0.3, "stribeck": 0.0},
        "drive": {"motor_inertia": JM, "stiffness": K, "damping": C, "torque_bandwidth": 300.0},
        "sensors.gyro_bandwidth": 200.0, "sensors.delay_samples": 3, "controller.feedback": "measured",
        "controller.num": [2 * math.pi, math.pi**2], "controller.den": [1.0, 0.0],
        "compensation.observer": ""})  # fmt: skip
    r = measure(s, None, [1.5, 6.0, 20.0, 70.0], base_amplitude=2.0)
    for measured, predicted in ((r.plant, r.plant_predicted), (r.isolation, r.isolation_predicted)):
        np.testing.assert_allclose(np.abs(measured / predicted), 1.0, atol=0.05)
        np.testing.assert_allclose(degrees(measured / predicted), 0.0, atol=5.0)
    assert r.linear.resonance_hz == pytest.approx(math.sqrt(K * 5.0) / (2 * math.pi))


# --- the command ----------------------------------------------------------------------------------------


def test_the_command_writes_the_table_the_figures_and_the_summary(tmp_path, capsys):
    out = tmp_path / "r"
    args = ["response", str(FIG3), "--out", str(out), "--frequencies", "4,30", "--set", "friction.coulomb=0.0",
            "--set", "friction.stribeck=0.0"]  # fmt: skip
    assert main(args) == 0
    printed = capsys.readouterr()
    assert "wrote response.csv, response.json, plant.png, isolation.png" in printed.out
    assert "response: isolation 2: 30 Hz done [4/4]" in printed.err
    with open(out / "response.csv", newline="") as f:
        table = list(csv.DictReader(f))
    assert tuple(table[0]) == CSV_COLUMNS and [float(r["frequency_hz"]) for r in table] == [4.0, 30.0]
    w = 2 * math.pi * 30.0
    assert float(table[1]["plant_magnitude"]) == pytest.approx(1 / w, rel=2e-3)
    assert float(table[1]["plant_phase_deg"]) == pytest.approx(-90.0, abs=0.2)
    summary = json.loads((out / "response.json").read_text())
    assert summary["axis"] == "azimuth" and summary["points"][1]["plant_magnitude"] == pytest.approx(1 / w, rel=2e-3)
    assert summary["agreement"]["isolation"]["max_magnitude_error"] < 0.05
    for name in ("plant.png", "isolation.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    ("options", "words"),
    [
        (["--axis", "elevation"], "--axis: unknown axis (got 'elevation', expected one of azimuth)"),
        (["--frequencies", "10,6000"], "frequencies: out of range (got 6000 Hz"),
        (["--frequencies", "1,a"], "--frequencies: not a comma-separated list of numbers"),
        (["--frequencies", "1", "--from", "2"], "give either the list or --from/--to/--points"),
        (["--from", "50", "--to", "5"], "expected 0 < from <= to"),
        (["--set", "excitation.amplitude=[1.0]"], "excitation.frequency: missing required field"),
    ],
)
def test_the_command_refuses_bad_input_in_one_line_and_writes_nothing(tmp_path, capsys, options, words):
    out = tmp_path / "r"
    assert main(["response", str(FIG3), "--out", str(out), *options]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("turret-stab: error: ") and words in err, err
    assert not out.exists()


def test_the_plant_alone_needs_no_stable_loop(tmp_path, capsys):
    """40 samples of gyro delay make the paper's loop unstable (tests/test_drive.py): the command refuses the
    isolation, and measures the plant, whose runs open the loop."""
    args = ["response", str(FIG5), "--frequencies", "10", "--set", "sensors.delay_samples=40"]
    assert main([*args, "--out", str(tmp_path / "both")]) == 2
    assert "is UNSTABLE" in capsys.readouterr().err and not (tmp_path / "both").exists()
    assert main([*args, "--out", str(tmp_path / "plant"), "--only", "plant", "--no-figures"]) == 0
    with open(tmp_path / "plant" / "response.csv", newline="") as f:
        row = next(csv.DictReader(f))
    # the delay's 14.4 degrees; Eq. (22)'s friction at the default torque leads by 4 F / (pi A) = 0.73 degrees
    assert float(row["plant_phase_deg"]) == pytest.approx(-90.0 - 360 * 10.0 * 40 * T + 0.73, abs=0.2)
    assert row["isolation_magnitude"] == "" and not (tmp_path / "plant" / "isolation.png").exists()


def test_without_python_control_the_measurement_is_written_and_says_why_there_is_no_prediction(
    tmp_path, capsys, monkeypatch
):
    monkeypatch.setitem(sys.modules, "control", None)  # import control: ImportError
    assert main(["response", str(FIG3), "--out", str(tmp_path / "r"), "--frequencies", "20", "--only", "plant"]) == 0
    assert 'no linear prediction: the linear prediction needs python-control (pip install "turret-stab[control]")' in (
        capsys.readouterr().out
    )
    with open(tmp_path / "r" / "response.csv", newline="") as f:
        row = next(csv.DictReader(f))
    assert row["plant_predicted_magnitude"] == "" and float(row["plant_magnitude"]) > 0
    assert json.loads((tmp_path / "r" / "response.json").read_text())["prediction"].startswith("the linear prediction")


@pytest.mark.processes
def test_two_workers_measure_what_this_process_measures():
    s = load_scenario(FIG5, {"drive": {"motor_inertia": JM, "stiffness": K, "damping": C}})
    here = measure(s, None, [3.0, 12.0], kinds=("plant",), predict=False)
    there = measure(s, None, [3.0, 12.0], kinds=("plant",), predict=False, jobs=2)
    assert np.array_equal(here.plant, there.plant) and here.backend == there.backend
