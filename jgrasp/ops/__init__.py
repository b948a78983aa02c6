"""Array operations the model is built from, with a choice of kernels.

``kernels``: which kernels a model runs on (``config.model.conv_impl``,
``norm_impl``, and the "auto" rule); ``conv``: the one 2-D convolution entry
point (XLA's, or oneDNN's through XLA FFI); ``group_norm``: the one GroupNorm
(+ SiLU) entry point (XLA's passes, or the native fused kernel); ``local_attention``: Eq. 11's
window aggregation (XLA's ops, or the native fused kernel); ``pool``: max-pooling
whose gradient XLA:CPU runs without a scatter; ``cpu``: what
this CPU can do; ``native``: the native library, its build and its JAX ops.
"""
