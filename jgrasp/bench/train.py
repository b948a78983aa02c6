"""Train-step benchmarks: ``python -m jgrasp.bench.train`` (``make bench-train``).

Measures, on synthetic batches of the right shapes (no dataset needed):

1. compile time of the ``s`` train step at 320 px (trace + lower, XLA compile),
   cold (median, min and max of ``--compile-repeats`` fresh compiles: one
   compile on a shared 2-core box varies by seconds from run to run), with XLA's
   defaults and with ``config.train.fast_compile`` interleaved, and read back
   from an empty persistent compilation cache
   (:mod:`jgrasp.runtime.compile_cache`, what a repeated run pays);
2. train throughput (images/s) of ``n`` and ``s`` at 320 px after compilation,
   and of ``n`` on ``--crop`` px crops (``config.data.train_crop``, the
   quickstart's crop phase), each with and without ``fast_compile``, on each
   ``--kernels`` set side by side (:data:`KERNEL_SETS`: XLA's kernels, oneDNN
   convolutions alone, all native kernels, and those with bfloat16 convolution
   operands, ``native_bf16conv``), with the ratios from the same run: each
   shape's kernel sets are compiled together and timed in ``--rounds``
   interleaved rounds (the order reversed every other round): images/s
   from each set's median round, and the per-round ratios' median and
   quartiles, the figure that holds on a machine whose speed drifts;
3. wall time of 8 seeds trained together by the vmapped step vs the same 8
   runs one after another (same config, same steps, init + compile included),
   on a seconds-scale network (:func:`seeds_config`).

Each throughput figure comes with the process's page faults, kernel time and busy
cores (CPU time of all threads over wall time) per step: on a 2-core machine a step
that keeps both cores busy shows 2.0.

The configs are built here from each section's defaults (:func:`bench_config`),
not read from ``experiments/``: the library does not depend on it.

Prints a table and writes ``runs/bench/train.json``. The numbers depend on the
machine and on whatever else runs on it: report the load with them.
"""

from __future__ import annotations

import argparse
import resource
import shutil
import tempfile
import time
from typing import Any

import jax
import ml_collections
import numpy as np

from data_pipeline import config as data_config
from jgrasp.bench import results as bench_results
from jgrasp.core import grid
from jgrasp.model import config as model_config
from jgrasp.ops import cpu
from jgrasp.runtime import compile_cache
from jgrasp.train import config as train_config
from jgrasp.train.loop import TrainProgram


def synthetic_batch(config, rng: np.random.Generator) -> dict:
    """A batch with the pipeline's shapes and plausible values (targets on ~2 % of locations)."""

    b = int(config.data.batch_size)
    s, _, c = data_config.image_shape(config.data)
    p = grid.num_locations(s)
    theta = rng.uniform(-np.pi / 2, np.pi / 2, (b, p))
    obj = (rng.random((b, p)) < 0.02).astype(np.float32)
    return {
        "image": rng.random((b, s, s, c), dtype=np.float32),
        "targets": {
            "obj": obj,
            "cls": rng.integers(0, config.data.num_classes, (b, p)).astype(np.int32),
            "box": np.concatenate(
                [rng.uniform(-0.5, 1.5, (b, p, 2)), rng.normal(1.0, 0.5, (b, p, 2))], -1
            ).astype(np.float32),
            "angle": np.stack([np.sin(2 * theta), np.cos(2 * theta)], -1).astype(np.float32),
            "objc": rng.normal(0.0, 2.0, (b, p, 2)).astype(np.float32),
            "weight": (rng.uniform(0.25, 1.0, (b, p)) * obj).astype(np.float32),
            "att": rng.random((b, p), dtype=np.float32),
        },
    }


