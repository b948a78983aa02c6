"""oneDNN convolutions for XLA:CPU through XLA FFI.

``conv.cc`` (the handlers) is compiled by ``python -m jgrasp.ops.onednn.build``
(run by the Makefile's set-up) into the environment; ``library`` finds and
registers it; ``ops`` wraps it as differentiable, batchable JAX functions.
"""
