"""Each paper block against a slow, obvious numpy reference (tiny shapes, CPU)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgrasp.model import (
    attention,
    backbone,
    context,
    enhance,
    fusion,
    head,
    layers,
    rotation,
    scale_coding,
)
from jgrasp.ops import local_attention

RNG = np.random.default_rng(0)
# unsafe_rbg keys: XLA:CPU compiles threefry (flax's default) slowly; no test here needs a
# particular stream.
KEY = jax.random.key(0, impl="unsafe_rbg")


def _rand(*shape):
    return jnp.asarray(RNG.normal(size=shape), jnp.float32)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


# --- layers -------------------------------------------------------------------------------------


def _perturbed(params):
    """Non-trivial GroupNorm scales and biases (the init is ones and zeros)."""
    return jax.tree.map(lambda p: p + jnp.asarray(RNG.normal(size=p.shape), p.dtype), params)


def test_c3_stem_conv_is_cv1_and_cv2_side_by_side():
    """C3's one ``cv12`` conv (2·hidden channels, doubled groups) == YOLOv5's separate cv1, cv2."""
    hidden, groups = 12, 4  # norm_groups(12, 4) = 4 groups of 3 channels per half
    x = _rand(2, 5, 6, 7)
    merged = layers.ConvNormAct(2 * hidden, 1, groups=2 * layers.norm_groups(hidden, groups))
    single = layers.ConvNormAct(hidden, 1, groups=groups)
    params = _perturbed(merged.init(KEY, x)["params"])
    out = np.asarray(merged.apply({"params": params}, x))

    def half(sl):
        return {
            "conv": {"kernel": params["conv"]["kernel"][..., sl]},
            "norm": {k: v[sl] for k, v in params["norm"].items()},
        }

    for sl in (slice(0, hidden), slice(hidden, 2 * hidden)):
        np.testing.assert_allclose(
            out[..., sl], np.asarray(single.apply({"params": half(sl)}, x)), rtol=1e-5, atol=1e-5
        )
    c3 = backbone.C3(2 * hidden, depth=1, groups=groups)
    c3_params = c3.init(KEY, x)["params"]
    assert c3_params["cv12"]["conv"]["kernel"].shape == (1, 1, 7, 2 * hidden)
    assert "cv1" not in c3_params and "cv2" not in c3_params


def test_upsample_and_pool_are_nearest_and_mean():
    x = _rand(1, 2, 3, 2)
    up = np.asarray(layers.upsample_nearest(x, 2))
    for i in range(4):
        for j in range(6):
            np.testing.assert_array_equal(up[0, i, j], np.asarray(x)[0, i // 2, j // 2])
    down = np.asarray(layers.avg_pool_down(jnp.asarray(up), 2))
    np.testing.assert_allclose(down, np.asarray(x), rtol=1e-6)


def test_conv_norm_act_stride_and_groups():
    x = _rand(2, 8, 8, 3)
    m = layers.ConvNormAct(12, 3, stride=2, groups=8)
    params = m.init(KEY, x)
    assert m.apply(params, x).shape == (2, 4, 4, 12)
    assert layers.norm_groups(12, 8) == 4  # largest divisor of 12 not above 8


# --- backbone -----------------------------------------------------------------------------------


def test_backbone_strides_and_widths():
    x = _rand(2, 64, 64, 6)
    m = backbone.CSPBackbone(widths=(8, 8, 16, 16, 24), depths=(1, 1, 1, 1), groups=4)
    params = jax.jit(m.init)(KEY, x)
    x1, x2, x3 = jax.jit(m.apply)(params, x)
    assert x1.shape == (2, 8, 8, 16) and x2.shape == (2, 4, 4, 16) and x3.shape == (2, 2, 2, 24)
    assert x1.dtype == jnp.float32


# --- Eq. 5 ---------------------------------------------------------------------------------------


def test_scale_coding_adds_upsampled_lateral():
    feats = (_rand(1, 8, 8, 4), _rand(1, 4, 4, 6), _rand(1, 2, 2, 8))
    m = scale_coding.ScaleCoding(widths=(8, 8, 8), lateral=True, groups=4)
    params = m.init(KEY, feats)
    out = m.apply(params, feats)
    assert [o.shape for o in out] == [(1, 8, 8, 8), (1, 4, 4, 8), (1, 2, 2, 8)]
    # Reference for level 0: projection of X_0 plus the 1x1 conv of X_1 repeated 2x2.
    p = params["params"]
    proj = layers.ConvNormAct(8, 3, groups=4).apply({"params": p["proj0"]}, feats[0])
    w1 = np.asarray(p["lateral0"]["kernel"])[0, 0]  # [6, 8]
    lateral = np.einsum("bhwc,cd->bhwd", np.asarray(feats[1]), w1)
    expected = np.asarray(proj) + lateral.repeat(2, axis=1).repeat(2, axis=2)
    np.testing.assert_allclose(np.asarray(out[0]), expected, rtol=1e-5, atol=1e-5)
    # Top level has no coarser input: projection only.
    assert "lateral2" not in p
    off = scale_coding.ScaleCoding(widths=(8, 8, 8), lateral=False, groups=4)
    assert not [k for k in off.init(KEY, feats)["params"] if k.startswith("lateral")]


# --- Eq. 6 / Eq. 7 ------------------------------------------------------------------------------


def test_channel_attention_matches_reference():
    x = _rand(2, 5, 6, 16)
    m = attention.ChannelAttention(reduction=4, min_hidden=2)
    params = m.init(KEY, x)
    p = jax.tree_util.tree_map(np.asarray, params["params"])
    xn = np.asarray(x)
    expected = np.empty_like(xn)
    for b in range(2):

        def mlp(v):
            h = np.maximum(v @ p["w1"]["kernel"] + p["w1"]["bias"], 0.0)
            return h @ p["w2"]["kernel"] + p["w2"]["bias"]

        gap = xn[b].reshape(-1, 16).mean(axis=0)
        gmp = xn[b].reshape(-1, 16).max(axis=0)
        expected[b] = xn[b] * _sigmoid(mlp(gap) + mlp(gmp))
    np.testing.assert_allclose(np.asarray(m.apply(params, x)), expected, rtol=1e-5, atol=1e-6)


def test_spatial_attention_matches_reference():
    x = _rand(2, 6, 5, 3)
    m = attention.SpatialAttention(kernel=7)
    params = m.init(KEY, x)
    out, logits = m.apply(params, x)
    kernel = np.asarray(params["params"]["conv"]["kernel"])  # [7, 7, 2, 1]
    bias = float(params["params"]["conv"]["bias"][0])
    xn = np.asarray(x)
    pooled = np.stack([xn.mean(-1), xn.max(-1)], axis=-1)  # [B, H, W, 2]
    ref = np.full((2, 6, 5), bias)
    for b in range(2):
        for i in range(6):
            for j in range(5):
                for di in range(7):
                    for dj in range(7):
                        y, xx = i + di - 3, j + dj - 3
                        if 0 <= y < 6 and 0 <= xx < 5:
                            ref[b, i, j] += pooled[b, y, xx] @ kernel[di, dj, :, 0]
    np.testing.assert_allclose(np.asarray(logits), ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out), xn * _sigmoid(ref)[..., None], rtol=1e-5, atol=1e-5)
    assert logits.dtype == jnp.float32


# --- Eq. 8 ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("downsample", ["avg_pool", "strided_conv"])
def test_fusion_weights_sum_to_one_and_output_matches(downsample):
    feats = (_rand(1, 8, 8, 4), _rand(1, 4, 4, 8), _rand(1, 2, 2, 8))
    m = fusion.WeightedFusion(downsample=downsample, groups=4)
    params = m.init(KEY, feats)["params"]
    params = dict(params, alpha0=jnp.array([0.3, -1.0]), alpha1=jnp.array([1.0, 0.0, 2.0]))
    out, state = m.apply({"params": params}, feats, mutable=["intermediates"])
    weights = state["intermediates"]
    for level, count in ((0, 2), (1, 3), (2, 2)):
        (w,) = weights[f"weights{level}"]
        assert w.shape == (count,)
        np.testing.assert_allclose(float(jnp.sum(w)), 1.0, rtol=1e-6)
        assert bool(jnp.all(w > 0))
    # Level 0 = softmax(α_0)·[F_0, Up(ψ(F_1))].
    w = np.exp([0.3, -1.0]) / np.exp([0.3, -1.0]).sum()
    psi = layers.ConvNormAct(4, 1, groups=4).apply({"params": params["psi0_1"]}, feats[1])
    expected = w[0] * np.asarray(feats[0]) + w[1] * np.asarray(psi).repeat(2, 1).repeat(2, 2)
    np.testing.assert_allclose(np.asarray(out[0]), expected, rtol=1e-5, atol=1e-5)
    assert [o.shape for o in out] == [f.shape for f in feats]


def test_fusion_neighbours():
    assert fusion.neighbours(0, 3) == [0, 1]
    assert fusion.neighbours(1, 3) == [0, 1, 2]
    assert fusion.neighbours(2, 3) == [1, 2]


# --- Eq. 10 --------------------------------------------------------------------------------------


def test_gradient_of_ramp_is_its_slope():
    h, w = 5, 7
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    ramp = (2.0 * xx - 3.0 * yy + 1.0)[None, :, :, None].astype(np.float32)
    gx, gy = enhance.spatial_gradients(jnp.asarray(ramp))
    np.testing.assert_allclose(np.asarray(gx), 2.0, atol=1e-6)  # borders too (one-sided)
    np.testing.assert_allclose(np.asarray(gy), -3.0, atol=1e-6)
    m = enhance.GradientEnhance(gamma_init=0.5)
    params = m.init(KEY, jnp.asarray(ramp))
    np.testing.assert_allclose(
        np.asarray(m.apply(params, jnp.asarray(ramp))), ramp + 0.5 * 2.0 - 0.5 * 3.0, atol=1e-5
    )


def test_finite_difference_matches_numpy_gradient():
    x = np.asarray(_rand(2, 4, 6, 3))
    gx, gy = enhance.spatial_gradients(jnp.asarray(x))
    np.testing.assert_allclose(np.asarray(gx), np.gradient(x, axis=2), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(gy), np.gradient(x, axis=1), rtol=1e-5, atol=1e-6)
    two = np.asarray(_rand(1, 2, 1, 2))  # two rows: both one-sided; one column: no variation
    gx, gy = enhance.spatial_gradients(jnp.asarray(two))
    np.testing.assert_allclose(np.asarray(gy), np.gradient(two, axis=1), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(gx), 0.0)


# --- Eq. 11 --------------------------------------------------------------------------------------


def _local_softmax_reference(q, k, v, window, beta):
    b, h, w, d = q.shape
    r = window // 2
    out = np.zeros_like(v)
    for n in range(b):
        for i in range(h):
            for j in range(w):
                logits, vals = [], []
                for y in range(i - r, i + r + 1):
                    for x in range(j - r, j + r + 1):
                        if 0 <= y < h and 0 <= x < w:
                            logits.append(beta * q[n, i, j] @ k[n, y, x] / np.sqrt(d))
                            vals.append(v[n, y, x])
                a = np.exp(np.array(logits) - max(logits))
                out[n, i, j] = (a[:, None] * np.array(vals)).sum(0) / a.sum()
    return out


def test_local_softmax_hand_made_case():
    # Zero queries: uniform weights over the window clipped to the image, i.e. a box mean.
    v = np.arange(9.0, dtype=np.float32).reshape(1, 3, 3, 1)
    zeros = jnp.zeros((1, 3, 3, 1))
    out = np.asarray(local_attention.local_softmax_aggregate(zeros, zeros, jnp.asarray(v), 3, 1.0))[
        0, ..., 0
    ]
    assert out[1, 1] == pytest.approx(4.0)  # all nine
    assert out[0, 0] == pytest.approx((0 + 1 + 3 + 4) / 4)  # corner: four valid neighbours
    assert out[0, 1] == pytest.approx((0 + 1 + 2 + 3 + 4 + 5) / 6)
    # One-hot key on the centre pixel with a large temperature: every neighbour of it copies it.
    key = np.zeros((1, 3, 3, 1), np.float32)
    key[0, 1, 1, 0] = 1.0
    ones = jnp.ones((1, 3, 3, 1))
    out = np.asarray(
        local_attention.local_softmax_aggregate(ones, jnp.asarray(key), jnp.asarray(v), 3, 100.0)
    )
    np.testing.assert_allclose(out[0, ..., 0], 4.0, atol=1e-3)


def test_local_softmax_matches_reference():
    q, k, v = (
        np.asarray(_rand(2, 4, 5, 3)),
        np.asarray(_rand(2, 4, 5, 3)),
        np.asarray(_rand(2, 4, 5, 2)),
    )
    for window, beta in ((3, 0.7), (5, 2.0)):
        out = local_attention.local_softmax_aggregate(
            jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), window, beta
        )
        np.testing.assert_allclose(
            np.asarray(out), _local_softmax_reference(q, k, v, window, beta), rtol=1e-5, atol=1e-5
        )


def test_context_compensation_module():
    x = _rand(2, 4, 4, 16)
    m = context.ContextCompensation(
        window=3, key_reduction=8, min_key_dim=2, beta_init=1.5, residual=True
    )
    params = m.init(KEY, x)["params"]
    assert float(params["beta"]) == 1.5 and params["query_key"]["kernel"].shape == (1, 1, 16, 4)
    out = m.apply({"params": params}, x)
    qk = np.asarray(params["query_key"]["kernel"])[0, 0]
    q, k = np.asarray(x) @ qk[:, :2], np.asarray(x) @ qk[:, 2:]
    expected = np.asarray(x) + _local_softmax_reference(q, k, np.asarray(x), 3, 1.5)
    np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-4, atol=1e-4)


# --- Eq. 12 --------------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [3, 5])
def test_rotation_by_90_degrees_is_rot90(size):
    w = RNG.normal(size=(size, size, 2, 3))
    rotated = np.asarray(rotation.rotate_kernels(jnp.asarray(w, jnp.float32), 4))
    np.testing.assert_allclose(rotated[0], w, atol=1e-6)
    # +90° turns from +x towards +y: clockwise on screen (y down), numpy's rot90 with k = -1.
    for k in range(1, 4):
        np.testing.assert_allclose(rotated[k], np.rot90(w, -k, axes=(0, 1)), atol=1e-6)


def test_rotation_45_degrees_is_bilinear():
    m = rotation.rotation_resampling(3, np.pi / 4)
    w = np.arange(9.0).reshape(3, 3)
    r = (m @ w.ravel()).reshape(3, 3)
    assert r[1, 1] == pytest.approx(4.0)  # centre fixed
    # Tap (row 1, col 2) = (x 1, y 0) samples the source at Rot(-45°)(1, 0) = (0.707, -0.707).
    s = np.sqrt(0.5)
    sx, sy = 1 + s, 1 - s  # source column, row
    bil = (
        (1 - (sx - 1)) * (1 - sy) * w[0, 1]
        + (sx - 1) * (1 - sy) * w[0, 2]
        + (1 - (sx - 1)) * sy * w[1, 1]
        + (sx - 1) * sy * w[1, 2]
    )
    assert r[1, 2] == pytest.approx(bil)


def test_folded_rotation_equals_k_convolutions():
    x = _rand(2, 6, 6, 4)
    kernel = _rand(3, 3, 4, 5)
    omega = jax.nn.softmax(_rand(8))
    folded = rotation.rotation_conv_folded(x, kernel, omega)
    explicit = rotation.rotation_conv_explicit(x, kernel, omega)
    np.testing.assert_allclose(np.asarray(folded), np.asarray(explicit), rtol=1e-4, atol=1e-4)
    # And the explicit form against a numpy convolution with each rotated kernel.
    rotated = np.asarray(rotation.rotate_kernels(kernel, 8))
    xp = np.pad(np.asarray(x), ((0, 0), (1, 1), (1, 1), (0, 0)))
    ref = np.zeros((2, 6, 6, 5))
    for k in range(8):
        for di in range(3):
            for dj in range(3):
                ref += float(omega[k]) * xp[:, di : di + 6, dj : dj + 6] @ rotated[k, di, dj]
    np.testing.assert_allclose(np.asarray(explicit), ref, rtol=1e-4, atol=1e-4)


def test_explicit_rotation_with_per_location_weights_matches_numpy():
    """Eq. 12 with ``ω_k(p)``: each location mixes the ``K`` rotated convolutions by its own
    weights (the stacked single-convolution form against a loop over numpy convolutions)."""
    x = _rand(2, 5, 6, 3)
    kernel = _rand(3, 3, 3, 4)
    omega = jax.nn.softmax(_rand(2, 5, 6, 8), axis=-1)
    out = np.asarray(rotation.rotation_conv_explicit(x, kernel, omega))
    rotated = np.asarray(rotation.rotate_kernels(kernel, 8))
    xp = np.pad(np.asarray(x), ((0, 0), (1, 1), (1, 1), (0, 0)))
    ref = np.zeros((2, 5, 6, 4))
    for k in range(8):
        conv = sum(
            xp[:, di : di + 5, dj : dj + 6] @ rotated[k, di, dj]
            for di in range(3)
            for dj in range(3)
        )
        ref += np.asarray(omega)[..., k : k + 1] * conv
    np.testing.assert_allclose(out, ref, rtol=1e-4, atol=1e-4)
    # Not a location-blind mix: the per-location weights differ from their spatial mean.
    mean = np.asarray(rotation.rotation_conv_explicit(x, kernel, omega.mean(axis=(0, 1, 2))))
    assert np.abs(out - mean).max() > 1e-2


@pytest.mark.parametrize("weights,fold", [("global", True), ("global", False), ("spatial", False)])
def test_rotation_module_shapes_and_forms_agree(weights, fold):
    x = _rand(2, 4, 4, 8)
    m = rotation.RotationAggregation(
        orientations=4, kernel_size=3, weights=weights, fold=fold, groups=4
    )
    params = m.init(KEY, x)
    out = m.apply(params, x)
    assert out.shape == x.shape and out.dtype == jnp.float32
    if weights == "global":  # the two forms share parameters and give the same output
        other = rotation.RotationAggregation(
            orientations=4, weights="global", fold=not fold, groups=4
        )
        np.testing.assert_allclose(
            np.asarray(other.apply(params, x)), np.asarray(out), rtol=1e-4, atol=1e-4
        )
    else:
        assert "omega" in params["params"] and "omega_logits" not in params["params"]


# --- head ----------------------------------------------------------------------------------------


def test_head_layout_and_bias_prior():
    x = _rand(2, 4, 4, 8)
    m = head.GraspHead(num_classes=5, obj_prior=0.01, log_size_init=np.log(4.0))
    params = m.init(KEY, x)
    out = m.apply(params, x)
    assert out.shape == (2, 16, 14) and out.dtype == jnp.float32
    bias = np.asarray(params["params"]["pred"]["bias"])
    assert _sigmoid(bias[5]) == pytest.approx(0.01, rel=1e-5)
    np.testing.assert_allclose(bias[8:10], np.log(4.0), rtol=1e-6)
    np.testing.assert_allclose(bias[6:8], 0.0)
    np.testing.assert_allclose(bias[10:14], 0.0)  # angle vector, object-centre offsets
    # Flattening is row-major: location y*W + x holds cell (x, y).
    xs = np.asarray(x)
    kernel = np.asarray(params["params"]["pred"]["kernel"])[0, 0]
    np.testing.assert_allclose(
        np.asarray(out)[1, 2 * 4 + 3], xs[1, 2, 3] @ kernel + bias, rtol=1e-5, atol=1e-5
    )


# --- vmap / jit ----------------------------------------------------------------------------------


def test_blocks_are_jittable_and_vmappable():
    x = _rand(3, 4, 4, 8)
    m = rotation.RotationAggregation(orientations=4, groups=4)
    keys = jax.random.split(KEY, 2)
    params = jax.vmap(m.init, in_axes=(0, None))(keys, x)  # a leading seed axis
    out = jax.jit(jax.vmap(m.apply, in_axes=(0, None)))(params, x)
    assert out.shape == (2, 3, 4, 4, 8)
    single = m.apply(jax.tree_util.tree_map(lambda a: a[1], params), x)
    np.testing.assert_allclose(np.asarray(out[1]), np.asarray(single), rtol=1e-5, atol=1e-5)
    # The batch vmapped one example at a time equals the batched call (GroupNorm is per example).
    per_example = jax.vmap(
        lambda xi: m.apply(jax.tree_util.tree_map(lambda a: a[0], params), xi[None])[0]
    )(x)
    np.testing.assert_allclose(np.asarray(per_example), np.asarray(out[0]), rtol=1e-5, atol=1e-5)