def bench_config(
    variant: str, size: int, batch: int, steps: int, fast_compile: bool = False
) -> ml_collections.ConfigDict:
    """A train config of the sections ``TrainProgram`` reads, at their defaults but for the network
    ``variant``, the ``size`` px input, the ``batch``, ``steps`` (the lr schedule's length),
    ``fast_compile`` and an EMA of the parameters (as the quickstart trains: its update is part
    of the step that is timed)."""
    c = ml_collections.ConfigDict({"name": f"bench-{variant}{size}", "seed": 0})
    c.data = data_config.default()
    c.data.image_size = size
    c.data.batch_size = batch
    c.model = model_config.model_default()
    c.model.variant = variant
    c.loss = model_config.loss_default()
    c.optim = train_config.optim_default()
    c.optim.ema_decay = 0.99
    c.train = train_config.train_default()
    c.train.steps = steps
    c.train.fast_compile = fast_compile
    return c


def seeds_config(steps: int) -> ml_collections.ConfigDict:
    """The seeds benchmark's config: a network that trains in seconds (variant ``n`` at a
    sixteenth of its widths, one block per stage, 4 rotation kernels) on 64 px batches of 2,
    where the per-run overhead (init, compile) that vmapping the seeds saves is most of a run."""
    c = bench_config("n", 64, 2, steps, fast_compile=True)
    c.model.width_multiple = 0.0625
    c.model.depth_multiple = 1.0
    c.model.backbone_depths = (1, 1, 1, 1)
    c.model.neck_depth = 1
    c.model.rotation_orientations = 4
    c.optim.ema_decay = None
    c.optim.warmup_steps = 2
    return c


def compile_time(config, replicas: int = 0) -> dict[str, float]:
    """Seconds to trace + lower and to compile one train step of ``config``; with ``replicas``
    > 0, the vmapped step of that many seeds, each on its own batch (a sweep group's step)."""
    program = TrainProgram.create(config, replicas, replica_batch=replicas > 0)
    init_key, train_key = program.keys(np.arange(replicas) if replicas else config.seed)
    state = program.parallel.put_state(program.init_state(init_key, None))
    rngs = [np.random.default_rng(r) for r in range(max(replicas, 1))]
    batches = [synthetic_batch(config, rng) for rng in rngs]
    batch = batches[0] if not replicas else jax.tree.map(lambda *x: np.stack(x), *batches)
    batch = program.parallel.put_batch(batch)
    step = program.train_step()
    t0 = time.perf_counter()
    lowered = step.lower(state, batch, train_key)
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    return {
        "lower_s": t1 - t0,
        "compile_s": t2 - t1,
        "compiled": compiled,
        "state": state,
        "batch": batch,
        "key": train_key,
    }


def cached_compile_time(config) -> dict[str, float]:
    """Compile seconds of ``config``'s step with a fresh persistent cache: cold (a miss that fills
    it), then warm (a new trace of the same program, read back from the cache)."""
    before = jax.config.jax_compilation_cache_dir
    folder = tempfile.mkdtemp(prefix="jgrasp-bench-cache-")
    try:
        compile_cache.enable(folder)
        cold = compile_time(config)["compile_s"]
        warm = compile_time(config)["compile_s"]
    finally:
        compile_cache.use(before)
        shutil.rmtree(folder, ignore_errors=True)
    return {"cold_compile_s": cold, "cached_compile_s": warm}


def repeated_compile_time(configs: dict[str, Any], repeats: int) -> dict[str, dict]:
    """Seconds of ``repeats`` fresh traces + compiles of each config's step (no persistent cache).

    Interleaved (each repeat compiles every config once), so a slow spell of a
    shared machine hits them alike. Each compile builds its own step function,
    so nothing is reused from the previous one; the spread shows how noisy a
    single figure is.
    """
    times: dict[str, list[float]] = {name: [] for name in configs}
    for _ in range(repeats):
        for name, config in configs.items():
            times[name].append(compile_time(config)["compile_s"])
    return {
        name: {
            "compile_s": t,
            "median_s": float(np.median(t)),
            "min_s": float(np.min(t)),
            "max_s": float(np.max(t)),
        }
        for name, t in times.items()
    }


