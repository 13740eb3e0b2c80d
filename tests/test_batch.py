"""The batch executor (turret_stab.batch): a study's runs as simulations of one mujoco.batch in this process give
the outcomes of serial runs to the byte, and behave as local workers do (journal, resume, signals, exit codes)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest
from conftest import SCENARIOS

from turret_stab.errors import ScenarioError
from turret_stab.execution import RunSpec, perform

pytest.importorskip("numba")
from turret_stab.batch import BatchExecutor

FIG5 = str(SCENARIOS / "paper_fig5.toml")
TWO_AXIS = str(SCENARIOS / "two_axis_terrain.toml")
UNSTABLE = {"controller.num": [1.509e8, 1.509e8 * 103.6]}  # 1000x the paper's gain: refused, or diverges if allowed
SHORT = 0.05


def _batch(specs: list[RunSpec], workers: int = 2, slots: int | None = None, mode: str = "batch", warn=None) -> dict:
    outcomes: list = []
    executor = BatchExecutor(workers, mode, warn=warn, slots=slots)
    try:
        executor.execute(specs, outcomes.append)
    finally:
        executor.close()
    assert sorted(o.key for o in outcomes) == sorted(s.key for s in specs)  # each outcome once
    return {o.key: o for o in outcomes}


def _same(a, b) -> bool:
    return json.dumps(asdict(a), sort_keys=True) == json.dumps(asdict(b), sort_keys=True)


def test_batch_outcomes_equal_serial_runs_byte_for_byte_with_every_kind_of_outcome():
    """Mixed seeds (two share a scenario), a drawn friction level, a refused, a diverging and a malformed run, with
    fewer slots than runs (slots refilled while others run): each outcome is perform()'s, to the byte; the ok
    runs' metrics are also the Python backend's (which test_backends.py checks against the compiled one)."""
    specs = [RunSpec(f"seed{s}/c{c}", FIG5, {"seed": s, "friction.coulomb": c}, SHORT, backend="compiled")
             for s, c in ((1, 0.05), (2, 0.05), (3, 0.045), (4, 0.055))]  # fmt: skip
    specs += [
        RunSpec("refused", FIG5, UNSTABLE, SHORT, backend="compiled"),
        RunSpec("diverged", FIG5, {**UNSTABLE, "seed": 2}, SHORT, allow_unstable=True, backend="compiled"),
        RunSpec("bad", FIG5, {"controller.gain": -1.0}, SHORT, backend="compiled"),
    ]
    feedback = {"compensation.observer": "", "controller.feedback": "measured"}
    specs.append(RunSpec("feedback", FIG5, feedback, 0.1, backend="compiled"))
    got = _batch(specs, slots=3)
    serial = {s.key: perform(s) for s in specs}
    assert {k: o.status for k, o in got.items()} == {k: o.status for k, o in serial.items()}
    assert got["diverged"].status == "diverged" and "diverged at t = " in got["diverged"].message
    assert got["refused"].status == "refused" and got["bad"].status == "error"
    for key in serial:
        assert _same(got[key], serial[key]), key
    for s in specs:
        if serial[s.key].ok:
            python = perform(RunSpec(s.key, s.base, s.overrides, s.duration, backend="python")).metrics
            assert {**got[s.key].metrics, "backend": "python"} == python, s.key
    assert got["seed1/c0.05"].metrics != got["seed2/c0.05"].metrics  # the seed reached the run


def test_two_axis_runs_with_drawn_unbalances_share_one_batch_and_equal_serial_runs(monkeypatch):
    """A drawn gun unbalance gives each run its own model (set_models, the same layout): one batch, slots refilled,
    its two slots two halves; the outcomes equal serial runs' to the byte. The executor's timings (wall-clock s per
    phase) add up to no more than execute()'s wall time, the "runs" phase to no less than its ClosedLoop() builds."""
    from turret_stab import batch
    from turret_stab.loop import ClosedLoop

    groups: list[int] = []
    group = batch._BatchRun._run_group
    monkeypatch.setattr(batch._BatchRun, "_run_group", lambda self, first: (groups.append(1), group(self, first))[1])
    built = [0.0]  # s in ClosedLoop(): a part of the "runs" phase
    init = ClosedLoop.__init__

    def timed(self, *args, **kwargs) -> None:
        clock = time.perf_counter()
        init(self, *args, **kwargs)
        built[0] += time.perf_counter() - clock

    monkeypatch.setattr(ClosedLoop, "__init__", timed)
    halves: set[int] = set()
    step = batch._BatchRun._step
    monkeypatch.setattr(batch._BatchRun, "_step", lambda self, half: (halves.add(half.first), step(self, half))[1])
    specs = [RunSpec(f"s{s}/u{u}", TWO_AXIS, {"seed": s, "gun.unbalance": u}, 0.15, backend="compiled")
             for s, u in ((1, 0.0), (2, 0.0), (2, 0.07), (3, 0.12))]  # fmt: skip
    got: dict = {}
    executor = BatchExecutor(2, "batch", slots=2)
    start = time.perf_counter()
    executor.execute(specs, lambda o: got.__setitem__(o.key, o))
    wall = time.perf_counter() - start
    executor.close()
    assert len(groups) == 1 and sorted(got) == sorted(s.key for s in specs)  # one batch for the four runs
    assert halves == {0, 1}  # two slots: two halves of one simulation each, stepped in turn
    assert executor.timings["runs"] >= built[0] > 0.0 and sum(executor.timings.values()) <= wall
    monkeypatch.undo()
    for s in specs:
        serial = perform(s)
        assert serial.ok and _same(got[s.key], serial), s.key


