"""One writer per run folder: a second ``jgrasp train`` or ``sweep`` on a busy folder stops at once.

Two trainings in one ``config.workdir`` (the same command started in two terminals, or a sweep
started again while its first sitting still runs) would write checkpoints of two trajectories
into one orbax folder, delete each other's, and append two runs' lines to one ``metrics.jsonl``.
:func:`hold` takes an exclusive ``flock`` on the folder's lock file for the work's duration;
a second holder gets :class:`FolderInUse`, whose message names the first one (pid, host, command,
start time) and what to do.

Each host of a multi-host job locks its own file (``.jgrasp.lock`` for host 0,
``.jgrasp.lock.<i>`` for host i): the hosts of one job share the folder and must not refuse each
other, and every host of a second job meets the same refusal at start-up instead of waiting at
the first collective for a host 0 that has stopped.

The kernel releases a ``flock`` when its holder exits, however it exits (``kill -9``, a crash):
there is never a stale lock to remove by hand, and an interrupted run resumes at once. The file
stays behind with the last holder's description; its presence means nothing. The descriptor is
not inherited (Python opens files non-inheritable), so grain's spawned workers do not keep a dead
trainer's lock. On NFS the lock is best effort: Linux's NFS client turns ``flock`` into the
server's byte-range locks, which hold between hosts but not between two holders in one process.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import sys
import time
from collections.abc import Iterator

from jgrasp.core.errors import UserError

LOCK_FILE = ".jgrasp.lock"


class FolderInUse(UserError):
    """Another process holds the folder's lock; the message names it and what to do."""


def lock_path(folder: str, process_index: int = 0) -> str:
    """The lock file of host ``process_index`` in ``folder``."""
    name = LOCK_FILE if process_index == 0 else f"{LOCK_FILE}.{process_index}"
    return os.path.join(folder, name)


def describe_holder(path: str) -> str:
    """``pid 123 on host, since 2026-12-23 22:10:05 UTC: jgrasp train ...`` from a lock file."""
    try:
        with open(path) as f:
            info = json.load(f)
        since = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(info["started"])))
        return f"pid {info['pid']} on {info['host']}, since {since}: {info['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        # The holder may be between taking the lock and writing its description, or may not
        # have been allowed to write it (another user's file, opened read-only).
        return "a process that has not described itself"


def _open(path: str) -> tuple[int, bool]:
    """``(descriptor, writable)``; read-only where the file is another user's (flock needs no
    write access)."""
    try:
        return os.open(path, os.O_RDWR | os.O_CREAT, 0o644), True
    except PermissionError:
        pass
    try:
        return os.open(path, os.O_RDONLY), False
    except OSError as e:
        raise UserError(
            f"{path}: cannot open the folder's lock file ({e.strerror}): make it readable and "
            "the folder writable, or choose another folder"
        ) from e


@contextlib.contextmanager
def hold(folder: str, work: str, advice: str, process_index: int = 0) -> Iterator[str]:
    """Holds ``folder``'s lock for host ``process_index`` while the block runs; yields its path.

    Args:
      folder: the folder to own (created if missing).
      work: what the holder does there, for the other's message (``"training"``).
      advice: what the second caller can do, ending its message (``"wait for it to end
        or stop it, or set --config.workdir to another folder"``).
      process_index: this host's index in a multi-host job (``jax.process_index()``).

    Raises:
      FolderInUse: another process holds it.
    """
    os.makedirs(folder, exist_ok=True)
    path = lock_path(folder, process_index)
    fd, writable = _open(path)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderInUse(
                f"{folder}: another jgrasp process is {work} in this folder "
                f"({describe_holder(path)}): {advice}"
            ) from None
        if writable:
            description = {
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "command": " ".join([os.path.basename(sys.argv[0] or "python"), *sys.argv[1:]]),
                "started": time.time(),
                "work": work,
            }
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(description).encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the lock
