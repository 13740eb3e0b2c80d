"""The rate-loop design of the shipped two-axis scenarios on their compliant drives (run from the repository).

Each axis's C(s), per unit inertia (the loop applies J C(s), J = load + rotor), is a PI with its integral
corner at a sixth of the crossover, a second-order low-pass (zeta 0.7) and a notch at the drive's resonance
(zeros at zeta 0.1, poles at zeta 0.7):

    C(s) = w_c (s + w_c / 6) / s * w_f^2 / (s^2 + 1.4 w_f s + w_f^2)
           * (s^2 + 0.2 w_n s + w_n^2) / (s^2 + 1.4 w_n s + w_n^2)

with the crossover f_c = 6 Hz, the low-pass f_f = 60 Hz and w_n the two-inertia resonance sqrt(k (1/Jm + 1/Jl)).
The loop that is judged is the sampled one the pre-check sees (:mod:`turret_stab.stability`): the ZOH
two-inertia drive with its 100 Hz torque lag, the gyro's 400 Hz low-pass and 2-sample delay, and C(s) by
Tustin at T = 1e-4 s. This prints, per axis, C(s)'s coefficients (the scenario's [axis.controller] num and
den) and the loop's crossover, phase margin, gain margin and peak sensitivity.

    python scenarios/data/design_two_axis_controllers.py
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from turret_stab import load_scenario
from turret_stab.controller import tustin
from turret_stab.scenario import load_model
from turret_stab.sensors import gyro_filter_gain
from turret_stab.stability import axis_plant

CROSSOVER_HZ, INTEGRAL_RATIO, LOW_PASS_HZ = 6.0, 6.0, 60.0


def controller(resonance: float) -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of C(s) in descending powers of s; ``resonance`` in rad/s."""
    wc, wf, wn = 2 * math.pi * CROSSOVER_HZ, 2 * math.pi * LOW_PASS_HZ, resonance
    num = np.polymul(np.polymul([wc, wc * wc / INTEGRAL_RATIO], [wf * wf]), [1.0, 0.2 * wn, wn * wn])
    den = np.polymul(np.polymul([1.0, 0.0], [1.0, 1.4 * wf, wf * wf]), [1.0, 1.4 * wn, wn * wn])
    return num, den


def loop_response(axis, period: float, load_inertia: float, inertia: float, num, den, f: np.ndarray) -> np.ndarray:
    """The sampled open loop J C(z) P(z) F(z) z^-n at frequencies ``f`` (Hz)."""
    plant = axis_plant(axis, period, load_inertia, inertia)
    b, a = tustin(tuple(num), tuple(den), period)
    z = np.exp(1j * 2 * math.pi * f * period)
    n = plant.a.shape[0]
    p = np.array([(plant.c @ np.linalg.solve(zi * np.eye(n) - plant.a, plant.b))[0, 0] for zi in z])
    alpha = gyro_filter_gain(axis.sensors.gyro_bandwidth, period)
    gyro = alpha / (1 - (1 - alpha) / z) if axis.sensors.gyro_bandwidth > 0 else 1.0
    c = np.polyval(b[::-1], 1 / z) / np.polyval(a[::-1], 1 / z)
    return inertia * c * p * gyro * z ** (-axis.sensors.delay_samples)


def margins(loop: np.ndarray, f: np.ndarray) -> dict[str, float]:
    """Crossover (Hz), phase margin (deg), gain margin (dB, the smallest) and peak sensitivity (dB)."""
    mag, phase = np.abs(loop), np.unwrap(np.angle(loop))
    cross = np.flatnonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0]
    turns = np.floor((phase + math.pi) / (2 * math.pi))
    at = np.flatnonzero(np.diff(turns) != 0)
    return {"crossover_hz": float(f[cross]), "phase_margin_deg": math.degrees(phase[cross]) + 180.0,
            "gain_margin_db": float(min(-20 * np.log10(mag[at]))) if len(at) else math.inf,
            "peak_sensitivity_db": float(20 * np.log10(np.max(1 / np.abs(1 + loop))))}  # fmt: skip


def main() -> None:
    scenario = load_scenario(Path(__file__).resolve().parent.parent / "two_axis_terrain.toml")
    model = load_model(scenario)
    f = np.geomspace(0.1, 2000.0, 40_000)
    for axis in scenario.axes:
        am = model.axis(axis.name)
        resonance = axis.drive.resonance(am.load_inertia)
        num, den = controller(resonance)
        plant = SimpleNamespace(drive=axis.drive, sensors=axis.sensors)
        m = margins(loop_response(plant, scenario.sim.period, am.load_inertia, am.inertia, num, den, f), f)
        print(f"[{axis.name}] J = {am.inertia:.0f} kg m^2, resonance {resonance / (2 * math.pi):.2f} Hz")
        print(f"  num = [{', '.join(f'{x:.10g}' for x in num)}]")
        print(f"  den = [{', '.join(f'{x:.10g}' for x in den)}]")
        print("  " + ", ".join(f"{k} {v:.3g}" for k, v in m.items()))


if __name__ == "__main__":
    main()
