"""The train step on a tiny stand-in model: devices, replicas, NaN stop, optimiser, metrics."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgrasp.train import state as st
from jgrasp.train import step as sp
from jgrasp.train.layout import ParamLayout
from tests.helpers import train_standin as ts

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)


def _setup(
    optim=None, loss=None, mode="pmap", replicas=1, ema=None, replica_batch=False, kernels="xla"
):
    model = ts.TinyDetector(kernels)
    optim = optim or ts.optim_cfg()
    loss = loss or ts.loss_cfg()
    optimizer = st.make_optimizer(optim, 10)
    forward = sp.make_loss_fn(
        model, ts.tiny_loss, loss, ParamLayout.of_model(model, (ts.SIZE, ts.SIZE, 3))
    )
    parallel = sp.Parallel(
        mode, tuple(jax.local_devices()[:1]), replicas=replicas, replica_batch=replica_batch
    )
    lr_shape = st.lr_shape(optim, 10)
    fn = parallel.wrap(
        sp.make_train_step(
            forward, optimizer, ema_decay=ema, lr_shape=lr_shape, reduce=parallel.reduce
        )
    )
    return model, optimizer, parallel, fn, loss


def _train(fn, parallel, state, batches, key):
    state = parallel.put_state(state)
    metrics = []
    for b in batches:
        state, m = fn(state, parallel.put_batch(b), key)
        metrics.append(jax.device_get(parallel.unreplicate(m)))
    return parallel.get_state(state), metrics


@pytest.mark.parametrize("kernels", ["xla", "native", "native_bf16conv"])
def test_two_device_pmap_and_shard_map_give_the_same_update_as_one_device(kernels):
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}
    out = subprocess.run(
        [sys.executable, os.path.join(HERE, "helpers", "train_two_devices.py"), kernels],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    # Gradient norms: the mean gradient over the 4 images, whatever the split over devices
    # (a summed instead of averaged gradient under shard_map would be 2x here).
    np.testing.assert_allclose(r["norms_pmap"], r["norms_one"], rtol=1e-5)
    np.testing.assert_allclose(r["norms_shard_map"], r["norms_one"], rtol=1e-5)
    assert r["pmap_vs_shard_map"] < 1e-6
    assert r["ema_pmap_vs_shard_map"] < 1e-6
    assert r["pmap_vs_one"] < 1e-5
    assert r["steps"] == [2, 2]


@pytest.mark.parametrize("kernels", ["xla", "native", "native_bf16conv"])
def test_vmapped_replicas_equal_the_same_configs_trained_alone(kernels):
    hparams = [
        {"lr": 1e-2, "box_weight": 0.5},
        {"lr": 3e-3, "box_weight": 2.0},
        {"lr": 1e-3, "box_weight": 0.0},
    ]
    seeds = [0, 1, 2]
    batches = [ts.batch(i) for i in range(3)]
    model, optimizer, parallel, fn, loss = _setup(replicas=len(hparams), kernels=kernels)
    stacked_hp = {k: jnp.asarray([h[k] for h in hparams], jnp.float32) for k in hparams[0]}
    init_keys = jnp.stack([jax.random.key_data(jax.random.key(s)) for s in seeds])
    init_keys = jax.random.wrap_key_data(init_keys)
    together = jax.vmap(
        lambda k, hp: st.create_train_state(
            model, optimizer, k, (ts.SIZE, ts.SIZE, 3), loss, ema=False, hparams=hp
        )
    )(init_keys, stacked_hp)
    train_keys = jax.random.wrap_key_data(
        jnp.stack([jax.random.key_data(jax.random.key(100 + s)) for s in seeds])
    )
    together, _ = _train(fn, parallel, jax.device_get(together), batches, train_keys)

    _, _, parallel1, fn1, _ = _setup(kernels=kernels)
    for r, (h, s) in enumerate(zip(hparams, seeds, strict=True)):
        alone = st.create_train_state(
            model, optimizer, jax.random.key(s), (ts.SIZE, ts.SIZE, 3), loss, ema=False, hparams=h
        )
        alone, _ = _train(fn1, parallel1, jax.device_get(alone), batches, jax.random.key(100 + s))
        for a, b in zip(
            jax.tree.leaves(alone.params), jax.tree.leaves(together.params), strict=True
        ):
            np.testing.assert_allclose(b[r], a, rtol=1e-5, atol=1e-6)
        assert float(together.opt_state.hyperparams["learning_rate"][r]) == pytest.approx(h["lr"])
    # The replicas really differ (a broken vmap that trained one config three times would not).
    k0 = jax.tree.leaves(together.params)[0]
    assert np.max(np.abs(k0[0] - k0[1])) > 1e-4


@pytest.mark.parametrize("kernels", ["xla", "native", "native_bf16conv"])
@pytest.mark.parametrize("mode", ["pmap", "shard_map"])
def test_replica_batches_train_each_replica_on_its_own_data(mode, kernels):
    """``replica_batch``: batches ``[R, B, ...]``, replica r steps on its own slice, as if alone."""
    streams = [[ts.batch(i) for i in (0, 1)], [ts.batch(i) for i in (5, 6)]]
    stacked = [jax.tree.map(lambda *x: np.stack(x), a, b) for a, b in zip(*streams, strict=True)]
    model, optimizer, parallel, fn, loss = _setup(
        mode=mode, replicas=2, replica_batch=True, kernels=kernels
    )
    init = jax.device_get(
        st.create_train_state(
            model, optimizer, jax.random.key(0), (ts.SIZE, ts.SIZE, 3), loss, ema=False
        )
    )
    together = jax.tree.map(lambda x: np.stack([x, x]), init)  # same start: only the data differ
    keys = jax.random.wrap_key_data(jnp.stack([jax.random.key_data(jax.random.key(7))] * 2))
    together, _ = _train(fn, parallel, together, stacked, keys)
    _, _, parallel1, fn1, _ = _setup(mode=mode, kernels=kernels)
    for r, batches in enumerate(streams):
        alone, _ = _train(fn1, parallel1, init, batches, jax.random.key(7))
        pairs = zip(jax.tree.leaves(alone.params), jax.tree.leaves(together.params), strict=True)
        for a, b in pairs:
            np.testing.assert_allclose(b[r], a, rtol=1e-5, atol=1e-6)
    k0 = jax.tree.leaves(together.params)[0]
    assert np.max(np.abs(k0[0] - k0[1])) > 1e-4


def test_nan_stops_with_a_message_naming_the_step_and_the_term():
    model, optimizer, parallel, fn, loss = _setup()
    state = st.create_train_state(
        model, optimizer, jax.random.key(0), (ts.SIZE, ts.SIZE, 3), loss, ema=False
    )
    batches = [ts.batch(i) for i in range(5)]
    batches[3]["targets"]["box"][0, 0, 0] = np.nan  # only the box term sees it
    device_state = parallel.put_state(state)
    acc = None
    for step, b in enumerate(batches, start=1):
        device_state, m = fn(device_state, parallel.put_batch(b), jax.random.key(0))
        m = parallel.unreplicate(m)
        acc = sp.accumulate(acc or sp.init_accumulator(m), m, step)
    with pytest.raises(sp.NonFiniteLossError, match=r"'loss/box' is not finite at step 4"):
        sp.summarize(acc)


def test_accumulator_means_and_finite_windows():
    m = {"loss": jnp.float32(0.0), "loss/a": jnp.float32(0.0)}
    acc = sp.init_accumulator(m)
    for step, (x, y) in enumerate([(1.0, 2.0), (2.0, 4.0), (6.0, 0.0)], start=1):
        acc = sp.accumulate(acc, {"loss": jnp.float32(x), "loss/a": jnp.float32(y)}, step)
    out = sp.summarize(acc)
    assert float(out["loss"]) == pytest.approx(3.0)
    assert float(out["loss/a"]) == pytest.approx(2.0)


def test_warmup_then_cosine_lr_and_decay_only_on_kernels():
    optim = ts.optim_cfg(
        lr=0.1, warmup_steps=2, weight_decay=0.5, grad_clip_norm=0.0, end_lr_ratio=0.0
    )
    optimizer = st.make_optimizer(optim, total_steps=4)
    tree = {"kernel": jnp.ones((2, 2)), "bias": jnp.ones((2,))}
    layout = ParamLayout.from_tree(tree)
    params = layout.ravel(tree)
    opt_state = optimizer.init(params)
    zero = jax.tree.map(jnp.zeros_like, params)
    lrs = []
    for _ in range(4):
        flat_updates, opt_state = optimizer.update(zero, opt_state, params)
        updates = layout.unravel(flat_updates)
        # With zero gradients the only update is decoupled weight decay: -lr_t * wd * p.
        lrs.append(float(-updates["kernel"][0, 0] / 0.5))
        assert float(jnp.max(jnp.abs(updates["bias"]))) == 0.0
    # Linear warm-up 0 -> 0.1 over 2 steps, then cosine to 0 over the remaining 2.
    np.testing.assert_allclose(lrs, [0.0, 0.05, 0.1, 0.05], atol=1e-7)


def test_unknown_replica_hparam_is_a_clear_error():
    model, optimizer, _, _, loss = _setup()
    with pytest.raises(KeyError, match="not a per-replica hyper-parameter"):
        st.create_train_state(
            model,
            optimizer,
            jax.random.key(0),
            (ts.SIZE, ts.SIZE, 3),
            loss,
            ema=False,
            hparams={"focal_alpha": 0.3},
        )
