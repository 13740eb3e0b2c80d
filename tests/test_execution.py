"""Fault-tolerant study execution: failed runs recorded, dead workers replaced, interrupted studies resumed,
the same results from every executor."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import SCENARIOS

from turret_stab.errors import ScenarioError
from turret_stab.execution import (
    STOP_TIMEOUT,
    InProcess,
    Journal,
    LocalPool,
    Outcome,
    ProgressLine,
    RunSpec,
    _worker_main,
    local_executor,
    perform,
)
from turret_stab.study import load_study, run_study

FIG5 = str(SCENARIOS / "paper_fig5.toml")
UNSTABLE = {"controller.num": [1.509e8, 1.509e8 * 103.6]}  # 1000x the paper's gain
SHORT = 0.05  # s of simulated time per run: these tests are about execution, not physics


def spec(key: str, **overrides) -> RunSpec:
    return RunSpec(key, FIG5, overrides, SHORT)


def test_perform_records_each_kind_of_failure_with_its_message():
    ok = perform(spec("ok"))
    assert ok.status == "ok" and ok.metrics["window_s"] == pytest.approx([0.01, SHORT])
    refused = perform(spec("unstable", **UNSTABLE))
    assert refused.status == "refused" and "UNSTABLE" in refused.message and refused.metrics is None
    bad = perform(spec("bad", **{"controller.gain": -1.0}))
    assert bad.status == "error" and "controller.gain: unknown key" in bad.message
    diverged = perform(RunSpec("diverged", FIG5, UNSTABLE, SHORT, allow_unstable=True))
    assert diverged.status == "diverged" and "diverged" in diverged.message.lower()


def test_local_executor_uses_the_cores_and_caps_jobs_above_them_with_a_warning():
    cores = len(os.sched_getaffinity(0))
    warnings: list[str] = []
    assert local_executor(None).workers == cores
    assert local_executor(cores + 3, warn=warnings.append).workers == cores
    assert warnings == [f"--jobs {cores + 3} is more than the {cores} available cores: using {cores}"]
    assert local_executor(cores, warn=warnings.append).workers == cores and len(warnings) == 1  # as many: no warning
    assert isinstance(local_executor(1), InProcess)
    with pytest.raises(ValueError, match="workers: expected an integer >= 1"):
        LocalPool(0)


def _collect(executor, specs) -> dict[str, Outcome]:
    got: dict[str, Outcome] = {}
    try:
        executor.execute(specs, lambda o: got.__setitem__(o.key, o))
    finally:
        executor.close()
    return got


def _collect_open(executor, specs) -> dict[str, Outcome]:
    """Like :func:`_collect`, leaving the executor's workers running."""
    got: dict[str, Outcome] = {}
    executor.execute(specs, lambda o: got.__setitem__(o.key, o))
    return got


def _dying_worker(conn) -> None:
    """A worker that dies (SIGKILL) whenever it is handed the run named "doomed"."""

    class Conn:
        def recv(self):
            item = conn.recv()
            if item is not None and item.key == "doomed":
                os.kill(os.getpid(), signal.SIGKILL)
            return item

        def send(self, x):
            conn.send(x)

    _worker_main(Conn())


class DyingPool(LocalPool):
    worker_main = staticmethod(_dying_worker)


@pytest.mark.processes
def test_a_run_that_kills_its_worker_twice_is_recorded_and_the_others_finish():
    specs = [spec("a", seed=1), spec("doomed"), spec("b", seed=2), spec("c", seed=3)]
    got = _collect(DyingPool(2), specs)
    assert set(got) == {"a", "doomed", "b", "c"}
    assert got["doomed"].status == "killed" and got["doomed"].attempts == 2
    assert got["doomed"].message == "its worker died twice (killed by SIGKILL)"
    reference = _collect(InProcess(), [s for s in specs if s.key != "doomed"])
    for key in "abc":
        assert got[key].ok and got[key].metrics == reference[key].metrics


