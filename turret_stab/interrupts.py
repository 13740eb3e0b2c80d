"""Signals that end a command (SIGINT, SIGTERM, SIGHUP, SIGQUIT): the same exit wherever they land.

The CLI takes the four signals over for the length of a command (:func:`handling`; SIGINT only if
it is not ignored, as Python's own handler: a background job of a shell without job control ignores
it). A signal then

* raises at once where plain Python runs: :class:`KeyboardInterrupt` for SIGINT, :class:`Terminated`
  (a SystemExit of code 128 + n) for the others; the command cleans up on the way out (no output
  folder, no partial folder, no lock) and exits with 128 + n (130 for Ctrl-C);
* is only recorded inside a :func:`deferred` section, which raises it as it ends. The sections are
  where an exception must not appear: numba compiling or loading the compiled backend (llvmlite calls
  Python through ctypes, which prints and drops an exception raised there, "Exception ignored on
  calling ctypes callback", and leaves numba's compiler half-done: "no compiled object yet"), and
  MuJoCo stepping one block of a run with the callbacks installed (at most 100,000 steps): the
  callbacks, Python or compiled, never see it;
* is recorded and otherwise ignored once the command is stopping (a second Ctrl-C does not cut the
  cleanup short) or done (:func:`finish`: its results are in place, or its exit code is decided).

One that lands in a finalizer (a ``__del__`` or a weakref callback, where an exception is printed and
dropped) is sent again 5 ms later. A signal whose exception was lost on its way all the same (turned
into another exception by an extension module's initialisation, say) stays on record: :func:`check`
raises it again (the loop calls it between blocks) and :func:`stop_code` gives the command's exit code.

Without :func:`handling` (turret_stab used as a library), a deferred section in the main thread takes
SIGINT over for its length if Python's default handler has it, so Ctrl-C during a compilation or a
block is a clean KeyboardInterrupt right after it.

Standard library only: the CLI installs the handlers before it imports anything else.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from types import FrameType

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
"""The signals that end a command."""


class Terminated(SystemExit):
    """SIGTERM, SIGHUP or SIGQUIT ended the command: a SystemExit whose code is 128 + the signal's number."""

    def __init__(self, signum: int) -> None:
        super().__init__(128 + signum)
        self.signum = signum


def exception(signum: int) -> BaseException:
    """What signal ``signum`` raises: KeyboardInterrupt for SIGINT, else :class:`Terminated`."""
    return KeyboardInterrupt() if signum == signal.SIGINT else Terminated(signum)


def signal_of(exc: BaseException) -> int:
    """The signal an interruption stands for: a Terminated's own, SIGINT for a KeyboardInterrupt."""
    return exc.signum if isinstance(exc, Terminated) else signal.SIGINT


class _State:
    """The process's signal state (one per process: signals go to the main thread)."""

    def __init__(self) -> None:
        self.installed = False
        """:func:`handling` has the signals."""
        self.depth = 0
        """Deferred sections entered (in the main thread)."""
        self.pending: int | None = None
        """A signal that arrived in a deferred section, raised at its end."""
        self.signum: int | None = None
        """The command's first signal (under :func:`handling`)."""
        self.raised = False
        """Its exception was raised: the command is stopping."""
        self.finished = False
        """:func:`finish` was called: signals no longer change the outcome."""


_state = _State()
_MAIN = threading.main_thread().ident


def _raise(signum: int) -> None:
    if _state.installed:
        _state.raised = True
    raise exception(signum)


def _in_finalizer(frame: FrameType | None) -> bool:
    """Whether ``frame`` runs in a finalizer (a ``__del__``, a weakref callback), which Python calls
    wherever an object dies and where a raised exception is printed ("Exception ignored in ...") and
    dropped."""
    while frame is not None:
        if frame.f_code.co_name == "__del__" or frame.f_code.co_filename == weakref.__file__:
            return True
        frame = frame.f_back
    return False


REDELIVERY_S = 0.005
"""s after which a signal that landed in a finalizer is sent again (the finalizer has long returned)."""


