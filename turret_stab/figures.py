"""PNG figures of runs (matplotlib, Agg; no pyplot global state).

Rates are drawn in mrad/s, angles in mrad, torques in N m, time in s (:mod:`turret_stab.units`); the
start of the metrics window is a labelled dashed line in every panel that has a time axis, the start-up
before it shaded, and every legend is outside its panel, on the right. In ``summary.png`` each panel has
its own y scale, set from the window's data (the start-up's transients may leave it: they are not in the
metrics), and the motor torque is drawn over its feedback part. The paper-figure functions follow the
paper's arrangement, with what is needed to see its claims:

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
DPI = 120
WINDOW_LABEL = "metrics window starts"
STARTUP_LABEL = "start-up (not in the metrics)"
Y_PAD = 0.08
"""Margin above and below the window's data in a summary panel, as a fraction of its range."""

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
    """The start of the metrics window, labelled (in the legend), and the start-up before it shaded."""
    start = result.scenario.metrics_start
    if start > 0:
        ax.axvspan(float(result.trace.time[0]), start, color="0.9", zorder=0, lw=0, label=STARTUP_LABEL)
        ax.axvline(start, color="0.5", ls="--", lw=0.9, label=WINDOW_LABEL)


def _legend_outside(ax: Axes) -> None:
    """The legend beside the panel, on the right: it covers no data."""
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, borderaxespad=0.0)


def _finish(ax: Axes, result: RunResult) -> None:
    _window_line(ax, result)
    ax.grid(alpha=0.3)
    _legend_outside(ax)


def _window_ylim(ax: Axes, result: RunResult, *series: np.ndarray) -> None:
    """y-limits from the metrics window's values of ``series`` (as drawn), with :data:`Y_PAD` margins;
    the start-up outside them is clipped. Unchanged when the window holds no finite value."""
    time = result.trace.time
    window = time >= result.scenario.metrics_start - 1e-12
    values = np.concatenate([np.asarray(x)[window] for x in series]) if series else np.array([])
    values = values[np.isfinite(values)]
    if not len(values):
        return
    low, high = float(values.min()), float(values.max())
    pad = Y_PAD * (high - low) or 0.05 * abs(high) or 1.0
    ax.set_ylim(low - pad, high + pad)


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


CHATTER_JUMPS = 500
"""A torque with more than this many jumps of half its range or more (a bang-bang limit cycle) fills a panel
solid: it is drawn as a light band with its :data:`MEAN_S` running mean over it."""
MEAN_S = 0.01
"""s: the running mean drawn over a chattering torque."""


def chatter_jumps(u: np.ndarray) -> int:
    """Sample-to-sample changes of ``u`` of at least half its range (max - min): its reversals in a chatter."""
    finite = u[np.isfinite(u)]
    if len(finite) < 2:
        return 0
    span = float(finite.max() - finite.min())
    return int(np.count_nonzero(np.abs(np.diff(finite)) >= 0.5 * span)) if span > 0 else 0


def running_mean(time: np.ndarray, values: np.ndarray, seconds: float = MEAN_S) -> np.ndarray:
    """The mean of ``values`` over the ``seconds`` centred on each sample (fewer at the ends), by cumulative sums."""
    step = float(np.median(np.diff(time))) if len(time) > 1 else seconds
    half = max(0, round(seconds / step / 2))
    total = np.concatenate([[0.0], np.cumsum(values, dtype=float)])
    i = np.arange(len(values))
    low, high = np.maximum(i - half, 0), np.minimum(i + half + 1, len(values))
    return (total[high] - total[low]) / (high - low)


def _torque_trace(ax: Axes, time: np.ndarray, values: np.ndarray, style: dict, **line) -> np.ndarray:
    """One torque series in ``style`` (its colour and label) and ``line`` (lw, alpha, zorder); a chattering one
    (:data:`CHATTER_JUMPS`) as a light band, off the panel's scale, under its :data:`MEAN_S` running mean.
    Returns what the panel's y scale is to hold: the series, or its running mean."""
    jumps = chatter_jumps(values)
    if jumps <= CHATTER_JUMPS:
        _line(ax, time, values, **line, **style)
        return values
    label, zorder = style.get("label", ""), line.get("zorder", 3)
    lo, hi = float(np.nanmin(values)), float(np.nanmax(values))
    _line(ax, time, values, lw=0.5, alpha=0.2, zorder=zorder, color=style.get("color"),
          label=f"{label}: chatters {lo:.3g} to {hi:.3g} N m, {jumps} reversals (off scale)")  # fmt: skip
    mean = running_mean(time, values)
    _line(ax, time, mean, lw=1.0, zorder=zorder + 0.5, color=style.get("color"),
          label=f"{label.split(' (')[0]}, mean over {MEAN_S * 1e3:g} ms")  # fmt: skip
    return mean