@pytest.mark.processes
def test_a_worker_killed_from_outside_costs_one_retry_and_changes_no_result():
    import multiprocessing

    specs = [spec(f"s{i}", seed=i) for i in range(6)]
    got: dict[str, Outcome] = {}
    killed = []

    def done(outcome: Outcome) -> None:
        got[outcome.key] = outcome
        if not killed:  # after the first result, SIGKILL every worker: the busy ones lose their run
            for child in multiprocessing.active_children():
                os.kill(child.pid, signal.SIGKILL)
                killed.append(child.pid)

    with LocalPool(2) as pool:
        pool.execute(specs, done)
        assert len(multiprocessing.active_children()) >= 2  # the workers stay for the next execute
    assert killed and set(got) == {s.key for s in specs}
    assert all(o.ok for o in got.values())
    assert 1 <= sum(o.attempts == 2 for o in got.values()) <= 2  # at most the runs in flight were retried
    reference = _collect(InProcess(), specs)
    assert {k: o.metrics for k, o in got.items()} == {k: o.metrics for k, o in reference.items()}
    assert multiprocessing.active_children() == []  # every worker stopped


def _stopping_worker(conn) -> None:
    """A worker that stops itself (SIGSTOP, as a swapped-out machine or a debugger would) on the run "frozen"."""

    class Conn:
        def recv(self):
            item = conn.recv()
            if item is not None and item.key == "frozen":
                os.kill(os.getpid(), signal.SIGSTOP)
            return item

        def send(self, x):
            conn.send(x)

    _worker_main(Conn())


class StoppingPool(LocalPool):
    worker_main = staticmethod(_stopping_worker)


@pytest.mark.processes
def test_a_stopped_worker_is_a_timeout_after_the_runs_limit_and_is_replaced_while_the_others_finish():
    import dataclasses
    import multiprocessing

    limit = 10.0  # s; a short run on a warm worker takes well under 1 s
    specs = [dataclasses.replace(spec(k, seed=i), time_limit=limit) for i, k in enumerate(["a", "frozen", "b", "c"])]
    pool = StoppingPool(2)
    warm = _collect_open(pool, [spec("warm1", seed=7), spec("warm2", seed=8)])  # both workers imported everything
    assert all(o.ok for o in warm.values())
    start = time.monotonic()
    got = _collect(pool, specs)
    assert time.monotonic() - start >= limit
    assert got["frozen"].status == "timeout" and got["frozen"].attempts == 1
    assert "time limit of 10 s" in got["frozen"].message and "--run-timeout" in got["frozen"].message
    reference = _collect(InProcess(), [s for s in specs if s.key != "frozen"])
    for key in "abc":
        assert got[key].ok and got[key].metrics == reference[key].metrics
    assert multiprocessing.active_children() == []  # the stopped worker was killed, not left behind


def test_a_runs_time_limit_grows_with_its_steps_and_is_not_part_of_the_journals_fingerprint():
    import dataclasses

    from turret_stab.execution import fingerprint, time_limit
    from turret_stab.study import run_time_limit

    assert time_limit(0) == 120.0 and time_limit(100_000) == pytest.approx(220.0)  # 120 s + 1 ms per step
    assert run_time_limit(Path(FIG5), {}, None, None) == pytest.approx(120.0 + 1e-3 * 100_000)  # 10 s at 1e-4 s
    assert run_time_limit(Path(FIG5), {"sim.timestep": 5e-5}, 1.0, None) == pytest.approx(120.0 + 1e-3 * 20_000)
    assert run_time_limit(Path(FIG5), {}, None, 7.5) == 7.5  # --run-timeout
    one = spec("a")
    assert fingerprint([one], {}) == fingerprint([dataclasses.replace(one, time_limit=5.0)], {})
    assert fingerprint([one], {}) != fingerprint([dataclasses.replace(one, duration=1.0)], {})


