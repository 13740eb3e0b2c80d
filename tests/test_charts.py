"""Study charts and tables that do not mislead (issue 25): each group's bars on a linear axis from zero, axes
labelled with units, readable ratio labels above the intervals, legends outside the data, the swept keys'
units, and a warning below 8 seeds. The rows are made here, with known numbers."""

from __future__ import annotations

import dataclasses
import io
from pathlib import Path

import numpy as np
import pytest
from conftest import SCENARIOS
from matplotlib.backends.backend_agg import FigureCanvasAgg

from turret_stab import load_scenario
from turret_stab.execution import ProgressLine
from turret_stab.stats import summarize
from turret_stab.study import Study, draw_bar_chart, format_table, load_study, run_study
from turret_stab.sweep import SweepAxis, draw_sweep, draw_sweep_map, key_unit
from turret_stab.tune import draw_history, draw_importance

OBSERVERS = {"feedback_alone": 1.0, "obs2": 1 / 1.8, "dob": 1.25}  # rate relative to feedback alone
LEVELS = {"noise_free": 2.0e-6, "20dB": 2.4e-4}  # rad/s: two orders of magnitude apart


def make_rows(seeds: int = 3, deterministic: bool = False, reference: bool = True) -> list[dict]:
    """Rows as run_study makes them: feedback alone, observer 2 and the DOB at two noise levels, rate_rms
    and angle_rms (rad/s, rad) over ``seeds`` seeds, with their paired ratios to feedback alone."""
    rng = np.random.default_rng(0)
    rows = []
    for noise, level in LEVELS.items():
        ref = level * (1 + 0.05 * rng.standard_normal(seeds))
        for obs, gain in OBSERVERS.items():
            rate = ref if obs == "feedback_alone" else ref * gain * (1 + 0.03 * rng.standard_normal(seeds))
            angle = 0.3 * rate
            runs = [{"seed": s + 1, "metrics": {"window_s": [0.1, 0.5], "rate_rms": float(r), "angle_rms": float(a)}}
                    for s, (r, a) in enumerate(zip(rate, angle, strict=True))]  # fmt: skip
            row = {"variant": f"{obs}-{noise}", "levels": {"observer": obs, "noise": noise}, "overrides": {},
                   "deterministic": deterministic, "runs": runs, "failures": [],
                   "summary": {"rate_rms": summarize(rate, positive=True).as_dict(),
                               "angle_rms": summarize(angle, positive=True).as_dict()}}  # fmt: skip
            if reference:
                row["vs_reference"] = {"rate_rms": summarize(ref / rate, positive=True).as_dict(),
                                       "angle_rms": summarize(0.3 * ref / angle, positive=True).as_dict()}  # fmt: skip
            rows.append(row)
    return rows


def make_study(seeds: int = 3, reference: str = "feedback_alone") -> Study:
    return Study("charts", Path("base.toml"), [], ["observer", "noise"], reference, seeds=seeds)


def drawn(fig):
    FigureCanvasAgg(fig).draw()
    return fig


def cell(rows: list[dict], observer: str, noise: str) -> dict:
    return next(r for r in rows if r["levels"] == {"observer": observer, "noise": noise})


