"""Each convolution of the network timed alone: ``python -m jgrasp.bench.conv_layers``.

``make bench-profile`` says how much of the train step the convolutions take
together; this says which of them. The network (``--variant`` at ``--size``
px, batch ``--batch``, the configuration ``make bench-train`` times) is traced
once on XLA's float32 kernels (``jax.make_jaxpr`` of its forward) to list its
convolutions: input and kernel shapes, strides, padding, dilation, groups, and
how many times one forward runs each (:func:`network_convs`). Each distinct
convolution is then timed alone on the kernels training resolves here
(``--conv-impl``, ``--conv-precision``; ``"auto"`` as in training), jitted, on
random float32 operands (the default ``model.compute_dtype``;
:func:`time_layer`): its forward, its backward-data (the input's gradient) and
its backward-weights (the kernel's), each with the rounding of its own
operands to bfloat16 where ``conv_precision`` asks for it and nothing else
(XLA drops the unused outputs of the backward), median of
``--repeats`` calls after a warm-up. The step rounds an operand once for the
two directions that read it (``x`` for the forward and backward-weights, ``w``
for the forward and backward-data, the output gradient for both backward
directions), so with bfloat16 operands the total counts each rounding twice. A
convolution whose input is the network's input (the stem) has no
backward-data in the step: XLA drops it there too, so it is timed but left out
of the totals.

Prints the CPU line and a table, the largest total first (ms per call and
GFLOP/s per direction, the calls per step, the share of the total); writes
``runs/bench/conv_layers.json``. Each call runs alone, with nothing beside it:
the total is not the step's convolution time (in the step XLA runs other work
next to them and the operands come from cache or not), but the ranking and
the rates say where the kernels are slow.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend import core as jcore

from data_pipeline import config as data_config
from jgrasp.bench import model as bench_model
from jgrasp.bench import results as bench_results
from jgrasp.bench import train as bench_train
from jgrasp.model import detector
from jgrasp.ops import conv as conv_lib
from jgrasp.ops import kernels as kernels_lib

_NHWC = ("NHWC", "HWIO", "NHWC")
DIRECTIONS = ("fwd", "bwd_data", "bwd_weights")


@dataclasses.dataclass(frozen=True)
class ConvLayer:
    """One convolution of the network, in XLA's conventions (NHWC / HWIO).

    Attributes:
      lhs: input shape ``[N, H, W, C]``.
      rhs: kernel shape ``[KH, KW, C / groups, O]``.
      strides, padding, dilation, groups: as ``lax.conv_general_dilated``'s
        ``window_strides``, explicit ``padding``, ``rhs_dilation`` and
        ``feature_group_count``.
      on_input: its input is computed from the network's input alone (no
        parameter): the train step needs no backward-data for it.
    """

    lhs: tuple[int, ...]
    rhs: tuple[int, ...]
    strides: tuple[int, ...]
    padding: tuple[tuple[int, int], ...]
    dilation: tuple[int, ...]
    groups: int
    on_input: bool

    def apply(self, conv: Callable, x, w):
        """``conv`` (a ``lax.conv_general_dilated`` look-alike) of ``x`` and ``w`` with this
        layer's geometry."""
        return conv(
            x,
            w,
            self.strides,
            self.padding,
            rhs_dilation=self.dilation,
            dimension_numbers=_NHWC,
            feature_group_count=self.groups,
        )

    def out_shape(self) -> tuple[int, ...]:
        """``[N, OH, OW, O]``."""
        x = jax.ShapeDtypeStruct(self.lhs, jnp.float32)
        w = jax.ShapeDtypeStruct(self.rhs, jnp.float32)
        return jax.eval_shape(lambda x, w: self.apply(lax.conv_general_dilated, x, w), x, w).shape

    def flops(self) -> float:
        """Multiply-adds x 2 of one direction (each direction has the forward's count)."""
        n, oh, ow, o = self.out_shape()
        kh, kw, cg, _ = self.rhs
        return 2.0 * n * oh * ow * o * kh * kw * cg


# Primitives whose body's inputs are the equation's own, in order, and whose body runs once per
# call: the walk maps data-only inputs into them. A loop or branch would make the counts wrong.
_CALLS = frozenset({"pjit", "jit", "closed_call", "custom_jvp_call", "custom_vjp_call", "remat2"})


