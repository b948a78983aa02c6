"""Which kernels the model runs on (jgrasp.ops.kernels) and the native library's build."""

from __future__ import annotations

import logging
import platform
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jgrasp.ops import cpu, kernels
from jgrasp.ops.native import build, library

needs_native = pytest.mark.skipif(
    not (sys.platform == "linux" and platform.machine() == "x86_64"),
    reason=f"the native kernels are built for x86-64 Linux only, not {sys.platform}/"
    f"{platform.machine()}",
)


@needs_native
def test_the_library_is_built_and_auto_picks_it_where_it_pays():
    assert library.unavailable_reason() is None, library.unavailable_reason()
    assert kernels.resolve("onednn", "native") == kernels.Kernels("onednn", "native")
    assert kernels.resolve("xla", "xla") == kernels.Kernels()
    assert kernels.resolve("onednn", "xla") == kernels.Kernels("onednn", "xla")
    want = kernels.Kernels("onednn", "native") if cpu.native_kernels_pay() else kernels.Kernels()
    assert kernels.resolve("auto", "auto") == want


@needs_native
@pytest.mark.parametrize(
    "flags, native",
    [
        ({"avx2", "fma", "avx512f"}, True),
        ({"avx2", "fma"}, True),
        ({"avx2"}, False),
        (set(), False),
    ],
    ids=["avx512", "avx2-fma", "avx2-no-fma", "baseline"],
)
def test_auto_takes_the_native_kernels_on_the_cpus_they_were_measured_on(
    monkeypatch, caplog, flags, native
):
    """AVX-512 (Intel Xeon) and AVX2 + FMA (AMD EPYC): measured faster than XLA; else XLA, and
    the logged line names the CPU."""
    monkeypatch.setattr(cpu, "_cpuinfo", lambda: ("Some CPU", frozenset(flags)))
    kernels._log_fallback.cache_clear()
    try:
        with caplog.at_level(logging.WARNING, logger="jgrasp.ops.kernels"):
            got = kernels.resolve("auto", "auto")
        if native:
            assert got == kernels.Kernels("onednn", "native") and not caplog.records
        else:
            assert got == kernels.Kernels()
            assert all(
                "Some CPU has neither AVX-512 nor AVX2" in r.getMessage() for r in caplog.records
            )
            assert len(caplog.records) == 2
    finally:
        kernels._log_fallback.cache_clear()


_AVX512 = {"avx2", "fma", "avx512f", "avx512bw", "avx512vl"}


@needs_native
@pytest.mark.parametrize(
    "flags, conv_impl, want",
    [
        (_AVX512 | {"avx512_bf16"}, "onednn", "bfloat16"),  # the AVX512-BF16 AMD EPYC
        (_AVX512 | {"amx_tile", "amx_bf16"}, "auto", "bfloat16"),  # the Intel Xeon with AMX
        (_AVX512, "onednn", "float32"),  # AVX-512 without bfloat16 multipliers: emulated
        ({"avx2", "fma"}, "onednn", "float32"),  # oneDNN has no bfloat16 convolution
        (_AVX512 | {"avx512_bf16"}, "xla", "float32"),  # XLA's emulated rounding only adds passes
    ],
    ids=["avx512-bf16", "amx", "avx512", "avx2", "xla-convs"],
)
def test_auto_conv_precision_rounds_only_where_bfloat16_multiplies_in_onednn(
    monkeypatch, flags, conv_impl, want
):
    monkeypatch.setattr(cpu, "_cpuinfo", lambda: ("Some CPU", frozenset(flags)))
    got = kernels.resolve(conv_impl, "xla", "auto")
    assert got.conv_precision == want
    assert got.conv == ("xla" if conv_impl == "xla" else "onednn")
    # Named settings are kept whatever the CPU.
    assert kernels.resolve(conv_impl, "xla", "float32").conv_precision == "float32"
    assert kernels.resolve(conv_impl, "xla", "bfloat16").conv_precision == "bfloat16"


def test_kernels_give_the_model_its_convolution():
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 9, 9, 3)), jnp.float32)
    w = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3, 3, 4)), jnp.float32)
    args = ((1, 1), ((1, 1), (1, 1)))
    nums = dict(dimension_numbers=("NHWC", "HWIO", "NHWC"))
    assert kernels.Kernels().conv_general_dilated() is lax.conv_general_dilated
    rounded = kernels.Kernels(conv_precision="bfloat16").conv_general_dilated()(x, w, *args, **nums)
    want = lax.conv_general_dilated(
        x.astype(jnp.bfloat16).astype(jnp.float32),
        w.astype(jnp.bfloat16).astype(jnp.float32),
        *args,
        **nums,
    )
    assert rounded.dtype == jnp.float32
    np.testing.assert_allclose(rounded, want, rtol=1e-5, atol=1e-5)
    exact = lax.conv_general_dilated(x, w, *args, **nums)
    assert np.abs(np.asarray(rounded) - np.asarray(exact)).max() > 1e-3  # the rounding ran


def test_unknown_or_unresolved_settings_are_named():
    with pytest.raises(ValueError, match="model.conv_impl"):
        kernels.resolve("mkl", "xla")
    with pytest.raises(ValueError, match="model.norm_impl"):
        kernels.resolve("xla", "onednn")
    with pytest.raises(ValueError, match="resolve 'auto' first"):
        kernels.Kernels("auto", "xla")
    with pytest.raises(ValueError, match="model.conv_precision"):
        kernels.resolve("xla", "xla", "float16")
    with pytest.raises(ValueError, match="model.conv_precision"):
        kernels.Kernels(conv_precision="auto")  # resolved by kernels.resolve, not here
    got = kernels.resolve("xla", "xla", "bfloat16")
    assert got == kernels.Kernels(conv_precision="bfloat16") != kernels.Kernels()


@needs_native
def test_missing_library_auto_falls_back_with_one_line_and_native_refuses(
    monkeypatch, tmp_path, caplog
):
    missing = tmp_path / "libjgrasp_native.so"
    monkeypatch.setattr(library, "library_path", lambda: missing)
    monkeypatch.setattr(cpu, "has_avx512", lambda: True)
    library._load.cache_clear()
    library.registered.cache_clear()
    kernels._log_fallback.cache_clear()
    try:
        with caplog.at_level(logging.WARNING, logger="jgrasp.ops.kernels"):
            assert kernels.resolve("auto", "xla") == kernels.Kernels()
            assert kernels.resolve("auto", "xla") == kernels.Kernels()
            assert kernels.resolve("xla", "auto") == kernels.Kernels()
        lines = [r.getMessage() for r in caplog.records]
        assert len(lines) == 2, lines  # one per setting, not per call
        assert "model.conv_impl" in lines[0] and "model.norm_impl" in lines[1]
        assert all(str(missing) in line and "XLA" in line for line in lines)
        with pytest.raises(library.Unavailable, match="is not built"):
            kernels.resolve("onednn", "xla")
        with pytest.raises(library.Unavailable, match="is not built"):
            kernels.resolve("xla", "native")
    finally:
        library._load.cache_clear()
        library.registered.cache_clear()
        kernels._log_fallback.cache_clear()


@needs_native
def test_build_without_onednn_headers_names_what_is_missing(monkeypatch, tmp_path):
    monkeypatch.setenv("DNNL_ROOT", str(tmp_path))
    with pytest.raises(RuntimeError, match="oneDNN headers not found at .*dnnl.hpp"):
        build.build(tmp_path / "lib.so")
    assert build.main(["--output", str(tmp_path / "lib.so")]) == 1
