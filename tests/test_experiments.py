"""Shipped experiments and sweeps: each builds a valid run and trains what its docstring says."""

from __future__ import annotations

import collections
import importlib
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from data_pipeline import config as data_config
from data_pipeline.formats import sources
from data_pipeline.synth import config as scenes_config
from data_pipeline.synth import fingerprint, generate
from experiments import cpu_long, paper, quickstart
from experiments.sweeps import eq12_spatial, grasp_height, label_spacing, render_size
from jgrasp.app import sweep
from jgrasp.model import info
from jgrasp.runtime import config_check
from jgrasp.train import loop
from jgrasp.train import state as state_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXPERIMENTS = sorted(
    f[:-3]
    for f in os.listdir(os.path.join(ROOT, "experiments"))
    if f.endswith(".py") and f not in ("base.py", "__init__.py")
)
SWEEPS = sorted(
    f[:-3]
    for f in os.listdir(os.path.join(ROOT, "experiments", "sweeps"))
    if f.endswith(".py") and f != "__init__.py"
)


def _step_sizes(optim_cfg, total_steps: int, n: int) -> np.ndarray:
    """|update| of the trainer's optimiser over its first ``n`` steps, for one parameter
    with a constant gradient: Adam normalises that gradient to 1, so each is the step's lr."""
    optimizer = state_lib.make_optimizer(optim_cfg, total_steps)
    params, grads = {"no_decay": jnp.zeros(1)}, {"no_decay": jnp.ones(1)}

    def step(opt_state, _):
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return opt_state, jnp.abs(updates["no_decay"][0])

    _, sizes = jax.lax.scan(step, optimizer.init(params), None, length=n)
    return np.asarray(sizes)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_experiment_is_valid_and_trains_into_its_own_folder(name):
    """``make train EXP=<name>`` passes the start-up checks and writes to ``runs/<name>``."""
    c = importlib.import_module(f"experiments.{name}").get_config()
    config_check.check_config(c)
    scenes_config.validate(c.scenes)
    assert c.name == name and c.workdir == os.path.join("runs", name)


@pytest.mark.parametrize("name", SWEEPS)
def test_sweep_plans_only_valid_runs(name, tmp_path):
    """Every run of ``make sweep SWEEP=<name>`` and every vmapped group passes start-up checks."""
    name, base, runs = sweep.load_sweep(name)
    groups = sweep.plan(name, base, runs, root=str(tmp_path))
    assert groups
    for group in groups:
        config_check.check_config(group["config"])
        for run in group["runs"]:
            config_check.check_config(run["config"])


