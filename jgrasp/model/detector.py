"""The grasp detector: backbone -> paper neck (Eq. 5-8, 10-12) -> anchor-free head.

Per level ``l`` (strides 8, 16, 32)::

    X_l  = CSP backbone                                    (backbone.py)
    F_l  = Eq. 5 scale coding of X_l, X_{l+1}              (scale_coding.py)
    F_l  = Eq. 6 channel attention, Eq. 7 spatial attention (attention.py) -> S_l in aux
    F̃_l  = Eq. 8 softmax-weighted fusion of F_{l-1}, F_l, F_{l+1}  (fusion.py)
    N_l  = C3 block (the YOLO neck block, always on)
    E_l  = Eq. 10 gradient enhancement                     (enhance.py)
    H_l  = Eq. 11 context compensation                     (context.py)
    R_l  = Eq. 12 rotation-kernel aggregation              (rotation.py)
    raw_l = head                                           (head.py)

Each paper module has a switch in ``config.model``; a switched-off module is
skipped and has no parameters, so "all off" is the baseline CSP backbone +
per-level 3x3 projection + C3 + head (no cross-level path: the pyramid is the
paper's contribution being ablated).

No BatchNorm: GroupNorm everywhere, parameters are the only state. Shapes are
static apart from the batch; the input side must be a multiple of 32.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jgrasp.core import grid
from jgrasp.model import config as model_config
from jgrasp.model.attention import ChannelAttention, SpatialAttention
from jgrasp.model.backbone import C3, CSPBackbone
from jgrasp.model.context import ContextCompensation
from jgrasp.model.enhance import GradientEnhance
from jgrasp.model.fusion import WeightedFusion
from jgrasp.model.head import AngleBinHead, GraspHead
from jgrasp.model.layers import make_divisible, scaled_depth
from jgrasp.model.rotation import RotationAggregation
from jgrasp.model.scale_coding import ScaleCoding
from jgrasp.ops import kernels as kernels_lib
from jgrasp.ops.kernels import Kernels

Dtype = Any

_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


class GraspDetector(nn.Module):
    """``images [B, S, S, C_in] -> (raw [B, P, num_classes + 9] float32, aux)``.

    ``aux["attention"]``: ``[B, P]`` float32 spatial-attention maps ``S_l`` of
    the three levels (sigmoid, in [0, 1]) flattened like the targets, and
    ``aux["attention_logits"]`` the same before the sigmoid; both ``None``
    when spatial attention is off. With ``cfg.angle_bins = K > 0`` also
    ``aux["angle_logits"]``: ``[B, P, K]`` float32 logits over the bins of ``2θ``
    (:func:`inference_raw` folds them into the angle channels).

    Attributes are the resolved architecture (see :func:`build_model`).
    """

    num_classes: int
    backbone_widths: Sequence[int]
    backbone_depths: Sequence[int]
    neck_widths: Sequence[int]
    neck_depth: int
    cfg: Any  # the model ConfigDict (switches and module hyper-parameters), read-only
    dtype: Dtype = jnp.float32
    kernels: Kernels = Kernels()  # resolved jgrasp.ops.kernels (conv, GroupNorm)

    @nn.compact
    def __call__(self, images):
        if images.ndim != 4 or images.shape[1] != images.shape[2] or images.shape[1] % 32:
            raise ValueError(
                f"images must be [B, S, S, C] with S a multiple of 32, got {images.shape}"
            )
        cfg, groups, dtype = self.cfg, self.cfg.norm_groups, self.dtype
        kw = dict(kernels=self.kernels)
        x = images.astype(dtype)
        feats = CSPBackbone(
            self.backbone_widths, self.backbone_depths, groups, dtype, name="backbone", **kw
        )(x)
        feats = ScaleCoding(
            self.neck_widths,
            lateral=cfg.scale_coding,
            groups=groups,
            dtype=dtype,
            name="scale_coding",
            **kw,
        )(feats)

        att_logits = []
        attended = []
        for level, f in enumerate(feats):
            if cfg.channel_attention:
                f = ChannelAttention(
                    cfg.channel_attention_reduction, dtype=dtype, name=f"channel_att{level}"
                )(f)
            if cfg.spatial_attention:
                f, logits = SpatialAttention(
                    cfg.spatial_attention_kernel, dtype=dtype, name=f"spatial_att{level}", **kw
                )(f)
                att_logits.append(logits.reshape(logits.shape[0], -1))
            attended.append(f)
        feats = tuple(attended)

        if cfg.weighted_fusion:
            feats = WeightedFusion(cfg.fusion_downsample, groups, dtype, name="fusion", **kw)(feats)

        raws, angle_logits = [], []
        for level, f in enumerate(feats):
            f = C3(
                self.neck_widths[level],
                self.neck_depth,
                shortcut=False,
                groups=groups,
                dtype=dtype,
                name=f"neck{level}",
                **kw,
            )(f)
            if cfg.gradient_enhance:
                f = GradientEnhance(cfg.gradient_gamma_init, name=f"enhance{level}")(f)
            if cfg.context_compensation:
                f = ContextCompensation(
                    cfg.context_window,
                    cfg.context_key_reduction,
                    beta_init=cfg.context_beta_init,
                    residual=cfg.context_residual,
                    dtype=dtype,
                    name=f"context{level}",
                    **kw,
                )(f)
            if cfg.rotation_aggregation:
                f = RotationAggregation(
                    cfg.rotation_orientations,
                    cfg.rotation_kernel,
                    cfg.rotation_weights,
                    cfg.rotation_fold,
                    groups,
                    dtype,
                    name=f"rotation{level}",
                    **kw,
                )(f)
            raws.append(
                GraspHead(
                    self.num_classes,
                    cfg.head_obj_prior,
                    cfg.head_log_size_init,
                    dtype,
                    name=f"head{level}",
                    **kw,
                )(f)
            )
            if cfg.get("angle_bins", 0):
                angle_logits.append(
                    AngleBinHead(cfg.angle_bins, dtype, name=f"angle_bins{level}", **kw)(f)
                )

        raw = jnp.concatenate(raws, axis=1)
        if att_logits:
            logits = jnp.concatenate(att_logits, axis=1).astype(jnp.float32)
            aux = {"attention": nn.sigmoid(logits), "attention_logits": logits}
        else:
            aux = {"attention": None, "attention_logits": None}
        if angle_logits:
            aux["angle_logits"] = jnp.concatenate(angle_logits, axis=1)
        return raw, aux


def inference_raw(model, params, images):
    """``images -> raw [B, P, C + 9]`` float32 as every decoder reads it (evaluation, export, the
    predictor): the head's output, with the angle channels taken from the angle bins' mode when the
    model has them (:func:`jgrasp.core.grid.fold_angle_bins`)."""
    raw, aux = model.apply({"params": params}, images)
    if aux.get("angle_logits") is not None:
        raw = grid.fold_angle_bins(raw, aux["angle_logits"])
    return raw


def build_model(model_cfg, num_classes: int, kernels: Kernels | None = None) -> GraspDetector:
    """The detector for ``config.model`` and ``num_classes`` (input channels are inferred at init).

    Usage::

        model = build_model(config.model, config.data.num_classes)
        params = model.init(key, images)["params"]
        raw, aux = model.apply({"params": params}, images)

    ``kernels`` overrides ``config.model.conv_impl``, ``norm_impl`` and ``conv_precision``
    (export traces XLA's float32 convolutions, ``Kernels()``); else ``"auto"`` is resolved here
    (:func:`jgrasp.ops.kernels.resolve`), so the module holds resolved kernels.
    """
    if num_classes < 1:
        raise ValueError(f"num_classes must be >= 1, got {num_classes}")
    if model_cfg.compute_dtype not in _DTYPES:
        raise ValueError(
            f"model.compute_dtype must be one of {sorted(_DTYPES)}, got {model_cfg.compute_dtype!r}"
        )
    depth, width = model_config.resolve_multipliers(model_cfg)
    return GraspDetector(
        num_classes=num_classes,
        backbone_widths=tuple(make_divisible(c * width) for c in model_cfg.backbone_widths),
        backbone_depths=tuple(scaled_depth(n, depth) for n in model_cfg.backbone_depths),
        neck_widths=tuple(make_divisible(c * width) for c in model_cfg.neck_widths),
        neck_depth=scaled_depth(model_cfg.neck_depth, depth),
        # Immutable copy: linen module attributes must not change after construction.
        cfg=ml_collections.FrozenConfigDict(model_cfg),
        dtype=_DTYPES[model_cfg.compute_dtype],
        # .get: a run's config.json from before a setting existed lacks it; the kernels are not
        # part of the trained model.
        kernels=kernels
        or kernels_lib.resolve(
            model_cfg.get("conv_impl", "auto"),
            model_cfg.get("norm_impl", "auto"),
            model_cfg.get("conv_precision", "float32"),
        ),
    )


def parameter_count(params) -> int:
    """Total number of scalars in a parameter tree (arrays or ``ShapeDtypeStruct``)."""
    return int(sum(math.prod(p.shape) for p in jax.tree_util.tree_leaves(params)))


def _shapes_by_path(tree) -> dict[str, tuple[int, ...]]:
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {
        jax.tree_util.keystr(path, simple=True, separator="/"): tuple(np.shape(x))
        for path, x in leaves
    }


def check_params(
    model: GraspDetector, params, image_shape: tuple[int, int, int], source: str
) -> None:
    """Raises ``ValueError`` naming ``source`` unless ``params`` has exactly ``model``'s parameters.

    Compares parameter names and shapes. ``image_shape``: ``(S, S, C_in)`` of the
    inputs (fixes the stem's input channels). Catches a checkpoint written by another
    model version or config before ``apply`` fails deep inside a module.
    """
    expected = jax.eval_shape(
        lambda: model.init(jax.random.key(0), jnp.zeros((1, *image_shape), jnp.float32))
    )["params"]
    want, got = _shapes_by_path(expected), _shapes_by_path(params)
    missing = sorted(set(want) - set(got))
    unexpected = sorted(set(got) - set(want))
    reshaped = sorted(k for k in set(want) & set(got) if want[k] != got[k])
    if not (missing or unexpected or reshaped):
        return

    def first(names, describe=str):
        shown = ", ".join(describe(n) for n in names[:3])
        return shown + (f" and {len(names) - 3} more" if len(names) > 3 else "")

    problems = []
    if missing:
        problems.append(f"missing {len(missing)}: {first(missing)}")
    if unexpected:
        problems.append(f"unexpected {len(unexpected)}: {first(unexpected)}")
    if reshaped:
        problems.append(
            f"other shape {len(reshaped)}: "
            + first(reshaped, lambda k: f"{k} {got[k]} (model wants {want[k]})")
        )
    raise ValueError(
        f"{source}: parameters do not fit the model ({'; '.join(problems)}); "
        "the checkpoint was written by another model config or code version"
    )
