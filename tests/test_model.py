"""The whole detector: shapes, dtypes, variants, vmap over batch and seeds, module switches."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgrasp.core import grid
from jgrasp.model import config as model_config
from jgrasp.model import detector

SIZE = 64
NUM_CLASSES = 5
P = grid.num_locations(SIZE)
# unsafe_rbg keys: XLA:CPU compiles threefry (flax's default) slowly; no test here needs a
# particular stream.
KEY = jax.random.key(0, impl="unsafe_rbg")
# Compile without XLA's backend optimisations: half the compile time, and these tests check
# values, not speed.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def compiled(fn, *args):
    """``jax.jit(fn)`` compiled for ``args`` with :data:`FAST_COMPILE`."""
    return jax.jit(fn).lower(*args).compile(compiler_options=FAST_COMPILE)


# switch -> top-level parameter names it owns (by prefix) in the all-on model
SWITCH_PARAMS = {
    "channel_attention": ("channel_att",),
    "spatial_attention": ("spatial_att",),
    "weighted_fusion": ("fusion",),
    "gradient_enhance": ("enhance",),
    "context_compensation": ("context",),
    "rotation_aggregation": ("rotation",),
}


def tiny_config(**overrides):
    cfg = model_config.model_default()
    cfg.variant = "n"
    cfg.width_multiple = 0.0625  # widths 8..64
    cfg.depth_multiple = 0.01  # one repeat per C3
    cfg.rotation_orientations = 4
    for k, v in overrides.items():
        cfg[k] = v
    return cfg


def images(batch=2, channels=6, seed=0):
    return jnp.asarray(
        np.random.default_rng(seed).uniform(size=(batch, SIZE, SIZE, channels)), jnp.float32
    )


def abstract_params(model, channels=6):
    x = jax.ShapeDtypeStruct((1, SIZE, SIZE, channels), jnp.float32)
    return jax.eval_shape(model.init, KEY, x)["params"]


def random_params(model, channels=6, scale=0.05, seed=0):
    """Cheap stand-in for ``init`` (no RNG compile) where only shapes matter."""
    leaves, treedef = jax.tree_util.tree_flatten(abstract_params(model, channels))
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(rng.normal(0, scale, s.shape), s.dtype) for s in leaves]
    )


@pytest.fixture(scope="module")
def tiny():
    """The all-on tiny model and parameters for two seeds, made by ``vmap(init)`` over keys."""
    model = detector.build_model(tiny_config(), NUM_CLASSES)
    keys = jax.random.split(KEY, 2)
    seeds_params = compiled(jax.vmap(model.init, in_axes=(0, None)), keys, images(1))(
        keys, images(1)
    )["params"]
    return model, seeds_params


@pytest.fixture(scope="module")
def apply_tiny(tiny):
    """The tiny model's forward, compiled once for a batch of two images."""
    model, seeds_params = tiny
    params = jax.tree_util.tree_map(lambda a: a[0], seeds_params)
    return compiled(lambda p, x: model.apply({"params": p}, x), params, images(2))


def test_forward_shapes_dtypes_and_batch_vmap(tiny, apply_tiny):
    model, seeds_params = tiny
    params = jax.tree_util.tree_map(lambda a: a[0], seeds_params)
    x = images(2)
    raw, aux = apply_tiny(params, x)
    assert raw.shape == (2, P, grid.num_channels(NUM_CLASSES)) and raw.dtype == jnp.float32
    assert aux["attention"].shape == (2, P) and aux["attention"].dtype == jnp.float32
    att = np.asarray(aux["attention"])
    assert np.all((att >= 0) & (att <= 1)) and np.all(np.isfinite(np.asarray(raw)))
    np.testing.assert_allclose(
        att, 1 / (1 + np.exp(-np.asarray(aux["attention_logits"]))), rtol=1e-5, atol=1e-6
    )
    # Initial objectness is near the 0.01 prior everywhere.
    obj = 1 / (1 + np.exp(-np.asarray(raw[..., NUM_CLASSES])))
    assert 0.001 < obj.mean() < 0.05


