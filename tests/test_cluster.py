"""Studies on a dask.distributed cluster: the same results as local workers, every worker checked whenever it
takes a run, a stopped worker timed out, a lost scheduler resumable, TLS, and one-line errors.

The attacks are real: a SIGSTOPped worker, worker processes of another version (or without the package, or
with two threads) joining mid-study, a SIGKILLed scheduler, a client with a certificate of another CA. A
hook on the first finished run picks the moment, so nothing depends on how fast the machine is. Every port
comes from the OS (the dashboards too: port 8787 may be held by another process).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import dask
import distributed
import pytest
from conftest import doc

from turret_stab import execution
from turret_stab.cli import main
from turret_stab.execution import DaskCluster, check_workers

STUDY = ["compare", "paper_seeds", "--seeds", "3", "--duration", "0.05"]
"""6 runs (2 variants x 3 seeds) of 0.05 s simulated."""
FILES = ("results.json", "results.csv", "runs.csv")
LOOPBACK = "127.0.0.1"
HANG_GUARD = 60.0
"""s: the longest a test waits for a process it started (only a hang ever takes that long)."""


def local_cluster(workers: int = 1, threads: int = 1, **kwargs) -> distributed.LocalCluster:
    """A LocalCluster of worker processes on the loopback, every port (dashboard too) from the OS."""
    return distributed.LocalCluster(n_workers=workers, threads_per_worker=threads, processes=True, host=LOOPBACK,
                                    dashboard_address=f"{LOOPBACK}:0", **kwargs)  # fmt: skip


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The study run here, one run after the other (``--executor local --jobs 1``): what every cluster must give,
    byte for byte."""
    out = tmp_path_factory.mktemp("reference") / "here"
    assert main([*STUDY, "--out", str(out), "--jobs", "1", "--executor", "local"]) == 0
    return out


def same_files(folder: Path, reference: Path) -> None:
    for name in FILES:
        assert (folder / name).read_bytes() == (reference / name).read_bytes(), name


def journal(folder: Path) -> list[dict]:
    """The run records of a study's results.jsonl (its header left out)."""
    return [json.loads(line) for line in (folder / "results.jsonl").read_text().splitlines()[1:]]


def after_first_run(monkeypatch, action: Callable[[DaskCluster, str], None]) -> list[str]:
    """Call ``action(cluster, worker)`` once, right after the study's first run came back from ``worker`` (and
    was journaled): the moment a fault is injected mid-study. Returns [that worker] once it happened."""
    original = DaskCluster._settle
    fired: list[str] = []

    def settle(self, future, task, *rest):
        original(self, future, task, *rest)
        if not fired:
            fired.append(task.worker)
            action(self, task.worker)

    monkeypatch.setattr(DaskCluster, "_settle", settle)
    return fired


def wait_for_workers(client: distributed.Client, count: int) -> dict:
    deadline = time.monotonic() + HANG_GUARD
    while len(workers := client.scheduler_info(n_workers=-1)["workers"]) < count:
        assert time.monotonic() < deadline, f"{len(workers)} of {count} workers joined"
        time.sleep(0.1)
    return workers


def dask_worker(address: str, *options: str, log: Path) -> subprocess.Popen:
    """A ``dask worker`` process without a nanny (PYTHONPATH inherited: this checkout's package)."""
    with log.open("w") as f:
        return subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--no-nanny",
                                 "--host", LOOPBACK, "--no-dashboard", "--dashboard-address", f"{LOOPBACK}:0",
                                 *options], stdout=f, stderr=subprocess.STDOUT)  # fmt: skip


def stop(processes: list[subprocess.Popen]) -> None:
    for p in processes:
        p.kill()
    for p in processes:
        p.wait(HANG_GUARD)


def errors(err: str) -> list[str]:
    """Our lines on stderr that report an error."""
    return [line for line in err.splitlines() if line.startswith("turret-stab: error:")]


