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
* :class:`DaskCluster` runs them on a dask.distributed cluster instead, with the same promises (its
  workers checked as they join, the time limits, a lost scheduler resumable).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import json
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from multiprocessing.connection import wait
from pathlib import Path
from typing import Any, Protocol, TextIO

from . import interrupts
from .errors import ClusterError, ScenarioError, safe_text, short_repr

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
    plugins: tuple[str, ...] = ()
    """Plugins to import before the run (:mod:`turret_stab.plugins`: module names, absolute .py paths): a
    study's ``plugins`` and ``--plugin``, so that spawned and dask workers know the components its runs name."""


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
        if spec.plugins:
            from .plugins import load_all

            load_all(list(spec.plugins), "plugin", indexed=False)  # once per process: a worker's first run
        overrides = spec.overrides if spec.backend is None else {**spec.overrides, "sim.backend": spec.backend}
        scenario = load_scenario(spec.base, overrides, duration=spec.duration)
        if not spec.allow_unstable:
            check = closed_loop_poles(scenario)
            if not check.stable:
                return Outcome(spec.key, "refused", message=check.message())
        return Outcome(spec.key, "ok", metrics=run(scenario).metrics)
    except Exception as exc:  # a study records any failure of one run and goes on
        if not isinstance(exc, (SimulationError, ScenarioError)):
            interrupts.check()  # ... but not a signal's exception that surfaced wrapped (in an ImportError, say)
        return outcome_of(spec.key, exc)


def outcome_of(key: str, exc: Exception) -> Outcome:
    """The outcome of run ``key`` that raised ``exc``: diverged (a SimulationError), or an error saying why."""
    from .errors import SimulationError

    if isinstance(exc, SimulationError):
        return Outcome(key, "diverged", message=str(exc))
    if isinstance(exc, ScenarioError):
        return Outcome(key, "error", message="; ".join(exc.problems))
    return Outcome(key, "error", message=f"{type(exc).__name__}: {exc}")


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
    doc = {"about": about, "specs": [{k: v for k, v in asdict(s).items() if k != "time_limit" and (k != "plugins" or v)}
                                     for s in specs]}  # fmt: skip
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


