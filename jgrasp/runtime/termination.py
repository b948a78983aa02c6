"""SIGTERM (``kill``, a scheduler's time limit) ends a command the way Ctrl-C does: by unwinding."""

from __future__ import annotations

import signal

# The shell's status for a command ended by SIGTERM.
SIGTERM_STATUS = 128 + signal.SIGTERM


def exit_on_sigterm() -> None:
    """Makes SIGTERM raise ``SystemExit(143)`` in the main thread, so ``finally`` blocks run.

    The signal's default action kills the process on the spot: the train loop's grain iterator
    is never closed, and its spawned worker processes are left running with no parent (each
    holding its share of memory), and a checkpoint save in flight is cut off. Unwinding closes the
    iterator (the workers exit) and the checkpoint manager (the save finishes); the run resumes
    from its last checkpoint as after any interruption.
    """
    signal.signal(signal.SIGTERM, _exit)


def _exit(signum, frame) -> None:
    del signum, frame
    raise SystemExit(SIGTERM_STATUS)