def test_auto_falls_back_to_local_runs_with_one_line_and_batch_refuses():
    """A run on the Python backend cannot be a batch simulation: auto says why in one line and runs everything
    locally (the same outcomes), --executor batch is a ScenarioError naming the run."""
    specs = [RunSpec(f"s{s}", FIG5, {"seed": s}, SHORT, backend="python") for s in (1, 2)]
    said: list[str] = []
    got = _batch(specs, workers=1, mode="auto", warn=said.append)
    assert said == ["runs not in a batch (a run is on the Python backend): on local workers instead"]
    for s in specs:
        assert _same(got[s.key], perform(s))
    with pytest.raises(ScenarioError, match=r"--executor batch: run s1 cannot be a batch simulation: a run is on "
                       "the Python backend"):  # fmt: skip
        _batch(specs, mode="batch")


def test_a_run_that_cannot_be_a_batch_simulation_late_in_the_study_sends_it_and_the_rest_to_local_workers():
    """Runs are prepared as slots come free: two compiled runs, then one on the Python backend, then a compiled
    one. auto: the first two in the batch, the third and the fourth on local workers, one line; every outcome
    the serial run's. --executor batch: a ScenarioError naming the run and saying the two before it are kept."""
    specs = [RunSpec(f"s{s}", FIG5, {"seed": s}, SHORT, backend="python" if s == 3 else "compiled")
             for s in (1, 2, 3, 4)]  # fmt: skip
    said: list[str] = []
    executor = BatchExecutor(1, "auto", warn=said.append, slots=2)
    got: dict = {}
    try:
        executor.execute(specs, lambda o: got.__setitem__(o.key, o))
        assert executor.fallback is not None and executor.reason == "a run is on the Python backend"
    finally:
        executor.close()
    assert said == ["runs not in a batch (a run is on the Python backend): on local workers instead"]
    assert sorted(got) == ["s1", "s2", "s3", "s4"]
    for s in specs:
        assert _same(got[s.key], perform(s)), s.key
    kept: list[str] = []
    with pytest.raises(ScenarioError, match=r"--executor batch: run s3 cannot be a batch simulation: a run is on "
                       r"the Python backend \(the 2 runs before it ran and are kept\)"):  # fmt: skip
        BatchExecutor(1, "batch", slots=2).execute(specs, lambda o: kept.append(o.key))
    assert sorted(kept) == ["s1", "s2"]


def test_each_distinct_model_is_compiled_once_its_validation_is_its_runs(monkeypatch):
    """A Monte Carlo of four drawn unbalances, two seeds each (eight runs, four models): MuJoCo compiles the four
    models once each (the runs' validation models, with the batch's userdata, are the runs' own) and one more,
    the first run's without its drives, whose axes' names the parser reads for every run of that MJCF: five, not
    three per run; and the outcomes are the serial runs'."""
    from turret_stab.model import TurretModel

    compiled: list[str] = []
    original = TurretModel.load.__func__

    def load(cls, *args, **kwargs):
        compiled.append(repr(args[:2]))
        return original(cls, *args, **kwargs)

    specs = [RunSpec(f"u{u}-s{seed}", TWO_AXIS, {"seed": seed, "gun.unbalance": 0.02 * u}, 0.05, backend="compiled")
             for u in range(4) for seed in (1, 2)]  # fmt: skip
    monkeypatch.setattr(TurretModel, "load", classmethod(load))
    got = _batch(specs, workers=1, slots=3)
    assert len(compiled) == 5
    monkeypatch.undo()
    for s in specs:
        assert _same(got[s.key], perform(s)), s.key


STUDY = """name = "batch-check"
kind = "monte_carlo"
base = "{base}"
reference = "plain"
seeds = 3

[[variant]]
name = "plain"
overrides = {{}}

[[variant]]
name = "unstable"
overrides = {{ "controller.num" = [1.509e8, 1.5633e10] }}

[[variant]]
name = "feedback"
overrides = {{ "compensation.observer" = "", "controller.feedback" = "measured" }}

[uncertain."friction.coulomb"]
distribution = "uniform"
low = 0.04
high = 0.06
"""


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "turret_stab", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600)  # fmt: skip


