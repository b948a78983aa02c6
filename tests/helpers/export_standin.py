"""A trained-looking run for the export and predict tests, without training.

A ``tiny`` config over :mod:`tests.helpers.train_data`'s dataset and random parameters
(so the head gives varied detections above the score threshold) saved through the
trainer's own ``checkpoint.save``, with the run files (config, grasp prior) the
trainer writes.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

from data_pipeline import config as data_config
from experiments import tiny
from jgrasp.model import config as model_config
from jgrasp.model import detector
from jgrasp.runtime import checkpoint
from jgrasp.train import state as state_lib
from jgrasp.train.layout import ParamLayout


def tiny_config(data_root: str, workdir: str, *, modules: bool = True):
    """``experiments/tiny.py`` on ``data_root``; ``modules=False`` switches every paper module off
    (a smaller graph: quicker to export, for tests about the predictor rather than the ops)."""
    c = tiny.get_config()
    c.data.root = data_root
    c.workdir = workdir
    if not modules:
        for name in model_config.PAPER_MODULES:
            c.model[name] = False
        c.loss.attention_loss = False
    return c


def random_params(model, shape, seed: int = 0):
    """Parameters of ``model`` for ``[1, *shape]`` inputs, drawn in numpy (no init compile, which
    costs minutes on a loaded CPU): kernels LeCun-normal (flax's default), GroupNorm scales
    1 + N(0, 0.05²), the rest N(0, 0.05²)."""
    abstract = jax.eval_shape(
        lambda: model.init(jax.random.key(0), jnp.zeros((1, *shape), jnp.float32))
    )["params"]
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name = str(path[-1].key)
        if name == "kernel":
            fan_in = int(np.prod(leaf.shape[:-1]))
            return (rng.normal(0.0, np.sqrt(1.0 / fan_in), leaf.shape)).astype(np.float32)
        base = 1.0 if name == "scale" else 0.0
        return (base + rng.normal(0.0, 0.05, leaf.shape)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(draw, abstract)


def write_checkpoint(config, step: int = 2, seed: int = 0) -> str:
    """Saves :func:`random_params` of ``config``'s model as checkpoint ``step`` (with the run files
    the trainer writes: config, grasp prior); returns the step folder."""
    model = detector.build_model(config.model, int(config.data.num_classes))
    shape = data_config.image_shape(config.data)
    layout = ParamLayout.of_model(model, shape)
    params = layout.ravel(random_params(model, shape, seed))
    optimizer = state_lib.make_optimizer(config.optim, int(config.train.steps))
    state = state_lib.TrainState(
        step=np.int32(step),
        params=params,
        opt_state=optimizer.init(params),
        ema_params=None,
        loss_weights={
            k: np.float32(v) for k, v in state_lib.loss_weight_fields(config.loss).items()
        },
    )
    state = jax.device_get(state)
    checkpoint.write_run_files(config.workdir, config)
    with checkpoint.make_manager(config.workdir, config.train) as manager:
        checkpoint.save(manager, step, state, layout, None, {"val/loss": 1.0})
    return os.path.join(config.workdir, checkpoint.CKPT_DIR, str(step))
