"""Measurement noise on the three rate channels (paper Eq. 24: ``v_m = v + n``).

MuJoCo computes noise-free sensor values; it does not apply the MJCF ``noise`` attribute. Here
each channel gets zero-mean white Gaussian noise of a given standard deviation, one sample per
control period, drawn from children of the run's single ``numpy.random.Generator``.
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


class NoiseSource:
    """Zero-mean Gaussian noise per channel, drawn block by block.

    Each channel draws from its own child of the run's ``numpy.random.Generator`` (``spawn``), so
    a seed fixes every sequence and the sequences do not depend on the block size. A channel of
    zero std draws nothing and stays all zeros.
    """

    def __init__(self, std: dict[str, float], rng: np.random.Generator) -> None:
        self.std = {channel: std[channel] for channel in CHANNELS}
        self._generators = dict(zip(CHANNELS, rng.spawn(len(CHANNELS)), strict=True))

    def fill(self, blocks: dict[str, np.ndarray]) -> None:
        """Overwrite each channel's array in ``blocks`` with its next noise samples, rad/s."""
        for channel in CHANNELS:
            out = blocks[channel]
            if self.std[channel] > 0.0:
                self._generators[channel].standard_normal(out=out)
                out *= self.std[channel]
            else:
                out[:] = 0.0
