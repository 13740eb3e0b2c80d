"""The paper's claims (Figs. 3-5), on the shipped paper scenarios."""

from __future__ import annotations

import numpy as np
from conftest import paper_run
from scipy.signal import find_peaks

COULOMB = 0.05


def crossing_events(x: np.ndarray, t: np.ndarray, merge_s: float) -> np.ndarray:
    """Times of sign changes of x, merging the chatter of one crossing (within merge_s) into one."""
    idx = np.where(np.diff(np.sign(x)) != 0)[0]
    times = t[idx]
    if len(times) == 0:
        return times
    keep = np.concatenate([[True], np.diff(times) > merge_s])
    return times[keep]


def test_c1_feedback_alone_spikes_sit_at_zero_crossings_of_relative_rate():
    """Fig. 3: under feedback alone, |v| spikes right after each zero crossing of v_r."""
    trace = paper_run("paper_fig3_noisefree").trace
    t, v = trace.time, np.abs(trace.rate)
    window = t >= 1.0
    crossings = crossing_events(trace.relative_rate, t, merge_s=0.005)
    crossings = crossings[crossings >= 1.0]
    peaks, _ = find_peaks(np.where(window, v, 0.0), height=0.5 * v[window].max(), distance=50)
    assert len(crossings) >= 20
    # every large spike follows a crossing by less than 15 ms ...
    for p in peaks:
        before = crossings[crossings <= t[p]]
        assert len(before) and t[p] - before[-1] < 0.015, f"spike at {t[p]:.4f} s is not after a crossing"
    # ... and every crossing produces a spike
    for c in crossings:
        assert np.any((t[peaks] >= c) & (t[peaks] < c + 0.015)), f"no spike after the crossing at {c:.4f} s"
    # away from crossings (> 40 ms) the turret is quiet
    far = window & (np.min(np.abs(t[:, None] - crossings[None, :]), axis=1) > 0.04)
    assert v[far].max() < 0.25 * v[window].max()


def test_c3_estimates_settle_within_delta_fr_of_coulomb_noise_free():
    """Eq. (18): noise-free, both estimates settle within 0.01 N m (the order of Delta f_r)."""
    result = paper_run("paper_fig4_noisefree")
    for name in ("obs1", "obs2"):
        m = result.metrics["observers"][name]
        assert abs(m["estimate_mean"] - COULOMB) < 0.01
        assert m["estimate_error_rms"] < 0.01
        last = result.trace.estimate[name][result.trace.time >= result.scenario.duration - 1.0]
        assert np.max(np.abs(last - COULOMB)) < 0.01


def test_c4_compensation_greatly_improves_stabilization_noise_free():
    """Fig. 5, noise-free: compensation cuts rate_rms 10x. (The noisy claims, C2 and C4 with noise,
    are tested over 8 seeds in test_seeds.py.)"""
    feedback_alone = paper_run("paper_fig3_noisefree").metrics["rate_rms"]
    compensated = paper_run("paper_fig5_noisefree").metrics["rate_rms"]
    assert compensated * 10 <= feedback_alone


def test_noise_is_20_db_below_the_hull_rate():
    """The scenarios' reading of "S/N about 20 dB": std(n) = rms(v_d) / 10."""
    result = paper_run("paper_fig5")
    rms_vd = float(np.sqrt(np.mean(result.trace.hull_rate_command**2)))
    snr_db = 20 * np.log10(rms_vd / result.metrics["gyro_noise_rms"])
    assert abs(snr_db - 20.0) < 0.3