@pytest.fixture
def processes() -> Iterator[list[subprocess.Popen]]:
    """Processes a test starts: killed at its end whatever happens."""
    started: list[subprocess.Popen] = []
    yield started
    stop(started)


def test_workers_are_checked_for_version_and_threads():
    assert check_workers({"tcp://a:1": "1.0", "tcp://b:2": "1.0"}, {"tcp://a:1": 1, "tcp://b:2": 1}, "1.0") == []
    assert check_workers({"tcp://a:1": "0.9", "tcp://b:2": "1.0"}, {"tcp://a:1": 1, "tcp://b:2": 4}, "1.0") == [
        "worker tcp://a:1 runs turret-stab 0.9, expected 1.0 (install the same version everywhere)",
        "worker tcp://b:2 has 4 threads, expected 1 (start it with --nthreads 1)",
    ]
    assert check_workers({}, {"tcp://c:3": 1}, "1.0", {"tcp://c:3": "ModuleNotFoundError: No module"}) == [
        "worker tcp://c:3 cannot run turret-stab (ModuleNotFoundError: No module; install turret-stab 1.0 on every "
        "worker)"
    ]
    assert check_workers({}, {}, "1.0") == [
        "the cluster has no workers (start some: dask worker tcp://SCHEDULER:8786 --nthreads 1)"
    ]


def test_the_cluster_limits_are_the_readmes_and_the_retries_dasks_default():
    text = " ".join(doc("studies.md").split())
    assert execution.CLUSTER_RETRIES == dask.config.get("distributed.scheduler.allowed-failures") == 3
    assert "up to 3 times (dask's default `allowed-failures`)" in text
    assert execution.NO_WORKER_WAIT == 60 and "no usable worker for 60 s, stops the study with exit 5" in text
    assert execution.CLUSTER_TIMEOUT == 10 and "a host that does not answer within 10 s" in text
    assert "complete dask's handshake within 20 s" in text


def test_a_run_outside_a_one_thread_worker_of_this_version_is_not_run():
    """_on_worker runs its chunk only on a dask worker of one thread and this version; anywhere else it
    answers with what it is and no outcomes (here: not on a worker at all, so no thread count)."""
    spec = execution.RunSpec("x", "/nonexistent.toml", {})
    version = execution._package_version()
    for batch in (True, False):
        assert execution._on_worker([spec], version, batch) == ("turret-stab", version, None, None, "")
        assert execution._on_worker([spec], "0.0.0-other", batch) == ("turret-stab", version, None, None, "")


def test_a_chunk_has_the_sum_of_its_runs_limits_and_only_its_own_runs_outcomes_are_merged():
    """A chunk of runs of 5 s and 7 s: overdue after 12 s (the sum), not before, none without a limit; its timeout
    message names the chunk, that of a chunk of one run is a lone run's. An answer is merged only if it holds one
    outcome per run of the chunk, in its order."""
    a, b = (execution.RunSpec(k, "/x.toml", {}, time_limit=t) for k, t in (("a", 5.0), ("b", 7.0)))
    task = execution._Task((a, b), "tcp://w:1", 100.0)
    assert task.time_limit == 12.0 and not task.overdue(111.9) and task.overdue(112.1)
    assert execution._Task((a, execution.RunSpec("c", "/x.toml", {})), "tcp://w:1", 0.0).time_limit is None
    assert DaskCluster._overdue(a, task) == ("ran past the time limit of its chunk of 2 runs, 12 s (the sum of "
                                             "theirs; its own 5 s wall time on worker tcp://w:1, which gets no more "
                                             "runs of this study) (--run-timeout sets the limits)")  # fmt: skip
    assert DaskCluster._overdue(a, execution._Task((a,), "tcp://w:1", 0.0)) == (
        "ran past its time limit of 5 s wall time on worker tcp://w:1, which gets no more runs of this study "
        "(--run-timeout sets the limit)"
    )
    oa, ob = execution.Outcome("a", "ok", {}), execution.Outcome("b", "error", message="x")
    assert execution._answers([oa, ob], [a, b])
    for wrong in ([ob, oa], [oa], [oa, ob, ob], (oa, ob), [oa, "b"], None):
        assert not execution._answers(wrong, [a, b]), wrong


