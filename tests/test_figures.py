"""Figures and `turret-stab reproduce` (matplotlib warnings are errors in this suite)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SCENARIOS, paper_run
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.image import imread

from turret_stab import figures, load_scenario, run
from turret_stab.cli import main

IMAGES = ["fig3.png", "fig4.png", "fig5.png", "comparison.png"]
RUNS = ["paper_fig3", "paper_fig3_noisefree", "paper_fig4", "paper_fig5", "paper_fig5_noisefree"]


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    assert main(["reproduce", "--out", str(out), "--duration", "1.5", "--no-recording"]) == 0
    return out


def _nontrivial(path):
    pixels = imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 300 and pixels.shape[1] > 600
    assert np.var(pixels) > 1e-3


def test_reproduce_writes_the_paper_figures(reproduced):
    for name in IMAGES:
        _nontrivial(reproduced / name)
    for folder in RUNS:
        _nontrivial(reproduced / folder / "summary.png")
        assert (reproduced / folder / "metrics.json").exists()


def test_reproduce_summary_ratio_is_the_ratio_of_the_runs(reproduced, capsys):
    summary = json.loads((reproduced / "summary.json").read_text())
    fig3 = json.loads((reproduced / "paper_fig3" / "metrics.json").read_text())
    fig5 = json.loads((reproduced / "paper_fig5" / "metrics.json").read_text())
    assert summary["improvement_ratio"] == pytest.approx(fig3["rate_rms"] / fig5["rate_rms"], rel=1e-12)
    fig3_nf = json.loads((reproduced / "paper_fig3_noisefree" / "metrics.json").read_text())
    fig5_nf = json.loads((reproduced / "paper_fig5_noisefree" / "metrics.json").read_text())
    assert summary["improvement_ratio_noise_free"] == pytest.approx(
        fig3_nf["rate_rms"] / fig5_nf["rate_rms"], rel=1e-12
    )
    assert summary["rate_rms"]["fig5"] == fig5["rate_rms"]
    assert set(summary["observers_fig4"]) == {"obs1", "obs2"}
    fig4 = json.loads((reproduced / "paper_fig4" / "metrics.json").read_text())
    assert summary["observers_fig4"]["obs2"]["estimate_std"] == fig4["observers"]["obs2"]["estimate_std"]
    assert fig3["window_s"] == [0.3, 1.5]  # metrics_start scaled with the duration
    from turret_stab.reproduce import format_summary

    assert summary["coulomb_level"] == 0.05  # Eq. 22's f_r
    table = format_summary(summary)
    (line,) = [t for t in table.splitlines() if t.split()[0] == "fig5"]
    assert "rate_rms (mrad/s)" in table and float(line.split()[-1]) == pytest.approx(fig5["rate_rms"] * 1e3, rel=5e-3)
    assert "(true Coulomb level 0.05 N m)" in table


def test_reproduce_rejects_a_bad_duration(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--out", str(tmp_path), "--duration", "-1"])
    assert exc.value.code == 2
    assert "positive" in capsys.readouterr().err


def test_envelope_keeps_every_extreme_in_time_order_with_bounded_points():
    from turret_stab.figures import envelope

    t = np.arange(1_000_003) * 1e-4
    y = np.sin(t)
    y[123_457], y[777_777] = 5.0, -7.0
    et, ey = envelope(t, y, buckets=1000)
    assert len(et) <= 2 * 1000 + 1000
    assert ey.max() == 5.0 and ey.min() == -7.0
    assert np.all(np.diff(et) >= 0)
    short_t, short_y = envelope(t[:500], y[:500], buckets=1000)
    assert np.array_equal(short_t, t[:500]) and np.array_equal(short_y, y[:500])  # short series unchanged


# --- what the figures show (their artists, not their pixels) --------------------------------------


def labels(ax) -> list[str]:
    return [line.get_label() for line in ax.get_lines()]


def test_every_time_panel_labels_the_metrics_window():
    fig = figures.draw_summary(paper_run("paper_fig5"))
    for ax in fig.axes:
        assert figures.WINDOW_LABEL in ax.get_legend_handles_labels()[1], ax.get_title()
    for ax in figures.draw_fig4(paper_run("paper_fig4")).axes:
        assert figures.WINDOW_LABEL in ax.get_legend_handles_labels()[1]


def test_fig3_marks_crossings_in_both_panels_and_zooms_on_a_reversal_with_its_lag():
    fig = figures.draw_fig3(paper_run("paper_fig3"), paper_run("paper_fig3_noisefree"))
    ax_a, ax_b, ax_c = fig.axes[:3]
    for ax in (ax_a, ax_b):
        assert "zero crossings of v_r" in labels(ax)
    assert any(label.startswith("v (true rate), noisy v_m fed back") for label in labels(ax_a))
    assert any(label.startswith("v, noise-free run") for label in labels(ax_a))
    lag_ms = float(ax_c.get_title().split(" by ")[1].split(" ms")[0])
    assert 3.0 < lag_ms < 10.0  # claim C1: about 6 ms
    lo, hi = ax_c.get_xlim()
    assert hi - lo < 0.1  # a zoom, not the whole run


def test_fig4_holds_the_full_range_of_observer_1_and_draws_its_structure():
    result = paper_run("paper_fig4")
    fig = figures.draw_fig4(result)
    est = result.trace.estimate["obs1"]
    low, high = fig.axes[0].get_ylim()
    assert low <= est.min() and est.max() <= high  # nothing clipped
    assert fig.axes[1].get_ylim() == (low, high)  # observer 2 on the same scale ...
    obs2 = result.trace.estimate["obs2"][result.trace.time >= result.scenario.metrics_start]
    low3, high3 = fig.axes[2].get_ylim()
    assert low3 <= obs2.min() and obs2.max() <= high3 and high3 - low3 < 0.2 * (high - low)  # ... and on its own
    assert any("moving average" in label for label in labels(fig.axes[0]))
    assert "zero crossings of v_r (each steps the estimate)" in labels(fig.axes[0])


def test_fig5_b_draws_v_m_v_and_v_hat():
    fig = figures.draw_fig5(paper_run("paper_fig5"))
    names = labels(fig.axes[1])
    assert len(names) == 3
    assert [n.split(",")[0].split(" ")[0] for n in names] == ["v_m", "v", "v_hat"]


def test_summary_has_only_the_panels_the_run_needs():
    no_observer = figures.draw_summary(paper_run("paper_fig3"))  # paper_fig3 has no observer
    titles = [ax.get_title() for ax in no_observer.axes]
    assert not any("estimate" in t for t in titles)
    assert any(t.startswith("Pointing angle") for t in titles)
    dob = load_scenario("paper_fig5_noisefree", {"observer": [{"name": "dob", "kind": "dob", "bandwidth": 200.0}],
                        "compensation.observer": "dob"}, duration=0.5)  # fmt: skip
    fig = figures.draw_summary(run(dob))
    titles = [ax.get_title() for ax in fig.axes]
    assert "Disturbance estimates against the applied (signed) friction torque" in titles
    assert not any(t == "Coulomb friction estimates" for t in titles)
    torque = fig.axes[-1]
    assert "compensation d_hat (dob, dob)" in labels(torque)


# --- summary.png a person reads (issue 25) ----------------------------------------------------------


@pytest.fixture(scope="module")
def two_axis_result():
    """2 s of the shipped two-axis terrain run (its metrics window from 0.4 s; the road fully in after 1 s: a
    shorter run sees only the ramp's first metres, whose motion depends on the seed's road)."""
    return run(load_scenario(SCENARIOS / "two_axis_terrain.toml", duration=2.0))


def _series(ax) -> list:
    """The panel's data lines (not the axvline / axhline markers)."""
    return [line for line in ax.get_lines() if len(line.get_xdata()) > 2]


