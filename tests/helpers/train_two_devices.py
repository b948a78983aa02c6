"""Run as a subprocess with 2 host devices: one step under pmap, shard_map and one device.

Prints a JSON line with the gradient norms and the max parameter differences;
``tests/test_train_step.py`` asserts on it.
"""

from __future__ import annotations

import json
import os
import sys

os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import numpy as np  # noqa: E402
import train_standin as ts  # noqa: E402

from jgrasp.train import state as st  # noqa: E402
from jgrasp.train import step as sp  # noqa: E402
from jgrasp.train.layout import ParamLayout  # noqa: E402


def run(mode: str, devices, kernels: str, steps: int = 2):
    model = ts.TinyDetector(kernels)
    optimizer = st.make_optimizer(ts.optim_cfg(), 10)
    forward = sp.make_loss_fn(
        model, ts.tiny_loss, ts.loss_cfg(), ParamLayout.of_model(model, (ts.SIZE, ts.SIZE, 3))
    )
    parallel = sp.Parallel(mode, tuple(devices))
    state = st.create_train_state(
        model, optimizer, jax.random.key(0), (ts.SIZE, ts.SIZE, 3), ts.loss_cfg(), ema=True
    )
    fn = parallel.wrap(
        sp.make_train_step(
            forward, optimizer, ema_decay=0.9, lr_shape=lambda c: 1.0, reduce=parallel.reduce
        )
    )
    state = parallel.put_state(state)
    norms = []
    for i in range(steps):
        state, metrics = fn(state, parallel.put_batch(ts.batch(i)), jax.random.key(1))
        norms.append(float(parallel.unreplicate(metrics)["grad_norm"]))
    return parallel.get_state(state), norms


def max_diff(a, b) -> float:
    return max(
        float(np.max(np.abs(x - y)))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
    )


if __name__ == "__main__":
    assert jax.device_count() == 2, jax.devices()
    impl = sys.argv[1] if len(sys.argv) > 1 else "xla"
    one, norms_one = run("pmap", jax.devices()[:1], impl)
    pm, norms_pm = run("pmap", jax.devices(), impl)
    sm, norms_sm = run("shard_map", jax.devices(), impl)
    print(
        json.dumps(
            {
                "norms_one": norms_one,
                "norms_pmap": norms_pm,
                "norms_shard_map": norms_sm,
                "pmap_vs_shard_map": max_diff(pm.params, sm.params),
                "pmap_vs_one": max_diff(pm.params, one.params),
                "ema_pmap_vs_shard_map": max_diff(pm.ema_params, sm.ema_params),
                "steps": [int(pm.step), int(sm.step)],
            }
        )
    )