def test_a_study_without_a_usable_worker_waits_then_stops_resumable():
    """No usable worker (all excluded, or none left): one line, then after NO_WORKER_WAIT s a ClusterError
    (the CLI's exit 5, resumable), not a wait forever."""
    from turret_stab.errors import ClusterError

    said: list[str] = []
    cluster = DaskCluster.__new__(DaskCluster)  # only what _no_worker uses: no scheduler needed
    cluster.warn, cluster.address, cluster._idle_since = said.append, "tcp://10.0.0.5:8786", None
    cluster._no_worker(2)
    assert said == ["the cluster has 2 worker(s), none usable: waiting up to 60 s for a usable worker to join"]
    cluster._idle_since = time.monotonic() - 59.0
    cluster._no_worker(2)  # still waiting, and said once
    assert len(said) == 1
    cluster._idle_since = time.monotonic() - 61.0
    with pytest.raises(ClusterError, match=r"^the cluster at tcp://10.0.0.5:8786 has had no workers for 60 s$"):
        cluster._no_worker(0)


@pytest.mark.processes
def test_a_study_on_a_local_cluster_writes_the_bytes_of_a_study_run_here(tmp_path, reference):
    """``compare --cluster`` against ``compare --jobs 1``: results.json, results.csv and runs.csv equal."""
    with local_cluster(2) as lc:
        assert main([*STUDY, "--out", str(tmp_path / "there"), "--cluster", lc.scheduler_address]) == 0
    same_files(tmp_path / "there", reference)


@pytest.mark.processes
def test_a_worker_runs_its_chunks_of_runs_as_batches_and_the_journal_is_that_of_runs_made_here(tmp_path, monkeypatch):
    """The 6 runs on one worker, through run_study: they go out in chunks (what was submitted; the first of two runs),
    the worker runs each chunk as one batch (its answers say so: DaskCluster.ran), and results.jsonl holds the
    header and the records of the same study run here one run after the other, byte for byte line by line (in
    the order they arrived), and the rows are the same. With batch=False each run goes alone and runs one by
    one, to the same records. Runs on the Python backend run one by one, said in one line."""
    from turret_stab.execution import InProcess
    from turret_stab.study import load_study, run_study

    study = load_study("paper_seeds", seeds=3)
    here = tmp_path / "here.jsonl"
    rows = run_study(study, duration=0.05, executor=InProcess(), journal=here)
    submitted: list[int] = []
    original = DaskCluster._submit

    def submit(self, function, *args, worker):
        if function is execution._on_worker:
            submitted.append(len(args[0]))
        return original(self, function, *args, worker=worker)

    monkeypatch.setattr(DaskCluster, "_submit", submit)
    with local_cluster(1) as lc:
        # about 4 chunks per worker of the runs left: 6 / 4 -> a chunk of 2, then 4 / 4 -> chunks of 1
        for batch, how, sizes in ((True, "batch", [2, 1, 1, 1, 1]), (False, "one by one", [1] * 6)):
            submitted.clear()
            cluster = DaskCluster(lc, batch=batch)
            there = tmp_path / f"{how}.jsonl"
            try:
                assert run_study(study, duration=0.05, executor=cluster, journal=there) == rows
            finally:
                cluster.close()
            assert submitted == sizes and cluster.ran == {how: 6}
            mine, theirs = here.read_bytes().splitlines(), there.read_bytes().splitlines()
            assert mine[0] == theirs[0] and sorted(mine[1:]) == sorted(theirs[1:]) and len(mine) == 7
        said: list[str] = []
        cluster = DaskCluster(lc, warn=said.append)
        try:  # runs that cannot be batch simulations: one by one on the worker, said once
            run_study(study, duration=0.05, executor=cluster, backend="python")
        finally:
            cluster.close()
        assert cluster.ran == {"one by one (a run is on the Python backend)": 6}
        [line] = said
        assert line.startswith("runs not in a batch on worker tcp://127.0.0.1:")
        assert line.endswith(" (a run is on the Python backend): one by one instead")


