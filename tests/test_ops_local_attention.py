"""Eq. 11's window aggregation: the native kernel against XLA's ops (which
``test_model_blocks`` checks against a loop over the definition).

Tolerance, float32: relative L2 error 1e-5 in values and in the gradients of ``query``,
``key``, ``value`` and ``β`` (same arithmetic, other summation order; measured 1e-7 to 2e-6 on
these shapes), so a wrong tap, border, mirrored offset, replica's temperature or sign fails.

The native library is built by the Makefile's set-up: on x86-64 Linux these tests fail, not
skip, when it is missing.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import tiny
from jgrasp.model import detector
from jgrasp.ops import local_attention as la
from jgrasp.ops.kernels import Kernels

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SUPPORTED = sys.platform == "linux" and platform.machine() == "x86_64"
needs_native = pytest.mark.skipif(not SUPPORTED, reason="the native library is x86-64 Linux only")

# (batch, height, width, d, channels, window)
SHAPES = {
    "3x3": (2, 5, 7, 3, 4, 3),
    "5x5 window": (2, 6, 5, 8, 16, 5),
    "window wider than the map": (1, 2, 3, 2, 3, 5),
    "one pixel": (1, 1, 1, 2, 3, 3),
    # 8 x 24 rows of 24 x (64 + 8) floats: a team of 2 threads where the machine has 2 cores
    "team": (8, 24, 24, 8, 64, 3),
}
NAMES = ("query", "key", "value", "beta")


def rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def operands(shape, replicas: int | None = None, seed: int = 0):
    b, h, w, d, c, _ = shape
    rng = np.random.default_rng(seed)
    lead = () if replicas is None else (replicas,)
    q = rng.normal(size=lead + (b, h, w, d)).astype(np.float32)
    k = rng.normal(size=lead + (b, h, w, d)).astype(np.float32)
    v = rng.normal(size=lead + (b, h, w, c)).astype(np.float32)
    beta = rng.uniform(0.5, 2.0, size=lead).astype(np.float32)
    return tuple(jnp.asarray(a) for a in (q, k, v, beta))


def loss_of(impl: str, window: int):
    """A loss whose gradient weights every output element differently."""

    def loss(q, k, v, beta):
        y = la.local_softmax_aggregate(q, k, v, window, beta, impl)
        weights = jnp.cos(0.37 * jnp.arange(y.size, dtype=jnp.float32)).reshape(y.shape)
        return jnp.sum(y * weights)

    return loss


@needs_native
@pytest.mark.parametrize("case", list(SHAPES))
def test_native_kernel_matches_xla(case):
    shape = SHAPES[case]
    window = shape[-1]
    args = operands(shape)
    q, k, v, beta = args
    y = jax.jit(lambda q, k, v, b: la.local_softmax_aggregate(q, k, v, window, b, "native"))(*args)
    assert y.dtype == jnp.float32 and y.shape == v.shape
    assert rel(y, la.local_softmax_aggregate(q, k, v, window, beta, "xla")) < 1e-5
    got = jax.jit(jax.grad(loss_of("native", window), (0, 1, 2, 3)))(*args)
    want = jax.jit(jax.grad(loss_of("xla", window), (0, 1, 2, 3)))(*args)
    for g, w, what in zip(got, want, NAMES, strict=True):
        assert g.shape == w.shape, what
        assert rel(g, w) < 1e-5, what


@needs_native
@pytest.mark.parametrize(
    "in_axes", [(0, 0, 0, 0), (0, 0, 0, None), (None, None, None, 0)], ids=["all", "maps", "beta"]
)
def test_vmap_folds_replicas_into_one_call_per_direction_and_matches_xla(in_axes):
    """A sweep's replicas, each with its own β: ONE kernel call per direction, never a loop."""
    shape, replicas = SHAPES["3x3"], 3
    full = operands(shape, replicas=replicas)
    args = [a if axis == 0 else a[0] for a, axis in zip(full, in_axes, strict=True)]

    def grads(impl):
        return jax.vmap(jax.grad(loss_of(impl, 3), (0, 1, 2, 3)), in_axes=in_axes)

    got = jax.jit(grads("native"))(*args)
    want = jax.jit(grads("xla"))(*args)
    for g, w, what in zip(got, want, NAMES, strict=True):
        assert g.shape == w.shape, what
        assert rel(g, w) < 1e-5, what
    text = jax.jit(grads("native")).lower(*args).as_text()
    calls = [line for line in text.splitlines() if "custom_call @jgrasp_local_attention" in line]
    assert len(calls) == 2, calls
    assert "stablehlo.while" not in text