def test_paper_trains_section_3_1s_schedule(monkeypatch):
    """Section 3.1: 18,240 scenes split 7:1.5:1.5; batch 32 for 240 epochs of the train split
    at a peak lr of 0.001; a YOLOv5s-sized model on 640×640 inputs."""
    c = paper.get_config()
    splits = collections.Counter(generate.split_of(i) for i in range(c.scenes.num_scenes))
    assert splits == {"train": 12768, "val": 2736, "test": 2736}
    # The loop sizes an epoch from the train split's length (no dataset on disk here).
    monkeypatch.setattr(sources, "make_source", lambda data_cfg, split: range(splits[split]))
    total = loop.num_train_steps(c)
    assert total == 240 * (12768 // 32)
    sizes = _step_sizes(c.optim, total, c.optim.warmup_steps + 2)
    assert (
        sizes[0] == 0.0 and int(np.argmax(sizes)) == c.optim.warmup_steps
    )  # warm-up, then the peak
    assert sizes.max() == pytest.approx(1e-3, rel=1e-5)
    size, _, in_channels = data_config.image_shape(c.data)
    summary = info.model_summary(c.model, c.data.num_classes, size, in_channels, flops=False)
    assert 7.0e6 < summary["params"] < 7.5e6  # YOLOv5s: 7.2M
    assert summary["raw_shape"][1] == 80 * 80 + 40 * 40 + 20 * 20  # strides 8, 16, 32 of 640 px


@pytest.mark.parametrize("name", ["eq4_seams", "grasp_positions", "input_size", "loss_weights"])
def test_sweeps_recorded_at_1000_steps_keep_that_schedule_and_loss(name):
    _, base, runs = sweep.load_sweep(name)
    for group in sweep.plan(name, base, runs):
        for run in group["runs"]:
            assert loop.num_train_steps(run["config"]) == 1000, run["id"]
            loss = run["config"].loss
            assert (loss.box_iou, loss.obj_target) == ("none", "binary"), run["id"]


@pytest.mark.parametrize(
    "name, version",
    [
        ("eq4_seams", "jgrasp-synth-2"),
        ("input_size", "jgrasp-synth-2"),
        ("loss_weights", "jgrasp-synth-2"),
        ("iou_terms", "jgrasp-synth-3"),
        ("quickstart_budget", "jgrasp-synth-3"),
        ("quickstart_options", "jgrasp-synth-3"),
    ],
)
def test_recorded_sweeps_train_on_the_labels_of_their_tables(name, version):
    """Their README tables were measured before the hull openings (``jgrasp-synth-4``) and the
    footprint closing (``jgrasp-synth-5``) and both sides of near-square parts (``jgrasp-synth-6``):
    each run makes and reads that older dataset in a
    folder of its own, never today's ``data/quickstart``."""
    from data_pipeline.synth import fingerprint

    _, base, runs = sweep.load_sweep(name)
    for group in sweep.plan(name, base, runs):
        for run in group["runs"]:
            c = run["config"]
            assert fingerprint.generator_version(c.scenes) == version, run["id"]
            assert c.data.root == f"data/quickstart_synth{version[-1]}", run["id"]
            assert c.scenes.num_scenes == 300, run["id"]  # the quickstart's size of then
            # ... and before the object-centre term and one-grasp-per-object decoding.
            assert c.loss.object_centre_weight == 0.0 and c.eval.group_radius == 0.0, run["id"]
            assert c.scenes.closing_step_deg == 0.0, run["id"]


# Sweeps on today's labels: round_closings' first row (the closings' own), pile_repeats and
# object_balance; sweeps never recorded (README § All commands) follow today's experiment.
ON_THE_ROUND_CLOSINGS = {
    "round_closings": slice(0, 1),
    "pile_repeats": slice(None),
    "object_balance": slice(None),
}
NEVER_RECORDED = ("quickstart_lr_seeds", "seeds20", "ablations_paper", "tiny_sweep")


@pytest.mark.parametrize("name", [s for s in SWEEPS if s not in NEVER_RECORDED])
def test_sweeps_recorded_before_the_round_closings_keep_their_labels_and_data(name):
    """``scenes.closing_step_deg`` became 15 after these tables were measured: their runs keep
    the labels without it, in a data folder other than today's ``data/quickstart``; only the
    rows of :data:`ON_THE_ROUND_CLOSINGS` train on the closings."""
    _, base, runs = sweep.load_sweep(name)
    groups = sweep.plan(name, base, runs)
    on = ON_THE_ROUND_CLOSINGS.get(name, slice(0, 0))
    on_ids = {id(g) for g in groups[on]}
    for group in groups:
        for run in group["runs"]:
            c = run["config"]
            if id(group) in on_ids:
                assert c.scenes.closing_step_deg == 15.0, run["id"]
            else:
                assert c.scenes.closing_step_deg == 0.0, run["id"]
                assert c.data.root != quickstart.get_config().data.root, run["id"]


def _beside_round_closings(name: str) -> list[tuple[dict, dict]]:
    """The runs of sweep ``name`` (one group) paired with ``round_closings``' first row's, as
    config dicts without their names and run folders."""
    _, base, runs = sweep.load_sweep(name)
    groups = sweep.plan(name, base, runs)
    _, base, runs = sweep.load_sweep("round_closings")
    closings = sweep.plan("round_closings", base, runs)[0]
    assert len(groups) == 1
    pairs = []
    for a, b in zip(groups[0]["runs"], closings["runs"], strict=True):
        a, b = a["config"].to_dict(), b["config"].to_dict()
        for c in (a, b):
            del c["name"], c["workdir"]
        pairs.append((a, b))
    return pairs


def test_pile_repeats_is_round_closings_first_row_with_piles_twice():
    for a, b in _beside_round_closings("pile_repeats"):
        assert a["data"].pop("scenario_repeats") == {
            "part_sorting": 1,
            "in_box": 1,
            "assembly": 1,
            "mixed_stacking": 2,
        }
        b["data"].pop("scenario_repeats")
        assert a == b


def test_object_balance_is_round_closings_first_row_with_balanced_objects():
    for a, b in _beside_round_closings("object_balance"):
        assert (
            a["data"]["targets"].pop("object_balance"),
            b["data"]["targets"].pop("object_balance"),
        ) == (1.0, 0.0)
        assert a == b


def test_quickstart_and_cpu_long_label_round_blobs_across_other_directions():
    q, long = quickstart.get_config(), cpu_long.get_config()
    assert q.scenes.closing_step_deg == long.scenes.closing_step_deg == 15.0
    name, base, runs = sweep.load_sweep("round_closings")
    first = sweep.plan(name, base, runs)[0]
    assert {r["config"].scenes.closing_step_deg for r in first["runs"]} == {15.0}


def test_grasp_positions_compares_synth3_with_synth2():
    from data_pipeline.synth import fingerprint

    name, base, runs = sweep.load_sweep("grasp_positions")
    groups = sweep.plan(name, base, runs)
    versions = [fingerprint.generator_version(g["config"].scenes) for g in groups]
    assert versions == ["jgrasp-synth-3", "jgrasp-synth-3", "jgrasp-synth-2"]
    assert {g["config"].scenes.num_scenes for g in groups} == {300}
    scenes = quickstart.get_config().scenes  # today's labels: jgrasp-synth-6
    assert (scenes.mesh_opening, scenes.mesh_closing) == ("hull", "footprint")
    assert scenes.square_closing == "both"
    assert fingerprint.generator_version(scenes) == fingerprint.GENERATOR_VERSION


def test_quickstart_trains_the_probiou_terms_and_the_paper_keeps_eq13():
    q, p = quickstart.get_config(), paper.get_config()
    assert (q.loss.box_iou, q.loss.obj_target) == ("probiou", "probiou")
    assert (p.loss.box_iou, p.loss.obj_target) == ("none", "binary")


def test_quickstart_rounds_conv_operands_where_it_pays_and_the_paper_does_not():
    q, p, long = quickstart.get_config(), paper.get_config(), cpu_long.get_config()
    assert q.model.conv_precision == long.model.conv_precision == "auto"
    assert p.model.conv_precision == "float32"


def test_quickstart_keeps_one_grasp_per_object_and_the_paper_does_not():
    q, p, long = quickstart.get_config(), paper.get_config(), cpu_long.get_config()
    for c in (q, long):
        assert c.loss.object_centre_weight > 0 and c.eval.group_radius == 0.5
    assert p.loss.object_centre_weight == 0.0 and p.eval.group_radius == 0.0


def test_iou_terms_compares_eq13_with_todays_default():
    name, base, runs = sweep.load_sweep("iou_terms")
    got = [
        (g["config"].loss.box_iou, g["config"].loss.obj_target)
        for g in sweep.plan(name, base, runs)
    ]
    assert got == [("none", "binary"), ("probiou", "probiou")]


def test_quickstart_budget_rows_train_their_schedules():
    name, base, runs = sweep.load_sweep("quickstart_budget")
    got = [
        (
            loop.num_train_steps(g["config"]),
            loop.crop_batches(g["config"], loop.num_train_steps(g["config"])),
            len(g["runs"]),
        )
        for g in sweep.plan(name, base, runs)
    ]
    assert got == [(1000, 800, 3), (1750, 1400, 3), (1950, 1755, 3)]
    for g in sweep.plan(name, base, runs):
        assert (g["config"].loss.box_iou, g["config"].loss.obj_target) == ("none", "binary")


def test_quickstart_trains_1400_crop_steps_then_350_whole_frames():
    q = quickstart.get_config()
    total = loop.num_train_steps(q)
    assert (total, loop.crop_batches(q, total)) == (1750, 1400)


def test_object_centres_compares_the_quickstart_before_and_after_in_two_groups():
    name, base, runs = sweep.load_sweep("object_centres")
    groups = sweep.plan(name, base, runs)
    got = [(g["config"].loss.object_centre_weight, g["config"].eval.group_radius) for g in groups]
    assert got == [(0.0, 0.0), (0.25, 0.5)]
    assert [len(g["runs"]) for g in groups] == [3, 3]


def test_square_parts_compares_both_label_sets_and_the_alternative_targets_in_three_groups():
    from data_pipeline.synth import fingerprint

    name, base, runs = sweep.load_sweep("square_parts")
    groups = sweep.plan(name, base, runs)
    got = [
        (
            fingerprint.generator_version(g["config"].scenes),
            g["config"].data.root,
            g["config"].loss.alternative_targets,
        )
        for g in groups
    ]
    assert got == [
        ("jgrasp-synth-6", "data/quickstart_300", False),
        ("jgrasp-synth-6", "data/quickstart_300", True),
        ("jgrasp-synth-5", "data/quickstart_synth5", False),
    ]
    assert {g["config"].scenes.num_scenes for g in groups} == {300}
    assert [len(g["runs"]) for g in groups] == [3, 3, 3]


def test_each_data_folder_holds_one_dataset_across_experiments_and_sweeps():
    """A folder named by two configs with other scene settings or another scene count would be
    refused (a larger count) or read with the wrong labels (a warning) partway through a sweep."""
    from data_pipeline.synth import fingerprint

    configs = [importlib.import_module(f"experiments.{n}").get_config() for n in EXPERIMENTS]
    for name in SWEEPS:
        sweep_name, base, runs = sweep.load_sweep(name)
        configs += [r["config"] for g in sweep.plan(sweep_name, base, runs) for r in g["runs"]]
    datasets = collections.defaultdict(set)
    for c in configs:
        if c.data.format == "native":
            datasets[c.data.root].add((fingerprint.fingerprint(c), int(c.scenes.num_scenes)))
    assert len(datasets) > 5
    assert {root: v for root, v in datasets.items() if len(v) > 1} == {}


# Every sweep whose README table was measured before ``make sweep SWEEP=angle_bins``.
_SWEEPS_BEFORE_ANGLE_BINS = (
    "ablations",
    "attention_loss",
    "attention_weight",
    "attention_weight_seeds",
    "spatial_attention_seeds",
    "eq4_seams",
    "grasp_positions",
    "input_size",
    "loss_weights",
    "iou_terms",
    "quickstart_budget",
    "quickstart_options",
    "object_centres",
    "square_parts",
)


@pytest.mark.parametrize("name", _SWEEPS_BEFORE_ANGLE_BINS)
def test_sweeps_recorded_before_the_angle_bins_regress_the_angle(name):
    """The quickstart takes its angle from bins since ``make sweep SWEEP=angle_bins``; the sweeps
    whose README tables were measured before keep the regressed angle."""
    assert quickstart.get_config().model.angle_bins == 36
    _, base, runs = sweep.load_sweep(name)
    for group in sweep.plan(name, base, runs):
        for run in group["runs"]:
            assert run["config"].model.angle_bins == 0, run["id"]


def test_the_angle_bins_sweep_trains_bins_against_its_base_on_the_same_seeds():
    _, base, runs = sweep.load_sweep("angle_bins")
    rows = {}
    for group in sweep.plan("angle_bins", base, runs):
        for run in group["runs"]:
            rows.setdefault(run["config"].model.angle_bins, []).append(run["config"].seed)
    assert rows == {36: [0, 1, 2], 0: [0, 1, 2]}


def _angle_bins_binned_runs() -> dict:
    """``{seed: config}`` of ``angle_bins``' binned row, the base of the sweeps compared with it."""
    _, base, runs = sweep.load_sweep("angle_bins")
    return {
        run["config"].seed: run["config"]
        for group in sweep.plan("angle_bins", base, runs)
        for run in group["runs"]
        if run["config"].model.angle_bins == 36
    }


def _assert_binned_runs_on_other_labels(name: str, scenes: dict) -> None:
    """``name``'s one group trains ``angle_bins``' binned runs, seed for seed, on the same scenes
    with the ``scenes`` settings: only those, and so the data folder and fingerprint, differ."""
    binned = _angle_bins_binned_runs()
    _, base, runs = sweep.load_sweep(name)
    (group,) = sweep.plan(name, base, runs)
    assert group["config"].train.replicas == 3
    for run in group["runs"]:
        config, other = run["config"], binned[run["config"].seed]
        assert all(config.scenes[k] == v != other.scenes[k] for k, v in scenes.items())
        assert config.data.root != other.data.root
        assert fingerprint.fingerprint(config) != fingerprint.fingerprint(other)
        config, other = config.to_dict(), other.to_dict()
        other["scenes"].update(scenes)
        other["data"]["root"] = config["data"]["root"]
        for c in (config, other):  # where each sweep keeps its runs
            del c["name"], c["workdir"]
        assert config == other


def test_the_label_spacing_sweep_differs_from_the_angle_bins_base_by_its_labels_alone():
    """Its README comparison takes the base from ``angle_bins``: the same runs on the same scenes,
    only the labels' positions (and so the data folder and fingerprint) differ."""
    assert _angle_bins_binned_runs()[0].scenes.grasp_positions == "even"
    _assert_binned_runs_on_other_labels("label_spacing", {"grasp_positions": "spaced"})
    _, base, runs = sweep.load_sweep("label_spacing")
    (group,) = sweep.plan("label_spacing", base, runs)
    assert {r["config"].scenes.grasp_spacing_m for r in group["runs"]} == {label_spacing.SPACING_M}


def test_the_eq12_spatial_sweep_differs_from_the_angle_bins_base_by_rotation_weights_alone():
    """Its README comparison takes the base from ``angle_bins``: the runs must be that row's but for
    ``model.rotation_weights`` (and, in the equal-wall-time row, ``train.steps``)."""
    binned = _angle_bins_binned_runs()
    _, base, runs = sweep.load_sweep("eq12_spatial")
    groups = sweep.plan("eq12_spatial", base, runs)
    assert [g["config"].train.replicas for g in groups] == [3, 3]
    assert [g["config"].train.steps for g in groups] == [
        binned[0].train.steps,
        eq12_spatial.EQUAL_TIME_STEPS,
    ]
    assert eq12_spatial.EQUAL_TIME_STEPS < binned[0].train.steps
    for group in groups:
        for run in group["runs"]:
            config = run["config"].to_dict()
            other = binned[run["config"].seed].to_dict()
            assert (config["model"]["rotation_weights"], other["model"]["rotation_weights"]) == (
                "spatial",
                "global",
            )
            other["model"]["rotation_weights"] = "spatial"
            other["train"]["steps"] = group["config"].train.steps
            for c in (config, other):  # where each sweep keeps its runs
                del c["name"], c["workdir"]
            assert config == other


def test_the_render_size_sweep_differs_from_the_angle_bins_base_by_its_pixels_alone():
    """Its README comparison takes the base from ``angle_bins``: seed 0 of that row on the same
    scenes rendered at 448 px (its own folder and fingerprint), fed at 448 px with crops of the same
    share of the frame, at the base's steps and at the equal-wall-time count."""
    binned = _angle_bins_binned_runs()
    _, base, runs = sweep.load_sweep("render_size")
    groups = sweep.plan("render_size", base, runs)
    assert [g["config"].train.steps for g in groups] == [
        binned[0].train.steps,
        render_size.EQUAL_TIME_STEPS,
    ]
    assert render_size.EQUAL_TIME_STEPS < binned[0].train.steps
    for group in groups:
        (run,) = group["runs"]
        config, other = run["config"], binned[run["config"].seed]
        assert config.seed == 0
        assert (config.scenes.image_size, other.scenes.image_size) == (448, 320)
        assert (config.data.image_size, config.data.train_crop) == (448, 256)
        # The multiple of 32 nearest the base's share of the frame (192 / 320 = 0.6).
        share = other.data.train_crop / 320 * 448
        assert config.data.train_crop == min(range(32, 449, 32), key=lambda c: abs(c - share))
        assert config.data.root != other.data.root
        assert fingerprint.fingerprint(config) != fingerprint.fingerprint(other)
        config, other = config.to_dict(), other.to_dict()
        other["scenes"]["image_size"] = 448
        other["data"].update(image_size=448, train_crop=256, root=config["data"]["root"])
        other["train"]["steps"] = group["config"].train.steps
        for c in (config, other):  # where each sweep keeps its runs
            del c["name"], c["workdir"]
        assert config == other


def test_the_grasp_height_sweep_differs_from_the_angle_bins_base_by_its_labels_alone():
    """Its README comparison takes the base from ``angle_bins``: the same runs on the same scenes,
    only the candidates' planned height (and so the data folder and fingerprint) differ."""
    assert _angle_bins_binned_runs()[0].scenes.grasp_height == "box_top"
    _assert_binned_runs_on_other_labels("grasp_height", {"grasp_height": "surface"})
    _, base, runs = sweep.load_sweep("grasp_height")
    (group,) = sweep.plan("grasp_height", base, runs)
    assert {r["config"].data.root for r in group["runs"]} == {grasp_height.DATA["data.root"]}


# Every sweep whose README table was measured before ``make sweep SWEEP=surface_labels`` made the
# quickstart's labels "spaced" and "surface" (and ``object_centres``, planned then); the live ones
# (no pins) are left out.
_SWEEPS_ON_SYNTH6 = (
    *_SWEEPS_BEFORE_ANGLE_BINS,
    "angle_bins",
    "eq12_spatial",
    "label_spacing",
    "grasp_height",
    "render_size",
)


@pytest.mark.parametrize("name", _SWEEPS_ON_SYNTH6)
def test_sweeps_recorded_before_the_surface_labels_keep_the_labels_and_folders_of_their_tables(
    name,
):
    """Each keeps the positions of its time ("even", or "random" on ``jgrasp-synth-2``) at the
    box top, but for the one field it is about, a data folder other than the quickstart's, which
    a clean clone now fills with today's labels, and its evaluation without box voting or
    test-time mirroring."""
    shipped = quickstart.get_config()
    assert (shipped.scenes.grasp_positions, shipped.scenes.grasp_height) == ("spaced", "surface")
    assert (shipped.eval.vote_iou, shipped.eval.flip_tta) == (0.5, True)
    about = {"label_spacing": "grasp_positions", "grasp_height": "grasp_height"}.get(name)
    _, base, runs = sweep.load_sweep(name)
    for group in sweep.plan(name, base, runs):
        for run in group["runs"]:
            config = run["config"]
            assert config.data.root != shipped.data.root, run["id"]
            assert (config.eval.vote_iou, config.eval.flip_tta) == (0.0, False), run["id"]
            if about != "grasp_positions":
                assert config.scenes.grasp_positions in ("even", "random"), run["id"]
            if about != "grasp_height":
                assert config.scenes.grasp_height == "box_top", run["id"]


@pytest.mark.parametrize(
    "name, rows",
    [
        ("surface_labels", [{}]),
        (
            "whole_frame_geometry",
            [
                {"whole_frame_geometry": "flips"},
                {"rotation_prob": 0.0, "scale_prob": 0.0},
            ],
        ),
    ],
)
def test_sweeps_on_the_quickstart_of_their_time_change_only_what_they_are_about(name, rows):
    """Only the labels of their time pinned: each row's three seeds are ``make train
    EXP=quickstart`` but for the seed, where the sweep keeps its runs, (``rows``, in
    ``data.augment``) what it measures, and the labels without the round closings in their own
    data folder (``SPACED_SURFACE_1200``), as one vmapped group per row."""
    _, base, runs = sweep.load_sweep(name)
    groups = sweep.plan(name, base, runs)
    assert len(groups) == len(rows)
    for group, change in zip(groups, rows, strict=True):
        assert group["config"].train.replicas == 3
        shipped = quickstart.get_config().to_dict()
        del shipped["name"], shipped["workdir"], shipped["seed"]
        shipped["data"]["augment"].update(change)
        shipped["scenes"]["closing_step_deg"] = 0.0
        shipped["data"]["root"] = "data/quickstart_spaced_surface"
        seeds = []
        for run in group["runs"]:
            config = run["config"].to_dict()
            del config["name"], config["workdir"]
            seeds.append(config.pop("seed"))
            assert config == shipped
        assert seeds == [0, 1, 2]


def test_cpu_long_trains_on_the_default_labels():
    scenes = cpu_long.get_config().scenes
    assert (scenes.grasp_positions, scenes.grasp_height) == ("spaced", "surface")