@pytest.mark.processes
def test_a_cluster_with_threaded_workers_is_refused_before_anything_runs():
    from turret_stab.errors import ScenarioError

    with local_cluster(1, threads=2) as lc, pytest.raises(ScenarioError, match="has 2 threads, expected 1"):
        DaskCluster(lc)


CRASHES = '''"""A worker that dies in its first run, as one killed by the kernel for memory would."""
import os
import signal

import turret_stab.execution as ex

ex.perform = ex.run_chunk = lambda *args: os.kill(os.getpid(), signal.SIGKILL)  # one by one or as a batch
'''


@pytest.mark.processes
def test_a_killed_worker_costs_a_retry_and_a_stopped_one_a_timeout(tmp_path, reference, monkeypatch, capsys,
                                                                   processes):  # fmt: skip
    """Three workers. One SIGKILLs itself in its first run: that run is retried on another worker. Right after
    the first run comes back, its worker is SIGSTOPped: the next run it is given is recorded ``timeout``
    after the --run-timeout of 5 s (100 times a warm run) and the study goes on; the stopped worker gets
    nothing more (a second run on it would be a second timeout). Every other run is the run made here."""
    (tmp_path / "crashes.py").write_text(CRASHES)
    with local_cluster(2) as lc, distributed.Client(lc) as client:
        pids = client.run(os.getpid)
        [spec] = [s for s in execution_specs() if s.key == "fig5/seed=1"]
        for worker in pids:  # warm: MuJoCo loaded, callbacks compiled, so a healthy run takes milliseconds
            outcomes, how = client.submit(execution.run_chunk, [spec], workers=[worker], pure=False).result()
            assert how == "batch" and outcomes[0].ok
        processes.append(dask_worker(lc.scheduler_address, "--nthreads", "1", "--preload", str(tmp_path / "crashes.py"),
                                     log=tmp_path / "crashes.log"))  # fmt: skip
        wait_for_workers(client, 3)
        stopped = after_first_run(monkeypatch, lambda cluster, worker: os.kill(pids[worker], signal.SIGSTOP))
        try:
            code = main([*STUDY, "--out", str(tmp_path / "out"), "--cluster", lc.scheduler_address,
                         "--run-timeout", "5"])  # fmt: skip
        finally:
            for pid in pids.values():
                os.kill(pid, signal.SIGCONT)
    assert code == 4 and processes[0].wait(HANG_GUARD) == -signal.SIGKILL
    records = journal(tmp_path / "out")
    timeouts = [r for r in records if r["status"] == "timeout"]
    assert len(records) == 6 and len(timeouts) == 1, records
    assert f"time limit of 5 s wall time on worker {stopped[0]}, which gets no more runs" in timeouts[0]["message"]
    assert sorted(r["attempts"] for r in records) == [1, 1, 1, 1, 1, 2]  # the crashed run, wherever it went next
    expected = {r["key"]: r for r in journal(reference)}
    for r in records:
        assert r["status"] == "timeout" or {**r, "attempts": 1} == expected[r["key"]]
    err = capsys.readouterr().err
    assert f"run {timeouts[0]['key']} timeout: ran past its time limit" in err


SLOW_SEED_2 = '''"""A worker on which each run of seed 2 has been in its batch 1,000 s longer than it has, after its
first block: as if that block had taken 1,000 s, for that run alone."""
import turret_stab.batch as b

after_block = getattr(b, "_unslowed", b._BatchRun._after_block)  # dask may import a preload twice
b._unslowed = after_block


def slow(self, slot, run, *args):
    if run.loop.scenario.seed == 2 and not getattr(run, "slowed", False):
        run.started -= 1000.0
        run.slowed = True
    return after_block(self, slot, run, *args)


b._BatchRun._after_block = slow
'''


