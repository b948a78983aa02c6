"""A tiny stand-in model + loss with the contract's shapes, for step-level tests only.

It lets the step, vmap and device tests run in a second without the real
detector; the end-to-end tests use the real model, loss and pipeline.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jgrasp.core import grid
from jgrasp.model.norm import GroupNorm
from jgrasp.ops.conv import conv_general_dilated
from jgrasp.ops.local_attention import local_softmax_aggregate

NUM_CLASSES = 2
SIZE = 32
P = (SIZE // 8) ** 2  # one level only: enough for the step


class TinyDetector(nn.Module):
    # "xla" | "native" (oneDNN convolutions, native GroupNorm and Eq. 11) | "native_bf16conv"
    # (and the convolutions' operands rounded to bfloat16): the device and replica tests run each.
    kernels: str = "xla"

    @nn.compact
    def __call__(self, images):
        native = self.kernels.startswith("native")
        precision = "bfloat16" if self.kernels == "native_bf16conv" else "float32"
        conv = conv_general_dilated("onednn" if native else "xla", precision)
        x = nn.Conv(4, (3, 3), strides=(2, 2), conv_general_dilated=conv)(images)
        x = GroupNorm(2, act=True, impl="native" if native else "xla")(x)
        # Eq. 11 with a learned temperature: its replicated gradient under pmap / shard_map.
        beta = self.param("beta", nn.initializers.constant(1.0), (), jnp.float32)
        impl = "native" if native else "xla"
        x = x + local_softmax_aggregate(x[..., :2], x[..., 2:], x, 3, beta, impl=impl)
        channels = grid.num_channels(NUM_CLASSES)
        x = nn.Conv(channels, (3, 3), strides=(4, 4), conv_general_dilated=conv)(x)
        raw = x.reshape(x.shape[0], -1, channels)
        return raw, {"attention": jax.nn.sigmoid(raw[..., 0])}


def tiny_loss(raw, aux, targets, loss_cfg):
    obj = jnp.mean(optax_bce(raw[..., NUM_CLASSES], targets["obj"]))
    box = jnp.mean(jnp.abs(raw[..., NUM_CLASSES + 1 : NUM_CLASSES + 5] - targets["box"]))
    att = jnp.mean((aux["attention"] - targets["att"]) ** 2)
    terms = {"obj": obj, "box": box, "att": att}
    total = loss_cfg.obj_weight * obj + loss_cfg.box_weight * box + loss_cfg.att_weight * att
    return total, terms


def optax_bce(logits, labels):
    return jnp.maximum(logits, 0) - logits * labels + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def loss_cfg():
    c = ml_collections.ConfigDict()
    c.obj_weight = 1.0
    c.box_weight = 0.5
    c.att_weight = 0.1
    return c


def optim_cfg(**overrides):
    from jgrasp.train.config import optim_default

    c = optim_default()
    c.warmup_steps = 2
    c.lr = 1e-2
    c.update(overrides)
    return c


def batch(seed: int, b: int = 4) -> dict:
    rng = np.random.default_rng(seed)
    return {
        "image": rng.normal(size=(b, SIZE, SIZE, 3)).astype(np.float32),
        "targets": {
            "obj": (rng.random((b, P)) < 0.3).astype(np.float32),
            "box": rng.normal(size=(b, P, 4)).astype(np.float32),
            "att": rng.random((b, P)).astype(np.float32),
        },
    }