def test_the_journal_resumes_only_its_own_study_and_drops_a_line_cut_by_a_kill(tmp_path):
    path = tmp_path / "results.jsonl"
    journal = Journal(path, "abc")
    with journal.open(resume=False) as f:
        journal.append(f, Outcome("one", "ok", metrics={"rate_rms": 0.1}))
        journal.append(f, Outcome("two", "diverged", message="boom"))
    path.write_text(path.read_text() + '{"key": "three", "sta')  # killed while writing
    loaded = journal.load()
    assert loaded == {
        "one": Outcome("one", "ok", metrics={"rate_rms": 0.1}),
        "two": Outcome("two", "diverged", message="boom"),
    }
    with journal.open(resume=True) as f:
        journal.append(f, Outcome("three", "ok", metrics={}))
    lines = path.read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[3])["key"] == "three"
    with pytest.raises(ScenarioError, match="belongs to a different study"):
        Journal(path, "other").load()
    path.write_text(path.read_text().replace('"two"', '"two", "extra": 1'))
    with pytest.raises(ScenarioError, match="line 3 is not a run record"):
        journal.load()


def test_progress_counts_failures_and_gives_an_eta_from_this_sessions_rate(monkeypatch):
    """The ETA is "?" until 3 runs of this session finished, then the rate since the first of them: the
    first run's 60 s (workers starting, numba compiling) are not taken for the time of every run."""
    import io

    clock = iter([-5.0, 1000.0, 1060.0, 1070.0, 1080.0, 1090.0])  # monotonic() has an arbitrary origin
    monkeypatch.setattr(time, "monotonic", lambda: next(clock))
    stream = io.StringIO()
    line = ProgressLine(stream, every=0.0)
    line.begin(total=12, already=2)  # t = 1000
    line.update(Outcome("a", "ok"))  # t = 1060: the first run of this session
    line.update(Outcome("b", "refused", message="UNSTABLE"))  # t = 1070
    line.update(Outcome("c", "ok"))  # t = 1080: 2 runs in the 20 s since the first: 10 s a run, 7 to go
    line.update(Outcome("d", "ok"))  # t = 1090: 3 runs in 30 s, 6 to go
    assert stream.getvalue().splitlines() == [
        "turret-stab: [3/12], elapsed 1m00s, ETA ?",
        "turret-stab: run b refused: UNSTABLE",
        "turret-stab: [4/12], 1 failed, elapsed 1m10s, ETA ?",
        "turret-stab: [5/12], 1 failed, elapsed 1m20s, ETA 1m10s",  # elapsed / runs would say 3m07s
        "turret-stab: [6/12], 1 failed, elapsed 1m30s, ETA 1m00s",
    ]
    line.done = line.total
    assert line.text(2000.0).endswith("ETA 0m00s")  # finished


def _ignore_sigterm(conn) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    conn.send("ready")
    time.sleep(60)


@pytest.mark.processes
def test_a_worker_that_ignores_sigterm_is_killed_once_the_2_s_stop_timeout_is_over():
    """The README: workers stop "within 2 s". Terminate, wait, terminate again, wait, then SIGKILL."""
    import multiprocessing

    from turret_stab.execution import _stop, _Worker

    context = multiprocessing.get_context("fork")
    parent, child = context.Pipe()
    process = context.Process(target=_ignore_sigterm, args=(child,), daemon=True)
    process.start()
    assert parent.recv() == "ready"
    start = time.monotonic()
    _stop([_Worker(process, parent, spec=RunSpec("busy", FIG5, {}))])
    stopped = time.monotonic() - start
    assert process.exitcode == -signal.SIGKILL
    assert 2.0 <= stopped < 2.5  # measured 2.0 s: the two waits of 1 s, then the kill


def test_resuming_an_empty_journal_starts_it_with_its_header(tmp_path):
    """A kill between creating ``results.jsonl`` and writing its header leaves an empty file."""
    path = tmp_path / "results.jsonl"
    path.write_text("")
    journal = Journal(path, "abc")
    assert journal.load() == {}
    with journal.open(resume=True) as f:
        journal.append(f, Outcome("one", "ok", metrics={}))
    assert json.loads(path.read_text().splitlines()[0]) == {"fingerprint": "abc"}
    assert journal.load() == {"one": Outcome("one", "ok", metrics={})}


