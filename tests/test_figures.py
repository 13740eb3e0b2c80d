"""Figures and `turret-stab reproduce` (matplotlib warnings are errors in this suite)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.image import imread

from turret_stab.cli import main

IMAGES = ["fig3.png", "fig4.png", "fig5.png", "comparison.png"]
RUNS = ["paper_fig3", "paper_fig3_noisefree", "paper_fig4", "paper_fig5"]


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
    for run in RUNS:
        _nontrivial(reproduced / run / "summary.png")
        assert (reproduced / run / "metrics.json").exists()


def test_reproduce_summary_ratio_is_the_ratio_of_the_runs(reproduced, capsys):
    summary = json.loads((reproduced / "summary.json").read_text())
    fig3 = json.loads((reproduced / "paper_fig3" / "metrics.json").read_text())
    fig5 = json.loads((reproduced / "paper_fig5" / "metrics.json").read_text())
    assert summary["improvement_ratio"] == pytest.approx(fig3["rate_rms"] / fig5["rate_rms"], rel=1e-12)
    assert summary["rate_rms"]["fig5"] == fig5["rate_rms"]
    assert set(summary["observers_fig4"]) == {"obs1", "obs2"}
    fig4 = json.loads((reproduced / "paper_fig4" / "metrics.json").read_text())
    assert summary["observers_fig4"]["obs2"]["estimate_std"] == fig4["observers"]["obs2"]["estimate_std"]
    assert fig3["window"] == [0.3, 1.5]  # metrics_start scaled with the duration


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
    assert short_t is t[:500].base or np.array_equal(short_y, y[:500])
