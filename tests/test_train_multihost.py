"""Two processes on this CPU as two hosts: ``jax.distributed`` from the launcher's environment,
a pmap spanning both, each host reading its own data shard, orbax checkpoints from both.

Host 1 starts its work ``LATE_S`` seconds after joining, longer than gloo waits when it
makes its communicator (30 s): the run must not depend on the hosts starting together,
which a loaded machine (or another test beside this one) does not give.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from tests.helpers import train_data

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
LATE_S = 40
PORT_TRIES = 3

pytestmark = pytest.mark.xdist_group("multihost")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _run_two_hosts(data_root: str, workdir: str, outs: list[str]) -> list[tuple[int, str]]:
    """Both processes' ``(returncode, stderr)``; a new port when the coordinator's was taken
    meanwhile."""
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    for _ in range(PORT_TRIES):
        port = str(_free_port())
        procs = [
            subprocess.Popen(
                [
                    sys.executable,
                    os.path.join(HERE, "helpers", "train_multihost.py"),
                    str(i),
                    port,
                    data_root,
                    workdir,
                    outs[i],
                    str(LATE_S if i == 1 else 0),
                ],
                cwd=ROOT,
                env=env,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
            )
            for i in range(2)
        ]
        results = []
        for p in procs:
            try:
                _, err = p.communicate(timeout=600)
            except subprocess.TimeoutExpired:
                for q in procs:
                    q.kill()
                raise
            results.append((p.returncode, err))
        if not any(code and "Address already in use" in err for code, err in results):
            return results
    return results


def test_two_process_run_trains_one_model_and_checkpoints_both_hosts(tmp_path):
    data_root = train_data.write_dataset(str(tmp_path / "data"), size=64)
    workdir = str(tmp_path / "run")
    outs = [str(tmp_path / f"out{i}.json") for i in range(2)]
    results = _run_two_hosts(data_root, workdir, outs)
    assert all(code == 0 for code, _ in results), "\n---\n".join(err[-3000:] for _, err in results)
    out = [json.load(open(path)) for path in outs]
    assert [o["process_index"] for o in out] == [0, 1]
    assert all(o["process_count"] == 2 and o["devices"] == 2 and o["step"] == 4 for o in out)
    # One model: the gradient was averaged over both hosts' batches, so both end with the same
    # parameters.
    assert out[0]["params"] == out[1]["params"]
    assert out[0]["loss"] == out[1]["loss"]
    # The checkpoint holds one grain iterator state per host.
    data_dir = os.path.join(workdir, "ckpt", "4", "data")
    assert len([f for f in os.listdir(data_dir) if "process" in f or f.endswith(".json")]) >= 2, (
        os.listdir(data_dir)
    )
