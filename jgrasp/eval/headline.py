"""The headline figures of an evaluation: a sweep's result columns and ``make train``'s summary.

Read from the ``metrics.json`` that :func:`jgrasp.eval.run.evaluate_for_config`
writes (:func:`jgrasp.eval.report.summary_json`), so a finished run can be
summarised again without evaluating it.
"""

from __future__ import annotations

import math

# The evaluation columns: (column suffix, title in results.md, digits, path in the eval split's
# entry of metrics.json (jgrasp.eval.report.summary_json), or ("sim", ...) for the simulated
# trials). Column names are "<config.eval.split>/<suffix>", e.g. "test/map50".
EVAL_COLUMNS = (
    ("map50", "mAP@0.5", 3, ("map50",)),
    ("map50_95", "mAP@0.5:0.95", 3, ("map50_95",)),
    ("rect_top1", "rectangle top-1", 3, ("rectangle", "top1")),
    ("matched_iou", "IoU of matched", 3, ("overall_errors", "iou")),
    ("angle_error_deg", "angle error (°)", 1, ("overall_errors", "angle_error_deg")),
    # The matched centres' error along the jaws: along a bar, where the label's position is
    # decided (data_pipeline.synth.labels.along_positions).
    (
        "centre_error_h_px",
        "centre error along the jaws (px)",
        2,
        ("overall_errors", "centre_error_h_px"),
    ),
    ("sim_success_top1", "sim. success top-1", 3, ("sim", "top1")),
)


def eval_columns(metrics_json: dict) -> dict[str, float]:
    """:data:`EVAL_COLUMNS` of an eval ``metrics.json`` (its first run).

    A value the evaluation could not give is NaN (no matched detection: IoU and angle
    error; stored as null); the simulated success is left out when no trial ran (the data
    have no ``scene_spec``, or pybullet is missing).
    """
    run = metrics_json["runs"][0]
    split = run["eval_split"]
    sources = {"sim": run.get("sim")}
    out = {}
    for suffix, _, _, path in EVAL_COLUMNS:
        node = sources[path[0]] if path[0] in sources else run["splits"][split][path[0]]
        for key in path[1:]:
            node = None if node is None else node.get(key)
        if node is None and path[0] in sources:
            continue
        out[f"{split}/{suffix}"] = float("nan") if node is None else float(node)
    return out


def summary_line(columns: dict[str, float]) -> str:
    """``"test: mAP@0.5 36.0 %, mAP@0.5:0.95 14.2 %, ..."`` from :func:`eval_columns`."""
    split = next(iter(columns)).split("/")[0] if columns else "test"
    parts = []
    for suffix, title, _, _ in EVAL_COLUMNS:
        value = columns.get(f"{split}/{suffix}")
        if value is None:
            continue
        if suffix == "angle_error_deg":
            parts.append(f"{title} {value:.1f}" if math.isfinite(value) else f"{title} n/a")
        elif suffix in ("matched_iou", "centre_error_h_px"):
            parts.append(f"{title} {value:.2f}" if math.isfinite(value) else f"{title} n/a")
        else:
            parts.append(f"{title} {100 * value:.1f} %")
    return f"{split}: " + ", ".join(parts)
