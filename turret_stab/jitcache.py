"""Loading the compiled backend: numba's on-disk cache of its machine code, locked, checked, rebuilt.

:func:`load` imports :mod:`turret_stab.compiled` (where numba compiles the kernels, or loads them from
its cache) and builds the two callbacks, once per process, inside a deferred section of
:mod:`turret_stab.interrupts`: a signal waits for the end of the compilation, which numba cannot be
interrupted in.

numba's cache (``.nbi`` index and ``.nbc`` data files) is only used as far as it can be checked:

* The cache folder (:func:`cache_dir`) is held with an exclusive lock (``flock`` on ``FOLDER.lock``
  beside it) while a process reads or fills it, so a study's workers compile once between them, one
  after the other; a process that waits more than :data:`LOCK_WAIT` s compiles without the cache.
* After a process compiled or loaded everything it writes ``manifest.json`` into the folder: the
  sha256 of every file there. The next one checks the folder against it first; a changed, missing or
  unlisted file (a damaged cache, or a compilation that was killed half-way) empties the folder, and
  the kernels are compiled again into it.
* An error while importing with the cache (a damaged file that numba cannot read) empties the folder,
  and the import is done again without the cache.
* A folder that cannot be created or written (read-only, or under a file) is not used: the kernels
  are compiled in memory. numba's own fallback, the ``__pycache__`` beside the source, is never used:
  it is keyed by one source file and could serve callbacks built on older kernels.

What was done is said by a note (printed by ``turret-stab run``); a compilation that fails without
the cache as well is a :class:`CompileError` ("auto" then runs on Python).
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import importlib
import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import ModuleType

from . import interrupts

LOCK_WAIT = 30.0
"""s a process waits for another one's compilation before it compiles without the cache."""
MANIFEST = "manifest.json"
"""The cache folder's list of its files and their sha256, written after a complete compilation."""
COMPILED_MODULE = f"{__package__}.compiled"

use_cache = True
"""Whether :mod:`turret_stab.compiled` caches its kernels on disk (read when it is imported; set by
:func:`load`)."""


class CompileError(RuntimeError):
    """numba could not compile the compiled backend's callbacks (the message says why, on one line)."""


def cache_dir() -> Path:
    """The folder of numba's on-disk cache for the compiled backend, named by a digest of
    ``compiled.py``'s, the plan's (its record types) and the kernels' source, of numba's version and of
    where the package is installed.

    numba's own cache checks only the source file of the function it caches, but the callbacks inline
    the kernels of another file: a cache keyed by both cannot serve callbacks built on older kernels.
    numba's index names each function by its source file's path, so two installations of the same
    sources (a checkout and a venv) sharing one folder would each find the other's entries unlisted in the
    manifest and compile again, in turn: each installation has its own folder.
    Under ``$NUMBA_CACHE_DIR`` if set, else ``$XDG_CACHE_HOME/turret_stab`` (``~/.cache``).
    """
    import numba

    here = Path(__file__).parent
    digest = hashlib.sha256(numba.__version__.encode())
    digest.update(str(here.resolve()).encode())
    for source in (here / "kernels.py", here / "plan.py", here / "compiled.py"):
        digest.update(source.read_bytes())
    base = os.environ.get("NUMBA_CACHE_DIR") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return Path(base) / "turret_stab" / f"compiled-{digest.hexdigest()[:16]}"


_loaded: list[tuple[ModuleType, str | None]] = []


def load() -> tuple[ModuleType, str | None]:
    """``(turret_stab.compiled, note)`` with the callbacks built; ``note`` says what was done about a
    cache that could not be used as it was (None if it could). Once per process."""
    if not _loaded:
        _loaded.append(_load())
    return _loaded[0]


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0][:200]}" if text else type(exc).__name__


def _load() -> tuple[ModuleType, str | None]:
    with interrupts.deferred():
        folder = cache_dir()
    with _claimed(folder) as why_not, interrupts.deferred():
        note = None if why_not is None else f"the numba cache {folder} is not used ({why_not}): compiled in memory"
        cached = why_not is None
        if cached and not _intact(folder):
            _empty(folder)
            note = f"the numba cache {folder} was incomplete or damaged: compiled again"
        try:
            module = _import(cached)
        except Exception as exc:  # a damaged cache file numba cannot read, or numba itself failing
            if not cached or interrupts.pending():  # (a signal: stop rather than compile again)
                raise CompileError(f"numba could not compile the callbacks ({_first_line(exc)})") from None
            _empty(folder)
            try:
                module = _import(False)
            except Exception as again:
                raise CompileError(f"numba could not compile the callbacks ({_first_line(again)})") from None
            note = f"the numba cache {folder} could not be read ({_first_line(exc)}): emptied, compiled in memory"
            cached = False
        if cached:
            _write_manifest(folder)
    return module, note


def _import(cached: bool) -> ModuleType:
    """Import :mod:`turret_stab.compiled` (caching its kernels or not) and build its callbacks."""
    global use_cache
    import numba

    use_cache = cached
    saved = numba.config.CACHE_DIR
    try:
        module = importlib.import_module(COMPILED_MODULE)
        module.callbacks()
    except BaseException:
        sys.modules.pop(COMPILED_MODULE, None)  # a second import starts afresh
        raise
    finally:
        numba.config.CACHE_DIR = saved
    return module


@contextmanager
def _claimed(folder: Path) -> Iterator[str | None]:
    """Hold the folder's lock for the block; yield None, or why the cache cannot be used."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()  # writable, as numba needs it
        fd = os.open(folder.with_name(f"{folder.name}.lock"), os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        yield exc.strerror or type(exc).__name__
        return
    try:
        deadline = time.monotonic() + LOCK_WAIT
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    yield f"another process has held it for more than {LOCK_WAIT:g} s"
                    return
                time.sleep(0.05)  # a signal raises here at once: this is not a deferred section
            except OSError as exc:  # ENOLCK: a file system without locks
                yield f"it cannot be locked: {exc.strerror or errno.errorcode.get(exc.errno, exc.errno)}"
                return
        yield None
    finally:
        os.close(fd)


def _files(folder: Path) -> dict[str, Path]:
    """The folder's files but the manifest, by path relative to it."""
    return {p.relative_to(folder).as_posix(): p for p in folder.rglob("*") if p.is_file() and p.name != MANIFEST}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _intact(folder: Path) -> bool:
    """Whether the folder holds exactly the files its manifest lists, each with its digest (an empty folder
    is intact)."""
    try:
        files = _files(folder)
        if not files:
            return True
        listed = json.loads((folder / MANIFEST).read_text(encoding="utf-8"))
        return (
            isinstance(listed, dict)
            and listed.keys() == files.keys()
            and all(listed[name] == _digest(path) for name, path in files.items())
        )
    except (OSError, ValueError):
        return False


def _empty(folder: Path) -> None:
    """Remove the folder's contents (the lock beside it stays)."""
    for entry in list(folder.iterdir()) if folder.is_dir() else []:
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)


def _write_manifest(folder: Path) -> None:
    """Record the folder's files and digests (written beside its name and renamed into place)."""
    try:
        doc = {name: _digest(path) for name, path in sorted(_files(folder).items())}
        partial = folder / f".{MANIFEST}.partial"
        partial.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
        partial.replace(folder / MANIFEST)
    except OSError:
        pass  # without a manifest the next process compiles again
