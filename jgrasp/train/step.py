"""The train step: one per-shard pure function, run under ``jax.pmap`` or ``jax.shard_map``.

``make_train_step`` returns ``train_step(state, batch, key) -> (state, metrics)``
for ONE shard of the batch; :class:`Parallel` wraps it (optionally vmapped over
a leading replica axis first) for the devices and puts state and batches where
it expects them.

Gradient averaging, the one place the two wrappers differ:

* under ``pmap`` every device holds its own copy of the parameters, the
  gradient is local and is averaged with ``lax.pmean(grads, "data")``;
* under ``shard_map`` the parameters are *replicated* (unvarying over "data"):
  JAX transposes their implicit broadcast into a ``psum``, so their gradient
  comes out already summed over devices. So the *loss* is averaged
  (``lax.pmean(loss)``) before differentiation, which makes that sum the mean
  gradient; ``pmean``-ing the gradient instead would leave it D times too large.

Both give the same update (``tests/test_train_step.py`` checks it).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from jgrasp.core.errors import UserError
from jgrasp.train import compiler_options
from jgrasp.train.layout import ParamLayout
from jgrasp.train.state import TrainState

AXIS = "data"
TRAIN_KEYS = ("image", "targets")  # the parts of a batch the step reads


def _loss_cfg_with(loss_cfg, weights: dict[str, jax.Array]):
    """``loss_cfg`` with its float fields replaced by (possibly traced) arrays."""
    d = loss_cfg.to_dict()
    d.update(weights)
    return ml_collections.ConfigDict(d)


def make_loss_fn(model, loss_fn: Callable, loss_cfg, layout: ParamLayout):
    """``forward(params, loss_weights, batch, key) -> (loss, terms)`` for one shard.

    ``params`` is the flat dict of :class:`~jgrasp.train.state.TrainState`;
    ``layout`` (``ParamLayout.of_model``) turns it into the model's tree.

    Mixed precision is the model's (``config.model.compute_dtype``: bf16
    compute, float32 parameters); the head output and aux maps are cast back
    to float32 here so the loss is always computed in float32.
    """

    def forward(params, loss_weights, batch, key):
        raw, aux = model.apply(
            {"params": layout.unravel(params)}, batch["image"], rngs={"dropout": key}
        )
        raw = raw.astype(jnp.float32)
        aux = jax.tree.map(lambda a: a.astype(jnp.float32), aux)
        return loss_fn(raw, aux, batch["targets"], _loss_cfg_with(loss_cfg, loss_weights))

    return forward


def make_train_step(
    forward: Callable,
    optimizer: optax.GradientTransformation,
    *,
    ema_decay: float | None,
    lr_shape: Callable,
    reduce: str,
):
    """The per-shard step.

    Args:
      forward: from :func:`make_loss_fn`.
      optimizer: from :func:`jgrasp.train.state.make_optimizer`.
      ema_decay: EMA decay or ``None``; the effective decay is
        ``min(ema_decay, (1 + step) / (10 + step))`` so the average is not
        dominated by the random init early on.
      lr_shape: ``count -> multiplier`` of the peak lr (for the logged lr).
      reduce: ``"grads"`` (pmap: average gradients) or ``"loss"`` (shard_map:
        average the loss, gradients of replicated parameters come out summed).

    Returns ``train_step(state, batch, key) -> (state, metrics)``; ``key`` is
    the run's train key, the same on every device and step: the step folds in
    the step number and the device index, so a resumed run draws the same keys.
    ``metrics`` are device-averaged scalars: ``loss``, ``loss/<term>``,
    ``grad_norm``, ``lr``.
    """
    if reduce not in ("grads", "loss"):
        raise ValueError(f"reduce must be 'grads' or 'loss', got {reduce!r}")

    def train_step(state: TrainState, batch, key):
        key = jax.random.fold_in(jax.random.fold_in(key, state.step), jax.lax.axis_index(AXIS))

        def objective(params):
            loss, terms = forward(params, state.loss_weights, batch, key)
            target = jax.lax.pmean(loss, AXIS) if reduce == "loss" else loss
            return target, (loss, terms)

        grads, (loss, terms) = jax.grad(objective, has_aux=True)(state.params)
        if reduce == "grads":
            grads = jax.lax.pmean(grads, AXIS)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema_params = state.ema_params
        if ema_decay is not None:
            decay = jnp.minimum(ema_decay, (1.0 + state.step) / (10.0 + state.step))
            ema_params = jax.tree.map(
                lambda e, p: decay * e + (1.0 - decay) * p, ema_params, params
            )
        metrics = {"loss": loss, **{f"loss/{k}": v for k, v in terms.items() if k != "loss"}}
        metrics = jax.lax.pmean(metrics, AXIS)
        metrics["grad_norm"] = optax.tree.norm(grads)
        metrics["lr"] = state.opt_state.hyperparams["learning_rate"] * lr_shape(state.step)
        new_state = state.replace(
            step=state.step + 1, params=params, opt_state=opt_state, ema_params=ema_params
        )
        return new_state, metrics

    return train_step


def make_eval_step(forward: Callable):
    """``eval_step(params, loss_weights, batch) -> {"loss", "loss/<term>"}`` (one device, jit)."""

    def eval_step(params, loss_weights, batch):
        loss, terms = forward(params, loss_weights, batch, jax.random.key(0))
        return {"loss": loss, **{f"loss/{k}": v for k, v in terms.items() if k != "loss"}}

    return eval_step


# --------------------------------------------------------------------------------------------
# Devices


@dataclasses.dataclass(frozen=True)
class Parallel:
    """Runs a per-shard step over devices (``"pmap"`` or ``"shard_map"``), optionally vmapped.

    ``replicas > 1`` vmaps the step over a leading axis of state and key. The batch
    is shared (one pass over the data feeds all replicas) or, with ``replica_batch``,
    has its own leading replica axis too (each replica its own data stream:
    ``data_pipeline.pipeline.make_dataset(replica_seeds=...)``).
    ``compiler_options`` (XLA debug options, :mod:`jgrasp.train.compiler_options`)
    are applied to the step's compile; ``None`` keeps XLA's defaults.

    Layouts:
      pmap: state leaves ``[D, (R,) ...]``, batch ``[D, (R,) B/D, ...]``.
      shard_map: state leaves ``[(R,) ...]`` replicated, batch ``[(R,) B, ...]`` split on B.
    (``(R,)``: with replicas; on the batch only with ``replica_batch``.)
    """

    mode: str
    devices: tuple
    replicas: int = 1
    compiler_options: dict | None = None
    replica_batch: bool = False

    def __post_init__(self):
        if self.mode not in ("pmap", "shard_map"):
            raise ValueError(
                f"config.train.devices must be 'pmap' or 'shard_map', got {self.mode!r}"
            )

    @property
    def num_devices(self) -> int:
        return len(self.devices)

    @property
    def mesh(self) -> Mesh:
        return Mesh(np.asarray(self.devices), (AXIS,))

    @property
    def reduce(self) -> str:
        return "grads" if self.mode == "pmap" else "loss"

    def wrap(self, train_step: Callable) -> Callable:
        """The compiled ``(state, batch, key) -> (state, metrics)``; the state is donated."""
        fn = train_step
        if self.replicas > 1:
            fn = jax.vmap(fn, in_axes=(0, 0 if self.replica_batch else None, 0))
        if self.mode == "pmap":
            # devices=None (all) where possible: a multi-host pmap must span every host's devices.
            devices = None if len(self.devices) == jax.local_device_count() else self.devices
            pmapped = jax.pmap(
                fn, axis_name=AXIS, in_axes=(0, 0, None), devices=devices, donate_argnums=(0,)
            )
            if not self.compiler_options:
                return pmapped
            if jax.process_count() > 1:
                # A multi-host pmap's executable takes global shapes; only pmap's own call
                # turns this host's arrays into them, and it takes no compiler options.
                logging.warning(
                    "compiler options %s are not applied to a multi-host pmap step; "
                    "config.train.devices='shard_map' applies them",
                    self.compiler_options,
                )
                return pmapped
            return compiler_options.CompiledPerSignature(pmapped, self.compiler_options)
        sharded = jax.shard_map(
            fn, mesh=self.mesh, in_specs=(P(), self._batch_spec, P()), out_specs=(P(), P())
        )
        return jax.jit(sharded, donate_argnums=(0,), compiler_options=self.compiler_options)

    def put_state(self, state):
        """Host (or single-device) state -> the layout :meth:`wrap` expects.

        Always a copy (``may_alias=False``): the state is donated to the step, and a
        device buffer that aliased numpy memory would let XLA write into, or read
        after Python frees, an array it does not own.
        """
        if self.mode == "pmap":
            sharding = NamedSharding(self.mesh, P(AXIS))
            d = self.num_devices
            return jax.tree.map(
                lambda x: jax.device_put(
                    np.broadcast_to(np.asarray(x), (d, *np.shape(x))), sharding, may_alias=False
                ),
                state,
            )
        return jax.device_put(state, NamedSharding(self.mesh, P()), may_alias=False)

    def get_state(self, state):
        """Device state -> host numpy (one copy, numpy-owned: never a view of a device buffer)."""
        if self.mode == "pmap":
            return jax.tree.map(
                lambda x: np.array(np.asarray(x.addressable_shards[0].data)[0], copy=True), state
            )
        return jax.tree.map(lambda x: np.array(x, copy=True), state)

    @property
    def _batch_spec(self) -> P:
        """The batch's split over "data": its B axis, after the replica axis if it has one."""
        return P(None, AXIS) if self.replica_batch else P(AXIS)

    def put_batch(self, batch: dict[str, Any]):
        """Host batch (leading dims ``[(R,) B]``, numpy) -> device batch, only the keys the step
        reads."""
        batch = {k: batch[k] for k in TRAIN_KEYS}
        d = self.num_devices
        b_axis = 1 if self.replica_batch else 0
        if self.mode == "pmap":

            def split(x):
                b = x.shape[b_axis]
                if b % d:
                    raise ValueError(f"batch size {b} is not divisible by {d} devices")
                x = x.reshape(*x.shape[:b_axis], d, b // d, *x.shape[b_axis + 1 :])
                return np.moveaxis(x, b_axis, 0)  # [D, (R,) B/D, ...]

            batch = jax.tree.map(split, batch)
        sharding = NamedSharding(self.mesh, P(AXIS) if self.mode == "pmap" else self._batch_spec)
        if self.mode == "pmap" or jax.process_count() == 1:
            # pmap's mesh is this host's devices; copied so no device buffer aliases loader memory.
            return jax.device_put(batch, sharding, may_alias=False)
        return jax.tree.map(
            lambda x: jax.make_array_from_process_local_data(sharding, np.array(x, copy=True)),
            batch,
        )

    def unreplicate(self, metrics):
        """Step metrics -> one copy: they are ``pmean``-ed, so every device holds the same values;
        ``pmap`` returns them stacked on a leading device axis (this takes device 0's),
        ``shard_map`` already returns one replicated value (returned as is).
        """
        if self.mode == "pmap":
            return jax.tree.map(lambda x: x[0], metrics)
        return metrics


# --------------------------------------------------------------------------------------------
# Metrics: (sum, count) kept on device, copied to the host only when logging.


def init_accumulator(metrics) -> dict:
    """Zeros shaped like one step's metrics; ``first_bad``: first step with a non-finite value."""
    return {
        "sum": jax.tree.map(jnp.zeros_like, metrics),
        "count": jnp.zeros((), jnp.int32),
        "first_bad": jax.tree.map(lambda m: jnp.full(jnp.shape(m), -1, jnp.int32), metrics),
    }


@jax.jit
def accumulate(acc: dict, metrics, step) -> dict:
    """Adds one step's metrics (``step``: the step that produced them)."""

    def bad(first, m):
        return jnp.where((first < 0) & ~jnp.isfinite(m), step, first)

    return {
        "sum": jax.tree.map(jnp.add, acc["sum"], metrics),
        "count": acc["count"] + 1,
        "first_bad": jax.tree.map(bad, acc["first_bad"], metrics),
    }


class NonFiniteLossError(UserError, FloatingPointError):
    """Training produced a NaN or inf; the message names the step and the loss term."""


def summarize(acc: dict) -> dict[str, np.ndarray]:
    """Copies an accumulator to the host: ``{name: mean}`` (per replica if vmapped).

    Raises NonFiniteLossError naming the first step and term that went non-finite.
    """
    host = jax.device_get(acc)
    bad = {k: np.asarray(v) for k, v in host["first_bad"].items() if np.any(np.asarray(v) >= 0)}
    if bad:
        # The earliest offender first; at the same step a loss term (loss/obj, …) before the
        # total it feeds, and both before derived metrics (grad_norm, lr).
        def when(item):
            name, v = item
            rank = 0 if name.startswith("loss/") else 1 if name == "loss" else 2
            return (int(v[v >= 0].min()), rank, name)

        name, first = min(bad.items(), key=when)
        step = int(first[first >= 0].min())
        where = ""
        if first.ndim:
            where = f" (replica {', '.join(map(str, np.flatnonzero(first >= 0)))})"
        raise NonFiniteLossError(
            f"training stopped: '{name}' is not finite at step {step}{where}. "
            f"Other terms not finite in this window: {sorted(set(bad) - {name}) or 'none'}. "
            "Try a lower config.optim.lr, a tighter config.optim.grad_clip_norm "
            "or check the data of that step."
        )
    count = max(int(host["count"]), 1)
    return {k: np.asarray(v) / count for k, v in host["sum"].items()}
