"""GroupNorm (+ SiLU): XLA's passes against ``flax.linen.GroupNorm``, the native kernel against
XLA's.

Tolerances, float32: the XLA implementation agrees with flax's GroupNorm (+ ``nn.silu``) to a
relative L2 error of 1e-5 in values and gradients (same arithmetic, other summation order;
measured ~1e-7); the native kernel with the XLA implementation to 1e-5 too (it sums in double
across row blocks; measured ~3e-7), so a wrong group, channel, replica row or sign still fails.

The native library is built by the Makefile's set-up: on x86-64 Linux these tests fail, not
skip, when it is missing.
"""

from __future__ import annotations

import platform
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import tiny
from jgrasp.model import detector
from jgrasp.model.norm import GroupNorm
from jgrasp.ops import group_norm as gn
from jgrasp.ops.kernels import Kernels

SUPPORTED = sys.platform == "linux" and platform.machine() == "x86_64"

# (batch, height, width, channels, groups)
SHAPES = {
    "groups-of-4": (2, 5, 7, 16, 4),
    "one-group": (3, 4, 4, 8, 1),
    "per-channel": (2, 3, 5, 6, 6),
    "tail-tile": (2, 13, 11, 32, 16),  # 143 rows: 17 tiles of 8 rows and a 7-row tail
    # 575 rows of 32 channels: two full float32 blocks (256 rows each) summed in double, a tail,
    # and 147,200 elements: a team of 2 threads where the machine has 2 cores
    "blocks": (8, 23, 25, 32, 16),
}


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def operands(shape, replicas: int | None = None, seed: int = 0):
    b, h, w, c, _ = shape
    rng = np.random.default_rng(seed)
    lead = () if replicas is None else (replicas,)
    x = rng.normal(1.5, 2.0, size=lead + (b, h, w, c)).astype(np.float32)
    scale = rng.normal(1.0, 0.5, size=lead + (c,)).astype(np.float32)
    bias = rng.normal(0.0, 0.5, size=lead + (c,)).astype(np.float32)
    return jnp.asarray(x), jnp.asarray(scale), jnp.asarray(bias)


def loss_of(fn):
    """A loss whose gradient weights every output element differently."""

    def loss(x, scale, bias):
        y = fn(x, scale, bias)
        weights = jnp.cos(0.37 * jnp.arange(y.size, dtype=jnp.float32)).reshape(y.shape)
        return jnp.sum(y * weights)

    return loss


def impl_fn(impl: str, groups: int, act: bool):
    return lambda x, s, b: gn.group_norm(x, s, b, groups, 1e-6, act, impl)


def flax_fn(groups: int, act: bool):
    def f(x, s, b):
        y = nn.GroupNorm(num_groups=groups, epsilon=1e-6).apply(
            {"params": {"scale": s, "bias": b}}, x
        )
        return nn.silu(y) if act else y

    return f


@pytest.mark.parametrize("act", [False, True], ids=["plain", "silu"])
@pytest.mark.parametrize("case", list(SHAPES))
def test_xla_implementation_matches_flax_group_norm(case, act):
    shape = SHAPES[case]
    x, s, b = operands(shape)
    groups = shape[-1]
    got_f, want_f = impl_fn("xla", groups, act), flax_fn(groups, act)
    assert rel(jax.jit(got_f)(x, s, b), want_f(x, s, b)) < 1e-5
    got = jax.jit(jax.grad(loss_of(got_f), (0, 1, 2)))(x, s, b)
    want = jax.grad(loss_of(want_f), (0, 1, 2))(x, s, b)
    for g, w, what in zip(got, want, ("x", "scale", "bias"), strict=True):
        assert rel(g, w) < 1e-5, what


needs_native = pytest.mark.skipif(not SUPPORTED, reason="the native library is x86-64 Linux only")


@needs_native
@pytest.mark.parametrize("act", [False, True], ids=["plain", "silu"])
@pytest.mark.parametrize("case", list(SHAPES))
def test_native_kernel_matches_the_xla_implementation(case, act):
    shape = SHAPES[case]
    x, s, b = operands(shape)
    groups = shape[-1]
    native, xla = impl_fn("native", groups, act), impl_fn("xla", groups, act)
    y = jax.jit(native)(x, s, b)
    assert y.dtype == jnp.float32 and y.shape == x.shape
    assert rel(y, jax.jit(xla)(x, s, b)) < 1e-5
    got = jax.jit(jax.grad(loss_of(native), (0, 1, 2)))(x, s, b)
    want = jax.jit(jax.grad(loss_of(xla), (0, 1, 2)))(x, s, b)
    for g, w, what in zip(got, want, ("x", "scale", "bias"), strict=True):
        assert rel(g, w) < 1e-5, what


