"""A result is what it says (issue 22's attacks): each test injects the fault an attacker found and checks the
promise: one-line errors instead of tracebacks, nothing silently dropped, cut short or left behind."""

from __future__ import annotations

import io
import json
import math
import resource
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import pytest
from conftest import SCENARIOS

from turret_stab.errors import ScenarioError
from turret_stab.execution import Outcome, ProgressLine
from turret_stab.scenario import load_scenario, to_toml
from turret_stab.study import load_study, run_study, write_results

FIG5 = SCENARIOS / "paper_fig5.toml"
FIG5_NOISEFREE = SCENARIOS / "paper_fig5_noisefree.toml"


def turret_stab(*args: str, cwd: Path, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "turret_stab", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=300, **kwargs)  # fmt: skip


def one_error_line(done: subprocess.CompletedProcess) -> str:
    """The single ``turret-stab: error:`` line of a refused command (exit 2, no traceback)."""
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("turret-stab: error: ")]
    assert len(lines) == 1, done.stderr
    return lines[0]


# --set: one TOML value on one line


@pytest.mark.parametrize("value", ["seed=1\nduration=100", "sensors.turret_gyro_noise=0\n# a comment", "seed=1\r",
                                   "friction.kind=lugre\x1b[2J"])  # fmt: skip
def test_a_set_value_with_a_line_break_or_control_character_is_refused_not_cut(value):
    """``seed=1<newline>duration=100`` was read as seed = 1, the second line dropped without a word."""
    from turret_stab.cli import parse_set

    with pytest.raises(ScenarioError, match="a line break or control character") as exc:
        parse_set([value])
    assert "\n" not in str(exc.value) and "\x1b" not in str(exc.value)  # shown escaped, on one line


def test_set_values_are_toml_and_a_bare_word_is_a_string():
    from turret_stab.cli import parse_set

    got = parse_set(["seed=3", "friction.kind=lugre", "controller.num=[1.0, 2.0]", "friction={kind = 'lugre'}"])
    assert got == {"seed": 3, "friction.kind": "lugre", "controller.num": [1.0, 2.0], "friction": {"kind": "lugre"}}


# Values that overflow are validation problems, not a traceback from scipy or numpy


def test_a_controller_whose_tustin_coefficients_overflow_is_a_validation_problem(tmp_path):
    """num = [1e300], den = [1e-300, 1]: scipy's cont2discrete itself raises on the infinities it makes."""
    import numpy as np
    from scipy import signal

    with np.errstate(all="ignore"), pytest.raises(ValueError, match="infs or NaNs"):  # what validation must catch
        signal.cont2discrete(([1e300], [1e-300, 1.0]), 1e-4, method="bilinear")
    with pytest.raises(ScenarioError, match="Tustin coefficients overflow"):
        load_scenario(FIG5, {"controller.num": [1e300], "controller.den": [1e-300, 1.0]})
    done = turret_stab("run", str(FIG5), "--out", "o", "--set", "controller.num=[1e300]", "--set",
                       "controller.den=[1e-300, 1]", cwd=tmp_path)  # fmt: skip
    assert "Tustin coefficients overflow" in one_error_line(done)
    assert list(tmp_path.iterdir()) == []


def test_coefficients_that_overflow_only_times_the_axis_inertia_are_refused():
    """Per unit inertia, the loop runs J b: finite b whose product with the two-axis turret's J (20,686
    kg m^2) overflows is refused too."""
    base = SCENARIOS / "two_axis_terrain.toml"
    inertia = 20_686.0
    num, den0, period = 1e305, 1e-5, 1e-4  # C(s) = num / (den0 s): Tustin's b[0] = num T / (2 den0) = 5e305
    assert math.isfinite(num * period / (2 * den0)) and not math.isfinite(num * period / (2 * den0) * inertia)
    with pytest.raises(ScenarioError, match=r"azimuth.controller.num: C\(s\) cannot be sampled"):
        load_scenario(base, {"azimuth.controller.num": [num], "azimuth.controller.den": [den0, 0.0]})


def test_a_uniform_draw_whose_width_overflows_is_refused(tmp_path):
    study = tmp_path / "mc.toml"
    study.write_text(f'name = "mc"\nkind = "monte_carlo"\nbase = "{FIG5}"\nseeds = 2\n[uncertain."friction.coulomb"]\n'
                     'distribution = "uniform"\nlow = -1e308\nhigh = 1e308\n')  # fmt: skip
    with pytest.raises(ScenarioError) as exc:
        load_study(study)
    assert exc.value.problems == [f"{study}: uncertain.friction.coulomb: high - low overflows (got low -1e+308, high "
                                  "1e+308, expected a finite width)"]  # fmt: skip