def test_each_group_is_a_panel_of_its_own_linear_from_zero_and_its_bars_are_the_means_in_mrad_s():
    rows = make_rows()
    fig = drawn(draw_bar_chart(make_study(), rows, "rate_rms"))
    assert [ax.get_title() for ax in fig.axes] == [f"noise = {n}" for n in LEVELS]  # factor = level
    for ax, noise in zip(fig.axes, LEVELS, strict=True):
        assert ax.get_yscale() == "linear" and ax.get_ylim()[0] == 0.0  # a bar's height is its value
        cells = [cell(rows, obs, noise)["summary"]["rate_rms"] for obs in OBSERVERS]
        np.testing.assert_allclose([p.get_height() for p in ax.patches], [c["mean"] * 1e3 for c in cells], rtol=1e-12)
        (bars,) = [c for c in ax.containers if c.__class__.__name__ == "ErrorbarContainer"]
        spans = [sorted(segment[:, 1]) for segment in bars.lines[2][0].get_segments()]
        np.testing.assert_allclose(spans, [[c["ci95_low"] * 1e3, c["ci95_high"] * 1e3] for c in cells], rtol=1e-12)
        top = max(c["ci95_high"] for c in cells) * 1e3
        assert ax.get_ylim()[1] < 1.5 * top  # its own scale: the noise-free bars (1e-3 mrad/s) are not squashed
    reference = [line for line in fig.axes[0].get_lines() if line.get_linestyle() == "--"]
    assert [line.get_ydata()[0] for line in reference] == [cell(rows, "feedback_alone", "noise_free")["summary"][
        "rate_rms"]["mean"] * 1e3]  # fmt: skip


def test_ratio_labels_are_horizontal_readable_and_above_their_intervals_and_each_other_apart():
    rows = make_rows()
    fig = drawn(draw_bar_chart(make_study(), rows, "rate_rms"))
    renderer = fig.canvas.get_renderer()
    for ax, noise in zip(fig.axes, LEVELS, strict=True):
        labels = ax.texts
        expected = [f"{cell(rows, obs, noise)['vs_reference']['rate_rms']['mean']:.2g}x" for obs in list(OBSERVERS)[1:]]
        assert [t.get_text() for t in labels] == expected  # the reference's own bar has none
        boxes = [t.get_window_extent(renderer) for t in labels]
        for t, box, obs in zip(labels, boxes, list(OBSERVERS)[1:], strict=True):
            assert t.get_rotation() == 0 and t.get_fontsize() >= 8
            high = cell(rows, obs, noise)["summary"]["rate_rms"]["ci95_high"] * 1e3
            x = list(OBSERVERS).index(obs)
            assert box.y0 >= ax.transData.transform((x, high))[1]  # above the interval's cap
            assert abs((box.x0 + box.x1) / 2 - ax.transData.transform((x, high))[0]) < 1.0  # over its bar
            assert ax.bbox.contains(box.x0, box.y1) and ax.bbox.contains(box.x1, box.y1)  # inside the panel
        assert boxes[0].x1 < boxes[1].x0  # no two labels overlap


def test_every_panel_has_labelled_axes_with_units_and_the_legend_is_outside_every_panel():
    for metric, unit in (("rate_rms", "mrad/s"), ("angle_rms", "mrad")):
        rows = make_rows()
        fig = drawn(draw_bar_chart(make_study(), rows, metric))
        assert fig.axes[0].get_ylabel() == f"{metric} ({unit})"
        for ax in fig.axes:
            assert ax.get_xlabel() == "observer"
            assert [t.get_text() for t in ax.get_xticklabels()] == list(OBSERVERS)
            assert all(t.get_rotation() <= 30 and t.get_fontsize() >= 8 for t in ax.get_xticklabels())
        (legend,) = fig.legends
        box = legend.get_window_extent(fig.canvas.get_renderer())
        assert not any(box.overlaps(ax.bbox) for ax in fig.axes)
        assert box.x0 >= max(ax.bbox.x1 for ax in fig.axes)  # on the right
        texts = [t.get_text() for t in legend.get_texts()]
        assert texts == [*OBSERVERS, "feedback_alone (reference)"]
        np.testing.assert_allclose(
            [p.get_height() for p in fig.axes[1].patches],
            [cell(rows, obs, "20dB")["summary"][metric]["mean"] * 1e3 for obs in OBSERVERS], rtol=1e-12,
        )  # fmt: skip


def _table_rows(table: str) -> dict[str, list[str]]:
    return {line.split()[0]: line.split() for line in table.splitlines()[1:] if "-" in line.split()[0]}


