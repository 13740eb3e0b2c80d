"""Running many scenario runs: in this process, on spawned local workers, with a journal and progress.

A study is a list of :class:`RunSpec` (a scenario path, its overrides, a duration): this module runs
them and hands back one :class:`Outcome` per spec, whatever happens to the runs:

* A run that the stability pre-check refuses (``refused``), that diverges (``diverged``) or that
  raises (``error``) is an outcome with its status and message; the others go on.
* Local workers are spawned processes (MuJoCo's callbacks are process-global, so never threads or
  forks), each running one run at a time. A worker that dies (SIGKILL, out of memory, a crash in C)
  costs only the run it held: the worker is replaced and the run retried once, then recorded as
  ``killed``.
* Ctrl-C, SIGTERM, SIGHUP or SIGQUIT reaches the caller as usual (KeyboardInterrupt, SystemExit; see
  :mod:`turret_stab.interrupts`); the workers ignore the terminal's signals (SIGINT, SIGHUP, SIGQUIT),
  and on the way out every worker is terminated, then killed, within :data:`STOP_TIMEOUT` s.
* A :class:`Journal` (``results.jsonl``) gets every outcome as soon as it is known, one flushed and
  fsynced line each, so an interrupted study loses no finished run and can be resumed.
"""

from __future__ import annotations

import hashlib
import json
import math
import multiprocessing
import os
import signal
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Protocol, TextIO

from . import interrupts
from .errors import ScenarioError, short_repr

STATUSES = ("ok", "refused", "diverged", "error", "killed", "timeout")
"""What became of a run: ran; refused by the stability pre-check; diverged (SimulationError); raised
anything else; its worker died twice; it ran past its time limit (its worker was killed and replaced)."""
SINGLE_THREADED = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
"""The environment of a local worker: one BLAS thread. A run's matrices are tiny, and BLAS threads
that spin on every core made two workers on two cores no faster than one (measured: 0.79x)."""
STOP_TIMEOUT = 2.0
"""s: how long stopping the workers may take (terminate, then kill)."""
TIME_LIMIT_BASE = 120.0
"""s: the part of a run's time limit that does not grow with its size (start-up, compilation, outputs)."""
TIME_LIMIT_PER_STEP = 1e-3
"""s per MuJoCo step of a run's time limit: 1,000 steps/s, 30 times slower than the slowest backend
measured (the two-axis model on Python, about 30,000 steps/s on one core)."""


def time_limit(steps: int) -> float:
    """The wall-clock time (s) a run of ``steps`` MuJoCo steps may take on a worker before it is recorded
    ``timeout``: :data:`TIME_LIMIT_BASE` + :data:`TIME_LIMIT_PER_STEP` x steps (``--run-timeout`` replaces it)."""
    return TIME_LIMIT_BASE + TIME_LIMIT_PER_STEP * steps


@dataclass(frozen=True)
class RunSpec:
    """One run: ``load_scenario(base, overrides, duration=duration)``, pre-checked unless ``allow_unstable``.

    ``key`` names the run uniquely within its study (``variant/seed=3``).
    """

    key: str
    base: str
    overrides: dict[str, Any]
    duration: float | None = None
    allow_unstable: bool = False
    backend: str | None = None
    """``sim.backend`` for the run (``--backend``); None keeps the scenario's."""
    time_limit: float | None = None
    """Wall-clock s the run may take on a worker (:func:`time_limit`); None: no limit. Not part of what the
    run is: a journal resumes with another limit."""