@needs_native
def test_native_kernel_is_bitwise_repeatable_and_per_sample():
    """Same bits on every call, and each sample's values and gradients (β's summed over the
    batch, so compared through the maps') are those it gets alone."""
    shape = SHAPES["team"]
    q, k, v, beta = operands(shape)
    f = jax.jit(jax.value_and_grad(loss_of("native", 3), (0, 1, 2, 3)))
    first, second = f(q, k, v, beta), f(q, k, v, beta)
    for a, b in zip(jax.tree.leaves(first), jax.tree.leaves(second), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    out = jax.jit(lambda q, k, v: la.local_softmax_aggregate(q, k, v, 3, beta, "native"))
    grad = jax.jit(
        jax.grad(
            lambda q, k, v: jnp.sum(
                jnp.sin(la.local_softmax_aggregate(q, k, v, 3, beta, "native"))
            ),
            (0, 1, 2),
        )
    )
    y, grads = out(q, k, v), grad(q, k, v)
    for i in (0, 5):
        alone = (q[i : i + 1], k[i : i + 1], v[i : i + 1])
        assert np.array_equal(np.asarray(y[i : i + 1]), np.asarray(out(*alone)))
        for g, g_alone in zip(grads, grad(*alone), strict=True):
            assert np.array_equal(np.asarray(g[i : i + 1]), np.asarray(g_alone))


# Run with two host devices: the batch split over them, β replicated (the train step's
# shard_map). Prints the largest relative error of the four gradients against one device's.
_TWO_DEVICES = """
import jax, jax.numpy as jnp
from jax.sharding import NamedSharding, PartitionSpec as P
from jgrasp.ops import local_attention as la
from tests.test_ops_local_attention import SHAPES, operands, rel
assert jax.device_count() == 2
mesh = jax.make_mesh((2,), ("data",))
q, k, v, beta = operands(SHAPES["3x3"])
def loss(impl):
    return lambda q, k, v, b: jnp.sum(jnp.sin(la.local_softmax_aggregate(q, k, v, 3, b, impl)))
specs = (P("data"), P("data"), P("data"), P())
f = jax.shard_map(jax.grad(loss("native"), (0, 1, 2, 3)), mesh=mesh, in_specs=specs,
                  out_specs=specs)
args = [jax.device_put(a, NamedSharding(mesh, s)) for a, s in zip((q, k, v, beta), specs)]
got = jax.jit(f)(*args)
want = jax.grad(loss("xla"), (0, 1, 2, 3))(q, k, v, beta)
print(max(rel(g, w) for g, w in zip(got, want)))
"""


@needs_native
def test_shard_map_over_two_devices_gives_one_devices_gradients():
    """Inside ``shard_map`` over the batch the replicated β's gradient comes out summed over
    the devices (its cast to the maps' varying axes transposes to a psum), as on one device."""
    env = {
        **os.environ,
        "PYTHONPATH": ROOT,
        "JAX_PLATFORMS": "cpu",
        "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
    }
    out = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICES],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert float(out.stdout.strip().splitlines()[-1]) < 1e-5


@needs_native
def test_bfloat16_maps_come_back_bfloat16_with_bfloat16_gradients():
    q, k, v, beta = operands(SHAPES["3x3"])
    bf = jnp.bfloat16
    maps = (q.astype(bf), k.astype(bf), v.astype(bf))
    y = la.local_softmax_aggregate(*maps, 3, beta, "native")
    assert y.dtype == bf
    assert rel(y, la.local_softmax_aggregate(q, k, v, 3, beta, "xla")) < 2e-2
    got = jax.grad(loss_of("native", 3), (0, 1, 2, 3))(*maps, beta)
    want = jax.grad(loss_of("xla", 3), (0, 1, 2, 3))(q, k, v, beta)
    assert [g.dtype for g in got] == [bf, bf, bf, jnp.float32]
    for g, w, what in zip(got, want, NAMES, strict=True):
        assert rel(g, w) < 5e-2, what


@needs_native
def test_a_nan_query_makes_its_positions_nan_as_on_xla():
    """The kernel's clamped exp must not turn a NaN logit into a finite box mean."""
    q, k, v, beta = operands(SHAPES["3x3"])
    q = q.at[0, 2, 3, 0].set(jnp.nan)
    for impl in ("xla", "native"):
        y = np.asarray(la.local_softmax_aggregate(q, k, v, 3, beta, impl))
        assert np.isnan(y[0, 2, 3]).all(), impl
        assert np.isfinite(y[1]).all() and np.isfinite(y[0, 0, 0]).all(), impl


@needs_native
def test_every_context_block_of_the_model_runs_on_the_kernel_it_was_given():
    """``norm="native"`` puts each Eq. 11 block on the kernel; ``Kernels()`` (export) on XLA."""
    cfg = tiny.get_config()
    assert cfg.model.context_compensation
    images = jnp.zeros((1, 64, 64, 6), jnp.float32)
    model = detector.build_model(cfg.model, 3, Kernels("onednn", "native"))
    params = model.init(jax.random.key(0), images)["params"]
    blocks = sum(1 for name in params if name.startswith("context"))
    text = jax.jit(lambda p: model.apply({"params": p}, images)[0]).lower(params).as_text()
    assert blocks >= 1
    assert text.count("custom_call @jgrasp_local_attention_fwd") == blocks
    xla = detector.build_model(cfg.model, 3, Kernels())
    text = jax.jit(lambda p: xla.apply({"params": p}, images)[0]).lower(params).as_text()
    assert "jgrasp_local_attention" not in text


def test_even_window_and_unknown_impl_are_refused():
    q, k, v, beta = operands(SHAPES["3x3"])
    for impl in ("xla", "native"):
        with pytest.raises(ValueError, match="must be odd"):
            la.local_softmax_aggregate(q, k, v, 4, beta, impl)
    with pytest.raises(ValueError, match="resolve 'auto' first"):
        la.local_softmax_aggregate(q, k, v, 3, beta, "auto")
