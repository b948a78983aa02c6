"""Model benchmark: ``python -m jgrasp.bench.model [--variants n,s,m] [--sizes 320,640] ...``.

For each variant and input size: parameter count, forward GFLOPs per image
(XLA cost analysis), compile time of the forward, and the median wall time
per image of the jitted forward and forward+backward (gradient of the full
Eq. 9 loss on empty targets) after warm-up, on this host's default device.
Timings on a shared machine are noisy: the table states the host load.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jgrasp.core import grid
from jgrasp.model import config as model_config
from jgrasp.model import detector, info
from jgrasp.train import losses


def _empty_targets(batch: int, size: int) -> dict:
    p = grid.num_locations(size)
    angle = np.zeros((batch, p, 2), np.float32)
    angle[..., 1] = 1.0
    return {
        "obj": np.zeros((batch, p), np.float32),
        "cls": np.zeros((batch, p), np.int32),
        "box": np.zeros((batch, p, 4), np.float32),
        "angle": angle,
        "objc": np.zeros((batch, p, 2), np.float32),
        "weight": np.zeros((batch, p), np.float32),
        "att": np.zeros((batch, p), np.float32),
    }


def median_ms(fn, args, warmup: int, repeats: int) -> float:
    """Median wall ms of ``fn(*args)`` (blocked until ready) over ``repeats`` calls after
    ``warmup`` untimed ones."""
    for _ in range(warmup):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1e3)


def bench_one(
    variant: str,
    size: int,
    *,
    batch: int,
    in_channels: int,
    num_classes: int,
    warmup: int,
    repeats: int,
    compute_dtype: str = "float32",
) -> dict:
    """One row of the table (times per image: batch time / batch)."""
    cfg = model_config.model_default()
    cfg.variant = variant
    cfg.compute_dtype = compute_dtype
    model = detector.build_model(cfg, num_classes)
    images = jnp.asarray(
        np.random.default_rng(0).uniform(size=(batch, size, size, in_channels)), jnp.float32
    )
    # Parameter values do not change timings; abstract init + a cheap fill avoids compiling init.
    shapes = jax.eval_shape(model.init, jax.random.key(0), images)["params"]
    leaves, treedef = jax.tree_util.tree_flatten(shapes)
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(rng.normal(0, 0.05, s.shape), s.dtype) for s in leaves]
    )
    targets = jax.tree_util.tree_map(jnp.asarray, _empty_targets(batch, size))
    loss_cfg = model_config.loss_default()

    forward = jax.jit(lambda p, x: model.apply({"params": p}, x))

    def loss_fn(p, x, t):
        raw, aux = model.apply({"params": p}, x)
        return losses.total_loss(raw, aux, t, loss_cfg)[0]

    grad = jax.jit(jax.grad(loss_fn))
    t0 = time.perf_counter()
    forward_c = forward.lower(params, images).compile()
    compile_fwd = time.perf_counter() - t0
    t0 = time.perf_counter()
    grad_c = grad.lower(params, images, targets).compile()
    compile_bwd = time.perf_counter() - t0
    return {
        "variant": variant,
        "size": size,
        "dtype": compute_dtype,
        "params_M": detector.parameter_count(params) / 1e6,
        # Counted on XLA's kernels: XLA's cost analysis does not see the native custom calls.
        "gflops_per_image": info.model_summary(cfg, num_classes, size, in_channels)[
            "gflops_per_image"
        ],
        "fwd_ms_per_image": median_ms(forward_c, (params, images), warmup, repeats) / batch,
        "fwd_bwd_ms_per_image": median_ms(grad_c, (params, images, targets), warmup, repeats)
        / batch,
        "compile_fwd_s": compile_fwd,
        "compile_fwd_bwd_s": compile_bwd,
    }


def format_table(rows: list[dict]) -> str:
    head = (
        "| variant | size | dtype | params (M) | fwd GFLOPs/img | fwd ms/img | fwd+bwd ms/img "
        "| compile fwd s | compile fwd+bwd s |\n|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['variant']} | {r['size']} | {r['dtype']} | {r['params_M']:.2f} | "
            f"{r['gflops_per_image']:.2f} | {r['fwd_ms_per_image']:.1f} | "
            f"{r['fwd_bwd_ms_per_image']:.1f} | "
            f"{r['compile_fwd_s']:.1f} | {r['compile_fwd_bwd_s']:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="n,s,m")
    parser.add_argument("--sizes", default="320,640")
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument(
        "--channels", type=int, default=6, help="input channels (3 rgb, 4 rgbd, 6 full)"
    )
    parser.add_argument("--num-classes", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
    parser.add_argument("--out", default=None, help="optional JSON file for the rows")
    args = parser.parse_args(argv)
    combos = [(v, int(s)) for v in args.variants.split(",") for s in args.sizes.split(",")]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    rows = []
    for variant, size in tqdm(combos, desc="bench"):
        rows.append(
            bench_one(
                variant,
                size,
                batch=args.batch,
                in_channels=args.channels,
                num_classes=args.num_classes,
                warmup=args.warmup,
                repeats=args.repeats,
                compute_dtype=args.dtype,
            )
        )
    device = jax.devices()[0]
    print(
        f"device: {device.platform} {device.device_kind}, {os.cpu_count()} CPUs, "
        f"load average at start {load:.2f}, batch {args.batch}, {args.channels} input channels, "
        f"median of {args.repeats} after {args.warmup} warm-up"
    )
    print(format_table(rows))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
