"""Road profiles of ISO 8608 classes: random elevation along the track, from its displacement PSD.

ISO 8608 gives the one-sided displacement PSD of a road as ``Gd(n) = Gd(n0) (n / n0)^-w`` with the
spatial frequency n in cycles/m, n0 = 0.1 cycles/m and waviness w = 2. The class means of Gd(n0)
are 16e-6 * 4^i m^3 for classes A (i = 0) to H (i = 7): A 16, B 64, C 256, D 1024, E 4096, F 16384,
G 65536, H 262144 (1e-6 m^3). Beware: a widely copied generator labels the class upper bounds as
means, which doubles the PSD (+41% in elevation).

A road is an endless stationary Gaussian profile with that PSD over the band (ISO's 0.011-2.83
cycles/m by default): unit white noise on a grid of ``spacing`` m, filtered by the symmetric FIR filter
of :data:`TAPS` taps whose response at its spectral lines ``n_i = i / (TAPS spacing)`` carries the
PSD's integral over each line's cell of the band, 0 outside (:func:`filter_taps`). The noise comes in
blocks of :data:`TAPS` samples, each from its own seed ``(seed, 8608, track, block)``, and the profile is
computed in chunks of :data:`TAPS` samples by FFTs of one fixed size: a road costs what is driven on
(about half a millisecond per 400 m), and its first metres are the same numbers however far a run goes.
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


TAPS = 1 << 13
"""Taps of the road's shaping filter, noise samples per block and profile samples per chunk (409.6 m at
0.05 m): its spectral lines are 0.0024 cycles/m apart, a fifth of ISO's lowest band edge (the longest
wavelength of the band, 91 m, is a quarter of the filter's span)."""


@functools.cache
def filter_taps(road_class: str, spacing: float, band: tuple[float, float], waviness: float) -> np.ndarray:
    """The shaping filter's :data:`TAPS` taps (m per unit of noise), zero-phase and centred: tap ``k`` weighs the
    noise ``k - TAPS / 2`` samples behind. Its response at line ``n_i`` is ``sqrt(G_i / (2 spacing))`` with
    ``G_i`` the mean of ``Gd`` over the line's cell within ``band`` (0 outside), so unit white noise through it
    has the one-sided PSD ``Gd`` on the band, cell by cell, and exactly the band's variance (Parseval: the taps'
    sum of squares is ``band_rms ** 2``). The band's upper end must lie below the Nyquist frequency
    ``1 / (2 spacing)``."""
    lines = np.arange(TAPS // 2 + 1) / (TAPS * spacing)  # cycles/m
    if band[1] >= lines[-1]:
        raise ValueError(f"band up to {band[1]} cycles/m needs a grid finer than {spacing} m")
    step = lines[1]
    # each line carries Gd's exact integral over its cell [n_i - dn/2, n_i + dn/2] within the band
    edges = np.clip(np.append(lines - 0.5 * step, lines[-1] + 0.5 * step), band[0], band[1])
    power = np.diff(_psd_integral(edges, road_class, waviness))
    response = np.sqrt(np.maximum(power, 0.0) / (2.0 * spacing * step))
    taps = np.roll(np.fft.irfft(response, TAPS), TAPS // 2)  # centred: tap TAPS/2 is the noise at the point itself
    taps.flags.writeable = False
    return taps


@functools.cache
def _filter_spectrum(road_class: str, spacing: float, band: tuple[float, float], waviness: float) -> np.ndarray:
    spectrum = np.fft.rfft(filter_taps(road_class, spacing, band, waviness), 2 * TAPS)
    spectrum.flags.writeable = False
    return spectrum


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
