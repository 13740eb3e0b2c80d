"""Measurement noise on the three rate channels (paper Eq. 24: ``v_m = v + n``).

MuJoCo computes noise-free sensor values; it does not apply the MJCF ``noise`` attribute. Here
each channel gets zero-mean white Gaussian noise of a given standard deviation, one sample per
control period, all drawn from the run's single ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import param

CHANNELS = ("turret_gyro", "hull_gyro", "relative_rate")
"""Rate channels: absolute turret rate v, hull rate v_d, relative rate v_r (source of s(v_r))."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorSpec:
    """Noise standard deviations in rad/s; ``None`` takes the MJCF sensor's ``noise`` attribute."""

    turret_gyro_noise: float | None = param(None, unit="rad/s", doc="std of n on v (Eq. 24)", ge=0.0)
    hull_gyro_noise: float | None = param(None, unit="rad/s", doc="std of the noise on v_d", ge=0.0)
    relative_rate_noise: float | None = param(
        None, unit="rad/s", doc="std of the noise on v_r, the source of s(v_r)", ge=0.0
    )

    def resolved(self, mjcf_noise: dict[str, float]) -> dict[str, float]:
        """Standard deviation per channel in rad/s, falling back to the MJCF values."""
        out = {}
        for channel in CHANNELS:
            value = getattr(self, f"{channel}_noise")
            out[channel] = mjcf_noise[channel] if value is None else value
        return out


def noise_samples(std: dict[str, float], n_samples: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Noise sequences in rad/s, one value per control sample and channel.

    Channels are drawn in the fixed order of :data:`CHANNELS`, so a seed fixes every sequence;
    a channel of zero std draws nothing and is all zeros.
    """
    out = {}
    for channel in CHANNELS:
        if std[channel] > 0.0:
            out[channel] = rng.normal(0.0, std[channel], n_samples)
        else:
            out[channel] = np.zeros(n_samples)
    return out
