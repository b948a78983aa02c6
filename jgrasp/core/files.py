"""Atomic file writes: a reader sees the old file or the whole new one, never a part.

Everything that a later run or another process reads (shards, manifests, run
configs, metrics logs, exported models, results tables) is written through
these: to a temporary file beside the target, then ``os.replace``-d over it.
A write that fails leaves the target as it was and no temporary file behind.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from typing import Any


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = "") -> Iterator[str]:
    """A temporary path beside ``path``; it replaces ``path`` when the block ends without error.

    Args:
      path: the file to write.
      suffix: appended to the temporary name, for writers that insist on an
        extension (``np.save`` adds ``.npy`` to a name without it).

    Yields the temporary path to write to. On an exception the temporary file
    is removed and ``path`` is left untouched.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f".{os.path.basename(path)}.tmp{suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Writes ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(data)


def write_text(path: str | os.PathLike, text: str) -> None:
    """Writes ``text`` (UTF-8) to ``path`` atomically."""
    write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike, obj: Any, **dump_kwargs) -> None:
    """Writes ``obj`` as JSON to ``path`` atomically; ``dump_kwargs`` go to :func:`json.dumps`."""
    write_text(path, json.dumps(obj, **dump_kwargs) + "\n")
