"""Huge pages for XLA's step buffers: the tunable's parsing, the Makefile's export, and that the
tunable really changes how a large malloc block is faulted in."""

from __future__ import annotations

import ast
import os
import pathlib
import platform
import subprocess
import sys
import textwrap

import pytest

from jgrasp.runtime import huge_pages

REPO = pathlib.Path(__file__).resolve().parents[1]


def _thp_file(tmp_path, text: str, per_size: str | None = None) -> str:
    """A sysfs-like THP folder: ``enabled`` holds ``text``; ``per_size``, where given, is the
    2 MiB size's own ``enabled``."""
    root = tmp_path / f"thp{len(list(tmp_path.iterdir()))}"
    root.mkdir()
    (root / "enabled").write_text(text)
    if per_size is not None:
        (root / "hpage_pmd_size").write_text("2097152\n")
        (root / "hugepages-2048kB").mkdir()
        (root / "hugepages-2048kB" / "enabled").write_text(per_size)
    return str(root)


def test_thp_mode_reads_the_bracketed_mode(tmp_path):
    assert huge_pages.thp_mode(_thp_file(tmp_path, "always [madvise] never\n")) == "madvise"
    assert huge_pages.thp_mode(_thp_file(tmp_path, "[always] madvise never\n")) == "always"
    assert huge_pages.thp_mode(str(tmp_path / "missing")) == "unavailable"
    assert huge_pages.thp_mode(_thp_file(tmp_path, "garbage")) == "unavailable"
    # Per-size controls decide for the PMD size; "inherit" takes the top-level mode.
    inherit = _thp_file(tmp_path, "always [madvise] never", "always [inherit] madvise never")
    assert huge_pages.thp_mode(inherit) == "madvise"
    off = _thp_file(tmp_path, "always [madvise] never", "always inherit madvise [never]")
    assert huge_pages.thp_mode(off) == "never"
    on = _thp_file(tmp_path, "always madvise [never]", "always inherit [madvise] never")
    assert huge_pages.thp_mode(on) == "madvise"


def test_start_environ_is_the_environment_the_process_started_with(monkeypatch):
    before = huge_pages.start_environ()
    assert before.get("PATH") == os.environ.get("PATH")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=7")  # too late for glibc
    assert huge_pages.start_environ().get("GLIBC_TUNABLES") == before.get("GLIBC_TUNABLES")


def test_tunable_value_takes_the_last_setting_among_others():
    assert huge_pages.tunable_value({}) is None
    assert huge_pages.tunable_value({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}) is None
    env = {
        "GLIBC_TUNABLES": "glibc.malloc.hugetlb=0:glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    }
    assert huge_pages.tunable_value(env) == "1"


def test_status_and_advice_follow_mode_and_tunable(tmp_path, monkeypatch):
    monkeypatch.setattr(platform, "libc_ver", lambda: ("glibc", "2.36"))
    madvise = _thp_file(tmp_path, "always [madvise] never\n")
    on = {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    assert huge_pages.status(on, madvise) == {
        "thp": "madvise",
        "glibc_tunable": "1",
        "active": True,
    }
    assert huge_pages.advice(on, madvise) is None
    assert huge_pages.describe(huge_pages.status(on, madvise)) == (
        "huge pages on (THP madvise, glibc.malloc.hugetlb=1)"
    )

    other = {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}
    assert not huge_pages.status(other, madvise)["active"]
    hint = huge_pages.advice(other, madvise)
    assert "GLIBC_TUNABLES=glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1" in hint
    assert huge_pages.describe(huge_pages.status(other, madvise)) == (
        "huge pages off (THP madvise, glibc.malloc.hugetlb unset)"
    )

    # Where the kernel decides alone (always) or refuses (never), the tunable changes nothing.
    assert huge_pages.status({}, _thp_file(tmp_path, "[always] madvise never"))["active"]
    assert huge_pages.advice({}, _thp_file(tmp_path, "always madvise [never]")) is None


@pytest.mark.parametrize(
    "given, exported",
    [
        (None, "glibc.malloc.hugetlb=1"),
        ("glibc.malloc.arena_max=2", "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"),
        ("glibc.malloc.hugetlb=0", "glibc.malloc.hugetlb=0"),  # the user's own setting wins
    ],
)
@pytest.mark.parametrize("on_command_line", [False, True])
def test_makefile_exports_the_tunable(given, exported, on_command_line):
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "MAKEFLAGS")}
    args = ["show"]
    if given is not None and on_command_line:
        args.append(f"GLIBC_TUNABLES={given}")
    elif given is not None:
        env["GLIBC_TUNABLES"] = given
    out = subprocess.run(
        ["make", "-s", "--no-print-directory", "--eval", 'show: ; @echo "$$GLIBC_TUNABLES"'] + args,
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == exported


_PROBE = textwrap.dedent(
    """
    import ctypes
    libc = ctypes.CDLL(None)
    libc.malloc.restype = ctypes.c_void_p
    block = libc.malloc(256 << 20)  # past glibc's mmap threshold, like XLA's step buffers
    inside = False
    for line in open("/proc/self/smaps"):
        if "-" in line.split()[0] and ":" not in line.split()[0]:
            lo, hi = (int(x, 16) for x in line.split()[0].split("-"))
            inside = lo <= block < hi
        elif inside and line.startswith("VmFlags:"):
            print(line.split()[1:])
    """
)


def _vm_flags(tunables: str | None) -> list[str]:
    """The kernel's flags of the mapping that holds a fresh 256 MiB malloc block."""
    env = {k: v for k, v in os.environ.items() if k != "GLIBC_TUNABLES"}
    if tunables is not None:
        env["GLIBC_TUNABLES"] = tunables
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True
    )
    return ast.literal_eval(out.stdout.strip())


