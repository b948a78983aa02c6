"""The head channel layout of jgrasp.core.grid: encode ∘ decode round trips, numpy and jax alike."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgrasp.core import geometry, grid
from jgrasp.model import head

C = 3


def _sigmoid(x):
    return 1.0 / (1.0 + math.exp(-x))


def _raw_for(grasp, cell, stride, cls=1, object_centre=(40.0, 12.0)):
    """The raw head vector ``[C + 9]`` that encodes ``grasp`` (px, rad) at ``cell`` of a level,
    on an object centred at ``object_centre`` (px)."""
    cx, cy, w, h, theta = grasp
    offset = grid.encode_centres(np.array([cx, cy]), np.asarray(cell, np.float64), stride)
    raw = np.full(grid.num_channels(C), np.nan)
    s = grid.head_slices(C)
    raw[s["cls"]] = np.where(np.arange(C) == cls, 4.0, -4.0)
    raw[s["obj"]] = 2.0
    raw[s["offset"]] = grid.encode_offsets(offset)
    raw[s["log_size"]] = grid.encode_sizes(np.array([w, h]), stride)
    raw[s["angle"]] = 0.7 * grid.encode_angles(theta)  # only the direction counts
    raw[s["object"]] = grid.encode_object_centres(
        np.asarray(object_centre), np.array([cx, cy]), stride
    )
    return raw


def _decode(raw, cell, stride):
    parts = grid.split_head(raw)
    centre = grid.decode_centres(grid.decode_offsets(parts["offset"]), cell, stride)
    size = grid.decode_sizes(parts["log_size"], stride)
    theta = grid.decode_angles(parts["angle"])
    object_centre = grid.decode_object_centres(centre, parts["object"], stride)
    return centre, size, theta, grid.class_scores(parts["cls"], parts["obj"]), object_centre


@pytest.mark.parametrize(
    "grasp, cell, stride",
    [
        ((21.3, 40.7, 18.0, 7.0, 0.6), (2, 5), 8),  # centre inside its cell
        ((30.0, 28.0, 90.0, 20.0, -1.2), (2, 1), 16),  # a neighbour cell: offset > 1
        ((9.5, 50.2, 12.0, 30.0, -math.pi / 2), (1, 6), 8),  # offset < 0, θ at the wrap point
    ],
)
def test_encode_then_decode_gives_the_grasp_back(grasp, cell, stride):
    raw = _raw_for(grasp, cell, stride)
    assert not np.isnan(raw).any()  # head_slices cover every channel
    low, high = _sigmoid(2.0) * _sigmoid(-4.0), _sigmoid(2.0) * _sigmoid(4.0)
    for backend in (np.asarray, jnp.asarray):  # float64 numpy, float32 jax
        cell_xy = backend(np.asarray(cell, np.float32))
        centre, size, theta, scores, object_centre = _decode(backend(raw), cell_xy, stride)
        np.testing.assert_allclose(centre, grasp[:2], rtol=1e-5)
        np.testing.assert_allclose(object_centre, [40.0, 12.0], rtol=1e-5)
        np.testing.assert_allclose(size, grasp[2:4], rtol=1e-5)
        assert geometry.angle_difference(float(theta), grasp[4]) < 1e-5
        np.testing.assert_allclose(scores, [low, high, low], rtol=1e-5)


def test_offsets_reach_the_neighbour_cells_and_no_further():
    t = np.array([-30.0, 0.0, 30.0])
    np.testing.assert_allclose(grid.decode_offsets(t), [-0.5, 0.5, 1.5], atol=1e-6)
    np.testing.assert_allclose(
        grid.decode_offsets(grid.encode_offsets(np.array([-0.4, 0.2, 1.4]))),
        [-0.4, 0.2, 1.4],
        atol=1e-12,
    )


def test_jitted_batched_decoding_matches_numpy():
    rng = np.random.default_rng(0)
    table = grid.location_table(64)
    cell = np.stack([table["gx"], table["gy"]], -1)
    stride = table["stride"][:, None]
    raw = rng.normal(scale=2.0, size=(2, len(cell), grid.num_channels(C))).astype(np.float32)
    expected = _decode(raw, cell, stride)
    got = jax.jit(lambda r: _decode(r, jnp.asarray(cell), jnp.asarray(stride)))(jnp.asarray(raw))
    p = len(cell)
    assert [g.shape for g in got] == [(2, p, 2), (2, p, 2), (2, p), (2, p, C), (2, p, 2)]
    for g, e in zip(got, expected, strict=True):
        np.testing.assert_allclose(np.asarray(g), e, rtol=2e-5, atol=2e-5)


def test_split_head_reads_the_layout_the_head_initialises():
    bias = np.asarray(head.head_bias(C, obj_prior=0.01, log_size_init=math.log(4.0)))
    parts = grid.split_head(bias)
    np.testing.assert_allclose(parts["obj"], math.log(0.01 / 0.99), rtol=1e-6)
    np.testing.assert_allclose(grid.decode_sizes(parts["log_size"]), [4.0, 4.0], rtol=1e-6)
    np.testing.assert_array_equal(parts["offset"], 0.0)  # the cell centre
    np.testing.assert_allclose(grid.decode_offsets(parts["offset"]), 0.5)
    np.testing.assert_array_equal(parts["object"], 0.0)  # object centre = grasp centre
    assert parts["cls"].shape == (C,) and parts["angle"].shape == (2,)


def test_split_head_rejects_too_few_channels():
    with pytest.raises(ValueError, match="9 channels, expected C"):
        grid.split_head(np.zeros((4, 9)))


def test_decode_sizes_clips_before_exp():
    big = np.array([50.0, -50.0])
    np.testing.assert_allclose(grid.decode_sizes(big, 8.0, clip=10.0), 8.0 * np.exp([10.0, -10.0]))
    assert np.isfinite(np.asarray(grid.decode_sizes(jnp.asarray(big), clip=10.0))).all()
