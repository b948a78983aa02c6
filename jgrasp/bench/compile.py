"""Where the train step's compile time goes: ``python -m jgrasp.bench.compile``.

Times ``jax.jit(f).lower(...)`` (trace + lower) and ``.compile()`` (XLA) separately, for

* ``fwd+bwd``: ``jax.grad`` of the total loss of the model, for the full model,
  each paper module switched off in turn, and all of them off;
* ``optimizer``: clip + AdamW update + EMA on the flat parameters (:mod:`jgrasp.train.layout`);
* ``step``: the trainer's whole step (``TrainProgram.train_step``), as configured, without
  EMA, and with plain SGD instead of AdamW;
* ``init``: ``model.init`` under ``jit``.

Parameters and inputs are abstract (``jax.ShapeDtypeStruct``), so nothing is
initialised or run. The configs are :func:`jgrasp.bench.train.bench_config`'s.
Compile times on a shared CPU are noisy: report the load.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from data_pipeline import config as data_config
from jgrasp.bench import results as bench_results
from jgrasp.bench.train import bench_config, synthetic_batch
from jgrasp.model import config as model_config
from jgrasp.model import detector
from jgrasp.train import losses
from jgrasp.train import state as state_lib
from jgrasp.train.layout import ParamLayout
from jgrasp.train.loop import TrainProgram
from jgrasp.train.step import make_loss_fn


def _config(variant: str, size: int, batch: int):
    return bench_config(variant, size, batch, steps=1000)


def _timed(fn, *args) -> dict[str, float]:
    t0 = time.perf_counter()
    lowered = jax.jit(fn).lower(*args)
    t1 = time.perf_counter()
    lowered.compile()
    t2 = time.perf_counter()
    return {"lower_s": t1 - t0, "compile_s": t2 - t1}


def _abstract_batch(config):
    batch = synthetic_batch(config, np.random.default_rng(0))
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), batch)


def _abstract_flat(layout) -> dict[str, jax.ShapeDtypeStruct]:
    return {g: jax.ShapeDtypeStruct((n,), layout.dtype) for g, n in layout.sizes.items()}


def fwd_bwd_time(config) -> dict[str, float]:
    """Trace/lower and compile seconds of ``grad`` of the loss of ``config``'s model.

    Taken with respect to the flat parameters, as the trainer does.
    """
    model = detector.build_model(config.model, config.data.num_classes)
    batch = _abstract_batch(config)
    layout = ParamLayout.of_model(model, data_config.image_shape(config.data))
    params = _abstract_flat(layout)
    weights = {k: jnp.float32(v) for k, v in state_lib.loss_weight_fields(config.loss).items()}
    forward = make_loss_fn(model, losses.total_loss, config.loss, layout)

    def grad(p, b):
        return jax.grad(lambda q: forward(q, weights, b, jax.random.key(0))[0])(p)

    return _timed(grad, params, batch)


def optimizer_time(config) -> dict[str, float]:
    """Trace/lower and compile seconds of the optimiser update + EMA on the flat parameters."""
    model = detector.build_model(config.model, config.data.num_classes)
    params = _abstract_flat(ParamLayout.of_model(model, data_config.image_shape(config.data)))
    optimizer = state_lib.make_optimizer(config.optim, 1000)
    opt_state = jax.eval_shape(optimizer.init, params)

    def update(p, o, e, g, step):
        updates, o = optimizer.update(g, o, p)
        p = optax.apply_updates(p, updates)
        decay = jnp.minimum(0.999, (1.0 + step) / (10.0 + step))
        e = jax.tree.map(lambda a, b: decay * a + (1.0 - decay) * b, e, p)
        return p, o, e

    return _timed(update, params, opt_state, params, params, jax.ShapeDtypeStruct((), jnp.int32))


def train_step_time(config, optimizer=None) -> dict[str, float]:
    """Trace/lower and compile seconds of the trainer's step (``TrainProgram.train_step``),
    on abstract state.

    ``optimizer`` replaces the configured one (e.g. plain SGD, to see what AdamW costs).
    """
    program = TrainProgram.create(config)
    if optimizer is not None:
        program = dataclasses.replace(program, optimizer=optimizer)
    ema = config.optim.ema_decay is not None
    state = jax.eval_shape(
        lambda k: state_lib.create_train_state(
            program.model,
            program.optimizer,
            k,
            data_config.image_shape(config.data),
            config.loss,
            ema=ema,
        ),
        jax.random.key(0),
    )
    batch = _abstract_batch(config)
    if program.parallel.mode == "pmap":  # leading device axis (one device)

        def lead(x):
            return jax.ShapeDtypeStruct((1, *x.shape), x.dtype)

        state, batch = jax.tree.map(lead, state), jax.tree.map(lead, batch)
    step = program.train_step()
    t0 = time.perf_counter()
    lowered = step.lower(state, batch, jax.random.key(1))
    t1 = time.perf_counter()
    lowered.compile()
    return {"lower_s": t1 - t0, "compile_s": time.perf_counter() - t1}


def init_time(config, impl: str = "threefry2x32") -> dict[str, float]:
    """Trace/lower and compile seconds of ``model.init`` (one image) under ``jit``."""
    model = detector.build_model(config.model, config.data.num_classes)
    key = jax.random.key(0, impl=impl)
    return _timed(
        lambda k: model.init(k, jnp.zeros((1, *data_config.image_shape(config.data)), jnp.float32)),
        key,
    )


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--variant", default="s")
    parser.add_argument("--size", type=int, default=320)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument(
        "--only",
        choices=("full", "ablate", "all_off", "optimizer", "step", "init"),
        action="append",
    )
    parser.add_argument("--out", default="runs/bench/compile.json")
    args = parser.parse_args(argv)
    only = set(args.only or ("full", "ablate", "all_off", "optimizer", "step", "init"))
    results = bench_results.start()

    def report(name, r):
        results[name] = r
        print(
            f"{name:32s} lower {r['lower_s']:6.1f} s  compile {r['compile_s']:6.1f} s", flush=True
        )

    base = _config(args.variant, args.size, args.batch)
    if "full" in only:
        report("fwd+bwd full", fwd_bwd_time(base))
    if "ablate" in only:
        for m in model_config.PAPER_MODULES:
            c = _config(args.variant, args.size, args.batch)
            setattr(c.model, m, False)
            report(f"fwd+bwd -{m}", fwd_bwd_time(c))
    if "all_off" in only:
        c = _config(args.variant, args.size, args.batch)
        for m in model_config.PAPER_MODULES:
            setattr(c.model, m, False)
        report("fwd+bwd all off", fwd_bwd_time(c))
    if "optimizer" in only:
        report("optimizer+EMA", optimizer_time(base))
    if "step" in only:
        report("train step (AdamW + EMA)", train_step_time(base))
        c = _config(args.variant, args.size, args.batch)
        c.optim.ema_decay = None
        report("train step, no EMA", train_step_time(c))
        sgd = optax.inject_hyperparams(optax.sgd)(learning_rate=1e-3)
        report("train step, SGD, no EMA", train_step_time(c, sgd))
    if "init" in only:
        report("init threefry", init_time(base))
        report("init rbg", init_time(base, "rbg"))
    return bench_results.finish(results, args.out)


if __name__ == "__main__":
    main()
