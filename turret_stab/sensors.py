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
MAX_DELAY_SAMPLES = 10_000


def gyro_filter_gain(bandwidth: float, period: float) -> float:
    """alpha of the axis gyro's low-pass ``y[k] = y[k-1] + alpha (x[k] - y[k-1])`` at the control period (s):
    ``1 - exp(-2 pi f T)``, the first-order lag ``1 / (1 + s / (2 pi f))`` sampled with its pole mapped
    exactly (``z = exp(-2 pi f T)``), unity gain at DC; 1 (no filter) for ``bandwidth = 0``."""
    import math

    return 1.0 - math.exp(-2.0 * math.pi * bandwidth * period) if bandwidth > 0.0 else 1.0


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorSpec:
    """The rate sensors of an axis: noise standard deviations in rad/s (absent: the MJCF sensor's
    ``noise`` attribute), and the axis gyro's dynamics: a first-order low-pass of ``gyro_bandwidth`` Hz
    (:func:`gyro_filter_gain`) and then ``delay_samples`` whole control samples of transport delay. The
    controller and the observers see the gyro through both; the base gyro and the joint's rate
    sensor are unfiltered, and the trace's ``rate_measured`` is the gyro's raw reading v + n."""

    turret_gyro_noise: float | None = param(
        None,
        unit="rad/s",
        doc="std of n on the axis gyro v (Eq. 24); none: the MJCF sensor's noise attribute (0)",
        ge=0.0,
    )
    hull_gyro_noise: float | None = param(
        None,
        unit="rad/s",
        doc="std of the noise on the base gyro v_d; none: the MJCF sensor's noise attribute (0)",
        ge=0.0,
    )
    relative_rate_noise: float | None = param(
        None, unit="rad/s", doc="std of the noise on v_r, the source of s(v_r); none: the MJCF sensor's (0)", ge=0.0
    )
    gyro_bandwidth: float = param(
        0.0, unit="Hz", doc="the axis gyro's first-order low-pass (0: none), see gyro_filter_gain", ge=0.0
    )
    delay_samples: int = param(0, doc="whole control samples of transport delay on the axis gyro", ge=0)

    def check(self, where: str, problems) -> None:
        if not self.delay_samples <= MAX_DELAY_SAMPLES:
            problems.add(f"{where}.delay_samples",
                         f"out of range (got {self.delay_samples}, expected at most {MAX_DELAY_SAMPLES})")  # fmt: skip

    @property
    def dynamic(self) -> bool:
        """Whether the axis gyro has a filter or a delay."""
        return self.gyro_bandwidth > 0.0 or self.delay_samples > 0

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
