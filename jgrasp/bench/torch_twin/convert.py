"""Our flax parameter tree -> the twin's ``state_dict`` (and any tree shaped like it: gradients).

The twin keeps flax's module names, so a path maps to a key by joining with
``.`` and renaming the leaf; layouts change for kernels only:

==================================  =========================  =========================
flax leaf                           torch key                  layout
==================================  =========================  =========================
``.../kernel`` 4-D (conv, Eq. 12)   ``.../weight``             HWIO -> OIHW
``.../kernel`` 2-D (Dense)          ``.../weight``             [in, out] -> [out, in]
``.../scale`` (GroupNorm)           ``.../weight``             as is
anything else (bias, α, γ, β, ω)    same name                  as is
==================================  =========================  =========================
"""

from __future__ import annotations

import numpy as np
import torch
from flax import traverse_util


def _leaf(name: str, value: np.ndarray) -> tuple[str, np.ndarray]:
    if name == "kernel" and value.ndim == 4:
        return "weight", value.transpose(3, 2, 0, 1)
    if name == "kernel" and value.ndim == 2:
        return "weight", value.T
    if name == "kernel":
        raise ValueError(f"no torch layout for a {value.ndim}-D kernel of shape {value.shape}")
    if name == "scale":
        return "weight", value
    return name, value


def to_state_dict(params) -> dict[str, torch.Tensor]:
    """``{"backbone": {"stem_conv": {"kernel": [6, 6, Cin, C]}}, ...}`` -> ``{"backbone.stem_conv
    .weight": [C, Cin, 6, 6], ...}``, float32 copies (numpy or jax leaves)."""
    out = {}
    for path, value in traverse_util.flatten_dict(params).items():
        name, array = _leaf(path[-1], np.asarray(value, np.float32))
        out[".".join((*path[:-1], name))] = torch.from_numpy(
            np.array(array, order="C")
        )  # 0-d stays 0-d
    return out


def load_params(twin: torch.nn.Module, params) -> None:
    """Copies our parameter tree into ``twin``; raises ``ValueError`` naming any key or shape that
    does not match (a twin out of step with :mod:`jgrasp.model`)."""
    state = to_state_dict(params)
    want = {k: tuple(v.shape) for k, v in twin.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state.items()}
    problems = []
    if missing := sorted(set(want) - set(got)):
        problems.append(f"twin parameters without a flax leaf: {missing[:5]}")
    if unexpected := sorted(set(got) - set(want)):
        problems.append(f"flax leaves without a twin parameter: {unexpected[:5]}")
    if reshaped := [
        f"{k} {got[k]} vs twin {want[k]}" for k in sorted(set(want) & set(got)) if want[k] != got[k]
    ]:
        problems.append(f"other shapes: {reshaped[:5]}")
    if problems:
        raise ValueError(
            "jgrasp/bench/torch_twin: our parameters do not fit the twin ("
            + "; ".join(problems)
            + "): the twin is out of step with jgrasp.model"
        )
    twin.load_state_dict(state, strict=True)
