"""The twin's train step: forward, loss, backward and our optimiser, written for torch.

Mirrors :func:`jgrasp.train.step.make_train_step` with
:func:`jgrasp.train.state.make_optimizer` on one device:

* global-norm gradient clipping at ``optim.grad_clip_norm`` (``clip_grad_norm_``);
* AdamW (``b1, b2, eps``), decoupled weight decay on kernels only (``ndim > 1``,
  as :mod:`jgrasp.train.layout`'s ``"decay"`` group), lr = peak × our own
  warm-up/cosine factor of the step (:func:`jgrasp.train.state.lr_shape`, evaluated
  once here);
* the EMA of the parameters with decay ``min(ema_decay, (1 + t) / (10 + t))``.

``torch.AdamW`` decays ``p ← p (1 − lr·wd)`` before its Adam update, which is
optax's ``p ← p − lr (adam + wd·p)`` with both read at the old ``p``.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from data_pipeline import config as data_config
from jgrasp.bench.torch_twin import convert
from jgrasp.bench.torch_twin.loss import TotalLossTwin
from jgrasp.bench.torch_twin.model import GraspDetectorTwin
from jgrasp.train import state as state_lib

VERSION = torch.__version__


def set_threads(threads: int | None = None) -> int:
    """Sets torch's intra-op threads (default ``os.cpu_count()``) and returns the count in use."""
    torch.set_num_threads(int(threads or os.cpu_count() or 1))
    return torch.get_num_threads()


def to_torch(batch: dict) -> dict:
    """A numpy batch ``{"image": [B, S, S, C], "targets": {...}}`` -> torch tensors (no copy)."""
    return {
        "image": torch.from_numpy(batch["image"]),
        "targets": {k: torch.from_numpy(np.asarray(v)) for k, v in batch["targets"].items()},
    }


class TwinTrainer:
    """Holds the twin, its loss, optimiser, lr schedule and EMA; :meth:`step` is one train step.

    Args:
      model: :class:`~jgrasp.bench.torch_twin.model.GraspDetectorTwin` (weights loaded).
      loss: :class:`~jgrasp.bench.torch_twin.loss.TotalLossTwin`.
      optim_cfg: ``config.optim``; ``total_steps``: the schedule's length.
      autocast: ``None`` (float32) or ``torch.bfloat16`` (``torch.autocast`` on the CPU).
      compile: run forward + loss through ``torch.compile`` (backward compiled with it);
        if compiling fails, the first step falls back to eager and ``mode`` says why.
    """

    def __init__(self, model, loss, optim_cfg, total_steps: int, autocast=None, compile=False):
        self.model, self.loss, self.autocast = model, loss, autocast
        params = list(model.parameters())
        groups = [
            {"params": [p for p in params if p.ndim > 1], "weight_decay": optim_cfg.weight_decay},
            {"params": [p for p in params if p.ndim <= 1], "weight_decay": 0.0},
        ]
        kw = dict(lr=optim_cfg.lr, betas=(optim_cfg.b1, optim_cfg.b2), eps=optim_cfg.eps)
        try:
            self.optimizer = torch.optim.AdamW(groups, fused=True, **kw)
        except (RuntimeError, TypeError):  # no fused kernel for this build/device
            self.optimizer = torch.optim.AdamW(groups, foreach=True, **kw)
        shape = state_lib.lr_shape(optim_cfg, total_steps)
        factors = np.asarray(shape(np.arange(total_steps + 1)), np.float64).tolist()
        self.schedule = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda t: factors[min(t, len(factors) - 1)]
        )
        self.clip = float(optim_cfg.grad_clip_norm)
        self.ema_decay = optim_cfg.ema_decay
        self.params = params
        self.ema = [p.detach().clone() for p in params] if self.ema_decay is not None else None
        self.count = 0
        self._forward = torch.compile(self._loss, dynamic=False) if compile else self._loss
        self.mode = "torch.compile" if compile else "eager"

    def _loss(self, images, targets):
        raw, aux = self.model(images)
        return self.loss(raw, aux, targets)[0]

    def _forward_backward(self, images, targets):
        self.optimizer.zero_grad(set_to_none=True)
        enabled = self.autocast is not None
        with torch.autocast("cpu", dtype=self.autocast or torch.bfloat16, enabled=enabled):
            loss = self._forward(images, targets)
        loss.backward()
        return loss

    def step(self, images, targets):
        """One update on ``images [B, S, S, C]`` and ``targets``; returns ``(loss, grad_norm)``."""
        if self.count == 0 and self.mode == "torch.compile":
            try:
                loss = self._forward_backward(images, targets)
            except Exception as e:  # noqa: BLE001 (any compiler failure: fall back, say why)
                self._forward = self._loss
                self.mode = f"eager (torch.compile failed: {type(e).__name__}: {e})"[:300]
                loss = self._forward_backward(images, targets)
        else:
            loss = self._forward_backward(images, targets)
        if self.clip:
            norm = torch.nn.utils.clip_grad_norm_(self.params, self.clip, foreach=True)
        else:
            norm = torch.linalg.vector_norm(
                torch.stack([torch.linalg.vector_norm(p.grad) for p in self.params])
            )
        self.optimizer.step()
        self.schedule.step()
        if self.ema is not None:
            decay = min(self.ema_decay, (1.0 + self.count) / (10.0 + self.count))
            with torch.no_grad():
                torch._foreach_lerp_(self.ema, [p.detach() for p in self.params], 1.0 - decay)
        self.count += 1
        return loss.detach(), norm


def make_trainer(config, params, total_steps: int, compile: bool = True) -> TwinTrainer:
    """The twin of ``config`` (model, loss, optim, data sections) from our parameter tree.

    At its best settings here: ``channels_last`` weights (the NHWC input is then
    ``channels_last`` with no copy), ``torch.compile`` if ``compile``, and
    ``torch.autocast`` bfloat16 where ``config.model.compute_dtype`` or ``conv_precision``
    is bfloat16 (autocast's convolutions take bfloat16 operands; the twin's modules
    themselves stay float32).
    """
    model_cfg = config.model.copy_and_resolve_references()
    bf16 = "bfloat16" in (model_cfg.compute_dtype, model_cfg.get("conv_precision"))
    model_cfg.compute_dtype = "float32"
    if "conv_precision" in model_cfg:
        model_cfg.conv_precision = "float32"
    size, _, channels = data_config.image_shape(config.data)
    twin = GraspDetectorTwin(model_cfg, config.data.num_classes, channels)
    convert.load_params(twin, params)
    twin = twin.to(memory_format=torch.channels_last)
    loss = TotalLossTwin(config.loss, size)
    autocast = torch.bfloat16 if bf16 else None
    return TwinTrainer(twin, loss, config.optim, total_steps, autocast=autocast, compile=compile)