def _time_steps(out: dict, steps: int) -> dict:
    """Runs ``steps`` steps of :func:`compile_time`'s ``out`` (its state updated in place) and
    returns their wall seconds with the process's page faults, kernel and all-thread CPU
    seconds over them."""
    fn, batch, key = out["compiled"], out["batch"], out["key"]
    before = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    for _ in range(steps):
        out["state"], metrics = fn(out["state"], batch, key)
    jax.block_until_ready(metrics)
    dt = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF)
    return {
        "wall_s": dt,
        "faults": after.ru_minflt - before.ru_minflt,
        "kernel_s": after.ru_stime - before.ru_stime,
        "cpu_s": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
    }


def _throughput_result(out: dict, config, replicas: int, timings: list[dict], steps: int) -> dict:
    """:func:`throughput`'s result from ``timings`` (one :func:`_time_steps` per round): the
    median round's step time; page faults, kernel time and busy cores over all rounds."""
    step_s = [t["wall_s"] / steps for t in timings]
    wall = sum(t["wall_s"] for t in timings)
    n = steps * len(timings)
    images = int(config.data.batch_size) * max(replicas, 1)
    r = {
        "lower_s": out["lower_s"],
        "compile_s": out["compile_s"],
        "images_per_s": images / float(np.median(step_s)),
        "step_s": float(np.median(step_s)),
        "page_faults_per_step": sum(t["faults"] for t in timings) / n,
        "kernel_s_per_step": sum(t["kernel_s"] for t in timings) / n,
        "cores_busy": sum(t["cpu_s"] for t in timings) / wall,
    }
    if len(timings) > 1:
        r["rounds_step_s"] = step_s
    return r


def throughput(config, steps: int, replicas: int = 0, compiled: dict | None = None) -> dict:
    """Images/s of the compiled step over ``steps`` steps (after one warm-up step), with the
    process's page faults, kernel CPU time and CPU time (all threads) per step; with
    ``replicas`` > 0, of the vmapped step of that many seeds (images/s of all replicas).
    ``compiled``: :func:`compile_time`'s result for the same arguments, if already made."""
    out = compiled or compile_time(config, replicas)
    _time_steps(out, 1)
    return _throughput_result(out, config, replicas, [_time_steps(out, steps)], steps)


def interleaved_throughput(
    configs: dict[str, Any], steps: int, rounds: int, replicas: int = 0
) -> dict[str, dict]:
    """:func:`throughput` of each config, timed in ``rounds`` interleaved rounds of ``steps``
    steps (every config once per round, the order reversed every other round), so that a
    machine whose speed drifts from minute to minute slows them alike.

    Each result's ``images_per_s`` and ``step_s`` come from its median round;
    ``rounds_step_s`` lists the rounds', for per-round ratios (:func:`round_ratio`).
    """
    compiled = {name: compile_time(c, replicas) for name, c in configs.items()}
    for out in compiled.values():
        _time_steps(out, 1)
    timings: dict[str, list[dict]] = {name: [] for name in configs}
    names = list(configs)
    for i in range(rounds):
        for name in names if i % 2 == 0 else names[::-1]:
            timings[name].append(_time_steps(compiled[name], steps))
    return {
        name: _throughput_result(compiled[name], configs[name], replicas, timings[name], steps)
        for name in names
    }


def round_ratio(fast: dict, slow: dict) -> dict[str, float]:
    """``slow``'s step time over ``fast``'s (``fast``'s speed-up): from the medians, and, where
    both were timed in the same interleaved rounds, the median and quartiles of the per-round
    ratios."""
    out = {"ratio": fast["images_per_s"] / slow["images_per_s"]}
    if "rounds_step_s" in fast and "rounds_step_s" in slow:
        per_round = np.asarray(slow["rounds_step_s"]) / np.asarray(fast["rounds_step_s"])
        out.update(
            per_round_median=float(np.median(per_round)),
            per_round_q25=float(np.quantile(per_round, 0.25)),
            per_round_q75=float(np.quantile(per_round, 0.75)),
        )
    return out


