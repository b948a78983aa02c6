"""pybullet and pybullet_data, imported without the build-date line pybullet prints.

pybullet's C module writes ``pybullet build time: ...`` to the process's stderr
when it is first imported, between a run's progress bars. Every module of the
project takes pybullet from here, so that first import happens with file
descriptors 1 and 2 pointed at ``/dev/null`` for its duration and nowhere else
(an import error is still raised as usual).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys


@contextlib.contextmanager
def _output_silenced():
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    try:
        with open(os.devnull, "w") as devnull:
            for fd in saved:
                os.dup2(devnull.fileno(), fd)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)  # C stdio buffers go to /dev/null before the fds return
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)


with _output_silenced():
    import pybullet
    import pybullet_data

__all__ = ["pybullet", "pybullet_data"]
