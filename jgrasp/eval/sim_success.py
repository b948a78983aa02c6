"""Simulated grasp success: the pybullet gripper executes predicted grasps on synthetic test scenes.

For each scene (a test sample carrying a ``scene_spec``), its best predicted
grasps (original pixels, by descending score) are executed one by one with
:func:`data_pipeline.synth.gripper.execute_grasp`, each trial on a freshly
rebuilt scene, until one succeeds or ``top_k`` have been tried:

* **top-1 success**: the best grasp succeeded;
* **top-k success**: one of the ``top_k`` best did (a robot that re-plans after a failure);
* **reasons**: outcome counts over every executed trial (``ok``,
  ``collision_on_approach``, ``empty_close``, ``slip``), plus ``no_detection``
  for scenes where the detector proposed nothing (counted as failed).

A trial costs ~0.3-0.5 s, hence ``config.eval.sim_num_scenes``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

import numpy as np
from tqdm import tqdm

ExecuteFn = Callable[..., dict]


def _default_execute() -> ExecuteFn:
    # Lazy: gripper imports pybullet (the physics simulator), needed only when trials run;
    # evaluate_params skips the trials with a warning where it cannot be imported.
    from data_pipeline.synth import gripper

    return gripper.execute_grasp


def simulate(
    results: list[dict],
    source,
    *,
    num_scenes: int,
    top_k: int,
    scenarios: tuple[str, ...],
    execute: ExecuteFn | None = None,
) -> dict | None:
    """Executes the predictions of up to ``num_scenes`` results whose sample has a ``scene_spec``.

    Args:
      results: per-image results (:mod:`jgrasp.eval.metrics` layout) with an ``index`` into
        ``source``.
      source: the split's random-access source of sample dicts (``scene_spec``, ``depth``, ``K``,
        ``T_base_cam``).
      num_scenes: scenes to try (the first ones in split order, for reproducibility).
      top_k: grasps tried per scene at most.
      scenarios: names of the scenario ids.
      execute: ``execute_grasp(scene_spec, grasp_px, depth, K, T_base_cam) -> {success, reason}``;
        default the synth gripper.

    Returns ``None`` if no scene could be simulated, else ``{"num_scenes", "num_trials", "top_k",
    "top1", "topk", "reasons": {reason: count},
    "per_scenario": {name: {"num_scenes", "top1", "topk"}}}``.
    """
    if num_scenes <= 0:
        return None
    execute = _default_execute() if execute is None else execute
    rows = []  # (scenario id, top-1 ok, top-k ok)
    reasons: Counter = Counter()
    bar = tqdm(total=num_scenes, desc="simulated grasps", unit="scene", leave=False)
    for r in results:
        if len(rows) >= num_scenes:
            break
        sample = source[int(r["index"])]
        spec = sample.get("scene_spec")
        if not spec:
            continue
        order = np.argsort(-np.asarray(r["pred_score"]), kind="stable")[:top_k]
        outcomes = []
        for i in order:
            try:
                trial = execute(
                    spec,
                    tuple(float(v) for v in np.asarray(r["pred_grasps"])[i]),
                    sample["depth"],
                    sample["K"],
                    sample["T_base_cam"],
                )
            except (
                ValueError
            ):  # the gripper's "no valid depth near the grasp centre": a failed trial
                trial = {"success": False, "reason": "no_depth_at_centre"}
            reasons[str(trial["reason"])] += 1
            outcomes.append(bool(trial["success"]))
            if outcomes[-1]:
                break
        if not outcomes:
            reasons["no_detection"] += 1
        rows.append((int(r["scenario"]), bool(outcomes[:1] and outcomes[0]), any(outcomes)))
        bar.update(1)
    bar.close()
    if not rows:
        return None
    sid, top1, topk = (np.array(c) for c in zip(*rows, strict=True))
    per_scenario = {}
    for s in sorted(set(sid.tolist())):
        name = scenarios[s] if 0 <= s < len(scenarios) else "unknown"
        sel = sid == s
        per_scenario[name] = {
            "num_scenes": int(sel.sum()),
            "top1": float(top1[sel].mean()),
            "topk": float(topk[sel].mean()),
        }
    return {
        "num_scenes": len(rows),
        "num_trials": int(sum(v for k, v in reasons.items() if k != "no_detection")),
        "top_k": int(top_k),
        "top1": float(top1.mean()),
        "topk": float(topk.mean()),
        "reasons": dict(reasons),
        "per_scenario": per_scenario,
    }