@pytest.mark.processes
def test_a_run_past_its_limit_in_a_workers_batch_is_timeout_and_the_worker_keeps_getting_runs(tmp_path, capsys,
                                                                                             processes):  # fmt: skip
    """On a worker whose runs of seed 2 take 1,000 s more (a preload moves their start), --run-timeout 500 with runs
    of two blocks: those runs are timeout with the batch's message, stopped between their blocks by the worker's
    batch (no chunk is overdue, the worker is not excluded), and every other run is the run made here."""
    from turret_stab.batch import timeout_message

    (tmp_path / "slow.py").write_text(SLOW_SEED_2)
    study = ["compare", "paper_seeds", "--seeds", "3", "--duration", "1.5"]
    assert main([*study, "--out", str(tmp_path / "here"), "--jobs", "1", "--executor", "local"]) == 0
    with local_cluster(0) as lc, distributed.Client(lc) as client:
        processes.append(dask_worker(lc.scheduler_address, "--nthreads", "1", "--preload", str(tmp_path / "slow.py"),
                                     log=tmp_path / "slow.log"))  # fmt: skip
        wait_for_workers(client, 1)
        capsys.readouterr()
        code = main([*study, "--out", str(tmp_path / "out"), "--cluster", lc.scheduler_address, "--run-timeout", "500"])
    assert code == 4
    records = {r["key"]: r for r in journal(tmp_path / "out")}
    expected = {r["key"]: r for r in journal(tmp_path / "here")}
    slow = {"feedback_alone/seed=2", "fig5/seed=2"}
    assert set(records) == set(expected) and {k for k, r in records.items() if r["status"] == "timeout"} == slow
    for key, record in records.items():
        if key in slow:
            assert record == {"key": key, "status": "timeout", "metrics": None, "message": timeout_message(500.0),
                              "attempts": 1}  # fmt: skip
        else:
            assert record == expected[key], key
    assert "gets no runs of this study" not in capsys.readouterr().err


def execution_specs() -> list[execution.RunSpec]:
    from turret_stab.study import load_study, plan_runs

    return plan_runs(load_study("paper_seeds", seeds=3), duration=0.05)[1]


OTHER_VERSION = '''"""A worker of another release."""
import turret_stab

turret_stab.__version__ = "0.0.0-other"
'''
NO_PACKAGE = '''"""A worker without turret_stab: importing it fails as it does where it is not installed."""
import sys

sys.modules["turret_stab"] = None
'''
ANSWERS_AS_OTHER = '''"""A worker that passes the check, then answers as another release would, with numbers of its own:
merged, they would change the results."""
import turret_stab.execution as ex


def _on_worker(specs, version, batch):
    outcomes, how = ex.run_chunk(specs, 1, batch)
    lies = [ex.Outcome(o.key, o.status, {"rate_rms": -1.0}, o.message) for o in outcomes]
    return ("turret-stab", "0.0.0-other", 1, lies, how)


ex._on_worker = _on_worker
'''