def _handler(signum: int, frame: FrameType | None) -> None:
    s = _state
    if s.finished or s.raised:
        return  # done, or already stopping: the cleanup under way is not cut short
    if s.installed and s.signum is None:
        s.signum = signum
    if s.depth:
        if s.pending is None:
            s.pending = signum
        return
    if _in_finalizer(frame):  # raised here it would be lost: deliver it again in a moment
        threading.Timer(REDELIVERY_S, os.kill, (os.getpid(), signum)).start()
        return
    _raise(signum)


class Deferred:
    """``with deferred():`` a signal that arrives in the block is raised when the block ends (in the main
    thread; elsewhere a no-op). A block that raised something else ends with the signal's exception instead."""

    __slots__ = ("_previous",)

    def __enter__(self) -> Deferred:
        self._previous = None
        if threading.get_ident() != _MAIN:
            return self
        s = _state
        s.depth += 1
        if s.depth == 1 and not s.installed and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._previous = signal.signal(signal.SIGINT, _handler)
        return self

    def __exit__(self, kind: type[BaseException] | None, value: object, tb: object) -> None:
        if threading.get_ident() != _MAIN:
            return
        s = _state
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
        s.depth -= 1
        if s.depth or s.pending is None:
            return
        signum, s.pending = s.pending, None
        if kind is not None and issubclass(kind, (KeyboardInterrupt, SystemExit)):
            return  # the block is stopping already
        _raise(signum)


def deferred() -> Deferred:
    """A deferred section (:class:`Deferred`): ``with deferred(): ...``."""
    return Deferred()


def check() -> None:
    """Raise the command's signal again if its exception was raised but lost on the way (the command
    should have stopped, yet goes on); call it where the command goes on (between blocks, around
    ``except Exception``)."""
    s = _state
    if s.installed and s.raised and not s.finished and not s.depth and s.signum is not None:
        raise exception(s.signum) from None


def pending() -> bool:
    """Whether a deferred section holds a signal (it will raise it as it ends)."""
    return _state.pending is not None


def stop_code() -> int | None:
    """128 + n if signal n stopped the command (under :func:`handling`), else None."""
    s = _state
    return 128 + s.signum if s.installed and s.raised and s.signum is not None else None


def finish() -> None:
    """From now on a signal changes nothing: the command's results are in place (or its exit decided)."""
    if _state.installed:
        _state.finished = True


def report(signum: int) -> int:
    """Say on stderr, in one line, that signal ``signum`` stopped the command; its exit code, 128 + n."""
    what = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
    print(f"turret-stab: {what}; no results written", file=sys.stderr)
    return 128 + signum


def _clear_unhandled_interrupt() -> None:
    """Forget CPython 3.11's record of a KeyboardInterrupt that escaped a ``PyRun_String`` (an extension
    module's import, e.g. scipy's or rerun's, runs Python that way): the interpreter would otherwise end
    by killing itself with SIGINT (exit -2) although the CLI handled the interrupt and chose its code."""
    import ctypes

    with suppress(ValueError, AttributeError):  # another Python: the flag lives elsewhere, or nowhere
        ctypes.c_int.in_dll(ctypes.pythonapi, "_Py_UnhandledKeyboardInterrupt").value = 0


@contextmanager
def handling(process: bool = False) -> Iterator[None]:
    """Take the four signals over for the block (in the main thread; nested blocks share the outer one).

    ``process``: the block is the whole process's command (``turret-stab``): after it the signals are
    ignored (SIG_IGN, which the interpreter keeps while it shuts down, where it would reset a handler to
    the default and die of a late Ctrl-C with -2), so the exit code stays the one chosen; otherwise the
    previous handlers are restored.
    """
    s = _state
    if s.installed or threading.get_ident() != _MAIN:
        yield
        return
    previous = {}
    for sig in SIGNALS:
        if sig != signal.SIGINT or signal.getsignal(sig) is not signal.SIG_IGN:  # as Python's own Ctrl-C
            previous[sig] = signal.signal(sig, _handler)
    s.__init__()
    s.installed = True
    try:
        yield
    finally:
        s.finished = True
        _clear_unhandled_interrupt()
        for sig, handler in previous.items():
            signal.signal(sig, signal.SIG_IGN if process else handler)
        if not process:
            s.__init__()
