"""Sweeps: grouping into vmapped programs, per-replica data, results and ablation tables."""

from __future__ import annotations

import copy
import csv
import json
import logging
import math
import os
import pathlib
import re
import shutil
import tempfile

import jax
import ml_collections
import numpy as np
import pytest

from data_pipeline import pipeline
from experiments import tiny
from jgrasp.app import sweep
from jgrasp.core.errors import ConfigError
from jgrasp.eval import headline
from jgrasp.runtime import checkpoint
from jgrasp.train import loop
from tests.helpers import train_data


def test_tiny_sweep_groups_replica_fields_together_and_shapes_apart(tmp_path):
    name, base, overrides = sweep.load_sweep("tiny_sweep")
    groups = sweep.plan(name, base, overrides, root=str(tmp_path))
    assert [len(g["runs"]) for g in groups] == [4, 1]
    together = groups[0]
    assert together["config"].train.replicas == 4
    assert [r["hparams"] for r in together["runs"]] == [
        {"seed": 0, "att_weight": 0.1},
        {"seed": 0, "att_weight": 0.5},
        {"seed": 1, "att_weight": 0.1},
        {"seed": 1, "att_weight": 0.5},
    ]
    # The group's own config is the base plus the first run's values; each run keeps its own.
    assert together["config"].loss.att_weight == 0.1 and together["config"].seed == 0
    assert (
        together["runs"][3]["config"].loss.att_weight == 0.5
        and together["runs"][3]["config"].seed == 1
    )
    assert together["runs"][3]["config"].workdir == os.path.join(
        str(tmp_path), "tiny_sweep", "loss.att_weight=0.5,seed=1"
    )
    alone = groups[1]["runs"][0]["config"]
    assert alone.model.rotation_aggregation is False and base.model.rotation_aggregation is True


def test_program_folders_are_named_by_what_they_train_not_by_their_place(tmp_path):
    rows = [{"model.scale_coding": False}, {"model.channel_attention": False}, {}]
    runs = [{**r, "seed": s} for r in rows for s in (0, 1)]
    base = tiny.get_config()
    groups = sweep.plan("abl", base, runs, root=str(tmp_path))
    # The sweep file edited: rows reordered, one added. The same programs keep their folders.
    edited = [
        {**r, "seed": s} for r in [{}, {"model.weighted_fusion": False}, *rows[:2]] for s in (0, 1)
    ]
    moved = sweep.plan("abl", base, edited, root=str(tmp_path))

    def folders(gs):
        return {g["runs"][0]["id"].rsplit(",seed=", 1)[0]: g["workdir"] for g in gs}

    before, after = folders(groups), folders(moved)
    assert all(after[k] == v for k, v in before.items())
    assert len(set(after.values())) == 4
    assert all(os.path.basename(w).startswith("group-") for w in after.values())

    # Other replicas (another seed, or the seeds in another order) are another program.
    def workdir(seeds):
        return sweep.plan("abl", base, [{"seed": s} for s in seeds], root=str(tmp_path))[0][
            "workdir"
        ]

    assert workdir((0, 1)) == groups[2]["workdir"]
    assert len({workdir((0, 1)), workdir((1, 0)), workdir((0, 1, 2))}) == 3
    assert groups[0]["config"].name == f"abl/{os.path.basename(groups[0]['workdir'])}"


