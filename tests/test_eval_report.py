"""Report files from a small fake result set, simulated-success bookkeeping, checkpoint errors."""

import json
import os
import warnings

import numpy as np
import pytest

from jgrasp.eval import config as eval_config
from jgrasp.eval import metrics, report, run, sim_success

SCENARIOS = ("part_sorting", "in_box", "assembly", "mixed_stacking")
CLASSES = ("shaft", "plate")


def fake_results(seed, n=6, jitter=1.0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        gt = np.column_stack(
            [rng.uniform(20, 80, (3, 2)), rng.uniform(8, 20, (3, 2)), rng.uniform(-1.5, 1.5, 3)]
        )
        pred = gt + rng.normal(0, jitter, gt.shape) * [1, 1, 1, 1, 0.05]
        pred = np.vstack([pred, [[5, 5, 6, 6, 0.0]]])  # plus one false positive
        out.append(
            {
                "index": i,
                "pred_grasps": pred,
                "pred_class": np.array([0, 1, 0, 1]),
                "pred_score": np.array([0.9, 0.8, 0.7, 0.6]),
                "gt_grasps": gt,
                "gt_class": np.array([0, 1, 0]),
                "gt_visibility": np.array([1.0, 0.5, 0.2]),
                "scenario": i % 2,
                "image_area": 100.0 * 100.0,
            }
        )
    return out


def fake_run(name, seed):
    cfg = eval_config.default()
    res = fake_results(seed)
    tau = metrics.f1_optimal_threshold(res)
    splits = {
        s: metrics.evaluate_results(
            res, num_classes=2, scenarios=SCENARIOS, eval_cfg=cfg, score_threshold=tau
        )
        for s in ("val", "test")
    }
    image = np.full((64, 64, 3), 90, np.uint8)
    overlays = [
        {
            "image": image,
            "gt": r["gt_grasps"] * [0.64, 0.64, 0.64, 0.64, 1],
            "pred": r["pred_grasps"] * 0.64,
            "score": r["pred_score"],
            "title": f"#{r['index']}",
        }
        for r in res[:2]
    ]
    sim = {
        "num_scenes": 2,
        "num_trials": 3,
        "top_k": 3,
        "top1": 0.5,
        "topk": 1.0,
        "reasons": {"ok": 2, "slip": 1},
        "per_scenario": {
            "part_sorting": {"num_scenes": 1, "top1": 1.0, "topk": 1.0},
            "in_box": {"num_scenes": 1, "top1": 0.0, "topk": 1.0},
        },
    }
    return {
        "name": name,
        "ckpt": f"runs/{name}",
        "eval_split": "test",
        "score_threshold": tau,
        "threshold_split": "val",
        "splits": splits,
        "sim": sim,
        "overlays": overlays,
    }


@pytest.mark.parametrize("names", [["a"], ["a", "b"]])
def test_report_writes_files(tmp_path, names):
    runs = [fake_run(n, i) for i, n in enumerate(names)]
    paths = report.write_report(runs, str(tmp_path), CLASSES)
    for key in ("report", "metrics", "map_heatmap", "pr_curves", "overlays"):
        assert os.path.getsize(paths[key]) > 0, key
    text = open(paths["report"]).read()
    for heading in (
        "Table 2",
        "Table 3",
        "Table 4",
        "mAP per scenario",
        "Rectangle metric",
        "Simulated",
    ):
        assert heading in text
    for n in names:
        assert f"| {n} |" in text or f" {n} |" in text
    blob = json.load(open(paths["metrics"]))
    assert [r["name"] for r in blob["runs"]] == names
    t2 = blob["runs"][0]["splits"]["test"]["table2"]
    assert 0 <= t2["accuracy"] <= 1 and 0 <= t2["auc"] <= 1
    # The table shows the JSON's numbers (accuracy as a percentage).
    assert f"{100 * t2['accuracy']:.2f}" in text
    import cv2

    montage = cv2.imread(paths["overlays"])
    assert montage.shape == (2 * report.OVERLAY_SIDE, (1 + len(names)) * report.OVERLAY_SIDE, 3)


def test_draw_grasps_marks_the_rectangle():
    img = np.zeros((50, 50, 3), np.uint8)
    out = report.draw_grasps(img, np.array([[25, 25, 30, 10, 0.0]]), (255, 0, 0), thickness=1)
    # Top/bottom edges at y = 20 and 30, antialiased (corners 19.5/29.5 in OpenCV's
    # integer-centred pixels).
    assert out[20, 25, 0] > 150 and out[30, 25, 0] > 150 and out[22, 25].sum() == 0
    assert out[24:26, 25, 2].max() > 0  # centre dot in the axis colour
    assert out[5, 5].sum() == 0 and img.sum() == 0  # far away untouched, input not modified


def test_simulate_counts_top1_topk_and_reasons():
    calls = []

    def execute(spec, grasp, depth, K, T):
        calls.append((spec, grasp))
        return {"success": grasp[0] > 50, "reason": "ok" if grasp[0] > 50 else "empty_close"}

    source = [
        {"scene_spec": "{}", "depth": np.zeros((4, 4)), "K": np.eye(3), "T_base_cam": np.eye(4)},
        {"depth": None},  # no scene_spec: skipped
        {"scene_spec": "{}", "depth": np.zeros((4, 4)), "K": np.eye(3), "T_base_cam": np.eye(4)},
        {"scene_spec": "{}", "depth": np.zeros((4, 4)), "K": np.eye(3), "T_base_cam": np.eye(4)},
    ]

    def r(i, xs, scenario):
        xs = np.asarray(xs, float)
        return {
            "index": i,
            "scenario": scenario,
            "pred_score": np.linspace(0.9, 0.1, len(xs)),
            "pred_grasps": np.column_stack([xs, xs, np.ones((len(xs), 3))]),
        }

    results = [r(0, [60, 10], 0), r(1, [60], 0), r(2, [10, 20, 70, 80], 1), r(3, [], 1)]
    out = sim_success.simulate(
        results, source, num_scenes=10, top_k=3, scenarios=SCENARIOS, execute=execute
    )
    # Scene 0: top-1 ok (1 trial). Scene 2: 10, 20, 70 -> ok at the 3rd (3 trials).
    # Scene 3: no detection.
    assert out["num_scenes"] == 3 and out["num_trials"] == 4 and len(calls) == 4
    assert out["top1"] == pytest.approx(1 / 3) and out["topk"] == pytest.approx(2 / 3)
    assert out["reasons"] == {"ok": 2, "empty_close": 2, "no_detection": 1}
    assert out["per_scenario"]["part_sorting"]["top1"] == 1.0
    assert out["per_scenario"]["in_box"] == {"num_scenes": 2, "top1": 0.0, "topk": 0.5}
    assert (
        sim_success.simulate(
            results, source, num_scenes=0, top_k=3, scenarios=SCENARIOS, execute=execute
        )
        is None
    )


def test_missing_checkpoint_error_names_the_folder(tmp_path):
    from ml_collections import ConfigDict

    cfg = ConfigDict({"name": "tiny", "workdir": str(tmp_path / "runs" / "tiny")})
    with pytest.raises(
        FileNotFoundError,
        match=r"no checkpoint under .*runs/tiny/ckpt: run make train EXP=tiny first",
    ):
        run.default_checkpoint(cfg)


def test_original_image_area_and_run_names():
    # 200x100 image into 64: scale 0.32, pads (0, 16) -> area back to 200*100.
    assert run.original_image_area(np.array([0.32, 0.0, 16.0]), 64) == pytest.approx(20000.0)
    assert run._run_name("runs/quick/ckpt/1000") == "quick@1000"
    assert run._run_name("runs/quick") == "quick"


def test_interpolated_pr_hand_computed():
    # Detections TP, FP, TP against 2 GT: recall [.5, .5, 1], precision [1, .5, .667].
    curve = {"recall": np.array([0.5, 0.5, 1.0]), "precision": np.array([1.0, 0.5, 2 / 3])}
    pr = report.interpolated_pr(curve, points=5)  # recalls 0, .25, .5, .75, 1
    np.testing.assert_allclose(pr, [1.0, 1.0, 1.0, 2 / 3, 2 / 3])
    assert report.interpolated_pr({"recall": np.zeros(0), "precision": np.zeros(0)}, 3) == [
        0.0,
        0.0,
        0.0,
    ]


def test_report_has_the_confusion_matrix_slices_and_object_size_basis(tmp_path):
    cfg = eval_config.default()
    res = fake_results(3)
    for i, r in enumerate(res):
        r["slices"] = {"strong_reflection": i < 2, "pose_deflection": i >= 4}
        r["gt_object_area"] = np.full(
            len(r["gt_grasps"]), 2000.0
        )  # 20 % of the image: every object is large
    tau = metrics.f1_optimal_threshold(res)
    ev = metrics.evaluate_results(
        res, num_classes=2, scenarios=SCENARIOS, eval_cfg=cfg, score_threshold=tau
    )
    run_ = {
        "name": "a",
        "ckpt": "runs/a",
        "eval_split": "test",
        "score_threshold": tau,
        "threshold_split": "val",
        "splits": {"test": ev},
        "sim": None,
        "overlays": [],
    }
    paths = report.write_report([run_], str(tmp_path), CLASSES)
    assert os.path.getsize(paths["confusion"]) > 0
    text = open(paths["report"]).read()
    assert "## Confusion matrix" in text and "| background |" in text
    m = np.asarray(ev["confusion"])
    assert m.shape == (3, 3) and m.sum() > 0
    # Each row of the Markdown matrix carries the counts of the JSON one.
    for i, name in enumerate([*CLASSES, "background"]):
        assert f"| {name} | " + " | ".join(str(v) for v in m[i]) + " |" in text
    assert "| strong_reflection |" in text and "| pose_deflection |" in text
    # The per-class table: each class's row starts with its AP and object count.
    assert "## Localisation per class" in text
    for name, entry in zip(CLASSES, ev["per_class"], strict=True):
        assert f"| {name} | {100 * entry['ap50']:.2f} | {entry['num_targets']} | " in text
    assert sum(e["count"] for e in ev["per_class"]) == ev["overall_errors"]["count"]
    errors = ev["errors"]
    kinds = metrics.ERROR_KINDS + metrics.MISS_KINDS
    assert "## Error breakdown" in text
    assert "| a | " + " | ".join(str(errors[k]) for k in kinds) + " |" in text
    # Every detection at τ is one kind; every object is a tp or one kind of miss.
    num_det = sum(int((r["pred_score"] >= tau).sum()) for r in res)
    assert sum(errors[k] for k in metrics.ERROR_KINDS) == num_det
    assert errors["tp"] == ev["table2"]["tp"] and num_det - errors["tp"] == ev["table2"]["fp"]
    assert errors["tp"] + errors["missed_near"] + errors["missed"] == ev["num_targets"]
    # The oracle table: the plain mAP is the headline's, and no fix lowers it.
    fixed = ev["fixed_map50"]
    assert fixed["base"] == pytest.approx(ev["map50"])
    assert all(fixed[k] >= fixed["base"] - 1e-12 for k in metrics.FIXES)
    assert "| a | " + report._fixed_row(run_)[1] + " | " in text
    # The IoU oracle: its matched IoU is Table 3's, and its row is in the report.
    exact = ev["exact_iou"]
    assert exact["matched"] == pytest.approx(ev["overall_errors"]["iou"])
    assert "| a | " + " | ".join(report._exact_row(run_)[1:]) + " |" in text
    assert ev["per_slice"]["strong_reflection"]["num_images"] == 2
    assert ev["per_slice"]["pose_deflection"]["num_images"] == 2
    assert (
        "amodal mask" in text
        and ev["per_size"]["large"]["count"] == ev["overall_errors"]["count"] > 0
    )
    # The visibility table: each bin's row starts with its objects and found share, and the
    # bins hold every object (fake_results' visibilities 1.0, 0.5 and 0.2 fill all three).
    assert "## Objects found per visibility (Eq. 2)" in text
    bins = ev["per_visibility"]
    assert all(v["objects"] > 0 for v in bins.values())
    assert sum(v["objects"] for v in bins.values()) == ev["num_targets"]
    for name, entry in bins.items():
        assert f"| {name} | {entry['objects']} | {100 * entry['recall']:.2f} | " in text
    # The label-count table: every bin a row (checked where it holds objects), all the objects.
    assert "## Objects found per count of labelled grasps" in text
    counts = ev["per_label_count"]
    assert sum(v["objects"] for v in counts.values()) == ev["num_targets"]
    for name, entry in counts.items():
        if entry["objects"]:
            assert f"| {name} | {entry['objects']} | {100 * entry['recall']:.2f} | " in text
    # Per scenario: the error counts add up to the split's, and the mAP table carries each
    # class's AP of each scenario.
    for kind in kinds:
        assert sum(e["errors"][kind] for e in ev["per_scenario"].values()) == errors[kind], kind
    for name, entry in ev["per_scenario"].items():
        cells = [report._fmt(a, percent=True) for a in entry["ap50"]]
        row = [
            report._fmt(entry["map50"], percent=True),
            report._fmt(entry["map50_95"], percent=True),
        ]
        assert f"| {name} | " + " | ".join(row + cells) + " |" in text
        assert f"| {name} | " + " | ".join(str(entry["errors"][k]) for k in kinds) + " |" in text
    blob = json.load(open(paths["metrics"]))
    assert blob["runs"][0]["splits"]["test"]["confusion"] == m.tolist()
    assert set(blob["runs"][0]["splits"]["test"]["per_slice"]) == {
        "strong_reflection",
        "pose_deflection",
    }


def test_figures_fit_a_sweep_run_name(tmp_path):
    # A sweep's run name is its override list; whole, it overflowed the figures (matplotlib's
    # "Tight layout not applied" on the console for every run of a sweep).
    name = ",".join(f"model.module_{k}=True" for k in range(9)) + ",seed=2"
    assert len(name) > 150
    label = report._figure_label(name)
    assert len(label) == report.FIGURE_LABEL_CHARS
    assert label.startswith("model.module_0") and label.endswith("seed=2") and "…" in label
    assert report._figure_label("quick@1000") == "quick@1000"
    runs = [fake_run(name, 0), fake_run(name.replace("seed=2", "seed=3"), 1)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        report.plot_map_heatmap(runs, str(tmp_path / "heatmap.png"))
        report.plot_pr_curves(runs, CLASSES, str(tmp_path / "pr.png"))
        report.plot_confusion(runs, CLASSES, str(tmp_path / "confusion.png"))
    for f in ("heatmap.png", "pr.png", "confusion.png"):
        assert os.path.getsize(tmp_path / f) > 0
