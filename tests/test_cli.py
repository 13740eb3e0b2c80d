"""The command line as a new user meets it: shipped names, overrides, options, messages."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import SCENARIOS

import turret_stab
from turret_stab import load_scenario, run
from turret_stab.cli import main, parse_set

FAST = ["--no-recording", "--no-figures"]


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    """A working directory outside the repository."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_shipped_scenarios_run_by_name_from_anywhere_through_the_api(elsewhere):
    by_name = load_scenario("paper_fig3", duration=0.2)
    by_path = load_scenario("scenarios/paper_fig3.toml", duration=0.2)
    assert by_name.source == by_path.source == str(SCENARIOS / "paper_fig3.toml")
    assert run(by_name).metrics == run(by_path).metrics
    assert run("paper_fig3_noisefree").scenario.name == "paper-fig3-noisefree"


def test_a_path_that_exists_wins_over_a_shipped_name(elsewhere):
    (elsewhere / "paper_fig3.toml").write_text(
        (SCENARIOS / "paper_fig3.toml").read_text().replace('name = "paper-fig3"', 'name = "mine"')
    )
    assert load_scenario("paper_fig3.toml").name == "mine"
    assert load_scenario("paper_fig3").name == "paper-fig3"  # no such file here: the shipped one


def test_shipped_scenarios_and_studies_run_by_name_from_anywhere_through_the_cli(elsewhere, capsys):
    assert main(["run", "paper_fig5", "--out", "a", "--duration", "0.2", *FAST]) == 0
    assert json.loads((elsewhere / "a" / "metrics.json").read_text())["scenario"] == "paper-fig5"
    assert main(["compare", "paper_seeds", "--out", "b", "--duration", "0.2", "--seeds", "2", "--jobs", "1"]) == 0
    assert len(json.loads((elsewhere / "b" / "results.json").read_text())["rows"]) == 2
    assert ", 1 worker(s)" in capsys.readouterr().err  # --jobs 1: this process


