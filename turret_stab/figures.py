"""PNG figures of runs (matplotlib, Agg; no pyplot global state).

Rates are drawn in mrad/s, angles in urad, torques in N m, time in s; the start of the metrics
window is a labelled dashed line in every panel that has a time axis. The paper-figure functions
follow the paper's arrangement, with what is needed to see its claims:

* Fig. 3: (a) turret rate v under feedback alone (noisy run light, noise-free run dark), zero
  crossings of v_r marked; (b) hull and relative rate with the same crossings; (c) a zoom on one
  reversal with the lag from the crossing to the spike marked (claim C1).
* Fig. 4: (a) observer 1's estimate, raw (light) and low-passed (dark), on an axis that holds its
  whole range, crossings of v_r marked (each one steps the estimate); (b) observer 2 on the same
  scale; (c) observer 2 on its own scale.
* Fig. 5: (a) turret rate with compensation; (b) a 0.3 s zoom on v_m (noisy), v (true) and v_hat
  (observer 2's filtered rate, the controller's feedback).
* comparison: feedback alone against compensation, noisy and noise-free, with the ratios (C4).

Each ``figX(..., path)`` draws with ``draw_figX(...)`` (which returns the Figure, for tests) and saves.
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
URAD = 1e6  # rad -> urad
DPI = 120
WINDOW_LABEL = "metrics window starts"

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
    """The start of the metrics window, labelled (in the legend)."""
    if result.scenario.metrics_start > 0:
        ax.axvline(result.scenario.metrics_start, color="0.5", ls="--", lw=0.9, label=WINDOW_LABEL)


def _finish(ax: Axes, result: RunResult, legend: str = "upper right") -> None:
    _window_line(ax, result)
    ax.grid(alpha=0.3)
    ax.legend(loc=legend, fontsize=7)


def crossing_times(x: np.ndarray, time: np.ndarray, merge_s: float = 0.005) -> np.ndarray:
    """Times of sign changes of ``x``; changes within ``merge_s`` of the previous one (chatter) merge."""
    times = time[1:][np.diff(np.sign(x)) != 0]
    if len(times) == 0:
        return times
    return times[np.concatenate([[True], np.diff(times) > merge_s])]


def _crossings(ax: Axes, times: np.ndarray, label: str = "zero crossings of v_r") -> None:
    for i, c in enumerate(times):
        ax.axvline(c, color="C2", lw=0.6, alpha=0.45, label=label if i == 0 else None)


def smoothed(values: np.ndarray, samples: int) -> np.ndarray:
    """Centred moving average over ``samples`` samples (edges averaged over what exists)."""
    if samples <= 1 or len(values) < samples:
        return values
    kernel = np.ones(samples)
    return np.convolve(values, kernel, mode="same") / np.convolve(np.ones(len(values)), kernel, mode="same")


def _sample_period(result: RunResult) -> float:
    return result.scenario.sim.period * result.trace.sample_step


# --- one run -----------------------------------------------------------------------------------


def _compensation_label(result: RunResult) -> str:
    name = result.scenario.compensation.observer
    if not name:
        return "compensation"
    spec = result.scenario.observer(name)
    formula = "f_hat s(v_r)" if type(spec).estimates == "coulomb" else "d_hat"
    return f"compensation {formula} ({name}, {spec.kind})"


def draw_summary(result: RunResult) -> Figure:
    """One panel per thing the run has: turret rate (and v_hat), hull and relative rate, Coulomb
    estimates against the true level, disturbance estimates against the applied friction, pointing
    angle, torques."""
    tr = result.trace
    kinds = {spec.name: type(spec).estimates for spec in result.scenario.observers}
    coulomb = [n for n, k in kinds.items() if k == "coulomb"]
    disturbance = [n for n, k in kinds.items() if k == "disturbance"]
    panels = ["rate", "hull", *(["coulomb"] if coulomb else []), *(["disturbance"] if disturbance else []), "angle"]
    panels.append("torque")
    fig = Figure(figsize=(10, 2.4 * len(panels) + 0.6), layout="constrained")
    axes = dict(zip(panels, fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0], strict=True))
    m = result.metrics

    ax = axes["rate"]
    _line(ax, tr.time, tr.rate * MRAD, lw=0.7, color="C0", label="v (true absolute rate)")
    for i, (name, v_hat) in enumerate(tr.rate_estimate.items()):
        if np.isfinite(v_hat).any():
            _line(ax, tr.time, v_hat * MRAD, lw=0.6, color=f"C{i + 3}", alpha=0.8, label=f"v_hat {name}")
    ax.set_ylabel("rate (mrad/s)")
    rms = m["rate_rms"]
    ax.set_title(f"Turret rate: rate_rms {rms * MRAD:.3g} mrad/s" if rms is not None else "Turret rate", fontsize=10)

    ax = axes["hull"]
    _line(ax, tr.time, tr.hull_rate * MRAD, lw=0.8, color="C1", label="hull v_d")
    _line(ax, tr.time, tr.relative_rate * MRAD, lw=0.8, color="C2", label="relative v_r")
    ax.set_ylabel("rate (mrad/s)")
    ax.set_title("Hull (disturbance) and relative rate", fontsize=10)

    if coulomb:
        ax = axes["coulomb"]
        for i, name in enumerate(coulomb):
            obs = m["observers"][name]
            stats = f"mean {obs['estimate_mean']:.4f}, std {obs['estimate_std']:.4f} N m"
            _line(ax, tr.time, tr.estimate[name], lw=0.7, color=f"C{i + 3}", label=f"f_hat {name}: {stats}")
        ax.axhline(result.scenario.friction.coulomb_level, color="k", ls="--", lw=1.0, label="true Coulomb level f_r")
        ax.set_ylabel("Coulomb level (N m)")
        ax.set_title("Coulomb friction estimates", fontsize=10)
    if disturbance:
        ax = axes["disturbance"]
        _line(ax, tr.time, tr.friction, lw=2.2, color="0.7", label="applied friction Fr(v_r)")
        for i, name in enumerate(disturbance):
            err = m["observers"][name]["estimate_error_rms"]
            _line(ax, tr.time, tr.estimate[name], lw=0.6, color=f"C{i + 5}", alpha=0.8,
                  label=f"d_hat {name}: error rms {err:.3g} N m")  # fmt: skip
        ax.set_ylabel("torque (N m)")
        ax.set_title("Disturbance estimates against the applied (signed) friction torque", fontsize=10)

    ax = axes["angle"]
    window = tr.time >= result.scenario.metrics_start - 1e-12
    mean = float(np.mean(tr.angle[window])) if window.any() else 0.0
    _line(ax, tr.time, (tr.angle - mean) * URAD, lw=0.7, color="C0", label="turret azimuth - window mean")
    ax.set_ylabel("angle (urad)")
    angle = m["angle_rms"]
    walk = m["gyro_noise_angle_rms"]
    title = f"Pointing angle: angle_rms {angle * URAD:.3g} urad" if angle is not None else "Pointing angle"
    if walk:
        title += f" (integrated gyro noise alone: {walk * URAD:.3g} urad)"
    ax.set_title(title, fontsize=10)

    ax = axes["torque"]
    _line(ax, tr.time, tr.control, lw=0.6, color="C0", label="u (motor)")
    _line(ax, tr.time, tr.control_feedback, lw=0.6, color="C1", alpha=0.8, label="u_f (feedback)")
    if result.scenario.compensation.observer:
        _line(ax, tr.time, tr.control_compensation, lw=0.6, color="C2", alpha=0.8, label=_compensation_label(result))
    ax.set_ylabel("torque (N m)")
    ax.set_xlabel("time (s)")
    ax.set_title("Control torque", fontsize=10)
    for ax in axes.values():
        _finish(ax, result)
    fig.suptitle(result.scenario.name, fontsize=12)
    return fig


def draw_vehicle_summary(result: RunResult) -> Figure:
    """A two-axis run: line-of-sight error, each axis's inertial rate (and its base's), each axis's torques
    and friction, and the hull's rates."""
    from .metrics import bore_angles

    tr, m = result.trace, result.metrics
    names = list(tr.axes)
    fig = Figure(figsize=(11, 2.3 * (2 + 2 * len(names)) + 0.6), layout="constrained")
    axes = fig.subplots(2 + 2 * len(names), 1, sharex=True)
    v = tr.vehicle
    bore = np.column_stack([v["bore_x"], v["bore_y"], v["bore_z"]])
    window = tr.time >= result.scenario.metrics_start - 1e-12
    ref = bore[np.flatnonzero(window)[0]] if window.any() else bore[0]
    traverse, elevation = bore_angles(bore, ref)
    los = m["los"]

    def num(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.3g}"

    ax = axes[0]
    _line(ax, tr.time, traverse * MRAD, lw=0.8, color="C0",
          label=f"traverse: {num(los['traverse_std_mrad'])} mrad 1-sigma, jitter {num(los['traverse_jitter_mrad'])}, "
          f"drift {num(los['traverse_drift_mrad_s'])} mrad/s")  # fmt: skip
    _line(ax, tr.time, elevation * MRAD, lw=0.8, color="C3",
          label=f"elevation: {num(los['elevation_std_mrad'])} mrad 1-sigma, jitter "
          f"{num(los['elevation_jitter_mrad'])}, drift {num(los['elevation_drift_mrad_s'])} mrad/s")  # fmt: skip
    ax.set_ylabel("LOS error (mrad)")
    ax.set_title(f"Line of sight from its direction at the window's start: {num(los['std_mrad'])} mrad 1-sigma "
                 f"(root-sum-square of both; peak {num(los['peak_mrad'])} mrad)", fontsize=10)  # fmt: skip
    for i, name in enumerate(names):
        a, am = tr.axes[name], m["axes"][name]
        ax = axes[1 + 2 * i]
        _line(ax, tr.time, a.rate * MRAD, lw=0.7, color="C0", label="v (inertial rate about the axis)")
        _line(ax, tr.time, a.hull_rate * MRAD, lw=0.7, color="C1", alpha=0.7, label="v_d (its base's rate)")
        iso = am["isolation_db"]
        ax.set_title(f"{name}: rate_rms {am['rate_rms'] * MRAD:.3g} mrad/s, isolation "
                     f"{iso:.1f} dB" if iso is not None else name, fontsize=10)  # fmt: skip
        ax.set_ylabel("rate (mrad/s)")
        ax = axes[2 + 2 * i]
        _line(ax, tr.time, a.control, lw=0.6, color="C0", label="u (motor)")
        _line(ax, tr.time, a.control_compensation, lw=0.6, color="C2", alpha=0.8, label="compensation")
        _line(ax, tr.time, a.friction, lw=0.6, color="0.5", alpha=0.8, label="friction Fr(v_r)")
        ax.set_ylabel("torque (N m)")
        ax.set_title(f"{name}: torques (control_rms {am['control_rms']:.3g} N m)", fontsize=10)
    ax = axes[-1]
    first = tr.axes[names[0]]
    _line(ax, tr.time, first.hull_rate * MRAD, lw=0.7, color="C1", label="yaw")
    _line(ax, tr.time, v["hull_pitch_rate"] * MRAD, lw=0.7, color="C2", label="pitch")
    _line(ax, tr.time, v["hull_roll_rate"] * MRAD, lw=0.7, color="C4", label="roll")
    ax.set_ylabel("hull rate (mrad/s)")
    ax.set_xlabel("time (s)")
    hull = m["hull"]
    ax.set_title(f"Hull: pitch {hull['pitch_rate_rms'] * MRAD:.3g}, roll {hull['roll_rate_rms'] * MRAD:.3g} mrad/s "
                 f"rms; bounce acceleration {hull['bounce_acceleration_rms']:.3g} m/s^2 rms", fontsize=10)  # fmt: skip
    for ax in axes:
        _finish(ax, result)
    fig.suptitle(result.scenario.name, fontsize=12)
    return fig


