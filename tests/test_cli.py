"""The `jgrasp` command: usage, and user errors reported as one line without a traceback."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "jgrasp.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def test_unknown_command_prints_usage():
    out = _cli("frobnicate")
    assert out.returncode == 2
    assert "Commands:" in out.stdout


def test_eval_without_checkpoint_is_one_clear_line(tmp_path):
    out = _cli("eval", "--config=experiments/tiny.py", f"--config.workdir={tmp_path / 'run'}")
    assert out.returncode == 1
    assert "no checkpoint under" in out.stderr and "make train EXP=tiny" in out.stderr
    assert "Traceback" not in out.stderr
