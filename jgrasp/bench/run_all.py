"""``make bench``: every benchmark, one after another, each in its own process.

Separate processes keep one benchmark's compiled programs, threads and memory
from skewing the next. Figures are printed by each benchmark; compare ratios
measured in the same run, not numbers from different machines or loads.

    python -m jgrasp.bench.run_all            # synth, data, model, train, infer
    python -m jgrasp.bench.run_all model data # a subset, in this order
"""

from __future__ import annotations

import subprocess
import sys
import time

BENCHMARKS = ("synth", "data", "model", "train", "infer")


def main(argv: list[str]) -> int:
    names = argv or list(BENCHMARKS)
    unknown = sorted(set(names) - set(BENCHMARKS))
    if unknown:
        print(f"unknown benchmark(s) {unknown}; choose from {BENCHMARKS}", file=sys.stderr)
        return 2
    failed = []
    for name in names:
        print(f"\n=== jgrasp.bench.{name} ===", flush=True)
        start = time.perf_counter()
        rc = subprocess.call([sys.executable, "-m", f"jgrasp.bench.{name}"])
        print(f"=== {name}: exit {rc}, {time.perf_counter() - start:.0f} s wall ===", flush=True)
        if rc:
            failed.append(name)
    if failed:
        print(f"failed: {failed}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
