"""The files a command reads: read bounded and without blocking, located through every link, checksummed.

Every file a scenario or study names goes through :func:`read_bounded`: the scenario or study itself
(at most :data:`MAX_TOML_BYTES`), a study's base scenario (the same), the MJCF model (at most
:data:`MAX_MJCF_BYTES`) and a recorded hull CSV (at most :data:`MAX_RECORDED_BYTES`). What is not a
regular file (a FIFO, a device such as /dev/zero, a socket, a folder) is refused after a ``stat`` and
never opened; the file is then opened with ``O_NONBLOCK`` and checked again on the open descriptor, so a
FIFO swapped in meanwhile cannot block, and at most the limit plus one byte is ever read.

:func:`locations` gives every place a path lives, link by link: an output folder that ``--force`` may
replace must hold none of them (:mod:`turret_stab.outputs`). :func:`digest` is the sha256 a study's
journal keeps of each input, so that ``--resume`` refuses inputs that changed.

This module imports nothing heavy: the CLI uses it before loading MuJoCo.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
from pathlib import Path

from .errors import ScenarioError

MAX_TOML_BYTES = 1 << 20
"""Bytes a scenario or study file may have (1 MiB)."""
MAX_MJCF_BYTES = 16 << 20
"""Bytes an MJCF model file may have (16 MiB; the shipped ones have 4 and 8 kB)."""
MAX_RECORDED_BYTES = 50 << 20
"""Bytes a recorded hull CSV may have (50 MiB; the shipped one has 72 kB)."""
MAX_LINK_HOPS = 40
"""Symbolic links followed from one path (the kernel's own limit)."""


class InputFileError(ValueError):
    """A file cannot be used as an input; the message is the reason alone (the caller names the file)."""


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a folder"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def _check(info: os.stat_result, limit: int, expected: str) -> None:
    if not stat.S_ISREG(info.st_mode):
        raise InputFileError(f"not a regular file ({_kind(info.st_mode)}; expected {expected})")
    if info.st_size > limit:
        raise InputFileError(f"too large (got {info.st_size} bytes, expected at most {_amount(limit)})")


def _amount(limit: int) -> str:
    return f"{limit >> 20} MiB" if limit and limit % (1 << 20) == 0 else f"{limit} bytes"


def read_bounded(path: str | Path, limit: int, expected: str) -> bytes:
    """The bytes of the regular file ``path`` of at most ``limit`` bytes. ``expected`` says what it should
    be ("a TOML file"). FileNotFoundError if it does not exist (callers say what they looked for);
    :class:`InputFileError` with the reason if it is not a regular file, is too large or cannot be read.
    Never opens a FIFO or device, never blocks, never reads more than ``limit + 1`` bytes."""
    name = os.fspath(path)
    try:
        _check(os.stat(name), limit, expected)
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY | os.O_CLOEXEC)
    except FileNotFoundError:
        raise
    except OSError as exc:
        raise InputFileError(f"cannot be read ({exc.strerror or exc})") from None
    try:
        _check(os.fstat(fd), limit, expected)  # what was opened, had the path been swapped since the stat
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise InputFileError(f"cannot be read ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if size > limit:
        raise InputFileError(f"too large (it grew while read; expected at most {_amount(limit)})")
    return b"".join(chunks)


def read_text_file(path: str | Path, what: str) -> str:
    """The UTF-8 text of a scenario or study file (``what``: "scenario" or "study"), through
    :func:`read_bounded` with :data:`MAX_TOML_BYTES`; every refusal is a one-line :class:`ScenarioError`."""
    path = Path(path)
    try:
        data = read_bounded(path, MAX_TOML_BYTES, "a TOML file")
    except FileNotFoundError:
        hint = "turret-stab list shows the shipped scenarios and studies"
        raise ScenarioError([f"{path}: cannot read {what} (no such file, nor a shipped {what}; {hint})"]) from None
    except InputFileError as exc:
        raise ScenarioError([f"{path}: cannot read {what}: {exc}"]) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(
            [f"{path}: {what} is not UTF-8 text (byte {data[exc.start]:#04x} at offset {exc.start})"]
        ) from None


_TOML_CONTENT = (  # tomllib messages that quote the document, and what they say without it
    (re.compile(r"Cannot declare .* twice"), "Cannot declare a table or key twice"),
    (re.compile(r"Cannot mutate immutable namespace .*"), "Cannot change an inline table or array"),
    (re.compile(r"Cannot redefine namespace .*"), "Cannot redefine a table"),
    (re.compile(r"Duplicate inline table key .*"), "Duplicate inline table key"),
    (re.compile(r"(Found invalid|Illegal) character .*"), r"\1 character"),
)


def toml_error(message: str) -> str:
    """tomllib's error ``message`` without the parts it quotes from the document (keys, characters): what
    is wrong and where (line and column), never the content."""
    head, sep, where = message.partition(" (at ")
    for pattern, plain in _TOML_CONTENT:
        head = pattern.sub(plain, head)
    return head + sep + where


def study_base(study: Path, base: str) -> Path:
    """The base scenario a study at ``study`` names as ``base``: relative to the study's folder if it is
    there, else a shipped scenario of that name (or the name as given); resolved through links."""
    from .shipped import resolve

    path = study.parent / base
    return (path if path.exists() else resolve(base, "scenario")).resolve()


def locations(path: str | Path) -> list[Path]:
    """Every place ``path`` lives, link by link: where its name is (its folder resolved), then where each
    symbolic link on the way points, ending with the file itself. Deleting any of them loses the input."""
    here = Path(os.path.abspath(path))
    out: list[Path] = []
    for _ in range(MAX_LINK_HOPS):
        place = here.parent.resolve() / here.name
        out.append(place)
        if not place.is_symlink():
            break
        here = Path(os.path.abspath(place.parent / os.readlink(place)))
    final = Path(path).resolve()
    return out if final in out else [*out, final]


def digest(path: str | Path, limit: int) -> str:
    """sha256 (hex) of the content of ``path``, read as :func:`read_bounded` reads it; a file that cannot
    be read gives a marker saying why (a journal then sees it as changed when it becomes readable)."""
    try:
        return hashlib.sha256(read_bounded(path, limit, "a regular file")).hexdigest()
    except FileNotFoundError:
        return "missing"
    except InputFileError as exc:
        return f"unreadable: {exc}"
