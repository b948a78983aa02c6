"""Evaluation report: Markdown tables in the paper's layout, a JSON of every number, PNG figures.

Input is a list of **runs**, one per checkpoint (several = side by side, one
column each)::

    run = {
      "name": str,                      # column title (checkpoint folder name)
      "ckpt": str,                      # checkpoint path
      "eval_split": "test",
      "score_threshold": float,         # τ, chosen on run["threshold_split"] to maximise F1
      "threshold_split": str,
      "splits": {split: metrics.evaluate_results(...)},   # Table 2 rows; eval_split has the rest
      "sim": sim_success.simulate(...) or None,
      "overlays": [{"image": [S, S, 3] uint8, "gt": [G, 5], "pred": [D, 5], "score": [D],
                    "title": str}],     # input pixels, the same samples in every run
    }

Outputs (into ``out``): ``report.md``, ``metrics.json``, ``map_heatmap.png``
(Fig. 6: mAP@0.5, checkpoints × scenarios), ``pr_curves.png`` (one panel per
class, one line per checkpoint), ``overlays.png`` (Figs. 7/8: hard samples,
ground truth then each checkpoint's predictions with centre and closing axis).
"""

from __future__ import annotations

import json
import math
import os

import cv2
import matplotlib

matplotlib.use("Agg")  # files only; default fonts, nothing downloaded
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from data_pipeline import drawing
from jgrasp.core.names import cut_middle
from jgrasp.eval.metrics import (  # noqa: E402
    ERROR_KINDS,
    EXACT_COMPONENTS,
    FIXES,
    MISS_KINDS,
    SIZE_NAMES,
)

GT_COLOUR = (40, 200, 40)  # RGB
PRED_COLOUR = (230, 60, 30)
AXIS_COLOUR = (30, 120, 255)
OVERLAY_SIDE = 256  # px of one montage tile
OVERLAY_MAX_PRED = 3  # predictions drawn per tile (best first, score ≥ τ)
OVERLAY_TITLE = (  # the montage's entry in the report's figure list
    "hard samples: ground truth (green) and predictions (red), centre and closing axis (blue)"
)


# --------------------------------------------------------------------------- helpers


def _fmt(v, digits=3, percent=False) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{100 * v:.2f}" if percent else f"{v:.{digits}f}"


FIGURE_LABEL_CHARS = 40  # longest run name a figure shows whole


def _figure_label(name: str, limit: int = FIGURE_LABEL_CHARS) -> str:
    """``name`` cut in the middle to ``limit`` characters for a figure's ticks, titles, legends.

    A sweep's run names are their override lists (hundreds of characters); whole, they do
    not fit any figure (:func:`jgrasp.core.names.cut_middle`); the report's tables carry the
    whole name.
    """
    return cut_middle(name, limit)


def _markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _grouped_table(
    runs: list[dict], groups: list[str], metrics: list[tuple[str, callable]], group_title: str
) -> str:
    """One run: the paper's layout (a row per group, a column per metric).

    Several runs: a row per (group, metric), a column per run, so checkpoints sit side by side.
    ``metrics`` are ``(title, fn(run, group) -> str)``.
    """
    if len(runs) == 1:
        header = [group_title] + [m for m, _ in metrics]
        rows = [[g] + [fn(runs[0], g) for _, fn in metrics] for g in groups]
    else:
        header = [group_title, "metric"] + [r["name"] for r in runs]
        rows = [[g, m] + [fn(r, g) for r in runs] for g in groups for m, fn in metrics]
    return _markdown_table(header, rows)


def _eval(run: dict) -> dict:
    return run["splits"][run["eval_split"]]


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return None if not np.isfinite(x) else float(x)
    return x


def interpolated_pr(curve: dict, points: int = 101) -> list[float]:
    """Precision envelope (max precision at recall ≥ r) on ``points`` recalls 0, 0.01, ..., 1.

    The same 101-point recall grid as COCO's evaluation.
    """
    recall, precision = np.asarray(curve["recall"]), np.asarray(curve["precision"])
    grid = np.linspace(0.0, 1.0, points)
    if len(recall) == 0:
        return [0.0] * points
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    idx = np.searchsorted(recall, grid, side="left")
    return [float(envelope[i]) if i < len(envelope) else 0.0 for i in idx]