def _levels(ax) -> list[float]:
    """The y of the panel's horizontal reference lines (axhline: x from 0 to 1 in axes coordinates)."""
    return [line.get_ydata()[0] for line in ax.get_lines() if list(line.get_xdata()) == [0, 1]]


def _drawn(fig):
    FigureCanvasAgg(fig).draw()
    return fig


@pytest.mark.parametrize("which", ["one", "two"])
def test_each_summary_panel_has_its_own_y_scale_set_from_the_windows_data(which, two_axis_result):
    """The y-limits hold every value of the window (nothing of the metrics is clipped) and no more than the
    documented margins: the start-up's transients do not squash the window's data."""
    result = paper_run("paper_fig5") if which == "one" else two_axis_result
    fig = figures.summary_figure(result)
    start = result.scenario.metrics_start
    assert start > 0
    for ax in fig.axes:
        values = [np.asarray(line.get_ydata())[np.asarray(line.get_xdata()) >= start - 1e-12] for line in _series(ax)]
        values = np.concatenate([*values, _levels(ax)])
        values = values[np.isfinite(values)]
        low, high = ax.get_ylim()
        assert low <= values.min() and values.max() <= high, ax.get_title()
        span = values.max() - values.min()
        assert high - low <= (1 + 2 * figures.Y_PAD) * span * (1 + 1e-9), ax.get_title()


