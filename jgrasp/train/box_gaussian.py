"""Rotated grasp rectangles as 2-D Gaussians, and the IoU-like measures between them (pure jnp).

A rectangle ``(cx, cy, w, h, θ)`` (README "Conventions") becomes the Gaussian with mean
``(cx, cy)`` and covariance ``R(θ) diag(k·w², k·h²) R(θ)ᵀ``. Written with the doubled
angle the covariance is

    Σxx = m + d·cos 2θ,   Σyy = m − d·cos 2θ,   Σxy = d·sin 2θ,
    m = k(w² + h²)/2,     d = k(w² − h²)/2,     det Σ = k² w² h²,

so it depends on θ only through ``(sin 2θ, cos 2θ)``: a rectangle and its half turn
are the same Gaussian, a square is isotropic (its quarter turn is the same Gaussian
too), and the head's doubled-angle vector is used as it is, with no ``atan2``.

* :func:`probiou` — ProbIoU (Llerena et al. 2021; Ultralytics' OBB loss and
  NMS): ``1 − H``, ``H = sqrt(1 − exp(−B))`` the Hellinger distance and ``B`` the
  Bhattacharyya distance ``⅛ Δμᵀ Σ̄⁻¹ Δμ + ½ log(det Σ̄ / sqrt(det Σ₁ det Σ₂))``,
  ``Σ̄ = (Σ₁ + Σ₂)/2``; ``k = 1/12`` (the covariance of a uniform rectangle).
* :func:`kld_loss` — MMRotate's KLD loss (Yang et al. 2021):
  ``D = KL(N_t ‖ N_p) = ½ Δμᵀ Σp⁻¹ Δμ + ½ tr(Σp⁻¹ Σt) + ½ log(det Σp / det Σt) − 1``,
  loss ``1 − 1 / (1 + log1p(sqrt D))``; ``k = 1/4`` as MMRotate (half-extents as σ).

Both are scale invariant (pixels or cells give the same value), so the loss evaluates
them in the cells of the location's level. Numerics: determinants come from the
closed form ``k² w² h² + d²(1 − |v|²)`` (no cancellation when ``w ≫ h``), ``B`` is clipped
to ``[0, 100]`` (``exp(−100)`` is 0 in float32), ``D`` to ``[0, 1e12]``, and square roots are
``sqrt(x + ε) − sqrt(ε)``: 0 for identical boxes (up to float32 rounding of ``B``, which
leaves ProbIoU ≈ 1 − 2e-4) with a finite gradient (a plain ``sqrt`` has an infinite one at 0).
"""

from __future__ import annotations

import jax.numpy as jnp

PROBIOU_K = 1.0 / 12.0
KLD_K = 0.25
_EPS = 1e-7
_MAX_DISTANCE = 100.0


def gaussian(size, doubled, k: float):
    """Covariance of rectangles of side ``size`` and doubled-angle vector ``doubled``.

    Args:
      size: ``[..., 2]`` (w, h), positive, any length unit.
      doubled: ``[..., 2]`` (sin 2θ, cos 2θ); a unit vector (a shorter one shrinks
        the anisotropic part, which stays a valid covariance; longer ones are the caller's
        to avoid).
      k: variance per squared side.

    Returns:
      ``(sxx, syy, sxy, det)``, each ``[...]``, in the unit squared.
    """
    w2 = jnp.square(size[..., 0])
    h2 = jnp.square(size[..., 1])
    m = 0.5 * k * (w2 + h2)
    d = 0.5 * k * (w2 - h2)
    sin2, cos2 = doubled[..., 0], doubled[..., 1]
    # m² − d²r² written so that no large terms cancel (w ≫ h): k²w²h² + d²(1 − r²).
    r2 = jnp.square(sin2) + jnp.square(cos2)
    det = k * k * w2 * h2 + jnp.square(d) * jnp.maximum(1.0 - r2, 0.0)
    return m + d * cos2, m - d * cos2, d * sin2, det


def _safe_sqrt(x):
    return jnp.sqrt(jnp.maximum(x, 0.0) + _EPS) - jnp.sqrt(_EPS)


def bhattacharyya(center1, size1, doubled1, center2, size2, doubled2):
    """Bhattacharyya distance ``B ≥ 0`` between two rectangles' Gaussians (``k = 1/12``), ``[...]``.

    Arguments are ``[..., 2]``: centres, (w, h) sides and (sin 2θ, cos 2θ), one length unit.
    """
    a1, b1, c1, det1 = gaussian(size1, doubled1, PROBIOU_K)
    a2, b2, c2, det2 = gaussian(size2, doubled2, PROBIOU_K)
    a, b, c = a1 + a2, b1 + b2, c1 + c2  # 2 Σ̄
    # det(Σ1 + Σ2) ≥ (sqrt det1 + sqrt det2)² (Minkowski): the floor only guards rounding.
    root = jnp.sqrt(det1 * det2)
    det = jnp.maximum(a * b - c * c, 4.0 * root)
    dx = center1[..., 0] - center2[..., 0]
    dy = center1[..., 1] - center2[..., 1]
    # ⅛ Δμᵀ Σ̄⁻¹ Δμ = ¼ Δμᵀ (Σ1 + Σ2)⁻¹ Δμ
    mahalanobis = 0.25 * (b * dx * dx - 2.0 * c * dx * dy + a * dy * dy) / (det + 1e-30)
    shape = 0.5 * jnp.log((det + 1e-30) / (4.0 * root + 1e-30))
    return jnp.clip(mahalanobis + shape, 0.0, _MAX_DISTANCE)


def probiou(center1, size1, doubled1, center2, size2, doubled2):
    """ProbIoU ``1 − sqrt(1 − exp(−B))`` in [0, 1], ``[...]``; 1 for identical rectangles."""
    b = bhattacharyya(center1, size1, doubled1, center2, size2, doubled2)
    return 1.0 - _safe_sqrt(-jnp.expm1(-b))


def kl_divergence(center_p, size_p, doubled_p, center_t, size_t, doubled_t):
    """``KL(N_t ‖ N_p) ≥ 0``, ``[...]``: the target's Gaussian from the prediction's.

    Both Gaussians are built with ``k = 1/4`` (``KLD_K``).
    """
    ap, bp, cp, detp = gaussian(size_p, doubled_p, KLD_K)
    at, bt, ct, dett = gaussian(size_t, doubled_t, KLD_K)
    inv = 1.0 / (detp + 1e-30)
    dx = center_p[..., 0] - center_t[..., 0]
    dy = center_p[..., 1] - center_t[..., 1]
    mahalanobis = 0.5 * (bp * dx * dx - 2.0 * cp * dx * dy + ap * dy * dy) * inv
    trace = 0.5 * (bp * at - 2.0 * cp * ct + ap * bt) * inv
    log_det = 0.5 * (jnp.log(detp + 1e-30) - jnp.log(dett + 1e-30))
    # No tight upper clip: log1p(sqrt D) in kld_loss keeps a gradient for far or tiny boxes.
    return jnp.clip(mahalanobis + trace + log_det - 1.0, 0.0, 1e12)


def kld_loss(center_p, size_p, doubled_p, center_t, size_t, doubled_t):
    """MMRotate's KLD loss ``1 − 1/(1 + log1p(sqrt D))``, ``[...]`` in [0, 1).

    ``D`` is :func:`kl_divergence`; the loss is 0 for identical boxes.
    """
    d = kl_divergence(center_p, size_p, doubled_p, center_t, size_t, doubled_t)
    return 1.0 - 1.0 / (1.0 + jnp.log1p(_safe_sqrt(d)))
