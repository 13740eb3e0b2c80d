"""Road profiles of ISO 8608 classes: random elevation along the track, from its displacement PSD.

ISO 8608 gives the one-sided displacement PSD of a road as ``Gd(n) = Gd(n0) (n / n0)^-w`` with the
spatial frequency n in cycles/m, n0 = 0.1 cycles/m and waviness w = 2. The class means of Gd(n0)
are 16e-6 * 4^i m^3 for classes A (i = 0) to H (i = 7): A 16, B 64, C 256, D 1024, E 4096, F 16384,
G 65536, H 262144 (1e-6 m^3). Beware: a widely copied generator labels the class upper bounds as
means, which doubles the PSD (+41% in elevation).

A profile is the sum of cosines ``sum_i sqrt(2 Gd(n_i) dn) cos(2 pi n_i s + phi_i)`` over the band
(ISO's 0.011-2.83 cycles/m by default) with uniform random phases, evaluated on a grid by an inverse
FFT (n_i = i / L, dn = 1 / L for a grid of length L): its variance is the integral of Gd over the band.
"""

from __future__ import annotations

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


def profile(
    road_class: str,
    length: float,
    spacing: float,
    band: tuple[float, float],
    waviness: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Road elevation in m on the grid ``s = spacing * arange(N)`` covering ``length`` m.

    The grid's length is rounded up to a power of two samples (the FFT's spectral lines n_i = i / L);
    lines outside ``band`` are zero. The band's upper end must lie below the grid's Nyquist frequency.
    """
    n_samples = 1 << max(4, int(np.ceil(np.log2(length / spacing + 1))))
    grid_length = n_samples * spacing
    lines = np.arange(n_samples // 2 + 1) / grid_length  # cycles/m
    if band[1] >= lines[-1]:
        raise ValueError(f"band up to {band[1]} cycles/m needs a grid finer than {spacing} m")
    inside = (lines >= band[0]) & (lines <= band[1])
    phases = rng.uniform(0.0, 2.0 * np.pi, len(lines))
    spectrum = np.zeros(len(lines), dtype=complex)
    amplitude = np.sqrt(2.0 * psd(lines[inside], road_class, waviness) / grid_length)
    spectrum[inside] = amplitude * np.exp(1j * phases[inside]) * (n_samples / 2.0)  # irfft's scaling for cosines
    return np.fft.irfft(spectrum, n_samples)


def band_rms(road_class: str, band: tuple[float, float], waviness: float = 2.0) -> float:
    """m: the profile's theoretical rms, sqrt of the PSD's integral over ``band`` (closed form)."""
    lo, hi = band
    g0 = class_psd(road_class)
    if waviness == 1.0:
        integral = g0 * N0 * np.log(hi / lo)
    else:
        integral = g0 * N0**waviness * (hi ** (1 - waviness) - lo ** (1 - waviness)) / (1 - waviness)
    return float(np.sqrt(integral))
