"""Label-consistent augmentation and letterboxing (data_pipeline.augment): hand-worked cases."""

import ml_collections
import numpy as np
import pytest

from data_pipeline import augment
from data_pipeline import config as data_config
from data_pipeline.sample import rasterize_grasps
from jgrasp.core import geometry


def _close_grasps(a, b, atol=1e-4):
    a, b = np.asarray(a, np.float64).reshape(-1, 5), np.asarray(b, np.float64).reshape(-1, 5)
    np.testing.assert_allclose(a[:, :4], b[:, :4], atol=atol)
    np.testing.assert_allclose(geometry.angle_difference(a[:, 4], b[:, 4]), 0.0, atol=atol)


def test_quarter_turn_maps_known_rectangle():
    # 100x100 image, centre (50, 50). +90° (x towards y: clockwise on screen) sends the
    # offset (20, 0) to (0, 20) and the closing direction +x to +y (θ = π/2 ≡ −π/2).
    affine = augment.augmentation_affine(100, 100, angle=np.pi / 2)
    out = geometry.transform_grasps([[70.0, 50.0, 20.0, 10.0, 0.0]], affine)
    _close_grasps(out, [[50.0, 70.0, 20.0, 10.0, -np.pi / 2]])
    assert -np.pi / 2 <= out[0, 4] < np.pi / 2


def test_horizontal_flip_mirrors_centre_and_negates_angle():
    affine = augment.augmentation_affine(80, 100, hflip=True)
    out = geometry.transform_grasps([[30.0, 40.0, 20.0, 10.0, 0.3]], affine)
    _close_grasps(out, [[70.0, 40.0, 20.0, 10.0, -0.3]])


def test_vertical_flip_negates_angle():
    affine = augment.augmentation_affine(80, 100, vflip=True)
    out = geometry.transform_grasps([[30.0, 20.0, 20.0, 10.0, 0.3]], affine)
    _close_grasps(out, [[30.0, 60.0, 20.0, 10.0, -0.3]])


def test_zoom_scales_sizes_about_the_centre():
    affine = augment.augmentation_affine(100, 100, scale=2.0, shift=(5.0, -5.0))
    out = geometry.transform_grasps([[60.0, 50.0, 20.0, 10.0, 0.2]], affine)
    _close_grasps(out, [[75.0, 45.0, 40.0, 20.0, 0.2]])


@pytest.mark.parametrize("angle_deg,hflip", [(37.0, False), (-121.0, True), (90.0, False)])
def test_painted_rectangle_stays_under_its_transformed_grasp(angle_deg, hflip):
    h, w, size = 96, 128, 96
    grasp = np.array([[50.0, 40.0, 36.0, 14.0, 0.4]], np.float32)
    painted = rasterize_grasps(grasp, h, w)
    affine = augment.compose(
        augment.letterbox_affine(h, w, size)[0],
        augment.augmentation_affine(
            h, w, angle=np.deg2rad(angle_deg), scale=1.1, hflip=hflip, shift=(4.0, -3.0)
        ),
    )
    warped = augment.warp_mask(painted, affine, size) > 0
    moved, keep = augment.transform_labels(grasp, affine, size)
    assert keep.all()
    label = rasterize_grasps(moved, size, size) > 0
    inter = (warped & label).sum()
    assert inter / warped.sum() > 0.9  # painted pixels are under the label ...
    assert inter / (warped | label).sum() > 0.8  # ... and the label is not much bigger
    # The same holds for the bilinear image warp.
    image = augment.warp_image(painted.astype(np.float32)[..., None], affine, size)[..., 0] > 0.5
    assert (image & label).sum() / image.sum() > 0.9


def test_grasps_whose_centre_leaves_the_input_are_dropped():
    affine = np.array([[1.0, 0.0, 30.0], [0.0, 1.0, 0.0]])
    _, keep = augment.transform_labels([[10.0, 10.0, 4, 4, 0], [40.0, 10.0, 4, 4, 0]], affine, 64)
    np.testing.assert_array_equal(keep, [True, False])


def test_crop_window_hand_worked():
    # Points (10, 10) and (50, 30): box centre (30, 20); a 32 px window starts at (14, 4).
    assert augment.crop_window([[10, 10], [50, 30], [150, 5]], 100, 32, [0, 0]) == (
        14.0,
        4.0,
    )  # (150, 5) is outside
    assert augment.crop_window([[10, 10], [50, 30]], 100, 32, [3.4, -2.6]) == (
        17.0,
        1.0,
    )  # shifted, rounded
    assert augment.crop_window([[95, 2]], 100, 32, [0, 0]) == (
        68.0,
        0.0,
    )  # clamped inside the frame
    assert augment.crop_window(np.zeros((0, 2)), 100, 32, [0, 0]) == (
        34.0,
        34.0,
    )  # no points: frame centre
    assert augment.crop_window([[50, 50]], 64, 64, [9, -9]) == (
        0.0,
        0.0,
    )  # crop = frame: no freedom


def test_letterbox_hand_worked_and_round_trip():
    # 160x120 into 64: scale 0.4, content 64x48, pad_y = 8.
    affine, letterbox = augment.letterbox_affine(120, 160, 64)
    np.testing.assert_allclose(letterbox, [0.4, 0.0, 8.0])
    np.testing.assert_allclose(
        augment.apply_to_points(affine, [[80.0, 60.0], [0.0, 0.0]]), [[32, 32], [0, 8]]
    )
    pts = np.array([[3.0, 7.0], [159.0, 119.0], [80.5, 12.25]])
    back = augment.unletterbox_points(augment.apply_to_points(affine, pts), letterbox)
    np.testing.assert_allclose(back, pts, atol=1e-5)
    g = np.array([[40.0, 30.0, 20.0, 10.0, -0.7]], np.float32)
    _close_grasps(augment.unletterbox_grasps(geometry.transform_grasps(g, affine), letterbox), g)


