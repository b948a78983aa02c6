"""Eq. 11's operator, the softmax-weighted aggregation over a local window, on XLA's ops or
the native kernel.

:func:`local_softmax_aggregate` is ``H(p) = Σ_{q ∈ R(p)} softmax_q(β κ_pq) v(q)`` with
``κ_pq = <query(p), key(q)> / sqrt(d)`` and ``R(p)`` the ``k x k`` window centred on ``p``
(clipped at the map's border: outside positions get no weight), with ``impl`` the model's
``norm_impl`` after :func:`jgrasp.ops.kernels.resolve` (jgrasp's own fused kernels go
together):

- ``"xla"`` (:func:`xla_local_softmax_aggregate`, every backend and what ONNX
  export traces): ``k²`` shifted views of the zero-padded key and value maps, the
  logits stacked, softmax, a weighted sum; XLA:CPU runs each view as passes over
  the map, forward and backward.
- ``"native"`` (:mod:`jgrasp.ops.native.local_attention`): one fused pass
  forward, two backward, float32 (other dtypes are converted).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jgrasp.ops.native import call
from jgrasp.ops.native import local_attention as native_local_attention


def _check_window(window: int) -> None:
    if window % 2 != 1:
        raise ValueError(f"context window must be odd, got {window}")


def local_softmax_aggregate(query, key, value, window: int, beta, impl: str = "xla"):
    """The Eq. 11 operator.

    Args:
      query, key: ``[B, H, W, d]``; ``κ_pq = <query_p, key_q> / sqrt(d)``.
      value: ``[B, H, W, C]`` (the features ``E`` being aggregated).
      window: odd ``k``.
      beta: scalar temperature.
      impl: ``"xla"`` or ``"native"``.

    Returns ``[B, H, W, C]`` in ``value``'s dtype; logits and softmax in float32.
    """
    if impl == "xla":
        return xla_local_softmax_aggregate(query, key, value, window, beta)
    if impl != "native":
        raise ValueError(f"impl must be 'xla' or 'native' (resolve 'auto' first), got {impl!r}")
    _check_window(window)
    f32 = jnp.float32
    # The temperature per sample: the kernel's s [B], which a vmapped sweep's per-replica β
    # joins when its replicas are folded into the batch.
    scale = np.float32(1.0 / np.sqrt(query.shape[-1]))
    s = jnp.broadcast_to(jnp.asarray(beta, f32) * scale, value.shape[:1])
    # Inside shard_map the replicated β is cast to the maps' varying axes out here, so that its
    # gradient is psum'd (see jgrasp.ops.native.call.same_varying).
    q, k, v, s = call.same_varying(query.astype(f32), key.astype(f32), value.astype(f32), s)
    return native_local_attention.local_softmax_aggregate(q, k, v, s, window).astype(value.dtype)


def _window_offsets(window: int) -> list[tuple[int, int]]:
    r = window // 2
    return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)]


def _shifted_views(x, offsets, r: int):
    """``x [B, H, W, C]`` zero-padded once by ``r`` and read at ``(y + dy, x + dx)`` per offset.

    Static slices of one padded array: cheaper to compile and run than one pad per shift.
    """
    h, w = x.shape[1], x.shape[2]
    padded = jnp.pad(x, ((0, 0), (r, r), (r, r), (0, 0)))
    return [padded[:, r + dy : r + dy + h, r + dx : r + dx + w] for dy, dx in offsets]


def _window_validity(h: int, w: int, offsets) -> np.ndarray:
    """``[H, W, k²]`` bool: whether ``(y + dy, x + dx)`` lies inside the image (static)."""
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return np.stack(
        [(yy + dy >= 0) & (yy + dy < h) & (xx + dx >= 0) & (xx + dx < w) for dy, dx in offsets],
        axis=-1,
    )


def xla_local_softmax_aggregate(query, key, value, window: int, beta):
    """The pure Eq. 11 operator on XLA's ops (every backend, and what ONNX export traces).

    Args:
      query, key: ``[B, H, W, d]``; ``κ_pq = <query_p, key_q> / sqrt(d)``.
      value: ``[B, H, W, C]`` (the features ``E`` being aggregated).
      window: odd ``k``.
      beta: scalar temperature.

    Returns ``[B, H, W, C]`` in ``value``'s dtype; logits and softmax in float32.
    """
    _check_window(window)
    r = window // 2
    h, w = value.shape[1], value.shape[2]
    offsets = _window_offsets(window)
    scale = 1.0 / np.sqrt(query.shape[-1])
    q = query.astype(jnp.float32)
    logits = jnp.stack(
        [jnp.sum(q * k.astype(jnp.float32), axis=-1) for k in _shifted_views(key, offsets, r)],
        axis=-1,
    )  # [B, H, W, k²]
    logits = jnp.where(_window_validity(h, w, offsets), logits * (scale * beta), -jnp.inf)
    weights = jax.nn.softmax(logits, axis=-1).astype(value.dtype)
    out = jnp.zeros_like(value)
    for i, v in enumerate(_shifted_views(value, offsets, r)):
        out = out + weights[..., i : i + 1] * v
    return out