def test_progress_off_a_terminal_is_a_line_every_ten_seconds_and_one_at_the_end(monkeypatch):
    import io

    clock = iter([0.0, 0.0, 5.0, 15.0, 20.0, 24.9, 26.0])  # made, begun, then a run finished at each time
    monkeypatch.setattr(time, "monotonic", lambda: next(clock))
    stream = io.StringIO()
    line = ProgressLine(stream)  # every 10 s by default
    line.begin(total=5)
    for key in "abcde":
        line.update(Outcome(key, "ok"))
    done = [text.split(",")[0] for text in stream.getvalue().splitlines()]
    assert done == ["turret-stab: [1/5]", "turret-stab: [2/5]", "turret-stab: [5/5]"]  # at 5 s, 15 s (10 s on), end


@pytest.mark.parametrize(
    ("seconds", "text"),
    [(0.4, "0m00s"), (59.6, "1m00s"), (3599.0, "59m59s"), (3600.0, "1h00m"), (3725.0, "1h02m"), (90061.0, "25h01m"),
     (math.inf, "?"), (math.nan, "?")],
)  # fmt: skip
def test_the_progress_clock_reads_minutes_and_seconds_below_an_hour_then_hours_and_minutes(seconds, text):
    from turret_stab.execution import _clock

    assert _clock(seconds) == text


STUDY = """name = "exec"
base = "{base}"
reference = "plain"
seeds = {seeds}

[[variant]]
name = "plain"
overrides = {{}}

[[variant]]
name = "unstable"
overrides = {{ "controller.num" = [1.509e8, 1.5633e10] }}

[[variant]]
name = "feedback"
overrides = {{ "compensation.observer" = "", "controller.feedback" = "measured" }}
"""


def write_study(folder: Path, seeds: int = 2) -> Path:
    path = folder / "study.toml"
    path.write_text(STUDY.format(base=FIG5, seeds=seeds))
    return path


def test_refused_runs_are_rows_with_failures_and_the_rest_is_summarized(tmp_path):
    rows = {r["variant"]: r for r in run_study(load_study(write_study(tmp_path)), duration=SHORT)}
    assert rows["unstable"]["runs"] == [] and rows["unstable"]["summary"] == {}
    assert [(f["seed"], f["status"]) for f in rows["unstable"]["failures"]] == [(1, "refused"), (2, "refused")]
    assert len(rows["plain"]["runs"]) == 2 and rows["plain"]["failures"] == []
    assert rows["plain"]["summary"]["rate_rms"]["n"] == 2
    assert rows["unstable"]["vs_reference"]["rate_rms"]["n"] == 0


def cli(*args: str, cwd: Path, **kwargs) -> subprocess.CompletedProcess:
    """``turret-stab ARGS`` in a new process; a study on the Python backend and local workers (these are their
    mechanics; test_batch.py has the batch's): the mechanics do not depend on the backend, and it spares every
    process numba's start-up (test_backends.py runs compiled workers)."""
    backend = ["--backend", "python", "--executor", "local"] if args[:1] == ("compare",) else []
    return subprocess.run([sys.executable, "-m", "turret_stab", *args, *backend], cwd=cwd, capture_output=True,
                          text=True, timeout=300, **kwargs)  # fmt: skip


@pytest.mark.processes
def test_a_study_with_failed_runs_writes_its_results_names_them_and_exits_4(tmp_path):
    study = write_study(tmp_path)
    done = cli("compare", str(study), "--out", "out", "--duration", str(SHORT), "--jobs", "2", cwd=tmp_path)
    assert done.returncode == 4, done.stderr
    assert "failed run: unstable seed 1: refused: closed loop" in done.stderr
    assert "2 run(s) failed; the results leave them out" in done.stderr
    runs = (tmp_path / "out" / "runs.csv").read_text().splitlines()
    assert sum(",refused," in r for r in runs) == 2 and len(runs) == 1 + 6
    assert "2 (2 failed)" not in done.stdout and "0 (2 failed)" in done.stdout