def seeds_vmapped_vs_sequential(
    config, num_seeds: int, steps: int, measured_runs: int | None = None
) -> dict[str, float]:
    """Wall time (init + compile + ``steps`` steps) of ``num_seeds`` runs, vmapped vs one by one.

    Each sequential run builds, initialises and compiles its own program, as separate
    ``make train`` runs would. ``measured_runs`` < ``num_seeds`` times only that many
    and scales their mean to ``num_seeds`` (reported as ``sequential_extrapolated``).
    """
    batches = [synthetic_batch(config, np.random.default_rng(i)) for i in range(steps)]

    def run(replicas: int, seeds) -> float:
        t0 = time.perf_counter()
        program = TrainProgram.create(config, replicas)
        init_key, train_key = program.keys(np.asarray(seeds) if replicas else seeds[0])
        state = program.parallel.put_state(program.init_state(init_key, None))
        step = program.train_step()
        for b in batches:
            state, metrics = step(state, program.parallel.put_batch(b), train_key)
        jax.block_until_ready(metrics)
        return time.perf_counter() - t0

    seeds = list(range(num_seeds))
    vmapped = run(num_seeds, seeds)
    measured = min(measured_runs or num_seeds, num_seeds)
    times = [run(0, [s]) for s in seeds[:measured]]
    sequential = float(np.mean(times)) * num_seeds
    return {
        "vmapped_s": vmapped,
        "sequential_s": sequential,
        "single_runs_s": times,
        "sequential_extrapolated": measured < num_seeds,
        "speedup": sequential / vmapped,
    }


# --kernels: name -> (config.model.conv_impl, norm_impl, conv_precision).
KERNEL_SETS = {
    "xla": ("xla", "xla", "float32"),
    "onednn": ("onednn", "xla", "float32"),  # oneDNN convolutions, XLA's GroupNorm
    "native": ("onednn", "native", "float32"),  # and the native GroupNorm and Eq. 11
    # Both native kernels, convolution operands rounded to bfloat16 (oneDNN's bfloat16 kernels
    # where the CPU has them, else the same rounding with no speed gain).
    "native_bf16conv": ("onednn", "native", "bfloat16"),
}


def set_kernel_set(config, name: str) -> None:
    """Sets ``config.model``'s kernel fields to :data:`KERNEL_SETS` ``[name]``."""
    m = config.model
    m.conv_impl, m.norm_impl, m.conv_precision = KERNEL_SETS[name]


def _impl_suffix(kernels: str) -> str:
    return "" if kernels == "xla" else f"_{kernels}"


