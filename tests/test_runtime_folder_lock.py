"""One writer per run folder (``jgrasp/runtime/folder_lock.py``): a second holder is refused,
a dead holder's lock is gone, and children do not inherit it."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from jgrasp.core.errors import UserError
from jgrasp.runtime import folder_lock

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _holder(folder: str) -> subprocess.Popen:
    """A process that takes ``folder``'s lock, says so on stdout, and sleeps."""
    script = textwrap.dedent(
        f"""
        import sys, time
        from jgrasp.runtime import folder_lock
        with folder_lock.hold({folder!r}, "training", "wait"):
            print("held", flush=True)
            time.sleep(120)
        """
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script, "--marker-arg"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_holder_is_refused_with_the_first_ones_description(tmp_path):
    folder = str(tmp_path / "run")
    proc = _holder(folder)
    try:
        with pytest.raises(folder_lock.FolderInUse) as err:
            with folder_lock.hold(folder, "training", "set --config.workdir to another folder"):
                pytest.fail("the lock of a live process was taken")
        message = str(err.value)
        assert isinstance(err.value, UserError)  # the CLI prints it as one line
        assert message.startswith(f"{folder}: another jgrasp process is training in this folder")
        assert f"pid {proc.pid} on " in message
        assert "--marker-arg" in message  # the holder's command line
        assert message.endswith(": set --config.workdir to another folder")
    finally:
        proc.kill()
        proc.wait()


def test_a_killed_holder_leaves_no_lock_behind(tmp_path):
    folder = str(tmp_path / "run")
    proc = _holder(folder)
    os.kill(proc.pid, signal.SIGKILL)  # no finally, no cleanup: the kernel drops the lock
    proc.wait()
    with folder_lock.hold(folder, "training", "wait") as path:
        with open(path) as f:
            assert json.load(f)["pid"] == os.getpid()  # the new holder describes itself


def test_the_lock_is_per_holder_in_one_process_too_and_released_on_exit(tmp_path):
    folder = str(tmp_path / "sweep")
    with folder_lock.hold(folder, "running sweep x", "wait"):
        with pytest.raises(folder_lock.FolderInUse, match=f"pid {os.getpid()} "):
            with folder_lock.hold(folder, "running sweep x", "wait"):
                pass
    with folder_lock.hold(folder, "running sweep x", "wait"):
        pass  # released when the block ended


def test_a_child_started_while_holding_does_not_keep_the_lock(tmp_path):
    """grain's workers are started by the trainer: a worker alive after its trainer must not
    keep the folder locked (the descriptor is not inherited)."""
    folder = str(tmp_path / "run")
    with folder_lock.hold(folder, "training", "wait"):
        child = subprocess.Popen(["sleep", "60"], close_fds=False)
    try:
        time.sleep(0.1)
        assert child.poll() is None
        with folder_lock.hold(folder, "training", "wait"):
            pass
    finally:
        child.kill()
        child.wait()


@pytest.mark.parametrize("content", ["", "{not json", '{"pid": 1}', "[]"])
def test_an_unreadable_description_still_gives_a_message(tmp_path, content):
    path = tmp_path / folder_lock.LOCK_FILE
    path.write_text(content)
    assert folder_lock.describe_holder(str(path)) == "a process that has not described itself"


def test_each_host_of_a_job_locks_its_own_file(tmp_path):
    """The hosts of one job share the folder; a second job's hosts each meet their own holder."""
    folder = str(tmp_path / "run")
    with folder_lock.hold(folder, "training", "wait", process_index=0):
        with folder_lock.hold(folder, "training", "wait", process_index=1) as path:
            assert path == os.path.join(folder, folder_lock.LOCK_FILE + ".1")
            for host in (0, 1):
                with pytest.raises(folder_lock.FolderInUse):
                    with folder_lock.hold(folder, "training", "wait", process_index=host):
                        pass


def test_another_users_lock_file_is_locked_read_only(tmp_path, monkeypatch):
    """A lock file this user may not write (left by another user in a shared folder) is still
    locked, opened read-only; its description stays the last writer's."""
    folder = tmp_path / "run"
    folder.mkdir()
    path = folder / folder_lock.LOCK_FILE
    path.write_text('{"pid": 1, "host": "other", "started": 0, "command": "jgrasp train"}')
    real_open = os.open

    def no_write_access(file, flags, *args):
        if flags & os.O_RDWR:
            raise PermissionError(13, "Permission denied")  # root ignores chmod: pretend
        return real_open(file, flags, *args)

    monkeypatch.setattr(folder_lock.os, "open", no_write_access)
    with folder_lock.hold(str(folder), "training", "wait"):
        monkeypatch.setattr(folder_lock.os, "open", real_open)
        with pytest.raises(folder_lock.FolderInUse, match=r"pid 1 on other, since 1970-01-01"):
            with folder_lock.hold(str(folder), "training", "wait"):
                pass
