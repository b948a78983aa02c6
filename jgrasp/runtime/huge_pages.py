"""Whether this process's large allocations can sit on transparent huge pages (Linux, glibc).

XLA:CPU allocates a train step's temporary buffers with ``malloc`` (hundreds of MB for a
320 px step). glibc serves blocks that large with ``mmap`` and returns them with ``munmap``,
so every step faults its buffers in again, 4 KiB at a time: tens of thousands of page faults per
step. With glibc's tunable ``glibc.malloc.hugetlb=1`` malloc marks those mappings
``MADV_HUGEPAGE``, and where the kernel's transparent huge pages are in ``madvise`` mode it backs
them with 2 MiB pages, 512 times fewer faults. README § Train step has the measurements.

glibc reads its tunables once, when a process starts: the variable must be in the environment
before Python runs. The Makefile exports it for every target, and the CLI's entry point starts
itself again with it where it is missing and would matter (:func:`restart_argv`, once: a marker
variable stops a second restart). Nothing here changes a computed value.
"""

from __future__ import annotations

import os
import platform
import sys

TUNABLE = "glibc.malloc.hugetlb"
# 1: transparent huge pages through madvise. (2 would take pages from a hugetlbfs pool,
# which a machine must reserve beforehand: not what this project relies on.)
VALUE = "1"
_THP_ROOT = "/sys/kernel/mm/transparent_hugepage"
# Set in the environment of a restarted process, so that it never restarts again (a glibc
# that ignores the tunable would otherwise loop).
_RESTARTED = "JGRASP_HUGE_PAGES_RESTARTED"


def _bracketed(path: str) -> str | None:
    """The bracketed word of a sysfs mode file ("always [madvise] never"), None if unreadable."""
    try:
        with open(path, encoding="ascii") as f:
            text = f.read()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1 : end] if 0 <= start < end else None


def thp_mode(root: str = _THP_ROOT) -> str:
    """The kernel's transparent-huge-page mode for the PMD-sized pages malloc's large blocks
    can get: ``"always"``, ``"madvise"``, ``"never"``, or ``"unavailable"`` (not Linux, or no
    THP support).

    Kernels with per-size THP controls (``hugepages-<size>kB/enabled``) decide there; their
    ``inherit`` takes the top-level ``enabled``.
    """
    top = _bracketed(os.path.join(root, "enabled"))
    if top is None:
        return "unavailable"
    try:
        with open(os.path.join(root, "hpage_pmd_size"), encoding="ascii") as f:
            pmd_kb = int(f.read()) // 1024
    except (OSError, ValueError):
        return top
    per_size = _bracketed(os.path.join(root, f"hugepages-{pmd_kb}kB", "enabled"))
    return top if per_size in (None, "inherit") else per_size


def start_environ() -> dict[str, str]:
    """The environment this process started with (``/proc/self/environ``), which is what glibc
    read its tunables from; ``os.environ`` where that file cannot be read."""
    try:
        with open("/proc/self/environ", "rb") as f:
            raw = f.read()
    except OSError:
        return dict(os.environ)
    env = {}
    for item in raw.split(b"\0"):
        name, sep, value = item.partition(b"=")
        if sep:
            env[name.decode(errors="replace")] = value.decode(errors="replace")
    return env


def tunable_value(environ: os._Environ | dict | None = None) -> str | None:
    """The value of ``glibc.malloc.hugetlb`` in ``GLIBC_TUNABLES`` (``"a=1:b=2"``), or None;
    by default that of the environment the process started with."""
    environ = start_environ() if environ is None else environ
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


def status(environ: os._Environ | dict | None = None, thp_root: str = _THP_ROOT) -> dict:
    """``{"thp", "glibc_tunable", "active"}`` for benchmark and run records.

    ``active``: large allocations get huge pages: THP ``always``, or ``madvise`` with the
    tunable at 1 (in the environment the process started with, by default) under a glibc that
    knows it. (A setuid process, whose tunables glibc ignores, is not told apart.)
    """
    mode = thp_mode(thp_root)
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
    orig_argv: list[str], environ: os._Environ | dict | None = None, thp_root: str = _THP_ROOT
) -> tuple[list[str], dict] | None:
    """The command line and environment to start this process again with huge pages on, or
    None where that would change nothing (already on, THP not in madvise mode, not glibc), the
    user set the tunable themselves, or this process is already the restarted one.

    ``orig_argv`` is :data:`sys.orig_argv` (the interpreter, its options, then the script or
    ``-m module`` and the arguments), so the new process runs exactly what this one was asked to.
    ``environ``: the environment to judge and to pass on (default: judged on the one the
    process started with, passed on as it is now).
    """
    judged = start_environ() if environ is None else environ
    if judged.get(_RESTARTED) or advice(judged, thp_root) is None:
        return None
    env = dict(os.environ if environ is None else environ)
    env["GLIBC_TUNABLES"] = _with_tunable(env.get("GLIBC_TUNABLES"))
    env[_RESTARTED] = "1"
    return list(orig_argv), env


def _with_tunable(current: str | None) -> str:
    """``GLIBC_TUNABLES`` with the huge-page setting appended to what it held."""
    setting = f"{TUNABLE}={VALUE}"
    return f"{current}:{setting}" if current else setting


def _restartable(orig_argv: list[str]) -> bool:
    """Whether running ``orig_argv`` again repeats this command and nothing else: not a program
    read from stdin (already consumed), an interactive session or one under a debugger."""
    interactive = sys.flags.interactive or hasattr(sys, "ps1")
    return len(orig_argv) > 1 and orig_argv[1] != "-" and not interactive and sys.gettrace() is None


def restart_with_huge_pages(orig_argv: list[str]) -> None:
    """Replaces this process by itself with huge pages on (``os.execve``), where
    :func:`restart_argv` says it pays; returns where it does not, or where the restart fails
    (the command then runs on 4 KiB pages). Call it first thing, before any work a restart
    would repeat: only from a program's entry point."""
    plan = restart_argv(orig_argv) if _restartable(orig_argv) else None
    if plan is None:
        return
    argv, env = plan
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    try:
        os.execve(sys.executable, argv, env)
    except OSError:
        return


def advice(environ: os._Environ | dict | None = None, thp_root: str = _THP_ROOT) -> str | None:
    """What to set, where huge pages are off only because the tunable is missing; else None
    (also where the user set it to something else: their choice). Printed by the CLI where a
    restart did not turn them on."""
    environ = start_environ() if environ is None else environ
    if tunable_value(environ) is not None or thp_mode(thp_root) != "madvise":
        return None
    if not glibc_has_tunable():
        return None
    wanted = _with_tunable(environ.get("GLIBC_TUNABLES"))
    return (
        f"jgrasp: XLA's step buffers are on 4 KiB pages here; start the process with "
        f"GLIBC_TUNABLES={wanted} (the Makefile does) for huge pages: far fewer page faults "
        f"per step, and faster steps on some CPUs (README § Train step)"
    )