def test_run_ids_past_the_file_name_limit_are_cut_to_a_folder_that_can_be_made(tmp_path):
    """A sweep spelling out every switch names folders past 255 bytes (the eq12_spatial sweep
    trained its runs, then failed to write them: ENAMETOOLONG). Cut ids keep their seed, stay
    distinct, fit, and the group's folder (its checkpoints) does not depend on the cut."""
    switches = {f"model.a_rather_long_switch_name_{k:02d}": True for k in range(12)}
    full = ",".join(f"{k}=True" for k in sorted(switches))
    assert len(full) > sweep.MAX_FOLDER_BYTES
    ids = {
        (last, seed): sweep.run_id(
            {
                **switches,
                "model.a_rather_long_switch_name_11": last,
                "train.steps": 5,  # short, after the cut: kept
                "seed": seed,
            }
        )
        for last in (True, False)  # the override that is cut off
        for seed in (0, 1)
    }
    assert len(set(ids.values())) == 4
    for (_, seed), rid in ids.items():
        assert len(rid.encode()) <= sweep.MAX_FOLDER_BYTES
        assert rid.startswith("model.a_rather_long_switch_name_00=True,")
        assert rid.endswith(f",train.steps=5,+{rid[-19:-7]},seed={seed}")
        assert "model.a_rather_long_switch_name_11" not in rid
        assert re.search(r",\+[0-9a-f]{12},seed=", rid)
        os.makedirs(tmp_path / rid)  # the file system takes it
    # Lengths are bytes: a non-ASCII value counts twice per character.
    wide = sweep.run_id({"model.variant": "é" * 200, "seed": 0})
    assert len(wide.encode()) <= sweep.MAX_FOLDER_BYTES and wide.endswith(",seed=0")
    os.makedirs(tmp_path / wide)
    with pytest.raises(ValueError, match="replica fields alone"):
        sweep.run_id({"seed": "0" * 300})
    # Names that fit are not touched (earlier sweeps' folders keep resuming).
    assert sweep.run_id({"optim.lr": 3e-4, "seed": 2}) == "optim.lr=0.0003,seed=2"
    assert sweep.run_id({}) == "base"

    name, base, overrides = sweep.load_sweep("eq12_spatial")
    group = sweep.plan(name, base, overrides, root=str(tmp_path))[0]
    whole = [sweep._overrides_name(r["overrides"]) for r in group["runs"]]
    assert all(len(w.encode()) > sweep.MAX_FOLDER_BYTES for w in whole)  # the regression case
    shape = {k: v for k, v in group["runs"][0]["overrides"].items() if k != "seed"}
    assert os.path.basename(group["workdir"]) == sweep.program_folder(shape, whole)
    for run in group["runs"]:
        checkpoint.write_run_files(run["config"].workdir, run["config"])
        assert os.path.exists(os.path.join(run["config"].workdir, checkpoint.CONFIG_FILE))


def test_numbered_folders_of_an_older_sweep_are_adopted_by_their_config(tmp_path):
    base = tiny.get_config()
    runs = [{**r, "seed": s} for r in ({}, {"model.scale_coding": False}) for s in (0, 1)]
    groups = sweep.plan("abl", base, runs, root=str(tmp_path))
    sweep_dir = tmp_path / "abl"
    # As the numbered layout left them, in another order than the plan's: group-0 holds the
    # second program, group-1 the first; group-2 a program the sweep no longer has.
    for k, config in enumerate([groups[1]["config"], groups[0]["config"], tiny.get_config()]):
        folder = sweep_dir / f"group-{k}"
        (folder / "ckpt").mkdir(parents=True)
        (folder / "ckpt" / "marker").write_text(str(k))
        saved = json.loads(config.to_json_best_effort())
        saved.update(name=f"abl/group-{k}", workdir=str(folder))
        (folder / "config.json").write_text(json.dumps(saved))
    sweep.adopt_numbered_folders(str(tmp_path), "abl", groups)
    for g, k in ((groups[0], 1), (groups[1], 0)):
        assert (pathlib.Path(g["workdir"]) / "ckpt" / "marker").read_text() == str(k)
        saved = checkpoint.read_config(g["workdir"])
        assert saved.name == g["config"].name and saved.workdir == g["workdir"]
    assert not (sweep_dir / "group-0").exists() and not (sweep_dir / "group-1").exists()
    assert (sweep_dir / "group-2" / "ckpt" / "marker").read_text() == "2"  # not this sweep's
    # A digest that is all decimal digits names a program folder, not an old numbered one.
    os.rename(groups[0]["workdir"], sweep_dir / "group-12345678")
    groups[0]["workdir"] = str(sweep_dir / "group-12345678")
    assert sweep.numbered_folders(str(tmp_path), "abl", groups) == {}


@pytest.mark.parametrize(
    "key, together",
    [
        ("seed", True),
        ("optim.lr", True),
        ("optim.weight_decay", True),
        ("loss.box_weight", True),
        ("loss.focal_alpha", False),
        ("loss.attention_loss", False),
        ("model.variant", False),
        ("data.image_size", False),
        ("optim.warmup_steps", False),
    ],
)
def test_replica_fields(key, together):
    assert sweep.is_replica_field(key) is together