@pytest.mark.skipif(
    huge_pages.thp_mode() != "madvise" or not huge_pages.glibc_has_tunable(),
    reason=f"needs glibc >= 2.35 and THP in madvise mode (this kernel: {huge_pages.thp_mode()})",
)
def test_the_tunable_marks_a_large_block_for_huge_pages():
    """With the tunable glibc advises the block's mapping MADV_HUGEPAGE (VmFlags ``hg``), which
    in madvise mode is what lets the kernel back it with 2 MiB pages; without it, not. (Whether
    the kernel then finds free 2 MiB pages depends on the machine's memory, so the page faults
    themselves are the benchmarks' business.)"""
    assert "hg" not in _vm_flags(None)
    assert "hg" in _vm_flags(f"{huge_pages.TUNABLE}={huge_pages.VALUE}")


def test_restart_argv_adds_the_tunable_once(tmp_path, monkeypatch):
    monkeypatch.setattr(platform, "libc_ver", lambda: ("glibc", "2.36"))
    madvise = _thp_file(tmp_path, "always [madvise] never\n")
    argv = ["/venv/bin/python", "-m", "jgrasp.app.cli", "train", "--config=x.py"]
    plan = huge_pages.restart_argv(argv, {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, madvise)
    assert plan is not None
    new_argv, env = plan
    assert new_argv == argv
    assert env["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    # The restarted process (marker set) and one that has the tunable never restart.
    assert huge_pages.restart_argv(argv, env, madvise) is None
    assert (
        huge_pages.restart_argv(argv, {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}, madvise) is None
    )
    # A program read from stdin (consumed) or a bare interpreter is not run again.
    assert not huge_pages._restartable(["/venv/bin/python", "-"])
    assert not huge_pages._restartable(["/venv/bin/python"])
    # The user's own setting is theirs: no restart, no advice.
    assert (
        huge_pages.restart_argv(argv, {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, madvise) is None
    )
    assert huge_pages.advice({"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}, madvise) is None
    # Nothing to gain: THP always or never, a glibc before 2.35 or none.
    assert huge_pages.restart_argv(argv, {}, _thp_file(tmp_path, "[always] madvise never")) is None
    assert huge_pages.restart_argv(argv, {}, _thp_file(tmp_path, "always madvise [never]")) is None
    monkeypatch.setattr(platform, "libc_ver", lambda: ("glibc", "2.31"))
    assert huge_pages.restart_argv(argv, {}, madvise) is None
    monkeypatch.setattr(platform, "libc_ver", lambda: ("", ""))
    assert huge_pages.restart_argv(argv, {}, madvise) is None


_RESTART_PROBE = textwrap.dedent(
    """
    import os, sys
    from jgrasp.runtime import huge_pages
    print("start", os.environ.get("GLIBC_TUNABLES"), flush=True)
    huge_pages.restart_with_huge_pages(sys.orig_argv)
    print("run", os.environ.get("GLIBC_TUNABLES"), huge_pages.status()["active"])
    """
)


@pytest.mark.skipif(
    huge_pages.thp_mode() != "madvise" or not huge_pages.glibc_has_tunable(),
    reason=f"needs glibc >= 2.35 and THP in madvise mode (this kernel: {huge_pages.thp_mode()})",
)
def test_a_process_restarts_itself_with_huge_pages_once():
    env = {
        k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", huge_pages._RESTARTED)
    }
    out = subprocess.run(
        [sys.executable, "-c", _RESTART_PROBE],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.splitlines() == [
        "start None",
        "start glibc.malloc.hugetlb=1",
        "run glibc.malloc.hugetlb=1 True",
    ]
