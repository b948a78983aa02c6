"""Speed of the synthetic scene generator, per scenario, with and without simulated grasp trials.

    python -m jgrasp.bench.synth [--size 320] [--scenes 4] [--trial_scenes 1] [--trials 3]

Each scenario is benchmarked alone (its ``scenario_mix`` one-hot), in this
process (one core). Printed per scenario: wall and CPU seconds per scene
without trials and with ``--trials`` gripper trials per object. Wall time is
inflated when the machine is shared; CPU seconds (``time.process_time``) is
the cost on one free core, so ``scenes/s/core = 1 / CPU s per scene``.
"""

from __future__ import annotations

import time

import numpy as np
from absl import app, flags

from data_pipeline.synth import config as synth_config
from data_pipeline.synth import generate
from data_pipeline.vocabulary import SCENARIOS

_SIZE = flags.DEFINE_integer("size", 320, "Rendered image side, pixels.")
_SCENES = flags.DEFINE_integer("scenes", 4, "Scenes per scenario without trials.")
_TRIAL_SCENES = flags.DEFINE_integer("trial_scenes", 1, "Scenes per scenario with gripper trials.")
_TRIALS = flags.DEFINE_integer("trials", 3, "Gripper trials per object in the 'with trials' runs.")


def time_scenes(
    scenes_cfg, scenario: str, n: int, first_index: int = 1000
) -> tuple[float, float, float]:
    """Generates ``n`` scenes of ``scenario``: (wall s/scene, CPU s/scene, grasps/scene)."""
    cfg = scenes_cfg.copy_and_resolve_references()
    for name in SCENARIOS:
        cfg.scenario_mix[name] = 1.0 if name == scenario else 0.0
    wall, cpu, grasps = [], [], []
    for i in range(first_index, first_index + n):
        w0, c0 = time.perf_counter(), time.process_time()
        s = generate.scene_sample(cfg, 0, i)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
        grasps.append(len(s["grasps"]))
    return float(np.mean(wall)), float(np.mean(cpu)), float(np.mean(grasps))


def main(argv):
    del argv
    cfg = synth_config.default()
    cfg.image_size = _SIZE.value
    generate.scene_sample(cfg, 0, 0)  # warm-up: imports, mesh cache
    print(f"synthetic scenes at {_SIZE.value} px (one process)")
    print(
        f"{'scenario':16s} {'mode':26s} {'wall s/scene':>12s} {'CPU s/scene':>12s} "
        f"{'scenes/s/core':>14s} {'grasps':>7s}"
    )
    totals = {"geometric": [], "simulated": []}
    for scenario in SCENARIOS:
        for mode, n, trials in (
            ("geometric", _SCENES.value, 0),
            ("simulated", _TRIAL_SCENES.value, _TRIALS.value),
        ):
            if n <= 0:
                continue
            cfg.sim_trials_per_object = trials
            wall, cpu, grasps = time_scenes(cfg, scenario, n)
            totals[mode].append(cpu)
            label = mode if trials == 0 else f"{mode} ({trials} trials/obj)"
            print(
                f"{scenario:16s} {label:26s} {wall:12.3f} {cpu:12.3f} {1 / cpu:14.2f} {grasps:7.1f}"
            )
    for mode, cpus in totals.items():
        if cpus:
            mean = np.mean(cpus)
            print(f"{'all (mean)':16s} {mode:26s} {'':12s} {mean:12.3f} {1 / mean:14.2f}")


if __name__ == "__main__":
    app.run(main)