@needs_native
@pytest.mark.parametrize(
    "in_axes", [(0, 0, 0), (0, None, None), (None, 0, 0)], ids=["all", "inputs", "params"]
)
def test_vmap_folds_replicas_into_one_call_per_direction_and_matches_xla(in_axes):
    """A sweep's replicas: per-replica scale and bias rows of ONE kernel call, never a loop."""
    shape, replicas = SHAPES["groups-of-4"], 3
    full = operands(shape, replicas=replicas)
    args = [a if axis == 0 else a[0] for a, axis in zip(full, in_axes, strict=True)]
    groups = shape[-1]

    def grads(impl):
        return jax.vmap(jax.grad(loss_of(impl_fn(impl, groups, True)), (0, 1, 2)), in_axes=in_axes)

    got = jax.jit(grads("native"))(*args)
    want = jax.jit(grads("xla"))(*args)
    for g, w, what in zip(got, want, ("x", "scale", "bias"), strict=True):
        assert g.shape == w.shape, what
        assert rel(g, w) < 1e-5, what
    text = jax.jit(grads("native")).lower(*args).as_text()
    calls = [line for line in text.splitlines() if "custom_call @jgrasp_group_norm" in line]
    assert len(calls) == 2, calls  # forward and backward, whatever the replica count
    assert "stablehlo.while" not in text


@needs_native
def test_native_kernel_is_bitwise_repeatable_and_per_sample():
    """Same bits on every call, and each sample's values and gradient are those it gets alone
    (one thread, no team): whatever thread a sample lands on, its sums run in one order."""
    shape = SHAPES["blocks"]
    x, s, b = operands(shape)
    f = jax.jit(jax.value_and_grad(loss_of(impl_fn("native", 16, True)), (0, 1, 2)))
    first, second = f(x, s, b), f(x, s, b)
    for u, v in zip(jax.tree.leaves(first), jax.tree.leaves(second), strict=True):
        assert np.array_equal(np.asarray(u), np.asarray(v))
    norm = jax.jit(impl_fn("native", 16, True))
    dx = jax.jit(jax.grad(lambda x: jnp.sum(jnp.sin(impl_fn("native", 16, True)(x, s, b)))))
    y, grads = norm(x, s, b), dx(x)
    for i in (0, 5):
        alone = x[i : i + 1]
        assert np.array_equal(np.asarray(y[i : i + 1]), np.asarray(norm(alone, s, b)))
        assert np.array_equal(np.asarray(grads[i : i + 1]), np.asarray(dx(alone)))


@needs_native
def test_every_group_norm_of_the_model_runs_on_the_kernel_it_was_given():
    """The model passes its Kernels down: as many native GroupNorm calls as GroupNorm layers."""
    cfg = tiny.get_config()
    images = jnp.zeros((1, 64, 64, 6), jnp.float32)
    model = detector.build_model(cfg.model, 3, Kernels("onednn", "native"))
    params = model.init(jax.random.key(0), images)["params"]
    layers = sum(
        1
        for path, _ in jax.tree_util.tree_leaves_with_path(params)
        if path[-1].key == "scale" and "norm" in str(path[-2].key)
    )
    text = jax.jit(lambda p: model.apply({"params": p}, images)[0]).lower(params).as_text()
    assert layers > 5
    assert text.count("custom_call @jgrasp_group_norm_fwd") == layers
    xla = detector.build_model(cfg.model, 3, Kernels())
    text = jax.jit(lambda p: xla.apply({"params": p}, images)[0]).lower(params).as_text()
    assert "jgrasp_" not in text


@needs_native
def test_native_kernel_takes_bfloat16_and_returns_it():
    shape = SHAPES["groups-of-4"]
    x, s, b = operands(shape)
    y = jax.jit(impl_fn("native", 4, True))(x.astype(jnp.bfloat16), s, b)
    assert y.dtype == jnp.bfloat16
    assert rel(y, impl_fn("xla", 4, True)(x, s, b)) < 2e-2


def test_module_has_flax_parameters_and_rejects_indivisible_channels():
    x = operands(SHAPES["groups-of-4"])[0]
    params = GroupNorm(4, act=True).init(jax.random.key(0), x)["params"]
    assert {k: v.shape for k, v in params.items()} == {"scale": (16,), "bias": (16,)}
    assert np.array_equal(params["scale"], np.ones(16)) and not np.any(params["bias"])
    with pytest.raises(ValueError, match="divisible by 3"):
        GroupNorm(3).init(jax.random.key(0), x)
    with pytest.raises(ValueError, match="resolve 'auto' first"):
        gn.group_norm(x, params["scale"], params["bias"], 4, 1e-6, False, "auto")