@dataclass(frozen=True)
class Outcome:
    """What a run gave: ``status`` (one of :data:`STATUSES`), its metrics when ``ok``, else a message."""

    key: str
    status: str
    metrics: dict[str, Any] | None = None
    message: str = ""
    attempts: int = 1

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def perform(spec: RunSpec) -> Outcome:
    """Run ``spec`` here and now; every failure but an interruption becomes an outcome."""
    from .errors import SimulationError
    from .runner import run
    from .scenario import load_scenario
    from .stability import closed_loop_poles

    try:
        overrides = spec.overrides if spec.backend is None else {**spec.overrides, "sim.backend": spec.backend}
        scenario = load_scenario(spec.base, overrides, duration=spec.duration)
        if not spec.allow_unstable:
            check = closed_loop_poles(scenario)
            if not check.stable:
                return Outcome(spec.key, "refused", message=check.message())
        return Outcome(spec.key, "ok", metrics=run(scenario).metrics)
    except SimulationError as exc:
        return Outcome(spec.key, "diverged", message=str(exc))
    except ScenarioError as exc:
        return Outcome(spec.key, "error", message="; ".join(exc.problems))
    except Exception as exc:  # a study records any failure of one run and goes on
        interrupts.check()  # ... but not a signal's exception that surfaced wrapped (in an ImportError, say)
        return Outcome(spec.key, "error", message=f"{type(exc).__name__}: {exc}")


class Executor(Protocol):
    """Runs specs and calls ``done`` with each outcome as it arrives (in any order)."""

    workers: int

    def execute(self, specs: Sequence[RunSpec], done: Callable[[Outcome], None]) -> None: ...

    def close(self) -> None: ...


class InProcess:
    """Every run in this process, one after the other (``--jobs 1``)."""

    workers = 1

    def execute(self, specs: Sequence[RunSpec], done: Callable[[Outcome], None]) -> None:
        for spec in specs:
            done(perform(spec))

    def close(self) -> None:
        pass


