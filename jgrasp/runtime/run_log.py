"""Where library logs go: the run's log file, not the console.

orbax, JAX and grain log at INFO level (checkpoint-manager options, handler
registries, temporary-path clean-ups, backend probing): hundreds of lines in a
training run, between the progress bar's updates. The ``jgrasp`` command sends
every record to ``<workdir>/log.txt`` and leaves the console the bar, the
lines jgrasp prints itself, and warnings; ``-v`` (or ``--verbosity``) shows
everything on the console as well.
"""

from __future__ import annotations

import logging
import os

from absl import logging as absl_logging

LOG_FILE = "log.txt"

# Library warnings that say nothing to a user, kept off the console (they still reach the file),
# by how they start. orbax warns at every checkpoint saved between two evaluations (the
# best-checkpoint policy, train.best_metric, scores only the evaluated ones, by design), and
# twice whenever eval or export open a run's checkpoints read-only (as they mean to).
_CONSOLE_NOISE = (
    "Requested `tracked_metric`; did not provide metrics.",
    "CheckpointManagerOptions.read_only=True, setting save_interval_steps=0.",
    "Given directory is read only=",
)


def _not_noise(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith(_CONSOLE_NOISE)


class _RunFileHandler(logging.FileHandler):
    """A file handler that makes its folder at the first record, not before: a command that fails
    its checks first leaves no run folder behind; a folder that cannot be made drops the records
    (the command reports the folder itself)."""

    def _open(self):
        try:
            os.makedirs(os.path.dirname(self.baseFilename), exist_ok=True)
            return super()._open()
        except OSError:
            return open(os.devnull, "w", encoding="utf-8")


def route(log_dir: str | None, *, verbose: bool) -> str | None:
    """Sends INFO-and-above records to ``<log_dir>/log.txt`` (appended); the console keeps WARNING+.

    Call after ``absl.app`` has parsed the flags (it installs the console handler).
    ``log_dir`` ``None`` keeps no file. Returns the log file's path, or ``None``.
    """
    if not verbose:
        console = absl_logging.get_absl_handler()
        console.setLevel(logging.WARNING)
        if _not_noise not in console.filters:
            console.addFilter(_not_noise)
    if log_dir is None:
        return None
    path = os.path.join(log_dir, LOG_FILE)
    handler = _RunFileHandler(path, encoding="utf-8", delay=True)
    handler.setLevel(logging.INFO)
    handler.setFormatter(absl_logging.PythonFormatter())
    logging.getLogger().addHandler(handler)
    return path