def test_vmap_over_seeds_and_over_examples(tiny, apply_tiny):
    """``vmap`` over a leading seed axis of parameters, and inside it over single examples."""
    model, seeds_params = tiny
    leaves = jax.tree_util.tree_leaves(seeds_params)
    assert all(leaf.shape[0] == 2 and leaf.dtype == jnp.float32 for leaf in leaves)
    x = images(2)

    def one_example(p, xi):
        return model.apply({"params": p}, xi[None])[0][0]

    per_seed_per_example = jax.vmap(lambda p: jax.vmap(lambda xi: one_example(p, xi))(x))
    raws = compiled(per_seed_per_example, seeds_params)(seeds_params)
    assert raws.shape == (2, 2, P, grid.num_channels(NUM_CLASSES))
    # Different seeds, different networks; each seed's slice is an ordinary parameter tree and
    # one example at a time equals the batched call (GroupNorm keeps no cross-example state).
    assert not np.allclose(np.asarray(raws[0]), np.asarray(raws[1]))
    for seed in range(2):
        params = jax.tree_util.tree_map(lambda a, seed=seed: a[seed], seeds_params)
        batched = apply_tiny(params, x)[0]
        np.testing.assert_allclose(
            np.asarray(raws[seed]), np.asarray(batched), rtol=1e-4, atol=1e-5
        )


@pytest.mark.parametrize(
    "variant,low,high", [("n", 1.2e6, 2.4e6), ("s", 6.0e6, 8.0e6), ("m", 16e6, 23e6)]
)
def test_variants_construct_and_run(variant, low, high):
    cfg = model_config.model_default()
    cfg.variant = variant
    model = detector.build_model(cfg, NUM_CLASSES)
    count = detector.parameter_count(abstract_params(model))
    assert low < count < high, count  # YOLOv5 n/s/m: 1.9M / 7.2M / 21.2M
    if (
        variant == "n"
    ):  # a real forward at 64 px; larger variants are checked abstractly (shapes only)
        params, x = random_params(model), images(1)
        raw, aux = compiled(lambda p, x: model.apply({"params": p}, x), params, x)(params, x)
        assert np.all(np.isfinite(np.asarray(raw)))
    else:
        raw, aux = jax.eval_shape(
            lambda p, x: model.apply({"params": p}, x), abstract_params(model), images(1)
        )
    assert raw.shape == (1, P, grid.num_channels(NUM_CLASSES)) and raw.dtype == jnp.float32
    assert aux["attention"].shape == (1, P)


@pytest.mark.parametrize("channels", [3, 4, 6])
def test_input_channels_inferred(channels):
    model = detector.build_model(tiny_config(), NUM_CLASSES)
    params = abstract_params(model, channels)
    assert params["backbone"]["stem_conv"]["kernel"].shape[2] == channels


def test_bfloat16_compute_keeps_float32_params_and_output():
    model = detector.build_model(tiny_config(compute_dtype="bfloat16"), NUM_CLASSES)
    params = abstract_params(model)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree_util.tree_leaves(params))
    raw, aux = jax.eval_shape(lambda p, x: model.apply({"params": p}, x), params, images(1))
    assert raw.dtype == jnp.float32 and aux["attention"].dtype == jnp.float32


def test_switches_remove_parameters_and_change_output(tiny, apply_tiny):
    model, seeds_params = tiny
    params = jax.tree_util.tree_map(lambda a: a[0], seeds_params)
    x = images(2)
    reference = np.asarray(apply_tiny(params, x)[0])
    names = set(params)
    cases = dict(SWITCH_PARAMS, scale_coding=None)
    for switch, prefixes in cases.items():
        off = detector.build_model(tiny_config(**{switch: False}), NUM_CLASSES)
        off_params = abstract_params(off)
        if prefixes is None:  # Eq. 5's lateral convs live inside the scale_coding module
            removed = {k for k in params["scale_coding"] if k.startswith("lateral")}
            assert removed and not removed & set(off_params["scale_coding"])
            kept = dict(
                params,
                scale_coding={k: v for k, v in params["scale_coding"].items() if k not in removed},
            )
        else:
            removed = {k for k in names if k.startswith(prefixes)}
            assert removed, switch
            assert set(off_params) == names - removed, switch
            kept = {k: v for k, v in params.items() if k not in removed}
        assert jax.tree_util.tree_structure(kept) == jax.tree_util.tree_structure(off_params), (
            switch
        )
        raw, aux = compiled(lambda p, x, off=off: off.apply({"params": p}, x), kept, x)(kept, x)
        assert raw.shape == reference.shape
        assert not np.allclose(np.asarray(raw), reference, atol=1e-6), switch
        if switch == "spatial_attention":
            assert aux["attention"] is None


