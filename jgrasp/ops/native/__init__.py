"""jgrasp's native CPU kernels for XLA:CPU, called through XLA FFI.

``conv.cc`` (oneDNN convolutions), ``group_norm.cc`` (a fused GroupNorm + SiLU)
and ``local_attention.cc`` (Eq. 11's window aggregation) are compiled by
``python -m jgrasp.ops.native.build`` (run by the Makefile's set-up) into one
library in the environment; ``library`` finds and registers it; ``call`` invokes
a handler; ``conv``, ``group_norm`` and ``local_attention`` wrap the handlers as
differentiable, batchable JAX functions.
"""
