"""Sweep expansion, grouping into vmapped programs, results table."""

from __future__ import annotations

import csv
import os
import pathlib
import shutil
import tempfile

import jax
import ml_collections
import numpy as np
import pytest

from experiments import tiny
from jgrasp.app import sweep
from jgrasp.runtime import checkpoint
from tests import train_data


def test_tiny_sweep_groups_replica_fields_together_and_shapes_apart(tmp_path):
    name, base, overrides = sweep.load_sweep("tiny_sweep")
    groups = sweep.plan(name, base, overrides, root=str(tmp_path))
    assert [len(g["runs"]) for g in groups] == [4, 1]
    together = groups[0]
    assert together["config"].train.replicas == 4
    assert [r["hparams"] for r in together["runs"]] == [
        {"seed": 0, "att_weight": 0.1}, {"seed": 0, "att_weight": 0.5},
        {"seed": 1, "att_weight": 0.1}, {"seed": 1, "att_weight": 0.5}]
    # The group's own config is the base plus the first run's values; each run keeps its own.
    assert together["config"].loss.att_weight == 0.1 and together["config"].seed == 0
    assert together["runs"][3]["config"].loss.att_weight == 0.5 and together["runs"][3]["config"].seed == 1
    assert together["runs"][3]["config"].workdir == os.path.join(str(tmp_path), "tiny_sweep",
                                                                 "loss.att_weight=0.5,seed=1")
    alone = groups[1]["runs"][0]["config"]
    assert alone.model.rotation_aggregation is False and base.model.rotation_aggregation is True


@pytest.mark.parametrize("key, together", [
    ("seed", True), ("optim.lr", True), ("optim.weight_decay", True), ("loss.box_weight", True),
    ("loss.focal_alpha", False), ("loss.attention_loss", False), ("model.variant", False),
    ("data.image_size", False), ("optim.warmup_steps", False)])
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
    rows = [{"id": f"lr={lr},seed={s}", "overrides": {"optim.lr": lr, "seed": s}, "group": "group-0",
             "metrics": {"val/loss": v}}
            for (lr, s), v in zip([(1e-3, 0), (1e-3, 1), (1e-3, 2), (3e-4, 0)], [1.0, 2.0, 6.0, 5.0], strict=True)]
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
    assert len(groups) == 9  # full, 7 modules off, baseline: each its own program
    from experiments.sweeps import ablations
    off_counts = sorted(sum(not r[f"model.{m}"] for m in ablations.MODULES) for r in runs)
    assert off_counts == [0] + [1] * 7 + [7]
    for r in runs:  # L_att goes with the spatial-attention module
        assert r["loss.attention_loss"] == r["model.spatial_attention"]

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


@pytest.mark.slow
def test_run_sweep_trains_two_seeds_in_one_vmapped_program():
    """``run_sweep`` end to end on a 2-step tiny sweep: per-run folders, results.csv, resumable."""
    # A private temp dir: pytest's basetemp is pruned by other concurrent pytest sessions.
    tmp_path = pathlib.Path(tempfile.mkdtemp(prefix="jgrasp-sweep-test-"))
    try:
        _run_mini_sweep(tmp_path)
    finally:
        shutil.rmtree(tmp_path, ignore_errors=True)


def _run_mini_sweep(tmp_path):
    data = train_data.write_dataset(str(tmp_path / "data"), size=64)
    sweep_file = tmp_path / "mini.py"
    sweep_file.write_text(
        "from experiments import tiny\n"
        "def get_sweep():\n"
        "    c = tiny.get_config()\n"
        f"    c.data.root = {data!r}\n"
        "    c.train.steps = 2\n"
        "    return c, [{'seed': 0, 'optim.lr': 1e-3}, {'seed': 1, 'optim.lr': 3e-3}]\n")
    path = sweep.run_sweep(str(sweep_file), root=str(tmp_path / "runs"))
    with open(path) as f:
        rows = list(csv.DictReader(f))
    assert [r["row"] for r in rows] == ["run", "run"]
    assert all(np.isfinite(float(r["val/loss"])) for r in rows)
    assert rows[0]["val/loss"] != rows[1]["val/loss"]
    for run in ("optim.lr=0.001,seed=0", "optim.lr=0.003,seed=1"):
        params, config = checkpoint.load_params(str(tmp_path / "runs" / "mini" / run))
        assert jax.tree.leaves(params)
    assert config.seed == 1 and config.optim.lr == 3e-3
    # Finished runs are not trained again.
    mtime = os.path.getmtime(tmp_path / "runs" / "mini" / "optim.lr=0.001,seed=0" / "result.json")
    sweep.run_sweep(str(sweep_file), root=str(tmp_path / "runs"))
    assert os.path.getmtime(tmp_path / "runs" / "mini" / "optim.lr=0.001,seed=0" / "result.json") == mtime