def _ratio_text(ratio: dict) -> str:
    """:func:`round_ratio`'s result as the benchmark prints it."""
    text = f"{ratio['ratio']:.2f}"
    if "per_round_median" in ratio:
        text += (
            f" (per round: median {ratio['per_round_median']:.2f}, "
            f"quartiles {ratio['per_round_q25']:.2f}-{ratio['per_round_q75']:.2f})"
        )
    return text


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", type=int, default=320)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument(
        "--steps", type=int, default=2, help="timed steps for images/s (per round)"
    )  # fmt: skip
    parser.add_argument(
        "--rounds", type=int, default=5,
        help="throughput: interleaved rounds of --steps steps per kernel set (each shape's "
        "kernel sets compiled together and timed in alternating order; per-round ratios); "
        "1: the sets one after another, each compiled just before it is timed",
    )  # fmt: skip
    parser.add_argument(
        "--crop", type=int, default=192, help="train_crop side of the n crop throughput (0: skip)"
    )
    parser.add_argument(
        "--compile-repeats",
        type=int,
        default=3,
        help="fresh compiles of the s step behind the reported median (compile only)",
    )
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument(
        "--seed-steps", type=int, default=10, help="steps of each run in the seeds benchmark"
    )
    parser.add_argument(
        "--sequential-runs",
        type=int,
        default=None,
        help="time only this many of the one-after-another runs and scale (default: all)",
    )
    parser.add_argument(
        "--only",
        choices=("compile", "throughput", "cache", "seeds"),
        action="append",
        help="parts to run (default: all)",
    )
    parser.add_argument(
        "--variants", nargs="+", choices=("n", "s"), default=["n", "s"],
        help="networks of the throughput runs at --size",
    )  # fmt: skip
    parser.add_argument(
        "--fast-compile", choices=("both", "off"), default="both",
        help="throughput with and without config.train.fast_compile, or only without",
    )  # fmt: skip
    parser.add_argument(
        "--replicas", type=int, default=0,
        help="also time n's step vmapped over this many seeds (a sweep group) on --crop px",
    )  # fmt: skip
    parser.add_argument(
        "--kernels",
        nargs="+",
        choices=tuple(KERNEL_SETS),
        default=None,
        help="kernel sets of the throughput runs (KERNEL_SETS: config.model.conv_impl, "
        "norm_impl and conv_precision), side by side (default: xla onednn native, and "
        "native_bf16conv where the CPU has bfloat16 units)",
    )
    parser.add_argument("--out", default="runs/bench/train.json")
    args = parser.parse_args(argv)
    if args.kernels is None:
        bf16 = ["native_bf16conv"] if cpu.has_bfloat16_units() else []
        args.kernels = ["xla", "onednn", "native", *bf16]
    args.kernels = list(dict.fromkeys(args.kernels))  # each set once, in the order given
    only = set(args.only or ("compile", "throughput", "cache", "seeds"))
    results = bench_results.start(devices=[str(d) for d in jax.devices()])
    if "compile" in only:
        configs = {
            "": bench_config("s", args.size, args.batch, 1000),
            "_fast": bench_config("s", args.size, args.batch, 1000, fast_compile=True),
        }
        for suffix, r in repeated_compile_time(configs, args.compile_repeats).items():
            results[f"s@{args.size}_compile{suffix}"] = r
            compile_mode = ", fast_compile" if suffix else ""
            print(
                f"s @ {args.size}px, batch {args.batch}{compile_mode}: compile median "
                f"{r['median_s']:.1f} s (min {r['min_s']:.1f}, max {r['max_s']:.1f}, "
                f"{len(r['compile_s'])} fresh compiles)"
            )
        ratio = (
            results[f"s@{args.size}_compile_fast"]["median_s"]
            / results[f"s@{args.size}_compile"]["median_s"]
        )
        results[f"s@{args.size}_compile_fast"]["ratio_to_default"] = ratio
        print(f"  fast_compile / default compile: {ratio:.2f}")
    if "throughput" in only:
        shapes = [(v, args.size, "") for v in args.variants] + (
            [("n", args.crop, "_crop")] if args.crop else []
        )
        if args.replicas:
            shapes.append(("n", args.crop or args.size, f"_x{args.replicas}"))
        fast_modes = (False, True) if args.fast_compile == "both" else (False,)
        for variant, size, suffix in shapes:
            vmapped = suffix.startswith("_x")
            replicas = args.replicas if vmapped else 0
            what = f"{variant} on {size}px crops" if suffix else f"{variant} @ {size}px"
            if vmapped:
                what = f"{variant} @ {size}px, {args.replicas} vmapped seeds"
            base = f"{variant}@{size}{suffix}"
            # Every (kernel set, fast_compile) pair of the shape in one group: timed in the same
            # rounds, so that both ratios below have per-round figures.
            configs, labels = {}, {}
            for impl in args.kernels:
                for fast in fast_modes:
                    c = bench_config(variant, size, args.batch, 1000, fast_compile=fast)
                    set_kernel_set(c, impl)
                    name = f"{base}{_impl_suffix(impl)}{'_fast' if fast else ''}"
                    configs[name] = c
                    labels[name] = f"kernels {impl}{', fast_compile' if fast else ''}"
            if args.rounds > 1:
                timed = interleaved_throughput(configs, args.steps, args.rounds, replicas)
            else:  # one after another, each compiled just before it is timed
                timed = {n: throughput(c, args.steps, replicas) for n, c in configs.items()}
            rounds = f", median of {args.rounds} rounds" if args.rounds > 1 else ""
            for name, r in timed.items():
                results[name] = r
                print(
                    f"{what}, batch {args.batch}, {labels[name]}: lower "
                    f"{r['lower_s']:.1f} s, compile {r['compile_s']:.1f} s, "
                    f"{r['images_per_s']:.2f} images/s{rounds}, {r['cores_busy']:.2f} cores "
                    f"busy, {r['page_faults_per_step']:.0f} page faults and "
                    f"{r['kernel_s_per_step'] * 1e3:.0f} ms of kernel time per step"
                )
            if len(fast_modes) == 2:
                for impl in args.kernels:
                    name = f"{base}{_impl_suffix(impl)}"
                    ratio = round_ratio(results[f"{name}_fast"], results[name])
                    results[f"{name}_fast"]["throughput_ratio_to_default"] = ratio["ratio"]
                    print(
                        f"  kernels {impl}: fast_compile / default images/s: {_ratio_text(ratio)}"
                    )
            if len(args.kernels) > 1 and "xla" in args.kernels:
                for impl in args.kernels:
                    if impl == "xla":
                        continue
                    for fast in ("", "_fast")[: len(fast_modes)]:
                        other = results[f"{base}{_impl_suffix(impl)}{fast}"]
                        ratio = round_ratio(other, results[f"{base}{fast}"])
                        other["throughput_ratio_to_xla"] = ratio["ratio"]
                        if "per_round_median" in ratio:
                            other["ratio_to_xla_per_round"] = ratio
                        mode = " (fast_compile)" if fast else ""
                        print(f"  kernels {impl} / xla images/s{mode}: {_ratio_text(ratio)}")
        if args.crop and "n" in args.variants:
            suffix = _impl_suffix(args.kernels[0])
            r = results[f"n@{args.crop}_crop{suffix}"]
            r["speedup_vs_full_frame"] = (
                r["images_per_s"] / results[f"n@{args.size}{suffix}"]["images_per_s"]
            )
            print(
                f"n on {args.crop}px crops: {r['speedup_vs_full_frame']:.2f}x the images/s "
                f"of n @ {args.size}px (kernels {args.kernels[0]})"
            )
    if "cache" in only:
        r = cached_compile_time(bench_config("s", args.size, args.batch, 1000))
        results[f"s@{args.size}_compile_cache"] = r
        print(
            f"s @ {args.size}px compile with an empty persistent cache: "
            f"cold {r['cold_compile_s']:.1f} s, read back {r['cached_compile_s']:.1f} s"
        )
    if "seeds" in only:
        r = seeds_vmapped_vs_sequential(
            seeds_config(args.seed_steps), args.seeds, args.seed_steps, args.sequential_runs
        )
        results[f"{args.seeds}_seeds"] = r
        how = (
            f" (mean of {len(r['single_runs_s'])} run(s) x {args.seeds})"
            if r["sequential_extrapolated"]
            else ""
        )
        print(
            f"{args.seeds} seeds of the seconds-scale network, {args.seed_steps} steps: "
            f"vmapped {r['vmapped_s']:.1f} s, one after another {r['sequential_s']:.1f} s{how}, "
            f"speed-up {r['speedup']:.2f}x"
        )
    return bench_results.finish(results, args.out)


if __name__ == "__main__":
    main()
