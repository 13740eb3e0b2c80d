"""PNG figures of runs (matplotlib, Agg; no pyplot global state).

Rates are drawn in mrad/s, torques in N m, time in s. The paper-figure functions follow the
paper's arrangement: Fig. 3 (a) turret rate under feedback alone, (b) hull and relative rate;
Fig. 4 (a) observer 1 and (b) observer 2 estimates against the true Coulomb level; Fig. 5
(a) turret rate with compensation, (b) observer 2's filtered rate v_hat against v_m.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

if TYPE_CHECKING:
    from .runner import RunResult

MRAD = 1e3  # rad -> mrad
DPI = 120


ENVELOPE_BUCKETS = 5000
"""A series longer than twice this is drawn as its min/max envelope over this many time buckets."""


def envelope(time: np.ndarray, values: np.ndarray, buckets: int = ENVELOPE_BUCKETS) -> tuple[np.ndarray, np.ndarray]:
    """(time, values) reduced to each bucket's min and max, in time order; short series unchanged.

    Keeps every spike visible while drawing a bounded number of points (memory and time).
    """
    n = len(values)
    if n <= 2 * buckets:
        return time, values
    size = n // buckets
    m = size * buckets
    shaped = values[:m].reshape(buckets, size)
    t_shaped = time[:m].reshape(buckets, size)
    lo, hi = np.nanargmin(shaped, axis=1), np.nanargmax(shaped, axis=1)
    rows = np.arange(buckets)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    t = np.column_stack([t_shaped[rows, first], t_shaped[rows, second]]).ravel()
    v = np.column_stack([shaped[rows, first], shaped[rows, second]]).ravel()
    return np.concatenate([t, time[m:]]), np.concatenate([v, values[m:]])


def _line(ax: Axes, time: np.ndarray, values: np.ndarray, **style) -> None:
    """Plot a series through :func:`envelope`."""
    ax.plot(*envelope(time, values), **style)


def _save(fig: Figure, path: str | Path) -> Path:
    path = Path(path)
    fig.savefig(path, dpi=DPI)
    return path


def _window_line(ax: Axes, result: RunResult) -> None:
    if result.scenario.metrics_start > 0:
        ax.axvline(result.scenario.metrics_start, color="0.6", ls="--", lw=0.8)


def _rate_axis(ax: Axes, result: RunResult, label: str, title: str) -> None:
    tr = result.trace
    _line(ax, tr.time, tr.rate * MRAD, lw=0.7, color="C0", label="v")
    ax.set_ylabel(f"{label} (mrad/s)")
    rms = result.metrics["rate_rms"]
    ax.set_title(f"{title}   rate_rms = {rms * MRAD:.3g} mrad/s" if rms is not None else title, fontsize=10)
    _window_line(ax, result)


def _estimate_axis(ax: Axes, result: RunResult, name: str, color: str) -> None:
    tr = result.trace
    coulomb = result.scenario.friction.coulomb_level
    _line(ax, tr.time, tr.estimate[name], lw=0.7, color=color, label=f"f_hat {name}")
    ax.axhline(coulomb, color="k", lw=1.0, ls="--", label=f"true f_r = {coulomb:g} N m")
    m = result.metrics["observers"][name]
    ax.set_title(f"{name} ({type(result.scenario.observer(name)).kind}): mean {m['estimate_mean']:.4f}, "
                 f"std {m['estimate_std']:.4f} N m", fontsize=10)  # fmt: skip
    ax.set_ylabel("Coulomb estimate (N m)")
    ax.legend(loc="lower right", fontsize=8)
    _window_line(ax, result)


def summary(result: RunResult, path: str | Path) -> Path:
    """Four panels: turret rate, hull and relative rate, friction estimates, control torque."""
    tr = result.trace
    fig = Figure(figsize=(10, 10), layout="constrained")
    axes = fig.subplots(4, 1, sharex=True)
    _rate_axis(axes[0], result, "turret rate v", "Absolute turret rate")
    for i, (name, v_hat) in enumerate(tr.rate_estimate.items()):
        if np.isfinite(v_hat).any():
            _line(axes[0], tr.time, v_hat * MRAD, lw=0.6, color=f"C{i + 3}", alpha=0.8, label=f"v_hat {name}")
    axes[0].legend(loc="upper right", fontsize=8)
    _line(axes[1], tr.time, tr.hull_rate * MRAD, lw=0.8, color="C1", label="hull v_d")
    _line(axes[1], tr.time, tr.relative_rate * MRAD, lw=0.8, color="C2", label="relative v_r")
    axes[1].set_ylabel("rate (mrad/s)")
    axes[1].set_title("Hull (disturbance) and relative rate", fontsize=10)
    axes[1].legend(loc="upper right", fontsize=8)
    ax = axes[2]
    for i, (name, est) in enumerate(tr.estimate.items()):
        _line(ax, tr.time, est, lw=0.7, color=f"C{i + 3}", label=f"f_hat {name}")
    ax.axhline(result.scenario.friction.coulomb_level, color="k", ls="--", lw=1.0, label="true f_r")
    ax.set_ylabel("Coulomb level (N m)")
    ax.set_title("Friction estimates" if tr.estimate else "Friction estimates (no observer in this run)", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    _line(axes[3], tr.time, tr.control, lw=0.6, color="C0", label="u")
    _line(axes[3], tr.time, tr.control_feedback, lw=0.6, color="C1", alpha=0.8, label="u_f (feedback)")
    if np.any(tr.control_compensation):
        _line(axes[3], tr.time, tr.control_compensation, lw=0.6, color="C2", alpha=0.8, label="f_hat s(v_r)")
    axes[3].set_ylabel("torque (N m)")
    axes[3].set_xlabel("time (s)")
    axes[3].set_title("Control torque", fontsize=10)
    axes[3].legend(loc="upper right", fontsize=8)
    for ax in axes:
        _window_line(ax, result)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{result.scenario.name}", fontsize=12)
    return _save(fig, path)


def crossing_times(x: np.ndarray, time: np.ndarray, merge_s: float = 0.005) -> np.ndarray:
    """Times of sign changes of ``x``; changes within ``merge_s`` of the previous one (chatter) merge."""
    times = time[1:][np.diff(np.sign(x)) != 0]
    if len(times) == 0:
        return times
    return times[np.concatenate([[True], np.diff(times) > merge_s])]


def fig3(result: RunResult, path: str | Path, noise_free: RunResult | None = None) -> Path:
    """Paper Fig. 3: stabilization under feedback alone, zero crossings of v_r marked.

    With ``noise_free`` (the same scenario without noise) its rate is drawn over the noisy one,
    so that the spikes at the crossings stand out from the noise.
    """
    tr = result.trace
    fig = Figure(figsize=(10, 6.5), layout="constrained")
    ax_a, ax_b = fig.subplots(2, 1, sharex=True)
    for c in crossing_times(tr.relative_rate, tr.time):
        ax_a.axvline(c, color="C2", lw=0.6, alpha=0.5)
    _line(
        ax_a,
        tr.time,
        tr.rate * MRAD,
        lw=0.6,
        color="C0",
        alpha=0.45 if noise_free else 1.0,
        label=f"v, noisy v_m fed back (rate_rms {result.metrics['rate_rms'] * MRAD:.3g} mrad/s)",
    )
    if noise_free is not None:
        _line(
            ax_a,
            noise_free.trace.time,
            noise_free.trace.rate * MRAD,
            lw=0.9,
            color="k",
            label=f"v, noise-free (rate_rms {noise_free.metrics['rate_rms'] * MRAD:.3g} mrad/s)",
        )
    ax_a.set_ylabel("v (mrad/s)")
    ax_a.set_title("(a) Turret rate, feedback controller alone (green: zero crossings of v_r)", fontsize=10)
    ax_a.legend(loc="upper right", fontsize=8)
    _window_line(ax_a, result)
    _line(ax_b, tr.time, tr.hull_rate * MRAD, lw=0.8, color="C1", label="hull rate v_d")
    _line(ax_b, tr.time, tr.relative_rate * MRAD, lw=0.8, color="C2", label="relative rate v_r")
    ax_b.axhline(0.0, color="k", lw=0.5)
    ax_b.set_ylabel("rate (mrad/s)")
    ax_b.set_xlabel("time (s)")
    ax_b.set_title("(b) Disturbance and relative rate", fontsize=10)
    ax_b.legend(loc="upper right", fontsize=8)
    for ax in (ax_a, ax_b):
        ax.grid(alpha=0.3)
    fig.suptitle(f"Fig. 3: stabilization by the feedback controller alone ({result.scenario.name})")
    return _save(fig, path)


def fig4(result: RunResult, path: str | Path) -> Path:
    """Paper Fig. 4: the estimates of observers 1 and 2 in the noisy environment, same y scale."""
    names = list(result.trace.estimate)
    fig = Figure(figsize=(10, 6.5), layout="constrained")
    axes = fig.subplots(len(names), 1, sharex=True, sharey=True, squeeze=False)[:, 0]
    for i, (ax, name) in enumerate(zip(axes, names, strict=True)):
        _estimate_axis(ax, result, name, f"C{i + 3}")
        ax.set_title(f"({chr(97 + i)}) " + ax.get_title(), fontsize=10)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    window = result.trace.time >= result.scenario.metrics_start
    values = np.concatenate([result.trace.estimate[n][window] for n in names])
    low, high = np.percentile(values, [0.2, 99.8])
    pad = 0.1 * (high - low)
    axes[0].set_ylim(low - pad, high + pad)
    fig.suptitle(f"Fig. 4: friction estimation with measurement noise ({result.scenario.name})")
    return _save(fig, path)


def fig5(result: RunResult, path: str | Path, observer: str = "obs2") -> Path:
    """Paper Fig. 5: (a) rate with compensation, (b) the filtered rate v_hat against v_m."""
    tr = result.trace
    fig = Figure(figsize=(10, 6.5), layout="constrained")
    ax_a, ax_b = fig.subplots(2, 1, sharex=True)
    _rate_axis(ax_a, result, "v", f"(a) Turret rate with compensation from {observer} and v_hat feedback")
    v_hat = tr.rate_estimate[observer] * MRAD
    noise = result.metrics["gyro_noise_rms"] or 0.0
    _line(ax_b, tr.time, v_hat, lw=0.7, color="C3", label=f"filtered v_hat ({observer})")
    _line(ax_b, tr.time, tr.rate * MRAD, lw=0.7, color="C0", alpha=0.8, label="true v")
    ax_b.set_ylabel("rate (mrad/s)")
    ax_b.set_xlabel("time (s)")
    ax_b.set_title(
        f"(b) Filtered rate v_hat, the observer's by-product (it filters v_m, whose noise is "
        f"{noise * MRAD:.2g} mrad/s rms)",
        fontsize=10,
    )
    ax_b.legend(loc="upper right", fontsize=8)
    for ax in (ax_a, ax_b):
        ax.grid(alpha=0.3)
    fig.suptitle(f"Fig. 5: stabilization with friction compensation ({result.scenario.name})")
    return _save(fig, path)


def comparison(feedback_alone: RunResult, compensated: RunResult, path: str | Path) -> Path:
    """Turret rate of Fig. 3 (feedback alone) and Fig. 5 (compensated) on one axis."""
    fig = Figure(figsize=(10, 4.5), layout="constrained")
    ax = fig.subplots()
    for result, color in ((feedback_alone, "C1"), (compensated, "C0")):
        rms = result.metrics["rate_rms"] * MRAD
        _line(ax, result.trace.time, result.trace.rate * MRAD, lw=0.6, color=color,
                label=f"{result.scenario.name}: rate_rms {rms:.3g} mrad/s")  # fmt: skip
    ratio = feedback_alone.metrics["rate_rms"] / compensated.metrics["rate_rms"]
    _window_line(ax, compensated)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("turret rate v (mrad/s)")
    ax.set_title(f"Feedback alone vs friction compensation: rate_rms improved {ratio:.2f}x", fontsize=11)
    ax.legend(loc="upper right", fontsize=9)
    ax.grid(alpha=0.3)
    return _save(fig, path)