@pytest.mark.processes
def test_a_study_gives_the_same_files_with_executor_batch_and_local_and_exit_4_for_diverged_runs(tmp_path):
    """A Monte Carlo with a drawn friction level and a diverging variant (--allow-unstable): results.json,
    results.csv and runs.csv are byte-identical from --executor batch and --executor local --jobs 2."""
    study = tmp_path / "study.toml"
    study.write_text(STUDY.format(base=FIG5))
    args = ["compare", str(study), "--duration", "0.1", "--allow-unstable", "--jobs", "2"]
    batch = _cli(*args, "--out", "batch", "--executor", "batch", cwd=tmp_path)
    local = _cli(*args, "--out", "local", "--executor", "local", cwd=tmp_path)
    assert batch.returncode == 4 and local.returncode == 4, batch.stderr + local.stderr
    assert "failed run: unstable seed 1: diverged: diverged at t = " in batch.stderr
    assert "not in a batch" not in batch.stderr
    for name in ("results.json", "results.csv", "runs.csv"):
        assert (tmp_path / "batch" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name
    python = _cli(*args, "--out", "python", "--executor", "batch", "--backend", "python", cwd=tmp_path)
    assert python.returncode == 2 and [x for x in python.stderr.splitlines() if "error" in x] == [
        "turret-stab: error: --executor batch: run plain/seed=1 cannot be a batch simulation: a run is on the Python "
        "backend"
    ]


@pytest.mark.processes
def test_a_batch_study_stopped_by_sigterm_exits_143_and_resumes_to_the_uninterrupted_files(tmp_path):
    """SIGTERM while the batch steps (the refused runs are journaled first): exit 143, no results; --resume
    then finishes the study in a batch and its files equal those of a study run in one go."""
    study = tmp_path / "study.toml"
    study.write_text(STUDY.format(base=FIG5))
    args = ["compare", str(study), "--duration", "1.0", "--jobs", "2", "--executor", "batch"]
    whole = _cli(*args, "--out", "whole", cwd=tmp_path)
    assert whole.returncode == 4, whole.stderr
    journal = tmp_path / "part" / "results.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "turret_stab", *args, "--out", "part"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and (not journal.exists() or len(journal.read_text().splitlines()) < 4):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert "--resume finishes the study" in err and not (tmp_path / "part" / "results.json").exists()
    lines = journal.read_text().splitlines()
    assert len(lines) < 1 + 9 and all(json.loads(x)["key"] for x in lines[1:])  # stopped before the end
    done = _cli(*args, "--out", "part", "--resume", cwd=tmp_path)
    assert done.returncode == 4, done.stderr
    for name in ("results.json", "results.csv", "runs.csv"):
        assert (tmp_path / "part" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes(), name


def test_a_cached_road_is_the_road_computed_afresh_and_a_longer_run_computes_it_again():
    """Runs of one seed share the road's driven part (vehicle._ROADS); a second run of that seed gets exactly the
    heights a fresh computation gives, and a longer run (more road) does not get a cut one."""
    import dataclasses

    from turret_stab import vehicle
    from turret_stab.scenario import load_scenario

    short = load_scenario(TWO_AXIS, {"seed": 5}, duration=0.5)
    vehicle._ROADS.clear()
    fresh = vehicle.RoadInput(short, short.vehicle).heights
    again = vehicle.RoadInput(dataclasses.replace(short, seed=5), short.vehicle).heights  # from the cache
    vehicle._ROADS.clear()
    assert all((fresh[side] == again[side]).all() for side in "lr") and len(fresh["l"]) > 100
    longer = load_scenario(TWO_AXIS, {"seed": 5}, duration=2.0)
    vehicle.RoadInput(short, short.vehicle)  # caches the short road
    extended = vehicle.RoadInput(longer, longer.vehicle).heights
    vehicle._ROADS.clear()
    alone = vehicle.RoadInput(longer, longer.vehicle).heights
    assert len(alone["l"]) > len(fresh["l"]) and all((extended[s] == alone[s]).all() for s in "lr")


def test_a_simulation_mujoco_resets_is_diverged_with_the_serial_message_and_the_others_finish(monkeypatch, tmp_path):
    """One run's model has a hull spring far too stiff for the timestep (as test_reliability's instability): MuJoCo
    warns and resets that simulation (clearing its userdata identity) in the middle of a batch. Its outcome is
    the serial run's on that model, to the byte (MuJoCo's warning text included, none in MUJOCO_LOG.TXT), and
    the other simulations of the batch finish as serial runs."""
    import mujoco

    from turret_stab import batch
    from turret_stab.errors import SimulationError
    from turret_stab.loop import ClosedLoop
    from turret_stab.metrics import MetricsAccumulator
    from turret_stab.scenario import load_model, load_scenario

    monkeypatch.chdir(tmp_path)

    def stiff(scenario):
        tm = load_model(scenario, userdata=1, shared=False)  # (the seeds' shared model left alone)
        tm.model.jnt_stiffness[mujoco.mj_name2id(tm.model, mujoco.mjtObj.mjOBJ_JOINT, "hull_yaw")] = 1e14
        return tm

    original = batch._BatchRun.model
    unstable: dict[int, object] = {}

    def model(self, scenario, validated):
        if scenario.seed != 2:
            return original(self, scenario, validated)
        return unstable.setdefault(id(self), stiff(scenario))

    monkeypatch.setattr(batch._BatchRun, "model", model)
    specs = [RunSpec(f"seed{s}", FIG5, {"seed": s}, 0.3, backend="compiled") for s in (1, 2, 3)]
    got = _batch(specs, slots=3)
    s2 = load_scenario(FIG5, {"seed": 2, "sim.backend": "compiled"}, duration=0.3)
    loop = ClosedLoop(s2, turret=stiff(s2))
    with pytest.raises(SimulationError) as serial:
        loop.run(sinks=[MetricsAccumulator(s2).add])
    assert got["seed2"].status == "diverged" and got["seed2"].message == str(serial.value)
    assert "(MuJoCo: Nan, Inf or huge value" in got["seed2"].message
    for s in (specs[0], specs[2]):
        assert _same(got[s.key], perform(s)), s.key
    assert list(tmp_path.iterdir()) == []


def test_a_run_whose_plugin_fails_to_import_is_the_serial_error_and_the_others_run(tmp_path):
    """A run naming a plugin file that is not there is not run: its outcome is perform()'s error naming the file,
    to the byte, and the runs around it (no plugins) give serial runs' outcomes."""
    missing = str(tmp_path / "missing_plugin.py")
    specs = [RunSpec("s1", FIG5, {"seed": 1}, SHORT, backend="compiled"),
             RunSpec("plugin", FIG5, {"seed": 2}, SHORT, backend="compiled", plugins=(missing,)),
             RunSpec("s3", FIG5, {"seed": 3}, SHORT, backend="compiled")]  # fmt: skip
    got = _batch(specs, slots=2)
    assert got["plugin"].status == "error" and missing in got["plugin"].message and got["plugin"].metrics is None
    for s in specs:
        assert _same(got[s.key], perform(s)), s.key


def test_a_mujoco_error_in_a_simulations_steps_ends_its_run_once_as_an_error_and_the_others_finish(monkeypatch):
    """MuJoCo reports an error for one simulation of a block's steps (injected: the steps' failures as
    ``mujoco.batch.SimulationError`` leaves them): that run's outcome is given once, status error, message
    "MuJoCo: " and MuJoCo's text, its slot refilled; the others give serial runs' outcomes."""
    from turret_stab import batch

    step = batch._BatchRun._step
    failed: list[int] = []

    def failing(self, half) -> None:
        step(self, half)
        for i, run in enumerate(half.slots):
            if run is not None and run.spec.key == "broken" and not failed:
                half.failed[i] = "injected failure"
                failed.append(i)

    monkeypatch.setattr(batch._BatchRun, "_step", failing)
    specs = [RunSpec("broken", FIG5, {"seed": 2}, 0.15, backend="compiled")]
    specs += [RunSpec(f"seed{s}", FIG5, {"seed": s}, 0.15, backend="compiled") for s in (1, 3, 4)]
    got = _batch(specs, workers=1, slots=2)
    assert failed
    assert (got["broken"].status, got["broken"].message) == ("error", "MuJoCo: injected failure")
    for s in specs[1:]:
        assert _same(got[s.key], perform(s)), s.key


def test_a_run_whose_block_end_raises_ends_once_as_perform_words_it_and_the_others_finish(monkeypatch):
    """Any exception at the end of a run's block (injected once into ClosedLoop.complete_block for seed 2) is that
    run's outcome, given once: status error, message "RuntimeError: injected" as perform() words an exception;
    its slot is refilled and the other runs give serial runs' outcomes."""
    from turret_stab.loop import ClosedLoop

    complete = ClosedLoop.complete_block
    raised: list[int] = []

    def failing(self, rows: int) -> None:
        if self.scenario.seed == 2 and not raised:
            raised.append(rows)
            raise RuntimeError("injected")
        complete(self, rows)

    monkeypatch.setattr(ClosedLoop, "complete_block", failing)
    specs = [RunSpec(f"seed{s}", FIG5, {"seed": s}, 0.15, backend="compiled") for s in (2, 1, 3)]
    got = _batch(specs, workers=1, slots=2)
    assert raised
    broken = got["seed2"]
    assert (broken.status, broken.message, broken.metrics) == ("error", "RuntimeError: injected", None)
    monkeypatch.undo()
    for s in specs[1:]:
        assert _same(got[s.key], perform(s)), s.key


def test_runs_mujoco_resets_in_their_first_step_are_diverged_with_the_serial_runs_warning(monkeypatch, tmp_path):
    """MuJoCo finds a huge acceleration in a run's first step and resets it before its first control sample ends: a
    hull damping of 1e30 N m s/rad (seed 2), a hull spring of 1e30 N m/rad stretched by 1 rad at the start (seed 3).
    No reset is seen by the loop (no later sample): each is diverged with MuJoCo's BADQACC warning (its DOF, its
    text), the serial run's message on that model to the byte; the third run is the serial one. The two broken runs
    are in two halves (in one, their warnings in one call would send them to be run again alone, on their own
    models: test_warnings_of_two_simulations_in_one_call_leave_each_diverged_run_its_own_mujoco_text)."""
    import mujoco

    from turret_stab import batch
    from turret_stab.errors import SimulationError
    from turret_stab.loop import ClosedLoop
    from turret_stab.metrics import MetricsAccumulator
    from turret_stab.scenario import load_model, load_scenario

    monkeypatch.chdir(tmp_path)

    def broken(scenario):
        tm = load_model(scenario, userdata=1, shared=False)
        m = tm.model
        joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hull_yaw")
        if scenario.seed == 2:
            m.dof_damping[m.jnt_dofadr[joint]] = 1e30
        else:
            m.jnt_stiffness[joint] = 1e30
            m.qpos_spring[m.jnt_qposadr[joint]] += 1.0
        return tm

    original = batch._BatchRun.model
    monkeypatch.setattr(batch._BatchRun, "model", lambda self, scenario, validated: (
        broken(scenario) if scenario.seed in (2, 3) else original(self, scenario, validated)))  # fmt: skip
    specs = [RunSpec(f"seed{s}", FIG5, {"seed": s}, SHORT, backend="compiled") for s in (2, 1, 3)]
    got = _batch(specs, slots=3)  # two halves: slots 0 and 1 (seeds 2 and 1), slot 2 (seed 3)
    for seed in (2, 3):
        scenario = load_scenario(FIG5, {"seed": seed, "sim.backend": "compiled"}, duration=SHORT)
        with pytest.raises(SimulationError) as serial:
            ClosedLoop(scenario, turret=broken(scenario)).run(sinks=[MetricsAccumulator(scenario).add])
        assert str(serial.value).startswith("MuJoCo warning mjWARN_BADQACC at t = ")
        assert "(DOF/element 0): the simulation became unstable (MuJoCo: Nan, Inf or huge value in QACC at DOF 0." in (
            str(serial.value))  # fmt: skip
        assert got[f"seed{seed}"].status == "diverged" and got[f"seed{seed}"].message == str(serial.value), seed
    assert _same(got["seed1"], perform(RunSpec("seed1", FIG5, {"seed": 1}, SHORT, backend="compiled")))


def _slow_blocks(monkeypatch, seed: int, seconds: float) -> list[int]:
    """Every block of the runs of ``seed`` takes ``seconds`` s more wall time on the batch's clock (a fake clock:
    the real one plus what the slow blocks added), whatever the machine's speed; the blocks so slowed are counted."""
    from turret_stab import batch
    from turret_stab.loop import ClosedLoop

    added = [0.0]
    slowed: list[int] = []
    real = batch._now
    monkeypatch.setattr(batch, "_now", lambda: real() + added[0])
    prepare = ClosedLoop.prepare_block

    def slow(self, first_step: int = 0) -> None:
        if self.scenario.seed == seed:
            added[0] += seconds
            slowed.append(first_step)
        prepare(self, first_step)

    monkeypatch.setattr(ClosedLoop, "prepare_block", slow)
    return slowed


def test_a_run_past_its_time_limit_is_timeout_between_blocks_and_the_others_equal_serial_runs(monkeypatch):
    """One run (seed 2, three 1 s blocks) takes 60 s more per block on the batch's clock, against a limit of 100 s:
    after its second block it is timeout (worded as a local worker's), its slot is refilled and the other runs,
    one of which shared the batch with it for a block, give serial runs' outcomes to the byte. Without a limit
    the same slow run finishes, as serial."""
    slowed = _slow_blocks(monkeypatch, seed=2, seconds=60.0)
    specs = [RunSpec("slow", FIG5, {"seed": 2}, 2.5, backend="compiled", time_limit=100.0)]
    specs += [RunSpec(f"seed{s}", FIG5, {"seed": s}, 0.1, backend="compiled", time_limit=100.0) for s in (1, 3, 4)]
    got = _batch(specs, workers=2, slots=2)
    assert got["slow"].status == "timeout" and got["slow"].attempts == 1 and got["slow"].metrics is None
    assert got["slow"].message == ("ran past its time limit of 100 s wall time; its simulation was stopped between "
                                   "two blocks of its batch (--run-timeout sets the limit)")  # fmt: skip
    assert slowed == [0, 10_000]  # two blocks (1 s of 1e-4 s steps each): the check follows every block
    for s in specs[1:]:
        assert _same(got[s.key], perform(s)), s.key
    slowed.clear()
    unlimited = RunSpec("slow", FIG5, {"seed": 2}, 2.5, backend="compiled")
    alone = _batch([unlimited], workers=1)["slow"]
    assert slowed == [0, 10_000, 20_000] and _same(alone, perform(unlimited))


def test_run_study_gives_a_batch_the_time_limits_local_workers_get(monkeypatch, tmp_path):
    """run_study's run_timeout (--run-timeout) and its default limit (120 s + 1 ms per step) reach the batch as they
    reach local workers: a run whose blocks take 1,000 s each on the batch's clock is journaled timeout under the
    default limit and under run_timeout=500, and is ok under run_timeout=5000 (the others ok every time)."""
    from turret_stab.study import load_study, run_study

    _slow_blocks(monkeypatch, seed=2, seconds=1000.0)
    study = tmp_path / "study.toml"
    study.write_text(f'name = "limits"\nkind = "monte_carlo"\nbase = "{FIG5}"\nseeds = 3\n\n[[variant]]\n'
                     'name = "plain"\noverrides = {}\n\n[uncertain."friction.coulomb"]\ndistribution = "uniform"\n'
                     "low = 0.04\nhigh = 0.06\n")  # fmt: skip
    statuses = {}
    for limit in (None, 500.0, 5000.0):
        journal = tmp_path / f"{limit}.jsonl"
        executor = BatchExecutor(1, "batch", slots=1)  # one run at a time: only seed 2's blocks are slow
        try:
            run_study(load_study(study), duration=1.5, executor=executor, journal=journal, backend="compiled",
                      run_timeout=limit)  # fmt: skip
        finally:
            executor.close()
        lines = [json.loads(x) for x in journal.read_text().splitlines()[1:]]
        statuses[limit] = {x["key"]: x["status"] for x in lines}
    ok = {"plain/seed=1": "ok", "plain/seed=3": "ok"}
    assert statuses[None] == statuses[500.0] == {**ok, "plain/seed=2": "timeout"}
    assert statuses[5000.0] == {**ok, "plain/seed=2": "ok"}


def test_compare_runs_a_batch_by_default_when_every_run_can_and_says_why_in_one_line_when_not(tmp_path, monkeypatch,
                                                                                              capsys):  # fmt: skip
    """No --executor: the batch when every run can be a simulation of it (provenance says so, nothing on stderr
    about it), results.csv and runs.csv those of --executor local byte for byte; with a run on the Python backend,
    one line saying why and the local runs; --executor local forces local runs without a word."""
    from turret_stab.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "study.toml").write_text(STUDY.format(base=FIG5))
    args = ["compare", "study.toml", "--duration", str(SHORT), "--jobs", "1"]
    said, where = {}, {}
    for name, extra in (("auto", []), ("local", ["--executor", "local"]), ("python", ["--backend", "python"])):
        assert main([*args, "--out", name, *extra]) == 4  # the unstable variant is refused
        said[name] = [x for x in capsys.readouterr().err.splitlines() if "in a batch" in x]
        where[name] = json.loads((tmp_path / name / "provenance.json").read_text())["executor"]
    assert where == {"auto": "mujoco.batch on 1 thread(s) in this process", "local": "1 local worker(s)",
                     "python": "1 local worker(s)"}  # fmt: skip
    assert said["auto"] == said["local"] == []
    assert len(said["python"]) == 1 and said["python"][0].startswith(
        "turret-stab: runs not in a batch (a run is on the Python backend): on local workers instead"
    )
    for name in ("results.csv", "runs.csv"):
        assert (tmp_path / "auto" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name


@pytest.mark.parametrize("extra", [0, 1])
def test_mujoco_calls_on_other_data_under_the_batch_callbacks_leave_the_batchs_runs_untouched(extra):
    """While a batch's callbacks are installed, this thread compiles models and calls mj_forward (a run's set-up):
    a model of another nuserdata whose userdata holds slot 0's identity where the batch keeps it (``extra`` 1),
    and a fresh MjData of the batch's own layout (``extra`` 0, identity 0), reach neither slot 0's run record nor
    its kernels; the batch's own simulation does (the callbacks are live); a simulation of slot 1 (outside a batch of
    one) is counted in the table's ``foreign`` and runs nothing, and so does slot 0's once its row is emptied."""
    import mujoco
    import numpy as np

    from turret_stab import batch
    from turret_stab.loop import ClosedLoop
    from turret_stab.model import installed_callbacks
    from turret_stab.scenario import load_model, load_scenario

    s = load_scenario(TWO_AXIS, {"sim.backend": "compiled"}, duration=0.01)
    tm = load_model(s, userdata=1)
    loop = ClosedLoop(s, turret=tm)
    loop.prepare_block(0)
    rows = np.array([loop.native.plan.address], dtype=np.int64)  # slot 0: this run
    batch.point_table(rows, tm.model)
    record = loop.native.plan.run
    before = record.tobytes()
    spec = mujoco.MjSpec.from_file(str(tm.path))
    spec.nuserdata = tm.model.nuserdata + extra
    passive, control = batch.batch_callbacks()
    try:
        with installed_callbacks(passive.ctypes, control.ctypes, [], inert_elsewhere=True):
            other = spec.compile()
            d = mujoco.MjData(other)
            if extra:
                d.userdata[tm.model.nuserdata - 1] = 1.0  # slot 0's identity, at the batch's index
            with installed_callbacks(None, None, warnings=[]):  # a set-up's call: the batch's callbacks stay
                mujoco.mj_forward(other, d)
            assert record.tobytes() == before and int(batch.TABLE[0]["foreign"]) == 0
            own = mujoco.MjData(tm.model)
            own.qpos[:] = loop.data.qpos
            own.userdata[-1] = 1.0  # a batch simulation of slot 0
            mujoco.mj_forward(tm.model, own)
            assert record.tobytes() != before  # the kernels ran for it (its arrays bound into the record)
            assert int(record[0]["qpos"]) == own.qpos.ctypes.data
            after = record.tobytes()
            outside = mujoco.MjData(tm.model)
            outside.userdata[-1] = 2.0  # slot 1 of a batch of one simulation: counted, nothing run
            mujoco.mj_forward(tm.model, outside)
            assert record.tobytes() == after and int(batch.TABLE[0]["foreign"]) == 2  # its passive and control calls
            rows[0] = 0  # slot 0 emptied (its run ended): its simulation runs nothing
            mujoco.mj_forward(tm.model, own)
            assert record.tobytes() == after and int(batch.TABLE[0]["foreign"]) == 2
    finally:
        batch.TABLE[:] = 0
    del rows


def test_inside_inert_callbacks_this_threads_unset_requests_pass_and_others_still_wait_and_are_refused(monkeypatch):
    """installed_callbacks(inert_elsewhere=True): in the holder's thread installed_callbacks(None, None) leaves the
    callbacks in place at once (it does not wait for the lock the thread holds) and a request for other callbacks
    is an error; another thread still waits and gets a ConcurrentRunError; afterwards the previous ones are back."""
    import threading

    import mujoco

    from turret_stab import ConcurrentRunError, batch, model

    monkeypatch.setattr(model, "MUJOCO_LOCK_TIMEOUT", 0.05)
    passive, control = batch.batch_callbacks()
    previous = mujoco.get_mjcb_passive()
    errors: list[BaseException] = []

    def other_thread() -> None:
        try:
            with model.installed_callbacks(None, None):
                pass
        except BaseException as exc:
            errors.append(exc)

    with model.installed_callbacks(passive.ctypes, control.ctypes, [], inert_elsewhere=True):
        installed = mujoco.get_mjcb_passive()
        with model.installed_callbacks(None, None, warnings=[]):
            assert mujoco.get_mjcb_passive() == installed
        with pytest.raises(RuntimeError, match="inside a batch"), model.installed_callbacks(lambda m, d: None, None):
            pass
        t = threading.Thread(target=other_thread)
        t.start()
        t.join()
        assert len(errors) == 1 and isinstance(errors[0], ConcurrentRunError)
    assert mujoco.get_mjcb_passive() == previous and not model._inert_elsewhere
    with model.installed_callbacks(None, None):  # the lock is free again
        pass


def test_a_run_whose_controller_build_raises_is_its_error_outcome_and_the_study_goes_on():
    """A controller kind of one's own that builds the compiled DiscreteController (so its runs are batch
    simulations) but raises in ``build`` for one run's value (--allow-unstable: no pre-check builds it first). That
    run's outcome is perform()'s (error, the exception's type and text), the others finish in the batch as serial
    runs; with auto nothing falls back to local workers."""
    from dataclasses import dataclass

    from turret_stab import controller
    from turret_stab.params import param

    @dataclass(frozen=True, slots=True, kw_only=True)
    class Picky(controller.ControllerBase):
        gain: float = param(1.0, unit="1", doc="accepted up to 5", gt=0.0)

        def build(self, period, inertia=1.0):
            if self.gain > 5.0:
                raise ValueError(f"gain {self.gain} is too high for a period of {period} s")
            return controller.ControllerSpec().build(period, inertia)

    controller.register("batch_picky")(Picky)
    try:
        specs = [RunSpec(f"seed{s}", FIG5, {"seed": s}, SHORT, backend="compiled") for s in (1, 2)]
        specs.insert(1, RunSpec("picky", FIG5, {"controller": {"kind": "batch_picky", "gain": 10.0}}, SHORT,
                                allow_unstable=True, backend="compiled"))  # fmt: skip
        specs.append(RunSpec("fine", FIG5, {"controller": {"kind": "batch_picky"}}, SHORT, allow_unstable=True,
                             backend="compiled"))  # fmt: skip
        serial = {s.key: perform(s) for s in specs}
        assert serial["picky"].status == "error" and "ValueError: gain 10.0 is too high" in serial["picky"].message
        said: list[str] = []
        for mode in ("batch", "auto"):
            got = _batch(specs, workers=1, slots=2, mode=mode, warn=said.append)
            for s in specs:
                assert _same(got[s.key], serial[s.key]), (mode, s.key)
        assert said == []
    finally:
        controller.CONTROLLERS.pop("batch_picky")


def test_an_interruption_in_set_up_keeps_the_callbacks_until_the_other_halfs_steps_end(monkeypatch):
    """Ctrl-C lands while this thread sets up a run (its loop's construction) and the other half of the batch steps
    on the pool's thread: the KeyboardInterrupt reaches the caller only after those steps, and until they end the
    batch's callbacks, its warning handler and MuJoCo's callback lock stay in place (else the steps would run with
    the callbacks lifted, their warnings in MUJOCO_LOG.TXT, and another thread could install its own for them)."""
    import threading

    from turret_stab import batch, loop, model

    hang = 120.0  # s: only a hang waits that long
    raised = threading.Event()
    seen: list[tuple[bool, bool]] = []
    built = [0]
    init = loop.ClosedLoop.__init__

    def construct(self, *args, **kwargs):
        built[0] += 1
        if built[0] == 3:  # slots 2: run 3 fills half 0's slot while half 1 steps
            raised.set()
            raise KeyboardInterrupt
        init(self, *args, **kwargs)

    def main_waits() -> bool:  # the main thread waits for the steps (a future's wait, a thread's join)
        frame = sys._current_frames().get(threading.main_thread().ident)
        while frame is not None:
            if frame.f_code.co_filename == threading.__file__:
                return True
            frame = frame.f_back
        return False

    step = batch._BatchRun._step

    def stepping(self, half):
        if half.first == 1 and not seen:
            assert raised.wait(hang)
            deadline = time.monotonic() + hang
            while not main_waits() and time.monotonic() < deadline:
                time.sleep(0.001)
            seen.append((bool(model._inert_elsewhere), model._mujoco_lock.locked()))
        step(self, half)

    monkeypatch.setattr(loop.ClosedLoop, "__init__", construct)
    monkeypatch.setattr(batch._BatchRun, "_step", stepping)
    specs = [RunSpec(f"seed{s}", FIG5, {"seed": s}, 0.3 if s == 2 else SHORT, backend="compiled") for s in (1, 2, 3)]
    with pytest.raises(KeyboardInterrupt):
        BatchExecutor(1, "batch", slots=2).execute(specs, lambda o: None)
    assert seen == [(True, True)]
    assert not model._inert_elsewhere and not model._mujoco_lock.locked() and int(batch.TABLE[0]["nsim"]) == 0


def test_a_plugin_that_registers_a_kind_then_fails_to_import_is_each_runs_first_import_error(tmp_path):
    """A plugin file registers a friction kind, then raises (a name it lacks). perform() in a fresh process (a local
    worker's first run) says the plugin's own error; the batch imports it once for the study, so its runs say that
    error too, not what a second import of the half-run module says (the kind "already registered")."""
    from turret_stab.friction import FRICTION_MODELS

    plugin = tmp_path / "halfway.py"
    plugin.write_text('from dataclasses import dataclass\n\nfrom turret_stab.friction import register\n\n\n'
                      '@register("batch_halfway")\n@dataclass(frozen=True)\nclass Halfway:\n'
                      "    level: float = 0.05\n\n\nsgn(1.0)\n")  # fmt: skip
    broken = [RunSpec(f"broken{s}", FIG5, {"seed": s}, SHORT, backend="compiled", plugins=(str(plugin),))
              for s in (1, 2)]  # fmt: skip
    specs = [RunSpec("seed3", FIG5, {"seed": 3}, SHORT, backend="compiled"), *broken]
    try:
        fresh = {}
        for s in specs:
            FRICTION_MODELS.pop("batch_halfway", None)  # as in a process that never imported it
            fresh[s.key] = perform(s)
        assert fresh["broken1"].message == (f"plugin {plugin}: cannot import it (NameError: name 'sgn' is not defined "
                                            "at halfway.py:12)")  # fmt: skip
        FRICTION_MODELS.pop("batch_halfway", None)
        got = _batch(specs, workers=1, slots=2)
        for s in specs:
            assert _same(got[s.key], fresh[s.key]), s.key
    finally:
        FRICTION_MODELS.pop("batch_halfway", None)


def test_warnings_of_two_simulations_in_one_call_leave_each_diverged_run_its_own_mujoco_text(tmp_path):
    """Two MJCF copies of the paper's turret with a hull spring too stiff for the timestep: at 1e14 N m/rad MuJoCo
    warns of a huge control, then resets the simulation (which clears its warning counters); at 3e13 it only warns of
    a huge control and the run finishes. With both in one half of the batch (one stepping call), the diverged run's
    message quotes its own first MuJoCo warning, as the serial run's does, not the other's; every outcome is the
    serial run's."""
    xml = (Path(__file__).resolve().parents[1] / "mjcf" / "turret_azimuth.xml").read_text()
    joint = '<joint name="hull_yaw" type="hinge"/>'
    assert xml.count(joint) == 1
    models = {}
    for stiffness in ("1e14", "3e13"):
        models[stiffness] = tmp_path / f"stiff{stiffness}.xml"
        stiff = f'<joint name="hull_yaw" type="hinge" stiffness="{stiffness}"/>'
        models[stiffness].write_text(xml.replace(joint, stiff))
    specs = [RunSpec("resets", FIG5, {"seed": 1, "sim.model": str(models["1e14"])}, 0.3, backend="compiled"),
             RunSpec("warns", FIG5, {"seed": 2, "sim.model": str(models["3e13"])}, 0.3, backend="compiled"),
             RunSpec("plain", FIG5, {"seed": 3}, SHORT, backend="compiled")]  # fmt: skip
    serial = {s.key: perform(s) for s in specs}
    assert serial["resets"].status == "diverged" and serial["warns"].ok and serial["plain"].ok
    assert "(MuJoCo: Nan, Inf or huge value in CTRL at ACTUATOR 0." in serial["resets"].message
    for workers in (1, 2):
        got = _batch(specs, workers=workers, slots=4)  # halves of 2: "resets" and "warns" step in one call
        for s in specs:
            assert _same(got[s.key], serial[s.key]), (workers, s.key)


def test_a_simulation_error_raised_in_a_runs_set_up_or_between_its_blocks_is_diverged_as_serial():
    """A hull profile of one's own (Python, called per block, so its runs are batch simulations) raises
    SimulationError past a time: at t = 0 (the loop's construction, as the slot is filled) or at 1.2 s (the second
    block's commands, between blocks). Each outcome is perform()'s: diverged with its message, not an error."""
    import math
    from dataclasses import dataclass

    from turret_stab.disturbance import HULL_PROFILES, register
    from turret_stab.errors import SimulationError
    from turret_stab.params import param

    @dataclass(frozen=True, slots=True, kw_only=True)
    class Cutoff:
        until: float = param(1.0, unit="s", doc="the last time with a rate", ge=0.0)

        def rate(self, time: float) -> float:
            if time > self.until:
                raise SimulationError(f"the hull's rate is not known after {self.until} s", time=time, signal="hull")
            return 0.01 * math.sin(2.0 * math.pi * 3.0 * time)

    register("batch_cutoff")(Cutoff)
    try:
        specs = [RunSpec(f"until{u}", FIG5, {"hull": {"kind": "batch_cutoff", "until": u}}, 1.5, backend="compiled")
                 for u in (0.0, 1.2)]  # fmt: skip
        specs.append(RunSpec("plain", FIG5, {"seed": 3}, SHORT, backend="compiled"))
        serial = {s.key: perform(s) for s in specs}
        assert [serial[k].status for k in ("until0.0", "until1.2", "plain")] == ["diverged", "diverged", "ok"]
        got = _batch(specs, workers=1, slots=2)
        for s in specs:
            assert _same(got[s.key], serial[s.key]), s.key
    finally:
        HULL_PROFILES.pop("batch_cutoff")


def test_the_batch_runs_with_one_blas_thread_and_gives_them_back(monkeypatch):
    """BLAS threads spin on the cores the batch's threads step on: while the batch runs (its set-ups, its blocks),
    every BLAS library loaded has one thread; after it, as many as before."""
    import numpy as np
    import scipy.linalg
    from threadpoolctl import threadpool_info, threadpool_limits

    import turret_stab.batch as batch

    np.dot(np.ones((2, 2)), np.ones((2, 2)))
    scipy.linalg.expm(np.eye(2))  # (numpy's and scipy's BLAS both loaded)
    seen: list[list[int]] = []
    real = batch._BatchRun._refill

    def refill(self, half):
        seen.append([lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"])
        return real(self, half)

    monkeypatch.setattr(batch._BatchRun, "_refill", refill)
    with threadpool_limits(limits=2, user_api="blas"):  # (what a 2-core machine has; CI's may have more)
        before = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
        outcomes = _batch([RunSpec(f"s{i}", FIG5, {"seed": i}, SHORT, backend="compiled") for i in range(3)])
        after = [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    assert {o.status for o in outcomes.values()} == {"ok"}
    assert before and all(n == 2 for n in before) and after == before
    assert seen and all(threads == [1] * len(before) for threads in seen)


_FRESH_BATCH = """
import json, sys
import numpy as np
from threadpoolctl import threadpool_info
import turret_stab.batch as batch
from turret_stab.execution import RunSpec

np.dot(np.ones((2, 2)), np.ones((2, 2)))
def blas():
    return [lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"]
loaded, before, seen, real = "scipy.linalg" in sys.modules, blas(), [], batch._BatchRun._refill
def refill(self, half):
    seen.append(blas())
    return real(self, half)
batch._BatchRun._refill = refill
outcomes = []
specs = [RunSpec(f"s{i}", sys.argv[1], {"seed": i}, 0.05, backend="compiled") for i in range(3)]
batch.BatchExecutor(2, mode="batch").execute(specs, outcomes.append)
print(json.dumps([loaded, "scipy.linalg" in sys.modules, before, seen, blas(), [o.status for o in outcomes]]))
"""


def test_a_blas_library_loaded_by_the_batchs_first_set_up_has_one_thread_too():
    """Through the API in a fresh process numpy's BLAS is loaded and scipy's is not: the first run's set-up
    loads it (scipy.linalg, scipy.signal) inside the limit, which threadpoolctl only applies to the libraries
    loaded when it is entered; scipy's BLAS then ran the batch with all its threads."""
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    env["OPENBLAS_NUM_THREADS"] = "2"  # (two BLAS threads before the batch, whatever this machine has)
    proc = subprocess.run([sys.executable, "-c", _FRESH_BATCH, FIG5], capture_output=True, text=True, env=env,
                          timeout=600, check=True)  # fmt: skip
    loaded, loaded_after, before, seen, after, statuses = json.loads(proc.stdout.splitlines()[-1])
    assert not loaded and loaded_after and before == [2] and statuses == ["ok"] * 3
    assert seen and all(threads == [1, 1] for threads in seen)  # numpy's and scipy's
    assert after == [2, 2]
