"""Calling the native library's FFI handlers from JAX, inside ``shard_map`` too."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec

from jgrasp.ops.native import library


def same_varying(*arrays):
    """``arrays`` cast to the union of their ``shard_map`` varying axes (unchanged outside).

    An FFI result carries no such type of its own: :func:`ffi_call` gives it its
    operands', so they must agree. Done outside an op's ``custom_vjp``, JAX
    transposes the cast into the ``psum`` a replicated parameter's gradient needs.
    """
    union = frozenset().union(*(jax.typeof(a).manual_axis_type.varying for a in arrays))
    out = []
    for a in arrays:
        missing = union - jax.typeof(a).manual_axis_type.varying
        out.append(jax.lax.pcast(a, tuple(sorted(missing)), to="varying") if missing else a)
    return tuple(out)


def ffi_call(
    kind: str, results: Sequence[tuple[tuple[int, ...], jax.typing.DTypeLike]], *operands, **attrs
):
    """Runs the handler ``library.TARGETS[kind]`` on ``operands``; one array per ``results``
    entry ``(shape, dtype)``, varying over the ``shard_map`` axes its operands vary over.
    """
    library.registered()
    mat = jax.typeof(operands[0]).manual_axis_type
    if any(jax.typeof(a).manual_axis_type.varying != mat.varying for a in operands[1:]):
        raise ValueError(f"native {kind}: operands vary over different shard_map axes")
    if mat.empty:
        outs = [jax.ShapeDtypeStruct(shape, dtype) for shape, dtype in results]
    else:  # inside shard_map: the results vary as the operands do
        sharding = NamedSharding(jax.typeof(operands[0]).sharding.mesh, PartitionSpec())
        outs = [
            jax.ShapeDtypeStruct(shape, dtype, sharding=sharding, manual_axis_type=mat)
            for shape, dtype in results
        ]
    return jax.ffi.ffi_call(library.TARGETS[kind][0], outs)(*operands, **attrs)


def broadcast_unbatched(a, batched: bool, size: int):
    """A ``custom_vmap`` rule's operand with the mapped axis in front: ``a`` if it is batched,
    else ``a`` broadcast to ``(size, *a.shape)``."""
    return a if batched else jnp.broadcast_to(a, (size, *a.shape))
