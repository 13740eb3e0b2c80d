"""Road profiles of ISO 8608 classes: random elevation along the track, from its displacement PSD.

ISO 8608 gives the one-sided displacement PSD of a road as ``Gd(n) = Gd(n0) (n / n0)^-w`` with the
spatial frequency n in cycles/m, n0 = 0.1 cycles/m and waviness w = 2. The class means of Gd(n0)
are 16e-6 * 4^i m^3 for classes A (i = 0) to H (i = 7): A 16, B 64, C 256, D 1024, E 4096, F 16384,
G 65536, H 262144 (1e-6 m^3). Beware: a widely copied generator labels the class upper bounds as
means, which doubles the PSD (+41% in elevation).

A road is an endless stationary Gaussian profile with that PSD over the band (ISO's 0.011-2.83
cycles/m by default): unit white noise on a grid of ``spacing`` m, filtered by the symmetric FIR filter
of :data:`TAPS` taps whose response at its spectral lines ``n_i = i / (TAPS spacing)`` carries the
PSD's integral over each line's cell of the band, 0 outside, its ends tapered (:func:`filter_taps`). The noise comes in
blocks of :data:`TAPS` samples, each from its own seed ``(seed, 8608, track, block)``, and the profile is
computed in chunks of :data:`TAPS` samples by FFTs of one fixed size: a road costs what is driven on
(about a millisecond per 800 m), and its first metres are the same numbers however far a run goes.
"""

from __future__ import annotations

import functools

import numpy as np

N0 = 0.1
"""Reference spatial frequency of ISO 8608, cycles/m."""
CLASSES = "ABCDEFGH"


def class_psd(road_class: str) -> float:
    """Gd(n0) in m^3: the ISO 8608 class mean (16e-6 * 4^i)."""
    return 16e-6 * 4.0 ** CLASSES.index(road_class)


def psd(n: np.ndarray, road_class: str, waviness: float = 2.0) -> np.ndarray:
    """ISO 8608 displacement PSD Gd(n) in m^3 at spatial frequencies ``n`` (cycles/m)."""
    return class_psd(road_class) * (np.asarray(n) / N0) ** (-waviness)


TAPS = 1 << 14
"""Taps of the road's shaping filter, noise samples per block and profile samples per chunk (819.2 m at
0.05 m): its spectral lines are 0.0012 cycles/m apart, a ninth of ISO's lowest band edge."""
TAPER = 0.25
"""The fraction of the taps under the cosine taper (Tukey window) at their two ends: a filter cut off sharply
leaks the band's low edge as ~1/n^2 power, over ISO's n^-w at high n for w > 2 (1.56x at 2-2.83 cycles/m for
w = 3, 9x for w = 3.5, without it); with it the leak is below 2e-9 of the PSD 40 lines past the band's edges
and the band's PSD within 2.5%."""
MIN_BAND = 0.008
"""cycles/m: the lowest band edge the filter carries within 2.5% over the band's lowest octave (wavelengths up
to 125 m; its lines are 0.0012 cycles/m apart, and the taper rounds the edge over a few)."""


@functools.cache
def filter_taps(road_class: str, spacing: float, band: tuple[float, float], waviness: float) -> np.ndarray:
    """The shaping filter's :data:`TAPS` taps (m per unit of noise), zero-phase and centred: tap ``k`` weighs the
    noise ``k - TAPS / 2`` samples behind. Designed with the response ``sqrt(G_i / (2 spacing))`` at line ``n_i``,
    ``G_i`` the mean of ``Gd`` over the line's cell within ``band`` (0 outside: the taps' sum of squares would be
    the band's variance exactly), then tapered (:data:`TAPER`): unit white noise through it has the one-sided
    PSD ``Gd`` over the band within 2.5% (its lowest and highest octave; 0.5% between), nothing outside it, and
    the band's variance within 0.3% (ISO's band; 1.5% from :data:`MIN_BAND`). The band must lie in
    [:data:`MIN_BAND`, ``1 / (2 spacing)``)."""
    taps = cell_response_taps(road_class, spacing, band, waviness) * tukey(TAPS, TAPER)
    taps.flags.writeable = False
    return taps


