"""What this CPU is and which vector units it has (Linux ``/proc/cpuinfo``).

Printed next to every benchmark figure (:mod:`jgrasp.bench.results`) and read
by ``conv_impl="auto"``: a kernel that pays on one machine of a kind can lose
on the next.
"""

from __future__ import annotations

import functools
import os
import platform

# The flags that decide which kernels pay here: AVX2 / AVX-512 for float32,
# avx512_bf16 and AMX for bfloat16.
FLAGS = (
    "avx2",
    "fma",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "amx_tile",
    "amx_bf16",
    "amx_int8",
)


@functools.cache
def _cpuinfo() -> tuple[str, frozenset[str]]:
    model, flags = "", frozenset()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name") and not model:
                    model = line.split(":", 1)[1].strip()
                elif line.startswith("flags") and not flags:
                    flags = frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return model or platform.processor() or "unknown CPU", flags


def model_name() -> str:
    """The CPU model, e.g. ``"Intel(R) Xeon(R) Processor"``."""
    return _cpuinfo()[0]


def has(flag: str) -> bool:
    """Whether ``/proc/cpuinfo`` lists ``flag`` (False where it cannot be read)."""
    return flag in _cpuinfo()[1]


def describe() -> dict:
    """``{"model", "flags" (those of FLAGS present), "cores"}`` for benchmark records."""
    return {
        "model": model_name(),
        "flags": [f for f in FLAGS if has(f)],
        "cores": os.cpu_count(),
    }


def has_avx512() -> bool:
    return has("avx512f")


def native_kernels_pay() -> bool:
    """Whether the native kernels were measured faster than XLA's on this kind of CPU: AVX-512
    (Intel Xeon, with and without AMX) or AVX2 with FMA (AMD EPYC); README § Train step."""
    return has_avx512() or (has("avx2") and has("fma"))


def onednn_has_bfloat16() -> bool:
    """Whether oneDNN has bfloat16 convolutions here: AVX-512 (F, BW, VL; native or emulated
    bf16) or AVX-NE-CONVERT. On AVX2 alone (an AMD EPYC of this project's machines) it has
    none: creating the primitive fails."""
    return all(has(f) for f in ("avx512f", "avx512bw", "avx512vl")) or has("avx_ne_convert")


def has_bfloat16_units() -> bool:
    """Whether the CPU multiplies bfloat16 in hardware (AVX512-BF16 or AMX-BF16), where
    ``config.model.conv_precision="bfloat16"`` can pay; oneDNN emulates it on other AVX-512."""
    return has("avx512_bf16") or has("amx_bf16")