def test_list_names_every_shipped_scenario_and_study_with_its_description(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    for path in [*SCENARIOS.glob("*.toml"), *(SCENARIOS / "studies").glob("*.toml")]:
        line = next(line for line in out.splitlines() if line.split()[:1] == [path.stem])
        assert len(line.split(maxsplit=1)[1]) > 20  # a description, not just the name


def test_run_takes_duration_seed_and_set_like_a_study_override(elsewhere, capsys):
    args = ["run", "paper_fig5", "--out", "o", "--duration", "2", "--seed", "7", *FAST]
    assert main([*args, "--set", "sensors.turret_gyro_noise=0.0", "--set", 'friction={kind="lugre"}']) == 0
    out = capsys.readouterr().out
    assert "--duration 2 s: metrics_start scaled with it, the run being shorter (0.4 s)" in out  # 2 s of 10, from 2 s
    metrics = json.loads((elsewhere / "o" / "metrics.json").read_text())
    expected = load_scenario(
        "paper_fig5", {"seed": 7, "sensors.turret_gyro_noise": 0.0, "friction": {"kind": "lugre"}}, duration=2.0
    )
    assert metrics == run(expected).metrics
    assert metrics["window_s"] == [0.4, 2.0] and metrics["gyro_noise_rms"] == 0.0


def test_a_shortened_run_that_still_reaches_metrics_start_keeps_it_and_says_so(elsewhere, capsys):
    """The transients before metrics_start (2 s in paper_fig5) take as long in a shorter run: 3 s of the 10 s
    run are measured from 2 s, not from 0.6 s."""
    assert main(["run", "paper_fig5", "--out", "o", "--duration", "3", *FAST]) == 0
    assert "--duration 3 s: metrics_start kept (2 s)" in capsys.readouterr().out
    assert json.loads((elsewhere / "o" / "metrics.json").read_text())["window_s"] == [2.0, 3.0]


@pytest.mark.parametrize(
    ("option", "words"),
    [
        ("sensors.turret_gyro_nois=0", "error: --set sensors.turret_gyro_nois=0: unknown key"),
        ("friction.coulomb=-1", "error: --set friction.coulomb=-1: out of range (got -1.0"),
        ("compensation.sign=measurd", "error: --set compensation.sign=measurd: unknown value (got 'measurd'"),
        ("compensation.sign=measurd", "did you mean 'measured'?"),
        ("novalue", "expected key=value"),
    ],
)
def test_set_is_validated_like_the_file(elsewhere, capsys, option, words):
    """A problem in a key --set changed names that --set, not the shipped file it was applied to."""
    assert main(["run", "paper_fig5", "--out", "o", "--set", option, *FAST]) == 2
    err = capsys.readouterr().err
    assert words in err
    assert "paper_fig5.toml" not in err
    assert not (elsewhere / "o").exists()


@pytest.mark.parametrize("table", ["friction", "azimuth.friction"])
def test_set_of_a_tables_kind_that_keeps_the_files_keys_says_to_replace_the_table_and_that_runs(
    elsewhere, capsys, table
):
    """``--set friction.kind=lugre`` keeps the file's other friction keys; those LuGre does not have (the file's
    keys less LuGre's fields) are one line that gives the table form, which then runs."""
    import dataclasses
    import re
    import tomllib

    from turret_stab.friction import LuGreFriction

    name = "two_axis_terrain" if "." in table else "paper_fig5"
    doc = tomllib.loads((SCENARIOS / f"{name}.toml").read_text())
    kept = doc["azimuth"]["friction"] if "." in table else doc["friction"]
    stale = [k for k in kept if k != "kind" and k not in {f.name for f in dataclasses.fields(LuGreFriction)}]
    assert stale  # the case this test is about
    assert main(["run", name, "--out", "o", "--set", f"{table}.kind=lugre", *FAST]) == 2
    err = capsys.readouterr().err
    assert err == (
        f"turret-stab: error: --set {table}.kind=lugre: keeps the file's other {table} keys ({', '.join(stale)}), "
        f"unknown to kind 'lugre': replace the whole table instead, --set '{table}={{kind=\"lugre\"}}' (its other "
        "keys inside the braces)\n"
    )
    suggested = re.search(r"--set '([^']*)'", err).group(1)
    assert main(["run", name, "--out", "o", "--set", suggested, "--duration", "0.02", *FAST]) == 0


@pytest.mark.parametrize(
    ("options", "line"),
    [
        (["--set", "observer.obs2.k1=-1"], "--set observer.obs2.k1=-1: out of range (got -1.0, expected > 0.0 1/s)"),
        (["--set", "observer.obs9.k1=1"], "--set observer.obs9.k1=1: no entry named 'obs9' (got obs1, obs2)"),
        (["--set", 'friction={kind="lugre", sigma0=-1}'], '--set friction={kind="lugre", sigma0=-1}: friction.sigma0: '
         "out of range (got -1.0, expected > 0.0 N m/rad)"),
        (["--duration", "1e9"], "--duration 1e+09: too many steps (got duration / timestep = 1e+13, expected at most "
         "1e+09: 1e+05 s at this timestep)"),
        (["--set", "sim.timestep=0.5", "--seed", "3"], f"{SCENARIOS / 'paper_fig5.toml'}: hull.frequency: above the "
         "Nyquist frequency of the timestep (got 7.1 Hz, expected < 1 Hz); given --set sim.timestep=0.5, --seed 3"),
    ],
)  # fmt: skip
def test_a_problem_an_option_caused_names_the_option(elsewhere, capsys, options, line):
    """An override's own key names its option; a problem elsewhere that the file alone does not have names the
    file and the options given."""
    assert main(["run", "paper_fig5", "--out", "o", *options, *FAST]) == 2
    assert capsys.readouterr().err == f"turret-stab: error: {line}\n"


def test_set_values_are_toml_and_bare_words_are_strings():
    assert parse_set(["a.b=1e-3", "c=lugre", "d=[1, 2]", 'e={kind="x"}', "f=true"]) == {
        "a.b": 1e-3, "c": "lugre", "d": [1, 2], "e": {"kind": "x"}, "f": True,
    }  # fmt: skip


def test_a_study_given_to_run_and_a_scenario_given_to_compare_name_the_right_command(capsys):
    assert main(["run", "paper_seeds", "--out", "x"]) == 2
    assert "run it with turret-stab compare paper_seeds" in capsys.readouterr().err
    assert main(["run", str(SCENARIOS / "studies" / "paper_seeds.toml"), "--out", "x"]) == 2
    assert "this is a study, not a scenario" in capsys.readouterr().err
    assert main(["compare", "paper_fig5", "--out", "x"]) == 2
    assert "run it with turret-stab run paper_fig5" in capsys.readouterr().err
    assert main(["compare", str(SCENARIOS / "paper_fig5.toml"), "--out", "x"]) == 2
    assert "this is a scenario, not a study" in capsys.readouterr().err


def test_value_typos_get_a_suggestion_and_key_lists_include_kind(tmp_path, capsys):
    text = (SCENARIOS / "paper_fig5.toml").read_text().replace('kind = "paper"', 'kind = "lugr"')
    (tmp_path / "typo.toml").write_text(text.replace('kind = "state"', 'kind = "state"\nk3 = 1.0'))
    assert main(["run", str(tmp_path / "typo.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "friction.kind: unknown kind (got 'lugr'" in err and "did you mean 'lugre'?" in err
    assert "observer[1].k3: unknown key (expected one of name, k1, k2, initial, kind)" in err


def test_a_toml_syntax_error_names_line_and_column(tmp_path, capsys):
    (tmp_path / "bad.toml").write_text('name = "x"\nduration = 1.0\nseed = = 3\n')
    assert main(["run", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "o")]) == 2
    assert "not valid TOML" in (err := capsys.readouterr().err) and "(at line 3, column 8)" in err


@pytest.mark.processes
def test_version_and_a_fast_help():
    proc = subprocess.run([sys.executable, "-m", "turret_stab", "--version"], capture_output=True, text=True)
    assert proc.stdout.strip() == f"turret-stab {turret_stab.__version__}"
    proc = subprocess.run([sys.executable, "-m", "turret_stab", "run", "--help"], capture_output=True, text=True)
    text = " ".join(proc.stdout.split())
    assert proc.returncode == 0 and "the metrics window keeps its start" in text
    assert "--allow-unstable" in text and "--set KEY=VALUE" in text
    modules = [sys.executable, "-c", "import sys, turret_stab.cli; print(sorted(sys.modules))"]
    loaded = subprocess.run(modules, capture_output=True, text=True).stdout
    assert not any(heavy in loaded for heavy in ("mujoco", "numpy", "matplotlib"))  # --help is fast: nothing heavy


@pytest.mark.processes
def test_a_non_empty_out_is_refused_before_mujoco_is_imported(tmp_path):
    (tmp_path / "o").mkdir()
    (tmp_path / "o" / "keep").write_text("x")
    code = (
        "import sys\nfrom turret_stab.cli import main\n"
        "code = main(['run', 'paper_fig5', '--out', sys.argv[1]])\n"
        "assert 'mujoco' not in sys.modules, 'imported'\nsys.exit(code)\n"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2 and "is not empty" in proc.stderr, proc.stderr


def test_the_printed_table_gives_every_observer_its_error_and_coulomb_observers_their_mean_and_std():
    from turret_stab.cli import format_metrics

    s = load_scenario(
        "paper_fig5_noisefree",
        {"observer": [{"name": "dob", "kind": "dob", "bandwidth": 200.0}, {"name": "o2", "kind": "state", "k1": 90.0,
         "k2": 1800.0}], "compensation.observer": "dob"},
        duration=0.3,
    )  # fmt: skip
    result = run(s)
    table = format_metrics(result.metrics, s)
    assert "dob error vs applied friction (rms)" in table and "dob estimate mean" not in table
    assert "o2 estimate mean" in table and "o2 error vs Coulomb level (rms)" in table
    error = result.metrics["observers"]["dob"]["estimate_error_rms"]
    assert f"{error:.3g}" in table  # N m, 3 significant digits


def _value(line: str) -> tuple[float, str]:
    """(value, unit) of a row of run's one-axis table: ``  name ...  value  unit``."""
    name_and_value, _, unit = line.rpartition("  ")
    return float(name_and_value.split()[-1]), unit.strip()


def test_runs_table_prints_rates_in_mrad_s_angles_in_mrad_and_each_estimate_beside_the_true_level():
    """The README's display units: a value read off the table is the metric times the unit's factor."""
    from turret_stab.cli import format_metrics

    s = load_scenario("paper_fig5", duration=0.5)
    m = run(s).metrics
    rows = {line.split("  ")[1].strip(): line for line in format_metrics(m, s).splitlines()[1:]}
    for key, unit, factor in (("rate_rms", "mrad/s", 1e3), ("rate_peak", "mrad/s", 1e3), ("angle_rms", "mrad", 1e3),
                              ("angle_peak", "mrad", 1e3), ("gyro_noise_rms", "mrad/s", 1e3),
                              ("gyro_noise_angle_rms", "mrad", 1e3), ("control_rms", "N m", 1.0)):  # fmt: skip
        value, shown = _value(rows[key])
        assert shown == unit and value == pytest.approx(m[key] * factor, rel=5e-3), key  # 3 significant digits
    estimate = rows["obs2 estimate mean"]
    assert estimate.endswith("N m  (true Coulomb level 0.05 N m)")  # Eq. 22's f_r, the paper's 0.05 N m
    assert float(estimate.split()[3]) == pytest.approx(m["observers"]["obs2"]["estimate_mean"], rel=5e-3)


def test_the_two_axis_table_prints_mrad_s_and_each_axiss_estimate_beside_its_true_level():
    import re
    import tomllib

    from turret_stab.cli import format_metrics

    s = load_scenario("two_axis_terrain", duration=0.3)
    m = run(s).metrics
    table = format_metrics(m, s)
    doc = tomllib.loads((SCENARIOS / "two_axis_terrain.toml").read_text())
    for axis in ("azimuth", "elevation"):
        a = m["axes"][axis]
        rate = re.search(rf"  {axis}: rate_rms (\S+) mrad/s, isolation \S+ dB, control_rms (\S+) N m", table)
        assert float(rate[1]) == pytest.approx(a["rate_rms"] * 1e3, rel=5e-3)
        assert float(rate[2]) == pytest.approx(a["control_rms"], rel=5e-3)
        true = doc[axis]["friction"]["coulomb"]  # N m, as the file gives it (335 and 80)
        estimate = re.search(rf"obs2: estimate mean (\S+) N m \(true Coulomb level {true:g} N m\)", table)
        assert estimate is not None, axis
        assert float(estimate[1]) == pytest.approx(a["observers"]["obs2"]["estimate_mean"], rel=5e-3)
    hull = re.search(r"hull: steering (\S+), pitch (\S+), roll (\S+) mrad/s rms", table)
    assert float(hull[2]) == pytest.approx(m["hull"]["pitch_rate_rms"] * 1e3, rel=5e-3)
    los = re.search(r"line of sight: (\S+) mrad 1-sigma", table)
    assert float(los[1]) == pytest.approx(m["los"]["std_mrad"], rel=5e-3)  # already in mrad


def test_compare_help_prints_95_percent_once():
    proc = subprocess.run([sys.executable, "-m", "turret_stab", "compare", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())
    assert "95% interval per variant" in text and "%%" not in text


@pytest.mark.parametrize("value", ["0", "-1", "inf", "nan", "ten"])
def test_duration_must_be_a_positive_finite_number_of_seconds(value, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run", str(SCENARIOS / "paper_fig5.toml"), "--duration", value, "--out", str(tmp_path / "o")])
    assert exc.value.code == 2 and "--duration" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
