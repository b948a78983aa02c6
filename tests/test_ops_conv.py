"""The convolution entry point and its oneDNN kernels against ``lax.conv_general_dilated``.

Tolerances: float32 results and gradients agree with XLA's ``precision="highest"``
convolution to a relative L2 error of 1e-5 (both accumulate in float32; measured
~2e-7, so 1e-5 still fails on any wrong tap, stride, pad or layout); bfloat16 to
2e-2 (8-bit mantissa inputs, about 4e-3 per rounding).

The oneDNN library is built by the Makefile's set-up: on x86-64 Linux these
tests fail, not skip, when it is missing, so a broken build cannot pass CI.
"""

from __future__ import annotations

import functools
import platform
import sys
import zlib

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgrasp.ops import conv, cpu
from jgrasp.ops.native import conv as ops

SUPPORTED = sys.platform == "linux" and platform.machine() == "x86_64"
if not SUPPORTED:
    pytest.skip(
        f"oneDNN convolutions are built for x86-64 Linux only, not {sys.platform}/"
        f"{platform.machine()}",
        allow_module_level=True,
    )


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def reference(x, w, geo: ops.Geometry):
    return jax.lax.conv_general_dilated(
        x,
        w,
        geo.strides,
        geo.padding,
        rhs_dilation=geo.dilation,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=geo.groups,
        precision="highest",
    )


# (batch, size, Cin, Cout, kernel, Geometry): the shapes the model uses (stem 6x6/2 pad 2, 3x3/2
# downsampling, 1x1, the 7x7 spatial-attention conv of 2 channels), plus groups, dilation and
# asymmetric padding the entry point also accepts.
CASES = {
    "stem-6x6-s2": (2, 16, 6, 8, 6, ops.Geometry((2, 2), ((2, 2), (2, 2)))),
    "3x3-s2": (2, 17, 6, 16, 3, ops.Geometry((2, 2), ((1, 1), (1, 1)))),
    "3x3-s1": (2, 12, 8, 8, 3, ops.Geometry((1, 1), ((1, 1), (1, 1)))),
    "1x1": (3, 8, 16, 24, 1, ops.Geometry()),
    "7x7-2ch": (2, 16, 2, 1, 7, ops.Geometry((1, 1), ((3, 3), (3, 3)))),
    "grouped-asym": (2, 15, 16, 16, 3, ops.Geometry((2, 1), ((0, 1), (1, 0)), groups=4)),
    "dilated": (1, 12, 4, 8, 3, ops.Geometry((1, 1), ((2, 2), (2, 2)), (2, 2))),
}


