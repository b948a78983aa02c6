"""Scene features of section 2.1: the Eq. 1 input channels, Eq. 2 visibility, Eq. 4 adjacency.

Eq. 1's input ``S = concat(RGB, D, M_e, M_g)`` (:func:`observation_to_input`), the channel set
``config.data.channels`` (``data_pipeline.config.CHANNEL_SETS``), in this order:

* RGB: ``uint8 / 255`` in [0, 1];
* D: ``(depth_m − median of the image's valid depth) / depth_scale`` clipped to
  ``±depth_clip`` (default 0.1 m per unit, ±5); holes (0 m) -> 0. Relative
  depth makes the channel independent of the camera height;
* M_e: :func:`edge_map`, in [0, 1];
* M_g: :func:`grasp_prior_map` with the dataset's grasp-prior table
  (:func:`load_grasp_prior`), in [0, 1]. Data without a prior file (public formats) gets a
  uniform prior, so M_g reduces to the local "raised above the support" term; this is logged.

Letterbox padding and pixels rotated in from outside the image are
``config.data.pad_value`` (0) in every channel.
"""

from __future__ import annotations

import os

import cv2
import ml_collections
import numpy as np
from absl import logging

from data_pipeline import augment
from data_pipeline import config as data_config
from jgrasp.core import geometry
from jgrasp.core.errors import UserError

UNIFORM_PRIOR_SIDE = 64
"""Side of the all-ones table that stands in for a missing grasp-prior file."""