# Limits


TUNE = """name = "t"
kind = "tune"
base = "{base}"
metric = "rate_rms"
seeds = {seeds}
trials = {trials}
validation_seeds = {validation}
[space."observer.obs2.k1"]
type = "float"
low = 10.0
high = 100.0
[start]
"observer.obs2.k1" = 90.0
"""


@pytest.mark.parametrize(
    ("trials", "seeds", "validation", "refused"),
    [(5000, 2, 0, False), (4999, 2, 1, False), (5000, 2, 1, True), (10_000, 10_000, 0, True)],
)
def test_a_tunings_runs_count_against_the_10000_run_limit(tmp_path, trials, seeds, validation, refused):
    """trials x seeds + 2 x validation seeds, as for the variants of a grid; --allow-large lifts it."""
    path = tmp_path / "tune.toml"
    path.write_text(TUNE.format(base=FIG5, seeds=seeds, trials=trials, validation=validation))
    total = trials * seeds + 2 * validation
    if refused:
        with pytest.raises(ScenarioError, match=f"too many runs .got {total} = {trials} trials x {seeds} seeds"):
            load_study(path)
    else:
        assert load_study(path).tune.trials == trials
    assert load_study(path, allow_large=True).tune.trials == trials


# Names


def test_sweep_values_that_share_six_digits_get_names_of_their_own(tmp_path):
    from turret_stab.sweep import level_texts

    assert level_texts((0.5, 1.0, 2e-5)) == {"0.5": "0.5", "1.0": "1", "2e-05": "2e-05"}  # %g when it is unique
    assert level_texts((90.0000001, 90.0000002)) == {"90.0000001": "90.0000001", "90.0000002": "90.0000002"}
    assert level_texts((1, "1")) == {"1": "1", "'1'": "'1'"}
    path = tmp_path / "sweep.toml"
    path.write_text(f'name = "s"\nkind = "sweep"\nbase = "{FIG5_NOISEFREE}"\n[[sweep]]\nkey = "observer.obs2.k1"\n'
                    "values = [90.0000001, 90.0000002, 90.0000003]\n")  # fmt: skip
    names = [v.name for v in load_study(path).variants]
    assert names == ["k1=90.0000001", "k1=90.0000002", "k1=90.0000003"]


# Outputs: complete, listed, strict


def test_the_problem_cut_still_shows_where_validation_stopped():
    problems = [f"p{i}" for i in range(40)]
    shown = str(ScenarioError(problems, "stopped here")).splitlines()
    assert shown == [*problems[:25], "... and 15 more problems", "stopped here"]
    assert ScenarioError(problems, "stopped\x1b[2J").problems[-1] == "stopped\\x1b[2J"


STUDY = f"""name = "s"
base = "{FIG5_NOISEFREE}"
reference = "paper"

[[variant]]
name = "paper"
overrides = {{}}

[[variant]]
name = "k1-120"
overrides = {{ "observer.obs2.k1" = 120.0 }}
"""


def test_an_interrupted_or_failed_finish_leaves_no_partial_file_and_no_results_json(tmp_path, monkeypatch):
    import turret_stab.study as study_module

    path = tmp_path / "study.toml"
    path.write_text(STUDY)
    study = load_study(path)
    rows = run_study(study, duration=0.05)
    for fault in (KeyboardInterrupt, OSError(28, "No space left on device")):
        folder = tmp_path / f"out-{type(fault).__name__}"
        folder.mkdir()

        class Broken:
            def __init__(self, fault: BaseException | type[BaseException]) -> None:
                self.fault = fault

            def savefig(self, path, **_kwargs):  # half a PNG is on disk when the fault strikes
                Path(path).write_bytes(b"\x89PNG")
                raise self.fault

        with monkeypatch.context() as m:
            m.setattr(study_module, "draw_bar_chart", lambda *_a, f=fault: Broken(f))  # after the CSV files
            with pytest.raises(fault if isinstance(fault, type) else OSError):
                write_results(study, rows, folder)
        assert sorted(p.name for p in folder.iterdir()) == ["results.csv", "runs.csv"]  # no .partial, no results.json