def _worker_main(conn: Any) -> None:
    """A local worker: receive a spec, send back its outcome, until told to stop or the parent goes."""
    for sig in (signal.SIGINT, signal.SIGHUP, signal.SIGQUIT):  # the terminal's signals are the parent's to handle
        signal.signal(sig, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # the parent's way of stopping a worker
    while True:
        try:
            spec = conn.recv()
        except (EOFError, OSError):
            return
        if spec is None:
            return
        conn.send(perform(spec))


@dataclass
class _Worker:
    process: Any
    conn: Any
    spec: RunSpec | None = None
    started: float = 0.0
    """time.monotonic() when ``spec`` was sent."""

    def overdue(self, now: float) -> bool:
        limit = None if self.spec is None else self.spec.time_limit
        return limit is not None and now - self.started > limit


def _death(process: Any) -> str:
    code = process.exitcode
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


class LocalPool:
    """``workers`` spawned processes, one run each at a time; a dead worker is replaced and its run retried
    once. The processes start with the first :meth:`execute` and stay for the next ones (a tuning's
    batches) until :meth:`close` (or the end of a ``with`` block); an interrupted or failed
    :meth:`execute` stops them all on the way out."""

    def __init__(self, workers: int) -> None:
        if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
            raise ValueError(f"workers: expected an integer >= 1 (got {short_repr(workers)})")
        self.workers = workers
        self._context = multiprocessing.get_context("spawn")
        self._pool: list[_Worker] = []

    worker_main = staticmethod(_worker_main)
    """What each worker process runs (a module-level function of one Connection)."""

    def _start(self) -> _Worker:
        parent, child = self._context.Pipe()
        process = self._context.Process(target=self.worker_main, args=(child,), daemon=True)
        saved = {k: os.environ.get(k) for k in SINGLE_THREADED}
        os.environ.update(SINGLE_THREADED)  # inherited by the spawned interpreter before it imports numpy
        try:
            process.start()
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        child.close()
        return _Worker(process, parent)

    def execute(self, specs: Sequence[RunSpec], done: Callable[[Outcome], None]) -> None:
        queue = deque(specs)
        attempts: dict[str, int] = {}
        pool = self._pool
        try:
            while len(pool) < min(self.workers, len(queue)):
                pool.append(self._start())
            while queue or any(w.spec is not None for w in pool):
                for w in pool:
                    if w.spec is None and queue:
                        w.spec = queue.popleft()
                        attempts[w.spec.key] = attempts.get(w.spec.key, 0) + 1
                        w.started = time.monotonic()
                        w.conn.send(w.spec)
                interrupts.check()  # a signal whose exception was lost on its way
                busy = [w for w in pool if w.spec is not None]
                ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=1.0))
                now = time.monotonic()
                for i, w in enumerate(pool):
                    if w.spec is not None and not w.conn.poll() and w.overdue(now):  # stopped, swapped out or stuck
                        spec, w.spec = w.spec, None
                        w.process.kill()
                        w.process.join(STOP_TIMEOUT)
                        w.conn.close()
                        pool[i] = self._start()
                        done(Outcome(spec.key, "timeout", message=f"ran past its time limit of {spec.time_limit:.0f} "
                                     "s wall time; its worker was killed (--run-timeout sets the limit)",
                                     attempts=attempts[spec.key]))  # fmt: skip
                        continue
                    if w.spec is None or not (w.conn in ready or w.process.sentinel in ready):
                        continue
                    spec, w.spec = w.spec, None
                    try:
                        outcome = w.conn.recv() if w.conn.poll() else None
                    except (EOFError, OSError):
                        outcome = None
                    if outcome is not None:
                        done(Outcome(**{**asdict(outcome), "attempts": attempts[spec.key]}))
                        continue
                    w.process.join(STOP_TIMEOUT)
                    why = _death(w.process)
                    w.conn.close()
                    pool[i] = self._start()
                    if attempts[spec.key] < 2:
                        queue.appendleft(spec)
                    else:
                        done(Outcome(spec.key, "killed", message=f"its worker died twice ({why})", attempts=2))
        except BaseException:
            self.close()  # interrupted or failed: no worker outlives it
            raise

    def close(self) -> None:
        """Stop the workers (they are kept between :meth:`execute` calls, e.g. a tuning's batches)."""
        _stop(self._pool)
        self._pool.clear()

    def __enter__(self) -> LocalPool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _stop(pool: Iterable[_Worker]) -> None:
    """Tell idle workers to leave, terminate busy ones, kill whatever is left after STOP_TIMEOUT."""
    pool = list(pool)
    for w in pool:
        try:
            if w.spec is None:
                w.conn.send(None)
            else:
                w.process.terminate()
        except (OSError, ValueError):
            pass
    deadline = time.monotonic() + STOP_TIMEOUT / 2
    for w in pool:
        w.process.join(max(0.0, deadline - time.monotonic()))
    for w in pool:
        if w.process.is_alive():
            w.process.terminate()
    deadline = time.monotonic() + STOP_TIMEOUT / 2
    for w in pool:
        w.process.join(max(0.0, deadline - time.monotonic()))
        if w.process.is_alive():
            w.process.kill()
            w.process.join(0.1)
        w.conn.close()


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def local_executor(jobs: int | None, warn: Callable[[str], None] | None = None) -> Executor:
    """``jobs`` local workers (default: the available cores; more than that is capped, with a warning);
    one job runs in this process."""
    cores = available_cores()
    if jobs is None:
        jobs = cores
    elif jobs > cores:
        if warn is not None:
            warn(f"--jobs {jobs} is more than the {cores} available cores: using {cores}")
        jobs = cores
    return InProcess() if jobs <= 1 else LocalPool(jobs)