def _operands(case, dtype=jnp.float32, replicas: int | None = None):
    n, h, c, o, k, geo = CASES[case]
    lead = () if replicas is None else (replicas,)
    kx, kw = jax.random.split(jax.random.key(zlib.crc32(case.encode())))
    x = jax.random.normal(kx, (*lead, n, h, h, c), dtype)
    w = (jax.random.normal(kw, (*lead, k, k, c // geo.groups, o)) / np.sqrt(k * k * c)).astype(
        dtype
    )
    return x, w, geo


def _loss(fn, geo):
    def loss(x, w):
        y = fn(x, w, geo).astype(jnp.float32)
        return jnp.sum(y * jnp.sin(y))  # a cotangent that differs per element

    return loss


@pytest.mark.parametrize("case", sorted(CASES))
def test_values_and_gradients_match_xla_in_float32(case):
    x, w, geo = _operands(case)
    y = jax.jit(ops.conv, static_argnums=2)(x, w, geo)
    assert y.shape == reference(x, w, geo).shape
    assert rel(y, reference(x, w, geo)) < 1e-5
    got = jax.jit(jax.grad(_loss(ops.conv, geo), (0, 1)))(x, w)
    want = jax.jit(jax.grad(_loss(reference, geo), (0, 1)))(x, w)
    assert rel(got[0], want[0]) < 1e-5, "input gradient (backward-data)"
    assert rel(got[1], want[1]) < 1e-5, "kernel gradient (backward-weights)"


@pytest.mark.parametrize("case", ["3x3-s2", "1x1"])
def test_bfloat16_in_bfloat16_out_close_to_the_float32_result(case):
    x, w, geo = _operands(case)
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    y = jax.jit(ops.conv, static_argnums=2)(xb, wb, geo)
    assert y.dtype == jnp.bfloat16
    assert rel(y, reference(x, w, geo)) < 2e-2
    got = jax.jit(jax.grad(_loss(ops.conv, geo), (0, 1)))(xb, wb)
    want = jax.jit(jax.grad(_loss(reference, geo), (0, 1)))(x, w)
    assert got[1].dtype == jnp.bfloat16
    assert rel(got[0], want[0]) < 2e-2 and rel(got[1], want[1]) < 2e-2


def test_bfloat16_where_onednn_has_none_is_convolved_in_float32(monkeypatch):
    """AVX2 alone (an AMD EPYC): oneDNN cannot create a bfloat16 convolution, so the operands go
    up to float32 and the result comes back as bfloat16, bitwise the float32 convolution of the
    rounded operands, gradients included."""
    monkeypatch.setattr(cpu, "onednn_has_bfloat16", lambda: False)
    x, w, geo = _operands("3x3-s2")
    xb, wb = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    # fresh functions: a trace cached by another test under the machine's own answer must not
    # be reused
    fn = jax.jit(lambda a, b: ops.conv(a, b, geo))
    calls = [ln for ln in fn.lower(xb, wb).as_text().splitlines() if "@jgrasp_onednn_conv" in ln]
    assert calls and not any("bf16" in ln for ln in calls), calls
    y = fn(xb, wb)
    assert y.dtype == jnp.bfloat16
    up = (xb.astype(jnp.float32), wb.astype(jnp.float32))
    np.testing.assert_array_equal(
        np.asarray(y, np.float32),
        np.asarray(jax.jit(lambda a, b: ops.conv(a, b, geo))(*up).astype(jnp.bfloat16), np.float32),
    )
    got = jax.jit(jax.grad(_loss(lambda a, b, g: ops.conv(a, b, g), geo), (0, 1)))(xb, wb)
    want = jax.jit(jax.grad(_loss(reference, geo), (0, 1)))(x, w)
    assert got[0].dtype == got[1].dtype == jnp.bfloat16
    assert rel(got[0], want[0]) < 2e-2 and rel(got[1], want[1]) < 2e-2


@pytest.mark.parametrize(
    "in_axes", [(0, 0), (0, None), (None, 0)], ids=["both", "inputs", "kernels"]
)
@pytest.mark.parametrize("case", ["3x3-s2", "grouped-asym"])
def test_vmap_folds_the_mapped_axis_into_one_call_and_matches_xla(case, in_axes):
    """Sweep replicas: a mapped axis becomes batch or groups of ONE oneDNN call per op."""
    replicas = 3
    xs, ws, geo = _operands(case, replicas=replicas)
    x = xs if in_axes[0] == 0 else xs[0]
    w = ws if in_axes[1] == 0 else ws[0]

    def grads(fn):
        return jax.vmap(jax.grad(_loss(fn, geo), (0, 1)), in_axes=in_axes)

    got = jax.jit(grads(ops.conv))(x, w)
    want = jax.jit(grads(reference))(x, w)
    for g, r, what in zip(got, want, ("input", "kernel"), strict=True):
        assert g.shape == r.shape
        assert rel(g, r) < 1e-5, f"{what} gradient"
    text = jax.jit(grads(ops.conv)).lower(x, w).as_text()
    calls = [line for line in text.splitlines() if "custom_call @jgrasp_onednn_conv" in line]
    # forward, backward-data, backward-weights: one each, whatever the replica count, and no loop
    # around them (a sequential batching rule lowers to a while loop over one call)
    assert len(calls) == 3, calls
    assert "stablehlo.while" not in text


def test_gradient_of_a_vmapped_conv_matches_xla():
    xs, ws, geo = _operands("3x3-s1", replicas=2)

    def loss(fn):
        return lambda x, w: _loss(lambda a, b, g: jax.vmap(lambda bb: fn(a, bb, g))(b), geo)(x, w)

    got = jax.jit(jax.grad(loss(ops.conv), (0, 1)))(xs[0], ws)
    want = jax.jit(jax.grad(loss(reference), (0, 1)))(xs[0], ws)
    assert rel(got[0], want[0]) < 1e-5 and rel(got[1], want[1]) < 1e-5


def test_repeated_calls_are_bitwise_identical():
    x, w, geo = _operands("3x3-s2")
    f = jax.jit(jax.grad(_loss(ops.conv, geo), (0, 1)))
    a, b = f(x, w), f(x, w)
    for u, v in zip(a, b, strict=True):
        assert np.array_equal(np.asarray(u), np.asarray(v))


class _Net(nn.Module):
    impl: str

    @nn.compact
    def __call__(self, x):
        fn = conv.conv_general_dilated(self.impl)
        x = nn.Conv(8, (3, 3), strides=(2, 2), conv_general_dilated=fn)(x)  # padding "SAME"
        return nn.Conv(4, (1, 1), conv_general_dilated=fn)(nn.silu(x))


def test_flax_conv_hook_gives_the_xla_result_and_gradients():
    x = jax.random.normal(jax.random.key(0), (2, 9, 9, 3))
    params = _Net("xla").init(jax.random.key(1), x)

    def loss(impl):
        return jax.jit(jax.value_and_grad(lambda p: jnp.sum(_Net(impl).apply(p, x) ** 2)))

    (lx, gx), (lo, go) = loss("xla")(params), loss("onednn")(params)
    np.testing.assert_allclose(lo, lx, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(go), jax.tree.leaves(gx), strict=True):
        assert rel(a, b) < 1e-5


def test_unsupported_options_are_refused_by_name():
    x, w, _ = _operands("3x3-s1")
    fn = conv.conv_general_dilated("onednn")
    dn = ("NHWC", "HWIO", "NHWC")
    with pytest.raises(ValueError, match="input dilation"):
        fn(x, w, (1, 1), "SAME", lhs_dilation=(2, 2), dimension_numbers=dn)
    with pytest.raises(ValueError, match="layout"):
        fn(x, w, (1, 1), "SAME", dimension_numbers=("NCHW", "OIHW", "NCHW"))
    with pytest.raises(ValueError, match="dtypes"):
        fn(x, w.astype(jnp.bfloat16), (1, 1), "SAME", dimension_numbers=dn)
    with pytest.raises(ValueError, match="float32 or bfloat16"):
        fn(x.astype(jnp.float16), w.astype(jnp.float16), (1, 1), "SAME", dimension_numbers=dn)
    with pytest.raises(ValueError, match="resolve 'auto' first"):
        conv.conv_general_dilated("auto")


def _round(a):
    return a.astype(jnp.bfloat16).astype(jnp.float32)


def _vjp_at(fn, x, w, ct):
    y, vjp = jax.vjp(fn, x, w)
    return (y, *vjp(ct))


def _bf16_operands_case(case):
    """Operands, a cotangent, and the float32 reference on their bfloat16 values: with 8-bit
    mantissas every product is exact in float32, so the bfloat16-operand convolution differs
    from it by accumulation order only."""
    x, w, geo = _operands(case)
    ref = functools.partial(reference, geo=geo)
    shape = jax.eval_shape(ref, x, w).shape
    ct = jax.random.normal(jax.random.key(7), shape)
    want = _vjp_at(ref, _round(x), _round(w), _round(ct))
    exact = _vjp_at(ref, x, w, ct)
    return x, w, geo, ct, want, exact


def _entry(impl, geo):
    fn = conv.conv_general_dilated(impl, "bfloat16")
    return lambda a, b: fn(
        a,
        b,
        geo.strides,
        geo.padding,
        rhs_dilation=geo.dilation,
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=geo.groups,
    )


@pytest.mark.parametrize("impl", ["onednn", "xla"])
@pytest.mark.parametrize("case", ["stem-6x6-s2", "3x3-s2", "1x1", "grouped-asym"])
def test_bfloat16_operands_are_the_float32_convolution_of_the_rounded_values(case, impl):
    """``conv_precision="bfloat16"``: float32 in and out, operands and (backward) the output
    gradient rounded to bfloat16, on oneDNN's bfloat16 kernels and on XLA's emulation alike."""
    x, w, geo, ct, want, exact = _bf16_operands_case(case)
    got = jax.jit(lambda a, b, c: _vjp_at(_entry(impl, geo), a, b, c))(x, w, ct)
    for g, r, e, what in zip(
        got, want, exact, ("output", "input grad", "kernel grad"), strict=True
    ):
        assert g.dtype == jnp.float32, what
        assert rel(g, r) < 1e-5, what
        # the rounding happened: the unrounded float32 convolution is measurably elsewhere
        assert 1e-4 < rel(g, e) < 2e-2, what


def test_bfloat16_operands_where_onednn_has_none_round_the_same_in_float32(monkeypatch):
    monkeypatch.setattr(cpu, "onednn_has_bfloat16", lambda: False)
    x, w, geo, ct, want, _ = _bf16_operands_case("3x3-s2")
    fn = jax.jit(lambda a, b, c: _vjp_at(_entry("onednn", geo), a, b, c))
    calls = [ln for ln in fn.lower(x, w, ct).as_text().splitlines() if "@jgrasp_onednn_conv" in ln]
    assert len(calls) == 3 and not any("bf16" in ln for ln in calls), calls
    for g, r in zip(fn(x, w, ct), want, strict=True):
        assert g.dtype == jnp.float32 and rel(g, r) < 1e-5


@pytest.mark.skipif(not cpu.onednn_has_bfloat16(), reason="oneDNN has no bfloat16 kernels here")
def test_bfloat16_operands_run_bfloat16_kernels_with_float32_results():
    x, w, geo, ct, _, _ = _bf16_operands_case("3x3-s1")
    text = jax.jit(lambda a, b, c: _vjp_at(_entry("onednn", geo), a, b, c)).lower(x, w, ct)
    calls = [ln for ln in text.as_text().splitlines() if "@jgrasp_onednn_conv" in ln]
    assert len(calls) == 3, calls
    for ln in calls:  # bfloat16 operands in, float32 result out: no rounding of the result
        operands, result = ln.split("->")
        assert "bf16" in operands and "bf16" not in result and "f32" in result, ln


def test_vmapped_bfloat16_operands_fold_into_one_call_per_op():
    xs, ws, geo = _operands("3x3-s2", replicas=3)

    def grads(impl):
        return jax.vmap(jax.grad(_loss(lambda a, b, g: _entry(impl, g)(a, b), geo), (0, 1)))

    got, want = jax.jit(grads("onednn"))(xs, ws), jax.jit(grads("xla"))(xs, ws)
    for g, r in zip(got, want, strict=True):
        assert rel(g, r) < 1e-5
    text = jax.jit(grads("onednn")).lower(xs, ws).as_text()
    calls = [ln for ln in text.splitlines() if "custom_call @jgrasp_onednn_conv" in ln]
    assert len(calls) == 3 and "stablehlo.while" not in text


def test_unknown_conv_precision_is_refused():
    with pytest.raises(ValueError, match="conv precision"):
        conv.conv_general_dilated("onednn", "float16")