def _subjaxprs(params: dict) -> Iterator[jcore.Jaxpr]:
    """The jaxprs among an equation's parameters (bodies of calls, custom rules)."""
    for value in params.values():
        for v in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(v, jcore.ClosedJaxpr):
                yield v.jaxpr
            elif isinstance(v, jcore.Jaxpr):
                yield v


def _layer(eqn, on_input: bool) -> ConvLayer:
    p = eqn.params
    lhs, rhs = (tuple(v.aval.shape) for v in eqn.invars[:2])
    want = lax.conv_dimension_numbers(lhs, rhs, _NHWC)
    if p["dimension_numbers"] != want or any(d != 1 for d in p["lhs_dilation"]):
        raise ValueError(f"a convolution that is not NHWC/HWIO without input dilation: {p}")
    if p["batch_group_count"] != 1:
        raise ValueError(f"a convolution with batch_group_count={p['batch_group_count']}")
    return ConvLayer(
        lhs=lhs,
        rhs=rhs,
        strides=tuple(p["window_strides"]),
        padding=tuple(tuple(int(e) for e in pad) for pad in p["padding"]),
        dilation=tuple(p["rhs_dilation"]),
        groups=int(p["feature_group_count"]),
        on_input=on_input,
    )


def _walk(jaxpr: jcore.Jaxpr, data_only: set, counts: collections.Counter) -> None:
    """Adds ``jaxpr``'s convolutions (and its sub-jaxprs') to ``counts``. ``data_only``: the
    variables computed from the network's input alone; grown here as the equations go."""
    data_only = set(data_only) | set(jaxpr.constvars)

    def is_data(v) -> bool:
        return isinstance(v, jcore.Literal) or v in data_only

    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "conv_general_dilated":
            counts[_layer(eqn, on_input=is_data(eqn.invars[0]))] += 1
        subs = list(_subjaxprs(eqn.params))
        if subs and eqn.primitive.name not in _CALLS:
            raise NotImplementedError(
                f"conv_layers: a {eqn.primitive.name} in the network (loops and branches are not"
                " counted)"
            )
        for sub in subs:
            inner = set()
            if len(sub.invars) == len(eqn.invars):
                inner = {i for o, i in zip(eqn.invars, sub.invars, strict=True) if is_data(o)}
            _walk(sub, inner, counts)
        if all(is_data(v) for v in eqn.invars):
            data_only.update(eqn.outvars)


def network_convs(config) -> collections.Counter[ConvLayer]:
    """The convolutions of ``config.model`` on a ``config.data`` batch -> calls per forward."""
    model = detector.build_model(config.model, config.data.num_classes, kernels_lib.Kernels())
    s, _, c = data_config.image_shape(config.data)
    images = jax.ShapeDtypeStruct((int(config.data.batch_size), s, s, c), jnp.float32)
    params = jax.eval_shape(model.init, jax.random.key(0), images)["params"]
    closed = jax.make_jaxpr(lambda p, x: model.apply({"params": p}, x))(params, images)
    return jaxpr_convs(closed, data_args=(len(closed.jaxpr.invars) - 1,))  # the images


def jaxpr_convs(closed: jcore.ClosedJaxpr, data_args: tuple[int, ...]) -> collections.Counter:
    """The convolutions ``closed`` runs -> calls per run; ``data_args``: the indices of its
    flat inputs (``closed.jaxpr.invars``) that are data, the rest being parameters (for
    :attr:`ConvLayer.on_input`).

    Raises:
      NotImplementedError: where a convolution could sit in a loop or a branch.
    """
    counts: collections.Counter[ConvLayer] = collections.Counter()
    _walk(closed.jaxpr, {closed.jaxpr.invars[i] for i in data_args}, counts)
    return counts


def direction_fns(layer: ConvLayer, conv: Callable) -> dict[str, Callable]:
    """``{"fwd": (x, w, ct) -> y, "bwd_data": -> dx, "bwd_weights": -> dw}``, jitted: each
    direction alone (the others' outputs unused, so XLA drops them)."""

    def f(x, w):
        return layer.apply(conv, x, w)

    return {
        "fwd": jax.jit(lambda x, w, ct: f(x, w)),
        "bwd_data": jax.jit(lambda x, w, ct: jax.vjp(lambda x: f(x, w), x)[1](ct)[0]),
        "bwd_weights": jax.jit(lambda x, w, ct: jax.vjp(lambda w: f(x, w), w)[1](ct)[0]),
    }


