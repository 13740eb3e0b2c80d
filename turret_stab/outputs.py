"""Output folders: a run's ``metrics.json``, ``recording.rrd`` and ``summary.png``, written atomically.

Everything is written into a hidden temporary folder beside the target and renamed into place
only when complete, so an interrupted or failed command never leaves a folder that looks like a
result. The rules (each refusal is an :class:`OutputError`, exit code 2):

* ``--out`` is claimed at the start with an exclusive lock (``.NAME.lock`` beside it, ``flock``): a
  second command writing the same folder is refused, never silently replaced. The final rename
  does not replace a folder that appeared meanwhile.
* A non-empty target is refused unless ``force`` (then it is replaced on success, keeping its mode).
* Refused outright: an empty name, the working directory or a folder containing it, a mount point,
  a file, a dangling symbolic link, a name too long for the hidden temporary names, a folder that
  contains one of the command's inputs (``protect``: the scenario or study, its base, every MJCF and
  hull CSV, each where its name is and where every link on its way points), and the installed package
  and its shipped ``mjcf/`` and ``scenarios/``, a folder holding them or any folder inside them
  (:func:`~turret_stab.shipped.package_folders`). Checked before anything is deleted, and again under
  the lock.
* A symbolic link to a folder is written through: its target is replaced, the link stays.
* New folders get the mode the umask gives (not mkdtemp's 0700); parents created for ``--out`` are
  removed again if the command fails. Any OSError while writing (disk full, read-only file system)
  becomes an OutputError, and nothing is left behind.

This module imports nothing heavy, so the CLI checks ``--out`` before loading MuJoCo.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from . import interrupts
from .errors import OutputError
from .inputs import locations
from .shipped import package_folders

if TYPE_CHECKING:
    from .loop import Progress
    from .runner import RunResult
    from .scenario import Scenario

METRICS_FILE = "metrics.json"
RECORDING_FILE = "recording.rrd"
SUMMARY_FIGURE = "summary.png"

NAME_MAX = 255
"""Bytes in a file name on the usual Linux file systems."""
_SUFFIX_ROOM = len(".") + len(".replaced-4194304")  # the longest hidden name made from the target's
MAX_NAME_BYTES = NAME_MAX - _SUFFIX_ROOM


def _describe(exc: OSError) -> str:
    return exc.strerror or str(exc)


def check_target(out: str | Path, force: bool = False, protect: Iterable[str | Path] = ()) -> Path:
    """The folder to write for ``--out`` (a symlink's target), or :class:`OutputError` saying why not.

    Cheap: run it before loading anything heavy. :func:`atomic_dir` runs it again under the lock.
    """
    if str(out) == "":
        raise OutputError("--out is empty (expected a folder name)")
    given = Path(out)
    if given.is_symlink():
        if not given.exists():
            raise OutputError(f"--out {given} is a symbolic link to {os.readlink(given)}, which does not exist")
        target = given.resolve()
    else:
        target = Path(os.path.abspath(given))
    cwd = Path.cwd().resolve()
    real = target.resolve()
    for parent in real.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"--out {given}: {parent} is a file, not a folder")
            break
    if real == cwd or real in cwd.parents:
        raise OutputError(f"--out {given} is the working directory or contains it (expected a folder of its own)")
    if os.path.ismount(real):
        raise OutputError(f"--out {given} is a mount point (expected a folder that can be renamed)")
    if len(target.name.encode()) > MAX_NAME_BYTES:
        raise OutputError(
            f"--out name too long (got {len(target.name.encode())} bytes, expected at most {MAX_NAME_BYTES}: "
            "the hidden temporary folder beside it needs the rest)"
        )
    for folder in package_folders():
        how = "is" if real == folder else "is inside" if folder in real.parents else ""
        how = how or ("contains" if real in folder.parents else "")
        if how:
            raise OutputError(f"--out {given} {how} the installed turret-stab or its shipped data ({folder}), an "
                              "input of every command (expected a folder elsewhere)")  # fmt: skip
    for path in protect:
        places = locations(path)
        for place in places:
            if place == real or real in place.parents:
                via = "" if place == places[0] else f" (at {place}, through a link)"
                raise OutputError(
                    f"--out {given} contains {path}{via}, an input of this command (expected another folder)"
                )
    if target.exists() or target.is_symlink():
        if not target.is_dir():
            raise OutputError(f"--out {given} is a file, not a folder")
        try:
            non_empty = any(target.iterdir())
        except OSError as exc:
            raise OutputError(f"--out {given} cannot be read ({_describe(exc)})") from None
        if non_empty and not force:
            raise OutputError(f"--out {given} exists and is not empty (use --force to replace it)")
    return target


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; return those created, deepest first."""
    missing = []
    for p in (folder, *folder.parents):
        if p.exists():
            break
        missing.append(p)
    folder.mkdir(parents=True, exist_ok=True)
    return missing


@contextmanager
def _lock(target: Path) -> Iterator[None]:
    """Hold the exclusive claim on ``target``: ``flock`` on ``.NAME.lock`` beside it."""
    path = target.with_name(f".{target.name}.lock")
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise OutputError(
                f"--out {target} is being written by another turret-stab command (lock {path.name} is held)"
            ) from None
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino  # not a lock file its holder just removed
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        yield
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)


_RENAME_NOREPLACE = 1
_AT_FDCWD = -100


