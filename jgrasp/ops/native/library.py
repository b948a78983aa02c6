"""Where the native library (``conv.cc``, ``group_norm.cc``, ``local_attention.cc``) lives,
whether it loads, and its FFI registration."""

from __future__ import annotations

import ctypes
import functools
import pathlib
import sys

import jax

# Must equal kAbiVersion in conv.cc: a library built from older sources is refused.
ABI_VERSION = 5

TARGETS = {
    "fwd": ("jgrasp_onednn_conv_fwd", "JgraspOnednnConvFwd"),
    "bwd_data": ("jgrasp_onednn_conv_bwd_data", "JgraspOnednnConvBwdData"),
    "bwd_weights": ("jgrasp_onednn_conv_bwd_weights", "JgraspOnednnConvBwdWeights"),
    "group_norm_fwd": ("jgrasp_group_norm_fwd", "JgraspGroupNormFwd"),
    "group_norm_bwd": ("jgrasp_group_norm_bwd", "JgraspGroupNormBwd"),
    "local_attention_fwd": ("jgrasp_local_attention_fwd", "JgraspLocalAttentionFwd"),
    "local_attention_bwd": ("jgrasp_local_attention_bwd", "JgraspLocalAttentionBwd"),
}

SOURCES = tuple(
    pathlib.Path(__file__).with_name(n) for n in ("conv.cc", "group_norm.cc", "local_attention.cc")
)
# Included by the sources: a change to one makes the build stale too.
HEADERS = (pathlib.Path(__file__).with_name("vector_math.h"),)


def library_path() -> pathlib.Path:
    """``<environment>/lib/jgrasp/libjgrasp_native.so``: built per environment, as its jaxlib."""
    return pathlib.Path(sys.prefix) / "lib" / "jgrasp" / "libjgrasp_native.so"


class Unavailable(RuntimeError):
    """The native library is missing, stale or does not load; the message says which and why."""


@functools.cache
def _load() -> ctypes.CDLL | str:
    path = library_path()
    if not path.exists():
        return f"{path} is not built (run `make venv` or `python -m jgrasp.ops.native.build`)"
    try:
        lib = ctypes.CDLL(str(path))
    except OSError as e:
        return f"{path} does not load: {e}"
    lib.jgrasp_onednn_abi_version.restype = ctypes.c_int64
    version = lib.jgrasp_onednn_abi_version()
    if version != ABI_VERSION:
        return f"{path} has ABI {version}, this jgrasp needs {ABI_VERSION}: rebuild it (make venv)"
    for source in SOURCES + HEADERS:
        if source.exists() and path.stat().st_mtime < source.stat().st_mtime:
            return f"{path} is older than {source}: rebuild it (make venv)"
    return lib


def unavailable_reason() -> str | None:
    """``None`` when the library loads, else why not (one line)."""
    lib = _load()
    return lib if isinstance(lib, str) else None


@functools.cache
def registered() -> ctypes.CDLL:
    """Loads the library and registers its FFI targets with JAX (once per process).

    Raises:
      Unavailable: with the reason, when the library cannot be used.
    """
    lib = _load()
    if isinstance(lib, str):
        raise Unavailable(f"the native kernels (conv_impl='onednn', norm_impl='native'): {lib}")
    for name, symbol in TARGETS.values():
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return lib


def effective_isa() -> str:
    """The instruction set oneDNN dispatches to here, e.g. ``avx512_core_amx``."""
    lib = registered()
    lib.jgrasp_onednn_isa.restype = ctypes.c_int
    code = lib.jgrasp_onednn_isa()
    return _ISA_NAMES.get(code, f"isa {code:#x}")


# dnnl::cpu_isa values of oneDNN 3.x (dnnl_types.h: dnnl_cpu_isa_t).
_ISA_NAMES = {
    0x0: "default",
    0x1: "sse41",
    0x3: "avx",
    0x7: "avx2",
    0xF: "avx2_vnni",
    0x1F: "avx2_vnni_2",
    0x27: "avx512_core",
    0x67: "avx512_core_vnni",
    0xE7: "avx512_core_bf16",
    0xFEF: "avx512_core_amx",
    0x1FEF: "avx512_core_amx_fp16",
}
