"""``jgrasp model-info``: parameter count and forward FLOPs of the configured model.

The network knows nothing of the data side: callers pass the input shape
(``data_pipeline.config.image_shape(config.data)``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jgrasp.core import grid
from jgrasp.model import config as model_config
from jgrasp.model import detector
from jgrasp.ops import kernels as kernels_lib


def forward_flops(model, params, image_shape) -> float:
    """Forward FLOPs of one batch of shape ``image_shape``, from XLA's cost analysis.

    The program is compiled for this host, so the count is this backend's. The native kernels
    (oneDNN convolutions, GroupNorm, Eq. 11) are custom calls the analysis does not see: count a
    model built with XLA's kernels (``build_model(..., kernels=Kernels())``), which computes the
    same.
    """
    images = jax.ShapeDtypeStruct(image_shape, jnp.float32)
    compiled = jax.jit(lambda p, x: model.apply({"params": p}, x)).lower(params, images).compile()
    return compiled_flops(compiled)


def compiled_flops(compiled) -> float:
    """FLOPs XLA's cost analysis counts for a compiled computation (2 per multiply-add)."""
    cost = compiled.cost_analysis()
    if isinstance(cost, (list, tuple)):  # older jax returns one dict per device
        cost = cost[0]
    return float(cost.get("flops", float("nan")))


def model_summary(
    model_cfg, num_classes: int, image_size: int, in_channels: int, flops: bool = True
) -> dict:
    """The size and cost of the model for one image, as a dict.

    ``{"params", "gflops_per_image", "num_locations", "raw_shape", "param_groups"}``.
    Parameters are counted from abstract shapes (nothing is initialised).
    """
    # XLA's kernels: the same network and parameters, and every op visible to the FLOP count.
    model = detector.build_model(model_cfg, num_classes, kernels=kernels_lib.Kernels())
    shape = (1, image_size, image_size, in_channels)
    params = jax.eval_shape(
        model.init, jax.random.key(0), jax.ShapeDtypeStruct(shape, jnp.float32)
    )["params"]
    groups = {name: detector.parameter_count(sub) for name, sub in params.items()}
    summary = {
        "params": detector.parameter_count(params),
        "num_locations": grid.num_locations(image_size),
        "raw_shape": (1, grid.num_locations(image_size), grid.num_channels(num_classes)),
        "param_groups": groups,
    }
    if flops:
        summary["gflops_per_image"] = forward_flops(model, params, shape) / 1e9
    return summary


def print_model_info(config, image_shape: tuple[int, int, int]) -> None:
    """Prints ``config.model`` for ``image_shape`` ``(S, S, C_in)`` inputs: size, FLOPs, switches.

    ``config.data`` gives only the class count and the channel set's name for the printout.
    """
    size, width, c_in = (int(v) for v in image_shape)
    if size != width:
        raise ValueError(
            f"image_shape {tuple(image_shape)}: the network takes square inputs (S, S, C)"
        )
    s = model_summary(config.model, int(config.data.num_classes), size, c_in)
    m = config.model
    k = kernels_lib.resolve(
        m.get("conv_impl", "auto"), m.get("norm_impl", "auto"), m.get("conv_precision", "float32")
    )
    conv_operands = "" if k.conv_precision == "float32" else f", {k.conv_precision} conv operands"
    print(
        f"model: variant {m.variant}, input {size}x{size}x{c_in} ({config.data.channels}), "
        f"{config.data.num_classes} classes, compute {m.compute_dtype}{conv_operands}"
    )
    modules = ", ".join(f"{k}={'on' if m[k] else 'off'}" for k in model_config.PAPER_MODULES)
    print(f"modules: {modules}")
    print(
        f"raw output: {s['raw_shape']} (P = {s['num_locations']} locations, strides {grid.STRIDES})"
    )
    print(f"parameters: {s['params']:,} ({s['params'] / 1e6:.2f} M)")
    for name, count in s["param_groups"].items():
        print(f"  {name:<24s} {count:>12,}")
    print(f"forward: {s['gflops_per_image']:.2f} GFLOPs per image (XLA cost analysis)")
