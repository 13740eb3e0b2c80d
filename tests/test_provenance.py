"""Provenance in every output folder: scenario.toml (or study.toml and base.toml) resolved after every override,
read back and run again from another folder to the same bytes, and provenance.json checked against what the
command was given, the versions the interpreter has and the clock; the figures are titled with what changed."""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import platform
import shutil
import sys
import tomllib

import mujoco
import numpy as np
import pytest
from conftest import ROOT, SCENARIOS

import turret_stab
from turret_stab import figures, study
from turret_stab.cli import main

FAST = ["--no-recording"]


def numba_version() -> str | None:
    if "numba" in sys.modules and sys.modules["numba"] is None:  # switched off (conftest, under a mutation run)
        return None
    try:
        return importlib.metadata.version("numba")
    except importlib.metadata.PackageNotFoundError:
        return None


def versions() -> dict:
    return {"turret-stab": turret_stab.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__,
            "numba": numba_version(), "python": platform.python_version()}  # fmt: skip


def utc_now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC).replace(microsecond=0)


@pytest.fixture
def titles(monkeypatch) -> list[str]:
    """The suptitle (or the first axes' title) of every figure the package saves."""
    seen: list[str] = []

    def title_of(fig) -> str:
        return fig._suptitle.get_text() if fig._suptitle is not None else fig.axes[0].get_title()

    save, study_save = figures._save, study._save
    monkeypatch.setattr(figures, "_save", lambda fig, path: (seen.append(title_of(fig)), save(fig, path))[1])
    monkeypatch.setattr(study, "_save", lambda fig, path: (seen.append(title_of(fig)), study_save(fig, path))[1])
    return seen


def test_a_run_records_its_scenario_after_every_override_and_it_runs_again_elsewhere_to_the_same_bytes(
    tmp_path, monkeypatch, capsys, titles
):
    """A user's scenario with its MJCF beside it (a relative path), overridden by --set, --seed, --duration and
    --backend, run without a recording: scenario.toml holds every value as it ran (the window start as
    --duration scaled it: 2 s of a 10 s run at 0.2 s is 0.04 s), the MJCF as an absolute path; run from
    another folder it gives metrics.json byte for byte. provenance.json says what was run, on what, when."""
    src = tmp_path / "src"
    src.mkdir()
    shutil.copy(ROOT / "mjcf" / "turret_azimuth.xml", src / "mine.xml")
    text = (SCENARIOS / "paper_fig5.toml").read_text().replace("[sim]\n", '[sim]\nmodel = "mine.xml"\n', 1)
    (src / "mine.toml").write_text(text)
    monkeypatch.chdir(src)
    argv = ["run", "mine.toml", "--out", "../out", "--set", "sensors.turret_gyro_noise=0.002", "--set",
            "compensation.observer=obs2", "--seed", "5", "--duration", "0.2", "--backend", "python", *FAST]  # fmt: skip
    before = utc_now()
    assert main(argv) == 0
    after = utc_now()
    out = tmp_path / "out"
    wrote = next(line for line in capsys.readouterr().out.splitlines() if "; wrote " in line)
    assert wrote.endswith("wrote metrics.json, summary.png, scenario.toml, provenance.json in ../out")
    doc = tomllib.loads((out / "scenario.toml").read_text())
    assert doc["sim"]["model"] == str(src / "mine.xml")
    assert (doc["seed"], doc["duration"], doc["metrics_start"]) == (5, 0.2, 2.0 * 0.2 / 10.0)
    assert doc["sensors"]["turret_gyro_noise"] == 0.002 and doc["sim"]["backend"] == "python"
    assert doc["name"] == "paper-fig5" and doc["observer"][1]["name"] == "obs2"  # the rest as in the file
    metrics = json.loads((out / "metrics.json").read_text())
    record = json.loads((out / "provenance.json").read_text())
    assert record["command"] == ["turret-stab", *argv]
    assert record["options"] == {"set": {"sensors.turret_gyro_noise": 0.002, "compensation.observer": "obs2"},
                                 "seed": 5, "duration": 0.2, "backend": "python", "plugin": []}  # fmt: skip
    assert record["changed"] == {"sensors.turret_gyro_noise": 0.002, "seed": 5, "sim.backend": "python",
                                 "duration": 0.2, "metrics_start": 0.04}  # the observer was obs2 already  # fmt: skip
    assert (record["seed"], record["duration_s"], record["window_s"]) == (5, 0.2, [0.04, 0.2]) == (
        5, 0.2, metrics["window_s"])  # fmt: skip
    assert record["backend"] == metrics["backend"] == "python"
    assert record["versions"] == versions()
    assert record["scenario"] == "paper-fig5" and record["source"] == str(src / "mine.toml")
    started = datetime.datetime.fromisoformat(record["started_utc"])
    assert before <= started <= after and started.tzinfo == datetime.UTC
    assert 0.0 < record["wall_s"] <= (after - before).total_seconds() + 1.0
    assert titles == ["paper-fig5 (sensors.turret_gyro_noise=0.002, seed=5, sim.backend=python, duration=0.2, "
                      "metrics_start=0.04)"]  # fmt: skip

    # provenance.json read back: its source with the overrides it names gives the same metrics
    again = turret_stab.load_scenario(record["source"], record["changed"])
    assert json.loads(json.dumps(turret_stab.run(again).metrics)) == metrics

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    (src / "mine.toml").unlink()  # the record stands alone
    assert main(["run", str(out / "scenario.toml"), "--out", "again", "--no-figures", *FAST]) == 0
    assert (elsewhere / "again" / "metrics.json").read_bytes() == (out / "metrics.json").read_bytes()
    assert json.loads((elsewhere / "again" / "provenance.json").read_text())["changed"] == {}