def test_overrides_are_type_checked_and_paths_must_exist():
    base = tiny.get_config()
    assert sweep.apply_overrides(base, {"optim.lr": 3e-4}).optim.lr == 3e-4
    assert base.optim.lr == 1e-3  # the base is not modified
    with pytest.raises(KeyError, match="optim.lr_typo.*no such config field"):
        sweep.apply_overrides(base, {"optim.lr_typo": 1.0})
    with pytest.raises(KeyError, match="optimizer.lr.*no such config field"):
        sweep.apply_overrides(base, {"optimizer.lr": 1.0})
    with pytest.raises(TypeError):
        sweep.apply_overrides(base, {"model.variant": 3})


def test_duplicate_runs_are_an_error():
    with pytest.raises(ValueError, match="duplicate runs"):
        sweep.plan("dup", tiny.get_config(), [{"seed": 1}, {"seed": 1}])


def test_results_csv_has_runs_then_mean_and_std_over_seeds(tmp_path):
    rows = [
        {
            "id": f"lr={lr},seed={s}",
            "overrides": {"optim.lr": lr, "seed": s},
            "group": "group-0",
            "metrics": {"val/loss": v},
        }
        for (lr, s), v in zip(
            [(1e-3, 0), (1e-3, 1), (1e-3, 2), (3e-4, 0)], [1.0, 2.0, 6.0, 5.0], strict=True
        )
    ]
    table = sweep.summarize(rows)
    assert [r["row"] for r in table] == ["run"] * 4 + ["mean", "std"]
    assert table[4]["metrics"]["val/loss"] == pytest.approx(3.0)
    assert table[5]["metrics"]["val/loss"] == pytest.approx(np.std([1.0, 2.0, 6.0]))
    assert table[4]["overrides"] == {"optim.lr": 1e-3}
    path = str(tmp_path / "results.csv")
    sweep.write_csv(path, table)
    with open(path) as f:
        read = list(csv.DictReader(f))
    assert [r["row"] for r in read] == ["run"] * 4 + ["mean", "std"]
    assert float(read[4]["val/loss"]) == pytest.approx(3.0)


def test_shipped_sweeps_expand_as_documented():
    name, base, runs = sweep.load_sweep("seeds20")
    assert base.name == "paper" and len(runs) == 20
    assert [len(g["runs"]) for g in sweep.plan(name, base, runs)] == [20]

    name, base, runs = sweep.load_sweep("ablations")
    groups = sweep.plan(name, base, runs)
    # full, baseline, 7 modules off: each its own program of three seeds, each its own data order.
    assert [len(g["runs"]) for g in groups] == [3] * 9
    for g in groups:
        hparams = [r["hparams"] for r in g["runs"]]
        assert loop.replica_data_seeds(g["config"], hparams) == [0, 1, 2]
    from experiments.sweeps import ablations

    off_counts = sorted(sum(not r[f"model.{m}"] for m in ablations.MODULES) for r in runs)
    assert off_counts == [0] * 3 + [1] * 21 + [7] * 3
    # All on, then all off: a sweep cut short still compares the two ends.
    first_runs = [g["runs"][0]["overrides"] for g in groups]
    assert [sum(not o[f"model.{m}"] for m in ablations.MODULES) for o in first_runs] == [
        0,
        7,
        *[1] * 7,
    ]
    assert sorted(r["seed"] for r in runs) == [0] * 9 + [1] * 9 + [2] * 9
    for r in runs:  # L_att goes with the spatial-attention module
        assert r["loss.attention_loss"] == r["model.spatial_attention"]

    # Seeds 3-5 of the base row and of the Eq. 7-off row: two programs, the ablation's switches.
    name, base, runs = sweep.load_sweep("spatial_attention_seeds")
    groups = sweep.plan(name, base, runs)
    assert [len(g["runs"]) for g in groups] == [3, 3]
    for g in groups:
        hparams = [r["hparams"] for r in g["runs"]]
        assert loop.replica_data_seeds(g["config"], hparams) == [3, 4, 5]
    assert [g["config"].model.spatial_attention for g in groups] == [True, False]
    assert [g["config"].loss.attention_loss for g in groups] == [True, False]
    assert all(g["config"].model.channel_attention for g in groups)

    # Eq. 7's gate kept, its L_att weighted 0: one program (λ5 is a replica field).
    name, base, runs = sweep.load_sweep("attention_loss")
    (group,) = sweep.plan(name, base, runs)
    assert group["config"].model.spatial_attention and group["config"].loss.attention_loss
    assert [r["hparams"]["att_weight"] for r in group["runs"]] == [0.0] * 3
    assert loop.replica_data_seeds(group["config"], [r["hparams"] for r in group["runs"]]) == [
        0,
        1,
        2,
    ]

    # L_att at λ5 = 0.05: the same shape, one program; seeds 0-2, then 3-5 in a file of its own.
    for name, seeds in (("attention_weight", [0, 1, 2]), ("attention_weight_seeds", [3, 4, 5])):
        name, base, runs = sweep.load_sweep(name)
        (group,) = sweep.plan(name, base, runs)
        assert group["config"].model.spatial_attention and group["config"].loss.attention_loss
        assert [r["hparams"]["att_weight"] for r in group["runs"]] == [0.05] * 3
        hparams = [r["hparams"] for r in group["runs"]]
        assert loop.replica_data_seeds(group["config"], hparams) == seeds

    name, base, runs = sweep.load_sweep("quickstart_lr_seeds")
    assert [len(g["runs"]) for g in sweep.plan(name, base, runs)] == [12]