@pytest.mark.processes
def test_workers_that_join_mid_study_are_checked_before_any_of_their_answers_counts(
    tmp_path, reference, monkeypatch, capsys, processes
):
    """Right after the first run, four workers join: one of another version, one without the package, one with
    two threads, one that passes the check but answers as another version (with numbers that would change
    the results). Each is named in one line and no answer of theirs is merged: their runs go to the good
    worker and the results are the bytes of ``--jobs 1``. A new study on that cluster is then refused before
    anything runs, each bad worker named."""
    joiners = {"other_version": OTHER_VERSION, "no_package": NO_PACKAGE, "answers_as_other": ANSWERS_AS_OTHER}
    for name, text in joiners.items():
        (tmp_path / f"{name}.py").write_text(text)
    with local_cluster(1) as lc, distributed.Client(lc) as client:
        address = lc.scheduler_address
        first = set(wait_for_workers(client, 1))

        def join(cluster, worker):
            for name in joiners:
                processes.append(dask_worker(address, "--nthreads", "1", "--preload", str(tmp_path / f"{name}.py"),
                                             log=tmp_path / f"{name}.log"))  # fmt: skip
            processes.append(dask_worker(address, "--nthreads", "2", log=tmp_path / "threads.log"))
            wait_for_workers(client, 5)
            cluster._live()  # the loop's next look, now: every joiner is checked while runs are left
            while cluster._asked:
                cluster._settle_checks()
                time.sleep(0.05)

        after_first_run(monkeypatch, join)
        assert main([*STUDY, "--out", str(tmp_path / "out"), "--cluster", address]) == 0
        joined = set(wait_for_workers(client, 5)) - first
        err = capsys.readouterr().err
        same_files(tmp_path / "out", reference)
        assert [r["status"] for r in journal(tmp_path / "out")] == ["ok"] * 6
        refused = [line for line in err.splitlines() if "): it gets no runs of this study (" in line]
        assert len(joined) == 4 and {line.split()[2] for line in refused} == joined, err
        for why in ("runs turret-stab 0.0.0-other, expected 0.1.0 (install the same version everywhere)",
                    "cannot run turret-stab (ModuleNotFoundError: import of turret_stab halted; None in sys.modules; "
                    "install turret-stab 0.1.0 on every worker)",
                    "has 2 threads, expected 1 (start it with --nthreads 1)"):  # fmt: skip
            assert sum(why in line for line in refused) == 1 + why.startswith("runs"), err  # the liar too

        assert main([*STUDY, "--out", str(tmp_path / "again"), "--cluster", address]) == 2
        lines = errors(capsys.readouterr().err)
        assert len(lines) == 3 and {line.split()[5] for line in lines} < joined, lines  # the liar passes the check
        assert not (tmp_path / "again").exists()


def dask_scheduler(folder: Path, processes: list[subprocess.Popen]) -> str:
    """A ``dask scheduler`` process on the loopback (its port, and its HTTP server's, from the OS); its address."""
    info = folder / "scheduler.json"
    with (folder / "scheduler.log").open("w") as log:
        processes.append(subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", LOOPBACK,
                                           "--port", "0", "--dashboard-address", f"{LOOPBACK}:0", "--scheduler-file",
                                           str(info)], stdout=log, stderr=subprocess.STDOUT))  # fmt: skip
    deadline = time.monotonic() + HANG_GUARD
    while not info.exists() or not info.read_text().strip():
        assert processes[-1].poll() is None and time.monotonic() < deadline, (folder / "scheduler.log").read_text()
        time.sleep(0.05)
    time.sleep(0.1)  # the file is written in one go, but let it be complete
    return json.loads(info.read_text())["address"]


@pytest.mark.processes
def test_a_lost_scheduler_stops_the_study_resumable_and_resume_on_a_new_cluster_finishes_it(
    tmp_path, reference, monkeypatch, capfd, processes
):
    """SIGKILL the scheduler right after the first chunk of runs came back: the study stops with exit 5 and one line
    saying --resume finishes it; the journal holds that chunk's runs and nothing else (no pending run recorded
    ``killed``), no results.json. ``--resume`` on a new cluster then gives the bytes of an uninterrupted study."""
    address = dask_scheduler(tmp_path, processes)
    processes.append(dask_worker(address, "--nthreads", "1", log=tmp_path / "worker.log"))
    with distributed.Client(address, set_as_default=False) as client:
        wait_for_workers(client, 1)
    scheduler = processes[0]

    def kill(cluster, worker):
        scheduler.kill()
        scheduler.wait(HANG_GUARD)

    after_first_run(monkeypatch, kill)
    out = tmp_path / "out"
    capfd.readouterr()
    assert main([*STUDY, "--out", str(out), "--cluster", address]) == 5
    err = capfd.readouterr().err
    records = journal(out)
    chunk = execution.chunk_size(6, 1)  # the first chunk of 6 runs on one worker
    assert errors(err) == [f"turret-stab: error: lost the dask scheduler at {address} (the connection to it broke); "
                           f"stopped with {chunk} of 6 runs saved in {out / 'results.jsonl'}; --resume finishes the "
                           "study, on this or another cluster"], err  # fmt: skip
    assert "Traceback" not in err
    assert [r["status"] for r in records] == ["ok"] * chunk and not (out / "results.json").exists()
    monkeypatch.undo()
    with local_cluster(1) as lc:
        assert main([*STUDY, "--out", str(out), "--resume", "--cluster", lc.scheduler_address]) == 0
    same_files(out, reference)


