"""One writer per run folder: a second ``jgrasp train`` or ``sweep`` on a busy folder stops at once.

Two trainings in one ``config.workdir`` (the same command started in two terminals, or a sweep
started again while its first sitting still runs) would write checkpoints of two trajectories
into one orbax folder, delete each other's, and append two runs' lines to one ``metrics.jsonl``.
:func:`hold` takes an exclusive ``flock`` on ``<folder>/.jgrasp.lock`` for the work's duration;
a second holder gets :class:`FolderInUse`, whose message names the first one (pid, host, command,
start time) and what to do.

The kernel releases a ``flock`` when its holder exits, however it exits (``kill -9``, a crash,
a node's reboot on a local disk): there is never a stale lock to remove by hand, and an
interrupted run resumes at once. The file stays behind with the last holder's description; its
presence means nothing. The descriptor is not inherited (Python opens files non-inheritable), so
grain's spawned workers do not keep a dead trainer's lock. On network filesystems ``flock`` is as
good as the server's locking (NFSv4 maps it to byte-range locks).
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


def describe_holder(path: str) -> str:
    """``pid 123 on host, since 2026-12-23 22:10:05 UTC: jgrasp train ...`` from a lock file."""
    try:
        with open(path) as f:
            info = json.load(f)
        since = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(info["started"])))
        return f"pid {info['pid']} on {info['host']}, since {since}: {info['command']}"
    except (OSError, ValueError, KeyError, TypeError):
        # The holder may be between taking the lock and writing its description.
        return "a process that has not described itself yet"


@contextlib.contextmanager
def hold(folder: str, work: str, advice: str) -> Iterator[str]:
    """Holds ``folder``'s lock while the block runs; yields the lock file's path.

    Args:
      folder: the folder to own (created if missing).
      work: what the holder does there, for the other's message (``"training"``).
      advice: what the second caller can do, ending its message (``"wait for it to end
        or stop it, or set --config.workdir to another folder"``).

    Raises:
      FolderInUse: another process holds it.
    """
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, LOCK_FILE)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderInUse(
                f"{folder}: another jgrasp process is {work} in this folder "
                f"({describe_holder(path)}): {advice}"
            ) from None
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
