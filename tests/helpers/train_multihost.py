"""One process of a 2-process (2 "hosts") tiny training run on this CPU.

``tests/test_train_multihost.py`` starts two, each as
``python tests/helpers/train_multihost.py PROCESS_ID PORT DATA_ROOT WORKDIR OUT_JSON [LATE_S]``.
The process joins the job the way a launcher would have it (``JAX_COORDINATOR_ADDRESS``,
``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID`` read by
``distributed.maybe_initialize_distributed``), waits ``LATE_S`` seconds after joining
(a host that starts its work late, as a loaded machine makes it), trains with
``jax.pmap`` spanning both processes' devices (each reading its own shard of the
data), and writes what the test checks: the parameter hash it ends with, its step
and last loss.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time

process_id, port, data_root, workdir, out = sys.argv[1:6]
late_s = float(sys.argv[6]) if len(sys.argv) > 6 else 0.0
os.environ.update(
    {
        "JAX_COORDINATOR_ADDRESS": f"localhost:{port}",
        "JAX_NUM_PROCESSES": "2",
        "JAX_PROCESS_ID": process_id,
        "JAX_PLATFORMS": "cpu",
    }
)
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from experiments import tiny  # noqa: E402
from jgrasp.runtime import distributed  # noqa: E402
from jgrasp.train import loop  # noqa: E402

distributed.maybe_initialize_distributed()
time.sleep(late_s)
config = tiny.get_config()
config.data.root = data_root
config.workdir = workdir
config.train.steps = 4
config.train.evaluate_at_end = False
result = loop.train(config)

h = hashlib.sha256()
for leaf in jax.tree.leaves(result["state"].params):
    h.update(np.ascontiguousarray(leaf).tobytes())
with open(out, "w") as f:
    json.dump(
        {
            "process_index": jax.process_index(),
            "process_count": jax.process_count(),
            "devices": jax.device_count(),
            "step": int(result["state"].step),
            "params": h.hexdigest(),
            "loss": float(np.asarray(result["metrics"]["train/loss"])),
        },
        f,
    )