def summary_json(runs: list[dict]) -> dict:
    """Every number of the report, NaN -> null.

    Overlay images are left out; PR curves are sampled on a 101-point recall grid.
    """
    out = []
    for r in runs:
        splits = {}
        for s, m in r["splits"].items():
            splits[s] = {k: v for k, v in m.items() if k != "pr_curves"}
            splits[s]["pr_curves"] = [
                {"ap": c["ap"], "num_gt": c["num_gt"], "precision_at_recall": interpolated_pr(c)}
                for c in m["pr_curves"]
            ]
        out.append(
            {
                "name": r["name"],
                "ckpt": r.get("ckpt"),
                "eval_split": r["eval_split"],
                "score_threshold": r["score_threshold"],
                "threshold_split": r["threshold_split"],
                "splits": splits,
                "sim": r.get("sim"),
                "skipped": r.get("skipped", {}),
            }
        )
    return _jsonable({"runs": out})


# --------------------------------------------------------------------------- table cells
# A cell is ``fn(run, group) -> str`` for _grouped_table (``fn(run) -> str`` in Table 4); "–"
# marks a number the run does not have.


def _table2_cell(key: str, digits: int = 3, percent: bool = False):
    """Table 2: ``key`` of one split's ``table2`` block."""

    def cell(run: dict, split: str) -> str:
        table2 = run["splits"].get(split, {}).get("table2", {})
        return _fmt(table2.get(key), digits, percent)

    return cell


def _exact_row(run: dict) -> list[str]:
    exact = _eval(run)["exact_iou"]
    base = exact["matched"]

    def cell(v):
        missing = v is None or base is None or math.isnan(v) or math.isnan(base)
        return "–" if missing else f"{_fmt(v, 3)} ({v - base:+.3f})"

    return [run["name"], _fmt(base, 3), *[cell(exact[k]) for k in EXACT_COMPONENTS]]


def _fixed_row(run: dict) -> list[str]:
    fixed = _eval(run)["fixed_map50"]
    base = fixed["base"]
    cells = [
        "–"
        if math.isnan(fixed[k]) or math.isnan(base)
        else f"{_fmt(fixed[k], percent=True)} ({100 * (fixed[k] - base):+.2f})"
        for k in FIXES
    ]
    return [run["name"], _fmt(base, percent=True), *cells]


def _split_images(run: dict, split: str) -> str:
    return str(run["splits"].get(split, {}).get("num_images", "–"))


def _scenario_row(run: dict, group: str) -> dict:
    """Table 3: the metrics of a scenario or of one of the slices (jgrasp.eval.slices)."""
    e = _eval(run)
    return e["per_scenario"].get(group) or e.get("per_slice", {}).get(group) or {}


def _scenario_cell(key: str, digits: int = 3, percent: bool = False):
    def cell(run: dict, group: str) -> str:
        return _fmt(_scenario_row(run, group).get(key), digits, percent)

    return cell


def _matched_count(run: dict, group: str) -> str:
    return str(_scenario_row(run, group).get("count", "–"))


def _sim_cell(key: str):
    """Table 3: simulated success rate ``key`` ("top1" or "topk") of one scenario."""

    def cell(run: dict, group: str) -> str:
        per_scenario = (run.get("sim") or {}).get("per_scenario", {})
        return _fmt((per_scenario.get(group) or {}).get(key), percent=True)

    return cell


def _size_cell(size: str, key: str, digits: int = 3):
    """Table 4: ``key`` of the size bin ``size`` ("small", "medium" or "large")."""

    def cell(run: dict) -> str:
        return _fmt(_eval(run)["per_size"][size][key], digits)

    return cell


