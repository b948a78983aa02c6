"""Angle bins (``config.model.angle_bins``): labels, mode decoder, head, loss term and export.

The point of the bins is that two valid closing directions decode to one of them, where the
regressed ``(sin 2θ, cos 2θ)`` learns a mean of the two; the bimodal case below checks exactly that.
"""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import onnxruntime as ort
import pytest

from jgrasp.core import geometry, grid
from jgrasp.model import config as model_config
from jgrasp.model import detector
from jgrasp.train import losses
from tests.test_model import NUM_CLASSES, SIZE, compiled, images, random_params, tiny_config

K = 36
BIN_DEG = 180.0 / K


def _deg(vec):
    return np.rad2deg(grid.decode_angles(np.asarray(vec, np.float64)))


def _angle_error_deg(a_deg, b_deg):
    return np.rad2deg(geometry.angle_difference(np.deg2rad(a_deg), np.deg2rad(b_deg)))


def test_labels_sum_to_one_peak_at_the_target_bin_and_are_pi_periodic():
    theta = np.deg2rad(np.array([0.0, 7.0, 44.0, -89.0, 89.0]))
    q = grid.encode_angle_bins(grid.encode_angles(theta), K, 1.0)
    np.testing.assert_allclose(q.sum(-1), 1.0, rtol=1e-6)
    # Bin k is centred on θ = k · 180°/K (mod 180°).
    expected = np.round(np.mod(np.rad2deg(theta), 180.0) / BIN_DEG).astype(int) % K
    np.testing.assert_array_equal(q.argmax(-1), expected)
    # θ and θ + π are the same grasp, and the vector's scale does not matter.
    flipped = grid.encode_angle_bins(3.0 * grid.encode_angles(theta + np.pi), K, 1.0)
    np.testing.assert_allclose(flipped, q, atol=1e-6)
    # −89° and 89° are 2° apart: their labels overlap across the wrap.
    assert float(np.minimum(q[3], q[4]).sum()) > 0.5
    # A wider σ spreads the label.
    wide = grid.encode_angle_bins(grid.encode_angles(theta), K, 3.0)
    assert np.all(wide.max(-1) < q.max(-1))


@pytest.mark.parametrize("theta_deg", [-90.0, -61.3, -2.4, 0.0, 13.7, 45.0, 88.9])
def test_the_label_decodes_to_its_angle(theta_deg):
    q = grid.encode_angle_bins(grid.encode_angles(np.deg2rad(theta_deg)), K, 1.0)
    got = _deg(grid.decode_angle_bins(np.log(q)))
    # The window's mean of a symmetric label: within a few tenths of a degree of the angle.
    assert _angle_error_deg(got, theta_deg) < 0.5


def test_two_modes_decode_to_the_stronger_one_not_their_mean():
    a, b = 20.0, 80.0  # two closing directions 60° apart, the first a little more likely
    q = 0.55 * grid.encode_angle_bins(grid.encode_angles(np.deg2rad(a)), K, 1.0)
    q += 0.45 * grid.encode_angle_bins(grid.encode_angles(np.deg2rad(b)), K, 1.0)
    got = _deg(grid.decode_angle_bins(np.log(q)))
    assert _angle_error_deg(got, a) < 1.0
    # What a regressed vector trained on the same targets converges to: their weighted mean, at
    # 45°, 25° and 35° from the two directions.
    mean = 0.55 * grid.encode_angles(np.deg2rad(a)) + 0.45 * grid.encode_angles(np.deg2rad(b))
    assert min(_angle_error_deg(_deg(mean), a), _angle_error_deg(_deg(mean), b)) > 20.0


def test_decoding_is_the_same_in_numpy_and_jax_and_fold_touches_only_the_angle():
    rng = np.random.default_rng(0)
    logits = rng.normal(0.0, 2.0, (2, 7, K)).astype(np.float32)
    np.testing.assert_allclose(
        np.asarray(jax.jit(grid.decode_angle_bins)(jnp.asarray(logits))),
        grid.decode_angle_bins(logits),
        rtol=1e-5,
        atol=1e-6,
    )
    raw = rng.normal(size=(2, 7, grid.num_channels(NUM_CLASSES))).astype(np.float32)
    folded = grid.fold_angle_bins(raw, logits)
    a = grid.head_slices(NUM_CLASSES)["angle"]
    keep = np.ones(raw.shape[-1], bool)
    keep[a] = False
    np.testing.assert_array_equal(folded[..., keep], raw[..., keep])
    np.testing.assert_allclose(folded[..., a], grid.decode_angle_bins(logits), rtol=1e-6)