class Journal:
    """``results.jsonl``: a header line (``fingerprint`` and ``inputs``), then one line per outcome, flushed
    and fsynced.

    ``fingerprint`` says what the runs are (:func:`fingerprint`), ``inputs`` what they read: label ->
    checksum or version (a study's :func:`~turret_stab.study.input_digests`); a journal is resumed only
    with both equal. :meth:`load` gives the outcomes already there (a truncated last line, from a kill
    mid-write, is dropped); a journal of another study, of changed inputs, or with a line that is not a run
    record is a one-line :class:`ScenarioError` naming the line. :meth:`open` never rewrites the journal in
    place: a cut last line is dropped in a copy written beside it and renamed over it, so a failed write
    leaves the journal as it was.
    """

    def __init__(self, path: Path, fingerprint: str, inputs: dict[str, str] | None = None) -> None:
        self.path = Path(path)
        self.fingerprint = fingerprint
        self.inputs = inputs
        self.lines: dict[str, int] = {}
        """Line number of each outcome :meth:`load` found, by run key."""

    def header(self) -> dict[str, Any]:
        return {"fingerprint": self.fingerprint, **({"inputs": self.inputs} if self.inputs is not None else {})}

    def _refuse(self, why: str) -> ScenarioError:
        return ScenarioError([f"{self.path}: {why}: --force starts the study over"])

    def _check_header(self, header: Any) -> None:
        if not isinstance(header, dict) or header.get("fingerprint") != self.fingerprint:
            raise self._refuse("the journal belongs to a different study or settings (its runs, seeds or duration "
                               "differ)")  # fmt: skip
        if self.inputs is None:
            return
        old = header.get("inputs")
        if not isinstance(old, dict):
            raise self._refuse("the journal records no checksums of the study's inputs (an older turret-stab wrote "
                               "it), so it cannot tell whether they changed")  # fmt: skip
        changed = [k if " " in k else f"{k} (now {v})" for k, v in self.inputs.items() if old.get(k) != v]
        gone = sum(k not in self.inputs for k in old)  # named by the journal only: not shown
        changed += [f"{gone} input(s) no longer read"] if gone else []
        if changed:
            more = f" and {len(changed) - 4} more" if len(changed) > 4 else ""
            why = f"the study's inputs changed since the journal was written ({', '.join(changed[:4])}{more})"
            raise self._refuse(why)

    def load(self) -> dict[str, Outcome]:
        try:
            data = self.path.read_bytes()
        except OSError as exc:
            raise ScenarioError([f"{self.path}: cannot read the journal ({exc.strerror or exc})"]) from None
        lines = data.splitlines(keepends=True)
        if not lines:
            return {}
        try:
            header = _json_line(lines[0])
        except ValueError:
            header = None
        self._check_header(header)
        out: dict[str, Outcome] = {}
        self.lines = {}
        for number, line in enumerate(lines[1:], start=2):
            try:
                outcome = _outcome(_json_line(line))
            except ValueError as exc:
                if number == len(lines) and not line.endswith(b"\n"):
                    break  # cut short by a kill while it was written: that run is simply missing
                raise ScenarioError([f"{self.path}: line {number} is not a run record ({exc})"]) from None
            if outcome.key in out:  # a run is journaled once: which of the two would be its result?
                raise ScenarioError([f"{self.path}: line {number} is not a run record (it repeats the run of line "
                                     f"{self.lines[outcome.key]})"])  # fmt: skip
            out[outcome.key] = outcome
            self.lines[outcome.key] = number
        return out

    def open(self, resume: bool) -> TextIO:
        """The journal for appending; a fresh one (with its header) unless ``resume``."""
        if resume and self.path.exists() and self.path.stat().st_size > 0:
            data = self.path.read_bytes()
            if not data.endswith(b"\n"):  # drop the cut line so the next record starts clean
                self._replace(data[: data.rfind(b"\n") + 1])
            return self.path.open("a", encoding="utf-8")
        f = self.path.open("w", encoding="utf-8")
        self._write(f, self.header())
        return f

    def _replace(self, data: bytes) -> None:
        """The journal's content replaced by ``data``: written beside it, fsynced, renamed over it. A write
        error (a full disk, a file-size limit) leaves the journal untouched and removes the copy."""
        partial = self.path.with_name(f".{self.path.name}.partial")
        try:
            with partial.open("wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(partial, self.path)
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
        folder = os.open(self.path.parent, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)

    @staticmethod
    def _write(f: TextIO, record: dict[str, Any]) -> None:
        f.write(json.dumps(record, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())

    def append(self, f: TextIO, outcome: Outcome) -> None:
        self._write(f, asdict(outcome))


MAX_RECORD_DEPTH = 32
"""Nesting a journal record may have (a run's metrics nest three levels)."""
_FIELDS = ("key", "status", "metrics", "message", "attempts")


def _refuse_constant(name: str) -> None:
    raise ValueError(f"{name} is not a number a journal holds")


def _json_line(line: bytes) -> Any:
    """One journal line as JSON; ValueError saying what is wrong, never quoting the line."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"not UTF-8 text: byte {line[exc.start]:#04x} at offset {exc.start}") from None
    try:
        value = json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as exc:
        raise ValueError(f"not JSON: {exc.msg} at column {exc.colno}") from None
    except RecursionError:
        raise ValueError(f"nested deeper than {MAX_RECORD_DEPTH} levels") from None
    if _depth(value) > MAX_RECORD_DEPTH:
        raise ValueError(f"nested deeper than {MAX_RECORD_DEPTH} levels")
    return value


def _depth(value: Any) -> int:
    deepest, stack = 0, [(value, 0)]
    while stack:
        node, depth = stack.pop()
        deepest = max(deepest, depth)
        if depth <= MAX_RECORD_DEPTH:
            children = node.values() if isinstance(node, dict) else node if isinstance(node, list) else ()
            stack.extend((child, depth + 1) for child in children)
    return deepest


def _outcome(record: Any) -> Outcome:
    """The :class:`Outcome` a journal record holds; ValueError naming the field that is wrong (never its
    value): every field present with its type, a known status, metrics exactly when ``ok``."""
    if not isinstance(record, dict):
        raise ValueError("expected a JSON object")
    if set(record) != set(_FIELDS):
        what = "lacks a field" if set(record) < set(_FIELDS) else "has a field of another name"
        raise ValueError(f"it {what} (expected exactly {', '.join(_FIELDS)})")
    key, status, metrics, message, attempts = (record[k] for k in _FIELDS)
    if not isinstance(key, str) or not key:
        raise ValueError("key: expected the run's name, a non-empty string")
    if status not in STATUSES:
        raise ValueError(f"status: expected one of {', '.join(STATUSES)}")
    if status == "ok" and not isinstance(metrics, dict):
        raise ValueError("metrics: expected an object (the run's metrics) for status ok")
    if status != "ok" and metrics is not None:
        raise ValueError("metrics: expected null for a run that did not succeed")
    if not isinstance(message, str):
        raise ValueError("message: expected a string")
    if not isinstance(attempts, int) or isinstance(attempts, bool) or not 1 <= attempts <= 2:
        raise ValueError("attempts: expected 1 or 2")
    return Outcome(key, status, metrics, message, attempts)


class JournaledRuns:
    """Runs specs on an executor, each outcome journaled as it arrives and reported to ``progress``; with
    ``resume`` the outcomes already in the journal are reused instead of run again. Use as a context
    manager (the journal is closed on the way out, whatever happens).

    ``inputs`` goes into the journal's header (:class:`Journal`); ``check(metrics)`` says what is wrong with
    the metrics of an ``ok`` record read back ("" if nothing), refused as that line's ScenarioError.
    """

    def __init__(
        self,
        executor: Executor,
        journal: Path | None = None,
        fingerprint: str = "",
        resume: bool = False,
        progress: ProgressLine | None = None,
        inputs: dict[str, str] | None = None,
        check: Callable[[dict[str, Any]], str] | None = None,
    ) -> None:
        self.executor, self.progress = executor, progress
        self.book = Journal(journal, fingerprint, inputs) if journal is not None else None
        self.outcomes: dict[str, Outcome] = {}
        if self.book is not None and resume and self.book.path.exists():
            self.outcomes = self.book.load()
            for key, outcome in self.outcomes.items() if check is not None else ():
                problem = outcome.ok and check(outcome.metrics)
                if problem:
                    line = self.book.lines[key]
                    raise ScenarioError([f"{self.book.path}: line {line} is not a run record ({problem}): --force "
                                         "starts the study over"])  # fmt: skip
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


ETA_MIN_RUNS = 3
"""Runs of this session that must have finished before the progress line gives an ETA ("?" until then)."""


class ProgressLine:
    """``done/total``, failures and an ETA on one live line (a terminal), or a line every ``every`` s;
    a failed run gets a line of its own with its status and message.

    The ETA is "?" until :data:`ETA_MIN_RUNS` runs of this session have finished; then it is the remaining
    runs at the rate since the first of them finished: the first run carries the workers' start and
    numba's compilation, and parallel workers finish their first runs together (a rate from the first
    run alone said 3 min for a study of 14 s)."""

    def __init__(self, stream: TextIO | None = None, every: float = 10.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.every = every
        self.live = bool(getattr(self.stream, "isatty", lambda: False)())
        self._lock = threading.Lock()
        self.begin(0, 0)

    @contextmanager
    def ticking(self) -> Iterator[None]:
        """While the block runs, a thread repeats the line when nothing was printed for ``every`` s (off a
        terminal) or 1 s (on one), so a long run shows that the study is alive and how long it has run."""
        stop = threading.Event()
        interval = 1.0 if self.live else self.every

        def tick() -> None:
            while not stop.wait(interval / 4):
                now = time.monotonic()
                if now - max(self._last, self.start) >= interval and self.total:  # quiet for a whole interval
                    self._last = now
                    self._print(self.text(now), newline=not self.live)

        thread = threading.Thread(target=tick, name="progress", daemon=True)
        thread.start()
        try:
            yield
        finally:
            stop.set()
            thread.join()

    def begin(self, total: int, already: int = 0) -> None:
        """``total`` runs, ``already`` of them finished before (resumed: done, but not in the rate)."""
        self.total, self.already, self.done, self.failed = total, already, already, 0
        self.start = time.monotonic()
        self._first = math.nan  # when this session's first run finished
        self._last = -math.inf

    def text(self, now: float | None = None) -> str:
        ran = self.done - self.already
        now = time.monotonic() if now is None else now
        elapsed = now - self.start
        if self.done >= self.total:
            eta = 0.0
        elif ran >= ETA_MIN_RUNS:
            eta = (now - self._first) / (ran - 1) * (self.total - self.done)
        else:
            eta = math.nan
        failed = f", {self.failed} failed" if self.failed else ""
        return f"[{self.done}/{self.total}]{failed}, elapsed {_clock(elapsed)}, ETA {_clock(eta)}"

    def warn(self, text: str) -> None:
        """A line of its own: ``turret-stab: warning: text``."""
        self._print(safe_text(f"warning: {text}"), newline=True)

    def update(self, outcome: Outcome) -> None:
        self.done += 1
        self.failed += not outcome.ok
        if not outcome.ok:
            self._print(safe_text(f"run {outcome.key} {outcome.status}: {outcome.message}"), newline=True)
        now = time.monotonic()
        if self.done - self.already == 1:
            self._first = now
        if self.live or now - self._last >= self.every or self.done == self.total:
            self._last = now
            self._print(self.text(now), newline=not self.live or self.done == self.total)

    def _print(self, line: str, newline: bool) -> None:
        prefix = "\r\x1b[2K" if self.live else ""
        with self._lock:
            self.stream.write(f"{prefix}turret-stab: {line}" + ("\n" if newline else ""))
            self.stream.flush()


CLUSTER_TIMEOUT = 10.0
"""s: how long connecting to a dask scheduler may take, and the workers' answers to the version check."""
SCHEDULER_TIMEOUT = 60.0
"""s: how long the scheduler may leave a question unanswered mid-study before it counts as lost (a hang guard)."""
CLUSTER_RETRIES = 3
"""Times a run whose cluster worker died or left is run again on another worker (dask's default
``allowed-failures``); then it is recorded ``killed``."""
NO_WORKER_WAIT = 60.0
"""s a cluster study with runs left but no usable worker waits for one to join before it stops (resumable)."""
CLUSTER_POLL = 0.5
"""s between two looks at a cluster study's runs and workers (a finished run is seen at once)."""
CLUSTER_SCHEMES = ("tcp", "tls")


def check_workers(
    versions: dict[str, str], threads: dict[str, int], expected: str, failures: dict[str, str] | None = None
) -> list[str]:
    """Problems with a cluster's workers: none at all, a package version other than ``expected``, more than
    one thread (MuJoCo's callbacks are process-global: one run per worker process at a time), a worker that
    failed to report its version (``failures``: worker -> why, e.g. it lacks the package)."""
    failures = failures or {}
    if not versions and not threads and not failures:
        return ["the cluster has no workers (start some: dask worker tcp://SCHEDULER:8786 --nthreads 1)"]
    problems = [f"worker {w} cannot run turret-stab ({why}; install turret-stab {expected} on every worker)"
                for w, why in sorted(failures.items())]  # fmt: skip
    problems += [f"worker {w} runs turret-stab {v}, expected {expected} (install the same version everywhere)"
                 for w, v in sorted(versions.items()) if v != expected]  # fmt: skip
    problems += [f"worker {w} has {n} threads, expected 1 (start it with --nthreads 1)"
                 for w, n in sorted(threads.items()) if n != 1]  # fmt: skip
    return problems


def _package_version() -> str:
    from . import __version__

    return __version__


def _on_worker(
    specs: Sequence[RunSpec], version: str, batch: bool = True
) -> tuple[str, str, int | None, list[Outcome] | None, str]:
    """A chunk of runs on a cluster worker that checks itself first: ``("turret-stab", its package version, its
    threads, the outcomes of ``specs`` (:func:`run_chunk`), how they ran)``, the outcomes None when the worker
    must not run them (a version other than ``version``, or more than one thread). The client checks the answer
    again: an answer it cannot trust is never merged."""
    from distributed import get_worker

    from . import __version__

    try:
        threads: int | None = get_worker().state.nthreads
    except Exception:  # not on a worker, or a distributed without .state: not one to trust
        threads = None
    if __version__ != version or threads != 1:
        return ("turret-stab", __version__, threads, None, "")
    outcomes, how = run_chunk(specs, threads, batch)
    return ("turret-stab", __version__, threads, outcomes, how)


def run_chunk(specs: Sequence[RunSpec], threads: int = 1, batch: bool = True) -> tuple[list[Outcome], str]:
    """(the outcomes of ``specs``, how they ran): with ``batch`` as simulations of one batch on ``threads`` threads
    (:class:`~turret_stab.batch.BatchExecutor`) when every run can be, ``"batch"``; otherwise one after the other
    (:func:`perform`), ``"one by one"`` (with why, when the batch was asked for). A batch that fails leaves its
    runs without an outcome to :func:`perform`, and says so."""
    got: dict[str, Outcome] = {}
    if not batch:
        return [perform(s) for s in specs], "one by one"
    from .batch import BatchExecutor, _mujoco_without_batch

    why = _mujoco_without_batch()
    if why is not None:
        return [perform(s) for s in specs], f"one by one ({why})"
    executor = BatchExecutor(threads, "auto")
    try:
        executor.execute(specs, lambda o: got.__setitem__(o.key, o))
        how = "batch" if executor.reason is None else f"one by one ({executor.reason})"
    except Exception as exc:  # a failure of the batch itself: the runs it did not finish run one by one
        interrupts.check()
        how = f"one by one (the batch failed: {_why(exc)})"
    finally:
        executor.close()
    return [got[s.key] if s.key in got else perform(s) for s in specs], how


def _why(exc: BaseException) -> str:
    """An exception in one short line: its type and the first line of its message."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def _cut(text: str, limit: int = 200) -> str:
    """An address or a path as given, cut to ``limit`` characters (ScenarioError escapes control characters)."""
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _distributed() -> Any:
    try:
        import distributed
    except ImportError:
        raise ScenarioError(
            ["--cluster needs dask.distributed, an optional extra: pip install 'turret-stab[cluster]'"]
        ) from None
    return distributed


def parse_cluster_address(address: str) -> tuple[str, str, int]:
    """(scheme, host, port) of a ``--cluster`` address, ``tcp://HOST:PORT`` or ``tls://HOST:PORT`` (a bare
    ``HOST:PORT`` is tcp; an IPv6 host in brackets); anything else is a :class:`ScenarioError`."""
    shown = f"--cluster {_cut(address)}"
    expected = "expected tcp://HOST:PORT or tls://HOST:PORT, e.g. tls://10.0.0.5:8786"
    scheme, sep, rest = address.partition("://")
    if not sep:
        scheme, rest = "tcp", address
    if scheme not in CLUSTER_SCHEMES:
        raise ScenarioError([f"{shown}: unknown scheme {_cut(scheme)!r}: {expected}"])
    if rest.startswith("["):
        host, bracket, port = rest[1:].partition("]")
        port = port[1:] if bracket and port.startswith(":") else ""
    else:
        host, _, port = rest.rpartition(":") if ":" in rest else (rest, "", "")
    if not host or any(c in host for c in "/[]@") or any(not c.isprintable() or c.isspace() for c in host):
        raise ScenarioError([f"{shown}: no host name or address: {expected}"])
    if not (port.isascii() and port.isdigit() and 1 <= int(port) <= 65535):
        raise ScenarioError([f"{shown}: no port number from 1 to 65535: {expected}"])
    return scheme, host, int(port)


def _reachable(address: str, host: str, port: int, security: Any = None) -> None:
    """Fail at once, in one line, when nothing answers at ``host:port`` (refused, unknown host, no answer
    within :data:`CLUSTER_TIMEOUT`) or, for tls://, when the TLS handshake fails: dask's own connect
    retries a refused connection until its timeout. The TLS handshake is completed and the connection
    closed cleanly (a bare close would make the scheduler log a failed handshake)."""
    import socket
    import ssl

    connected = False
    try:
        with socket.create_connection((host, port), timeout=CLUSTER_TIMEOUT) as sock:
            connected = True
            if security is not None:
                context = security.get_connection_args("client")["ssl_context"]
                with context.wrap_socket(sock, server_hostname=None):
                    pass
    except ConnectionRefusedError:
        why = "connection refused (no scheduler listens there: start one, or check the host and port)"
    except socket.gaierror as exc:
        why = f"unknown host {_cut(host)} ({exc.strerror})"
    except TimeoutError:
        what = "to the TLS handshake " if connected else ""
        hint = "is it a tls:// scheduler?" if connected else "a wrong or unreachable host, or a firewall"
        why = f"no answer {what}within {CLUSTER_TIMEOUT:.0f} s ({hint})"
    except ssl.SSLCertVerificationError as exc:
        why = f"the scheduler's certificate is not one of --tls-ca-file's CA ({exc.verify_message})"
    except (ssl.SSLError, ConnectionResetError) as exc:
        why = f"the TLS handshake failed ({_why(exc)}; is it a tls:// scheduler?)"
    except OSError as exc:
        why = f"cannot connect ({exc.strerror or _why(exc)})"
    else:
        return
    raise ScenarioError([f"--cluster {_cut(address)}: {why}"])


def cluster_security(ca_file: str | None, cert: str | None, key: str | None = None) -> Any:
    """dask's ``distributed.security.Security`` for a ``tls://`` cluster: the CA that signed the scheduler's
    and workers' certificates (``--tls-ca-file``), this client's certificate (``--tls-cert``) and its key
    (``--tls-key``; not needed when the certificate file holds it). Every connection is encrypted and both
    ends must show a certificate of that CA. A missing, unreadable or unusable file is a ScenarioError."""
    import ssl

    if ca_file is None or cert is None:
        raise ScenarioError(["--cluster tls://: needs --tls-ca-file and --tls-cert (and --tls-key unless the "
                             "certificate file holds the key)"])  # fmt: skip
    for option, path in (("--tls-ca-file", ca_file), ("--tls-cert", cert), ("--tls-key", key)):
        if path is None:
            continue
        if "\n" in path:  # dask would take it for the PEM text itself
            raise ScenarioError([f"{option} {_cut(path)}: a file name cannot hold a line break"])
        try:
            with open(path, "rb") as f:
                f.read(1)
        except OSError as exc:
            why = exc.strerror or _why(exc)
            raise ScenarioError([f"{option} {_cut(path)}: cannot read it ({why})"]) from None
    security = _distributed().security.Security(
        tls_ca_file=ca_file, tls_client_cert=cert, tls_client_key=key, require_encryption=True
    )
    try:
        security.get_connection_args("client")  # loads the files into an SSL context
    except (ssl.SSLError, OSError, ValueError) as exc:
        raise ScenarioError([f"--tls-ca-file, --tls-cert, --tls-key: not a PEM CA certificate, certificate and its "
                             f"key ({_why(exc)})"]) from None  # fmt: skip
    return security


def _connect(distributed: Any, address: Any, security: Any, shown: str) -> Any:
    """A dask Client of the scheduler at ``address``, or a one-line ScenarioError. The Client is made in a thread
    given 2 x :data:`CLUSTER_TIMEOUT` s: dask's own timeout does not cover a scheduler that accepts the
    connection and never answers its handshake (a stopped one), which would hang forever."""
    made: dict[str, Any] = {}

    def connect() -> None:
        try:
            made["client"] = distributed.Client(address, timeout=CLUSTER_TIMEOUT, set_as_default=False,
                                                security=security)  # fmt: skip
        except BaseException as exc:  # dask raises OSError, TimeoutError, TypeError, even AssertionError here
            made["error"] = exc

    thread = threading.Thread(target=connect, name="turret-stab-connect", daemon=True)
    thread.start()
    thread.join(2 * CLUSTER_TIMEOUT)
    if "client" in made:
        return made["client"]
    if "error" in made:
        hint = "; is --tls-cert signed by the CA the scheduler trusts?" if security is not None else ""
        raise ScenarioError([f"{shown}: cannot connect to the scheduler ({_why(made['error'])}){hint}"])
    why = f"no answer to dask's handshake within {2 * CLUSTER_TIMEOUT:.0f} s: a stopped scheduler, or not dask's?"
    raise ScenarioError([f"{shown}: cannot connect to the scheduler ({why})"])


CHUNKS_PER_WORKER = 4
"""A cluster study's runs go out in about this many chunks per worker (smaller chunks near the end of a study,
so that a slow worker does not hold its tail)."""
MAX_CHUNK = 4
"""Runs in a chunk at most: its outcomes come back together, when the whole chunk is done."""


def chunk_size(runs: int, workers: int) -> int:
    """Runs per chunk for ``runs`` runs left on ``workers`` workers: about :data:`CHUNKS_PER_WORKER` chunks per
    worker, from 1 to :data:`MAX_CHUNK` runs."""
    return max(1, min(MAX_CHUNK, math.ceil(runs / (max(1, workers) * CHUNKS_PER_WORKER))))


@dataclass
class _Task:
    specs: tuple[RunSpec, ...]
    """The chunk of runs of the task."""
    worker: str
    """The address of the worker the chunk was given to (and only it may run it)."""
    started: float
    """time.monotonic() when it was handed to that worker (which was idle)."""

    @property
    def time_limit(self) -> float | None:
        """The wall-clock s the chunk may take: the sum of its runs' limits (a run's own, for one run; however the
        worker runs them, one by one or as batches by model layout, within their limits it needs no more);
        None if a run has none."""
        limits = [s.time_limit for s in self.specs]
        return None if any(limit is None for limit in limits) else sum(limits)  # type: ignore[arg-type]

    def overdue(self, now: float) -> bool:
        limit = self.time_limit
        return limit is not None and now - self.started > limit


class DaskCluster:
    """Runs on a dask.distributed cluster (``--cluster tcp://host:8786`` or ``tls://``, or a ``LocalCluster``).

    * Runs go out in chunks (:func:`chunk_size`: about :data:`CHUNKS_PER_WORKER` per worker, at most
      :data:`MAX_CHUNK` runs), each given to one idle worker (a task pinned to it), so a worker holds at most
      one chunk and the time it started is known. With ``batch`` the worker runs its chunk as simulations of
      one batch (:func:`run_chunk`; one by one when a run cannot be a batch simulation), each run within its
      time limit (a run past it is ``timeout``); without, one by one (a chunk of one run each). A chunk's
      outcomes come back together when it is done. A chunk past its time limit (:attr:`_Task.time_limit`)
      has its runs recorded ``timeout``, its task cancelled, and its worker (stopped, swapped out or stuck)
      gets no more runs of the study. :attr:`ran` counts the runs by how they ran.
    * Workers are checked at the start (none at all, a package version other than this one, more than
      one thread, a worker that cannot import the package: a ScenarioError naming each) and again
      whenever one takes a run: a worker that joins later with another version, more than one thread
      or without the package gets no runs (``warn`` says so in one line) and its run goes to another;
      no answer from such a worker is ever merged.
    * A worker that dies or leaves loses its run to another worker, up to :data:`CLUSTER_RETRIES`
      times; then the run is recorded ``killed``.
    * Losing the scheduler, or having no usable worker for :data:`NO_WORKER_WAIT` s, raises
      :class:`~turret_stab.errors.ClusterError`: nothing pending is recorded, so the journal resumes.
      On an interruption the pending runs are cancelled; a run already on a worker finishes there.
    """

    def __init__(self, address: Any, security: Any = None, warn: Callable[[str], None] | None = None,
                 batch: bool = True) -> None:  # fmt: skip
        distributed = _distributed()
        self.batch = batch
        self.ran: dict[str, int] = {}
        """Runs whose outcome was merged, by how their worker ran them (:func:`run_chunk`: "batch", "one by
        one", "one by one (why)"); with ``batch``, each why is said once (``warn``)."""
        self.warn = warn if warn is not None else (lambda line: None)
        self.address = address if isinstance(address, str) else str(getattr(address, "scheduler_address", address))
        shown = f"--cluster {_cut(self.address)}"
        if isinstance(address, str):
            scheme, host, port = parse_cluster_address(address)
            if scheme == "tls" and security is None:
                cluster_security(None, None)  # the one-line error naming the options
            if scheme == "tcp" and security is not None:
                raise ScenarioError([f"{shown}: --tls-ca-file, --tls-cert and --tls-key are for a tls:// address "
                                     "(tcp:// is not encrypted)"])  # fmt: skip
            _reachable(address, host, port, security)
        self.client = _connect(distributed, address, security, shown)
        self.version = _package_version()
        self.excluded: dict[str, str] = {}
        """Workers that get no runs of this study: address -> why."""
        self.checked: set[str] = set()
        """Workers that passed the check (one thread, this package version)."""
        self._asked: dict[str, tuple[Any, float]] = {}
        """Workers being checked: address -> (the future of their package version, the time.monotonic() deadline)."""
        self._woken = threading.Event()
        """Set by every task of ours that finishes (or is cancelled)."""
        self._idle_since: float | None = None
        self._quiet = True  # the check at the start reports its problems together, as a ScenarioError
        try:
            problems = self._check_at_start()
        except BaseException:
            self.close()
            raise
        if problems:
            self.close()
            raise ScenarioError([f"{shown}: {p}" for p in problems])
        self._quiet = False
        self.workers = len(self.checked)

    def _check_at_start(self) -> list[str]:
        live = self._live()
        if not live:
            return check_workers({}, {}, self.version)
        while self._asked:
            self._woken.clear()
            self._settle_checks()
            if self._asked:
                self._woken.wait(max(0.0, min(deadline for _, deadline in self._asked.values()) - time.monotonic()))
        return [f"worker {w} {why}" for w, why in sorted(self.excluded.items())]

    def _ask(self, worker: str) -> None:
        """Start checking a worker: its threads (the scheduler knows them), then its package version, asked with
        tasks of the standard library only, so a worker without the package answers with its ImportError."""
        threads = self._identities[worker].get("nthreads")
        if threads != 1:
            self._exclude(worker, check_workers({}, {worker: threads}, "")[0].removeprefix(f"worker {worker} "))
            return
        module = self.client.submit(importlib.import_module, __package__, workers=[worker],
                                    allow_other_workers=False, pure=False)  # fmt: skip
        version = self._submit(getattr, module, "__version__", worker=worker)
        self._asked[worker] = (version, time.monotonic() + CLUSTER_TIMEOUT)

    def _settle_checks(self) -> None:
        """Workers whose version came back pass or are excluded; one silent for :data:`CLUSTER_TIMEOUT` s is."""
        now = time.monotonic()
        for worker, (future, deadline) in list(self._asked.items()):
            if worker not in self._identities:  # it left before it answered: nothing to say about it
                del self._asked[worker]
                future.cancel()
                continue
            if not future.done() and now <= deadline:
                continue
            del self._asked[worker]
            if future.status == "finished":
                version = str(future.result())
                problems = check_workers({worker: version}, {}, self.version)
            elif future.status == "error":
                problems = check_workers({}, {}, self.version, {worker: _why(future.exception())})
            else:
                future.cancel()
                problems = [f"worker {worker} did not answer the version check within {CLUSTER_TIMEOUT:.0f} s"]
            if problems:
                self._exclude(worker, problems[0].removeprefix(f"worker {worker} "))
            else:
                self.checked.add(worker)

    def _submit(self, function: Callable[..., Any], *args: Any, worker: str) -> Any:
        """``function(*args)`` as a task that only ``worker`` may run; it sets ``_woken`` when it finishes."""
        future = self.client.submit(function, *args, workers=[worker], allow_other_workers=False, pure=False)
        future.add_done_callback(lambda _: self._woken.set())
        return future

    def _exclude(self, worker: str, why: str) -> None:
        self.excluded[worker] = why
        self.checked.discard(worker)
        if not self._quiet:
            self.warn(f"worker {worker} {why}: it gets no runs of this study")

    def _lost(self, why: str) -> ClusterError:
        return ClusterError(f"lost the dask scheduler at {self.address} ({why})")

    def _live(self) -> dict[str, dict[str, Any]]:
        """The workers the scheduler has now (address -> its identity); each seen for the first time is checked
        (:meth:`_ask`). ClusterError when the scheduler is lost or silent for :data:`SCHEDULER_TIMEOUT` s."""
        if self.client.status != "running":
            status = self.client.status
            raise self._lost("the connection to it broke" if status == "connecting" else f"the client is {status}")
        try:
            info = self.client.sync(self.client.scheduler.identity, n_workers=-1, callback_timeout=SCHEDULER_TIMEOUT)
        except TimeoutError:
            raise self._lost(f"it did not answer for {SCHEDULER_TIMEOUT:.0f} s") from None
        except Exception as exc:  # CommClosedError, OSError, ...
            raise self._lost(_why(exc)) from None
        self._identities = dict(info.get("workers", {}))
        for worker in self._identities:
            if worker not in self.checked and worker not in self.excluded and worker not in self._asked:
                self._ask(worker)
        return self._identities

    def close(self) -> None:
        with contextlib.suppress(Exception):  # the scheduler is gone already
            self.client.close(timeout=STOP_TIMEOUT)

    def execute(self, specs: Sequence[RunSpec], done: Callable[[Outcome], None]) -> None:
        queue = deque(specs)
        attempts: dict[str, int] = {}
        running: dict[Any, _Task] = {}
        try:
            while queue or running:
                self._woken.clear()
                live = self._live()
                now = time.monotonic()
                for future, task in list(running.items()):
                    if future.done():
                        del running[future]
                        self._settle(future, task, attempts, queue, done)
                    elif task.worker not in live:
                        del running[future]
                        future.cancel()
                        for spec in reversed(task.specs):
                            self._retry(spec, attempts, queue, done, f"worker {task.worker} left the cluster")
                    elif task.overdue(now):  # its worker is stopped, swapped out or stuck
                        del running[future]
                        future.cancel()
                        self.excluded[task.worker] = "ran past a time limit"
                        self.checked.discard(task.worker)
                        for spec in task.specs:
                            done(Outcome(spec.key, "timeout", message=self._overdue(spec, task),
                                         attempts=attempts[spec.key]))  # fmt: skip
                self._settle_checks()
                busy = {t.worker for t in running.values()}
                usable = [a for a, w in live.items() if a in self.checked and w.get("status") == "running"]
                size = chunk_size(len(queue), len(usable)) if self.batch else 1
                for address in usable:
                    if not queue:
                        break
                    if address not in busy:
                        chunk = tuple(queue.popleft() for _ in range(min(size, len(queue))))
                        for spec in chunk:
                            attempts[spec.key] = attempts.get(spec.key, 0) + 1
                        future = self._submit(_on_worker, list(chunk), self.version, self.batch, worker=address)
                        running[future] = _Task(chunk, address, time.monotonic())
                if running or self._asked:
                    self._idle_since = None
                elif queue:
                    self._no_worker(len(live))
                self._woken.wait(CLUSTER_POLL)
        except ClusterError:
            raise
        except Exception as exc:  # dask failing as the connection breaks under it (a submit, a result)
            if self.client.status != "running":
                raise self._lost(_why(exc)) from None
            raise
        finally:
            if running and self.client.status == "running":
                self.client.cancel(list(running))

    @staticmethod
    def _overdue(spec: RunSpec, task: _Task) -> str:
        """The message of a run whose chunk ran past its time limit."""
        limit = f"{spec.time_limit:.0f} s wall time on worker {task.worker}, which gets no more runs of this study"
        if len(task.specs) == 1:
            return f"ran past its time limit of {limit} (--run-timeout sets the limit)"
        return (f"ran past the time limit of its chunk of {len(task.specs)} runs, {task.time_limit:.0f} s (the sum of "
                f"theirs; its own {limit}) (--run-timeout sets the limits)")  # fmt: skip

    def _no_worker(self, live: int) -> None:
        """Runs are left and no worker can take them: wait :data:`NO_WORKER_WAIT` s for one, then stop."""
        now = time.monotonic()
        what = f"{live} worker(s), none usable" if live else "no workers"
        if self._idle_since is None:
            self._idle_since = now
            self.warn(f"the cluster has {what}: waiting up to {NO_WORKER_WAIT:.0f} s for a usable worker to join")
        elif now - self._idle_since > NO_WORKER_WAIT:
            raise ClusterError(f"the cluster at {self.address} has had {what} for {NO_WORKER_WAIT:.0f} s")

    def _retry(
        self, spec: RunSpec, attempts: dict[str, int], queue: deque[RunSpec], done: Callable[[Outcome], None], why: str
    ) -> None:
        if attempts[spec.key] <= CLUSTER_RETRIES:
            queue.appendleft(spec)
        else:
            done(Outcome(spec.key, "killed", attempts=attempts[spec.key],
                         message=f"its worker died or left {attempts[spec.key]} times (last: {why})"))  # fmt: skip

    def _settle(
        self, future: Any, task: _Task, attempts: dict[str, int], queue: deque[RunSpec], done: Callable[[Outcome], None]
    ) -> None:
        """A finished task: its outcomes to ``done`` if the answer is one to trust, else its runs to another worker."""
        from distributed import KilledWorker

        specs, worker = task.specs, task.worker
        if future.status == "cancelled":  # the scheduler lost, or restarted
            if self.client.status != "running":
                raise self._lost("its runs were cancelled")
            for spec in reversed(specs):
                self._retry(spec, attempts, queue, done, "its task was cancelled")
            return
        try:
            answer = future.result()
        except KilledWorker as exc:  # dask saw its workers die with it more than its allowed-failures
            for spec in specs:
                done(Outcome(spec.key, "killed", message=_why(exc), attempts=attempts[spec.key]))
            return
        except Exception as exc:  # the worker could not take the task: no package, another version's code
            if self.client.status != "running":
                raise self._lost(_why(exc)) from None
            self._give_back(specs, attempts, queue)
            self._exclude(worker, f"cannot run turret-stab ({_why(exc)}; install turret-stab {self.version})")
            return
        version, threads, outcomes, how = answer[1:] if isinstance(answer, tuple) and len(answer) == 5 else (
            "?", None, None, "")  # fmt: skip
        problems = check_workers({worker: str(version)}, {worker: threads}, self.version)  # type: ignore[dict-item]
        if not problems and _answers(outcomes, specs) and isinstance(how, str):
            for outcome in outcomes:
                done(Outcome(**{**asdict(outcome), "attempts": attempts[outcome.key]}))
            if self.batch and how != "batch" and how not in self.ran:
                why = how.removeprefix("one by one ")
                self.warn(f"runs not in a batch on worker {worker} {why}: one by one instead")
            self.ran[how] = self.ran.get(how, 0) + len(specs)
            return
        self._give_back(specs, attempts, queue)
        self._exclude(worker, problems[0].removeprefix(f"worker {worker} ") if problems else "gave an answer that is "
                      "not its runs' outcomes")  # fmt: skip

    @staticmethod
    def _give_back(specs: Sequence[RunSpec], attempts: dict[str, int], queue: deque[RunSpec]) -> None:
        """Runs a worker did not run (or whose answer is not merged) go back to the front of the queue."""
        for spec in reversed(specs):
            attempts[spec.key] -= 1
            queue.appendleft(spec)


def _answers(outcomes: Any, specs: Sequence[RunSpec]) -> bool:
    """Whether ``outcomes`` is a list of one :class:`Outcome` per spec, in their order."""
    if not isinstance(outcomes, list) or len(outcomes) != len(specs):
        return False
    return all(isinstance(o, Outcome) and o.key == s.key for o, s in zip(outcomes, specs, strict=True))
