"""Defaults of the ``model`` and ``loss`` config sections (owned by the model stage).

Every paper module has its own on/off switch, so the ablation table is one
sweep over booleans, and every switch off gives the plain baseline: a CSP
(YOLOv5-like) backbone, a per-level 3x3 projection and C3 block, and the
anchor-free head. Turning a module off removes its parameters.

The input channel count is not a field: ``build_model`` infers it from the
images at ``init`` (the caller chooses ``config.data.channels``), and the
number of classes comes from ``config.data.num_classes``.
"""

from __future__ import annotations

import math

import ml_collections
from ml_collections import config_dict

# The ``config.model`` switch of each paper module (Eq. 5, 6, 7, 8, 10, 11, 12), in network order.
PAPER_MODULES = (
    "scale_coding",
    "channel_attention",
    "spatial_attention",
    "weighted_fusion",
    "gradient_enhance",
    "context_compensation",
    "rotation_aggregation",
)

# YOLOv5's compound scaling: variant -> (depth_multiple, width_multiple).
VARIANTS: dict[str, tuple[float, float]] = {
    "n": (0.33, 0.25),
    "s": (0.33, 0.50),
    "m": (0.67, 0.75),
}


def model_default() -> ml_collections.ConfigDict:
    """``config.model``: architecture, paper-module switches and numerics."""
    c = ml_collections.ConfigDict()
    # --- size ---------------------------------------------------------------
    c.variant = "s"  # "n" | "s" | "m", see VARIANTS
    # None -> the variant's multiplier; set a float to override (e.g. tiny tests).
    c.depth_multiple = config_dict.placeholder(float)
    c.width_multiple = config_dict.placeholder(float)
    # YOLOv5 base widths: stem, stride 4, 8, 16, 32 (scaled by width_multiple).
    c.backbone_widths = (64, 128, 256, 512, 1024)
    # C3 repeats at strides 4, 8, 16, 32 (scaled by depth_multiple).
    c.backbone_depths = (3, 6, 9, 3)
    # Neck/head width of the stride 8, 16, 32 levels (scaled by width_multiple); chosen so the full
    # model matches YOLOv5's sizes: n 1.82M (v5n 1.9M), s 7.24M (v5s 7.2M), m 19.6M (v5m 21.2M).
    c.neck_widths = (256, 320, 448)
    c.neck_depth = 3  # bottlenecks in each level's C3 (scaled by depth_multiple)
    c.norm_groups = 16  # GroupNorm groups (gcd with the channel count is used)
    # --- numerics -----------------------------------------------------------
    c.compute_dtype = "float32"  # "float32" | "bfloat16"; parameters stay float32
    # Kernels (jgrasp.ops.kernels): convolutions "xla" | "onednn" (oneDNN through XLA FFI, CPU),
    # GroupNorm + SiLU and Eq. 11's window aggregation "xla" | "native" (jgrasp's fused CPU
    # kernels); "auto": the native kernel on an AVX-512 or AVX2 + FMA CPU where the library is
    # built, else XLA, with one log line.
    # Same function, different rounding: runs are bitwise reproducible for one setting and CPU.
    c.conv_impl = "auto"
    c.norm_impl = "auto"
    # "bfloat16": float32 convolutions whose operands (and output gradient) are rounded to
    # bfloat16, accumulated in float32 (jgrasp.ops.conv); faster only where oneDNN has bfloat16
    # kernels (avx512_bf16, AMX), elsewhere the same rounding, no faster (untimed there).
    # "auto": bfloat16 with oneDNN convolutions on a CPU with bfloat16 multipliers, else
    # float32 (jgrasp.ops.kernels.bfloat16_operands_pay; the quickstart's setting).
    c.conv_precision = "float32"

    # --- Eq. 5 scale coding: F_l = φ(W3*X_l + b) + Up(W1*X_{l+1}) ------------
    c.scale_coding = True
    # --- Eq. 6 channel attention --------------------------------------------
    c.channel_attention = True
    c.channel_attention_reduction = 16  # hidden width of the shared MLP = C / r (>= 8)
    # --- Eq. 7 spatial attention (map returned in aux for L_att) ------------
    c.spatial_attention = True
    c.spatial_attention_kernel = 7
    # --- Eq. 8 bidirectional softmax-weighted fusion -------------------------
    c.weighted_fusion = True
    c.fusion_downsample = "avg_pool"  # "avg_pool" | "strided_conv": ψ_k's resize from a finer level
    # --- Eq. 10 gradient-enhanced features -----------------------------------
    c.gradient_enhance = True
    c.gradient_gamma_init = 0.1  # initial γ1, γ2 (per channel)
    # --- Eq. 11 context compensation ------------------------------------------
    c.context_compensation = True
    c.context_window = 3  # k: the k x k neighbourhood R(p)
    c.context_key_reduction = 8  # query/key width = C / reduction (>= 8), κ_pq = <q_p, k_q>/sqrt(d)
    c.context_beta_init = 1.0  # initial temperature β (learned)
    c.context_residual = True  # H = E + Eq.11(E) instead of Eq.11(E) alone
    # --- Eq. 12 rotation-kernel aggregation -----------------------------------
    c.rotation_aggregation = True
    c.rotation_orientations = 8  # K: kernels rotated by 2πk/K
    c.rotation_kernel = 3
    # "global": learned ω_k | "spatial": ω_k(p) from a 1x1 conv (the paper's ω_k^(θ)). "global" by
    # default: "spatial" measures the same at equal steps and less at equal wall time (its step
    # costs ~1.5x; README § Results, "Eq. 12 with per-location weights")
    c.rotation_weights = "global"
    c.rotation_fold = True  # global ω: one conv with Σ ω_k R_k W instead of K convs (same result)
    # --- head -----------------------------------------------------------------
    c.head_obj_prior = 0.01  # initial objectness probability
    c.head_log_size_init = math.log(4.0)  # initial log(w/s), log(h/s): mid-range of a level
    # K > 0: the head also classifies 2θ into K bins (aux["angle_logits"], loss.angle_bin_*), and
    # inference takes the angle from their mode instead of the regressed (sin 2θ, cos 2θ)
    # (jgrasp.core.grid.fold_angle_bins). 0 = off (the paper's regression alone).
    c.angle_bins = 0
    return c