def _bin_cell(key: str, digits: int = 3, percent: bool = False, table="per_visibility"):
    """Binned-objects table (``per_visibility`` or ``per_label_count``): ``key`` of one bin."""

    def cell(run: dict, name: str) -> str:
        value = (_eval(run).get(table) or {}).get(name, {}).get(key)
        return str(value) if isinstance(value, int) else _fmt(value, digits, percent)

    return cell


def _bin_scenario_cell(scenario: str, table="per_visibility"):
    """Binned-objects table (``per_visibility`` or ``per_label_count``): "found % (objects)" of
    one scenario in one bin."""

    def cell(run: dict, name: str) -> str:
        entry = (_eval(run).get(table) or {}).get(name, {})
        counts = entry.get("per_scenario", {}).get(scenario)
        if not counts:
            return "–"
        return f"{_fmt(counts['recall'], percent=True)} ({counts['objects']})"

    return cell


def _mean_angle_error(run: dict) -> str:
    return _fmt(_eval(run)["overall_errors"]["angle_error_deg"], 2)


def _size_counts(run: dict) -> str:
    """Matched detections per size bin, "small / medium / large"."""
    return " / ".join(str(_eval(run)["per_size"][size]["count"]) for size in SIZE_NAMES)


def _class_cell(class_names: tuple[str, ...], key: str, digits: int = 3, percent: bool = False):
    """Per-class table: ``key`` of one class's entry of ``per_class``."""

    def cell(run: dict, name: str) -> str:
        value = _eval(run)["per_class"][class_names.index(name)][key]
        return str(value) if isinstance(value, int) else _fmt(value, digits, percent)

    return cell


def _class_ap_cell(k: int):
    """mAP table: AP@0.5 of class ``k`` in one scenario, or in the whole split ("all")."""

    def cell(run: dict, group: str) -> str:
        e = _eval(run)
        ap = (e if group == "all" else e["per_scenario"][group])["ap50"]
        return _fmt(ap[k] if k < len(ap) else None, percent=True)

    return cell


def _scenario_errors_cell(kind: str):
    """Error breakdown per scenario: the count of ``kind`` in one scenario."""

    def cell(run: dict, group: str) -> str:
        return str(_eval(run)["per_scenario"][group]["errors"][kind])

    return cell


def _map_cell(key: str):
    """mAP table: ``key`` of one scenario, or of the whole split for the group "all"."""

    def cell(run: dict, group: str) -> str:
        e = _eval(run)
        return _fmt((e if group == "all" else e["per_scenario"][group])[key], percent=True)

    return cell


# --------------------------------------------------------------------------- tables


