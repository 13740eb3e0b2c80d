"""Figures and `turret-stab reproduce` (matplotlib warnings are errors in this suite)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import paper_run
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
