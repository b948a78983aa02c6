"""The sample dict contract and the lead's feature helpers (Eq. 2, Eq. 4)."""

import numpy as np
import pytest

from data_pipeline import features, sample


def _rgb(h=32, w=48):
    return np.zeros((h, w, 3), np.uint8)


def test_make_sample_fills_objects_for_public_data():
    g = np.array([[10, 10, 8, 4, 0.0], [30, 20, 10, 6, 1.0]], np.float32)
    s = sample.make_sample(image_id="a", source="a.png", rgb=_rgb(), depth=None, grasps=g)
    assert s["object_class"].shape == (2,) and s["adjacency"].shape == (2, 2)
    np.testing.assert_allclose(np.diag(s["adjacency"]), 1.0)
    assert s["instance_mask"][10, 10] == 1 and s["instance_mask"][20, 30] == 2
    assert s["instance_mask"][0, 47] == 0
    assert s["depth"].dtype == np.float32 and not s["depth"].any()


@pytest.mark.parametrize(
    "kwargs, msg",
    [
        (dict(rgb=np.zeros((8, 8), np.uint8)), r"\[H, W, 3\]"),
        (dict(depth=np.zeros((7, 8), np.float32)), "does not match"),
        (dict(depth=np.full((8, 8), np.nan, np.float32)), "NaN"),
        (dict(grasps=np.array([[1, 1, 0, 1, 0]], np.float32)), "degenerate"),
    ],
)
def test_bad_input_names_the_file(kwargs, msg):
    args = dict(
        image_id="x",
        source="scene_0042.png",
        rgb=np.zeros((8, 8, 3), np.uint8),
        depth=np.ones((8, 8), np.float32),
        grasps=np.array([[4, 4, 2, 1, 0]], np.float32),
    )
    args.update(kwargs)
    with pytest.raises(ValueError, match=msg) as err:
        sample.make_sample(**args)
    assert "scene_0042.png" in str(err.value)


def test_visibility_hand_worked():
    amodal = np.zeros((20, 20), bool)
    amodal[5:15, 5:15] = True
    assert features.visibility(amodal, amodal) == pytest.approx(1.0, abs=1e-6)
    assert features.visibility(np.zeros_like(amodal), amodal) == pytest.approx(0.0, abs=1e-6)
    half = amodal.copy()
    half[:, 10:] = False
    v = features.visibility(half, amodal)
    assert 0.3 < v < 0.7


def test_adjacency_eq4_hand_worked():
    a = features.adjacency_matrix(
        np.array([[0.0, 0.0], [3.0, 4.0]]), np.array([0.0, np.pi]), sigma_p=5.0, sigma_theta=1.0
    )
    # distance² 25 / σ_p² 25 -> e^-1; θ differ by π == same grasp direction -> factor 1.
    assert a[0, 1] == pytest.approx(np.exp(-1.0), rel=1e-6)
    a = features.adjacency_matrix(np.zeros((2, 2)), np.array([0.0, 0.5]), sigma_theta=0.5)
    assert a[0, 1] == pytest.approx(np.exp(-1.0), rel=1e-6)
