"""The `jgrasp` command: usage, and user errors reported as one line without a traceback."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "jgrasp.app.cli", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def test_unknown_command_prints_usage():
    out = _cli("frobnicate")
    assert out.returncode == 2
    assert "Commands:" in out.stdout
    out = _cli("trian")
    assert out.returncode == 2 and "unknown command 'trian' (did you mean 'train'?)" in out.stderr


def test_eval_without_checkpoint_is_one_clear_line(tmp_path):
    out = _cli("eval", "--config=experiments/tiny.py", f"--config.workdir={tmp_path / 'run'}")
    assert out.returncode == 2
    assert "no checkpoint under" in out.stderr and "make train EXP=tiny" in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    # -v shows where it came from.
    out = _cli("eval", "--config=experiments/tiny.py", f"--config.workdir={tmp_path / 'run'}", "-v")
    assert out.returncode != 0 and "Traceback" in out.stderr and "FileNotFoundError: no checkpoint" in out.stderr


def test_missing_config_file_and_unknown_field_are_one_line():
    out = _cli("train", "--config=experiments/doesnotexist.py")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip() == ("jgrasp train: error: experiments/doesnotexist.py: no such config file; "
                                  "experiments in experiments/: paper, quickstart, tiny")
    out = _cli("train", "--config=experiments/tiny.py", "--config.model.nonexistent=1")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--config.model.nonexistent: config.model has no field 'nonexistent'" in out.stderr
    out = _cli("train", "--config=experiments/tiny.py", "--config.optim.lrr=1")
    assert "config.optim has no field 'lrr' (closest: config.optim.lr)" in out.stderr


def test_out_of_range_config_is_one_line_before_anything_is_built(tmp_path):
    workdir = tmp_path / "run"
    out = _cli("train", "--config=experiments/tiny.py", "--config.data.image_size=100",
               f"--config.workdir={workdir}", f"--config.data.root={tmp_path / 'data'}")
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.strip() == ("jgrasp train: error: config.data.image_size = 100: must be a positive multiple "
                                  "of 32 (the coarsest feature stride)")
    assert not workdir.exists() and not (tmp_path / "data").exists()  # no data generated, no run started


def test_user_errors_exit_2_and_bugs_keep_their_traceback(monkeypatch, capsys):
    from jgrasp.app import cli
    from jgrasp.core.errors import ConfigError

    def config_error(command):
        raise ConfigError("config.x = 1: must be 2")

    monkeypatch.setattr(cli, "_run", config_error)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["jgrasp", "model-info", "--config=experiments/tiny.py"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err == "jgrasp model-info: error: config.x = 1: must be 2\n"

    def bug(command):
        raise KeyError("a programming error")

    monkeypatch.setattr(cli, "_run", bug)
    with pytest.raises(KeyError, match="a programming error"):
        cli.main(["jgrasp", "model-info", "--config=experiments/tiny.py"])