def _torque_lines(ax: Axes, time: np.ndarray, u: np.ndarray, below: list, above: list) -> list[np.ndarray]:
    """The motor torque u over the series of ``below`` (its feedback part: drawn light) and under those of
    ``above`` (thin lines: the compensation, the friction), so that every trace shows; a chattering series is
    a light band under its running mean (:func:`_torque_trace`). Returns the series the panel's y scale is to
    hold."""
    scale = [_torque_trace(ax, time, values, style, lw=0.6, alpha=0.55, zorder=2) for values, style in below]
    scale.append(_torque_trace(ax, time, u, {"color": "C0", "label": "u (motor)"}, lw=0.7, alpha=0.85, zorder=3))
    scale += [_torque_trace(ax, time, values, style, lw=0.9, zorder=4) for values, style in above]
    return scale


def draw_summary(result: RunResult) -> Figure:
    """One panel per thing the run has: turret rate (and v_hat), hull and relative rate, Coulomb
    estimates against the true level, disturbance estimates against the applied friction, pointing
    angle, torques; each on its own y scale from the metrics window's data (:func:`_window_ylim`)."""
    tr = result.trace
    kinds = {spec.name: type(spec).estimates for spec in result.scenario.observers}
    coulomb = [n for n, k in kinds.items() if k == "coulomb"]
    disturbance = [n for n, k in kinds.items() if k == "disturbance"]
    panels = ["rate", "hull", *(["coulomb"] if coulomb else []), *(["disturbance"] if disturbance else []), "angle"]
    panels.append("torque")
    fig = Figure(figsize=(13, 2.4 * len(panels) + 0.6), layout="constrained")
    axes = dict(zip(panels, fig.subplots(len(panels), 1, sharex=True, squeeze=False)[:, 0], strict=True))
    m = result.metrics

    ax = axes["rate"]
    shown = [tr.rate * MRAD]
    _line(ax, tr.time, tr.rate * MRAD, lw=0.7, color="C0", label="v (true absolute rate)")
    for i, (name, v_hat) in enumerate(tr.rate_estimate.items()):
        if np.isfinite(v_hat).any():
            _line(ax, tr.time, v_hat * MRAD, lw=0.6, color=f"C{i + 3}", alpha=0.8, label=f"v_hat {name}")
            shown.append(v_hat * MRAD)
    _window_ylim(ax, result, *shown)
    ax.set_ylabel("rate (mrad/s)")
    rms = m["rate_rms"]
    ax.set_title(f"Turret rate: rate_rms {rms * MRAD:.3g} mrad/s" if rms is not None else "Turret rate", fontsize=10)

    ax = axes["hull"]
    _line(ax, tr.time, tr.hull_rate * MRAD, lw=0.8, color="C1", label="hull v_d")
    _line(ax, tr.time, tr.relative_rate * MRAD, lw=0.8, color="C2", label="relative v_r")
    _window_ylim(ax, result, tr.hull_rate * MRAD, tr.relative_rate * MRAD)
    ax.set_ylabel("rate (mrad/s)")
    ax.set_title("Hull (disturbance) and relative rate", fontsize=10)

    if coulomb:
        ax = axes["coulomb"]
        level = result.scenario.friction.coulomb_level
        ax.axhline(level, color="k", ls="--", lw=1.0, zorder=9, label=f"true Coulomb level f_r = {level:.3g} N m")
        spread = {n: m["observers"][n]["estimate_std"] for n in coulomb}
        noisy_first = sorted(coulomb, key=lambda n: -(spread[n] if spread[n] is not None else np.inf))
        for i, name in enumerate(coulomb):  # the noisiest below: a smooth estimate drawn over a noisy one shows
            obs = m["observers"][name]
            stats = f"mean {obs['estimate_mean']:.4f}, std {obs['estimate_std']:.4f} N m"
            _line(ax, tr.time, tr.estimate[name], lw=0.9, color=f"C{i + 3}", zorder=3 + noisy_first.index(name),
                  label=f"f_hat {name}: {stats}")  # fmt: skip
        _window_ylim(ax, result, *(tr.estimate[n] for n in coulomb), np.full(len(tr.time), level))
        ax.set_ylabel("Coulomb level (N m)")
        ax.set_title("Coulomb friction estimates", fontsize=10)
    if disturbance:
        ax = axes["disturbance"]
        _line(ax, tr.time, tr.friction, lw=2.2, color="0.7", label="applied friction Fr(v_r)")
        for i, name in enumerate(disturbance):
            err = m["observers"][name]["estimate_error_rms"]
            _line(ax, tr.time, tr.estimate[name], lw=0.6, color=f"C{i + 5}", alpha=0.8,
                  label=f"d_hat {name}: error rms {err:.3g} N m")  # fmt: skip
        _window_ylim(ax, result, tr.friction, *(tr.estimate[n] for n in disturbance))
        ax.set_ylabel("torque (N m)")
        ax.set_title("Disturbance estimates against the applied (signed) friction torque", fontsize=10)

    ax = axes["angle"]
    window = tr.time >= result.scenario.metrics_start - 1e-12
    mean = float(np.mean(tr.angle[window])) if window.any() else 0.0
    _line(ax, tr.time, (tr.angle - mean) * MRAD, lw=0.7, color="C0", label="turret azimuth - window mean")
    _window_ylim(ax, result, (tr.angle - mean) * MRAD)
    ax.set_ylabel("angle (mrad)")
    angle = m["angle_rms"]
    walk = m["gyro_noise_angle_rms"]
    title = f"Pointing angle: angle_rms {angle * MRAD:.3g} mrad" if angle is not None else "Pointing angle"
    if walk:
        title += f" (integrated gyro noise alone: {walk * MRAD:.3g} mrad)"
    ax.set_title(title, fontsize=10)

    ax = axes["torque"]
    above = []
    if result.scenario.compensation.observer:
        above.append((tr.control_compensation, {"color": "C2", "label": _compensation_label(result)}))
    feedback = [(tr.control_feedback, {"color": "C1", "label": "u_f (feedback)"})]
    _window_ylim(ax, result, *_torque_lines(ax, tr.time, tr.control, feedback, above))
    ax.set_ylabel("torque (N m)")
    ax.set_xlabel("time (s)")
    ax.set_title("Control torque", fontsize=10)
    for ax in axes.values():
        _finish(ax, result)
    fig.suptitle(result.scenario.title, fontsize=12)
    return fig


