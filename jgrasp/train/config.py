"""Defaults of the ``optim`` and ``train`` config sections (read by :mod:`jgrasp.train`).

Every experiment starts from these (via ``experiments.base.base_config``) and
overrides what it needs; any field can also be set on the command line, e.g.
``make train EXP=paper ARGS="--config.optim.lr=3e-4 --config.train.steps=2000"``.
"""

from __future__ import annotations

import ml_collections
from ml_collections import config_dict

from jgrasp.runtime import compile_cache


def optim_default() -> ml_collections.ConfigDict:
    """AdamW with linear warm-up then cosine decay, global-norm clipping, optional EMA.

    Fields:
      lr: peak learning rate, reached at the end of warm-up (the paper's initial lr, 1e-3).
      end_lr_ratio: final lr as a fraction of ``lr`` at the end of the cosine.
      weight_decay: AdamW decoupled decay; applied to kernels only (rank ≥ 2),
        never to biases or normalisation scales.
      b1, b2, eps: Adam moments.
      warmup_steps: linear warm-up from 0 to ``lr``.
      grad_clip_norm: ``optax.clip_by_global_norm`` threshold; 0 disables it.
      ema_decay: decay of an exponential moving average of the parameters kept
        next to them (evaluation and export then use it); ``None`` keeps none.
    """
    c = ml_collections.ConfigDict()
    c.lr = 1e-3
    c.end_lr_ratio = 0.01
    c.weight_decay = 5e-4
    c.b1 = 0.9
    c.b2 = 0.999
    c.eps = 1e-8
    c.warmup_steps = 100
    c.grad_clip_norm = 10.0
    c.ema_decay = config_dict.placeholder(float)
    return c


def train_default() -> ml_collections.ConfigDict:
    """The training loop.

    Fields:
      steps: optimiser steps; if 0, ``epochs`` × steps-per-epoch of the train split.
      epochs: used only when ``steps`` is 0.
      log_every: steps between host copies of the metrics (tqdm, jsonl, TensorBoard)
        and the NaN/inf check; metrics are accumulated on device in between.
      eval_every: steps between validation passes (val loss); 0 = only at the end.
      val_batches: at most this many validation batches per pass (0 = the whole split).
      val_num_workers: grain worker processes of a validation pass (the batches are the same
        for any number). 0 (default): in the training process, which on a small split is
        cheaper than starting a worker for every pass (README § Train step).
      checkpoint_every: steps between orbax checkpoints (the last step is always saved).
      keep_last: how many of the latest checkpoints to keep.
      best_metric: validation metric whose best checkpoint is kept as well
        ("val/loss" is always available).
      best_mode: "min" or "max" for ``best_metric``.
      devices: "pmap" (``jax.pmap`` over the local devices) or "shard_map"
        (``jax.shard_map`` over a 1-D "data" mesh of all devices); same step function.
      num_devices: how many local devices to use (0 = all).
      replicas: number of replicas trained together by a vmapped step (set by sweeps;
        a plain run has 1).
      replica_data: the data of vmapped replicas (:func:`jgrasp.train.loop.replica_data_seeds`):
        "per_replica" (each replica the shuffle order and augmentation of its own seed),
        "shared" (all on ``seed``'s stream: less input work, but seed replicas then differ
        only in initialisation and in-step randomness), "auto" (per_replica when the
        replicas' seeds differ, else shared).
      (Mixed precision is ``config.model.compute_dtype``: bfloat16 compute, float32
      parameters and optimiser state.)
      progress_bar: show a tqdm bar (off in tests and sweeps' inner runs).
      evaluate_at_end: run ``jgrasp.eval`` on the test split after training (if present).
      compilation_cache_dir: JAX's persistent compilation cache
        (:mod:`jgrasp.runtime.compile_cache`): repeated runs of the same program skip XLA
        compilation; "" turns it off.
      fast_compile: compile the train and eval steps with XLA:CPU's legacy loop emitters
        (:mod:`jgrasp.train.compiler_options`): faster compiles, slower steps. For short
        runs (tests, smoke runs); ignored off CPU.
    """
    c = ml_collections.ConfigDict()
    c.steps = 1000
    c.epochs = 0
    c.log_every = 50
    c.eval_every = 500
    c.val_batches = 0
    c.val_num_workers = 0
    c.checkpoint_every = 500
    c.keep_last = 3
    c.best_metric = "val/loss"
    c.best_mode = "min"
    c.devices = "pmap"
    c.num_devices = 0
    c.replicas = 1
    c.replica_data = "auto"
    c.progress_bar = True
    c.evaluate_at_end = True
    c.compilation_cache_dir = compile_cache.default_dir()
    c.fast_compile = False
    return c
