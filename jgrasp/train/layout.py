"""How the trainer holds the parameters: two flat float32 vectors, not a tree of ~200 arrays.

Why: XLA:CPU emits (and LLVM-compiles) one kernel per fused elementwise op
*per leaf*. With the gradient clip, both AdamW moments, the decoupled weight
decay, the EMA and the logged gradient norm running leaf by leaf, the update
of the ``s`` model (221 leaves) is about a thousand kernels, a large share of
its train-step compile (README § Results). On two vectors the update is a
handful of kernels. The model still gets its tree: :meth:`ParamLayout.unravel`
slices it out at the start of the forward pass, and the gradient comes back
as one concatenation.

Groups: ``"decay"`` holds every leaf with ``ndim > 1`` (conv and dense
kernels, which get weight decay), ``"no_decay"`` the rest (biases, norm
scales), so AdamW's mask is one boolean per group. Checkpoints store the tree
(:meth:`ParamLayout.tree_state`), so a checkpoint reads as
``model.init(...)["params"]`` whatever this layout is.

Every method accepts leading (replica) axes: ``[R, N]`` vectors unravel to
``[R, *shape]`` leaves and back.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

DECAY, NO_DECAY = "decay", "no_decay"
GROUPS = (DECAY, NO_DECAY)

PyTree = Any


@dataclasses.dataclass(frozen=True)
class ParamLayout:
    """Where each parameter leaf lives in the flat parameter dict.

    The flat dict is ``{"decay": [..., N1], "no_decay": [..., N2]}``.

    Attributes:
      treedef: the parameter tree's structure.
      shapes: each leaf's shape, in ``treedef`` order.
      groups: each leaf's group, ``DECAY`` or ``NO_DECAY``.
      dtype: the one dtype of every leaf (float32 parameters).
    """

    treedef: Any
    shapes: tuple[tuple[int, ...], ...]
    groups: tuple[str, ...]
    dtype: Any

    @classmethod
    def from_tree(cls, params: PyTree) -> ParamLayout:
        """The layout of a parameter tree (arrays or ``jax.ShapeDtypeStruct``; values unread)."""
        leaves, treedef = jax.tree.flatten(params)
        dtypes = {np.dtype(leaf.dtype) for leaf in leaves}
        if len(dtypes) > 1:
            raise ValueError(
                "parameters must share one dtype to be laid out flat, "
                f"got {sorted(map(str, dtypes))}"
            )
        shapes = tuple(tuple(leaf.shape) for leaf in leaves)
        groups = tuple(DECAY if len(s) > 1 else NO_DECAY for s in shapes)
        return cls(treedef, shapes, groups, dtypes.pop() if dtypes else np.dtype(np.float32))

    @classmethod
    def of_model(cls, model, image_shape: tuple[int, int, int]) -> ParamLayout:
        """The layout of ``model.init(key, [1, *image_shape])["params"]``.

        Abstract: from shapes only, nothing is initialised.
        """
        params = jax.eval_shape(
            lambda: model.init(jax.random.key(0), jnp.zeros((1, *image_shape), jnp.float32))
        )
        return cls.from_tree(params["params"])

    @property
    def sizes(self) -> dict[str, int]:
        """Length of each group's vector."""
        return {
            g: sum(math.prod(s) for s, gg in zip(self.shapes, self.groups, strict=True) if gg == g)
            for g in GROUPS
        }

    def ravel(self, params: PyTree) -> dict[str, Any]:
        """Parameter tree (leaves ``[*lead, *shape]``) -> ``{group: [*lead, N_group]}``.

        numpy in, numpy out (host side); anything else goes through ``jnp``.
        """
        leaves = self.treedef.flatten_up_to(params)
        xp = np if all(isinstance(x, np.ndarray) for x in leaves) else jnp
        lead = _lead(leaves[0], self.shapes[0]) if leaves else ()
        out = {}
        for g in GROUPS:
            parts = [
                xp.reshape(x, (*_lead(x, s), math.prod(s)))
                for x, s, gg in zip(leaves, self.shapes, self.groups, strict=True)
                if gg == g
            ]
            out[g] = xp.concatenate(parts, axis=-1) if parts else xp.zeros((*lead, 0), self.dtype)
        return out

    def unravel(self, flat: dict[str, Any]) -> PyTree:
        """``{group: [*lead, N_group]}`` -> the parameter tree (leaves ``[*lead, *shape]``)."""
        pieces = {}
        for g in GROUPS:
            vector = flat[g]
            xp = np if isinstance(vector, np.ndarray) else jnp
            sizes = [
                math.prod(s) for s, gg in zip(self.shapes, self.groups, strict=True) if gg == g
            ]
            # One split, not a slice per leaf: its transpose is one concatenation, where
            # per-leaf slices would transpose to one full-length zero pad per leaf.
            pieces[g] = iter(xp.split(vector, np.cumsum(sizes)[:-1], axis=-1) if sizes else [])
        leaves = []
        for shape, g in zip(self.shapes, self.groups, strict=True):
            piece = next(pieces[g])
            leaves.append(piece.reshape((*piece.shape[:-1], *shape)))
        return self.treedef.unflatten(leaves)

    def tree_state(self, state):
        """A flat :class:`~jgrasp.train.state.TrainState` -> the same with parameter *trees*.

        The tree form is what checkpoints hold.
        """
        ema = None if state.ema_params is None else self.unravel(state.ema_params)
        return state.replace(params=self.unravel(state.params), ema_params=ema)

    def flat_state(self, state):
        """Inverse of :meth:`tree_state`."""
        ema = None if state.ema_params is None else self.ravel(state.ema_params)
        return state.replace(params=self.ravel(state.params), ema_params=ema)


def _lead(x, shape: tuple[int, ...]) -> tuple[int, ...]:
    """The leading (replica) axes of leaf ``x`` whose own shape is ``shape``."""
    n = np.ndim(x) - len(shape)
    if n < 0 or tuple(np.shape(x)[n:]) != tuple(shape):
        raise ValueError(f"parameter of shape {np.shape(x)} does not end in the layout's {shape}")
    return tuple(np.shape(x)[:n])
