"""What the input pipeline costs the training loop: ``make bench-feed EXP=quickstart``.

``python -m jgrasp.bench.feed --config=experiments/<name>.py [--config.<field>=...]
[--rounds 4] [--steps 30]``: the experiment's compiled train step at its first phase's shapes
(its ``config.data.train_crop`` crops where it trains on crops first), fed three ways, round
after round in alternating order:

* ``pipeline``: the batches of the experiment's own grain iterator (``config.data.num_workers``
  workers), as ``jgrasp train`` gets them;
* ``reused``: the first of those batches again at every step: no input work at all;
* ``fresh``: a new host copy of that batch at every step: the memory traffic of a new batch
  (allocation, page faults, the copy in) without making it.

Per feed: ms per step (the median over rounds), and the CPU time per step of the grain worker
processes and of the training process (all its threads), from ``/proc``; then ``pipeline /
reused``. The workers' CPU time is what the pipeline takes from the cores the step runs on;
the difference between the feeds is what it costs the step. Each round's steps are timed from
the first dispatch to the last step's result, like the training loop's metrics window.

Prints the CPU line and the table, and writes ``--out`` (JSON). The numbers depend on the
machine and on whatever else runs on it: compare feeds within one run.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable

import jax
import numpy as np
from absl import flags
from ml_collections import config_flags

from data_pipeline import pipeline
from data_pipeline.formats import sources
from jgrasp.bench import results as bench_results
from jgrasp.runtime import config_check
from jgrasp.train import loop

FEEDS = ("pipeline", "reused", "fresh")


def children_cpu_s(parent: int | None = None) -> float:
    """CPU seconds (user + system) used so far by the live child processes of ``parent``
    (default: this process), from ``/proc/<pid>/stat``; 0 where ``/proc`` has none."""
    parent = os.getpid() if parent is None else parent
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for entry in os.listdir("/proc") if os.path.isdir("/proc") else ():
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:  # exited meanwhile
            continue
        # After the command name: state, ppid, ..., utime (14th field), stime (15th).
        if int(fields[1]) == parent:
            total += (int(fields[11]) + int(fields[12])) / tick
    return total


def own_cpu_s() -> float:
    """CPU seconds (user + system) of this process, all its threads."""
    t = os.times()
    return t.user + t.system


def feed_costs(config, *, rounds: int, steps: int, warmup: int = 5) -> dict:
    """``{feed: {"ms_per_step", "worker_cpu_ms_per_step", "process_cpu_ms_per_step",
    "rounds_ms"}}`` for :data:`FEEDS`, and ``"pipeline_over_reused"``: see the module docstring.

    ``config``: a train config (an experiment's); its first phase's batches are used.
    """
    program = loop.TrainProgram.create(config, 0)
    init_key, train_key = program.keys(config.seed)
    parallel = program.parallel
    state = parallel.put_state(program.init_state(init_key, None))
    step = program.train_step()
    iterator = pipeline.make_iterator(
        config,
        "train",
        train=True,
        crop_batches=loop.crop_batches(config, program.total_steps),
    )
    try:
        # A copy in ordinary memory: a batch kept across rounds must not pin grain's shared memory.
        first = jax.tree.map(np.array, next(iterator))
        batches: dict[str, Callable[[], dict]] = {
            "pipeline": lambda: next(iterator),
            "reused": lambda: first,
            "fresh": lambda: jax.tree.map(np.copy, first),
        }
        metrics = None
        for _ in range(max(warmup, 1)):  # the first call compiles
            state, metrics = step(state, parallel.put_batch(next(iterator)), train_key)
        jax.block_until_ready(metrics)
        out = {feed: {"rounds_ms": [], "worker_ms": [], "process_ms": []} for feed in FEEDS}
        for r in range(rounds):
            for feed in FEEDS if r % 2 == 0 else FEEDS[::-1]:
                workers, process, start = children_cpu_s(), own_cpu_s(), time.perf_counter()
                for _ in range(steps):
                    state, metrics = step(state, parallel.put_batch(batches[feed]()), train_key)
                jax.block_until_ready(metrics)
                wall = time.perf_counter() - start
                out[feed]["rounds_ms"].append(wall / steps * 1e3)
                out[feed]["worker_ms"].append((children_cpu_s() - workers) / steps * 1e3)
                out[feed]["process_ms"].append((own_cpu_s() - process) / steps * 1e3)
    finally:
        iterator.close()
    results: dict = {}
    for feed, r in out.items():
        results[feed] = {
            "ms_per_step": float(np.median(r["rounds_ms"])),
            "worker_cpu_ms_per_step": float(np.median(r["worker_ms"])),
            "process_cpu_ms_per_step": float(np.median(r["process_ms"])),
            "rounds_ms": r["rounds_ms"],
        }
    results["pipeline_over_reused"] = (
        results["pipeline"]["ms_per_step"] / results["reused"]["ms_per_step"]
    )
    return results


def parse_flags(argv: list[str]) -> flags.FlagValues:
    """``argv`` (program name first) -> its flags, in a registry of their own (the CLI's
    ``--config`` lives in absl's global one)."""
    fv = flags.FlagValues()
    config_flags.DEFINE_config_file(
        "config", None, "experiment config file", flag_values=fv, lock_config=True, sys_argv=argv
    )
    flags.DEFINE_integer("rounds", 4, "timed rounds per feed", flag_values=fv)
    flags.DEFINE_integer("steps", 30, "steps per round", flag_values=fv)
    flags.DEFINE_integer("warmup", 5, "untimed steps after compiling", flag_values=fv)
    flags.DEFINE_string("out", "runs/bench/feed.json", "JSON results", flag_values=fv)
    fv(argv)
    if fv.config is None:
        raise SystemExit("--config=experiments/<name>.py is required")
    return fv


def main(argv: list[str] | None = None) -> dict:
    fv = parse_flags(sys.argv if argv is None else argv)
    config = fv.config
    config_check.check_config(config)
    try:
        sources.make_source(config.data, "train")
    except FileNotFoundError as e:  # no dataset yet: the message says how to make it
        raise SystemExit(str(e)) from None
    crop = int(config.data.train_crop)
    shape = f"{crop} px crops" if crop else f"{int(config.data.image_size)} px frames"
    results = bench_results.start(config=config.name, shape=shape)  # prints the CPU line
    print(
        f"{config.name}: train step on {shape}, batch {int(config.data.batch_size)}, "
        f"{int(config.data.num_workers)} grain worker(s); {fv.rounds} rounds x "
        f"{fv.steps} steps per feed, alternating order",
        flush=True,
    )
    costs = feed_costs(config, rounds=fv.rounds, steps=fv.steps, warmup=fv.warmup)
    print(f"{'feed':<10} {'ms/step':>8} {'worker CPU ms/step':>19} {'process CPU ms/step':>20}")
    for feed in FEEDS:
        c = costs[feed]
        print(
            f"{feed:<10} {c['ms_per_step']:>8.1f} {c['worker_cpu_ms_per_step']:>19.1f} "
            f"{c['process_cpu_ms_per_step']:>20.1f}"
        )
    print(f"pipeline / reused: {costs['pipeline_over_reused']:.2f}x the step time")
    results.update(costs)
    return bench_results.finish(results, fv.out)


if __name__ == "__main__":
    main()