def draw_vehicle_summary(result: RunResult) -> Figure:
    """A two-axis run: line-of-sight error; per axis its inertial rate, its base's rate and its torques and
    friction, each in a panel of its own (a stabilized rate and the base rate it rejects differ by the
    isolation: on one scale the first is a flat line); the hull's rates. Each panel's y scale is set from
    the metrics window's data (:func:`_window_ylim`)."""
    from .metrics import bore_angles

    tr, m = result.trace, result.metrics
    names = list(tr.axes)
    count = 2 + 3 * len(names)
    fig = Figure(figsize=(13, 2.1 * count + 0.6), layout="constrained")
    axes = fig.subplots(count, 1, sharex=True)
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
    _window_ylim(ax, result, traverse * MRAD, elevation * MRAD)
    ax.set_ylabel("LOS error (mrad)")
    ax.set_title(f"Line of sight from its direction at the window's start: {num(los['std_mrad'])} mrad 1-sigma "
                 f"(root-sum-square of both; peak {num(los['peak_mrad'])} mrad)", fontsize=10)  # fmt: skip
    for i, name in enumerate(names):
        a, am = tr.axes[name], m["axes"][name]
        ax = axes[1 + 3 * i]
        _line(ax, tr.time, a.rate * MRAD, lw=0.7, color="C0", label="v (inertial rate about the axis)")
        _window_ylim(ax, result, a.rate * MRAD)
        iso = am["isolation_db"]
        ax.set_title(f"{name}: rate_rms {am['rate_rms'] * MRAD:.3g} mrad/s, isolation "
                     f"{iso:.1f} dB" if iso is not None else name, fontsize=10)  # fmt: skip
        ax.set_ylabel("rate (mrad/s)")
        ax = axes[2 + 3 * i]
        _line(ax, tr.time, a.hull_rate * MRAD, lw=0.7, color="C1", label="v_d (its base's rate)")
        _window_ylim(ax, result, a.hull_rate * MRAD)
        base = float(np.sqrt(np.mean(a.hull_rate[window] ** 2))) if window.any() else float("nan")
        ax.set_title(f"{name}: its base's rate v_d, rms {base * MRAD:.3g} mrad/s over the window (own scale)",
                     fontsize=10)  # fmt: skip
        ax.set_ylabel("base rate (mrad/s)")
        ax = axes[3 + 3 * i]
        above = [(a.control_compensation, {"color": "C2", "label": "compensation"}),
                 (a.friction, {"color": "k", "label": "friction Fr(v_r)"})]  # fmt: skip
        _window_ylim(ax, result, *_torque_lines(ax, tr.time, a.control, [], above))
        ax.set_ylabel("torque (N m)")
        ax.set_title(f"{name}: torques (control_rms {am['control_rms']:.3g} N m)", fontsize=10)
    ax = axes[-1]
    first = tr.axes[names[0]]
    _line(ax, tr.time, first.hull_rate * MRAD, lw=0.7, color="C1", label="yaw")
    _line(ax, tr.time, v["hull_pitch_rate"] * MRAD, lw=0.7, color="C2", label="pitch")
    _line(ax, tr.time, v["hull_roll_rate"] * MRAD, lw=0.7, color="C4", label="roll")
    _window_ylim(ax, result, first.hull_rate * MRAD, v["hull_pitch_rate"] * MRAD, v["hull_roll_rate"] * MRAD)
    ax.set_ylabel("hull rate (mrad/s)")
    ax.set_xlabel("time (s)")
    hull = m["hull"]
    ax.set_title(f"Hull: pitch {hull['pitch_rate_rms'] * MRAD:.3g}, roll {hull['roll_rate_rms'] * MRAD:.3g} mrad/s "
                 f"rms; bounce acceleration {hull['bounce_acceleration_rms']:.3g} m/s^2 rms", fontsize=10)  # fmt: skip
    for ax in axes:
        _finish(ax, result)
    fig.suptitle(result.scenario.title, fontsize=12)
    return fig