def summary(result: RunResult, path: str | Path) -> Path:
    """summary.png of a run (see :func:`draw_summary`, or :func:`draw_vehicle_summary` for two axes)."""
    draw = draw_vehicle_summary if len(result.trace.axes) > 1 else draw_summary
    return _save(draw(result), path)


# --- the paper's figures -----------------------------------------------------------------------


def spike_after(time: np.ndarray, rate: np.ndarray, crossings: np.ndarray, within_s: float = 0.015):
    """(crossing, spike time, lag) of the largest |rate| peak within ``within_s`` after a crossing."""
    best = None
    for c in crossings:
        sel = (time >= c) & (time < c + within_s)
        if not sel.any():
            continue
        i = int(np.argmax(np.abs(rate[sel])))
        peak = float(np.abs(rate[sel])[i])
        if best is None or peak > best[0]:
            best = (peak, float(c), float(time[sel][i]))
    if best is None:
        return None
    return best[1], best[2], best[2] - best[1]


def draw_fig3(result: RunResult, noise_free: RunResult | None = None) -> Figure:
    """Paper Fig. 3 (see the module docstring)."""
    tr = result.trace
    fig = Figure(figsize=(10, 9), layout="constrained")
    ax_a, ax_b, ax_c = fig.subplots(3, 1, gridspec_kw={"height_ratios": [1.2, 1, 1]})
    crossings = crossing_times(tr.relative_rate, tr.time)
    _crossings(ax_a, crossings)
    noisy_rms = result.metrics["rate_rms"] * MRAD
    _line(ax_a, tr.time, tr.rate * MRAD, lw=0.6, color="C0", alpha=0.45 if noise_free else 1.0,
          label=f"v (true rate), noisy v_m fed back: rate_rms {noisy_rms:.3g} mrad/s")  # fmt: skip
    clean = noise_free if noise_free is not None else result
    if noise_free is not None:
        nf = noise_free.trace
        _line(ax_a, nf.time, nf.rate * MRAD, lw=0.9, color="k",
              label=f"v, noise-free run: rate_rms {noise_free.metrics['rate_rms'] * MRAD:.3g} mrad/s")  # fmt: skip
    ax_a.set_ylabel("v (mrad/s)")
    ax_a.set_title("(a) Turret rate under the feedback controller alone", fontsize=10)
    _finish(ax_a, result)
    _crossings(ax_b, crossings)
    _line(ax_b, tr.time, tr.hull_rate * MRAD, lw=0.8, color="C1", label="hull rate v_d")
    _line(ax_b, tr.time, tr.relative_rate * MRAD, lw=0.8, color="C2", label="relative rate v_r")
    ax_b.axhline(0.0, color="k", lw=0.5)
    ax_b.set_ylabel("rate (mrad/s)")
    ax_b.set_xlabel("time (s)")
    ax_b.set_title("(b) Disturbance and relative rate", fontsize=10)
    _finish(ax_b, result)
    ax_b.sharex(ax_a)

    ct = clean.trace
    window = ct.time >= clean.scenario.metrics_start
    found = spike_after(ct.time[window], ct.rate[window], crossing_times(ct.relative_rate, ct.time))
    if found is not None:
        c, peak, lag = found
        zoom = (ct.time >= c - 0.02) & (ct.time <= c + 0.04)
        ax_c.plot(ct.time[zoom], ct.rate[zoom] * MRAD, color="k", lw=1.0, label="v (noise-free run)")
        twin = ax_c.twinx()
        twin.plot(ct.time[zoom], ct.relative_rate[zoom] * MRAD, color="C2", lw=0.9, label="v_r (right axis)")
        twin.axhline(0.0, color="C2", lw=0.5, ls=":")
        twin.set_ylabel("v_r (mrad/s)", color="C2")
        ax_c.axvline(c, color="C2", lw=1.0, ls="--", label=f"v_r crosses zero at {c:.4f} s")
        ax_c.axvline(peak, color="C3", lw=1.0, ls="--", label=f"spike of |v| at {peak:.4f} s")
        y = float(np.max(np.abs(ct.rate[zoom]))) * MRAD * 0.8
        ax_c.annotate("", xy=(peak, y), xytext=(c, y), arrowprops={"arrowstyle": "<->", "color": "C3"})
        ax_c.text((c + peak) / 2, y, f" lag {lag * 1e3:.1f} ms", color="C3", ha="center", va="bottom", fontsize=9)
        ax_c.set_title(f"(c) One reversal, zoomed: the spike follows the crossing of v_r by {lag * 1e3:.1f} ms",
                       fontsize=10)  # fmt: skip
        ax_c.legend(loc="upper left", fontsize=7)
    ax_c.set_ylabel("v (mrad/s)")
    ax_c.set_xlabel("time (s)")
    ax_c.grid(alpha=0.3)
    fig.suptitle(f"Fig. 3: stabilization by the feedback controller alone ({result.scenario.name})")
    return fig


