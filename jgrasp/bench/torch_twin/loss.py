"""The twin of :func:`jgrasp.train.losses.total_loss` (Eq. 9 with Eq. 13) for one batch.

Same inputs as ours: ``raw [B, P, C + 9]`` (grid.py channel layout), the model's
aux dict and the batch's targets ``{obj [B,P], cls [B,P] int, box [B,P,4],
angle [B,P,2], objc [B,P,2], weight [B,P], att [B,P]}`` as torch tensors; returns
``(loss, terms)`` with the same scalar terms (``cls, obj, box, center, size,
iou, angle, att, object, angle_bins, num_pos, loss``). Mirrored: the default ``config.loss`` (rule
assigner, BCE objectness and classes, Eq. 13 box terms without an IoU term,
binary objectness targets), any ``*_weight``, ``obj_level_balance``,
``label_smoothing``, ``att_loss`` ``"bce" | "l2"`` and the object-centre term
(``object_centre_weight``, targets ``objc [B,P,2]``).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from jgrasp.core import grid

_EPS = 1e-7  # as jgrasp.train.losses

# Options whose other values the twin does not compute (field -> the one mirrored value).
_REQUIRED = {
    "assigner": "rule",
    "box_iou": "none",
    "obj_target": "binary",
    "cls_loss": "bce",
    "obj_loss": "bce",
    "alternative_targets": False,
}


def check_supported(loss_cfg) -> None:
    """Raises ``NotImplementedError`` naming a ``config.loss`` option the twin does not mirror."""
    for name, value in _REQUIRED.items():
        if loss_cfg.get(name, value) != value:
            raise NotImplementedError(
                f"loss.{name}={loss_cfg[name]!r} is not mirrored by the torch twin "
                f"(jgrasp/bench/torch_twin/loss.py): only {value!r}"
            )
    if loss_cfg.att_loss not in ("bce", "l2"):
        raise ValueError(f"loss.att_loss must be 'bce' or 'l2', got {loss_cfg.att_loss!r}")


class TotalLossTwin(nn.Module):
    """Eq. 9 for ``image_size`` px inputs (fixes ``P`` and the per-level objectness weights)."""

    def __init__(self, loss_cfg, image_size: int):
        super().__init__()
        check_supported(loss_cfg)
        self.cfg = loss_cfg.to_dict() if hasattr(loss_cfg, "to_dict") else dict(loss_cfg)
        levels = grid.location_table(image_size)["level"]
        counts = np.bincount(levels, minlength=len(grid.STRIDES)).astype(np.float32)
        balance = np.asarray(loss_cfg.obj_level_balance, np.float32)
        if balance.shape != (len(grid.STRIDES),):
            raise ValueError(
                f"loss.obj_level_balance needs {len(grid.STRIDES)} values, got {balance.tolist()}"
            )
        per_location = torch.from_numpy(balance[levels] / counts[levels])  # [P]
        self.register_buffer("per_location", per_location, persistent=False)

    def forward(self, raw, aux, targets):
        c = self.cfg
        raw = raw.float()
        b = raw.shape[0]
        head = grid.split_head(raw)  # plain slicing: works on torch tensors
        cls_logits, obj_logits = head["cls"], head["obj"]
        num_classes = cls_logits.shape[-1]
        offsets = 2.0 * torch.sigmoid(head["offset"]) - 0.5  # cells
        log_size, vec = head["log_size"], head["angle"]

        obj_t = targets["obj"].float()
        pos_w = targets["weight"].float()
        num_pos = (pos_w > 0).float().sum()
        norm = num_pos.clamp(min=1.0)

        box_t = targets["box"].float()
        center = c["center_weight"] * (offsets - box_t[..., :2]).square().sum(-1)
        size = c["size_weight"] * (log_size - box_t[..., 2:]).abs().sum(-1)
        unit = vec * torch.rsqrt(vec.square().sum(-1, keepdim=True) + _EPS)
        cos_diff = (unit * targets["angle"].float()).sum(-1)
        angle = c["angle_term_weight"] * (1.0 - cos_diff).abs()
        center_l = (pos_w * center).sum() / norm
        size_l = (pos_w * size).sum() / norm
        angle_l = (pos_w * angle).sum() / norm
        iou_l = torch.zeros((), device=raw.device)

        eps = c["label_smoothing"]
        onehot = F.one_hot(targets["cls"].long(), num_classes).float() * (1.0 - eps) + 0.5 * eps
        cls_el = F.binary_cross_entropy_with_logits(cls_logits, onehot, reduction="none")
        cls_l = (pos_w * cls_el.mean(-1)).sum() / norm

        obj_w = torch.where(obj_t > 0, pos_w, torch.ones_like(pos_w))
        obj_el = F.binary_cross_entropy_with_logits(obj_logits, obj_t, reduction="none")
        obj_l = (obj_w * obj_el * self.per_location).sum() / b

        objc_l = torch.zeros((), device=raw.device)
        objc_weight = float(c.get("object_centre_weight", 0.0))
        if "objc" in targets and objc_weight != 0:  # as jgrasp.train.losses: 0 skips it
            objc_el = (head["object"] - targets["objc"].float()).abs().sum(-1)
            objc_l = (pos_w * objc_el).sum() / norm

        att_l = torch.zeros((), device=raw.device)
        attention = aux.get("attention") if aux else None
        if c["attention_loss"] and attention is not None:
            att_t = targets["att"].float()
            if c["att_loss"] == "bce":
                logits = aux["attention_logits"].float()
                att_l = F.binary_cross_entropy_with_logits(logits, att_t)
            else:
                att_l = (attention.float() - att_t).square().mean()

        box_l = center_l + size_l + iou_l
        loss = (
            c["cls_weight"] * cls_l
            + c["obj_weight"] * obj_l
            + c["box_weight"] * box_l
            + c["angle_weight"] * angle_l
            + c["att_weight"] * att_l
            + objc_weight * objc_l
        )
        terms = {
            "loss": loss,
            "cls": cls_l,
            "obj": obj_l,
            "box": box_l,
            "center": center_l,
            "size": size_l,
            "iou": iou_l,
            "angle": angle_l,
            "att": att_l,
            "object": objc_l,
            # The twin's model has no angle bins (model.angle_bins is not mirrored): always 0.
            "angle_bins": torch.zeros_like(loss),
            "num_pos": num_pos,
        }
        return loss, terms