def cell_response_taps(road_class: str, spacing: float, band: tuple[float, float], waviness: float) -> np.ndarray:
    """:func:`filter_taps` before the taper: the centred taps whose DFT at line ``n_i`` is ``sqrt(G_i / (2
    spacing))`` (:func:`filter_taps`)."""
    lines = np.arange(TAPS // 2 + 1) / (TAPS * spacing)  # cycles/m
    if band[1] >= lines[-1]:
        raise ValueError(f"band up to {band[1]} cycles/m needs a grid finer than {spacing} m")
    step = lines[1]
    # each line carries Gd's exact integral over its cell [n_i - dn/2, n_i + dn/2] within the band
    edges = np.clip(np.append(lines - 0.5 * step, lines[-1] + 0.5 * step), band[0], band[1])
    power = np.diff(_psd_integral(edges, road_class, waviness))
    response = np.sqrt(np.maximum(power, 0.0) / (2.0 * spacing * step))
    return np.roll(np.fft.irfft(response, TAPS), TAPS // 2)  # centred: tap TAPS/2 is the noise at the point itself


@functools.cache
def _filter_spectrum(road_class: str, spacing: float, band: tuple[float, float], waviness: float) -> np.ndarray:
    spectrum = np.fft.rfft(filter_taps(road_class, spacing, band, waviness), 2 * TAPS)
    spectrum.flags.writeable = False
    return spectrum


def tukey(n: int, fraction: float) -> np.ndarray:
    """The Tukey window of ``n`` points: 1 in the middle, a half cosine over ``fraction / 2`` of them at each end
    (``scipy.signal.windows.tukey``, without importing scipy.signal)."""
    x = np.arange(n) / (n - 1)
    edge = fraction / 2.0
    window = np.ones(n)
    low, high = x < edge, x > 1.0 - edge
    window[low] = 0.5 * (1.0 - np.cos(np.pi * x[low] / edge))
    window[high] = 0.5 * (1.0 - np.cos(np.pi * (1.0 - x[high]) / edge))
    return window


def noise_block(seed: int, track: int, block: int) -> np.ndarray:
    """Unit white noise samples ``block * TAPS`` to ``(block + 1) * TAPS`` of a road's ``track`` (0 left, 1 right)."""
    generator = np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 8608, track, block])))
    return generator.standard_normal(TAPS)


def profile_chunk(
    road_class: str, spacing: float, band: tuple[float, float], waviness: float, seed: int, track: int, chunk: int
) -> np.ndarray:
    """Road elevation in m at grid points ``chunk * TAPS`` to ``(chunk + 1) * TAPS`` (``spacing`` m apart) of the
    road ``(seed, track)``: an overlap-save convolution of noise blocks ``chunk`` and ``chunk + 1`` with the
    taps, one FFT size for every chunk (so a chunk's numbers never depend on how many are computed)."""
    # point m sees noise index m + TAPS/2 - (k - TAPS/2) through tap k: the noise m + 1 ... m + TAPS - 1 + 1
    noise = np.concatenate([noise_block(seed, track, chunk), noise_block(seed, track, chunk + 1)])
    segment = np.zeros(2 * TAPS)
    segment[: 2 * TAPS - 1] = noise[1:]
    circular = np.fft.irfft(np.fft.rfft(segment) * _filter_spectrum(road_class, spacing, band, waviness), 2 * TAPS)
    return circular[TAPS - 1 : 2 * TAPS - 1]


def profile(
    road_class: str,
    samples: int,
    spacing: float,
    band: tuple[float, float],
    waviness: float,
    seed: int,
    track: int = 0,
) -> np.ndarray:
    """Road elevation in m on the grid ``s = spacing * arange(samples)`` of the road ``(seed, track)``: the
    first ``samples`` points of the endless road (module docstring), chunk by chunk."""
    chunks = [profile_chunk(road_class, spacing, band, waviness, seed, track, c) for c in range(-(-samples // TAPS))]
    return np.concatenate(chunks)[:samples] if chunks else np.zeros(0)


def _psd_integral(n: np.ndarray, road_class: str, waviness: float) -> np.ndarray:
    """m^2: an antiderivative of ``Gd`` at ``n`` > 0 cycles/m (closed form)."""
    g0 = class_psd(road_class)
    if waviness == 1.0:
        return g0 * N0 * np.log(n)
    return g0 * N0**waviness * n ** (1 - waviness) / (1 - waviness)


def band_rms(road_class: str, band: tuple[float, float], waviness: float = 2.0) -> float:
    """m: the profile's theoretical rms, sqrt of the PSD's integral over ``band`` (closed form)."""
    lo, hi = _psd_integral(np.array(band, dtype=float), road_class, waviness)
    return float(np.sqrt(hi - lo))