def fig3(result: RunResult, path: str | Path, noise_free: RunResult | None = None) -> Path:
    """Paper Fig. 3, saved (see :func:`draw_fig3`)."""
    return _save(draw_fig3(result, noise_free), path)


SMOOTH_S = 0.025
"""Width of the moving average drawn over observer 1's noisy estimate, s."""


def draw_fig4(result: RunResult) -> Figure:
    """Paper Fig. 4 (see the module docstring): obs1 and obs2 on one scale holding both full ranges,
    and obs2 on its own."""
    tr = result.trace
    names = list(tr.estimate)
    coulomb = result.scenario.friction.coulomb_level
    fig = Figure(figsize=(10, 3.0 * (len(names) + 1)), layout="constrained")
    axes = fig.subplots(len(names) + 1, 1, sharex=True, squeeze=False)[:, 0]
    crossings = crossing_times(tr.relative_rate, tr.time)
    samples = max(1, round(SMOOTH_S / _sample_period(result)))
    for i, (ax, name) in enumerate(zip(axes, names, strict=False)):
        est = tr.estimate[name]
        m = result.metrics["observers"][name]
        if i == 0:
            _crossings(ax, crossings, "zero crossings of v_r (each steps the estimate)")
        _line(ax, tr.time, est, lw=0.5, color=f"C{i + 3}", alpha=0.35, label=f"f_hat {name}, every sample")
        ax.plot(tr.time, smoothed(est, samples), lw=1.0, color=f"C{i + 3}",
                label=f"f_hat {name}, {SMOOTH_S * 1e3:g} ms moving average")  # fmt: skip
        ax.axhline(coulomb, color="k", lw=1.0, ls="--", label=f"true f_r = {coulomb:g} N m")
        ax.set_title(f"({chr(97 + i)}) {name} ({result.scenario.observer(name).kind}): mean "
                     f"{m['estimate_mean']:.4f}, std {m['estimate_std']:.4f} N m", fontsize=10)  # fmt: skip
        ax.set_ylabel("Coulomb estimate (N m)")
    values = np.concatenate([tr.estimate[n] for n in names])
    values = values[np.isfinite(values)]
    low, high = (float(values.min()), float(values.max())) if len(values) else (0.0, 1.0)
    pad = 0.05 * (high - low or 1.0)
    for ax in axes[: len(names)]:
        ax.set_ylim(low - pad, high + pad)  # every sample of every observer on the shared scale: nothing clipped
    last = axes[-1]
    name = names[-1] if names else None
    if name is not None:
        est = tr.estimate[name]
        _line(last, tr.time, est, lw=0.7, color=f"C{len(names) + 2}", label=f"f_hat {name}")
        last.axhline(coulomb, color="k", lw=1.0, ls="--", label=f"true f_r = {coulomb:g} N m")
        window = tr.time >= result.scenario.metrics_start
        lo, hi = np.min(est[window]), np.max(est[window])
        last.set_ylim(min(lo, coulomb) - 0.1 * (hi - lo), max(hi, coulomb) + 0.1 * (hi - lo))
        last.set_title(f"({chr(97 + len(names))}) {name} on its own scale (the metrics window's full range)",
                       fontsize=10)  # fmt: skip
        last.set_ylabel("Coulomb estimate (N m)")
    last.set_xlabel("time (s)")
    for ax in axes:
        _finish(ax, result, legend="upper right")
    fig.suptitle(f"Fig. 4: friction estimation with measurement noise ({result.scenario.name})")
    return fig