@pytest.fixture(scope="module")
def binned():
    """The tiny model with 8 angle bins, random parameters, and its compiled forward."""
    model = detector.build_model(tiny_config(angle_bins=8), NUM_CLASSES)
    params = random_params(model)
    return model, params, compiled(lambda p, x: model.apply({"params": p}, x), params, images(2))


def test_the_head_gives_bin_logits_and_inference_reads_their_mode(binned):
    model, params, apply = binned
    raw, aux = apply(params, images(2))
    p = grid.num_locations(SIZE)
    assert raw.shape == (2, p, grid.num_channels(NUM_CLASSES))
    assert aux["angle_logits"].shape == (2, p, 8) and aux["angle_logits"].dtype == jnp.float32
    assert {"angle_bins0", "angle_bins1", "angle_bins2"} <= set(params)
    folded = np.asarray(detector.inference_raw(model, params, images(2)))
    np.testing.assert_allclose(
        folded, grid.fold_angle_bins(np.asarray(raw), np.asarray(aux["angle_logits"])), atol=1e-5
    )
    # The regressed and the binned angles are different outputs of the random network.
    a = grid.head_slices(NUM_CLASSES)["angle"]
    assert not np.allclose(folded[..., a], np.asarray(raw)[..., a])


def test_evaluation_decodes_the_angles_of_the_bins(binned):
    from jgrasp.eval import config as eval_config
    from jgrasp.eval import decode as decode_lib
    from jgrasp.eval import run as eval_run

    model, params, _ = binned
    eval_cfg = eval_config.default()
    predict = eval_run.make_predict_fn(model, eval_cfg, SIZE, NUM_CLASSES)
    got = predict(params, images(2))
    want = decode_lib.decode(
        detector.inference_raw(model, params, images(2)),
        image_size=SIZE,
        num_classes=NUM_CLASSES,
        top_k=int(eval_cfg.top_k),
        per_class=bool(eval_cfg.per_class_scores),
    )
    np.testing.assert_allclose(np.asarray(got["grasps"]), np.asarray(want["grasps"]), atol=1e-4)


def test_without_bins_inference_is_the_head_output():
    model = detector.build_model(tiny_config(), NUM_CLASSES)
    params = random_params(model)
    raw, aux = model.apply({"params": params}, images(1))
    assert "angle_logits" not in aux and not any(k.startswith("angle_bins") for k in params)
    np.testing.assert_array_equal(
        np.asarray(detector.inference_raw(model, params, images(1))), np.asarray(raw)
    )


P = grid.num_locations(SIZE)


def _loss_case(logits_fn, weight=1.0):
    """One image whose first 3 locations are positives (targets at 10°, 50°, −70°), the rest
    negatives."""
    p = P
    theta = np.zeros(p)
    theta[:3] = np.deg2rad([10.0, 50.0, -70.0])
    obj = np.zeros((1, p), np.float32)
    obj[0, :3] = 1.0
    weight_t = np.zeros((1, p), np.float32)
    weight_t[0, :3] = [1.0, 0.5, 1.0]
    targets = {
        "obj": obj,
        "cls": np.zeros((1, p), np.int32),
        "box": np.zeros((1, p, 4), np.float32),
        "angle": grid.encode_angles(theta)[None].astype(np.float32),
        "weight": weight_t,
        "att": np.zeros((1, p), np.float32),
    }
    raw = np.zeros((1, p, grid.num_channels(NUM_CLASSES)), np.float32)
    aux = {"attention": None, "angle_logits": jnp.asarray(logits_fn(targets["angle"]))}
    cfg = model_config.loss_default()
    cfg.attention_loss = False
    cfg.angle_bin_weight = weight
    fn = jax.jit(losses.total_loss, static_argnums=3)
    return targets, fn(jnp.asarray(raw), aux, targets, ml_collections.FrozenConfigDict(cfg))


