"""Eq. 1 input channels (features.input_channels, edge_map, grasp_prior_map) and their ranges."""

import numpy as np
import pytest

from data_pipeline import config as data_config
from data_pipeline import features
from data_pipeline.formats import native


def _scene(h=48, w=64):
    rgb = np.full((h, w, 3), 80, np.uint8)
    rgb[10:30, 20:40] = 220
    depth = np.full((h, w), 0.8, np.float32)
    depth[10:30, 20:40] = 0.75  # a 5 cm box on the table
    depth[0, :5] = 0.0  # holes
    return rgb, depth


@pytest.mark.parametrize("channels,count", [("rgb", 3), ("rgbd", 4), ("full", 6)])
def test_channel_sets_shape_and_range(channels, count):
    cfg = data_config.default()
    cfg.channels = channels
    rgb, depth = _scene()
    s = features.input_channels(rgb, depth, cfg, np.ones((64, 64), np.float32))
    assert s.shape == (48, 64, count) and s.dtype == np.float32
    assert data_config.num_input_channels(channels) == count
    np.testing.assert_allclose(s[15, 25, :3], 220 / 255, atol=1e-6)  # RGB / 255
    assert s[..., :3].min() >= 0 and s[..., :3].max() <= 1
    if count >= 4:
        d = s[..., 3]
        assert d[0, 0] == 0.0  # hole -> 0
        np.testing.assert_allclose(d[40, 50], 0.0, atol=1e-6)  # the table is the median
        np.testing.assert_allclose(d[15, 25], -0.05 / 0.1, atol=1e-5)  # 5 cm nearer, 0.1 m per unit
    if count == 6:
        edge, prior = s[..., 4], s[..., 5]
        assert 0 <= edge.min() and edge.max() <= 1
        assert (
            edge[10, 30] > 0.5 and edge[20, 30] < 0.05 and edge[40, 5] < 0.05
        )  # box border vs flat
        assert 0 <= prior.min() and prior.max() <= 1
        assert prior[20, 30] > prior[40, 5]  # raised material is more graspable than the table


def test_unknown_channel_set_is_rejected():
    with pytest.raises(ValueError, match="channels"):
        data_config.num_input_channels("rgbx")


def test_normalised_depth_is_relative_and_clipped():
    depth = np.array([[0.0, 1.0, 1.2], [1.0, 1.0, 9.0]], np.float32)
    d = features.normalised_depth(depth, scale=0.1, clip=5.0)
    np.testing.assert_allclose(d, [[0.0, 0.0, 2.0], [0.0, 0.0, 5.0]], atol=1e-5)
    assert (features.normalised_depth(np.zeros((3, 3), np.float32), 0.1, 5.0) == 0).all()


def test_edge_map_ignores_depth_holes():
    rgb = np.full((32, 32, 3), 100, np.uint8)
    depth = np.full((32, 32), 0.8, np.float32)
    depth[10:14, 10:14] = 0.0
    assert features.edge_map(rgb, depth).max() < 0.05


def test_grasp_prior_map_uses_the_dataset_prior():
    prior = np.zeros((8, 8), np.float32)
    prior[:, :4] = 1.0  # successful grasps only in the left half
    depth = np.full((16, 16), 0.8, np.float32)
    m = features.grasp_prior_map(prior, depth, 16, 16)
    assert m.shape == (16, 16) and m[8, 2] > m[8, 13]


def test_uniform_prior_when_the_dataset_has_none(tmp_path):
    path = str(tmp_path / native.GRASP_PRIOR_FILE)
    prior = features.load_grasp_prior(path)
    assert prior.shape == (64, 64) and (prior == 1).all()
    np.save(path, np.full((4, 4), 0.5, np.float32))
    np.testing.assert_array_equal(features.load_grasp_prior(path), np.full((4, 4), 0.5))