def fig4(result: RunResult, path: str | Path) -> Path:
    """Paper Fig. 4, saved (see :func:`draw_fig4`)."""
    return _save(draw_fig4(result), path)


ZOOM_S = 0.3
"""Length of Fig. 5 (b)'s zoom, s, so that the noise on v_m and the filtering are visible."""


def draw_fig5(result: RunResult, observer: str = "obs2") -> Figure:
    """Paper Fig. 5 (see the module docstring)."""
    tr = result.trace
    fig = Figure(figsize=(10, 7), layout="constrained")
    ax_a, ax_b = fig.subplots(2, 1)
    _line(ax_a, tr.time, tr.rate * MRAD, lw=0.7, color="C0", label="v (true rate)")
    rms = result.metrics["rate_rms"]
    ax_a.set_title(f"(a) Turret rate with compensation from {observer} and v_hat feedback: rate_rms "
                   f"{rms * MRAD:.3g} mrad/s", fontsize=10)  # fmt: skip
    ax_a.set_ylabel("v (mrad/s)")
    ax_a.set_xlabel("time (s)")
    _finish(ax_a, result)
    start = max(result.scenario.metrics_start, float(tr.time[0]))
    zoom = (tr.time >= start) & (tr.time < start + ZOOM_S)
    noise = result.metrics["gyro_noise_rms"] or 0.0
    ax_b.plot(tr.time[zoom], tr.rate_measured[zoom] * MRAD, lw=0.5, color="0.6",
              label=f"v_m, measured (noise {noise * MRAD:.2g} mrad/s rms)")  # fmt: skip
    ax_b.plot(tr.time[zoom], tr.rate[zoom] * MRAD, lw=1.0, color="C0", label="v, true")
    ax_b.plot(tr.time[zoom], tr.rate_estimate[observer][zoom] * MRAD, lw=1.0, color="C3",
              label=f"v_hat ({observer}): the filtered rate fed back")  # fmt: skip
    ax_b.set_ylabel("rate (mrad/s)")
    ax_b.set_xlabel("time (s)")
    ax_b.set_title(f"(b) {ZOOM_S:g} s from {start:g} s: the observer's v_hat filters the noisy v_m", fontsize=10)
    ax_b.grid(alpha=0.3)
    ax_b.legend(loc="upper right", fontsize=7)
    fig.suptitle(f"Fig. 5: stabilization with friction compensation ({result.scenario.name})")
    return fig


