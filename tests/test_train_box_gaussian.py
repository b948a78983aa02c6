"""ProbIoU and KLD between rotated rectangles.

Hand-worked symmetries, a float64 numpy reference, finite gradients.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jgrasp.train import box_gaussian as bg


def _doubled(theta):
    theta = np.asarray(theta, np.float64)
    return np.stack([np.sin(2 * theta), np.cos(2 * theta)], -1).astype(np.float32)


def _args(box1, box2):
    """Two (cx, cy, w, h, θ) rectangles -> the six ``[..., 2]`` arguments."""
    b1, b2 = np.asarray(box1, np.float32), np.asarray(box2, np.float32)
    return (
        b1[..., :2],
        b1[..., 2:4],
        _doubled(b1[..., 4]),
        b2[..., :2],
        b2[..., 2:4],
        _doubled(b2[..., 4]),
    )


def _sigma_ref(w, h, theta, k):
    r = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    return r @ np.diag([k * w * w, k * h * h]) @ r.T


def probiou_ref(box1, box2):
    """Float64 ProbIoU from the textbook Bhattacharyya distance (matrices, no closed forms)."""
    s1 = _sigma_ref(*box1[2:5], 1 / 12)
    s2 = _sigma_ref(*box2[2:5], 1 / 12)
    s = 0.5 * (s1 + s2)
    dm = np.asarray(box1[:2], np.float64) - np.asarray(box2[:2], np.float64)
    b = dm @ np.linalg.inv(s) @ dm / 8 + 0.5 * np.log(
        np.linalg.det(s) / np.sqrt(np.linalg.det(s1) * np.linalg.det(s2))
    )
    return 1.0 - np.sqrt(1.0 - np.exp(-b))


def kld_ref(pred, target):
    """Float64 MMRotate KLD loss: D = KL(N_t ‖ N_p) with σ = half-sides, 1 − 1/(1 + log1p(√D))."""
    sp = _sigma_ref(*pred[2:5], 0.25)
    st = _sigma_ref(*target[2:5], 0.25)
    dm = np.asarray(pred[:2], np.float64) - np.asarray(target[:2], np.float64)
    inv = np.linalg.inv(sp)
    d = 0.5 * (
        dm @ inv @ dm + np.trace(inv @ st) + np.log(np.linalg.det(sp) / np.linalg.det(st)) - 2.0
    )
    return 1.0 - 1.0 / (1.0 + np.log1p(np.sqrt(max(d, 0.0))))


BOX = [12.0, -3.0, 20.0, 6.0, 0.35]


def _probiou(a, b):
    return float(bg.probiou(*_args(a, b)))


def _kld(a, b):
    return float(bg.kld_loss(*_args(a, b)))


def test_identical_half_turned_and_quarter_turned_square_are_the_same_gaussian():
    half_turn = BOX[:4] + [BOX[4] + np.pi]
    square = [3.0, 4.0, 7.0, 7.0, 0.2]
    square_quarter = square[:4] + [0.2 + np.pi / 2]
    for other in (BOX, half_turn):
        assert _probiou(BOX, other) == pytest.approx(1.0, abs=5e-4)
        assert _kld(BOX, other) == pytest.approx(0.0, abs=5e-4)
    assert _probiou(square, square_quarter) == pytest.approx(1.0, abs=5e-4)
    assert _kld(square, square_quarter) == pytest.approx(0.0, abs=5e-4)
    # A non-square rectangle's quarter turn is a different box.
    assert _probiou(BOX, BOX[:4] + [BOX[4] + np.pi / 2]) < 0.8


def test_grows_with_centre_offset_and_angle_error():
    offsets = [0.0, 1.0, 3.0, 8.0, 20.0]
    iou = [_probiou(BOX, [BOX[0] + d, BOX[1] + 0.5 * d] + BOX[2:]) for d in offsets]
    kld = [_kld([BOX[0] + d, BOX[1] + 0.5 * d] + BOX[2:], BOX) for d in offsets]
    assert all(a > b for a, b in zip(iou, iou[1:], strict=False))
    assert all(a < b for a, b in zip(kld, kld[1:], strict=False))
    angles = [0.0, 0.1, 0.3, 0.7, np.pi / 2]
    iou = [_probiou(BOX, BOX[:4] + [BOX[4] + a]) for a in angles]
    kld = [_kld(BOX[:4] + [BOX[4] + a], BOX) for a in angles]
    assert all(a > b for a, b in zip(iou, iou[1:], strict=False))
    assert all(a < b for a, b in zip(kld, kld[1:], strict=False))
    # Far apart: no overlap left.
    assert _probiou(BOX, [BOX[0] + 200.0] + BOX[1:]) < 1e-3


def test_matches_float64_reference_and_is_scale_invariant():
    rng = np.random.default_rng(0)
    a = np.column_stack(
        [
            rng.uniform(-5, 5, 50),
            rng.uniform(-5, 5, 50),
            rng.uniform(1, 30, 50),
            rng.uniform(1, 30, 50),
            rng.uniform(-np.pi, np.pi, 50),
        ]
    )
    b = a + np.column_stack([rng.normal(0, 3, (50, 2)), np.zeros((50, 2)), rng.normal(0, 0.5, 50)])
    b[:, 2:4] = a[:, 2:4] * rng.uniform(0.5, 2.0, (50, 2))
    got = np.asarray(bg.probiou(*_args(a, b)))
    ref = np.array([probiou_ref(x, y) for x, y in zip(a, b, strict=True)])
    np.testing.assert_allclose(got, ref, atol=2e-3)
    assert ref.min() < 0.3 < 0.7 < ref.max()  # the cases span overlaps
    got_kld = np.asarray(bg.kld_loss(*_args(a, b)))
    ref_kld = np.array([kld_ref(x, y) for x, y in zip(a, b, strict=True)])
    np.testing.assert_allclose(got_kld, ref_kld, atol=2e-3)
    scaled = a * np.array([8, 8, 8, 8, 1]), b * np.array([8, 8, 8, 8, 1])
    np.testing.assert_allclose(np.asarray(bg.probiou(*_args(*scaled))), got, atol=2e-3)


@pytest.mark.parametrize("fn", [bg.probiou, bg.kld_loss])
def test_gradients_finite_for_identical_tiny_huge_and_zero_angle_vectors(fn):
    cases = [
        (BOX, BOX),
        ([0.0, 0.0, 1e-3, 1e-3, 0.0], BOX),
        ([0.0, 0.0, 3e3, 1e-3, 1.0], [0.0, 0.0, 1e-3, 3e3, 0.0]),
        ([1e3, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 2.0, 2.0, 0.0]),
    ]
    for p, t in cases:
        args = [jnp.asarray(x) for x in _args(p, t)]
        grads = jax.grad(lambda *a: fn(*a), argnums=(0, 1, 2))(*args)
        assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads), (p, t)
    # A zero angle vector (an untrained head) is an isotropic Gaussian, not a NaN.
    args = [jnp.asarray(x) for x in _args(BOX, BOX)]
    args[2] = jnp.zeros(2)
    value, grads = jax.value_and_grad(lambda *a: fn(*a), argnums=(0, 1, 2))(*args)
    assert np.isfinite(float(value)) and all(bool(jnp.all(jnp.isfinite(g))) for g in grads)


def test_vmaps_and_jits_over_batches():
    a = np.tile(np.asarray(BOX, np.float32), (4, 3, 1))
    out = jax.jit(jax.vmap(lambda *x: bg.probiou(*x)))(*[jnp.asarray(x) for x in _args(a, a)])
    assert out.shape == (4, 3)
    np.testing.assert_allclose(np.asarray(out), 1.0, atol=5e-4)