def test_the_table_prints_mrad_s_and_mrad_and_without_a_reference_has_no_ratio_column():
    rows = make_rows()
    table = format_table(make_study(), rows)
    assert "rate_rms (mrad/s)" in table and "angle_rms (mrad)" in table
    for variant, tokens in _table_rows(table).items():
        row = next(r for r in rows if r["variant"] == variant)
        assert float(tokens[2]) == float(f"{row['summary']['rate_rms']['mean'] * 1e3:.3g}")
        assert float(tokens[5]) == float(f"{row['summary']['angle_rms']['mean'] * 1e3:.3g}")
        if not variant.startswith("feedback_alone"):
            r = row["vs_reference"]["rate_rms"]
            assert " ".join(tokens[8:11]) == f"{r['mean']:.3g}x [{r['ci95_low']:.3g}, {r['ci95_high']:.3g}]"
    plain = format_table(make_study(reference=""), make_rows(reference=False))
    assert "/ variant" not in plain and "(reference)" not in plain
    for line in plain.splitlines()[2:]:
        if not line.startswith("  warning"):
            assert "-" not in line.split()[1:] and len(line.split()) == 8, line  # variant, runs, 2 x (mean ± std)


def test_fewer_than_8_seeds_warn_in_the_table_and_on_the_chart_but_8_seeds_or_no_noise_do_not():
    note = "3 seeds per noisy variant: the 95% intervals are unreliable below 8 seeds"
    table = format_table(make_study(3), make_rows(3))
    assert table.splitlines()[-1].startswith(f"  warning: {note}")
    assert note in draw_bar_chart(make_study(3), make_rows(3), "rate_rms").get_supxlabel()
    assert "warning" not in format_table(make_study(8), make_rows(8))
    assert draw_bar_chart(make_study(8), make_rows(8), "rate_rms").get_supxlabel() == ""
    assert "warning" not in format_table(make_study(3), make_rows(3, deterministic=True))


def test_a_study_below_8_seeds_warns_on_the_progress_stream_before_its_runs():
    study = dataclasses.replace(load_study(SCENARIOS / "studies" / "paper_seeds.toml"), seeds=2)
    stream = io.StringIO()
    rows = run_study(study, duration=0.05, progress=ProgressLine(stream))
    lines = stream.getvalue().splitlines()
    assert lines[0] == ("turret-stab: warning: 2 seeds per noisy variant: the 95% intervals are unreliable below 8 "
                        "seeds (--seeds 8)")  # fmt: skip
    assert [len(r["runs"]) for r in rows] == [2, 2]


def test_a_swept_keys_unit_comes_from_its_parameters_metadata():
    one = load_scenario(SCENARIOS / "paper_fig5.toml")
    two = load_scenario(SCENARIOS / "two_axis_terrain.toml")
    assert key_unit(one, "observer.obs2.k1") == "1/s" and key_unit(one, "observer.obs2.k2") == "1/s^2"
    assert key_unit(one, "sensors.turret_gyro_noise") == "rad/s" and key_unit(one, "friction.coulomb") == "N m"
    assert key_unit(one, "duration") == "s" and key_unit(one, "sim.timestep") == "s"
    assert key_unit(two, "elevation.sensors.turret_gyro_noise") == "rad/s"
    assert key_unit(two, "azimuth.observer.obs2.k1") == "1/s" and key_unit(two, "hull.speed") == "m/s"
    for unknown in ("seed", "observer.obs9.k1", "sensors.nothing", "nothing.at.all", "controller.feedback"):
        assert key_unit(one, unknown) == "", unknown  # no field, or one without a unit


