"""``config.train.fast_compile``: XLA options reach the train and eval steps, pmap included."""

from __future__ import annotations

import jax
import ml_collections
import numpy as np
import pytest

from data_pipeline import pipeline
from data_pipeline.synth.rectangles import synthetic_samples
from jgrasp.train import compiler_options as co
from jgrasp.train import state as st
from jgrasp.train import step as sp
from jgrasp.train.layout import ParamLayout
from tests.helpers import train_standin as ts

BOGUS = {"xla_jgrasp_no_such_option": True}  # XLA refuses unknown options: proof that they reach it


def _step(mode="pmap", options=None):
    model = ts.TinyDetector()
    optimizer = st.make_optimizer(ts.optim_cfg(), 10)
    forward = sp.make_loss_fn(
        model, ts.tiny_loss, ts.loss_cfg(), ParamLayout.of_model(model, (ts.SIZE, ts.SIZE, 3))
    )
    parallel = sp.Parallel(mode, tuple(jax.local_devices()[:1]), compiler_options=options)
    fn = parallel.wrap(
        sp.make_train_step(
            forward, optimizer, ema_decay=None, lr_shape=lambda c: 1.0, reduce=parallel.reduce
        )
    )
    state = st.create_train_state(
        model, optimizer, jax.random.key(0), (ts.SIZE, ts.SIZE, 3), ts.loss_cfg(), ema=False
    )
    return parallel, fn, jax.device_get(state)


def _train(parallel, fn, state, batches):
    state = parallel.put_state(state)
    losses = []
    for b in batches:
        state, m = fn(state, parallel.put_batch(b), jax.random.key(1))
        losses.append(float(jax.device_get(parallel.unreplicate(m))["loss"]))
    return parallel.get_state(state), losses


def test_fast_compile_is_opt_in():
    train = ml_collections.ConfigDict({"fast_compile": False})
    assert co.of_config(train) is None
    train.fast_compile = True
    assert co.of_config(train) == co.FAST_COMPILE  # the tests run on CPU


@pytest.mark.parametrize("mode", ["pmap", "shard_map"])
def test_compiler_options_reach_xla(mode):
    parallel, fn, state = _step(mode, BOGUS)
    with pytest.raises(Exception, match="xla_jgrasp_no_such_option"):
        fn(parallel.put_state(state), parallel.put_batch(ts.batch(0)), jax.random.key(1))


def test_pmap_step_with_options_trains_like_the_plain_step_and_compiles_once_per_shape():
    batches = [ts.batch(i) for i in range(3)]
    parallel, plain, state = _step("pmap")
    expected, expected_losses = _train(parallel, plain, state, batches)
    parallel, fast, state = _step("pmap", co.FAST_COMPILE)
    assert isinstance(fast, co.CompiledPerSignature)
    got, losses = _train(parallel, fast, state, batches)
    assert fast.num_executables == 1
    np.testing.assert_allclose(losses, expected_losses, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(got.params), jax.tree.leaves(expected.params), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    # a second batch shape (a crop phase ending) compiles a second executable, then reuses it
    device_state = parallel.put_state(got)
    for _ in range(2):
        device_state, _ = fast(
            device_state, parallel.put_batch(ts.batch(5, b=2)), jax.random.key(1)
        )
    assert fast.num_executables == 2


def test_setup_passes_fast_compile_to_the_train_and_eval_steps(monkeypatch):
    from experiments import tiny
    from jgrasp.train.loop import TrainProgram

    monkeypatch.setattr(co, "FAST_COMPILE", BOGUS)
    config = tiny.get_config()
    config.train.fast_compile = True
    program = TrainProgram.create(config)
    assert program.parallel.compiler_options == BOGUS
    state = program.init_state(
        program.keys(config.seed)[0], None
    )  # init keeps XLA's defaults: no error here
    batch = jax.tree.map(lambda x: x[:1], {k: _tiny_batch(config)[k] for k in sp.TRAIN_KEYS})
    with pytest.raises(Exception, match="xla_jgrasp_no_such_option"):
        program.eval_step()(state.params, state.loss_weights, batch)
    config.train.fast_compile = False
    assert TrainProgram.create(config).parallel.compiler_options is None


def _tiny_batch(config):
    """A real-pipeline train batch at ``config``'s shapes, from painted rectangles in memory."""
    source = synthetic_samples(int(config.data.batch_size), 48, 64)
    return next(pipeline.make_iterator(config, "train", train=True, source=source))
