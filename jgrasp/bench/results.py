"""What every benchmark records next to its figures: the load it ran under, where it wrote them."""

from __future__ import annotations

import json
import os

from jgrasp.ops import cpu
from jgrasp.ops.native import library
from jgrasp.runtime import huge_pages


def start(**fields) -> dict:
    """A results dict stamped with the CPU (model, vector flags), the oneDNN ISA where the
    library is built, whether large allocations get huge pages, and the load average (1, 5,
    15 min) at start; prints the CPU line."""
    machine = cpu.describe()
    reason = library.unavailable_reason()
    machine["onednn"] = library.effective_isa() if reason is None else f"unavailable: {reason}"
    machine["huge_pages"] = huge_pages.status()
    print(
        f"CPU: {machine['model']}, {machine['cores']} cores, flags {' '.join(machine['flags'])}; "
        f"oneDNN {machine['onednn']}; {huge_pages.describe(machine['huge_pages'])}"
    )
    return {"load_avg": os.getloadavg(), "cpu_count": os.cpu_count(), "cpu": machine, **fields}


def finish(results: dict, out: str) -> dict:
    """Stamps the final load average, prints both, writes ``results`` as JSON to ``out``."""
    results["load_avg_end"] = os.getloadavg()
    print(
        f"load average (1, 5, 15 min) at start {results['load_avg']}, "
        f"at end {results['load_avg_end']} on {results['cpu_count']} cores"
    )
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        json.dump(results, f, indent=2)
    print(f"wrote {out}")
    return results
