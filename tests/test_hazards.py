"""Hostile inputs: absurd sizes, non-files, broken encodings, malformed studies, odd names, signals.

Each case: the input, the expected exit code (2), a fragment of the message; never a traceback, a
bounded message, and nothing on disk.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ROOT, SCENARIOS, doc

from turret_stab import ConcurrentRunError, ScenarioError, load_scenario, run
from turret_stab.cli import main
from turret_stab.errors import MAX_REPORTED_PROBLEMS

BASE = (SCENARIOS / "paper_fig5.toml").read_text()
MJCF = (ROOT / "mjcf" / "turret_azimuth.xml").read_text()


def edit(old: str, new: str, text: str = BASE) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def with_model(mjcf: str):
    def make(folder: Path) -> Path:
        (folder / "model.xml").write_text(mjcf)
        return write(folder, edit("timestep = 1e-4", 'timestep = 1e-4\nmodel = "model.xml"'))

    return make


def write(folder: Path, text: str | bytes, name: str = "s.toml") -> Path:
    path = folder / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return path


def fifo(folder: Path) -> Path:
    path = folder / "pipe.toml"
    os.mkfifo(path)
    return path


def study(body: str):
    return lambda folder: write(folder, f'name = "s"\nbase = "{SCENARIOS / "paper_fig5.toml"}"\n{body}', "study.toml")


def levels(n: int) -> str:
    return "".join(f'l{i} = {{ "seed" = {i} }}\n' for i in range(n))


# (case, command, make(folder) -> input path, message fragment)
SCENARIO_CASES = [
    ("nested_arrays", "run", lambda f: write(f, BASE + "x = " + "[" * 3000 + "]" * 3000 + "\n"), "nested too deeply"),
    ("nested_tables", "run", lambda f: write(f, "x = " + "{a = " * 40 + "1" + "}" * 40 + "\n" + BASE),
     "nested too deeply"),
    ("huge_duration", "run", lambda f: write(f, edit("duration = 10.0", "duration = 1e305")), "too many steps"),
    ("tiny_timestep", "run", lambda f: write(f, edit("timestep = 1e-4", "timestep = 1e-9")), "too many steps"),
    ("overflowing_controller", "run", lambda f: write(f, edit("num = [1.509e5, 15633240.0]", "num = [1e300]")),
     "cannot be sampled"),
    ("dev_zero", "run", lambda f: Path("/dev/zero"), "not a regular file"),
    ("fifo", "run", fifo, "not a regular file"),
    ("folder", "run", lambda f: f, "a folder"),
    ("too_large", "run", lambda f: write(f, BASE + "#" * (2 << 20) + "\n"), "too large (got"),
    ("not_utf8", "run", lambda f: write(f, BASE.encode() + b"\n# \xff\xfe\n"), "not UTF-8 text"),
    ("million_harmonics", "run", lambda f: write(f, edit("amplitude = [0.02, 0.01, 0.005]",
     "amplitude = [" + "0.0," * 100_000 + "0.0]")), "too many values (got 100001"),
    ("array_for_a_number", "run",
     lambda f: write(f, edit("duration = 10.0", "duration = [" + "1.0," * 100_000 + "1.0]")), "wrong type"),
    ("many_unknown_keys", "run", lambda f: write(f, "".join(f"k{i} = 1\n" for i in range(20_000)) + BASE),
     "more problems"),
    ("hull_rate", "run", lambda f: write(f, edit("amplitude = [0.02, 0.01, 0.005]", "amplitude = [1e5, 0.01, 0.005]")),
     "hull rate too high"),
    ("above_nyquist", "run", lambda f: write(f, edit("frequency = [1.0, 3.3, 7.1]", "frequency = [1.0, 3.3, 6e3]")),
     "above the Nyquist frequency"),
    ("empty_observer_name", "run", lambda f: write(f, edit('name = "obs1"', 'name = ""')), "not a usable name"),
    ("ansi_observer_name", "run", lambda f: write(f, edit('name = "obs1"', 'name = "\\u001b[31mred"')),
     "not a usable name"),
    ("control_char_scenario_name", "run", lambda f: write(f, edit('name = "paper-fig5"', 'name = "a\\u0007b"')),
     "must be printable text"),
    ("toml_syntax", "run", lambda f: write(f, edit("seed = 1", "seed = = 1")), "(at line 4, column"),
    ("tilted_turret", "run", with_model(edit('<joint name="turret_yaw" type="hinge"/>',
     '<joint name="turret_yaw" type="hinge" axis="0 0.001 1"/>', MJCF)), "must turn about the vertical"),
    ("tilted_gyro", "run", with_model(edit('<site name="turret_imu" pos="0 0 0.35" size="0.05"/>',
     '<site name="turret_imu" pos="0 0 0.35" size="0.05" euler="0.001 0 0"/>', MJCF)),
     "sensor 'turret_gyro' must have its z axis vertical"),
    ("massless_turret", "run", with_model(edit('<inertial pos="0 0 0.3" mass="10" diaginertia="0.8 0.8 1"/>',
     '<inertial pos="0 0 0.3" mass="0" diaginertia="0 0 0"/>', MJCF)), "sim.model"),
    ("study_not_utf8", "compare", lambda f: write(f, b'name = "s\xff"\n', "study.toml"), "not UTF-8 text"),
    ("study_variant_int", "compare", study("variant = 5\n"), "variant: expected [[variant]] tables"),
    ("study_overrides_int", "compare", study('[[variant]]\nname = "a"\noverrides = 5\n'), "overrides: wrong type"),
    ("study_reference_list", "compare", study("reference = [1]\n"), "reference: wrong type"),
    ("study_levels_not_tables", "compare", study("[factors.x]\na = 5\n"), "factors: expected"),
    ("study_too_many_variants", "compare", study("[factors.x]\n" + levels(40) + "[factors.y]\n" + levels(40)),
     "too many variants (got 1600"),
    ("study_1001_variants", "compare", study("[factors.x]\n" + levels(1001)),
     "too many variants (got 1001, expected at most 1000;"),  # docs/running.md: "1,000 study variants"
    ("study_too_many_runs", "compare", study("seeds = 100\n[factors.x]\n" + levels(200)), "too many runs"),
    ("study_nested", "compare", study("x = " + "[" * 3000 + "]" * 3000 + "\n"), "nested too deeply"),
    ("study_missing_base", "compare", lambda f: write(f, 'name = "s"\n', "study.toml"), "base: missing"),
]  # fmt: skip


@pytest.mark.parametrize(("case", "command", "make", "words"), SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES])
def test_hostile_input_is_exit_2_with_a_bounded_message_and_nothing_written(
    tmp_path, capsys, case, command, make, words
):
    inputs = tmp_path / "in"
    inputs.mkdir()
    path = make(inputs)
    before = sorted(tmp_path.rglob("*"))
    start = time.perf_counter()
    code = main([command, str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2, err[:2000]
    assert words in err, err[:2000]
    assert "Traceback" not in err and "\x1b" not in err and "\x07" not in err
    assert len(err.splitlines()) <= MAX_REPORTED_PROBLEMS + 1 and len(err) < 20_000
    assert sorted(tmp_path.rglob("*")) == before
    assert time.perf_counter() - start < 30  # refused, not run


def test_a_scenario_file_of_exactly_the_size_limit_is_read(tmp_path):
    from turret_stab.scenario import MAX_FILE_BYTES

    padded = BASE + "#" * (MAX_FILE_BYTES - len(BASE.encode()) - 1) + "\n"
    path = tmp_path / "full.toml"
    path.write_text(padded)
    assert path.stat().st_size == MAX_FILE_BYTES
    assert load_scenario(path).duration == load_scenario(SCENARIOS / "paper_fig5.toml").duration
    path.write_text(padded + "\n")
    with pytest.raises(ScenarioError, match="too large"):
        load_scenario(path)


def test_a_run_longer_than_the_maximum_is_refused_naming_the_limit():
    with pytest.raises(ScenarioError, match=r"duration: too many steps \(got duration / timestep = 1e\+09, "
                       r"expected at most 1e\+09: 1e\+05 s at this timestep\)"):  # 1e9 steps of 1e-4 s  # fmt: skip
        load_scenario(SCENARIOS / "paper_fig5.toml", {"duration": 1.0000001e5})


def test_blocks_stay_small_whatever_the_timestep():
    from turret_stab.loop import MAX_BLOCK_STEPS, ClosedLoop

    loop = ClosedLoop(load_scenario(SCENARIOS / "paper_fig3.toml", {"sim.timestep": 1e-6}, duration=0.5))
    assert loop.steps_per_block <= MAX_BLOCK_STEPS and loop.block_samples == MAX_BLOCK_STEPS == 100_000  # documented
    assert len(loop.block.rate) * 8 < 1 << 20


def test_a_scenario_changed_in_python_is_validated_again():
    import dataclasses

    s = load_scenario(SCENARIOS / "paper_fig5.toml")
    for field, value, words in [
        ("duration", -1.0, "duration: out of range"),
        ("seed", "x", "seed: wrong type"),
        ("metrics_start", 20.0, "metrics_start: must be before the end"),
    ]:
        with pytest.raises(ScenarioError, match=re.escape(words)):
            dataclasses.replace(s, **{field: value})
    with pytest.raises(ScenarioError, match=re.escape("compensation.observer: unknown observer")):
        s.replace_axis(observers=())
    with pytest.raises(ScenarioError, match=re.escape("friction.coulomb: out of range (got -1.0")):
        s.replace_axis(friction=dataclasses.replace(s.friction, coulomb=-1.0))
    with pytest.raises(
        ScenarioError, match=re.escape("axes: do not match the model (got elevation, expected azimuth)")
    ):
        dataclasses.replace(s, axes=(dataclasses.replace(s.axes[0], name="elevation"),))


@pytest.mark.parametrize(
    ("kwargs", "words"),
    [
        ({"scenario": 5}, "scenario: expected a Scenario or the path"),
        ({"max_trace_samples": 0}, "max_trace_samples: expected an integer >= 1"),
        ({"record_every": -2}, "record_every: expected an integer >= 1"),
        ({"record_every": 1.5}, "record_every: expected an integer >= 1"),
        ({"progress": "yes"}, "progress: expected a callable"),
        ({"recording": 3}, "recording: expected the path"),
    ],
)
def test_run_validates_its_arguments(kwargs, words):
    kwargs = {"scenario": SCENARIOS / "paper_fig3.toml", **kwargs}
    with pytest.raises(ValueError, match=re.escape(words)):
        run(**kwargs)
    assert not issubclass(ConcurrentRunError, ValueError)


HARNESS = """
import importlib.abc, sys
class Interrupt(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "mujoco":
            raise KeyboardInterrupt
sys.meta_path.insert(0, Interrupt())
from turret_stab.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.processes
def test_ctrl_c_while_the_heavy_modules_load_exits_130_without_a_traceback(tmp_path):
    """Ctrl-C during the import of MuJoCo (the first second of a command) is handled like any other."""
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-c", HARNESS, "run", str(SCENARIOS / "paper_fig3.toml"), "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 130, proc.stderr
    assert "Traceback" not in proc.stderr and "interrupted" in proc.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.processes
@pytest.mark.parametrize("sig", [signal.SIGHUP, signal.SIGQUIT])
def test_hangup_and_quit_leave_no_output(tmp_path, sig):
    from test_reliability import _interrupt

    _interrupt(tmp_path, sig, 128 + sig)


def test_a_control_period_longer_than_a_block_is_one_sample_per_block_with_progress_after_each():
    """``round(BLOCK_S / period)`` is 0 for a 2.5 s period: a block is then one sample (2.5 s)."""
    from turret_stab.loop import BLOCK_S, ClosedLoop

    s = load_scenario(SCENARIOS / "paper_fig3_noisefree.toml", {"sim.control_period": 2.5}, duration=5.0)
    loop = ClosedLoop(s)
    assert round(BLOCK_S / s.sim.period) == 0
    assert (loop.block_samples, loop.n_samples, loop.steps_per_block) == (1, 2, 25_000)
    calls = []
    trace = run(s, progress=lambda done_s, total_s: calls.append((done_s, total_s))).trace
    assert calls == [(2.5, 5.0), (5.0, 5.0)]
    assert list(trace.time) == [0.0, 2.5]


def test_a_run_of_exactly_one_control_period_is_one_sample_and_a_shorter_one_is_refused():
    s = load_scenario(SCENARIOS / "paper_fig5_noisefree.toml", {"metrics_start": 0.0}, duration=1e-4)
    assert len(run(s).trace) == 1
    with pytest.raises(ScenarioError, match=re.escape("longer than the run (got 0.0001, expected <= duration")):
        load_scenario(SCENARIOS / "paper_fig5_noisefree.toml", {"metrics_start": 0.0}, duration=0.5e-4)


def test_the_run_count_adds_the_explicit_variants_to_the_factor_grid(tmp_path):
    """3 factor levels + 2 [[variant]] tables = 5 variants; x 2001 seeds is just over the 10,000 runs."""
    from turret_stab.study import load_study

    body = (
        "seeds = SEEDS\n[factors.x]\n"
        + levels(3)
        + "\n".join(f'[[variant]]\nname = "v{i}"\noverrides = {{ "seed" = {i} }}' for i in range(2))
    )
    with pytest.raises(ScenarioError, match=re.escape("too many runs (got up to 10005 = 5 variants x 2001 seeds")):
        load_study(study(body.replace("SEEDS", "2001"))(tmp_path))
    assert len(load_study(study(body.replace("SEEDS", "2000"))(tmp_path)).variants) == 5


def test_study_validation_stops_after_200_problems_and_says_how_many_variants_it_left(tmp_path):
    """250 variants with one bad value each: the first 201 are reported, then where checking stopped (the
    docs/running.md: "until more than 200 problems are found").
    (Before, a study's first refused variant hid the problems of every later one.)"""
    from turret_stab.study import load_study

    assert "checked until more than 200 problems are found" in " ".join(doc("running.md").split())
    bad = "".join(f'[[variant]]\nname = "v{i}"\noverrides = {{ "duration" = -1.0 }}\n' for i in range(250))
    with pytest.raises(ScenarioError) as exc:
        load_study(study(bad)(tmp_path))
    *variants, last = exc.value.problems
    assert len(variants) == 201 and all("duration: out of range" in line for line in variants)
    assert "variant 'v200': " in variants[-1] and "variant 'v0': " in variants[0]  # every one, not the first only
    assert last.endswith("stopped after 201 problems; 49 variants not checked")
    shown = str(exc.value).splitlines()  # the message: 25 problems, the count of the rest, then where it stopped
    assert len(shown) == 27 and shown[25] == "... and 176 more problems" and shown[-1] == last