def loss_default() -> ml_collections.ConfigDict:
    """``config.loss``: weights of Eq. 9 (λ) and Eq. 13 (η) and loss shapes."""
    c = ml_collections.ConfigDict()
    # Eq. 9: λ1 L_cls + λ2 L_obj + λ3 L_box + λ4 L_ang + λ5 L_att
    # λ1. L_cls is a mean over the C classes, so its gradient per logit is λ1/C: YOLOv5's 0.5 left
    # the 5-class head barely past its prior on a short run; 2.5 is a sum over classes at 0.5
    # (chosen by the side-by-side runs in README § Results).
    c.cls_weight = 2.5
    c.obj_weight = 1.0  # λ2
    c.box_weight = 1.0  # λ3 (L_box = η1 centre + η2 size)
    c.angle_weight = 1.0  # λ4 (L_ang = η3 angle)
    c.att_weight = 0.25  # λ5
    # λ6: L1 on the offset from each grasp to its object's centre (not in the paper; 0 = off),
    # what eval.group_radius needs to keep one grasp per object.
    c.object_centre_weight = 0.0
    # Eq. 13
    c.center_weight = 1.0  # η1: ‖ĉ − c‖² on decoded offsets, cells
    c.size_weight = 1.0  # η2: ‖ŝ − s‖₁ on log sizes
    c.angle_term_weight = 1.0  # η3: |1 − cos(2θ̂ − 2θ)|
    # With model.angle_bins > 0: λ_bin · cross-entropy of the angle bins against a circular
    # Gaussian of σ bins around the target's 2θ (jgrasp.core.grid.encode_angle_bins), on positives.
    c.angle_bin_weight = 1.0
    c.angle_bin_sigma = 1.0
    # IoU-aware rotated box term (jgrasp.train.box_gaussian), added to L_box as η4 · ℓ:
    c.box_iou = (
        "none"  # "none" (Eq. 13 only, the paper) | "probiou" (1 − ProbIoU) | "kld" (MMRotate KLD)
    )
    c.iou_term_weight = 1.0  # η4 (only read when box_iou != "none"); η1 = η2 = 0 leaves ℓ alone
    # objectness target at positives: "binary" (1) | "probiou" (detached ProbIoU of the prediction)
    c.obj_target = "binary"
    # positives: "rule" (data_pipeline.targets, fixed before training) | "tal" (task-aligned, in
    # the loss, jgrasp.train.assign; needs data.targets.max_gt > 0)
    c.assigner = "rule"
    c.tal_topk = 10  # TAL: candidates kept per ground-truth grasp
    c.tal_alpha = 0.5  # TAL metric score^α · ProbIoU^β (YOLOv8's α, β)
    c.tal_beta = 6.0
    # rule assigner: regress a positive towards its cell's alternative grasp in another direction
    # where the prediction overlaps that one more (data_pipeline.targets rule 4; False: always the
    # grasp the claim priority kept, the paper's single target)
    c.alternative_targets = False
    # objectness / class
    c.obj_loss = "bce"  # "bce" | "focal"
    c.cls_loss = "bce"  # "bce" | "focal" (sigmoid per class, one-hot targets)
    c.focal_gamma = 1.5
    c.focal_alpha = 0.25  # focal α for positives (1 − α for negatives); < 0 disables
    c.label_smoothing = 0.0  # class targets 1 − ε/2 and ε/2
    c.obj_level_balance = (
        4.0,
        1.0,
        0.4,
    )  # YOLOv5's per-level objectness weights (strides 8, 16, 32)
    # Eq. 9 attention consistency
    c.attention_loss = True
    c.att_loss = "bce"  # "bce" | "l2"
    return c


def resolve_multipliers(model_cfg) -> tuple[float, float]:
    """``(depth_multiple, width_multiple)`` of a model config, variant defaults filled in."""
    if model_cfg.variant not in VARIANTS:
        raise ValueError(
            f"model.variant must be one of {sorted(VARIANTS)}, got {model_cfg.variant!r}"
        )
    depth, width = VARIANTS[model_cfg.variant]
    if model_cfg.get("depth_multiple") is not None:
        depth = float(model_cfg.depth_multiple)
    if model_cfg.get("width_multiple") is not None:
        width = float(model_cfg.width_multiple)
    return depth, width
