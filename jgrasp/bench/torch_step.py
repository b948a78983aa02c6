"""Our train step against its PyTorch twin: ``python -m jgrasp.bench.torch_step``.

Both sides train the same network (:mod:`jgrasp.bench.torch_twin`, weights
converted from our init), the same loss and optimiser (clip, AdamW with our
schedule, EMA) on the same synthetic batch (:func:`jgrasp.bench.train.synthetic_batch`)
of the same config (:func:`jgrasp.bench.train.bench_config`), variants ``n`` and ``s``:

* ours: the real ``TrainProgram`` step, compiled once (``--conv-impl`` and
  ``--norm-impl`` set ``config.model.conv_impl`` and ``norm_impl``), as
  :mod:`jgrasp.bench.train` times it;
* the twin at its best settings here: ``channels_last``, ``torch.compile`` of
  forward + loss + backward (eager, with the reason printed, where it fails),
  fused AdamW, ``torch.set_num_threads(os.cpu_count())``; with ``--dtype bfloat16``
  ours computes in bfloat16 (``config.model.compute_dtype``), with
  ``--conv-precision bfloat16`` ours rounds the convolution operands to bfloat16
  (``config.model.conv_precision``), and either way the twin runs under
  ``torch.autocast`` (bfloat16 convolutions, float32 normalisations).

Each step is timed on its own after ``--warmup`` steps (compilation excluded);
images/s is ``batch / median step time``. Prints a table with the CPU
(:func:`jgrasp.ops.cpu.describe`, through :mod:`jgrasp.bench.results`) and the
thread counts, writes ``runs/bench/torch.json``.
Needs torch (``pip install -e .[bench]``).
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

from jgrasp.bench import results as bench_results
from jgrasp.bench import train as bench_train
from jgrasp.ops import conv as conv_lib
from jgrasp.ops import kernels as kernels_lib
from jgrasp.train.loop import TrainProgram, num_train_steps


def _median_step_s(run_step, warmup: int, steps: int) -> tuple[float, list[float]]:
    for _ in range(warmup):
        run_step()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        run_step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), times


def _spread(timing: dict) -> str:
    return f"{min(timing['step_s']):.3f}-{max(timing['step_s']):.3f} s"


def time_ours(config, batch: dict, warmup: int, steps: int) -> dict:
    """Our compiled train step on ``batch``; returns its timings and the initial parameter tree."""
    program = TrainProgram.create(config)
    init_key, train_key = program.keys(config.seed)
    host_state = program.init_state(init_key, None)
    params = program.layout.unravel(host_state.params)  # numpy tree, before any step
    state = program.parallel.put_state(host_state)
    device_batch = program.parallel.put_batch(batch)
    t0 = time.perf_counter()
    step = program.train_step().lower(state, device_batch, train_key).compile()
    compile_s = time.perf_counter() - t0
    holder = {"state": state}

    def run_step():
        holder["state"], metrics = step(holder["state"], device_batch, train_key)
        jax.block_until_ready((holder["state"], metrics))

    median, times = _median_step_s(run_step, warmup, steps)
    kernels = getattr(program.model, "kernels", None)
    impl = f"conv {kernels.conv}, norm {kernels.norm}" if kernels else "xla"
    if kernels and kernels.conv_precision != "float32":
        impl += f", {kernels.conv_precision} conv operands"
    return {
        "impl": f"jax/{impl}",
        "compile_s": compile_s,
        "step_s": times,
        "median_step_s": median,
        "params": params,
    }


def time_twin(config, params, batch: dict, warmup: int, steps: int, compile: bool) -> dict:
    """The twin's train step on ``batch`` from our initial ``params``."""
    # Optional dependency (torch), only for this benchmark: pip install -e .[bench].
    from jgrasp.bench.torch_twin import step as twin_step

    trainer = twin_step.make_trainer(config, params, num_train_steps(config), compile=compile)
    inputs = twin_step.to_torch(batch)
    t0 = time.perf_counter()
    trainer.step(inputs["image"], inputs["targets"])  # compiles under torch.compile
    first_s = time.perf_counter() - t0

    def run_step():
        trainer.step(inputs["image"], inputs["targets"])

    # The first step compiled; inductor may still settle (kernel cache, worker pool) after it.
    median, times = _median_step_s(run_step, warmup, steps)
    return {
        "impl": f"torch/{trainer.mode}",
        "first_step_s": first_s,
        "step_s": times,
        "median_step_s": median,
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", type=int, default=320)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=10, help="timed steps (median)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps after compiling")
    parser.add_argument("--variants", nargs="+", default=["n", "s"], choices=("n", "s", "m"))
    parser.add_argument(
        "--conv-impl",
        choices=kernels_lib.CONV_IMPLS,
        default=None,
        help="our config.model.conv_impl (default: the config's own)",
    )
    parser.add_argument(
        "--norm-impl",
        choices=kernels_lib.NORM_IMPLS,
        default=None,
        help="our config.model.norm_impl (default: the config's own)",
    )
    parser.add_argument(
        "--dtype",
        choices=("float32", "bfloat16"),
        default="float32",
        help="our config.model.compute_dtype (bfloat16: the twin under torch.autocast)",
    )
    parser.add_argument(
        "--conv-precision",
        choices=conv_lib.CONV_PRECISIONS,
        default="float32",
        help="our config.model.conv_precision (bfloat16: the twin under torch.autocast)",
    )
    parser.add_argument(
        "--compile",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="torch.compile the twin (falls back to eager if it fails)",
    )
    parser.add_argument("--out", default="runs/bench/torch.json")
    args = parser.parse_args(argv)

    try:  # optional dependency (torch): a clear message where it is missing
        from jgrasp.bench.torch_twin import step as twin_step
    except ModuleNotFoundError as e:
        raise SystemExit(f"{e}: the PyTorch twin needs `pip install -e .[bench]`") from None
    threads = twin_step.set_threads(os.cpu_count())
    # start() records and prints the CPU (jgrasp.ops.cpu.describe) and the oneDNN ISA.
    results = bench_results.start(
        torch_threads=threads,
        args=vars(args),
        jax_version=jax.__version__,
        torch_version=twin_step.VERSION,
    )
    print(f"threads: torch {threads} (set_num_threads), XLA its own pool over all {os.cpu_count()}")
    rows = []
    for variant in args.variants:
        config = bench_train.bench_config(variant, args.size, args.batch, 1000)
        config.model.compute_dtype = args.dtype
        config.model.conv_precision = args.conv_precision
        for field in ("conv_impl", "norm_impl"):
            if getattr(args, field) is not None:
                if field not in config.model:
                    raise SystemExit(f"--{field}: this checkout's config.model has no {field}")
                config.model[field] = getattr(args, field)
        batch = bench_train.synthetic_batch(config, np.random.default_rng(0))
        ours = time_ours(config, batch, args.warmup, args.steps)
        twin = time_twin(config, ours.pop("params"), batch, args.warmup, args.steps, args.compile)
        ours_ips = args.batch / ours["median_step_s"]
        twin_ips = args.batch / twin["median_step_s"]
        results[f"{variant}@{args.size}"] = {
            "ours": {**ours, "images_per_s": ours_ips},
            "twin": {**twin, "images_per_s": twin_ips},
            "ratio_ours_over_twin": ours_ips / twin_ips,
        }
        rows.append((variant, ours["impl"], ours_ips, twin["impl"], twin_ips, ours_ips / twin_ips))
        print(
            f"{variant}: ours compile {ours['compile_s']:.1f} s, steps {_spread(ours)}; "
            f"twin first step {twin['first_step_s']:.1f} s, steps {_spread(twin)} ({twin['impl']})"
        )

    print(
        f"\ntrain step, {args.size} px, batch {args.batch}, {args.dtype}, "
        f"conv_precision {args.conv_precision}, "
        f"median of {args.steps} steps after {args.warmup} warm-up"
    )
    print(
        f"{'variant':8s} {'ours':32s} {'img/s':>8s}   {'twin':24s} {'img/s':>8s} {'ours/twin':>10s}"
    )
    for variant, oi, o, ti, t, r in rows:
        print(f"{variant:8s} {oi:32s} {o:8.2f}   {ti[:24]:24s} {t:8.2f} {r:10.2f}")
    return bench_results.finish(results, args.out)


if __name__ == "__main__":
    main()
