"""Train state and optimiser.

The state is a plain pytree (no BatchNorm statistics: parameters are the only
model state), so it can be replicated over devices, stacked over sweep
replicas with ``jax.vmap`` and saved by orbax. Parameters are held flat
(:mod:`jgrasp.train.layout`: two vectors, not ~200 leaves) because XLA:CPU's
compile time grows with the number of leaves the optimiser touches.
"""

from __future__ import annotations

from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax

from jgrasp.train.layout import DECAY, ParamLayout

PyTree = Any


@flax.struct.dataclass
class TrainState:
    """Everything a step reads and writes.

    Attributes:
      step: int32 scalar, optimiser steps taken so far.
      params: the model parameters, flat: ``{"decay": [N1], "no_decay": [N2]}``
        float32 (:class:`~jgrasp.train.layout.ParamLayout`; ``layout.unravel``
        gives the tree ``model.apply`` takes).
      opt_state: optax state over that flat dict; ``opt_state.hyperparams["learning_rate"]``
        is the peak lr (``optax.inject_hyperparams``) so replicas can differ in it.
      ema_params: exponential moving average of ``params`` (same layout) or ``None``.
      loss_weights: ``{field: float32 scalar}``, the ``*_weight`` fields of ``config.loss``
        as arrays, handed to the loss in place of the config's values (so a
        vmapped sweep can give each replica its own weights).
    """

    step: jax.Array
    params: PyTree
    opt_state: optax.OptState
    ema_params: PyTree | None
    loss_weights: dict[str, jax.Array]


def loss_weight_fields(loss_cfg) -> dict[str, float]:
    """The ``*_weight`` fields of ``config.loss`` (λ, η of Eq. 9/13): plain multipliers,
    so they can be traced arrays and differ between the replicas of a vmapped sweep.
    Other float fields (focal α, …) steer Python control flow in the loss and stay static."""
    return {
        k: float(v)
        for k, v in loss_cfg.items()
        if k.endswith("_weight") and isinstance(v, (int, float)) and not isinstance(v, bool)
    }


def _decay_mask(params: dict[str, jax.Array]) -> dict[str, bool]:
    """Weight decay on kernels only (the ``"decay"`` group), not on biases or norm scales."""
    return {group: group == DECAY for group in params}


def lr_shape(optim_cfg, total_steps: int):
    """The unit-peak learning-rate schedule ``step -> factor``: linear warm-up over
    ``optim.warmup_steps`` from 0 to 1, then cosine decay to ``optim.end_lr_ratio`` at
    ``total_steps``; the lr of a step is the (per-replica) peak lr times this factor."""
    warmup = int(optim_cfg.warmup_steps)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=1.0,
        warmup_steps=warmup,
        decay_steps=max(int(total_steps), warmup + 1),
        end_value=float(optim_cfg.end_lr_ratio),
    )


def make_optimizer(optim_cfg, total_steps: int) -> optax.GradientTransformation:
    """Clip by global norm, then AdamW with linear warm-up and cosine decay.

    It updates the flat parameter dict of :class:`TrainState` (weight decay on
    the ``"decay"`` group only).

    ``learning_rate`` (the peak) and ``weight_decay`` are injected hyper-parameters:
    they live in the optimiser state as arrays, so a vmapped sweep gives each
    replica its own. The schedule is the peak lr times a unit-peak
    warm-up/cosine shape (``optax.warmup_cosine_decay_schedule(0, 1, ...)``),
    because optax's schedule branches in Python on its peak value and so
    cannot take a traced one.
    """
    shape = lr_shape(optim_cfg, total_steps)

    def make(learning_rate, weight_decay):
        adamw = optax.adamw(
            learning_rate=lambda count: learning_rate * shape(count),
            b1=optim_cfg.b1,
            b2=optim_cfg.b2,
            eps=optim_cfg.eps,
            weight_decay=weight_decay,
            mask=_decay_mask,
        )
        if optim_cfg.grad_clip_norm:
            return optax.chain(optax.clip_by_global_norm(optim_cfg.grad_clip_norm), adamw)
        return adamw

    return optax.inject_hyperparams(make)(
        learning_rate=float(optim_cfg.lr), weight_decay=float(optim_cfg.weight_decay)
    )


def create_train_state(
    model,
    optimizer,
    key: jax.Array,
    image_shape: tuple[int, int, int],
    loss_cfg,
    ema: bool,
    hparams: dict[str, Any] | None = None,
) -> TrainState:
    """Initialises parameters (flat, :class:`~jgrasp.train.layout.ParamLayout`) and optimiser state.

    Pure, so it can be vmapped over replicas.

    Args:
      model: the flax module from ``jgrasp.model.detector.build_model``.
      optimizer: from :func:`make_optimizer`.
      key: init key.
      image_shape: ``(S, S, C)`` of one input image.
      loss_cfg: ``config.loss``; its ``*_weight`` fields seed ``loss_weights``.
      ema: keep an EMA copy of the parameters.
      hparams: per-replica overrides, keys ``"lr"``, ``"weight_decay"`` or a
        ``*_weight`` field of ``config.loss``; values may be traced scalars.
    """
    hparams = dict(hparams or {})
    tree = model.init(key, jnp.zeros((1, *image_shape), jnp.float32))["params"]
    params = ParamLayout.from_tree(tree).ravel(tree)
    opt_state = optimizer.init(params)
    injected = dict(opt_state.hyperparams)
    if "lr" in hparams:
        injected["learning_rate"] = jnp.asarray(hparams.pop("lr"), jnp.float32)
    if "weight_decay" in hparams:
        injected["weight_decay"] = jnp.asarray(hparams.pop("weight_decay"), jnp.float32)
    opt_state = opt_state._replace(hyperparams=injected)
    loss_weights = {k: jnp.asarray(v, jnp.float32) for k, v in loss_weight_fields(loss_cfg).items()}
    for name, value in hparams.items():
        if name not in loss_weights:
            raise KeyError(
                f"{name!r} is not a per-replica hyper-parameter: use lr, weight_decay "
                f"or a *_weight field of config.loss ({sorted(loss_weights)})"
            )
        loss_weights[name] = jnp.asarray(value, jnp.float32)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        opt_state=opt_state,
        ema_params=jax.tree.map(jnp.copy, params) if ema else None,
        loss_weights=loss_weights,
    )