def test_load_sweep_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such sweep"):
        sweep.load_sweep("no_such_sweep")
    bad = tmp_path / "bad.py"
    bad.write_text("x = 1\n")
    with pytest.raises(AttributeError, match="no get_sweep"):
        sweep.load_sweep(str(bad))
    ok = tmp_path / "mine.py"
    ok.write_text("def get_sweep():\n    return 'tiny', [{'seed': 3}]\n")
    name, base, runs = sweep.load_sweep(str(ok))
    assert name == "mine" and isinstance(base, ml_collections.ConfigDict) and runs == [{"seed": 3}]


def test_replica_data_follows_the_option_and_the_seeds():
    config = tiny.get_config()
    differ = [{"seed": 3}, {"seed": 7}]
    assert loop.replica_data_seeds(config, differ) == [3, 7]  # auto: seeds differ
    assert loop.replica_data_seeds(config, [{"lr": 1e-3}, {"lr": 3e-3}]) is None  # auto: same seed
    assert loop.replica_data_seeds(config, None) is None
    config.train.replica_data = "shared"
    assert loop.replica_data_seeds(config, differ) is None
    config.train.replica_data = "per_replica"
    mixed = [{"lr": 1e-3}, {"lr": 3e-3, "seed": 2}]
    assert loop.replica_data_seeds(config, mixed) == [config.seed, 2]
    config.train.replica_data = "per_seed"
    with pytest.raises(ConfigError, match="replica_data.*per_replica"):
        loop.replica_data_seeds(config, differ)


def test_replicas_with_different_seeds_see_different_batches(tmp_path):
    """Per-replica streams: batches ``[R, B, ...]``; replica r reads its seed's solo stream."""
    config = tiny.get_config()
    config.data.root = train_data.write_dataset(str(tmp_path / "data"), size=64)
    config.data.augment.enabled = False  # the order alone must tell the replicas apart
    seeds = [0, 1]
    stacked = pipeline.make_iterator(config, "train", train=True, replica_seeds=seeds)
    solos = []
    for seed in seeds:
        solo = copy.deepcopy(config)
        solo.seed = seed
        solos.append(pipeline.make_iterator(solo, "train", train=True))
    orders = [[], []]
    for _ in range(3):  # one epoch of 6 samples, batch 2
        batch = next(stacked)
        assert batch["image"].shape[:2] == (2, config.data.batch_size)
        assert batch["targets"]["weight"].shape[:2] == (2, config.data.batch_size)
        for r, solo in enumerate(solos):
            expected = next(solo)
            np.testing.assert_array_equal(batch["index"][r], expected["index"])
            np.testing.assert_array_equal(batch["image"][r], expected["image"])
            orders[r].extend(batch["index"][r].tolist())
    assert sorted(orders[0]) == sorted(orders[1]) == list(range(6))
    assert orders[0] != orders[1]


def _fake_metrics(map50, iou, sim):
    test = {
        "map50": map50,
        "map50_95": map50 / 2,
        "rectangle": {"top1": 0.5},
        "overall_errors": {
            "iou": iou,
            "angle_error_deg": None if iou is None else 7.0,
            "centre_error_h_px": None if iou is None else 1.5,
        },
    }
    return {"runs": [{"eval_split": "test", "splits": {"test": test}, "sim": sim}]}


