"""The errors a user sees, in one light module (the CLI catches them before loading MuJoCo).

Each message is one line per problem, with the field or path it is about.
"""

from __future__ import annotations

import math

MAX_REPORTED_PROBLEMS = 25
"""Lines of a :class:`ScenarioError` message; the rest are counted ("... and N more")."""


def short_repr(value: object, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters, with the length of a long list or string."""
    if isinstance(value, (list, tuple, dict, str)) and len(value) > 16:
        head = repr(value[:8] if not isinstance(value, dict) else dict(list(value.items())[:4]))
        text = f"{head[: limit - 30]}... ({len(value)} items)"
        return text if not isinstance(value, str) else f"{value[:40]!r}... ({len(value)} characters)"
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def safe_text(text: str) -> str:
    """``text`` with control characters (ANSI escapes included) shown as escapes, for a terminal."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def name_problems(text: object, where: str, limit: int | None) -> list[str]:
    """``[where: not a usable name ...]`` unless ``text`` (a study's, variant's or level's name, a searched key)
    is printable text of 1 to ``limit`` characters (no limit: None): no control characters, no escape
    sequences, as it reaches terminals and file names. A value that is not a string is for the caller."""
    if not isinstance(text, str) or (text and text.isprintable() and (limit is None or len(text) <= limit)):
        return []
    size = f"1 to {limit}" if limit is not None else "1 or more"
    return [f"{where}: not a usable name (got {short_repr(text)}, expected {size} printable characters, no control "
            "characters or escape sequences)"]  # fmt: skip


class ScenarioError(ValueError):
    """A scenario or study is invalid; ``problems`` holds one line per problem (all of them).

    The message shows the first :data:`MAX_REPORTED_PROBLEMS` and how many more there are, then
    ``footer`` (also the last of ``problems``) if given.
    """

    def __init__(self, problems: list[str], footer: str | None = None) -> None:
        self.problems = [safe_text(p) for p in problems]
        shown = self.problems[:MAX_REPORTED_PROBLEMS]
        if len(self.problems) > len(shown):
            shown.append(f"... and {len(self.problems) - len(shown)} more problems")
        if footer is not None:  # shown whatever the cut (where validation stopped)
            self.problems.append(safe_text(footer))
            shown.append(self.problems[-1])
        super().__init__("\n".join(shown))


class ModelError(ValueError):
    """The MJCF model is missing, malformed, or lacks a required element."""


class OutputError(ValueError):
    """The output folder cannot be used; the message says why, in one line."""


class PrecheckError(ValueError):
    """The stability pre-check found the linear closed loop unstable."""


class ConcurrentRunError(RuntimeError):
    """A MuJoCo run or model compilation was asked for while another thread of this process holds MuJoCo.

    MuJoCo's callbacks are process-global: run simulations side by side in separate processes
    (``turret-stab compare --jobs N``, or a ``ProcessPoolExecutor`` with the "spawn" context).
    """


class SimulationError(RuntimeError):
    """The run diverged or MuJoCo flagged it unstable: its results are invalid.

    ``time`` is the simulated time in s, ``signal`` the offending signal; ``trace`` (set by
    :func:`turret_stab.run`) holds the samples up to the failure.
    """

    def __init__(self, message: str, time: float = math.nan, signal: str = "") -> None:
        super().__init__(message)
        self.time = time
        self.signal = signal
        self.trace = None


class ClusterError(RuntimeError):
    """A study's dask cluster can no longer run it (the scheduler was lost, or no usable worker is left).

    The study stops as interrupted: its finished runs stay in the journal and ``--resume`` finishes it,
    on the same cluster or another one.
    """