def markdown_report(runs: list[dict], class_names: tuple[str, ...], figures: dict[str, str]) -> str:
    """The Markdown text of the report (see the module docstring)."""
    ev = [_eval(r) for r in runs]
    names = ", ".join(f"`{r['name']}` ({r.get('ckpt')})" for r in runs)
    if ev[0].get("match", "grasp") == "object":
        matching = (
            f" on {ev[0]['num_targets']} objects; matching per object: a detection is right "
            "if it fits any of its object's grasps, each object counts once"
        )
    else:
        matching = "; matching per grasp: every labelled grasp is a separate ground truth"
    thresholds = ", ".join(f"{r['name']} τ = {r['score_threshold']:.3f}" for r in runs)
    parts = [
        "# Evaluation report",
        f"Checkpoints: {names}. Tables on the **{runs[0]['eval_split']}** split "
        f"({ev[0]['num_images']} images, {ev[0]['num_gt']} ground-truth grasps{matching}). "
        f"Operating score threshold τ maximising F1 on the {runs[0]['threshold_split']} split: "
        f"{thresholds}. Definitions: `jgrasp/eval/metrics.py` docstring. "
        "Accuracy is detection precision at τ; "
        "AUC is the ROC area of the detection score, matched-to-GT detections as positives.",
    ]
    for r in runs:
        for split, items in (r.get("skipped") or {}).items():
            listed = "; ".join(f"#{it['index']}: {it['reason']}" for it in items[:10])
            more = f"; and {len(items) - 10} more" if len(items) > 10 else ""
            parts.append(
                f"**Skipped samples** (`{r['name']}`, {split} split): "
                f"{len(items)} images could not be used (`config.data.bad_sample='skip'`) "
                f"and are not scored: {listed}{more}."
            )

    splits = [s for s in runs[0]["splits"]]
    t2 = [
        ("Accuracy / %", _table2_cell("accuracy", percent=True)),
        ("Recall / %", _table2_cell("recall", percent=True)),
        ("F1", _table2_cell("f1", 4)),
        ("AUC", _table2_cell("auc", 4)),
        ("images", _split_images),
    ]
    parts += [
        "## Table 2: recognition performance per data subset",
        _grouped_table(runs, splits, t2, "Data subset"),
    ]

    scen = list(ev[0]["per_scenario"])
    slice_rows = list(ev[0].get("per_slice", {}))
    has_sim = any(r.get("sim") for r in runs)
    t3 = [
        ("IoU", _scenario_cell("iou")),
        ("Centre error / px", _scenario_cell("centre_error_px", 2)),
        (
            "Centre error along the closing direction (w) / px",
            _scenario_cell("centre_error_w_px", 2),
        ),
        ("Centre error along the jaws (h) / px", _scenario_cell("centre_error_h_px", 2)),
        ("Angle error / °", _scenario_cell("angle_error_deg", 2)),
        ("Width error / px", _scenario_cell("width_error_px", 2)),
        ("Height error / px", _scenario_cell("height_error_px", 2)),
        ("Grasp success prior score", _scenario_cell("prior_score")),
        ("matched", _matched_count),
    ]
    if has_sim:
        t3 += [
            ("Sim success top-1 / %", _sim_cell("top1")),
            (f"Sim success top-{runs[0]['sim']['top_k']} / %", _sim_cell("topk")),
        ]
    slice_note = ""
    if slice_rows:
        listed_slices = ", ".join(f"`{g}`" for g in slice_rows)
        slice_note = (
            f" Rows {listed_slices} are slices of the split across scenarios, "
            "from each scene's stored settings (`jgrasp/eval/slices.py`: "
            "metal share of the visible object pixels, camera tilt)."
        )
    parts += [
        "## Table 3: localisation per scenario",
        "IoU and errors are means over detections (score ≥ τ) assigned one-to-one to ground truth "
        "(Hungarian, IoU ≥ `error_match_iou`; per object, against its best-fitting grasp, "
        "in object matching); the prior score is their mean predicted score; "
        "sim success is the simulated gripper's success rate (`jgrasp/eval/sim_success.py`)."
        + slice_note,
        _grouped_table(runs, scen + slice_rows, t3, "Scenario"),
    ]

    t4 = [
        ("Small IoU", _size_cell("small", "iou")),
        ("Medium IoU", _size_cell("medium", "iou")),
        ("Large IoU", _size_cell("large", "iou")),
        ("Small centre error / px", _size_cell("small", "centre_error_px", 2)),
        ("Mean angle error / °", _mean_angle_error),
        ("small / medium / large matched", _size_counts),
    ]
    if ev[0].get("size_basis") == "object":
        size_basis = "Size = the object's area (its amodal mask) / image area"
    else:
        size_basis = (
            "Size = ground-truth rectangle area / image area (the samples carry no amodal masks)"
        )
    parts += [
        "## Table 4: localisation per object size",
        f"{size_basis}; bins in `config.eval.size_bins` "
        "(default COCO's 32² and 96² px on a 640² image: 0.25 % and 2.25 %).",
        _markdown_table(
            ["Checkpoint"] + [t for t, _ in t4],
            [[r["name"]] + [fn(r) for _, fn in t4] for r in runs],
        ),
    ]

    visibility = ev[0].get("per_visibility") or {}
    if visibility:
        scenario_names = list(next(iter(visibility.values()))["per_scenario"])
        visibility_cells = [
            ("objects", _bin_cell("objects")),
            ("found at τ / %", _bin_cell("recall", percent=True)),
            ("Table 3 pairs", _bin_cell("count")),
            ("IoU of the pairs", _bin_cell("iou")),
        ] + [(f"{s}: found / % (objects)", _bin_scenario_cell(s)) for s in scenario_names]
        parts += [
            "## Objects found per visibility (Eq. 2)",
            "Objects binned by their visibility v (visible / amodal pixels; bins in "
            "`config.eval.visibility_bins`); found: taken by a detection with score ≥ τ in the "
            "mAP matching at `map_iou` (Table 2's recall, split by occlusion). The pairs are "
            "Table 3's (class-agnostic, IoU ≥ `error_match_iou`) whose object lies in the bin, "
            "so they can outnumber the found objects. Samples without masks (public formats) "
            "have v = 1.",
            _grouped_table(runs, list(visibility), visibility_cells, "Visibility"),
        ]

    label_counts = ev[0].get("per_label_count") or {}
    if label_counts:
        scenario_names = list(next(iter(label_counts.values()))["per_scenario"])
        count_cells = [
            ("objects", _bin_cell("objects", table="per_label_count")),
            ("found at τ / %", _bin_cell("recall", percent=True, table="per_label_count")),
        ] + [
            (f"{s}: found / % (objects)", _bin_scenario_cell(s, "per_label_count"))
            for s in scenario_names
        ]
        parts += [
            "## Objects found per count of labelled grasps",
            "Objects binned by how many labelled rectangles they have (bins in "
            "`config.eval.label_count_bins`), found as in the table above: an object labelled at "
            "one position is found only by a detection that fits there, one labelled along its "
            "length by one almost anywhere on it. Without object ids (public formats) every "
            "rectangle is its own object, all in the first bin.",
            _grouped_table(runs, list(label_counts), count_cells, "Labelled grasps"),
        ]

    map_cells = [("mAP@0.5 / %", _map_cell("map50")), ("mAP@0.5:0.95 / %", _map_cell("map50_95"))]
    map_cells += [(f"{c} AP@0.5 / %", _class_ap_cell(k)) for k, c in enumerate(class_names)]
    parts += [
        "## mAP per scenario (Fig. 6)",
        "Beside each scenario's mAP, its AP@0.5 per class (– where it has no object of the class): "
        "which parts a scenario loses.",
        _grouped_table(runs, scen + ["all"], map_cells, "Scenario"),
    ]
    class_cells = [
        ("AP@0.5 / %", _class_cell(class_names, "ap50", percent=True)),
        ("objects", _class_cell(class_names, "num_targets")),
        ("matched", _class_cell(class_names, "count")),
        ("IoU", _class_cell(class_names, "iou")),
        ("Centre error (w) / px", _class_cell(class_names, "centre_error_w_px", 2)),
        ("Centre error (h) / px", _class_cell(class_names, "centre_error_h_px", 2)),
        ("Angle error / °", _class_cell(class_names, "angle_error_deg", 2)),
        ("Width error / px", _class_cell(class_names, "width_error_px", 2)),
    ]
    parts += [
        "## Localisation per class",
        "AP at IoU 0.5 (VOC all-point interpolation); the targets of the class (objects, in "
        "object matching); the errors as in Table 3, over the pairs whose ground truth has "
        "the class, whatever class the detection predicted. `matched` against `objects` says "
        "how many of a class's objects a detection above τ lies on at all.",
        _grouped_table(runs, list(class_names), class_cells, "Class"),
    ]

    if "confusion" in ev[0]:
        labels = list(class_names) + ["background"]
        parts += [
            "## Confusion matrix",
            "Detections with score ≥ τ assigned one-to-one to objects "
            "(class-agnostic, maximal total IoU, IoU ≥ `map_iou`); rows: true class, "
            "columns: predicted class. The background row counts unmatched detections "
            "(false positives), the background column missed objects.",
        ]
        for r in runs:
            m = _eval(r)["confusion"]
            if len(runs) > 1:
                parts.append(f"`{r['name']}`:")
            parts.append(
                _markdown_table(
                    ["true ↓ predicted →"] + labels,
                    [[labels[i]] + [str(v) for v in m[i]] for i in range(len(m))],
                )
            )

    if "errors" in ev[0]:
        kinds = ERROR_KINDS + MISS_KINDS
        parts += [
            "## Error breakdown",
            "Detections with score ≥ τ after the mAP@0.5 matching: `tp` matched; `duplicate` "
            "IoU ≥ 0.5 with an object of its class already found; `wrong_class` IoU ≥ 0.5 only "
            "with objects of other classes; `poor_localisation` best IoU in [`near_iou`, 0.5); "
            "`background` below `near_iou`. Objects not matched: `missed_near` some detection "
            "overlaps them by IoU ≥ `near_iou`, `missed` none does. "
            "Definitions: `jgrasp/eval/metrics.py`.",
            _markdown_table(
                ["Checkpoint", *[f"`{k}`" for k in kinds]],
                [[r["name"], *[str(_eval(r)["errors"][k]) for k in kinds]] for r in runs],
            ),
        ]
        if all("errors" in e["per_scenario"][g] for e in ev for g in scen):
            parts += [
                "Per scenario, at the same τ:",
                _grouped_table(
                    runs, scen, [(f"`{k}`", _scenario_errors_cell(k)) for k in kinds], "Scenario"
                ),
            ]
    if "fixed_map50" in ev[0]:
        parts += [
            "What each kind costs (TIDE's oracle, over all detections, no τ): mAP@0.5 with that "
            "kind fixed alone, its gain in brackets. Duplicates and background detections "
            "removed; a wrong-class or poorly placed detection made the match of its object if "
            "that object is still free, else removed; `missed` objects (no detection overlaps "
            "them by `near_iou`) left out of the recall. The gains do not add up. "
            "Definitions: `jgrasp/eval/metrics.py` (`fixed_error_maps`).",
            _markdown_table(
                ["Checkpoint", "mAP@0.5 / %", *[f"`{k}` fixed / %" for k in FIXES]],
                [_fixed_row(r) for r in runs],
            ),
        ]

    if "exact_iou" in ev[0]:
        names = {
            "centre_w": "centre (w)",
            "centre_h": "centre (h)",
            "width": "width",
            "height": "height",
            "angle": "angle",
        }
        parts += [
            "What each error costs the IoU: the mean IoU of the localisation pairs (Table 3's) "
            "with one part of each detection made its target rectangle's and nothing else, the "
            "gain in brackets: the centre along the closing direction (w) or along the jaws (h), "
            "the width, the jaw height, the angle. The gains do not add up. "
            "Definitions: `jgrasp/eval/metrics.py` (`exact_component_ious`).",
            _markdown_table(
                ["Checkpoint", "IoU", *[f"{names[k]} exact" for k in EXACT_COMPONENTS]],
                [_exact_row(r) for r in runs],
            ),
        ]

    rect = _eval(runs[0])["rectangle"]
    parts += [
        "## Rectangle metric (Cornell/Jacquard: |Δθ| ≤ 30° and IoU > 0.25)",
        _markdown_table(
            ["Checkpoint", "top-1 / %", f"top-{rect['k']} / %", "images"],
            [
                [
                    r["name"],
                    _fmt(_eval(r)["rectangle"]["top1"], percent=True),
                    _fmt(_eval(r)["rectangle"]["topk"], percent=True),
                    str(_eval(r)["rectangle"]["num_images"]),
                ]
                for r in runs
            ],
        ),
    ]

    if has_sim:
        rows = []
        for r in runs:
            s = r.get("sim")
            if not s:
                continue
            reasons = ", ".join(f"{k}: {v}" for k, v in sorted(s["reasons"].items()))
            rows.append(
                [
                    r["name"],
                    str(s["num_scenes"]),
                    _fmt(s["top1"], percent=True),
                    _fmt(s["topk"], percent=True),
                    str(s["num_trials"]),
                    reasons,
                ]
            )
        parts += [
            "## Simulated grasp success",
            "Each scene rebuilt from its `scene_spec`; its best grasps executed in turn "
            f"until one succeeds (at most top-{runs[0]['sim']['top_k']}). "
            "Failure reasons counted over all trials.",
            _markdown_table(
                ["Checkpoint", "scenes", "top-1 / %", "top-k / %", "trials", "outcomes"], rows
            ),
        ]

    parts += ["## Figures"] + [f"![{k}]({os.path.basename(v)})" for k, v in figures.items()]
    return "\n\n".join(parts) + "\n"