def summary_figure(result: RunResult) -> Figure:
    """The Figure of summary.png: :func:`draw_summary`, or :func:`draw_vehicle_summary` for two axes."""
    return draw_vehicle_summary(result) if len(result.trace.axes) > 1 else draw_summary(result)


def summary(result: RunResult, path: str | Path) -> Path:
    """summary.png of a run (see :func:`summary_figure`)."""
    return _save(summary_figure(result), path)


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
        handles = ax_c.get_legend_handles_labels()
        extra = twin.get_legend_handles_labels()
        ax_c.legend(handles[0] + extra[0], handles[1] + extra[1], loc="upper left", bbox_to_anchor=(1.08, 1.0),
                    fontsize=7, borderaxespad=0.0)  # fmt: skip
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
        _finish(ax, result)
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
    _legend_outside(ax_b)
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


MIN_PHASE_SPAN = 20.0
"""degrees: the least span of a Bode plot's phase axis."""


def draw_bode(
    frequencies: np.ndarray,
    measured: np.ndarray,
    line_frequencies: np.ndarray | None,
    predicted: np.ndarray | None,
    title: str,
    unit: str,
    markers: dict[str, float] | None = None,
    line_label: str = "linear prediction",
    scale: float = 1.0,
) -> Figure:
    """A Bode plot: magnitude (dB re 1 ``unit``; "" for a ratio) and phase (degrees) against frequency (Hz,
    log), the measured points over the predicted line (if any, labelled ``line_label``), with vertical lines
    at ``markers`` ({label: Hz}); the magnitudes times ``scale`` (the display unit's factor: 1e3 for a plant in
    mrad/s per N m, :mod:`turret_stab.units`), the legend below the panels."""
    fig = Figure(figsize=(8, 7.2), layout="constrained")
    ax_mag, ax_phase = fig.subplots(2, 1, sharex=True)
    measured = np.asarray(measured, dtype=complex) * scale
    predicted = None if predicted is None else np.asarray(predicted, dtype=complex) * scale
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
    ax_mag.set_ylabel(f"magnitude (dB re 1 {unit})" if unit else "magnitude (dB of the ratio)")
    ax_phase.set_ylabel("phase (degrees)")
    ax_phase.set_xlabel("frequency (Hz)")
    low, high = ax_phase.get_ylim()
    if high - low < MIN_PHASE_SPAN:  # a fraction of a degree would fill the panel and look like a large error
        middle = (low + high) / 2
        ax_phase.set_ylim(middle - MIN_PHASE_SPAN / 2, middle + MIN_PHASE_SPAN / 2)
    handles, labels = ax_mag.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", fontsize=8, ncols=min(2, len(labels)))
    ax_mag.set_title(title, fontsize=10)
    return fig


def bode(path: str | Path, *args, **kwargs) -> Path:
    """A Bode plot PNG (see :func:`draw_bode`)."""
    return _save(draw_bode(*args, **kwargs), path)