def test_the_two_axis_summary_draws_each_axiss_rate_and_its_base_rate_on_scales_of_their_own(two_axis_result):
    """The issue: the stabilized rate was a flat line under the base rate on one scale."""
    result = two_axis_result
    fig = figures.summary_figure(result)
    window = result.trace.time >= result.scenario.metrics_start - 1e-12
    for name, a in result.trace.axes.items():
        (rate_ax,) = [ax for ax in fig.axes if "v (inertial rate about the axis)" in labels(ax)
                      and ax.get_title().startswith(name)]  # fmt: skip
        (base_ax,) = [ax for ax in fig.axes if "v_d (its base's rate)" in labels(ax)
                      and ax.get_title().startswith(name)]  # fmt: skip
        assert rate_ax is not base_ax and "v_d (its base's rate)" not in labels(rate_ax)
        for ax, values in ((rate_ax, a.rate[window] * 1e3), (base_ax, a.hull_rate[window] * 1e3)):
            low, high = ax.get_ylim()
            assert low <= values.min() and values.max() <= high
            assert (values.max() - values.min()) / (high - low) > 0.8  # the data fills its own panel
    elevation = result.trace.axes["elevation"]
    assert np.ptp(elevation.rate[window]) < 0.5 * np.ptp(elevation.hull_rate[window])  # one scale would flatten it


@pytest.mark.parametrize("which", ["one", "two"])
def test_the_start_up_is_shaded_and_every_legend_is_outside_its_panel(which, two_axis_result):
    result = paper_run("paper_fig5") if which == "one" else two_axis_result
    fig = _drawn(figures.summary_figure(result))
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        (shade,) = [p for p in ax.patches if p.get_label() == figures.STARTUP_LABEL]
        x = ax.transData.inverted().transform(shade.get_verts())[:, 0]  # a Rectangle (matplotlib >= 3.9) or Polygon
        assert (x.min(), x.max()) == pytest.approx((result.trace.time[0], result.scenario.metrics_start))
        box = ax.get_legend().get_window_extent(renderer)
        assert not box.overlaps(ax.bbox) and box.x0 >= ax.bbox.x1, ax.get_title()


def test_the_paper_figures_legends_are_outside_their_panels():
    fig3 = figures.draw_fig3(paper_run("paper_fig3"), paper_run("paper_fig3_noisefree"))
    fig4 = figures.draw_fig4(paper_run("paper_fig4"))
    fig5 = figures.draw_fig5(paper_run("paper_fig5"))
    comparison = figures.draw_comparison(paper_run("paper_fig3"), paper_run("paper_fig5"))
    for fig in (fig3, fig4, fig5, comparison):
        _drawn(fig)
        for ax in fig.axes:
            if ax.get_legend() is not None:
                box = ax.get_legend().get_window_extent(fig.canvas.get_renderer())
                assert not any(box.overlaps(other.bbox) for other in fig.axes), ax.get_title()