def _log(q):
    return np.log(np.maximum(q, 1e-30))


def test_bin_loss_is_the_label_entropy_at_the_label_and_grows_away_from_it():
    def labels(vec):
        return grid.encode_angle_bins(vec, K, 1.0)

    targets, (loss, terms) = _loss_case(lambda v: _log(labels(v)))
    q = labels(targets["angle"])[0]
    entropy = -(q * _log(q)).sum(-1)
    w = targets["weight"][0]
    assert float(terms["angle_bins"]) == pytest.approx(float((w * entropy).sum() / 3.0), rel=1e-4)

    # The same label one bin (5°) off: higher; three bins off: higher still.
    def shifted(deg):
        off = grid.encode_angles(grid.decode_angles(targets["angle"]) + np.deg2rad(deg))
        return float(_loss_case(lambda v: _log(labels(off)))[1][1]["angle_bins"])

    assert float(terms["angle_bins"]) < shifted(5.0) < shifted(15.0)
    # The uniform start costs log K per positive.
    _, (_, uniform) = _loss_case(lambda v: np.zeros((*v.shape[:-1], K), np.float32))
    assert float(uniform["angle_bins"]) == pytest.approx(2.5 * np.log(K) / 3.0, rel=1e-5)
    # λ_bin scales its share of the total.
    _, (loss2, _) = _loss_case(lambda v: _log(labels(v)), weight=3.0)
    assert float(loss2 - loss) == pytest.approx(2.0 * float(terms["angle_bins"]), rel=1e-4)


def test_bin_loss_gradient_points_towards_the_label():
    def loss_of(logits):
        targets, _ = _loss_case(lambda v: np.zeros((*v.shape[:-1], K), np.float32))
        cfg = model_config.loss_default()
        cfg.attention_loss = False
        raw = jnp.zeros((1, P, grid.num_channels(NUM_CLASSES)))
        aux = {"attention": None, "angle_logits": logits}
        return losses.total_loss(raw, aux, targets, ml_collections.FrozenConfigDict(cfg))[1][
            "angle_bins"
        ]

    grad = np.asarray(jax.grad(loss_of)(jnp.zeros((1, P, K))))
    assert np.all(np.isfinite(grad))
    # Descent raises the logit of each positive's target bin (10° -> bin 2) the most, and leaves
    # the negative locations alone.
    assert int(np.argmin(grad[0, 0])) == 2 and np.all(grad[0, 3:] == 0)


@pytest.mark.xdist_group("export")
def test_a_binned_model_exports_with_its_angles_folded_in(tmp_path):
    from jgrasp.export import onnx_export
    from tests.helpers import export_standin, train_data

    data = train_data.write_dataset(os.path.join(tmp_path, "data"), size=64)
    config = export_standin.tiny_config(data, os.path.join(tmp_path, "runs", "bins"))
    config.model.angle_bins = 8
    # Random parameters whose float32 export lies inside the gate's 1e-4 on the real samples
    # (seed 0's lie at 1.2e-4 in channels the bins do not touch: tests/test_export.py's model).
    export_standin.write_checkpoint(config, step=2, seed=1)
    path = onnx_export.export_for_config(config)  # raises if the parity gate fails
    from jgrasp.runtime import checkpoint

    params, run_config = checkpoint.load_params(config.workdir)
    model = detector.build_model(run_config.model, int(run_config.data.num_classes))
    x = np.asarray(images(3, channels=6, seed=1))
    got = ort.InferenceSession(path).run(None, {"images": x})[0]
    want = np.asarray(detector.inference_raw(model, params, jnp.asarray(x)))
    a = grid.head_slices(int(run_config.data.num_classes))["angle"]
    np.testing.assert_allclose(got[..., a], want[..., a], atol=1e-4)
    raw, aux = model.apply({"params": params}, jnp.asarray(x))
    assert not np.allclose(got[..., a], np.asarray(raw)[..., a], atol=1e-3)
