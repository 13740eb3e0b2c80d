"""``python -m turret_stab`` and the ``turret-stab`` command: the signal handlers first, then the CLI."""

import sys

from . import interrupts


def entry() -> int:
    """The command line's exit code. The signals are taken over before anything else is imported, and kept
    until the process ends (:func:`turret_stab.interrupts.handling`)."""
    with interrupts.handling(process=True):
        try:
            from .cli import main
        except (KeyboardInterrupt, interrupts.Terminated) as exc:  # while the CLI's own modules load
            return interrupts.report(interrupts.signal_of(exc))
        except Exception:
            if interrupts.stop_code() is None:
                raise
            return interrupts.report(interrupts.stop_code() - 128)
        return main()


if __name__ == "__main__":
    sys.exit(entry())
