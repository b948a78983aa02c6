"""The Eq. 9 / Eq. 13 loss.

Minimal at the targets, positive away from them, π-symmetric, finite gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from data_pipeline import targets as targets_lib
from jgrasp.core import grid
from jgrasp.model import config as model_config
from jgrasp.train import losses

SIZE = 64
NUM_CLASSES = 5
_jitted_loss = jax.jit(losses.total_loss, static_argnums=3)


def total_loss(raw, aux, targets, cfg):
    """``losses.total_loss`` jitted (one compile per input structure is cheaper than op-by-op)."""
    return _jitted_loss(raw, aux, targets, ml_collections.FrozenConfigDict(cfg))


def _targets(
    grasps, classes, visibility, att_value=0.3, max_gt=0, grasp_object=None, alternatives=False
):
    att = np.zeros((SIZE, SIZE), np.float32)
    att[10:40, 12:50] = att_value
    return targets_lib.encode_targets(
        np.asarray(grasps, np.float32).reshape(-1, 5),
        np.asarray(classes),
        np.ones(len(classes)),
        np.asarray(visibility, np.float32),
        att,
        SIZE,
        grasp_object=grasp_object,
        max_gt=max_gt,
        alternatives=alternatives,
    )


def _batch(*per_image):
    return jax.tree_util.tree_map(lambda *a: jnp.asarray(np.stack(a)), *per_image)


def _logit(p):
    return np.log(p) - np.log1p(-p)


def raw_from_targets(t, confident=30.0):
    """Inverts the head parametrisation: the raw output that decodes exactly to ``t``."""
    obj = np.asarray(t["obj"])
    b, p = obj.shape
    raw = np.zeros((b, p, grid.num_channels(NUM_CLASSES)), np.float32)
    onehot = np.eye(NUM_CLASSES)[np.asarray(t["cls"])]
    raw[..., :NUM_CLASSES] = np.where(onehot > 0, confident, -confident)
    raw[..., NUM_CLASSES] = np.where(obj > 0, confident, -confident)
    box = np.asarray(t["box"])
    raw[..., NUM_CLASSES + 1 : NUM_CLASSES + 3] = _logit((box[..., :2] + 0.5) / 2.0)
    raw[..., NUM_CLASSES + 3 : NUM_CLASSES + 5] = box[..., 2:]
    raw[..., NUM_CLASSES + 5 : NUM_CLASSES + 7] = 2.5 * np.asarray(t["angle"])  # normalised
    raw[..., NUM_CLASSES + 7 :] = np.asarray(t["objc"])
    att = np.clip(np.asarray(t["att"]), 1e-6, 1 - 1e-6)
    aux = {"attention": jnp.asarray(att), "attention_logits": jnp.asarray(_logit(att))}
    return jnp.asarray(raw), aux


# Centres off the half-cell lines: an offset of exactly −0.5 is the open end of 2σ(t) − 0.5.
GRASPS = [
    [21.3, 22.9, 14.0, 6.0, 0.4],
    [41.1, 37.7, 30.0, 10.0, -1.1],
    [9.6, 50.2, 90.0, 20.0, 1.2],
]


@pytest.fixture(scope="module")
def batch():
    return _batch(
        _targets(GRASPS, [1, 3, 4], [0.9, 0.5, 0.1]),
        _targets(np.zeros((0, 5)), [], [], att_value=0.0),
    )


@pytest.fixture(scope="module")
def cfg():
    return model_config.loss_default()


def test_image_size_for_locations():
    assert losses.image_size_for_locations(grid.num_locations(64)) == 64
    assert losses.image_size_for_locations(grid.num_locations(640)) == 640
    with pytest.raises(ValueError, match="locations"):
        losses.image_size_for_locations(100)


def test_minimal_at_targets(batch, cfg):
    raw, aux = raw_from_targets(batch)
    loss, terms = total_loss(raw, aux, batch, cfg)
    assert float(terms["num_pos"]) == float(np.sum(batch["obj"])) > 0
    for name in ("center", "size", "angle", "cls", "obj"):
        assert float(terms[name]) < 1e-6, name
    # Soft attention targets: BCE at the target equals the entropy of the target, its minimum.
    a = np.asarray(batch["att"], np.float64)
    s = np.clip(a, 1e-6, 1 - 1e-6)  # what raw_from_targets predicts
    entropy = np.mean(-(a * np.log(s) + (1 - a) * np.log(1 - s)))
    assert float(terms["att"]) == pytest.approx(entropy, rel=1e-4)
    # The centre and angle gradients vanish at the targets (the L1 size term has a kink there).
    grads = jax.grad(lambda r: total_loss(r, aux, batch, cfg)[0])(raw)
    assert float(jnp.max(jnp.abs(grads[..., NUM_CLASSES + 1 : NUM_CLASSES + 3]))) < 1e-5
    assert float(jnp.max(jnp.abs(grads[..., NUM_CLASSES + 5 : NUM_CLASSES + 7]))) < 1e-5
    # Moving any group of channels at positives increases the loss.
    pos = np.asarray(batch["obj"]) > 0
    raw_np = np.asarray(raw)
    for lo, hi in (
        (0, NUM_CLASSES),
        (NUM_CLASSES, NUM_CLASSES + 1),
        (NUM_CLASSES + 1, NUM_CLASSES + 3),
        (NUM_CLASSES + 3, NUM_CLASSES + 5),
        (NUM_CLASSES + 5, NUM_CLASSES + 7),
    ):
        moved_raw = raw_np.copy()
        if hi <= NUM_CLASSES + 1:  # confident logits -> undecided
            moved_raw[..., lo:hi][pos] = 0.0
        elif lo == NUM_CLASSES + 5:  # rotate the vector by 90° in 2θ (45° in θ)
            sin, cos = raw_np[..., lo][pos], raw_np[..., lo + 1][pos]
            moved_raw[..., lo][pos], moved_raw[..., lo + 1][pos] = cos, -sin
        else:
            moved_raw[..., lo:hi][pos] += 0.3
        moved, _ = total_loss(jnp.asarray(moved_raw), aux, batch, cfg)
        assert float(moved) > float(loss) + 1e-3, (lo, hi)
    shifted = dict(aux, attention_logits=aux["attention_logits"] + 1.0)
    assert float(total_loss(raw, shifted, batch, cfg)[0]) > float(loss)


def test_positive_away_from_targets(batch, cfg):
    raw = jnp.zeros((2, grid.num_locations(SIZE), grid.num_channels(NUM_CLASSES)))
    aux = {
        "attention": jnp.full((2, raw.shape[1]), 0.5),
        "attention_logits": jnp.zeros((2, raw.shape[1])),
    }
    loss, terms = total_loss(raw, aux, batch, cfg)
    assert float(loss) > 0
    for name in ("center", "size", "angle", "cls", "obj", "att"):
        assert float(terms[name]) > 0, name


def _angle_term(theta_pred, theta_true, cfg):
    t = _batch(_targets([[30.0, 30.0, 12.0, 6.0, theta_true]], [2], [1.0]))
    raw, aux = raw_from_targets(t)
    raw = (
        raw.at[..., NUM_CLASSES + 5]
        .set(np.sin(2 * theta_pred))
        .at[..., NUM_CLASSES + 6]
        .set(np.cos(2 * theta_pred))
    )
    return float(total_loss(raw, aux, t, cfg)[1]["angle"])


def test_angle_loss_is_pi_periodic(cfg):
    theta = 0.3
    # Targets for θ and θ + π are identical.
    a = _targets([[30.0, 30.0, 12.0, 6.0, theta]], [2], [1.0])
    b = _targets([[30.0, 30.0, 12.0, 6.0, theta + np.pi]], [2], [1.0])
    np.testing.assert_allclose(a["angle"], b["angle"], atol=1e-6)
    assert _angle_term(theta, theta, cfg) < 1e-6
    assert _angle_term(theta + np.pi, theta, cfg) < 1e-6
    assert _angle_term(theta - np.pi, theta + np.pi, cfg) < 1e-6
    for d in (0.2, 0.6, 1.0):
        assert _angle_term(theta + d, theta, cfg) == pytest.approx(
            _angle_term(theta + d + np.pi, theta, cfg), abs=1e-5
        )
    # Perpendicular grasp: cos(2·π/2) = −1, the maximum |1 − (−1)| = 2 (per positive, η3 = 1).
    assert _angle_term(theta + np.pi / 2, theta, cfg) == pytest.approx(2.0, rel=1e-4)


def test_visibility_weights_positives(cfg):
    heavy = _batch(_targets([[30.0, 30.0, 12.0, 6.0, 0.0]], [2], [1.0]))
    light = _batch(_targets([[30.0, 30.0, 12.0, 6.0, 0.0]], [2], [0.5]))
    raw = jnp.zeros((1, grid.num_locations(SIZE), grid.num_channels(NUM_CLASSES)))
    aux = {"attention": None}
    t_heavy = total_loss(raw, aux, heavy, cfg)[1]
    t_light = total_loss(raw, aux, light, cfg)[1]
    for name in ("center", "size", "angle", "cls"):
        assert float(t_light[name]) == pytest.approx(0.5 * float(t_heavy[name]), rel=1e-5), name


def test_grasp_without_objectness_still_trains_geometry_and_is_an_objectness_negative(cfg):
    """``data.targets.grasps_per_object``: a cell with weight > 0, obj = 0 (targets.py rule 3)."""
    grasp = [[30.0, 30.0, 12.0, 6.0, 0.4]]
    positive = _targets(grasp, [2], [1.0])
    geometry_only = dict(positive, obj=np.zeros_like(positive["obj"]))
    p = grid.num_locations(SIZE)
    # Objectness logit −3 everywhere: cheap at a negative, dear at a positive.
    raw = jnp.zeros((1, p, grid.num_channels(NUM_CLASSES))).at[..., NUM_CLASSES].set(-3.0)
    t_pos = total_loss(raw, {"attention": None}, _batch(positive), cfg)[1]
    t_geo = total_loss(raw, {"attention": None}, _batch(geometry_only), cfg)[1]
    for name in ("center", "size", "angle", "cls", "num_pos"):
        assert float(t_geo[name]) == pytest.approx(float(t_pos[name]), rel=1e-6), name
    # Objectness: the three cells become negatives of weight 1, like the background around them.
    empty = total_loss(raw, {"attention": None}, _batch(_targets(np.zeros((0, 5)), [], [])), cfg)[1]
    assert float(t_geo["obj"]) == pytest.approx(float(empty["obj"]), rel=1e-6)
    assert float(t_pos["obj"]) > 1.5 * float(empty["obj"])


@pytest.mark.parametrize("variant", ["bce", "focal", "no_attention", "l2", "probiou", "kld", "tal"])
def test_gradients_finite_including_empty_images(cfg, variant):
    cfg = cfg.copy_and_resolve_references()
    max_gt = 0
    if variant in ("probiou", "kld"):
        cfg.box_iou = variant
        cfg.obj_target = "probiou"
    elif variant == "tal":
        cfg.assigner, cfg.box_iou, cfg.obj_target = "tal", "probiou", "probiou"
        max_gt = 4
    elif variant == "focal":
        cfg.obj_loss = cfg.cls_loss = "focal"
    elif variant == "no_attention":
        cfg.attention_loss = False
    elif variant == "l2":
        cfg.att_loss = "l2"
    empty = _batch(
        _targets(np.zeros((0, 5)), [], [], att_value=0.0, max_gt=max_gt),
        _targets(np.zeros((0, 5)), [], [], 0.0, max_gt=max_gt),
    )
    p = grid.num_locations(SIZE)
    rng = np.random.default_rng(1)
    cases = [
        jnp.zeros(
            (2, p, grid.num_channels(NUM_CLASSES))
        ),  # zero angle vector: normalisation must not blow
        jnp.asarray(
            rng.normal(scale=50.0, size=(2, p, grid.num_channels(NUM_CLASSES))), jnp.float32
        ),
    ]
    full = _batch(
        _targets(GRASPS, [1, 3, 4], [0.9, 0.5, 0.1], max_gt=max_gt),
        _targets(GRASPS[:1], [0], [0.3], max_gt=max_gt),
    )
    for targets in (empty, full):
        for raw in cases:
            att_logits = jnp.asarray(rng.normal(scale=30.0, size=(2, p)), jnp.float32)

            def f(r, a, targets=targets):
                aux = {"attention": jax.nn.sigmoid(a), "attention_logits": a}
                return total_loss(r, aux, targets, cfg)[0]

            value, (g_raw, g_att) = jax.value_and_grad(f, argnums=(0, 1))(raw, att_logits)
            assert np.isfinite(float(value))
            assert bool(jnp.all(jnp.isfinite(g_raw))) and bool(jnp.all(jnp.isfinite(g_att)))
            if variant == "no_attention":
                assert float(jnp.max(jnp.abs(g_att))) == 0.0


def test_attention_term_skipped_without_map(batch, cfg):
    raw, _ = raw_from_targets(batch)
    loss, terms = total_loss(raw, {"attention": None}, batch, cfg)
    assert float(terms["att"]) == 0.0 and np.isfinite(float(loss))
    # Probabilities alone (no logits) give the same BCE as logits.
    _, aux = raw_from_targets(batch)
    with_logits = total_loss(raw, aux, batch, cfg)[1]["att"]
    probs_only = total_loss(raw, {"attention": aux["attention"]}, batch, cfg)[1]["att"]
    assert float(probs_only) == pytest.approx(float(with_logits), rel=1e-3)


def test_total_is_the_weighted_sum(batch, cfg):
    raw = jnp.asarray(
        np.random.default_rng(2).normal(size=(2, grid.num_locations(SIZE), 12)), jnp.float32
    )
    aux = {
        "attention": jnp.full((2, raw.shape[1]), 0.3),
        "attention_logits": jnp.full((2, raw.shape[1]), _logit(0.3)),
    }
    loss, t = total_loss(raw, aux, batch, cfg)
    expected = (
        cfg.cls_weight * t["cls"]
        + cfg.obj_weight * t["obj"]
        + cfg.box_weight * t["box"]
        + cfg.angle_weight * t["angle"]
        + cfg.att_weight * t["att"]
    )
    assert float(loss) == pytest.approx(float(expected), rel=1e-6)
    assert float(t["box"]) == pytest.approx(float(t["center"] + t["size"]), rel=1e-6)


def test_weights_may_be_traced_and_vmapped(batch, cfg):
    """The train step passes ``*_weight`` fields as arrays (one per replica of a vmapped sweep)."""
    raw, aux = raw_from_targets(batch)
    raw = raw + 0.1

    def loss_with(cls_weight, center_weight):
        c = ml_collections.ConfigDict(
            dict(cfg.to_dict(), cls_weight=cls_weight, center_weight=center_weight)
        )
        return losses.total_loss(raw, aux, batch, c)[0]

    weights = jnp.array([0.0, 1.0, 2.0])
    values = jax.jit(jax.vmap(loss_with))(weights, weights)
    single = [float(loss_with(float(w), float(w))) for w in weights]
    np.testing.assert_allclose(np.asarray(values), single, rtol=1e-5)
    assert values[0] < values[1] < values[2]


@pytest.mark.parametrize("kind", ["probiou", "kld"])
def test_iou_term_zero_at_targets_positive_away_and_part_of_box(batch, cfg, kind):
    cfg = cfg.copy_and_resolve_references()
    cfg.box_iou = kind
    cfg.iou_term_weight = 2.0
    raw, aux = raw_from_targets(batch)
    at = total_loss(raw, aux, batch, cfg)[1]
    assert float(at["iou"]) < 1e-3
    pos = np.asarray(batch["weight"]) > 0
    values = []
    for shift in (0.2, 0.6):
        moved = np.asarray(raw).copy()
        moved[..., NUM_CLASSES + 1][pos] += shift  # centre offset logits
        values.append(float(total_loss(jnp.asarray(moved), aux, batch, cfg)[1]["iou"]))
    assert 1e-3 < values[0] < values[1]
    rotated = np.asarray(raw).copy()
    sin, cos = rotated[..., NUM_CLASSES + 5][pos], rotated[..., NUM_CLASSES + 6][pos]
    rotated[..., NUM_CLASSES + 5][pos], rotated[..., NUM_CLASSES + 6][pos] = cos, -sin
    t = total_loss(jnp.asarray(rotated), aux, batch, cfg)[1]
    assert float(t["iou"]) > 1e-2
    assert float(t["box"]) == pytest.approx(float(t["center"] + t["size"] + t["iou"]), rel=1e-6)
    # η4 scales the term (a traced *_weight field like the others).
    cfg.iou_term_weight = 1.0
    assert float(total_loss(jnp.asarray(rotated), aux, batch, cfg)[1]["iou"]) == pytest.approx(
        0.5 * float(t["iou"]), rel=1e-5
    )


def test_probiou_objectness_target_is_the_detached_probiou(cfg):
    from tests.test_train_box_gaussian import probiou_ref

    cfg = cfg.copy_and_resolve_references()
    cfg.obj_target = "probiou"
    grasp = [21.3, 22.9, 14.0, 6.0, 0.4]
    t = _batch(_targets([grasp], [2], [1.0]))
    raw, aux = raw_from_targets(t)
    raw = np.asarray(raw).copy()
    pos = np.flatnonzero(np.asarray(t["obj"])[0] > 0)
    assert len(pos) == 3
    # Move each positive's predicted rectangle by hand: offset +0.3 cells in x, w 1.4x, θ + 0.2.
    table = grid.location_table(SIZE)
    expected = []
    for k in pos:
        box = np.asarray(t["box"])[0, k]
        s = table["stride"][k]
        x = (box[0] + 0.3 + 0.5) / 2.0
        raw[0, k, NUM_CLASSES + 1] = np.log(x) - np.log1p(-x)
        raw[0, k, NUM_CLASSES + 3] = box[2] + np.log(1.4)
        raw[0, k, NUM_CLASSES + 5 : NUM_CLASSES + 7] = [
            np.sin(2 * (grasp[4] + 0.2)),
            np.cos(2 * (grasp[4] + 0.2)),
        ]
        true = [
            (table["gx"][k] + box[0]) * s,
            (table["gy"][k] + box[1]) * s,
            grasp[2],
            grasp[3],
            grasp[4],
        ]
        pred = [true[0] + 0.3 * s, true[1], 1.4 * grasp[2], grasp[3], grasp[4] + 0.2]
        expected.append(probiou_ref(pred, true))
    expected = np.asarray(expected)
    assert np.all((expected > 0.3) & (expected < 0.95))
    # With the objectness logit at logit(q) the BCE gradient σ(x) − q vanishes iff q is the target.
    raw[0, pos, NUM_CLASSES] = _logit(expected)
    raw = jnp.asarray(raw)
    only_obj = cfg.copy_and_resolve_references()
    for name in ("cls_weight", "box_weight", "angle_weight", "att_weight"):
        only_obj[name] = 0.0
    grads = jax.grad(lambda r: total_loss(r, aux, t, only_obj)[0])(raw)
    g_obj = np.asarray(grads[0, :, NUM_CLASSES])
    # The binary target asks for more: there a positive's gradient pushes the logit up.
    binary = only_obj.copy_and_resolve_references()
    binary.obj_target = "binary"
    g_bin = np.asarray(jax.grad(lambda r: total_loss(r, aux, t, binary)[0])(raw)[0, :, NUM_CLASSES])
    assert np.all(g_bin[pos] < -1e-4)
    # ~0 relative to it (ProbIoU's sqrt(ε) guard leaves q ≈ 2e-4 off the textbook value; a target
    # 0.05 off would give ~0.1 here).
    assert np.max(np.abs(g_obj[pos])) < 5e-3 * np.min(np.abs(g_bin[pos]))
    assert (
        np.min(np.abs(g_obj[np.setdiff1d(np.arange(len(g_obj)), pos)])) > 0
    )  # negatives still pull
    # The target is detached: the objectness term sends no gradient into the box channels.
    assert float(jnp.max(jnp.abs(grads[..., NUM_CLASSES + 1 :]))) == 0.0


def test_object_centre_term_by_hand(cfg):
    # Two grasps of one object 20 px apart on stride 8: each one's object centre (the mean) is
    # 10 px = 1.25 cells away, so the targets are ±1.25 cells in x at its cells.
    grasps = [[18.3, 30.2, 12.0, 6.0, 0.0], [38.3, 30.2, 12.0, 6.0, 0.0]]
    t = _batch(_targets(grasps, [1, 1], [1.0, 1.0], grasp_object=[0, 0]))
    objc = np.asarray(t["objc"])[0]
    pos = np.flatnonzero(np.asarray(t["weight"])[0])
    assert len(pos) == 6
    np.testing.assert_allclose(sorted(objc[pos, 0]), [-1.25] * 3 + [1.25] * 3, atol=1e-6)
    np.testing.assert_allclose(objc[pos, 1], 0.0, atol=1e-6)
    raw, aux = raw_from_targets(t)
    off = total_loss(raw, aux, t, cfg)
    on_cfg = cfg.copy_and_resolve_references()
    on_cfg.object_centre_weight = 0.5
    on = total_loss(raw, aux, t, on_cfg)
    assert float(on[1]["object"]) < 1e-6 and float(off[1]["object"]) == 0.0
    # Predicting every object centre 0.4 cells off in y: L1 = 0.4 per positive (weights 1).
    moved = np.asarray(raw).copy()
    moved[..., NUM_CLASSES + 8] += 0.4
    got = total_loss(jnp.asarray(moved), aux, t, on_cfg)
    assert float(got[1]["object"]) == pytest.approx(0.4, rel=1e-5)
    assert float(got[0]) == pytest.approx(float(on[0]) + 0.5 * 0.4, rel=1e-5)
    # Off (a plain λ6 of 0), the term is skipped: the channels do not enter the loss.
    got_off = total_loss(jnp.asarray(moved), aux, t, cfg)
    assert float(got_off[0]) == pytest.approx(float(off[0]))
    assert float(got_off[1]["object"]) == 0.0
    with pytest.raises(ValueError, match="objc"):
        total_loss(raw, aux, {k: v for k, v in t.items() if k != "objc"}, on_cfg)


def test_tal_assigner_replaces_the_positives_and_needs_the_padded_ground_truth(cfg):
    cfg = cfg.copy_and_resolve_references()
    cfg.assigner, cfg.tal_topk = "tal", 1
    t = _batch(_targets(GRASPS, [1, 3, 4], [0.9, 0.5, 0.1], max_gt=5))
    assert np.asarray(t["gt_weight"]).tolist()[0][3:] == [0.0, 0.0]  # padding
    raw, aux = raw_from_targets(t)
    rule = total_loss(raw, aux, t, model_config.loss_default())[1]
    tal = total_loss(raw, aux, t, cfg)[1]
    assert float(rule["num_pos"]) > 3.0
    assert float(tal["num_pos"]) == 3.0  # top-1 per grasp, three grasps
    cfg.tal_topk = 2
    assert float(total_loss(raw, aux, t, cfg)[1]["num_pos"]) == 6.0
    with pytest.raises(ValueError, match="max_gt"):
        total_loss(raw, aux, _batch(_targets(GRASPS, [1, 3, 4], [0.9, 0.5, 0.1])), cfg)


@pytest.mark.parametrize("box_iou", ["none", "probiou"])
def test_alternative_targets_follow_the_direction_the_prediction_is_closer_to(cfg, box_iou):
    """One object with two grasps at one centre, 90° apart (targets rule 4: the second is the
    alternative of every cell). A prediction that fits the alternative exactly costs nothing in
    the geometric terms with ``alternative_targets``, as the kept grasp's fit does either way;
    without the option the alternative's fit is penalised like any wrong rectangle. The switch
    needs the ``*_alt`` targets (``data.targets.alternatives``) and refuses the TAL assigner."""
    grasps = [[21.3, 22.9, 14.0, 6.0, 0.4], [21.3, 22.9, 20.0, 6.0, 0.4 + np.pi / 2]]
    t = _batch(
        _targets(grasps, [1, 1], [1.0, 1.0], grasp_object=np.array([0, 0]), alternatives=True)
    )
    pos = np.asarray(t["obj"]) > 0
    assert pos.sum() == 3 and np.all(np.asarray(t["angle_alt"])[pos] != np.asarray(t["angle"])[pos])
    as_alt = {**t, **{k: t[f"{k}_alt"] for k in ("box", "angle", "objc")}}
    on = ml_collections.ConfigDict(cfg.to_dict())
    on.box_iou = box_iou
    on.alternative_targets = True
    off = ml_collections.ConfigDict(on.to_dict())
    off.alternative_targets = False
    geometric = ("center", "size", "angle", "iou")
    for fitted in (t, as_alt):
        raw, aux = raw_from_targets(fitted)
        _, terms = total_loss(raw, aux, t, on)
        for name in geometric:  # ProbIoU's epsilon leaves ~1e-4 at a perfect fit
            assert float(terms[name]) < (1e-3 if name == "iou" else 1e-5), name
        _, terms_off = total_loss(raw, aux, t, off)
        if fitted is t:
            assert float(terms_off["loss"]) == pytest.approx(float(terms["loss"]), rel=1e-6)
        else:
            assert float(terms_off["angle"]) > 0.5 and float(terms_off["size"]) > 0.1
    raw, aux = raw_from_targets(t)
    grads = jax.grad(lambda r: total_loss(r, aux, t, on)[0])(raw)
    assert np.isfinite(np.asarray(grads)).all()
    with pytest.raises(ValueError, match="box_alt"):
        total_loss(raw, aux, {k: v for k, v in t.items() if k != "box_alt"}, on)
    tal = ml_collections.ConfigDict(on.to_dict())
    tal.assigner = "tal"
    t_gt = _batch(
        _targets(
            grasps, [1, 1], [1.0, 1.0], max_gt=4, grasp_object=np.array([0, 0]), alternatives=True
        )
    )
    with pytest.raises(ValueError, match="alternative_targets"):
        total_loss(raw, aux, t_gt, tal)
