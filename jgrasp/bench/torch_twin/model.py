"""The twin of :class:`jgrasp.model.detector.GraspDetector`: same network, PyTorch modules.

``GraspDetectorTwin(images [B, S, S, C_in] NHWC float32) -> (raw [B, P, C + 9] float32, aux)``
with ``aux["attention"]``, ``aux["attention_logits"]`` ``[B, P]`` float32 (``None``
without spatial attention), exactly our model's outputs. Inside it runs NCHW: the
NHWC input permuted is a ``channels_last`` NCHW tensor, so with
``model.to(memory_format=torch.channels_last)`` no layout copy is made.

Widths and depths are resolved by our own :func:`jgrasp.model.detector.build_model`,
so both sides always build the same architecture from one config.
"""

from __future__ import annotations

import torch
from torch import nn

from jgrasp.bench.torch_twin import blocks
from jgrasp.core import grid
from jgrasp.model import config as model_config
from jgrasp.model import detector
from jgrasp.ops.kernels import Kernels

# config.model fields the twin reads (any supported value). Those marked init only set initial
# values that the converter overwrites with ours, so every value of them is mirrored.
MIRRORED = frozenset(
    {
        "variant",
        "depth_multiple",
        "width_multiple",
        "backbone_widths",
        "backbone_depths",
        "neck_widths",
        "neck_depth",
        "norm_groups",
        *model_config.PAPER_MODULES,
        "channel_attention_reduction",
        "spatial_attention_kernel",
        "fusion_downsample",
        "gradient_gamma_init",  # init only
        "context_window",
        "context_key_reduction",
        "context_beta_init",  # init only
        "context_residual",
        "rotation_orientations",
        "rotation_kernel",
        "rotation_weights",
        "rotation_fold",
        "head_obj_prior",  # init only
        "head_log_size_init",  # init only
    }
)
# Fields that pick how our side computes, not what: the twin has torch's kernels.
IGNORED = frozenset({"conv_impl", "norm_impl"})


def check_supported(model_cfg) -> None:
    """Raises ``NotImplementedError`` naming a ``config.model`` field the twin does not mirror.

    ``compute_dtype`` and ``conv_precision`` must be ``"float32"`` (the benchmark runs the
    twin under ``torch.autocast`` for bfloat16 instead); any field not in :data:`MIRRORED` or
    :data:`IGNORED` must keep its default value.
    """
    for name, flag in (("compute_dtype", "--dtype"), ("conv_precision", "--conv-precision")):
        if model_cfg.get(name, "float32") != "float32":
            raise NotImplementedError(
                f"model.{name}={model_cfg[name]!r}: the torch twin is built float32; run it "
                f"under torch.autocast (jgrasp.bench.torch_step {flag} bfloat16) instead"
            )
    defaults = model_config.model_default()
    for name, value in model_cfg.items():
        if name in MIRRORED or name in IGNORED or name in ("compute_dtype", "conv_precision"):
            continue
        if name not in defaults or value != defaults[name]:
            raise NotImplementedError(
                f"model.{name}={value!r} is not mirrored by the torch twin "
                "(jgrasp/bench/torch_twin/model.py): keep its default or add it to the twin"
            )


class GraspDetectorTwin(nn.Module):
    """Backbone -> Eq. 5-8 -> C3 neck -> Eq. 10-12 -> head, module names as in our flax tree."""

    def __init__(self, model_cfg, num_classes: int, in_channels: int):
        super().__init__()
        check_supported(model_cfg)
        ours = detector.build_model(model_cfg, num_classes, Kernels())  # resolved sizes
        cfg, groups = model_cfg, model_cfg.norm_groups
        bw, nw, levels = ours.backbone_widths, ours.neck_widths, range(len(grid.STRIDES))
        self.cfg = cfg
        self.backbone = blocks.CSPBackbone(in_channels, bw, ours.backbone_depths, groups)
        self.scale_coding = blocks.ScaleCoding(bw[2:], nw, cfg.scale_coding, groups)
        for level in levels:
            c = nw[level]
            if cfg.channel_attention:
                att = blocks.ChannelAttention(c, cfg.channel_attention_reduction)
                self.add_module(f"channel_att{level}", att)
            if cfg.spatial_attention:
                att = blocks.SpatialAttention(cfg.spatial_attention_kernel)
                self.add_module(f"spatial_att{level}", att)
        if cfg.weighted_fusion:
            self.fusion = blocks.WeightedFusion(nw, cfg.fusion_downsample, groups)
        for level in levels:
            c = nw[level]
            self.add_module(f"neck{level}", blocks.C3(c, c, ours.neck_depth, False, groups))
            if cfg.gradient_enhance:
                enhance = blocks.GradientEnhance(c, cfg.gradient_gamma_init)
                self.add_module(f"enhance{level}", enhance)
            if cfg.context_compensation:
                context = blocks.ContextCompensation(
                    c,
                    cfg.context_window,
                    cfg.context_key_reduction,
                    cfg.context_beta_init,
                    cfg.context_residual,
                )
                self.add_module(f"context{level}", context)
            if cfg.rotation_aggregation:
                rotation = blocks.RotationAggregation(
                    c,
                    cfg.rotation_orientations,
                    cfg.rotation_kernel,
                    cfg.rotation_weights,
                    cfg.rotation_fold,
                    groups,
                )
                self.add_module(f"rotation{level}", rotation)
            self.add_module(f"head{level}", blocks.GraspHead(c, grid.num_channels(num_classes)))
        self.levels = len(levels)

    def _optional(self, name: str, level: int):
        return getattr(self, f"{name}{level}", None)

    def forward(self, images: torch.Tensor):
        if images.ndim != 4 or images.shape[1] != images.shape[2] or images.shape[1] % 32:
            raise ValueError(
                f"images must be [B, S, S, C] with S a multiple of 32, got {images.shape}"
            )
        x = images.permute(0, 3, 1, 2)  # NHWC memory, NCHW view: channels_last
        feats = self.scale_coding(self.backbone(x))
        attended, att_logits = [], []
        for level, f in enumerate(feats):
            if self.cfg.channel_attention:
                f = self._optional("channel_att", level)(f)
            if self.cfg.spatial_attention:
                f, logits = self._optional("spatial_att", level)(f)
                att_logits.append(logits.reshape(logits.shape[0], -1))
            attended.append(f)
        feats = self.fusion(attended) if self.cfg.weighted_fusion else attended
        raws = []
        for level, f in enumerate(feats):
            f = getattr(self, f"neck{level}")(f)
            for name in ("enhance", "context", "rotation"):
                block = self._optional(name, level)
                if block is not None:
                    f = block(f)
            raws.append(getattr(self, f"head{level}")(f))
        raw = torch.cat(raws, dim=1)
        if not att_logits:
            return raw, {"attention": None, "attention_logits": None}
        logits = torch.cat(att_logits, dim=1).float()
        return raw, {"attention": torch.sigmoid(logits), "attention_logits": logits}