def test_the_motor_torque_is_drawn_over_its_feedback_part_and_under_the_thin_lines(two_axis_result):
    """The issue: u hid under u_f. Drawn order (zorder) and transparency decide what shows."""
    fig = figures.summary_figure(paper_run("paper_fig5"))
    torque = fig.axes[-1]
    by = {line.get_label(): line for line in torque.get_lines()}
    u, u_f = by["u (motor)"], by["u_f (feedback)"]
    (comp,) = [line for label, line in by.items() if label.startswith("compensation")]
    assert u_f.get_zorder() < u.get_zorder() < comp.get_zorder()
    assert u_f.get_alpha() < 1 and u.get_alpha() < 1  # what is under shows through
    vehicle = figures.summary_figure(two_axis_result)
    panels = [ax for ax in vehicle.axes if any(label.startswith("u (motor)") for label in labels(ax))]
    assert len(panels) == 2
    for ax in panels:
        by = {line.get_label().split(":")[0]: line for line in ax.get_lines()}  # a chattering u: "u (motor): ..."
        u = max(by["u (motor)"].get_zorder(), by.get("u, mean over 10 ms", by["u (motor)"]).get_zorder())
        assert u < min(by["compensation"].get_zorder(), by["friction Fr(v_r)"].get_zorder())


def test_a_chattering_torque_is_a_light_band_off_scale_under_its_running_mean():
    """A bang-bang limit cycle at the torque limit (the shipped two-axis azimuth from 0.45 s: +-20000 N m
    sample by sample) fills a panel solid and squashes the friction under it. Made here: u alternates
    +-1000 N m every 1 ms sample over a slow 2 N m sine; the friction is a 1 N m square wave."""
    from matplotlib.figure import Figure

    time = np.arange(0.0, 2.0, 1e-3)
    sine = 2.0 * np.sin(2 * np.pi * time)
    u = sine + 1000.0 * np.where(np.arange(len(time)) % 2, 1.0, -1.0)
    friction = np.sign(np.sin(2 * np.pi * 3 * time))
    ax = Figure().subplots()
    scale = figures._torque_lines(ax, time, u, [], [(friction, {"color": "k", "label": "friction"})])
    by = {line.get_label().split(":")[0]: line for line in ax.get_lines()}
    band, mean = by["u (motor)"], by["u, mean over 10 ms"]
    jumps = int(np.sum(np.abs(np.diff(u)) >= 0.5 * np.ptp(u)))  # every step: 1999
    assert jumps == len(time) - 1 and f"{jumps} reversals (off scale)" in band.get_label()
    assert band.get_alpha() <= 0.25 and band.get_zorder() < mean.get_zorder() < by["friction"].get_zorder()
    # the running mean over 10 ms (11 samples, centred) by hand: the alternation averages to +-1000/11 at most
    by_hand = np.convolve(u, np.ones(11) / 11, mode="valid")
    np.testing.assert_allclose(mean.get_ydata()[5:-5], by_hand, rtol=1e-12, atol=1e-9)
    assert np.max(np.abs(by_hand - sine[5:-5])) <= 1000.0 / 11 + 0.01  # the sine bends 0.001 over 11 ms
    assert by["friction"].get_alpha() is None  # 6 reversals a second: drawn as it is
    assert all(np.max(np.abs(s)) < 200 for s in scale)  # the panel's scale: the mean and the friction, not +-1000


def test_the_coulomb_panel_shows_the_true_level_and_the_smooth_estimate_over_the_noisy_one():
    result = paper_run("paper_fig5")
    fig = figures.summary_figure(result)
    (ax,) = [ax for ax in fig.axes if ax.get_title() == "Coulomb friction estimates"]
    assert _levels(ax) == [0.05] and "true Coulomb level f_r = 0.05 N m" in labels(ax)
    by = {line.get_label().split(":")[0]: line for line in _series(ax)}
    assert by["f_hat obs2"].get_zorder() > by["f_hat obs1"].get_zorder()  # obs1's std is 13x obs2's