def visibility(
    visible_mask: np.ndarray, amodal_mask: np.ndarray, neighbourhood: int = 5, eps: float = 1e-6
) -> float:
    """Eq. 2: ``v_i = 1/(|Ω_i| + ε) Σ_{p∈Ω_i} (1 − ρ_p)``.

    ``Ω_i`` is the object's amodal (unoccluded) region ``[H, W] bool``; ``ρ_p``
    is the occluded fraction of the ``neighbourhood``×``neighbourhood`` window of
    amodal pixels around p (amodal but not visible). An unoccluded object gets
    1, a fully hidden one 0.
    """
    amodal = amodal_mask.astype(np.float32)
    occluded = (amodal_mask & ~visible_mask).astype(np.float32)
    k = (neighbourhood, neighbourhood)
    occ_sum = cv2.boxFilter(occluded, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    amo_sum = cv2.boxFilter(amodal, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    rho = occ_sum / np.maximum(amo_sum, 1.0)
    region = amodal_mask.astype(bool)
    return float(((1.0 - rho) * region).sum() / (region.sum() + eps))


def adjacency_matrix(
    centres: np.ndarray, angles: np.ndarray, sigma_p: float = 64.0, sigma_theta: float = 0.5
) -> np.ndarray:
    """Eq. 4: ``A_ij = exp(−‖p_i − p_j‖² / σ_p²) · exp(−|θ_i − θ_j| / σ_θ)``.

    ``centres [M, 2]`` pixels, ``angles [M]`` radians; ``|θ_i − θ_j|`` is the
    π-periodic difference (grasp angles). ``σ_p`` in pixels, ``σ_θ`` in radians.
    Returns ``[M, M] float32`` with ones on the diagonal.
    """
    c = np.asarray(centres, np.float64).reshape(-1, 2)
    a = np.asarray(angles, np.float64).reshape(-1)
    d2 = ((c[:, None] - c[None]) ** 2).sum(-1)
    dth = geometry.angle_difference(a[:, None], a[None])
    return (np.exp(-d2 / sigma_p**2) * np.exp(-dth / sigma_theta)).astype(np.float32)


def edge_map(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Eq. 1's ``M_e``: Sobel gradient magnitude of grey and of depth, ``[H, W] float32`` in [0, 1].

    Grey edges are normalised by their 99th percentile, depth edges by a fixed
    scale (metres per pixel) so flat tables stay dark; the two are combined by max.
    Depth holes (0) take the depth of their nearest valid pixel first
    (:func:`fill_holes`), so a hole makes no edge of its own and a depth step
    across a hole stays one step.
    """
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    g = np.sqrt(gx * gx + gy * gy)
    g = g / max(percentile(g, 99.0), 1e-6)
    d = fill_holes(depth.astype(np.float32))
    dx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3)
    dy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3)
    de = np.sqrt(dx * dx + dy * dy) / 0.02  # 2 cm step per pixel -> 1
    return np.clip(np.maximum(g, de), 0.0, 1.0).astype(np.float32)


def percentile(x: np.ndarray, q: float) -> float:
    """``np.percentile(x, q)`` (its default linear method), from one partial sort.

    NumPy's value up to float rounding, for finite input, at a sixth of its cost on a ``[320, 320]``
    map, where ``np.percentile``'s general path was a third of ``M_e``.
    """
    flat = np.asarray(x).reshape(-1)
    pos = q / 100.0 * (flat.size - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, flat.size - 1)
    part = np.partition(flat, lo)  # one rank: a second kth in the same call costs 5x
    a = float(part[lo])
    b = float(part[hi:].min()) if hi > lo else a
    return a + (b - a) * (pos - lo)


def fill_holes(depth: np.ndarray) -> np.ndarray:
    """Depth holes (``<= 0``) set to their nearest valid pixel's depth, ``[H, W] float32`` metres.

    Nearest by OpenCV's 5×5-mask distance transform (``cv2.distanceTransformWithLabels``,
    one label per valid pixel): an eighth of ``cv2.inpaint``'s cost here, and no
    quantisation of the valid depth. Returns ``depth`` itself when it has no holes or
    only holes.
    """
    holes = depth <= 0
    if not holes.any() or holes.all():
        return depth
    # Zero pixels of the source are the valid ones; each gets its own label, in raster order.
    _, label = cv2.distanceTransformWithLabels(
        holes.astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL
    )
    return depth[~holes][label - 1]


def grasp_prior_from_grasps(grasp_sets, image_size: int = 64, sigma: float = 1.5) -> np.ndarray:
    """Statistics of successful grasps -> the grasp-prior lookup table of Eq. 1's ``M_g``.

    ``grasp_sets`` yields ``(grasps [N, 5] pixels, quality [N], (H, W))`` per
    training image. The prior is the (smoothed, normalised) density of
    successful grasp centres in normalised image coordinates, ``[S, S] float32``
    in [0, 1] with ``S = image_size``. Saved with the dataset and resized to each
    image by :func:`grasp_prior_map`.
    """
    acc = np.zeros((image_size, image_size), np.float64)
    for grasps, quality, (h, w) in grasp_sets:
        good = np.asarray(quality) >= 0.5
        if not good.any():
            continue
        g = np.asarray(grasps)[good]
        xs = np.clip((g[:, 0] / w * image_size).astype(int), 0, image_size - 1)
        ys = np.clip((g[:, 1] / h * image_size).astype(int), 0, image_size - 1)
        np.add.at(acc, (ys, xs), 1.0)
    acc = cv2.GaussianBlur(acc, (0, 0), sigma)
    return (acc / max(acc.max(), 1e-12)).astype(np.float32)


def support_surface(
    depth: np.ndarray, tolerance: float = 0.005, iterations: int = 4, max_points: int = 8192
) -> np.ndarray | None:
    """Depth of the support surface (table, bin floor) at every pixel, ``[H, W] float32`` metres.

    A plane ``d = a·x + b·y + c`` fitted by least squares to the valid depth (on a
    regular grid of at most ~``max_points`` pixels) and
    refitted on the points that do not stand more than ``tolerance`` in front of
    it, so objects drop out and the fit settles on the farthest large surface.
    A plane rather than one depth value because a tilted camera sees a flat
    table as a depth ramp. The grid's stride counts all pixels, so a map with many holes
    fits on fewer points. ``None`` if fewer than 3 of the grid's pixels are valid.
    """
    h, w = depth.shape
    # A regular grid of at most ~max_points pixels: deterministic, and cheaper than
    # subsampling the list of all valid pixels.
    stride = max(1, int(np.ceil(np.sqrt(h * w / max_points))))
    sub = depth[::stride, ::stride]
    ys, xs = np.nonzero(sub > 0)
    if len(xs) < 3:
        return None
    d = sub[ys, xs].astype(np.float64)
    # Pixel coordinates centred on the image keep the normal equations well conditioned.
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    design = np.stack([xs * stride - cx, ys * stride - cy, np.ones(len(xs))], axis=1)
    keep = np.ones(len(d), bool)
    for _ in range(iterations):
        coef = _plane_fit(design, d, keep)
        new_keep = d - design @ coef > -tolerance
        if new_keep.sum() < 3 or (new_keep == keep).all():
            break
        keep = new_keep
    row = coef[0] * (np.arange(w, dtype=np.float64) - cx)
    col = coef[1] * (np.arange(h, dtype=np.float64) - cy) + coef[2]
    return (row[None, :] + col[:, None]).astype(np.float32)


def _plane_fit(design: np.ndarray, d: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Least-squares ``coef`` of ``d ≈ design @ coef`` over the ``keep`` rows; ``design [N, 3]``.

    The 3×3 normal equations, with ``keep`` as 0/1 weights rather than a copy of the kept
    rows: a fraction of ``lstsq``'s cost (an SVD of the ``[N, 3]`` matrix) for the same
    plane. Collinear points (a singular system) fall back to ``lstsq``'s minimum-norm answer.
    """
    weighted = design * keep[:, None]
    gram = weighted.T @ design
    if np.linalg.cond(gram) > 1e12:
        return np.linalg.lstsq(design[keep], d[keep], rcond=None)[0]
    return np.linalg.solve(gram, weighted.T @ d)


def grasp_prior_map(prior: np.ndarray, depth: np.ndarray, height: int, width: int) -> np.ndarray:
    """Eq. 1's ``M_g`` for one image ``[H, W] float32`` in [0, 1].

    The dataset-level prior density (where successful grasps were) times a
    local-geometry term: pixels standing above the support surface
    (:func:`support_surface`) by more than 5 mm are graspable material; the
    table and holes are not.
    """
    spatial = cv2.resize(prior, (width, height), interpolation=cv2.INTER_LINEAR)
    valid = depth > 0
    support = support_surface(depth)
    if support is not None:
        raised = (valid & (depth < support - 0.005)).astype(np.float32)
        raised = cv2.GaussianBlur(raised, (0, 0), 2.0)
    else:
        raised = np.ones((height, width), np.float32)
    return np.clip(0.5 * spatial + 0.5 * raised, 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------------------------------------
# The network input (Eq. 1)
# ---------------------------------------------------------------------------------------------


def load_grasp_prior(path: str) -> np.ndarray:
    """The ``[G, G] float32`` grasp-prior table at ``path`` (:func:`grasp_prior_from_grasps`).

    The one reader of the prior file (``data_pipeline.formats.native.GRASP_PRIOR_FILE``), wherever
    it lies: a dataset folder, a run folder, beside an exported model. A missing file gives a
    uniform ``[64, 64]`` prior, logged: data without one (the public formats) then get the local
    geometry term of M_g only. A file that cannot be read, or is not a finite 2-D table, raises
    :class:`~jgrasp.core.errors.UserError` naming it.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        logging.warning(
            "%s not found: using a uniform grasp prior (M_g = local geometry term only).", path
        )
        return np.ones((UNIFORM_PRIOR_SIDE, UNIFORM_PRIOR_SIDE), np.float32)
    try:
        prior = np.load(path)
    except (OSError, ValueError) as e:
        raise UserError(f"{path}: cannot read the grasp prior: {e}") from e
    if prior.ndim != 2 or not np.isfinite(prior).all():
        raise UserError(
            f"{path}: grasp prior must be a finite [G, G] array, got shape {prior.shape}"
        )
    return prior.astype(np.float32)


def normalised_depth(
    depth: np.ndarray, scale: float, clip: float, region: np.ndarray | None = None
) -> np.ndarray:
    """``[H, W]`` metres -> relative depth channel (see module docstring); holes (≤ 0) -> 0.

    ``region`` ``[H, W] bool`` (default: everywhere) limits the pixels the median is taken over.
    """
    valid = depth > 0 if region is None else (depth > 0) & region
    if not valid.any():
        return np.zeros_like(depth, np.float32)
    median = float(np.median(depth[valid]))
    d = np.clip((depth - median) / scale, -clip, clip)
    return np.where(depth > 0, d, 0.0).astype(np.float32)


def input_channels(
    rgb: np.ndarray,
    depth: np.ndarray,
    data_cfg: ml_collections.ConfigDict,
    prior: np.ndarray | None,
    region: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 1's ``S`` of one image at its own resolution: ``[H, W, C] float32``.

    ``C`` and the channel order are ``data_cfg.channels``' set (see the module docstring).

    Args:
      rgb: ``[H, W, 3] uint8``.
      depth: ``[H, W] float32`` metres, 0 = hole.
      prior: grasp-prior table over normalised image coordinates (any shape, resized to
        ``H × W``), needed for ``"full"``.
      region: ``[H, W] bool`` pixels that show the scene (the depth median is taken there).
    """
    names = data_config.CHANNEL_SETS[data_cfg.channels]
    h, w = depth.shape
    out = np.empty((h, w, len(names)), np.float32)
    np.multiply(rgb, np.float32(1.0 / 255.0), out=out[..., :3])
    if "depth" in names:
        out[..., names.index("depth")] = normalised_depth(
            depth, data_cfg.depth_scale, data_cfg.depth_clip, region
        )
    if "edge" in names:
        out[..., names.index("edge")] = edge_map(rgb, depth)
    if "prior" in names:
        out[..., names.index("prior")] = grasp_prior_map(prior, depth, h, w)
    return out


def observation_to_input(
    rgb: np.ndarray,
    depth: np.ndarray,
    affine: augment.Affine,
    data_cfg: ml_collections.ConfigDict,
    prior: np.ndarray | None,
    *,
    aug: augment.Augmentation | None = None,
    rng: np.random.Generator | None = None,
    size: int | None = None,
) -> np.ndarray:
    """Resamples an observation through ``affine`` and computes Eq. 1 there: ``[S, S, C] float32``.

    ``S`` is ``size`` (default ``data_cfg.image_size``; a training crop passes its side).

    The derived channels are computed in the network's input frame, after the
    warp, so their cost per batch does not depend on the camera resolution
    and inference (:func:`data_pipeline.pipeline.preprocess`) does exactly the same. To keep
    the letterbox/rotation border from making edges, RGB and depth are resampled
    with replicated borders and the pixels outside the source are set to
    ``pad_value`` only at the end. Depth is resampled nearest-neighbour (no
    blending of holes with readings). Colour jitter and depth noise (``aug``,
    ``rng``) act on the resampled observation, before M_e and M_g see it.
    """
    size = int(data_cfg.image_size if size is None else size)
    h, w = depth.shape
    aug = augment.Augmentation() if aug is None else aug
    rgb_in = augment.jitter_colour(augment.warp_image(rgb, affine, size, border="replicate"), aug)
    depth_in = augment.warp_image(depth, affine, size, border="replicate", nearest=True)
    if rng is not None:
        depth_in = augment.noisy_depth(depth_in, aug, rng)
    prior_in = None
    if prior is not None and "prior" in data_config.CHANNEL_SETS[data_cfg.channels]:
        gh, gw = prior.shape  # the table spans the image: table px -> image px is a pure scale
        table_to_input = augment.compose(affine, [[w / gw, 0.0, 0.0], [0.0, h / gh, 0.0]])
        prior_in = augment.warp_image(
            prior.astype(np.float32), table_to_input, size, border="replicate"
        )
    inside = augment.inside_mask(h, w, affine, size)
    image = input_channels(rgb_in, depth_in, data_cfg, prior_in, region=inside)
    image[~inside] = data_cfg.pad_value
    return image