# --------------------------------------------------------------------------- figures


def plot_map_heatmap(runs: list[dict], path: str) -> str:
    """Fig. 6 equivalent: mAP@0.5 (%) as a checkpoints × scenarios heatmap.

    The last column is all scenarios together.
    """
    scen = list(_eval(runs[0])["per_scenario"])
    values = (
        np.array(
            [
                [_eval(r)["per_scenario"].get(s, {}).get("map50", np.nan) for s in scen]
                + [_eval(r)["map50"]]
                for r in runs
            ],
            dtype=np.float64,
        )
        * 100
    )
    scen = scen + ["all"]
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * max(len(scen), 1), 1.2 + 0.6 * len(runs)))
    im = ax.imshow(np.nan_to_num(values, nan=0.0), cmap="viridis", vmin=0, vmax=100, aspect="auto")
    ax.set_xticks(range(len(scen)), scen, rotation=20, ha="right")
    ax.set_yticks(range(len(runs)), [_figure_label(r["name"]) for r in runs])
    for i in range(values.shape[0]):
        for j in range(values.shape[1]):
            txt = "–" if np.isnan(values[i, j]) else f"{values[i, j]:.1f}"
            ax.text(
                j, i, txt, ha="center", va="center", color="white" if values[i, j] < 60 else "black"
            )
    fig.colorbar(im, ax=ax, label="mAP@0.5 / %")
    ax.set_title("mAP@0.5 per scenario")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_pr_curves(runs: list[dict], class_names: tuple[str, ...], path: str) -> str:
    """Per-class precision-recall curves (IoU ``pr_iou``), a line per checkpoint, AP in legends."""
    n = len(class_names)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.2 * rows), squeeze=False)
    for c, name in enumerate(class_names):
        ax = axes[c // cols][c % cols]
        for r in runs:
            curve = _eval(r)["pr_curves"][c]
            if len(curve["recall"]):
                ax.step(
                    np.r_[0, curve["recall"]],
                    np.r_[1, curve["precision"]],
                    where="post",
                    label=f"{_figure_label(r['name'])} AP {_fmt(curve['ap'], percent=True)}",
                )
        ax.set_title(f"{name} (n GT = {_eval(runs[0])['pr_curves'][c]['num_gt']})")
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.02)
        ax.set_xlabel("recall")
        ax.set_ylabel("precision")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="lower left")
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_confusion(runs: list[dict], class_names: tuple[str, ...], path: str) -> str:
    """The confusion matrix of each run, one panel each.

    Cells show counts; the colour is the share of the true-class row.
    """
    labels = list(class_names) + ["background"]
    fig, axes = plt.subplots(
        1,
        len(runs),
        figsize=(1.2 + 0.9 * len(labels) * len(runs), 0.9 * len(labels) + 1.2),
        squeeze=False,
    )
    for ax, r in zip(axes[0], runs, strict=True):
        m = np.asarray(_eval(r)["confusion"], np.float64)
        share = m / np.maximum(m.sum(axis=1, keepdims=True), 1.0)
        ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
        ax.set_xticks(range(len(labels)), labels, rotation=30, ha="right")
        ax.set_yticks(range(len(labels)), labels)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                ax.text(
                    j,
                    i,
                    str(int(m[i, j])),
                    ha="center",
                    va="center",
                    color="white" if share[i, j] > 0.6 else "black",
                )
        ax.set_title(_figure_label(r["name"]))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_grasps(
    image: np.ndarray, grasps: np.ndarray, colour, thickness: int = 2, axis: bool = True
) -> np.ndarray:
    """Draws ``[N, 5]`` grasps on the RGB ``image``: rectangles with thicker jaws.

    With ``axis``, also each grasp's centre and closing axis.
    """
    return drawing.draw_grasps(
        image,
        grasps,
        colour,
        opening_thickness=thickness,
        jaw_thickness=thickness + 1,
        axis_colour=AXIS_COLOUR if axis else None,
    )


