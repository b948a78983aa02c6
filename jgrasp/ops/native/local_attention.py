"""Eq. 11's window aggregation on the native library's kernels: ``jit``, ``grad``, ``vmap``,
``pmap``, ``shard_map``.

:func:`local_softmax_aggregate` is differentiable through ``jax.custom_vjp``;
forward and backward are one FFI call each (``local_attention.cc``: one pass
over the map forward, two backward, no shifted copies of the map). Both ops
have a ``custom_vmap`` rule that folds the mapped axis into the batch, never a
loop: the per-sample temperature ``s [N]`` carries a vmapped sweep's
per-replica ``β``.

float32 only; the same function as
:func:`jgrasp.ops.local_attention.xla_local_softmax_aggregate` (logits
``s · <q(p), k(p + o)>``, softmax over the window's offsets inside the map).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jgrasp.ops.native import call

_F32 = jnp.float32


def _fold(a):
    return a.reshape(-1, *a.shape[2:])


def forward(q, k, v, s, window: int):
    """``q, k [N, H, W, D]``, ``v [N, H, W, C]``, ``s [N]`` -> ``out [N, H, W, C]`` and the
    softmax weights ``[N, H, W, window²]`` (0 where an offset leaves the map)."""

    @jax.custom_batching.custom_vmap
    def op(q, k, v, s):
        n, h, w, _ = q.shape
        results = [(v.shape, _F32), ((n, h, w, window * window), _F32)]
        attrs = dict(window=np.int64(window))
        return tuple(call.ffi_call("local_attention_fwd", results, q, k, v, s, **attrs))

    @op.def_vmap
    def rule(size, in_batched, *operands):
        q, k, v, s = (
            call.broadcast_unbatched(a, b, size) for a, b in zip(operands, in_batched, strict=True)
        )
        out, weights = forward(_fold(q), _fold(k), _fold(v), _fold(s), window)
        unfold = lambda a: a.reshape(size, -1, *a.shape[1:])  # noqa: E731
        return (unfold(out), unfold(weights)), (True, True)

    return op(q, k, v, s)


def backward(q, k, v, s, weights, g, window: int):
    """``dq, dk, dv, ds`` of :func:`forward`'s ``out`` from its output gradient ``g``."""

    @jax.custom_batching.custom_vmap
    def op(q, k, v, s, weights, g):
        results = [(q.shape, _F32), (k.shape, _F32), (v.shape, _F32), (s.shape, _F32)]
        attrs = dict(window=np.int64(window))
        operands = (q, k, v, s, weights, g)
        return tuple(call.ffi_call("local_attention_bwd", results, *operands, **attrs))

    @op.def_vmap
    def rule(size, in_batched, *operands):
        folded = [
            _fold(call.broadcast_unbatched(a, b, size))
            for a, b in zip(operands, in_batched, strict=True)
        ]
        grads = backward(*folded, window)
        unfold = lambda a: a.reshape(size, -1, *a.shape[1:])  # noqa: E731
        return tuple(unfold(a) for a in grads), (True,) * 4

    return op(q, k, v, s, weights, g)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def local_softmax_aggregate(q, k, v, s, window: int):
    """``out(p) = Σ_o softmax_o(s · <q(p), k(p + o)>) v(p + o)`` over the ``window x window``
    offsets inside the map; ``q, k [N, H, W, D]``, ``v [N, H, W, C]``, ``s [N]``, float32."""
    return forward(q, k, v, s, window)[0]


def _forward(q, k, v, s, window):
    out, weights = forward(q, k, v, s, window)
    return out, (q, k, v, s, weights)


def _backward(window, residuals, g):
    q, k, v, s, weights = residuals
    return backward(q, k, v, s, weights, g.astype(_F32), window)


local_softmax_aggregate.defvjp(_forward, _backward)