def test_eval_columns_pick_the_metrics_json_keys():
    cols = headline.eval_columns(_fake_metrics(0.4, 0.6, {"top1": 0.25, "topk": 0.5}))
    assert cols == {
        "test/map50": 0.4,
        "test/map50_95": 0.2,
        "test/rect_top1": 0.5,
        "test/matched_iou": 0.6,
        "test/angle_error_deg": 7.0,
        "test/centre_error_h_px": 1.5,
        "test/sim_success_top1": 0.25,
    }
    # No matched detection: null in metrics.json -> NaN; no simulated trial -> no column.
    cols = headline.eval_columns(_fake_metrics(0.0, None, None))
    assert math.isnan(cols["test/matched_iou"]) and "test/sim_success_top1" not in cols


def test_summary_line_formats_each_column_in_its_unit():
    line = headline.summary_line(
        headline.eval_columns(_fake_metrics(0.4, 0.6, {"top1": 0.25, "topk": 0.5}))
    )
    assert line == (
        "test: mAP@0.5 40.0 %, mAP@0.5:0.95 20.0 %, rectangle top-1 50.0 %, IoU of matched 0.60, "
        "angle error (°) 7.0, centre error along the jaws (px) 1.50, sim. success top-1 25.0 %"
    )
    assert "IoU of matched n/a" in headline.summary_line(
        headline.eval_columns(_fake_metrics(0.0, None, None))
    )