def _tile(image: np.ndarray, grasps: np.ndarray, colour, label: str) -> np.ndarray:
    h, w = image.shape[:2]
    s = OVERLAY_SIDE / max(h, w)
    big = cv2.resize(
        np.ascontiguousarray(image), (round(w * s), round(h * s)), interpolation=cv2.INTER_LINEAR
    )
    g = np.asarray(grasps, np.float64).reshape(-1, 5).copy()
    g[:, :4] *= s
    out = draw_grasps(big, g, colour)
    cv2.rectangle(out, (0, 0), (OVERLAY_SIDE, 16), (0, 0, 0), -1)
    cv2.putText(
        out, label[:42], (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA
    )
    return out


def overlay_montage(runs: list[dict], path: str) -> str | None:
    """Figs. 7/8: one row per hard sample.

    Each row shows the ground truth, then each checkpoint's best predictions (score ≥ τ).
    """
    samples = runs[0].get("overlays") or []
    if not samples:
        return None
    rows = []
    for k, sample in enumerate(samples):
        row = [_tile(sample["image"], sample["gt"], GT_COLOUR, f"GT {sample['title']}")]
        for r in runs:
            if k >= len(r["overlays"]):  # a run over other data: leave its tile empty
                row.append(np.zeros_like(row[0]))
                continue
            o = r["overlays"][k]
            keep = np.flatnonzero(np.asarray(o["score"]) >= r["score_threshold"])[:OVERLAY_MAX_PRED]
            best = f"{o['score'][keep[0]]:.2f}" if len(keep) else "none"
            row.append(
                _tile(
                    o["image"],
                    np.asarray(o["pred"]).reshape(-1, 5)[keep],
                    PRED_COLOUR,
                    f"{_figure_label(r['name'])} top score {best}",
                )
            )
        rows.append(np.concatenate(row, axis=1))
    montage = np.concatenate(rows, axis=0)
    cv2.imwrite(path, cv2.cvtColor(montage, cv2.COLOR_RGB2BGR))
    return path


# --------------------------------------------------------------------------- entry point


def write_report(runs: list[dict], out: str, class_names: tuple[str, ...]) -> dict[str, str]:
    """Writes report.md, metrics.json and the PNGs into ``out``; returns ``{name: path}``."""
    if not runs:
        raise ValueError("write_report needs at least one run")
    os.makedirs(out, exist_ok=True)
    figures = {
        "mAP@0.5 per scenario": plot_map_heatmap(runs, os.path.join(out, "map_heatmap.png")),
        "PR curves": plot_pr_curves(runs, class_names, os.path.join(out, "pr_curves.png")),
    }
    if "confusion" in _eval(runs[0]):
        figures["confusion matrix"] = plot_confusion(
            runs, class_names, os.path.join(out, "confusion.png")
        )
    montage = overlay_montage(runs, os.path.join(out, "overlays.png"))
    if montage:
        figures[OVERLAY_TITLE] = montage
    paths = {"report": os.path.join(out, "report.md"), "metrics": os.path.join(out, "metrics.json")}
    with open(paths["metrics"], "w") as f:
        json.dump(summary_json(runs), f, indent=1, allow_nan=False)
    with open(paths["report"], "w") as f:
        f.write(markdown_report(runs, class_names, figures))
    paths.update({os.path.splitext(os.path.basename(p))[0]: p for p in figures.values()})
    return paths
