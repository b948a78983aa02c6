"""``jgrasp stream``: a folder of frames through a stand-in checkpoint; a bad source on the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from tests.helpers import export_standin, train_data
from tests.test_system_sources import _write_folder

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

pytestmark = pytest.mark.xdist_group("predict")


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "jgrasp.app.cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_stream_on_a_folder_writes_the_logs(tmp_path, capsys):
    """What ``jgrasp stream --source DIR --frames 0`` runs (in-process: one JAX start-up less)."""
    from jgrasp.system import stream

    data = train_data.write_dataset(str(tmp_path / "data"), size=64)
    config = export_standin.tiny_config(data, str(tmp_path / "run"), modules=False)
    export_standin.write_checkpoint(config)
    frames = _write_folder(tmp_path / "frames", n=3)
    out = tmp_path / "out"
    res = stream.stream_for_config(config, source=str(frames), max_frames=0, out=str(out))
    assert "3 of 3 frames" in capsys.readouterr().out
    stats = json.loads((out / "stats.json").read_text())
    assert stats == json.loads(json.dumps(res.summary))
    assert stats["frames_processed"] == 3 and stats["latency_s"]["infer_s"]["n"] == 3
    assert len((out / "frames.jsonl").read_text().splitlines()) == 3


def test_stream_with_an_unknown_source_is_one_line(tmp_path):
    r = _cli(
        "stream",
        "--config=experiments/tiny.py",
        f"--ckpt={tmp_path}",
        f"--source={tmp_path / 'nope'}",
    )
    assert r.returncode == 2
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("jgrasp stream: error:") and "nope" in last