def test_sweep_charts_label_both_keys_with_their_units_start_from_zero_and_keep_the_legend_outside():
    axes = [SweepAxis("observer.obs2.k1", (45.0, 90.0, 180.0), log=True), SweepAxis("sensors.turret_gyro_noise",
            (0.0, 1e-3))]  # fmt: skip
    rows = [{"summary": {"rate_rms": summarize([1e-4 * (1 + i + j), 1.1e-4 * (1 + i + j)], positive=True).as_dict()}}
            for i in range(3) for j in range(2)]  # fmt: skip
    fig = drawn(draw_sweep(axes, rows, "rate_rms", "mrad/s", 1e3, "sw", ("1/s", "rad/s"), note="2 seeds"))
    ax = fig.axes[0]
    assert ax.get_xlabel() == "observer.obs2.k1 (1/s)" and ax.get_ylabel() == "rate_rms (mrad/s)"
    assert ax.get_ylim()[0] == 0.0
    legend = ax.get_legend()
    assert legend.get_title().get_text() == "sensors.turret_gyro_noise (rad/s)"
    assert not legend.get_window_extent(fig.canvas.get_renderer()).overlaps(ax.bbox)
    assert "2 seeds" in fig.get_supxlabel()
    heat = draw_sweep_map(axes, rows, "rate_rms", "mrad/s", 1e3, "sw", ("1/s", "rad/s"))
    assert heat.axes[0].get_xlabel() == "observer.obs2.k1 (1/s)"
    assert heat.axes[0].get_ylabel() == "sensors.turret_gyro_noise (rad/s)"
    assert heat.axes[1].get_ylabel() == "rate_rms (mrad/s)"  # the colour bar


def test_the_tuning_charts_label_their_axes_and_the_history_is_log_with_decades():
    trials = [{"number": i, "state": "complete", "value": v} for i, v in enumerate([3e-4, 1e-4, 2e-5, 5e-5])]
    doc = {"study": "t", "metric": "rate_rms", "trials": [*trials, {"number": 4, "state": "failed", "value": None}],
           "start": None}  # fmt: skip
    fig = drawn(draw_history(doc, "mrad/s", 1e3))
    ax = fig.axes[0]
    assert ax.get_xlabel() == "trial number" and ax.get_ylabel() == "rate_rms (mrad/s, log scale)"
    assert ax.get_yscale() == "log"
    decades = [t for t in ax.get_yticks() if ax.get_ylim()[0] <= t <= ax.get_ylim()[1]]
    assert len(decades) >= 2 and all(np.log10(t) == pytest.approx(round(np.log10(t))) for t in decades)
    assert not ax.get_legend().get_window_extent(fig.canvas.get_renderer()).overlaps(ax.bbox)
    imp = draw_importance({"observer.obs2.k1": 0.7, "observer.obs2.k2": 0.3}, "rate_rms").axes[0]
    assert imp.get_xlabel().startswith("importance for rate_rms") and imp.get_ylabel() == "searched key"


def test_an_exact_bar_has_no_interval_drawn_and_a_sweeps_keys_carry_their_units():
    """A noise-free variant's value is exact (its interval is the value): no cap drawn on it. In a sweep's bar
    chart the first key labels the x axis and the legend, the others title the panels, each with its unit."""
    rows = make_rows()
    for obs in OBSERVERS:
        r = cell(rows, obs, "noise_free")
        r["summary"]["rate_rms"] = summarize([r["summary"]["rate_rms"]["mean"]], exact=True).as_dict()
    fig = drawn(draw_bar_chart(make_study(), rows, "rate_rms"))
    quiet, noisy = fig.axes
    assert not [c for c in quiet.containers if c.__class__.__name__ == "ErrorbarContainer"]
    (caps,) = [c for c in noisy.containers if c.__class__.__name__ == "ErrorbarContainer"]
    assert len(caps.lines[2][0].get_segments()) == len(OBSERVERS)
    keys = ("observer.obs2.k1", "sensors.turret_gyro_noise")
    swept = []
    for k1 in ("45", "90"):
        for noise in ("0", "0.00162"):
            r = {**cell(make_rows(), "obs2", "20dB"), "variant": f"k1={k1}-n={noise}", "vs_reference": None}
            swept.append({**r, "levels": {keys[0]: k1, keys[1]: noise}})
    study = Study("sw", Path("base.toml"), [], list(keys), "", seeds=3)
    fig = drawn(draw_bar_chart(study, swept, "rate_rms", {keys[0]: "1/s", keys[1]: "rad/s"}))
    assert [ax.get_title() for ax in fig.axes] == ["sensors.turret_gyro_noise = 0 rad/s",
                                                   "sensors.turret_gyro_noise = 0.00162 rad/s"]  # fmt: skip
    assert all(ax.get_xlabel() == "observer.obs2.k1 (1/s)" for ax in fig.axes)
    assert fig.legends[0].get_title().get_text() == "observer.obs2.k1 (1/s)"
    assert "label:" not in fig.get_suptitle()  # no reference: no ratio labels to explain
    title = drawn(draw_bar_chart(make_study(), make_rows(), "rate_rms")).get_suptitle()
    assert "label: feedback_alone / bar, above 1 is better" in title


