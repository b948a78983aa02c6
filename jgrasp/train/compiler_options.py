"""XLA compiler options of the train and eval steps (``config.train.fast_compile``).

On XLA:CPU most of a train step's compile time is LLVM code generation for its
~1,200 loop fusions (GroupNorm statistics, activations and their gradients);
the convolutions themselves go to YNNPACK. XLA's MLIR "fusion emitters" make
those loops faster to run but slower to compile than the legacy elemental
emitters. With ``xla_cpu_use_fusion_emitters=False`` a step compiles faster
and runs somewhat slower (``python -m jgrasp.bench.train``; figures in README
§ Results). So it pays for short runs (tests, smoke runs, sweeps of many short
shape-changing runs), not for long ones: the default stays off.

``model.init`` is not affected: its threefry loops compile much slower without
the fusion emitters, so it always uses XLA's defaults.
On other backends ``fast_compile`` changes nothing (the option is XLA:CPU's).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax

FAST_COMPILE: dict[str, Any] = {"xla_cpu_use_fusion_emitters": False}


def of_config(train_cfg) -> dict[str, Any] | None:
    """The XLA options for ``config.train``'s steps (``None``: XLA's defaults)."""
    if not train_cfg.get("fast_compile", False):
        return None
    if jax.default_backend() != "cpu":
        return None
    return dict(FAST_COMPILE)


class CompiledPerSignature:
    """``fn`` (``jax.pmap`` or ``jax.jit``) compiled ahead of time with ``compiler_options``.

    ``jax.pmap`` takes no ``compiler_options``, its ``lower(...).compile`` does.
    One executable per argument signature (tree structure, shapes, dtypes and
    shardings), so a run that switches from crops to whole frames compiles
    twice, as the plain ``pmap`` does. ``lower(*args).compile()`` applies the
    options too, so benchmarks time what training runs.
    """

    def __init__(self, fn: Callable, compiler_options: dict[str, Any]):
        self._fn = fn
        self._options = dict(compiler_options)
        self._executables: dict = {}

    @property
    def num_executables(self) -> int:
        return len(self._executables)

    def lower(self, *args) -> _LoweredWithOptions:
        return _LoweredWithOptions(self._fn.lower(*args), self._options)

    def __call__(self, *args):
        leaves, treedef = jax.tree.flatten(args)
        signature = (treedef, tuple((x.shape, x.dtype, x.sharding) for x in leaves))
        executable = self._executables.get(signature)
        if executable is None:
            executable = self._executables[signature] = self.lower(*args).compile()
        return executable(*args)


class _LoweredWithOptions:
    """A ``jax.stages.Lowered`` whose ``compile()`` passes the options."""

    def __init__(self, lowered, options: dict[str, Any]):
        self._lowered = lowered
        self._options = options

    def compile(self):
        return self._lowered.compile(compiler_options=self._options)
