"""Whether this process's large allocations can sit on transparent huge pages (Linux, glibc).

XLA:CPU allocates a train step's temporary buffers with ``malloc`` (hundreds of MB for a
320 px step). glibc serves blocks that large with ``mmap`` and returns them with ``munmap``,
so every step faults its buffers in again, 4 KiB at a time: tens of thousands of page faults per
step. With glibc's tunable ``glibc.malloc.hugetlb=1`` malloc marks those mappings
``MADV_HUGEPAGE``, and where the kernel's transparent huge pages are in ``madvise`` mode it backs
them with 2 MiB pages, 512 times fewer faults. README § Train step has the measurements.

glibc reads its tunables once, when a process starts: the variable must be in the environment
before Python runs. The Makefile exports it for every target, and the CLI starts itself again
with it where it is missing and would matter (:func:`restart_argv`, once: a marker variable
stops a second restart). Nothing here changes a computed value.
"""

from __future__ import annotations

import os
import platform
import sys

TUNABLE = "glibc.malloc.hugetlb"
# 1: transparent huge pages through madvise. (2 would take pages from a hugetlbfs pool,
# which a machine must reserve beforehand: not what this project relies on.)
VALUE = "1"
_THP_ENABLED = "/sys/kernel/mm/transparent_hugepage/enabled"
# Set in the environment of a restarted process, so that it never restarts again (a glibc
# that ignores the tunable would otherwise loop).
_RESTARTED = "JGRASP_HUGE_PAGES_RESTARTED"


def thp_mode(path: str = _THP_ENABLED) -> str:
    """The kernel's transparent-huge-page mode: ``"always"``, ``"madvise"``, ``"never"``, or
    ``"unavailable"`` where ``path`` cannot be read (not Linux, or no THP support)."""
    try:
        with open(path, encoding="ascii") as f:
            text = f.read()
    except OSError:
        return "unavailable"
    # The file lists every mode and brackets the current one: "always [madvise] never".
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else "unavailable"


def tunable_value(environ: os._Environ | dict | None = None) -> str | None:
    """The value of ``glibc.malloc.hugetlb`` in ``GLIBC_TUNABLES`` (``"a=1:b=2"``), or None."""
    environ = os.environ if environ is None else environ
    value = None
    for item in environ.get("GLIBC_TUNABLES", "").split(":"):
        name, _, setting = item.partition("=")
        if name.strip() == TUNABLE:
            value = setting.strip()  # glibc takes the last setting of a name
    return value


def glibc_has_tunable() -> bool:
    """Whether this process runs on glibc 2.35 or newer, the first with ``glibc.malloc.hugetlb``
    (older ones ignore it)."""
    name, version = platform.libc_ver()
    try:
        return name == "glibc" and tuple(int(p) for p in version.split(".")[:2]) >= (2, 35)
    except ValueError:
        return False


def status(environ: os._Environ | dict | None = None, thp_path: str = _THP_ENABLED) -> dict:
    """``{"thp", "glibc_tunable", "active"}`` for benchmark and run records.

    ``active``: large allocations get huge pages: THP ``always``, or ``madvise`` with the
    tunable at 1 under a glibc that knows it.
    """
    mode = thp_mode(thp_path)
    value = tunable_value(environ)
    active = mode == "always" or (mode == "madvise" and glibc_has_tunable() and value == VALUE)
    return {"thp": mode, "glibc_tunable": value, "active": active}


def describe(record: dict) -> str:
    """One line for a console: ``"huge pages on (THP madvise, glibc.malloc.hugetlb=1)"``."""
    setting = (
        f"{TUNABLE}={record['glibc_tunable']}"
        if record["glibc_tunable"] is not None
        else f"{TUNABLE} unset"
    )
    state = "on" if record["active"] else "off"
    return f"huge pages {state} (THP {record['thp']}, {setting})"


def restart_argv(
    orig_argv: list[str], environ: os._Environ | dict | None = None, thp_path: str = _THP_ENABLED
) -> tuple[list[str], dict] | None:
    """The command line and environment to start this process again with huge pages on, or
    None where that would change nothing (already on, THP not in madvise mode, not glibc), the
    user set the tunable themselves, or this process is already the restarted one.

    ``orig_argv`` is :data:`sys.orig_argv` (the interpreter, its options, then the script or
    ``-m module`` and the arguments), so the new process runs exactly what this one was asked to.
    """
    environ = os.environ if environ is None else environ
    if environ.get(_RESTARTED) or advice(environ, thp_path) is None:
        return None
    current = environ.get("GLIBC_TUNABLES")
    setting = f"{TUNABLE}={VALUE}"
    env = {**environ, "GLIBC_TUNABLES": f"{current}:{setting}" if current else setting}
    env[_RESTARTED] = "1"
    return list(orig_argv), env


def restart_with_huge_pages(orig_argv: list[str]) -> None:
    """Replaces this process by itself with huge pages on (``os.execve``), where
    :func:`restart_argv` says it pays; returns where it does not. Call it first thing, before
    any work a restart would repeat."""
    plan = restart_argv(orig_argv)
    if plan is None:
        return
    argv, env = plan
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, argv, env)


def advice(environ: os._Environ | dict | None = None, thp_path: str = _THP_ENABLED) -> str | None:
    """What to set, where huge pages are off only because the tunable is missing; else None
    (also where the user set it to something else: their choice). Printed by the CLI where a
    restart did not turn them on."""
    record = status(environ, thp_path)
    if record["glibc_tunable"] is not None or record["thp"] != "madvise":
        return None
    if record["active"] or not glibc_has_tunable():
        return None
    current = (environ if environ is not None else os.environ).get("GLIBC_TUNABLES")
    wanted = f"{current}:{TUNABLE}={VALUE}" if current else f"{TUNABLE}={VALUE}"
    return (
        f"jgrasp: XLA's step buffers are on 4 KiB pages here; start the process with "
        f"GLIBC_TUNABLES={wanted} (the Makefile does) for huge pages: far fewer page faults "
        f"per step, and faster steps on some CPUs (README § Train step)"
    )