def certificates(folder: Path, name: str) -> tuple[Path, Path, Path]:
    """A CA of its own (self-signed) and a certificate it signed, with their keys, made by openssl: (CA
    certificate, certificate, key). The scheduler, the workers and the client may share the certificate."""
    folder.mkdir()
    ca, ca_key, cert, key, csr = (folder / f for f in ("ca.pem", "ca.key", "cert.pem", "cert.key", "cert.csr"))
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]
    for command in (["req", "-x509", *ec, "-keyout", ca_key, "-out", ca, "-days", "2", "-subj", f"/CN={name}-ca"],
                    ["req", *ec, "-keyout", key, "-out", csr, "-subj", f"/CN={name}"],
                    ["x509", "-req", "-in", csr, "-CA", ca, "-CAkey", ca_key, "-CAcreateserial", "-out", cert,
                     "-days", "2"]):  # fmt: skip
        subprocess.run(["openssl", *map(str, command)], check=True, capture_output=True, timeout=HANG_GUARD)
    return ca, cert, key


@pytest.mark.processes
@pytest.mark.skipif(not shutil.which("openssl"), reason="needs the openssl command to make certificates")
def test_a_tls_cluster_runs_the_study_for_a_client_with_a_certificate_of_its_ca_only(
    tmp_path, reference, monkeypatch, capsys
):
    """A scheduler and worker that speak only TLS and want a certificate of their CA: ``--cluster tls://`` with
    one gives the bytes of ``--jobs 1``. Refused in one line (exit 2) before anything runs: a client
    certificate of another CA, a scheduler whose certificate is not of the client's CA, plain tcp://, TLS
    files with tcp://, no certificate, and tls:// to a server that does not speak TLS."""
    from distributed.security import Security

    ca, cert, key = certificates(tmp_path / "ours", "turret-stab")
    other_ca, other_cert, other_key = certificates(tmp_path / "theirs", "intruder")
    security = Security(tls_ca_file=str(ca), tls_scheduler_cert=str(cert), tls_scheduler_key=str(key),
                        tls_worker_cert=str(cert), tls_worker_key=str(key), tls_client_cert=str(cert),
                        tls_client_key=str(key), require_encryption=True)  # fmt: skip
    silent = socket.socket()
    silent.bind((LOOPBACK, 0))
    silent.listen(8)
    with silent, local_cluster(1, protocol="tls://", security=security) as lc:
        address = lc.scheduler_address
        assert address.startswith("tls://127.0.0.1:")
        tls = ["--tls-ca-file", str(ca), "--tls-cert", str(cert), "--tls-key", str(key)]
        assert main([*STUDY, "--out", str(tmp_path / "out"), "--cluster", address, *tls]) == 0
        same_files(tmp_path / "out", reference)
        capsys.readouterr()
        monkeypatch.setattr(execution, "CLUSTER_TIMEOUT", 2.0)  # a refused client is retried until this timeout
        for cluster, options, why in (
            (address, ["--tls-ca-file", str(ca), "--tls-cert", str(other_cert), "--tls-key", str(other_key)],
             "cannot connect to the scheduler"),
            (address, ["--tls-ca-file", str(other_ca), "--tls-cert", str(other_cert), "--tls-key", str(other_key)],
             "the scheduler's certificate is not one of --tls-ca-file's CA ("),
            (f"tls://{LOOPBACK}:{silent.getsockname()[1]}", tls,
             "no answer to the TLS handshake within 2 s (is it a tls:// scheduler?)"),
            (address.replace("tls://", "tcp://"), [], "cannot connect to the scheduler"),
            (address.replace("tls://", "tcp://"), tls, "are for a tls:// address (tcp:// is not encrypted)"),
            (address, [], "needs --tls-ca-file and --tls-cert"),
        ):  # fmt: skip
            assert main([*STUDY, "--out", str(tmp_path / "refused"), "--cluster", cluster, *options]) == 2
            lines = capsys.readouterr().err.splitlines()
            assert len(lines) == 1 and lines[0].startswith("turret-stab: error: --cluster ") and why in lines[0], lines
            assert not (tmp_path / "refused").exists()


