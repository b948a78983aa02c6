"""jgrasp's native CPU kernels for XLA:CPU, called through XLA FFI.

``conv.cc`` (oneDNN convolutions) and ``group_norm.cc`` (a fused GroupNorm + SiLU)
are compiled by ``python -m jgrasp.ops.native.build`` (run by the Makefile's
set-up) into one library in the environment; ``library`` finds and registers it;
``call`` invokes a handler; ``conv`` and ``group_norm`` wrap the handlers as
differentiable, batchable JAX functions.
"""