def time_layer(layer: ConvLayer, conv: Callable, repeats: int) -> dict[str, float]:
    """Median ms per call of each direction of ``layer`` on ``conv``, float32 operands."""
    k = jax.random.split(jax.random.key(0), 3)
    x = jax.random.normal(k[0], layer.lhs)
    w = 0.1 * jax.random.normal(k[1], layer.rhs)
    ct = jax.random.normal(k[2], layer.out_shape())
    return {
        name: bench_model.median_ms(fn, (x, w, ct), warmup=1, repeats=repeats)
        for name, fn in direction_fns(layer, conv).items()
    }


def profile(config, repeats: int) -> dict:
    """Every convolution of ``config``'s network timed on its resolved kernels: rows (largest
    total first) and totals, ms per step."""
    kernels = kernels_lib.resolve(
        config.model.conv_impl, config.model.norm_impl, config.model.conv_precision
    )
    conv = kernels.conv_general_dilated()
    rows = []
    for layer, count in network_convs(config).items():
        ms = time_layer(layer, conv, repeats)
        in_step = [d for d in DIRECTIONS if not (d == "bwd_data" and layer.on_input)]
        mflop = layer.flops() / 1e6
        rows.append(
            {
                **dataclasses.asdict(layer),
                "calls_per_step": count,
                "mflop": mflop,
                "ms": ms,
                "gflop_per_s": {d: mflop / ms[d] for d in DIRECTIONS},
                "step_ms": count * sum(ms[d] for d in in_step),
                "in_step": in_step,
            }
        )
    rows.sort(key=lambda r: -r["step_ms"])
    totals = {
        d: sum(r["calls_per_step"] * r["ms"][d] for r in rows if d in r["in_step"])
        for d in DIRECTIONS
    }
    return {
        "kernels": dataclasses.asdict(kernels),
        "rows": rows,
        "totals_ms": totals,
        "total_ms": sum(totals.values()),
    }


def print_table(name: str, r: dict) -> None:
    """Prints :func:`profile`'s result ``r`` under ``name``: totals, then one row per
    convolution (a "-" where the step runs no such direction)."""
    total = r["total_ms"]
    print(
        f"{name}: {len(r['rows'])} distinct convolutions, kernels {r['kernels']}; alone, "
        f"ms per step: forward {r['totals_ms']['fwd']:.1f}, backward-data "
        f"{r['totals_ms']['bwd_data']:.1f}, backward-weights {r['totals_ms']['bwd_weights']:.1f}"
        f" (total {total:.1f})"
    )
    print(
        f"  {'input':>18} {'kernel':>16} {'s':>2} {'g':>3} {'calls':>5} {'MFLOP':>6}"
        f" {'fwd':>6} {'bwd-d':>6} {'bwd-w':>6} ms {'GFLOP/s f / d / w':>17} {'share':>6}"
    )
    for row in r["rows"]:
        ms, gf = row["ms"], row["gflop_per_s"]
        in_step = "bwd_data" in row["in_step"]
        data = f"{ms['bwd_data']:6.2f}" if in_step else f"{'-':>6}"
        data_rate = f"{gf['bwd_data']:5.0f}" if in_step else f"{'-':>5}"
        print(
            f"  {str(list(row['lhs'])):>18} {str(list(row['rhs'])):>16} {row['strides'][0]:>2}"
            f" {row['groups']:>3} {row['calls_per_step']:>5} {row['mflop']:6.0f}"
            f" {ms['fwd']:6.2f} {data} {ms['bwd_weights']:6.2f}    "
            f"{gf['fwd']:5.0f} {data_rate} {gf['bwd_weights']:5.0f}"
            f" {100 * row['step_ms'] / total:5.1f}%"
        )


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", default="n")
    parser.add_argument("--size", type=int, default=320)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--conv-impl", default="auto", choices=kernels_lib.CONV_IMPLS)
    parser.add_argument(
        "--conv-precision", default="auto", choices=("auto", *conv_lib.CONV_PRECISIONS)
    )
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per direction")
    parser.add_argument("--out", default="runs/bench/conv_layers.json")
    args = parser.parse_args(argv)
    config = bench_train.bench_config(args.variant, args.size, args.batch, steps=1)
    config.model.conv_impl = args.conv_impl
    config.model.conv_precision = args.conv_precision
    results = bench_results.start()
    name = f"{args.variant}@{args.size}, batch {args.batch}"
    results[name] = profile(config, args.repeats)
    print_table(name, results[name])
    return bench_results.finish(results, args.out)


if __name__ == "__main__":
    main()