def test_the_issues_terrain_run_names_its_road_in_the_folder_and_the_title(tmp_path, monkeypatch, titles):
    """``run two_axis_terrain --set hull.road_class=D --set hull.speed=15``: the folder names the road, the speed,
    the seed, the duration and the window; an override that changes nothing (tracks) is not in the title."""
    monkeypatch.chdir(tmp_path)
    assert main(["run", "two_axis_terrain", "--out", "o", "--set", "hull.road_class=D", "--set", "hull.speed=15",
                 "--set", "hull.tracks=independent", "--duration", "0.2", *FAST]) == 0  # fmt: skip
    doc = tomllib.loads((tmp_path / "o" / "scenario.toml").read_text())
    assert (doc["hull"]["road_class"], doc["hull"]["speed"], doc["duration"]) == ("D", 15, 0.2)
    record = json.loads((tmp_path / "o" / "provenance.json").read_text())
    file = tomllib.loads((SCENARIOS / "two_axis_terrain.toml").read_text())
    assert (record["seed"], record["duration_s"]) == (file["seed"], 0.2)
    assert record["window_s"] == json.loads((tmp_path / "o" / "metrics.json").read_text())["window_s"]
    start = file["metrics_start"] * 0.2 / file["duration"]  # the file's window starts after 0.2 s: scaled
    assert titles == [f"two-axis-terrain (hull.road_class=D, hull.speed=15, duration=0.2, metrics_start={start:g})"]


def test_reproduce_records_each_run_and_each_reruns_to_the_same_bytes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["reproduce", "--out", "r", "--duration", "0.05", "--no-recording", "--backend", "python"]) == 0
    for stem in ("paper_fig3", "paper_fig3_noisefree", "paper_fig4", "paper_fig5", "paper_fig5_noisefree"):
        folder = tmp_path / "r" / stem
        doc = tomllib.loads((folder / "scenario.toml").read_text())
        assert doc["duration"] == 0.05 and doc["sim"]["backend"] == "python", stem
        record = json.loads((folder / "provenance.json").read_text())
        assert record["command"][:2] == ["turret-stab", "reproduce"] and record["duration_s"] == 0.05
    assert main(["run", "r/paper_fig4/scenario.toml", "--out", "again", "--no-figures", *FAST]) == 0
    assert (tmp_path / "again" / "metrics.json").read_bytes() == (
        tmp_path / "r" / "paper_fig4" / "metrics.json"
    ).read_bytes()