def test_letterbox_pixels_land_where_the_affine_says():
    # A bright pixel block at original rows 60..69, cols 100..109 of a 120x160 image,
    # letterboxed to 64 (scale 0.4, pad_y 8) covers input cols 40..44, rows 32..36.
    img = np.zeros((120, 160, 1), np.float32)
    img[60:70, 100:110] = 1.0
    out = augment.warp_image(img, augment.letterbox_affine(120, 160, 64)[0], 64)[..., 0]
    assert out[33:35, 41:43].min() > 0.99
    assert out[:8].max() == 0.0 and out[56:].max() == 0.0  # padding rows
    np.testing.assert_allclose(out.sum(), 100 * 0.4**2, rtol=0.05)  # area-averaged: mass is kept


def test_integer_translation_is_an_exact_shift():
    img = np.random.default_rng(0).uniform(size=(20, 30, 6)).astype(np.float32)
    out = augment.warp_image(img, [[1.0, 0.0, 3.0], [0.0, 1.0, 2.0]], 32)
    np.testing.assert_allclose(out[2:22, 3:33][:, :29], img[:, :29], atol=1e-6)
    assert out[:2].max() == 0.0


def test_padding_value_reaches_every_channel():
    img = np.ones((8, 8, 6), np.float32)
    out = augment.warp_image(img, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], 16, pad_value=-1.0)
    np.testing.assert_array_equal(out[-1, -1], -np.ones(6))  # borderValue alone stops at 4 channels
    np.testing.assert_array_equal(out[3, 3], np.ones(6))


def test_draw_augmentation_with_zero_probabilities_is_identity():
    cfg = ml_collections.ConfigDict(data_config.default().augment.to_dict())
    for k in (
        "rotation_prob",
        "hflip_prob",
        "vflip_prob",
        "scale_prob",
        "photometric_prob",
        "depth_noise_prob",
    ):
        cfg[k] = 0.0
    aug = augment.draw_augmentation(np.random.default_rng(3), cfg, 40, 50)
    assert aug == augment.Augmentation()
    np.testing.assert_allclose(aug.affine(40, 50), [[1, 0, 0], [0, 1, 0]], atol=1e-12)


def test_draw_augmentation_respects_ranges():
    cfg = data_config.default().augment
    rng = np.random.default_rng(0)
    draws = [augment.draw_augmentation(rng, cfg, 100, 200) for _ in range(200)]
    angles = np.array([d.angle for d in draws])
    assert np.abs(angles).max() <= np.pi and angles.std() > 1.0  # any angle
    scales = np.array([d.scale for d in draws])
    assert scales.min() >= 0.75 and scales.max() <= 1.25
    assert 0.3 < np.mean([d.hflip for d in draws]) < 0.7


def test_colour_jitter_identity_and_effect():
    rgb = np.random.default_rng(0).integers(0, 256, size=(10, 12, 3)).astype(np.uint8)
    np.testing.assert_array_equal(augment.jitter_colour(rgb, augment.Augmentation()), rgb)
    brighter = augment.jitter_colour(rgb, augment.Augmentation(brightness=0.1))
    assert brighter.dtype == np.uint8 and brighter.astype(int).sum() > rgb.astype(int).sum()
    grey = augment.jitter_colour(rgb, augment.Augmentation(saturation=0.0))
    assert np.abs(grey.astype(int) - grey[..., :1].astype(int)).max() <= 1  # saturation 0 = grey


def test_depth_noise_keeps_holes_and_is_small():
    depth = np.full((50, 50), 0.8, np.float32)
    depth[:5] = 0.0
    out = augment.noisy_depth(
        depth,
        augment.Augmentation(depth_noise_std=0.002, depth_dropout=0.1),
        np.random.default_rng(0),
    )
    assert (out[:5] == 0).all()
    valid = out[5:] > 0
    assert 0.85 < valid.mean() < 0.95  # ~10 % dropped
    assert abs(float(out[5:][valid].std()) - 0.002) < 3e-4


@pytest.mark.parametrize("channels", [1, 3, 6])
def test_strong_downscale_area_averages(channels):
    # A 1-px checkerboard shrunk 4x must come out flat grey (bilinear alone would alias).
    board = (np.indices((64, 64)).sum(0) % 2).astype(np.float32)
    img = np.repeat(board[..., None], channels, axis=-1)
    out = augment.warp_image(img, [[0.25, 0.0, 0.0], [0.0, 0.25, 0.0]], 16)
    assert out.shape == (16, 16, channels)
    np.testing.assert_allclose(out, 0.5, atol=1e-5)
    as_u8 = augment.warp_image(
        (img * 255).astype(np.uint8), [[0.25, 0.0, 0.0], [0.0, 0.25, 0.0]], 16
    )
    assert as_u8.dtype == np.uint8 and np.abs(as_u8.astype(int) - 128).max() <= 1


def test_colour_jitter_matches_the_three_step_definition():
    rgb = np.random.default_rng(1).integers(0, 256, size=(9, 7, 3)).astype(np.uint8)
    aug = augment.Augmentation(brightness=0.05, contrast=1.2, saturation=0.7)
    x = rgb / 255.0
    grey = (x @ [0.299, 0.587, 0.114])[..., None]
    x1 = grey + 0.7 * (x - grey)
    x3 = x1.mean() + 1.2 * (x1 - x1.mean()) + 0.05
    expected = np.clip(np.round(x3 * 255), 0, 255)
    assert np.abs(augment.jitter_colour(rgb, aug).astype(int) - expected).max() <= 1