def fig5(result: RunResult, path: str | Path, observer: str = "obs2") -> Path:
    """Paper Fig. 5, saved (see :func:`draw_fig5`)."""
    return _save(draw_fig5(result, observer), path)


def draw_comparison(
    feedback_alone: RunResult,
    compensated: RunResult,
    feedback_alone_noise_free: RunResult | None = None,
    compensated_noise_free: RunResult | None = None,
) -> Figure:
    """Turret rate under feedback alone and with compensation on one axis, noisy and (if given) noise-free."""
    pairs = [("with 20 dB gyro noise", feedback_alone, compensated)]
    if feedback_alone_noise_free is not None and compensated_noise_free is not None:
        pairs.append(("noise-free", feedback_alone_noise_free, compensated_noise_free))
    fig = Figure(figsize=(10, 3.6 * len(pairs) + 0.5), layout="constrained")
    axes = fig.subplots(len(pairs), 1, sharex=True, squeeze=False)[:, 0]
    for ax, (what, alone, comp) in zip(axes, pairs, strict=True):
        for result, color in ((alone, "C1"), (comp, "C0")):
            rms = result.metrics["rate_rms"] * MRAD
            _line(ax, result.trace.time, result.trace.rate * MRAD, lw=0.6, color=color,
                  label=f"{result.scenario.name}: rate_rms {rms:.3g} mrad/s")  # fmt: skip
        ratio = alone.metrics["rate_rms"] / comp.metrics["rate_rms"]
        ax.set_ylabel("turret rate v (mrad/s)")
        ax.set_title(f"Feedback alone vs friction compensation, {what}: rate_rms improved {ratio:.3g}x", fontsize=10)
        _finish(ax, comp)
    axes[-1].set_xlabel("time (s)")
    return fig


