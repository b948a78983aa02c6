"""jgrasp.ops.pool: the slice-based max-pool against flax's ``nn.max_pool`` (values, gradients)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgrasp.ops.pool import max_pool_same


def _flax_pool(x, window):
    return nn.max_pool(x, window_shape=(window, window), strides=(1, 1), padding="SAME")


@pytest.mark.parametrize("window", [3, 4, 5])
def test_values_match_flax_max_pool(window):
    x = jax.random.normal(jax.random.key(0), (2, 7, 6, 3))
    np.testing.assert_array_equal(max_pool_same(x, window), _flax_pool(x, window))


def test_hand_worked_case():
    # One channel, 3x3 image, 3x3 window: each output is the max of the clipped neighbourhood.
    x = jnp.array([[1.0, 5.0, 2.0], [0.0, -1.0, 3.0], [4.0, 0.0, -2.0]]).reshape(1, 3, 3, 1)
    want = np.array([[5.0, 5.0, 5.0], [5.0, 5.0, 5.0], [4.0, 4.0, 3.0]])
    np.testing.assert_array_equal(max_pool_same(x, 3)[0, ..., 0], want)


def test_gradient_of_chained_pools_matches_flax():
    # SPPF's three chained pools: the second and third see plateaus of equal values (ties),
    # where the two gradients split differently but reach the same input positions.
    x = jax.random.normal(jax.random.key(1), (2, 10, 10, 4))
    w = jax.random.normal(jax.random.key(2), (16, 5))

    def loss(pool):
        def f(x):
            pools = [x]
            for _ in range(3):
                pools.append(pool(pools[-1], 5))
            return jnp.sum(jnp.tanh(jnp.concatenate(pools, axis=-1) @ w))

        return f

    ours = jax.grad(loss(max_pool_same))(x)
    theirs = jax.grad(loss(_flax_pool))(x)
    assert float(jnp.sum(jnp.abs(theirs))) > 0
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-5)


def test_bfloat16_values_match_flax_max_pool():
    x = jax.random.normal(jax.random.key(3), (1, 6, 6, 2)).astype(jnp.bfloat16)
    np.testing.assert_array_equal(max_pool_same(x, 5), _flax_pool(x, 5))


@pytest.mark.parametrize("window", [3, 4])
def test_gradient_matches_flax_without_ties(window):
    x = jax.random.normal(jax.random.key(4), (2, 7, 6, 3))
    w = jax.random.normal(jax.random.key(5), x.shape)

    def loss(pool):
        return lambda x: jnp.sum(pool(x, window) * w)

    np.testing.assert_allclose(
        jax.grad(loss(max_pool_same))(x), jax.grad(loss(_flax_pool))(x), rtol=1e-6, atol=1e-6
    )


def test_ties_in_the_input_split_the_gradient_and_keep_its_sum():
    # A constant image: every window's max is a tie. flax gives each output's gradient to one
    # position, the slices share it; both hand on the same total.
    x = jnp.ones((1, 4, 4, 1))
    ours = jax.grad(lambda x: jnp.sum(max_pool_same(x, 3)))(x)
    theirs = jax.grad(lambda x: jnp.sum(_flax_pool(x, 3)))(x)
    assert float(jnp.sum(ours)) == pytest.approx(16.0) == float(jnp.sum(theirs))
    assert int(jnp.sum(theirs > 0)) < int(jnp.sum(ours > 0))


def test_rejects_other_ranks():
    with pytest.raises(ValueError, match="B, H, W, C"):
        max_pool_same(jnp.zeros((3, 3)), 3)