def _interrupt_after(args: list[str], cwd: Path, journal: Path, lines: int, sig: int) -> tuple[int, str, float]:
    """Start ``turret-stab *args`` in a session of its own, send ``sig`` once ``journal`` has ``lines`` lines;
    (exit code, stderr, seconds from the signal to the exit)."""
    proc = subprocess.Popen([sys.executable, "-m", "turret_stab", *args, "--backend", "python",
                             "--executor", "local"], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not journal.exists() or len(journal.read_text().splitlines()) < lines):
        time.sleep(0.02)
    os.kill(proc.pid, sig)
    sent = time.monotonic()
    _, err = proc.communicate(timeout=60)
    stopped = time.monotonic() - sent
    assert _session_processes(proc.pid) == []  # nothing of its session is left running
    return proc.returncode, err, stopped


@pytest.mark.processes
def test_an_interrupted_study_stops_its_workers_fast_and_resumes_to_the_uninterrupted_result(tmp_path):
    """Ctrl-C, then SIGTERM during the resumed study, then a last resume: the files equal those of a study
    run in one go in this process (--jobs 1), byte for byte."""
    study = write_study(tmp_path, seeds=8)  # 24 runs: 21 left when the signal goes (a busy machine's latency)
    args = ["compare", str(study), "--duration", "0.3"]
    whole = cli(*args, "--out", "whole", "--jobs", "1", cwd=tmp_path)
    assert whole.returncode == 4, whole.stderr
    journal = tmp_path / "part" / "results.jsonl"
    code, err, stopped = _interrupt_after([*args, "--out", "part", "--jobs", "2"], tmp_path, journal, 3, signal.SIGINT)
    assert code == 130 and stopped < STOP_TIMEOUT + 1.0, err  # workers terminated, not waited for
    assert "--resume finishes the study" in err
    first = len(journal.read_text().splitlines()) - 1
    assert 2 <= first < 24 and not (tmp_path / "part" / "results.json").exists()
    refused = cli(*args, "--out", "part", cwd=tmp_path)
    assert refused.returncode == 2 and "holds a partial study: --resume finishes it" in refused.stderr
    resume = [*args, "--out", "part", "--jobs", "2", "--resume"]
    if first < 20:
        code, err, stopped = _interrupt_after(resume, tmp_path, journal, first + 3, signal.SIGTERM)
        assert code == 143 and stopped < STOP_TIMEOUT + 1.0, err
        assert f"[{first + 1}/24]" in err  # the runs resumed from the journal count as done
    done = cli(*resume, cwd=tmp_path)
    assert done.returncode == 4, done.stderr
    lines = journal.read_text().splitlines()
    assert len(lines) == 1 + 24 and len({json.loads(x)["key"] for x in lines[1:]}) == 24  # each run once
    for name in ("results.json", "results.csv", "runs.csv"):
        assert (tmp_path / "part" / name).read_bytes() == (tmp_path / "whole" / name).read_bytes(), name


def _session_processes(session: int, wait: float = 1.0) -> list[str]:
    """The processes of ``session`` still running after ``wait`` s (multiprocessing's resource tracker
    leaves when it sees its parent's pipe close, a moment after the parent)."""
    deadline = time.monotonic() + wait
    while True:
        ps = subprocess.run(["ps", "-o", "stat=,args=", "-s", str(session)], capture_output=True, text=True)
        left = [line for line in ps.stdout.splitlines() if not line.startswith("Z")]  # zombies have ended
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.05)


@pytest.mark.processes
def test_resume_refuses_a_folder_without_a_journal_and_force_starts_over(tmp_path, monkeypatch):
    from turret_stab.cli import main

    study = write_study(tmp_path, seeds=1)
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "notes.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    assert main(["compare", str(study), "--out", "out", "--resume", "--duration", str(SHORT), "--jobs", "1"]) == 2
    assert (tmp_path / "out" / "notes.txt").exists()
    assert main(["compare", str(study), "--out", "out", "--force", "--duration", str(SHORT), "--jobs", "1"]) == 4
    assert not (tmp_path / "out" / "notes.txt").exists() and (tmp_path / "out" / "results.json").exists()
    other = cli("compare", str(study), "--out", "out", "--resume", "--seeds", "3", "--duration", str(SHORT),
                "--jobs", "1", cwd=tmp_path)  # fmt: skip
    assert other.returncode == 2 and "belongs to a different study or settings" in other.stderr