def comparison(
    feedback_alone: RunResult,
    compensated: RunResult,
    path: str | Path,
    feedback_alone_noise_free: RunResult | None = None,
    compensated_noise_free: RunResult | None = None,
) -> Path:
    """comparison.png (see :func:`draw_comparison`)."""
    return _save(draw_comparison(feedback_alone, compensated, feedback_alone_noise_free, compensated_noise_free), path)


def unwrap_near(phase_deg: np.ndarray, reference_deg: np.ndarray) -> np.ndarray:
    """Each phase (degrees) plus the multiple of 360 that brings it nearest its reference."""
    return phase_deg + 360.0 * np.round((reference_deg - phase_deg) / 360.0)


def draw_bode(
    frequencies: np.ndarray,
    measured: np.ndarray,
    line_frequencies: np.ndarray | None,
    predicted: np.ndarray | None,
    title: str,
    unit: str,
    markers: dict[str, float] | None = None,
    line_label: str = "linear prediction",
) -> Figure:
    """A Bode plot: magnitude (dB of ``unit``) and phase (degrees) against frequency (Hz, log), the measured
    points over the predicted line (if any, labelled ``line_label``), with vertical lines at ``markers``
    ({label: Hz})."""
    fig = Figure(figsize=(8, 6.4), layout="constrained")
    ax_mag, ax_phase = fig.subplots(2, 1, sharex=True)
    measured = np.asarray(measured, dtype=complex)
    with np.errstate(divide="ignore"):
        mag = 20 * np.log10(np.abs(measured))
    phase = np.degrees(np.angle(measured))
    if predicted is not None and line_frequencies is not None:
        with np.errstate(divide="ignore"):
            line_mag = 20 * np.log10(np.abs(predicted))
        line_phase = np.degrees(np.unwrap(np.angle(predicted)))
        ax_mag.semilogx(line_frequencies, line_mag, color="C0", lw=1.2, label=line_label)
        ax_phase.semilogx(line_frequencies, line_phase, color="C0", lw=1.2, label=line_label)
        phase = unwrap_near(phase, np.interp(np.log(frequencies), np.log(line_frequencies), line_phase))
    else:
        phase = np.degrees(np.unwrap(np.radians(phase)))
    for ax, values in ((ax_mag, mag), (ax_phase, phase)):
        ax.semilogx(frequencies, values, "o", color="C3", ms=5, label="measured (stepped sine)")
        for i, (label, f) in enumerate((markers or {}).items()):
            ax.axvline(f, color="0.4", ls=("--", ":")[i % 2], lw=0.9, label=label)
        ax.grid(alpha=0.3, which="both")
    ax_mag.set_ylabel(f"magnitude (dB re 1 {unit})")
    ax_phase.set_ylabel("phase (degrees)")
    ax_phase.set_xlabel("frequency (Hz)")
    ax_mag.legend(loc="best", fontsize=8)
    ax_mag.set_title(title, fontsize=10)
    return fig


def bode(path: str | Path, *args, **kwargs) -> Path:
    """A Bode plot PNG (see :func:`draw_bode`)."""
    return _save(draw_bode(*args, **kwargs), path)
