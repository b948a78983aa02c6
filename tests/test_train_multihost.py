"""Two processes on this CPU as two hosts: ``jax.distributed`` from the launcher's environment,
a pmap spanning both, each host reading its own data shard, orbax checkpoints from both."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from tests import train_data

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

pytestmark = pytest.mark.xdist_group("multihost")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_process_run_trains_one_model_and_checkpoints_both_hosts(tmp_path):
    data_root = train_data.write_dataset(str(tmp_path / "data"), size=64)
    workdir = str(tmp_path / "run")
    port = str(_free_port())
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    procs = [subprocess.Popen([sys.executable, os.path.join(HERE, "train_multihost.py"), str(i), port, data_root,
                               workdir, str(tmp_path / f"out{i}.json")], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    errors = []
    for p in procs:
        try:
            _, err = p.communicate(timeout=420)
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            raise
        errors.append(err)
    assert all(p.returncode == 0 for p in procs), "\n---\n".join(e[-3000:] for e in errors)
    out = [json.load(open(tmp_path / f"out{i}.json")) for i in range(2)]
    assert [o["process_index"] for o in out] == [0, 1]
    assert all(o["process_count"] == 2 and o["devices"] == 2 and o["step"] == 4 for o in out)
    # One model: the gradient was averaged over both hosts' batches, so both end with the same parameters.
    assert out[0]["params"] == out[1]["params"]
    assert out[0]["loss"] == out[1]["loss"]
    # The checkpoint holds one grain iterator state per host.
    data_dir = os.path.join(workdir, "ckpt", "4", "data")
    assert len([f for f in os.listdir(data_dir) if "process" in f or f.endswith(".json")]) >= 2, os.listdir(data_dir)
