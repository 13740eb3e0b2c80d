"""The units people read: one convention for every printed table, figure and chart.

Files stay SI (``metrics.json``, ``results.json``, ``results.csv``, ``runs.csv``: rad/s, rad, N m), except
the two-axis ``los.*`` keys, which are in the mrad and mrad/s their names say. Shown to a person:

* rates in mrad/s (the paper's one-axis rates, 1e-5 to 1e-2 rad/s, read 0.01 to 10 mrad/s),
* angles in mrad (the field's unit for a line of sight; a one-axis pointing error of 3.7e-5 rad reads
  0.0368 mrad),
* torques, friction levels and their estimates in N m, with the true Coulomb level beside an estimate,
* the hull's bounce in m/s and m/s^2, isolation in dB, the lift-off fraction in %, times in s;

each with 3 significant digits (:func:`shown`).
"""

from __future__ import annotations

import math

RATE = "mrad/s"
ANGLE = "mrad"
TORQUE = "N m"
MRAD = 1e3
"""rad -> mrad and rad/s -> mrad/s."""
DIGITS = 3

_METRICS: dict[str, tuple[str, float, bool]] = {
    # last part of a metric key -> (unit shown, factor from the stored value, strictly positive)
    "rate_rms": (RATE, MRAD, True),
    "rate_peak": (RATE, MRAD, True),
    "hull_tracking_error": (RATE, MRAD, True),
    "yaw_tracking_error": (RATE, MRAD, True),
    "gyro_noise_rms": (RATE, MRAD, True),
    "steering_rate_rms": (RATE, MRAD, True),
    "yaw_gyro_rate_rms": (RATE, MRAD, True),
    "pitch_rate_rms": (RATE, MRAD, True),
    "roll_rate_rms": (RATE, MRAD, True),
    "angle_rms": (ANGLE, MRAD, True),
    "angle_peak": (ANGLE, MRAD, True),
    "gyro_noise_angle_rms": (ANGLE, MRAD, True),
    "control_rms": (TORQUE, 1.0, True),
    "estimate_mean": (TORQUE, 1.0, False),
    "estimate_std": (TORQUE, 1.0, True),
    "estimate_error_rms": (TORQUE, 1.0, True),
    "isolation_db": ("dB", 1.0, False),
    "bounce_velocity_rms": ("m/s", 1.0, True),
    "bounce_acceleration_rms": ("m/s^2", 1.0, True),
    "lift_off_fraction": ("%", 100.0, True),
}


def _entry(metric: str) -> tuple[str, float, bool]:
    last = metric.rsplit(".", 1)[-1]
    if last.endswith("_mrad_s"):  # a drift: signed, already in mrad/s
        return RATE, 1.0, False
    if last.endswith("_mrad"):  # a 1-sigma, jitter, rms or peak: already in mrad
        return ANGLE, 1.0, True
    return _METRICS.get(last, ("", 1.0, False))


def metric_unit(metric: str) -> tuple[str, float]:
    """(unit shown, factor from the stored value) of a metric key (``rate_rms``, ``azimuth.rate_rms``,
    ``los.std_mrad``, ``obs2.estimate_mean``, ...); ("", 1) for a key this table does not know."""
    unit, scale, _ = _entry(metric)
    return unit, scale


def is_positive(metric: str) -> bool:
    """True for a metric that is never negative (an rms, a peak, a std, a fraction): its intervals are
    computed on the log scale (:func:`turret_stab.stats.summarize`); False for a signed one (an estimate's
    mean, a drift, isolation in dB) or one this table does not know."""
    return _entry(metric)[2]


def shown(value: float | None, metric: str, digits: int = DIGITS) -> str:
    """``value`` of ``metric`` in its display unit, ``digits`` significant digits, without the unit;
    "n/a" for None."""
    if value is None:
        return "n/a"
    return significant(value * metric_unit(metric)[1], digits)


def significant(x: float, digits: int = DIGITS) -> str:
    """``x`` to ``digits`` significant digits: ``%g``, but a number from 10^digits to 10^9 in plain digits
    (18186.1 -> ``18200``, not ``1.82e+04``)."""
    text = f"{x:.{digits}g}"
    rounded = float(text)
    return f"{rounded:.0f}" if math.isfinite(rounded) and 10**digits <= abs(rounded) < 1e9 else text
