"""The user-error family: mistakes in the user's files, config or run folder, not bugs.

Every stage raises one of these for something the user can fix; the ``jgrasp``
command catches :class:`UserError` once and prints its message as one line
(exit code 2; ``-v``/``--verbosity`` shows the traceback). Anything else is a
programming error and keeps its traceback. The message always names the file,
folder or config field and says what to do.

Ground floor: imports nothing of the project, so the data side can use it too.
"""

from __future__ import annotations


class UserError(ValueError):
    """Bad input the user can fix; the message names the file or field and the problem."""


class ConfigError(UserError):
    """A config field out of its range, unknown, or disagreeing with the data or checkpoint."""


class CheckpointError(UserError):
    """A run folder or checkpoint unusable as it is (corrupt, another run's, read-only)."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint whose arrays do not match the digest written with them, or are not finite.

    ``step``: the checkpoint's step; ``path``: its folder.
    """

    def __init__(self, message: str, *, path: str = "", step: int | None = None):
        super().__init__(message)
        self.path, self.step = path, step