def test_median_images_per_s_reads_the_logged_windows(tmp_path):
    assert sweep.median_images_per_s(str(tmp_path)) is None  # no metrics.jsonl
    records = [
        {"step": 10, "train/images_per_s": 10.0},
        {"step": 20, "train/images_per_s": 2.0},  # a window with a validation pass in it
        {"step": 20, "val/loss": 1.0},
        {"step": 30, "train/images_per_s": 12.0},
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    assert sweep.median_images_per_s(str(tmp_path)) == 10.0


def test_ablation_table_has_one_row_per_switch_base_first():
    base = tiny.get_config()

    def row(overrides, map50, iou=0.5, images_per_s=20.0):
        return {
            "id": sweep.run_id(overrides),
            "overrides": overrides,
            "group": "group-0",
            "metrics": {
                "test/map50": map50,
                "test/matched_iou": iou,
                "train/images_per_s_median": images_per_s,
                "val/loss": 1.0,
            },
        }

    rows = [
        row({"model.scale_coding": False, "seed": 0}, 0.1),
        row({"model.scale_coding": False, "seed": 1}, 0.3, iou=float("nan")),
        row({"model.scale_coding": True, "seed": 0}, 0.5),  # the base's own value
        row({"model.scale_coding": True, "seed": 1}, 0.7, images_per_s=30.0),
    ]
    text = sweep.ablation_table("abl", base, rows)
    table = [line for line in text.splitlines() if line.startswith("| ")]
    assert table[0].split(" | ")[:4] == ["| switch", "seeds", "mAP@0.5", "IoU of matched"]
    assert "sim. success" not in table[0] and "mAP@0.5:0.95" not in table[0]  # absent columns
    assert len(table) == 3  # header + 2 switches
    assert table[0].split(" | ")[-2:] == ["train images/s", "val loss |"]
    assert table[1].startswith("| base | 0, 1 | 0.600 ± 0.100 | 0.500 ± 0.000 | 25.0 ± 5.0 |")
    assert table[2].startswith("| model.scale_coding=False | 0, 1 | 0.200 ± 0.100 | 0.500 (1/2) |")


def test_tables_are_written_after_every_group_and_from_finished_runs_alone(tmp_path, monkeypatch):
    """An interrupted sweep leaves the table of the groups it finished; ``table_only`` trains
    nothing; a restart trains only the rest (training and evaluation faked: a table test)."""
    sweep_file = tmp_path / "three.py"
    sweep_file.write_text(
        "def get_sweep():\n"
        "    off = ({}, {'model.scale_coding': False}, {'model.channel_attention': False})\n"
        "    return 'tiny', [{**o, 'seed': s} for o in off for s in (0, 1)]\n"
    )
    trained = []

    def switch(run):
        return sweep.run_id({k: v for k, v in run["overrides"].items() if k != "seed"})

    def fake_train(group):
        if "channel_attention" in switch(group["runs"][0]):
            raise KeyboardInterrupt  # the sitting ends during the third group
        trained.append(switch(group["runs"][0]))
        return [{"val/loss": 1.0} for _ in group["runs"]]

    def fake_evaluate(run, predict_fns):
        return {"test/map50": 0.5 if switch(run) == "base" else 0.25}

    monkeypatch.setattr(sweep, "_train_group", fake_train)
    monkeypatch.setattr(sweep, "_evaluate", fake_evaluate)
    monkeypatch.setattr(sweep.experiment, "ensure_dataset", lambda config: None)
    root = tmp_path / "runs"
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(str(sweep_file), root=str(root))
    first_two = ["base", "model.scale_coding=False"]
    assert trained == first_two
    text = (root / "three" / "results.md").read_text()
    table = [line for line in text.splitlines() if line.startswith("| ")]
    assert len(table) == 3  # header, base, scale coding off: the two finished groups
    assert table[1].startswith("| base | 0, 1 | 0.500 ± 0.000 |")
    assert table[2].startswith("| model.scale_coding=False | 0, 1 | 0.250 ± 0.000 |")
    partial = (
        "**Partial: 4 of 6 runs finished.** Not run yet: model.channel_attention=False (2 runs)"
    )
    assert partial in text
    with open(root / "three" / "results.csv") as f:
        assert [r["row"] for r in csv.DictReader(f)] == ["run"] * 4 + ["mean", "std"] * 2

    os.remove(root / "three" / "results.md")
    sweep.run_sweep(str(sweep_file), root=str(root), table_only=True)
    assert trained == first_two  # nothing trained, the same table written again
    assert (root / "three" / "results.md").read_text() == text

    # A sitting that ended inside a group's evaluation: its group trains again (a no-op for
    # trained runs), and only the run without result.json is evaluated.
    os.remove(root / "three" / "model.scale_coding=False,seed=1" / "result.json")
    sweep.run_sweep(str(sweep_file), root=str(root), table_only=True)
    assert "**Partial: 3 of 6 runs finished.**" in (root / "three" / "results.md").read_text()
    evaluated = []
    monkeypatch.setattr(sweep, "_train_group", lambda g: [{"val/loss": 0.0} for _ in g["runs"]])
    monkeypatch.setattr(
        sweep, "_evaluate", lambda run, fns: evaluated.append(run["id"]) or fake_evaluate(run, fns)
    )
    sweep.run_sweep(str(sweep_file), root=str(root))
    assert evaluated == [
        "model.scale_coding=False,seed=1",
        "model.channel_attention=False,seed=0",
        "model.channel_attention=False,seed=1",
    ]
    text = (root / "three" / "results.md").read_text()
    assert "Partial" not in text
    assert "| model.channel_attention=False | 0, 1 | 0.250 ± 0.000 |" in text


def test_a_sweep_folder_in_use_refuses_a_second_sitting_but_not_a_table(tmp_path, monkeypatch):
    from jgrasp.runtime import folder_lock

    sweep_file = tmp_path / "two.py"
    sweep_file.write_text("def get_sweep():\n    return 'tiny', [{'seed': 0}, {'seed': 1}]\n")
    trained = []
    monkeypatch.setattr(sweep, "_train_group", lambda g: trained.append(g) or [{}, {}])
    monkeypatch.setattr(sweep, "_evaluate", lambda run, fns: {"test/map50": 0.5})
    monkeypatch.setattr(sweep.experiment, "ensure_dataset", lambda config: None)
    root = tmp_path / "runs"
    with folder_lock.hold(str(root / "two"), "running sweep two", "wait"):
        with pytest.raises(
            folder_lock.FolderInUse,
            match=r"two: another jgrasp process is running sweep two in this folder \(pid "
            rf"{os.getpid()} .*\): wait for it to end or stop it \(a later start goes on from "
            r"its finished runs\)",
        ):
            sweep.run_sweep(str(sweep_file), root=str(root))
        assert not trained and not (root / "two" / "results.csv").exists()
        sweep.run_sweep(str(sweep_file), root=str(root), table_only=True)  # reads, moves nothing
        assert not trained and (root / "two" / "results.md").exists()
    sweep.run_sweep(str(sweep_file), root=str(root))
    assert len(trained) == 1  # the folder free again: one program of two seeds


@pytest.mark.slow
def test_run_sweep_trains_seeds_in_one_vmapped_program_and_evaluates_them():
    """``run_sweep`` end to end on a 2-step tiny sweep: per-run folders, eval columns, results.csv
    and results.md, one predict compile for the group, resumable."""
    # A private temp dir: pytest's basetemp is pruned by other concurrent pytest sessions.
    tmp_path = pathlib.Path(tempfile.mkdtemp(prefix="jgrasp-sweep-test-"))
    try:
        _run_mini_sweep(tmp_path)
    finally:
        shutil.rmtree(tmp_path, ignore_errors=True)


class _CompileLog(logging.Handler):
    """Names of the functions jax lowers to compile (``jax.log_compiles``), cache hits or not."""

    def __init__(self):
        super().__init__()
        self.names = []

    def emit(self, record):
        message = record.getMessage()
        if message.startswith("Compiling "):
            self.names.append(message.split()[1])


def _run_mini_sweep(tmp_path):
    data = train_data.write_dataset(str(tmp_path / "data"), size=64)
    sweep_file = tmp_path / "mini.py"
    sweep_file.write_text(
        "from experiments import tiny\n"
        "def get_sweep():\n"
        "    c = tiny.get_config()\n"
        f"    c.data.root = {data!r}\n"
        "    c.train.steps = 2\n"
        "    c.eval.table2_splits = ('val', 'test')\n"
        "    return c, [{'seed': 0}, {'seed': 1}, {'seed': 0, 'optim.lr': 3e-3}]\n"
    )
    compiles = _CompileLog()
    jax_log = logging.getLogger("jax")
    jax_log.addHandler(compiles)
    try:
        with jax.log_compiles(True):
            path = sweep.run_sweep(str(sweep_file), root=str(tmp_path / "runs"))
    finally:
        jax_log.removeHandler(compiles)
    # Three runs of one network evaluated with one jitted predict: one compile, not three.
    assert compiles.names.count("jit(predict)") == 1, compiles.names
    with open(path) as f:
        rows = list(csv.DictReader(f))
    assert [r["row"] for r in rows] == ["run", "run", "run", "mean", "std"]
    for column in (
        "val/loss",
        "train/images_per_s",
        "test/map50",
        "test/map50_95",
        "test/rect_top1",
        "test/matched_iou",
        "test/angle_error_deg",
        "test/centre_error_h_px",
    ):
        assert all(r[column] != "" for r in rows), column
    assert all(
        np.isfinite(float(r[c]))
        for r in rows[:3]
        for c in ("val/loss", "test/map50", "test/map50_95", "test/rect_top1")
    )
    assert float(rows[0]["train/images_per_s"]) > 0
    # The median over the logged windows of the program: the group's three replicas share it.
    assert len({r["train/images_per_s_median"] for r in rows[:3]}) == 1
    assert float(rows[0]["train/images_per_s_median"]) > 0
    assert rows[0]["val/loss"] != rows[1]["val/loss"]
    assert rows[3]["overrides"] == "{}" and float(rows[3]["val/loss"]) == pytest.approx(
        (float(rows[0]["val/loss"]) + float(rows[1]["val/loss"])) / 2
    )
    with open(tmp_path / "runs" / "mini" / "results.md") as f:
        table = [line for line in f if line.startswith("| ")]
    assert len(table) == 3  # header, base (seeds 0 and 1), optim.lr=0.003 (seed 0)
    assert table[1].startswith("| base | 0, 1 | ") and " ± " in table[1]
    assert table[2].startswith("| optim.lr=0.003 | 0 | ") and " ± " not in table[2]
    for run in ("seed=0", "seed=1", "optim.lr=0.003,seed=0"):
        params, config = checkpoint.load_params(str(tmp_path / "runs" / "mini" / run))
        assert jax.tree.leaves(params)
        assert os.path.exists(tmp_path / "runs" / "mini" / run / "eval" / "metrics.json")
    assert config.seed == 0 and config.optim.lr == 3e-3
    # Finished runs are not trained again.
    mtime = os.path.getmtime(tmp_path / "runs" / "mini" / "seed=0" / "result.json")
    sweep.run_sweep(str(sweep_file), root=str(tmp_path / "runs"))
    assert os.path.getmtime(tmp_path / "runs" / "mini" / "seed=0" / "result.json") == mtime