def test_corrupt_prior_file_is_named(tmp_path):
    (tmp_path / "grasp_prior.npy").write_bytes(b"not a numpy file")
    with pytest.raises(ValueError, match="grasp_prior.npy"):
        features.load_grasp_prior(str(tmp_path / native.GRASP_PRIOR_FILE))


def test_grasp_prior_sees_parts_not_a_tilted_table():
    # A tilted camera sees the table as a 10 cm depth ramp; a 3 cm block stands on it.
    # (A single "90th percentile" support depth would call the near half of the table raised.)
    h, w = 60, 80
    depth = np.tile(np.linspace(0.70, 0.80, w, dtype=np.float32), (h, 1))
    depth[20:40, 50:65] -= 0.03
    m = features.grasp_prior_map(np.zeros((8, 8), np.float32), depth, h, w)  # geometry term only
    assert m[30, 57] > 0.4  # the block
    assert m[50, 5] < 0.05 and m[5, 75] < 0.05  # near and far ends of the table
    support = features.support_surface(depth)
    np.testing.assert_allclose(support[30, 57], 0.70 + 0.10 * 57 / (w - 1), atol=1e-4)
    assert features.support_surface(np.zeros((4, 4), np.float32)) is None


@pytest.mark.parametrize("n", [1, 2, 7, 100, 320 * 320])
@pytest.mark.parametrize("q", [0.0, 50.0, 99.0, 100.0])
def test_percentile_matches_numpy(n, q):
    x = np.random.default_rng(n).standard_normal(n).astype(np.float32) ** 2
    np.testing.assert_allclose(features.percentile(x, q), np.percentile(x, q), rtol=1e-6)


def test_fill_holes_takes_the_nearest_valid_depth():
    depth = np.zeros((5, 8), np.float32)
    depth[:, :3] = 0.5  # left: near
    depth[:, 6:] = 0.9  # right: far; columns 3-5 are a hole
    filled = features.fill_holes(depth)
    np.testing.assert_array_equal(filled[:, :4], np.float32(0.5))  # column 3 is nearest the left
    np.testing.assert_array_equal(filled[:, 5:], np.float32(0.9))  # column 5 is nearest the right
    assert (filled[:, 4] == np.float32(0.5)).all() or (
        filled[:, 4] == np.float32(0.9)
    ).all()  # a tie, either side
    np.testing.assert_array_equal(features.fill_holes(depth[:, :3]), depth[:, :3])  # no holes
    assert (features.fill_holes(np.zeros((3, 3), np.float32)) == 0).all()  # nothing to fill from


def test_depth_step_across_a_hole_stays_one_edge():
    rgb = np.full((32, 32, 3), 100, np.uint8)
    depth = np.full((32, 32), 0.8, np.float32)
    depth[:, 16:] = 0.7  # a 10 cm step at column 16
    depth[:, 13:19] = 0.0  # with a hole over it
    edge = features.edge_map(rgb, depth)
    assert edge[16, 15:17].max() == 1.0  # the step, at the hole's middle
    assert edge[16, :12].max() < 0.05 and edge[16, 20:].max() < 0.05  # flat on either side


def test_support_surface_ignores_objects_and_fits_the_plane():
    h, w = 240, 320
    yy, xx = np.mgrid[0:h, 0:w]
    depth = (0.6 + 0.0004 * xx + 0.0002 * yy).astype(np.float32)
    depth[50:120, 40:200] -= 0.05  # a large box in front of the table
    depth[::9, ::7] = 0.0  # holes
    support = features.support_surface(depth)
    np.testing.assert_allclose(support, 0.6 + 0.0004 * xx + 0.0002 * yy, atol=1e-5)


def test_support_surface_of_collinear_points_is_finite():
    depth = np.zeros((16, 16), np.float32)
    depth[5, :] = np.linspace(0.5, 0.6, 16)  # one valid row: the plane's y slope is free
    support = features.support_surface(depth, max_points=1024)
    assert np.isfinite(support).all()
    np.testing.assert_allclose(support[5], depth[5], atol=1e-5)