def fingerprint(specs: Sequence[RunSpec], about: dict[str, Any]) -> str:
    """sha256 of what the runs are (every spec, and ``about``): a journal is resumed only by the same study."""
    doc = {"about": about, "specs": [{k: v for k, v in asdict(s).items() if k != "time_limit"} for s in specs]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


class Journal:
    """``results.jsonl``: a header line (``fingerprint``), then one line per outcome, flushed and fsynced.

    :meth:`load` gives the outcomes already there (a truncated last line, from a kill mid-write, is
    dropped); a journal of a different study is a :class:`ScenarioError`.
    """

    def __init__(self, path: Path, fingerprint: str) -> None:
        self.path = Path(path)
        self.fingerprint = fingerprint

    def load(self) -> dict[str, Outcome]:
        lines = self.path.read_text(encoding="utf-8").splitlines(keepends=True)
        if not lines:
            return {}
        try:
            header = json.loads(lines[0])
        except json.JSONDecodeError:
            header = None
        if not isinstance(header, dict) or header.get("fingerprint") != self.fingerprint:
            why = "the journal belongs to a different study or settings (its runs, seeds or duration differ)"
            raise ScenarioError([f"{self.path}: {why}: --force starts the study over"])
        out: dict[str, Outcome] = {}
        for number, line in enumerate(lines[1:], start=2):
            try:
                record = json.loads(line)
                outcome = Outcome(**record)
            except (json.JSONDecodeError, TypeError) as exc:
                if number == len(lines) and not line.endswith("\n"):
                    break  # cut short by a kill while it was written: that run is simply missing
                raise ScenarioError([f"{self.path}: line {number} is not a run record ({exc})"]) from None
            out[outcome.key] = outcome
        return out

    def open(self, resume: bool) -> TextIO:
        """The journal for appending; a fresh one (with its header) unless ``resume``."""
        if resume and self.path.exists() and self.path.stat().st_size > 0:
            text = self.path.read_text(encoding="utf-8")
            f = self.path.open("a", encoding="utf-8")
            if not text.endswith("\n"):  # drop the cut line so the next record starts clean
                f.close()
                self.path.write_text(text[: text.rfind("\n") + 1], encoding="utf-8")
                f = self.path.open("a", encoding="utf-8")
            return f
        f = self.path.open("w", encoding="utf-8")
        self._write(f, {"fingerprint": self.fingerprint})
        return f

    @staticmethod
    def _write(f: TextIO, record: dict[str, Any]) -> None:
        f.write(json.dumps(record, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())

    def append(self, f: TextIO, outcome: Outcome) -> None:
        self._write(f, asdict(outcome))


class JournaledRuns:
    """Runs specs on an executor, each outcome journaled as it arrives and reported to ``progress``; with
    ``resume`` the outcomes already in the journal are reused instead of run again. Use as a context
    manager (the journal is closed on the way out, whatever happens)."""

    def __init__(
        self,
        executor: Executor,
        journal: Path | None = None,
        fingerprint: str = "",
        resume: bool = False,
        progress: ProgressLine | None = None,
    ) -> None:
        self.executor, self.progress = executor, progress
        self.book = Journal(journal, fingerprint) if journal is not None else None
        self.outcomes: dict[str, Outcome] = {}
        if self.book is not None and resume and self.book.path.exists():
            self.outcomes = self.book.load()
        self._file = self.book.open(resume) if self.book is not None else None

    def __enter__(self) -> JournaledRuns:
        return self

    def __exit__(self, *exc: object) -> None:
        if self._file is not None:
            self._file.close()

    def begin(self, total: int, already: int = 0) -> None:
        if self.progress is not None:
            self.progress.begin(total, already)

    def run(self, specs: Sequence[RunSpec]) -> dict[str, Outcome]:
        """The outcome of every spec (run now unless already known), keyed by spec key."""
        missing = [s for s in specs if s.key not in self.outcomes]
        if missing:
            self.executor.execute(missing, self._done)
        return {s.key: self.outcomes[s.key] for s in specs}

    def _done(self, outcome: Outcome) -> None:
        if self._file is not None:
            self.book.append(self._file, outcome)
        self.outcomes[outcome.key] = Outcome(**json.loads(json.dumps(asdict(outcome))))  # as the journal has it
        if self.progress is not None:
            self.progress.update(outcome)


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = round(seconds)
    hours, rest = divmod(seconds, 3600)
    return f"{hours}h{rest // 60:02d}m" if hours else f"{rest // 60}m{rest % 60:02d}s"


class ProgressLine:
    """``done/total``, failures and an ETA on one live line (a terminal), or a line every ``every`` s;
    a failed run gets a line of its own with its status and message."""

    def __init__(self, stream: TextIO | None = None, every: float = 10.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.every = every
        self.live = bool(getattr(self.stream, "isatty", lambda: False)())
        self.begin(0, 0)

    def begin(self, total: int, already: int = 0) -> None:
        """``total`` runs, ``already`` of them finished before (resumed: done, but not in the rate)."""
        self.total, self.already, self.done, self.failed = total, already, already, 0
        self.start = time.monotonic()
        self._last = -math.inf

    def text(self, now: float | None = None) -> str:
        ran = self.done - self.already
        elapsed = (time.monotonic() if now is None else now) - self.start
        eta = elapsed / ran * (self.total - self.done) if ran else math.nan
        failed = f", {self.failed} failed" if self.failed else ""
        return f"[{self.done}/{self.total}]{failed}, elapsed {_clock(elapsed)}, ETA {_clock(eta)}"

    def update(self, outcome: Outcome) -> None:
        self.done += 1
        self.failed += not outcome.ok
        if not outcome.ok:
            self._print(f"run {outcome.key} {outcome.status}: {outcome.message}", newline=True)
        now = time.monotonic()
        if self.live or now - self._last >= self.every or self.done == self.total:
            self._last = now
            self._print(self.text(now), newline=not self.live or self.done == self.total)

    def _print(self, line: str, newline: bool) -> None:
        prefix = "\r\x1b[2K" if self.live else ""
        self.stream.write(f"{prefix}turret-stab: {line}" + ("\n" if newline else ""))
        self.stream.flush()


def check_workers(versions: dict[str, str], threads: dict[str, int], expected: str) -> list[str]:
    """Problems with a cluster's workers: none at all, a package version other than ``expected``, more than
    one thread (MuJoCo's callbacks are process-global: one run per worker process at a time)."""
    if not versions:
        return ["the cluster has no workers (start some: dask worker tcp://SCHEDULER:8786 --nthreads 1)"]
    problems = [f"worker {w} runs turret-stab {v}, expected {expected} (install the same version everywhere)"
                for w, v in sorted(versions.items()) if v != expected]  # fmt: skip
    problems += [f"worker {w} has {n} threads, expected 1 (start it with --nthreads 1)"
                 for w, n in sorted(threads.items()) if n != 1]  # fmt: skip
    return problems


def _package_version() -> str:
    from . import __version__

    return __version__


class DaskCluster:
    """Runs on a dask.distributed cluster (``--cluster tcp://host:8786``, or a ``LocalCluster``): one task
    per run, at most one run per worker at a time (workers must have one thread). The workers' package
    version is checked at the start. A worker that dies loses its task to another worker (dask retries
    it up to the scheduler's ``allowed-failures``, 3 by default), then the run is recorded as ``killed``.
    On an interruption the pending runs are cancelled; a run already on a worker finishes there."""

    def __init__(self, address: Any) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise ScenarioError(
                ["--cluster needs dask.distributed, an optional extra: pip install 'turret-stab[cluster]'"]
            ) from None
        try:
            self.client = Client(address, timeout=10, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise ScenarioError([f"--cluster {address}: cannot connect to the scheduler ({exc})"]) from None
        versions = self.client.run(_package_version)
        problems = check_workers(versions, self.client.nthreads(), _package_version())
        if problems:
            self.client.close()
            raise ScenarioError([f"--cluster {address}: {p}" for p in problems])
        self.workers = len(versions)

    def close(self) -> None:
        self.client.close()

    def execute(self, specs: Sequence[RunSpec], done: Callable[[Outcome], None]) -> None:
        from distributed import as_completed

        futures = {self.client.submit(perform, spec, pure=False): spec for spec in specs}
        try:
            for future in as_completed(futures, loop=self.client.loop):
                spec = futures[future]
                try:
                    done(future.result())
                except Exception as exc:  # KilledWorker: every worker that took it died
                    done(Outcome(spec.key, "killed", message=f"{type(exc).__name__}: {exc}"))
        finally:
            self.client.cancel([f for f in futures if not f.done()])