def _rename_noreplace(src: Path, dst: Path) -> None:
    """Rename ``src`` to ``dst``, failing with FileExistsError if ``dst`` exists (renameat2 on Linux)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        renameat2 = None
    if renameat2 is not None:
        if renameat2(_AT_FDCWD, os.fsencode(src), _AT_FDCWD, os.fsencode(dst), _RENAME_NOREPLACE) == 0:
            return
        err = ctypes.get_errno()
        if err not in (errno.ENOSYS, errno.EINVAL):
            raise OSError(err, os.strerror(err), str(dst))
    if dst.exists() or dst.is_symlink():
        raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(dst))
    src.rename(dst)


@contextmanager
def atomic_dir(out: str | Path, force: bool = False, protect: Iterable[str | Path] = ()) -> Iterator[Path]:
    """Yield a temporary folder beside ``out``; move it into place as ``out`` when the block succeeds.

    See the module docstring for what is refused and what is left behind (nothing, on failure).
    """
    protect = list(protect)
    target = check_target(out, force, protect)
    created: list[Path] = []
    tmp: Path | None = None
    done = False
    try:
        created = _make_parents(target.parent)
        with _lock(target):
            target = check_target(out, force, protect)  # again, now that the folder is ours
            tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
            yield tmp
            interrupts.finish()  # the results are complete: a signal from here on no longer stops the command
            mode = target.stat().st_mode & 0o7777 if target.is_dir() else 0o777 & ~_umask()
            os.chmod(tmp, mode)
            old = None
            if target.exists():
                old = target.with_name(f".{target.name}.replaced-{os.getpid()}")
                target.rename(old)
            try:
                _rename_noreplace(tmp, target)
            except FileExistsError:
                raise OutputError(
                    f"--out {out} appeared while this command ran; the result was not moved there"
                ) from None
            except BaseException:
                if old is not None:
                    old.rename(target)  # put the replaced folder back
                raise
            tmp = None
            done = True
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise OutputError(f"cannot write --out {out}: {_describe(exc)}{where}") from None
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        if not done:
            for folder in created:
                try:
                    folder.rmdir()
                except OSError:
                    break


STUDY_JOURNAL = "results.jsonl"
STUDY_RESULTS = "results.json"


def check_study_target(
    out: str | Path, force: bool = False, resume: bool = False, protect: Iterable[str | Path] = ()
) -> tuple[Path, list[Path]]:
    """(the study folder for ``--out``, what it holds), or :class:`OutputError` saying why it cannot be used
    (see :func:`study_dir`). Cheap: run it before loading anything heavy."""
    target = check_target(out, True, protect)
    try:
        entries = list(target.iterdir()) if target.is_dir() else []
    except OSError as exc:
        raise OutputError(f"--out {out} cannot be read ({_describe(exc)})") from None
    journal = target / STUDY_JOURNAL
    if entries and resume and not journal.is_file():
        raise OutputError(f"--out {out} holds no study journal ({STUDY_JOURNAL}): there is nothing to resume")
    if entries and not resume and not force:
        if journal.is_file() and not (target / STUDY_RESULTS).exists():
            raise OutputError(f"--out {out} holds a partial study: --resume finishes it, --force starts it over")
        raise OutputError(f"--out {out} exists and is not empty (use --force to replace it)")
    return target, entries


@contextmanager
def study_dir(
    out: str | Path, force: bool = False, resume: bool = False, protect: Iterable[str | Path] = ()
) -> Iterator[Path]:
    """Yield the study folder ``out`` itself, claimed with the same lock and refusals as :func:`atomic_dir`.

    A study writes its journal (``results.jsonl``) there run by run and its results at the end,
    ``results.json`` last: a folder without results.json is a partial study, which ``resume`` goes on
    with. A non-empty folder is refused unless ``resume`` (it must then hold a journal) or ``force``
    (its contents are deleted first). Parents created for ``out`` are removed if nothing was written.
    """
    protect = list(protect)
    target, _ = check_study_target(out, force, resume, protect)
    created: list[Path] = []
    try:
        created = _make_parents(target.parent)
        with _lock(target):
            target, entries = check_study_target(out, force, resume, protect)
            if entries and not resume:
                for entry in entries:
                    shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
            target.mkdir(mode=0o777, exist_ok=True)
            created = []
            yield target
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        raise OutputError(f"cannot write --out {out}: {_describe(exc)}{where}") from None
    finally:
        for folder in created:
            try:
                folder.rmdir()
            except OSError:
                break


def write_metrics(metrics: dict, path: Path) -> Path:
    """Metrics as indented JSON with a trailing newline."""
    path.write_text(json.dumps(metrics, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    return path


def run_to_dir(
    scenario: Scenario,
    out: Path,
    *,
    recording: bool = True,
    figure: bool = True,
    progress: Progress | None = None,
    record_every: int = 1,
) -> tuple[RunResult, list[str]]:
    """Run ``scenario`` writing its outputs into the existing folder ``out``; returns result, file names."""
    from . import figures
    from .runner import run

    recording_path = out / RECORDING_FILE if recording else None
    result = run(scenario, progress=progress, recording=recording_path, record_every=record_every)
    write_metrics(result.metrics, out / METRICS_FILE)
    written = [METRICS_FILE] + ([RECORDING_FILE] if recording else [])
    if figure:
        figures.summary(result, out / SUMMARY_FIGURE)
        written.append(SUMMARY_FIGURE)
    return result, written