def test_a_study_records_study_and_base_and_they_run_again_to_the_same_results(tmp_path, monkeypatch, titles):
    """``compare paper_seeds --seeds 2 --duration 0.05``: study.toml keeps the seeds and the duration and names
    base.toml, the base made portable; compared again from another folder it gives results.csv and runs.csv byte
    for byte. The charts are titled with what the options changed."""
    monkeypatch.chdir(tmp_path)
    assert main(["compare", "paper_seeds", "--out", "s", "--seeds", "2", "--duration", "0.05", "--jobs", "1"]) == 0
    doc = tomllib.loads((tmp_path / "s" / "study.toml").read_text())
    assert (doc["base"], doc["seeds"], doc["duration"]) == ("base.toml", 2, 0.05)
    assert [v["name"] for v in doc["variant"]] == ["feedback_alone", "fig5"]
    base = tomllib.loads((tmp_path / "s" / "base.toml").read_text())
    assert base == tomllib.loads((SCENARIOS / "paper_fig5.toml").read_text())  # nothing in it is relative
    record = json.loads((tmp_path / "s" / "provenance.json").read_text())
    results = json.loads((tmp_path / "s" / "results.json").read_text())
    backends = {r["metrics"]["backend"] for row in results["rows"] for r in row["runs"]}
    assert (record["seeds"], record["duration_s"], record["window_s"]) == (2, 0.05, results["window_s"])
    batch = "mujoco.batch on 1 thread(s) in this process" if numba_version() else "1 local worker(s)"  # auto: no numba
    assert record["backend"] == sorted(backends) and record["executor"] == batch
    assert record["versions"] == versions() and record["study"] == "paper-seeds"
    assert titles[0].startswith("paper-seeds (seeds=2, duration=0.05): los") or titles[0].startswith(
        "paper-seeds (seeds=2, duration=0.05): rate_rms")  # fmt: skip
    assert all(t.startswith("paper-seeds (seeds=2, duration=0.05): ") for t in titles) and len(titles) == 2

    (tmp_path / "other").mkdir()
    monkeypatch.chdir(tmp_path / "other")
    assert main(["compare", str(tmp_path / "s" / "study.toml"), "--out", "again", "--jobs", "1"]) == 0
    for name in ("results.csv", "runs.csv"):
        assert (tmp_path / "other" / "again" / name).read_bytes() == (tmp_path / "s" / name).read_bytes(), name
    assert titles[-1].startswith("paper-seeds: ")  # the record's own values change nothing of it


def test_a_response_records_its_scenario_and_measures_again_from_it_to_the_same_points(tmp_path, monkeypatch,
                                                                                       capsys, titles):  # fmt: skip
    """``turret-stab response`` with --set, --seed and a log-spaced sweep: scenario.toml holds the overrides,
    provenance.json the axis, the frequencies and each run's duration and window, and the command it gives
    (``again``), run from another folder on that scenario.toml, measures the same response.json byte for byte."""
    monkeypatch.chdir(tmp_path)
    argv = ["response", "paper_fig3", "--out", "r", "--only", "plant", "--from", "8", "--to", "20", "--points", "2",
            "--set", "sensors.turret_gyro_noise=0.001", "--set", "friction.coulomb=0.04", "--seed", "3"]  # fmt: skip
    before = utc_now()
    assert main(argv) == 0
    after = utc_now()
    assert "response.json, plant.png, scenario.toml, provenance.json in r" in capsys.readouterr().out
    assert titles == ["paper-fig3 (sensors.turret_gyro_noise=0.001, friction.coulomb=0.04, seed=3), azimuth: plant, "
                      "motor torque to measured rate (loop open)"]  # fmt: skip
    doc = tomllib.loads((tmp_path / "r" / "scenario.toml").read_text())
    assert (doc["sensors"]["turret_gyro_noise"], doc["friction"]["coulomb"], doc["seed"]) == (0.001, 0.04, 3)
    record = json.loads((tmp_path / "r" / "provenance.json").read_text())
    measured = json.loads((tmp_path / "r" / "response.json").read_text())
    assert record["command"] == ["turret-stab", *argv] and record["seed"] == 3
    assert record["changed"] == {"sensors.turret_gyro_noise": 0.001, "friction.coulomb": 0.04, "seed": 3}
    assert record["frequencies_hz"] == [p["frequency_hz"] for p in measured["points"]] == [8.0, 20.0]
    assert record["axis"] == "azimuth" and record["backend"] == measured["backend"]
    settle, window = measured["settle_s"]["plant"], measured["window_s"]["plant"]
    assert record["window_s"] == {"plant": [[a, a + b] for a, b in zip(settle, window, strict=True)]}
    assert record["duration_s"] == {"plant": [a + b for a, b in zip(settle, window, strict=True)]}
    assert record["versions"] == versions()
    assert before <= datetime.datetime.fromisoformat(record["started_utc"]) <= after
    assert record["again"][:3] == ["turret-stab", "response", "scenario.toml"]

    shutil.copy(tmp_path / "r" / "scenario.toml", tmp_path / "elsewhere.toml")
    (tmp_path / "other").mkdir()
    monkeypatch.chdir(tmp_path / "other")
    assert main([*record["again"][1:2], str(tmp_path / "elsewhere.toml"), *record["again"][3:], "--out", "again",
                 "--no-figures"]) == 0  # fmt: skip
    assert (tmp_path / "other" / "again" / "response.json").read_bytes() == (
        tmp_path / "r" / "response.json"
    ).read_bytes()
