"""Array operations the model is built from, with a choice of kernels.

``conv``: the one 2-D convolution entry point (XLA's, or oneDNN's through XLA
FFI, ``config.model.conv_impl``); ``cpu``: what this CPU can do; ``onednn``:
the native library, its build and its JAX ops.
"""
