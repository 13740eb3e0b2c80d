"""Frequency responses (issue 24): the motor-torque excitation on both backends, and the stepped-sine plant and
isolation against closed forms that share no code with them: the rigid plant 1/(J j w), the two-inertia drive's
load-side transfer and its resonance, the gyro delay's phase -w n T, the rigid loop's isolation b / (J s + b +
J C(s)) with a viscous bearing; the python-control prediction against the pre-check's own closed-loop matrix;
and the command's files and refusals. The drive's motor-side antiresonance sqrt(k / Jl) is a zero of the rotor's
rate, which the loop does not measure (its gyro is on the load): tests/test_drive.py checks it in the linear model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import SCENARIOS

from turret_stab import load_scenario, run
from turret_stab.errors import ScenarioError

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
