"""The flat training layout of the parameters: round trips, groups, replica axes, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgrasp.train.layout import DECAY, NO_DECAY, ParamLayout
from tests.helpers import train_standin as ts


def _tree(rng, lead=()):
    return {
        "conv": {
            "kernel": rng.normal(size=(*lead, 3, 3, 2, 4)).astype(np.float32),
            "bias": rng.normal(size=(*lead, 4)).astype(np.float32),
        },
        "norm": {"scale": rng.normal(size=(*lead, 4)).astype(np.float32)},
        "dense": {"kernel": rng.normal(size=(*lead, 4, 5)).astype(np.float32)},
        "gain": rng.normal(size=lead).astype(np.float32),  # a scalar parameter
    }


def test_groups_and_sizes_put_kernels_in_decay():
    rng = np.random.default_rng(0)
    layout = ParamLayout.from_tree(_tree(rng))
    assert layout.sizes == {DECAY: 3 * 3 * 2 * 4 + 4 * 5, NO_DECAY: 4 + 4 + 1}
    flat = layout.ravel(_tree(rng))
    assert set(flat) == {DECAY, NO_DECAY}
    assert flat[DECAY].shape == (92,) and flat[NO_DECAY].shape == (9,)


@pytest.mark.parametrize("lead", [(), (3,)])
def test_round_trip_is_exact_numpy_and_jax(lead):
    rng = np.random.default_rng(1)
    layout = ParamLayout.from_tree(_tree(rng))
    tree = _tree(rng, lead)
    flat = layout.ravel(tree)
    assert all(isinstance(v, np.ndarray) for v in flat.values())  # host stays numpy
    assert flat[DECAY].shape == (*lead, 92)
    back = layout.unravel(flat)
    assert jax.tree.structure(back) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(back), jax.tree.leaves(tree), strict=True):
        assert isinstance(a, np.ndarray)
        np.testing.assert_array_equal(a, b)
    jback = jax.jit(lambda f: layout.unravel(f))(jax.tree.map(jnp.asarray, flat))
    for a, b in zip(jax.tree.leaves(jback), jax.tree.leaves(tree), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
    # A replica slice of the flat state is the flat state of that replica's tree.
    if lead:
        one = layout.ravel(jax.tree.map(lambda x: x[1], tree))
        np.testing.assert_array_equal(one[DECAY], flat[DECAY][1])


def test_gradient_through_unravel_is_the_raveled_tree_gradient():
    rng = np.random.default_rng(2)
    tree = jax.tree.map(jnp.asarray, _tree(rng))
    layout = ParamLayout.from_tree(tree)

    def loss(t):
        return (
            jnp.sum(t["conv"]["kernel"] ** 2)
            + jnp.sum(jnp.sin(t["conv"]["bias"]) * t["norm"]["scale"])
            + jnp.sum(t["dense"]["kernel"]) * t["gain"]
        )

    flat_grad = jax.grad(lambda f: loss(layout.unravel(f)))(layout.ravel(tree))
    tree_grad = layout.ravel(jax.grad(loss)(tree))
    for g in (DECAY, NO_DECAY):
        np.testing.assert_allclose(flat_grad[g], tree_grad[g], rtol=1e-6)


def test_of_model_matches_init_and_state_round_trip():
    from jgrasp.train import state as st

    model = ts.TinyDetector()
    layout = ParamLayout.of_model(model, (ts.SIZE, ts.SIZE, 3))
    params = model.init(jax.random.key(0), jnp.zeros((1, ts.SIZE, ts.SIZE, 3)))["params"]
    assert jax.tree.structure(layout.unravel(layout.ravel(params))) == jax.tree.structure(params)
    state = jax.device_get(
        st.create_train_state(
            model,
            st.make_optimizer(ts.optim_cfg(), 10),
            jax.random.key(0),
            (ts.SIZE, ts.SIZE, 3),
            ts.loss_cfg(),
            ema=True,
        )
    )
    tree_state = layout.tree_state(state)
    assert jax.tree.structure(tree_state.params) == jax.tree.structure(params)
    again = layout.flat_state(tree_state)
    for a, b in zip(jax.tree.leaves(again), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(a, b)


def test_bad_trees_are_clear_errors():
    rng = np.random.default_rng(3)
    tree = _tree(rng)
    mixed = {**tree, "gain": np.float16(1.0) * np.ones((), np.float16)}
    with pytest.raises(ValueError, match="share one dtype"):
        ParamLayout.from_tree(mixed)
    layout = ParamLayout.from_tree(tree)
    wrong = {**tree, "dense": {"kernel": np.zeros((5, 4), np.float32)}}
    with pytest.raises(ValueError, match=r"does not end in the layout's \(4, 5\)"):
        layout.ravel(wrong)