def test_a_bode_plant_is_drawn_in_mrad_s_per_n_m_with_a_phase_axis_of_20_degrees_at_least():
    """A rigid 1 kg m^2 plant 1 / (J j w): at 1 and 10 Hz, 20 log10(1000 / (2 pi f)) dB re 1 mrad/s per N m
    (44.04 and 24.04 dB), phase -90 degrees; the legend below the panels."""
    from turret_stab.figures import MIN_PHASE_SPAN, draw_bode

    f = np.array([1.0, 10.0])
    plant = 1 / (1j * 2 * np.pi * f)  # rad/s per N m
    fig = drawn(draw_bode(f, plant, None, None, "rigid", "mrad/s per N m", scale=1e3))
    mag, phase = fig.axes
    (points,) = mag.get_lines()
    np.testing.assert_allclose(points.get_ydata(), [44.0364, 24.0364], atol=1e-4)
    assert mag.get_ylabel() == "magnitude (dB re 1 mrad/s per N m)"
    np.testing.assert_allclose(phase.get_lines()[0].get_ydata(), [-90.0, -90.0], atol=1e-9)
    low, high = phase.get_ylim()
    assert MIN_PHASE_SPAN == 20.0 and high - low == pytest.approx(20.0) and low < -90 < high
    box = fig.legends[0].get_window_extent(fig.canvas.get_renderer())
    assert not any(box.overlaps(ax.bbox) for ax in fig.axes)
    ratio = drawn(draw_bode(f, np.array([0.1, 0.01]), None, None, "isolation", ""))
    assert ratio.axes[0].get_ylabel() == "magnitude (dB of the ratio)"
    np.testing.assert_allclose(ratio.axes[0].get_lines()[0].get_ydata(), [-20.0, -40.0], atol=1e-9)


def test_the_response_table_prints_the_plant_in_db_re_1_mrad_s_per_n_m_and_the_csv_stays_si(tmp_path, capsys):
    import csv
    import math

    from turret_stab.cli import main

    out = tmp_path / "r"
    assert main(["response", str(SCENARIOS / "paper_fig3_noisefree.toml"), "--out", str(out), "--frequencies", "30",
                 "--only", "plant", "--no-figures", "--set", "friction.coulomb=0.0", "--set",
                 "friction.stribeck=0.0"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "plant dB re 1 mrad/s per N m (response.csv: rad/s per N m)" in printed
    assert "(base sine 50 mrad/s)" in printed  # the default 0.05 rad/s
    with open(out / "response.csv", newline="") as f:
        row = next(csv.DictReader(f))
    w = 2 * math.pi * 30.0
    assert float(row["plant_magnitude"]) == pytest.approx(1 / w, rel=2e-3)  # SI: the 1 kg m^2 turret's 1 / (J w)
    (line,) = [t for t in printed.splitlines() if t.split() and t.split()[0] == "30"]
    assert float(line.split()[1]) == pytest.approx(20 * math.log10(1e3 / w), abs=0.02)  # 14.47 dB