def test_results_json_is_strict_json_and_the_wrote_line_lists_what_is_in_the_folder(tmp_path):
    path = tmp_path / "study.toml"
    path.write_text(STUDY)
    done = turret_stab("compare", str(path), "--out", "out", "--duration", "0.05", "--jobs", "1", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    wrote = next(line for line in done.stdout.splitlines() if "; wrote " in line)
    listed = wrote.split("; wrote ", 1)[1].removesuffix(" in out").split(", ")
    assert sorted(listed) == sorted(p.name for p in (tmp_path / "out").iterdir())

    def refuse(constant: str) -> None:
        raise AssertionError(f"not JSON: {constant}")

    json.loads((tmp_path / "out" / "results.json").read_text(), parse_constant=refuse)
    json.loads((tmp_path / "out" / "results.jsonl").read_text().splitlines()[1], parse_constant=refuse)


def test_a_metric_that_is_not_a_number_is_never_written_as_nan(tmp_path):
    from turret_stab.outputs import write_metrics

    with pytest.raises(ValueError, match="Out of range float values are not JSON compliant"):
        write_metrics({"rate_rms": math.nan}, tmp_path / "metrics.json")


# best.toml


@pytest.mark.parametrize("text", ["Türm", "gun \U0001f680", "tab\there", "\u2028\x85", 'q"b\\'])
def test_toml_written_by_the_package_reads_back_for_any_text(text):
    """JSON's escapes are not TOML's: a character beyond U+FFFF became a surrogate pair, which TOML refuses."""
    doc = {"name": text, "description": text, "sub": {text: [text, 1.5, 2]}, "list": [{"name": text}]}
    assert tomllib.loads(to_toml(doc)) == doc


def test_a_tunings_best_toml_runs_when_its_base_has_text_beyond_ascii(tmp_path):
    optuna = pytest.importorskip("optuna")
    assert optuna
    base = tmp_path / "base.toml"
    base.write_text(FIG5_NOISEFREE.read_text().replace('name = "', 'name = "Turm \U0001f680 ', 1), encoding="utf-8")
    path = tmp_path / "tune.toml"
    path.write_text(TUNE.format(base=base, seeds=1, trials=2, validation=0))
    study = load_study(path)
    doc = run_study(study, duration=0.05)
    out = tmp_path / "out"
    out.mkdir()
    assert "best.toml" in write_results(study, doc, out)
    best = load_scenario(out / "best.toml", duration=0.05)
    assert best.name.startswith("Turm \U0001f680")


def test_a_tuning_without_a_complete_trial_writes_no_best_toml_and_does_not_say_it_did(tmp_path):
    """Every trial refused by the pre-check (k1 far beyond the sampled observer's stable range)."""
    pytest.importorskip("optuna")
    path = tmp_path / "tune.toml"
    path.write_text(TUNE.format(base=FIG5_NOISEFREE, seeds=1, trials=2, validation=0).replace(
        "low = 10.0\nhigh = 100.0", "low = 1e6\nhigh = 1e7").replace("= 90.0", "= 1e6"))  # fmt: skip
    done = turret_stab("compare", str(path), "--out", "out", "--duration", "0.05", "--jobs", "1", cwd=tmp_path)
    assert done.returncode == 4, done.stderr
    assert "no trial completed" in done.stderr
    wrote = next(line for line in done.stdout.splitlines() if "; wrote " in line)
    assert "best.toml" not in wrote and not (tmp_path / "out" / "best.toml").exists()
    listed = wrote.split("; wrote ", 1)[1].removesuffix(" in out").split(", ")
    assert sorted(listed) == sorted(p.name for p in (tmp_path / "out").iterdir())


# The recording under a file-size limit


def _limit_file_size(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


@pytest.mark.processes
def test_a_recording_cut_short_by_a_file_size_limit_is_an_error_and_nothing_is_left(tmp_path):
    """Under ``ulimit -f`` rerun's file sink fails on its own thread and says nothing to the caller: the
    run exited 0 and said it wrote a recording that stopped at 1 s of 3 s."""
    limit = 2_000_000  # bytes: metrics.json fits, a 3 s recording (about 8 MB) does not
    done = turret_stab("run", str(FIG5), "--out", "o", "--duration", "3", "--no-figures", "--backend", "python",
                       cwd=tmp_path, preexec_fn=_limit_file_size(limit))  # fmt: skip
    line = one_error_line(done)
    assert "recording.rrd was not written completely" in line and f"after {limit} bytes" in line
    assert list(tmp_path.iterdir()) == []  # no output folder, no partial folder, no lock


def test_a_whole_recording_passes_the_check_and_a_cut_one_fails_it(tmp_path):
    from turret_stab import run
    from turret_stab.errors import OutputError
    from turret_stab.recording import check_complete

    path = tmp_path / "r.rrd"
    run(load_scenario(FIG5, duration=0.05), recording=path)
    check_complete(path)
    data = path.read_bytes()
    (tmp_path / "cut.rrd").write_bytes(data[: len(data) // 2])
    with pytest.raises(OutputError, match=f"cut.rrd was not written completely .it stops after {len(data) // 2} b"):
        check_complete(tmp_path / "cut.rrd")


# Progress off a terminal


def test_a_run_off_a_terminal_prints_a_line_every_ten_seconds_of_wall_time(monkeypatch):
    from turret_stab.cli import _progress_printer

    clock = iter([100.0, 101.0, 109.0, 110.5, 115.0, 121.0, 130.0])  # made at 100 s, then one call each
    monkeypatch.setattr(time, "monotonic", lambda: next(clock))
    stream = io.StringIO()
    show = _progress_printer("fig5", stream)
    for sim in (1.0, 2.0, 3.0, 4.0, 5.0, 10.0):
        show(sim, 10.0)
    assert stream.getvalue().splitlines() == [
        "turret-stab: fig5:    3.00 / 10.00 s simulated ( 30%),  10.5 s wall",  # 10 s after the start
        "turret-stab: fig5:    5.00 / 10.00 s simulated ( 50%),  21.0 s wall",  # 10 s after that line
    ]  # the end says nothing: the table follows


def test_a_study_off_a_terminal_shows_it_is_alive_while_a_run_goes_on():
    """No run finishes for a while (a long run, a stopped worker): the line is repeated every ``every`` s."""
    stream = io.StringIO()
    line = ProgressLine(stream, every=0.2)
    line.begin(total=3)
    with line.ticking():
        line.update(Outcome("a", "ok"))
        deadline = time.monotonic() + 60  # a hang guard only
        while stream.getvalue().count("[1/3]") < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert stream.getvalue().count("[1/3]") >= 3
    assert all(text.startswith("turret-stab: [1/3], elapsed ") for text in stream.getvalue().splitlines())
    assert not any(t.name == "progress" for t in threading.enumerate())  # the thread ends with the block


def test_a_noise_free_terrain_variant_still_runs_every_seed_each_seed_being_its_own_road(tmp_path):
    """Found by the findings' review: every gyro noise at 0 made a variant "deterministic" (run once, at seed
    1), but a terrain without road_seed drives each seed over its own road; with a road_seed it is one road."""
    from turret_stab.study import variant_seeds

    quiet = {f"{axis}.sensors.{channel}_noise": 0.0 for axis in ("azimuth", "elevation")
             for channel in ("turret_gyro", "hull_gyro", "relative_rate")}  # fmt: skip
    base = SCENARIOS / "two_axis_terrain.toml"
    for name, extra, expected in (("roads", {}, (3, False)), ("one-road", {"hull.road_seed": 7}, (1, True))):
        path = tmp_path / f"{name}.toml"
        overrides = ", ".join(f'"{k}" = {v}' for k, v in {**quiet, **extra}.items())
        variant = f'[[variant]]\nname = "v"\noverrides = {{ {overrides} }}\n'
        path.write_text(f'name = "s"\nbase = "{base}"\nseeds = 3\n{variant}')
        study = load_study(path)
        seeds, exact = variant_seeds(study, study.variants[0])
        assert (len(seeds), exact) == expected, name


def test_a_studys_table_and_results_state_the_window_their_runs_used(tmp_path):
    """--duration 0.5 of the 10 s paper_fig5 (measured from 2 s) scales the window to [0.1, 0.5] s; a variant
    that sets its own metrics_start adds its window. Both are printed and in results.json."""
    from turret_stab.study import format_table

    path = tmp_path / "study.toml"
    path.write_text(STUDY + '\n[[variant]]\nname = "late"\noverrides = { metrics_start = 0.3 }\n')
    study = load_study(path)
    rows = run_study(study, duration=0.5)
    assert format_table(study, rows).splitlines()[0] == "  metrics window 0.1-0.5 s, 0.3-0.5 s"
    out = tmp_path / "out"
    out.mkdir()
    write_results(study, rows, out)
    assert json.loads((out / "results.json").read_text())["window_s"] == [[0.1, 0.5], [0.3, 0.5]]