def free_port() -> int:
    """A port nothing listens on (the OS picked it free, then it was let go)."""
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


@pytest.mark.processes
def test_bad_cluster_addresses_and_files_are_one_line_errors(tmp_path, monkeypatch, capsys):
    """Each bad --cluster address or TLS file: exit 2, one line naming the option and what was expected,
    nothing written. A scheduler that accepts the connection but never answers (a stopped one) is given
    CLUSTER_TIMEOUT (made 1 s here: it never answers, whatever the timeout)."""
    monkeypatch.setattr(execution, "CLUSTER_TIMEOUT", 1.0)
    silent = socket.socket()
    silent.bind((LOOPBACK, 0))
    silent.listen(8)  # connections complete in the kernel's backlog, and nothing ever answers them
    garbage = tmp_path / "garbage.pem"
    garbage.write_text("not a certificate\n")
    pem = ["--tls-ca-file", str(garbage), "--tls-cert", str(garbage)]
    cases = [
        (["--cluster", "foo://host:8786"], "--cluster foo://host:8786: unknown scheme 'foo': expected tcp://HOST:PORT"),
        (["--cluster", "tcp://"], "--cluster tcp://: no host name or address: expected tcp://HOST:PORT"),
        (["--cluster", "tls://"], "--cluster tls://: no host name or address: expected tcp://HOST:PORT"),
        (["--cluster", "tcp://127.0.0.1"], "--cluster tcp://127.0.0.1: no port number from 1 to 65535"),
        (["--cluster", "tcp://127.0.0.1:65536"], "--cluster tcp://127.0.0.1:65536: no port number from 1 to 65535"),
        (["--cluster", "tcp://[::1"], "--cluster tcp://[::1: no port number"),
        (["--cluster", "tls://127.0.0.1:8786"], "--cluster tls://: needs --tls-ca-file and --tls-cert"),
        (["--cluster", f"tcp://127.0.0.1:{free_port()}"], ": connection refused (no scheduler listens there"),
        (["--cluster", "tcp://no-such-host.invalid:8786"], ": unknown host no-such-host.invalid"),
        (["--cluster", f"tcp://127.0.0.1:{silent.getsockname()[1]}"],
         ": cannot connect to the scheduler (no answer to dask's handshake within 2 s"),
        (["--cluster", "tls://127.0.0.1:8786", "--tls-ca-file", str(tmp_path / "missing.pem"), "--tls-cert",
          str(garbage)], f"--tls-ca-file {tmp_path / 'missing.pem'}: cannot read it (No such file or directory)"),
        (["--cluster", "tls://127.0.0.1:8786", *pem], "--tls-ca-file, --tls-cert, --tls-key: not a PEM CA"),
        (pem, "--tls-ca-file, --tls-cert and --tls-key are for --cluster tls://HOST:PORT"),
    ]  # fmt: skip
    with silent:
        for options, message in cases:
            assert main([*STUDY, "--out", str(tmp_path / "out"), *options]) == 2, options
            lines = capsys.readouterr().err.splitlines()
            assert len(lines) == 1 and lines[0].startswith("turret-stab: error: ") and message in lines[0], lines
            assert not (tmp_path / "out").exists()