def test_all_off_is_the_baseline():
    switches = dict.fromkeys(["scale_coding", *SWITCH_PARAMS], False)
    model = detector.build_model(tiny_config(**switches), NUM_CLASSES)
    params = abstract_params(model)
    assert set(params) == {
        "backbone",
        "scale_coding",
        "neck0",
        "neck1",
        "neck2",
        "head0",
        "head1",
        "head2",
    }
    assert set(params["scale_coding"]) == {"proj0", "proj1", "proj2"}
    raw, aux = jax.eval_shape(lambda p, x: model.apply({"params": p}, x), params, images(1))
    assert raw.shape == (1, P, grid.num_channels(NUM_CLASSES)) and aux["attention"] is None


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="variant"):
        detector.build_model(tiny_config(variant="x"), NUM_CLASSES)
    with pytest.raises(ValueError, match="compute_dtype"):
        detector.build_model(tiny_config(compute_dtype="float16"), NUM_CLASSES)
    model = detector.build_model(tiny_config(), NUM_CLASSES)
    with pytest.raises(ValueError, match="multiple of 32"):
        jax.eval_shape(model.init, KEY, jax.ShapeDtypeStruct((1, 48, 48, 6), jnp.float32))


def test_model_info_summary():
    from jgrasp.model import info

    cfg = tiny_config()
    summary = info.model_summary(cfg, NUM_CLASSES, SIZE, 4, flops=False)
    model = detector.build_model(cfg, NUM_CLASSES)
    assert summary["params"] == detector.parameter_count(abstract_params(model, 4))
    assert summary["params"] == sum(summary["param_groups"].values())
    assert summary["raw_shape"] == (1, P, grid.num_channels(NUM_CLASSES))


def test_model_info_counts_the_flops_of_every_kernel_set_alike():
    """The native kernels are custom calls XLA's cost analysis does not count: the FLOPs must be
    those of the network, whichever kernels it trains with."""
    from jgrasp.model import info

    def gflops(**kernels):
        return info.model_summary(tiny_config(**kernels), NUM_CLASSES, SIZE, 4)["gflops_per_image"]

    xla = gflops(conv_impl="xla", norm_impl="xla")
    # At least the stem: a 6x6 stride-2 conv (YOLOv5's), 4 -> 8 channels on 32x32 outputs.
    assert xla > 2 * 32 * 32 * 6 * 6 * 4 * 8 / 1e9
    assert gflops() == pytest.approx(xla)  # "auto": the native kernels where they are built


def test_model_info_reads_the_input_shape_it_is_given(capsys):
    """The network's input comes from the caller, not from config.data (the data side's)."""
    import ml_collections

    from jgrasp.model import info

    config = ml_collections.ConfigDict(
        {"model": tiny_config(), "data": {"num_classes": NUM_CLASSES, "channels": "rgbd"}}
    )
    info.print_model_info(config, (SIZE, SIZE, 4))
    printed = capsys.readouterr().out
    params = detector.parameter_count(
        abstract_params(detector.build_model(config.model, NUM_CLASSES), 4)
    )
    assert f"input {SIZE}x{SIZE}x4 (rgbd)" in printed
    assert f"parameters: {params:,}" in printed
    with pytest.raises(ValueError, match="square"):
        info.print_model_info(config, (SIZE, 2 * SIZE, 4))


def test_check_params_names_the_source_and_the_mismatch():
    model = detector.build_model(tiny_config(), NUM_CLASSES)
    params = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), abstract_params(model))
    detector.check_params(model, params, (SIZE, SIZE, 6), "run/ckpt/7")  # fits: no error

    renamed = dict(params, backbone=dict(params["backbone"]))
    renamed["backbone"]["old_stem"] = renamed["backbone"].pop("stem_conv")
    with pytest.raises(
        ValueError,
        match=r"run/ckpt/7: .*missing 1: backbone/stem_conv/kernel.*"
        r"unexpected 1: backbone/old_stem/kernel",
    ):
        detector.check_params(model, renamed, (SIZE, SIZE, 6), "run/ckpt/7")
    # The same tree for 4 input channels: the stem kernel's shape differs.
    with pytest.raises(
        ValueError,
        match=r"other shape 1: backbone/stem_conv/kernel \(6, 6, 6, 8\) "
        r"\(model wants \(6, 6, 4, 8\)\)",
    ):
        detector.check_params(model, params, (SIZE, SIZE, 4), "run/ckpt/7")
