"""Dataset generation: splits, manifest counts, grasp prior, exact resume after a lost shard."""

from __future__ import annotations

import copy
import os

import numpy as np
import pytest

from data_pipeline import features
from data_pipeline.formats import native
from data_pipeline.synth import config as synth_config
from data_pipeline.synth import fingerprint, generate
from experiments.base import base_config

NUM_SCENES = 6


def _config(root):
    c = base_config("test_synth")
    c.scenes = synth_config.preset("tiny")
    c.scenes.num_scenes = NUM_SCENES
    c.scenes.image_size = 96
    c.scenes.shard_size = 2
    c.scenes.num_workers = 0
    c.data.root = os.fspath(root)
    return c


def test_split_pattern_is_7_15_15():
    splits = [generate.split_of(i) for i in range(200)]
    assert (splits.count("train"), splits.count("val"), splits.count("test")) == (140, 30, 30)
    assert {generate.split_of(i) for i in range(3)} == {"train", "val", "test"}


def test_the_dataset_depends_on_scenes_seed_not_on_the_training_seed(tmp_path):
    config = _config(tmp_path)
    base = fingerprint.fingerprint(config), fingerprint.root_seed(config)
    config.seed = 7  # another training seed: the same scenes
    assert (fingerprint.fingerprint(config), fingerprint.root_seed(config)) == base
    config.scenes.seed = 7  # another dataset
    assert fingerprint.root_seed(config) == 7 and fingerprint.fingerprint(config) != base[0]


# The scene fields added after jgrasp-synth-2's datasets were made.
LATER_FIELDS = (
    "grasp_positions",
    "grasp_spacing_m",
    "grasp_height",
    "mesh_opening",
    "mesh_closing",
    "square_closing",
    "closing_step_deg",
)


def test_datasets_made_with_the_old_root_seed_keep_their_fingerprint(tmp_path):
    """Before ``scenes.seed`` the root seed was ``config.seed + scenes.seed_offset`` and the
    hashed scene settings held ``seed_offset``; a dataset made then with both 0 must not turn
    into "other scene settings" now."""
    import hashlib
    import json

    config = _config(tmp_path)
    config.scenes.grasp_positions = "random"  # what every dataset of that time used
    config.scenes.grasp_height = "box_top"
    config.scenes.mesh_opening = "box"
    config.scenes.mesh_closing = "box"
    config.scenes.square_closing = "shorter"
    old_scenes = {k: v for k, v in config.scenes.to_dict().items() if k != "seed"}
    old_scenes = {k: v for k, v in old_scenes.items() if k not in fingerprint._NON_CONTENT_FIELDS}
    old_scenes["seed_offset"] = 0
    for field in LATER_FIELDS:
        del old_scenes[field]  # none of them existed then
    blob = json.dumps(
        {"version": "jgrasp-synth-2", "seed": 0, "scenes": old_scenes},
        sort_keys=True,
        default=list,
    )
    assert fingerprint.fingerprint(config) == hashlib.sha256(blob.encode()).hexdigest()[:16]
    assert fingerprint.generator_version(config.scenes) == "jgrasp-synth-2"
    # A scenes config of that time, without the fields at all, hashes the same.
    for field in LATER_FIELDS:
        del config.scenes[field]
    assert fingerprint.fingerprint(config) == hashlib.sha256(blob.encode()).hexdigest()[:16]


def test_even_grasp_positions_are_another_dataset(tmp_path):
    config = _config(tmp_path)
    config.scenes.mesh_opening = "box"
    config.scenes.mesh_closing = "box"
    config.scenes.square_closing = "shorter"
    config.scenes.grasp_positions = "even"  # the labels from jgrasp-synth-3 to 2026-12-24's
    config.scenes.grasp_height = "box_top"
    even = fingerprint.fingerprint(config)
    assert fingerprint.generator_version(config.scenes) == "jgrasp-synth-3"
    config.scenes.grasp_positions = "random"
    assert fingerprint.fingerprint(config) != even


def test_spaced_positions_are_another_dataset_and_their_spacing_counts_only_for_them(tmp_path):
    """``grasp_spacing_m`` is read by ``"spaced"`` positions alone: with any other it leaves the
    fingerprint as before the field existed (today's datasets are not remade); with them, each
    spacing is a dataset of its own."""
    config = _config(tmp_path)
    assert config.scenes.grasp_positions == "spaced"  # the default
    config.scenes.grasp_positions = "even"
    even = fingerprint.fingerprint(config)
    without = copy.deepcopy(config)
    del without.scenes["grasp_spacing_m"]
    assert fingerprint.fingerprint(without) == even  # the field's arrival changed nothing
    config.scenes.grasp_spacing_m = 0.01
    assert fingerprint.fingerprint(config) == even  # unused with "even"
    config.scenes.grasp_positions = "spaced"
    spaced = fingerprint.fingerprint(config)
    config.scenes.grasp_spacing_m = 0.004
    assert len({even, spaced, fingerprint.fingerprint(config)}) == 3
    synth_config.validate(config.scenes)
    for too_small in (0.0, 0.0005):
        config.scenes.grasp_spacing_m = too_small
        with pytest.raises(ValueError, match="grasp_spacing_m"):
            synth_config.validate(config.scenes)


def test_surface_heights_are_another_dataset_and_box_tops_keep_the_fingerprint(tmp_path):
    """``grasp_height = "box_top"`` is what every dataset before the field was made with: it
    leaves their fingerprints as they were; ``"surface"`` is a dataset of its own."""
    config = _config(tmp_path)
    assert config.scenes.grasp_height == "surface"  # the default
    config.scenes.grasp_height = "box_top"
    box_top = fingerprint.fingerprint(config)
    without = copy.deepcopy(config)
    del without.scenes["grasp_height"]
    assert fingerprint.fingerprint(without) == box_top
    config.scenes.grasp_height = "surface"
    assert fingerprint.fingerprint(config) != box_top
    synth_config.validate(config.scenes)
    config.scenes.grasp_height = "floor"
    with pytest.raises(ValueError, match="grasp_height"):
        synth_config.validate(config.scenes)


def _hash_as_of(config, version: str, unhashed: tuple[str, ...]) -> str:
    """The fingerprint a dataset of ``version`` was given, which hashed no ``unhashed`` field."""
    import hashlib
    import json

    old = {
        k: v
        for k, v in config.scenes.to_dict().items()
        if k not in fingerprint._NON_CONTENT_FIELDS
        and k != "seed"
        and k not in unhashed
        # Later fields, hashed with "spaced" positions and "surface" heights alone.
        and not (k == "grasp_spacing_m" and config.scenes.grasp_positions != "spaced")
        and not (k == "grasp_height" and config.scenes.grasp_height == "box_top")
        and not (
            k == "closing_step_deg"
            and not (
                config.scenes.closing_step_deg > 0 and config.scenes.mesh_closing == "footprint"
            )
        )
    }
    old["seed_offset"] = 0
    blob = json.dumps({"version": version, "seed": 0, "scenes": old}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def test_each_label_change_is_another_dataset_and_older_ones_keep_their_fingerprints(tmp_path):
    """The default closes a near-square part's jaws across either side (``jgrasp-synth-6``, every
    field hashed). ``square_closing = "shorter"`` is ``jgrasp-synth-5``, hashed without it; with
    ``mesh_closing = "box"`` as well it is ``jgrasp-synth-4``, hashed without either; with box
    openings too it is ``jgrasp-synth-3``, hashed without those fields or ``grasp_positions``.
    Each is a dataset of its own."""
    config = _config(tmp_path)
    scenes = config.scenes
    assert (scenes.square_closing, scenes.mesh_closing, scenes.mesh_opening) == (
        "both",
        "footprint",
        "hull",
    )
    assert fingerprint.generator_version(scenes) == fingerprint.GENERATOR_VERSION
    assert fingerprint.GENERATOR_VERSION == "jgrasp-synth-6"
    assert fingerprint.fingerprint(config) == _hash_as_of(config, "jgrasp-synth-6", ())
    assert scenes.closing_step_deg == 15.0  # round blobs also closed across other directions
    closings = fingerprint.fingerprint(config)
    scenes.closing_step_deg = 0.0  # off, every dataset before it: they keep their hash
    today = fingerprint.fingerprint(config)
    assert today != closings
    assert today == _hash_as_of(config, "jgrasp-synth-6", ())
    scenes.mesh_closing = "box"  # where the option changes no label: the box-closing dataset
    boxed = fingerprint.fingerprint(config)
    scenes.closing_step_deg = 15.0
    assert fingerprint.fingerprint(config) == boxed
    scenes.closing_step_deg = 0.0  # below: the label changes before it, each against `today`
    scenes.mesh_closing = "footprint"
    scenes.grasp_height = "box_top"  # every dataset before today's labels
    assert fingerprint.fingerprint(config) != today
    scenes.grasp_positions = "random"
    assert fingerprint.fingerprint(config) != today
    scenes.grasp_positions = "even"
    scenes.mesh_closing = "box"  # both sides of near-square parts, box closing: synth-6 too
    assert fingerprint.generator_version(scenes) == "jgrasp-synth-6"
    assert fingerprint.fingerprint(config) != today
    scenes.mesh_closing = "footprint"
    scenes.square_closing = "shorter"
    assert fingerprint.generator_version(scenes) == "jgrasp-synth-5"
    synth5 = fingerprint.fingerprint(config)
    assert synth5 == _hash_as_of(config, "jgrasp-synth-5", ("square_closing",))
    scenes.mesh_closing = "box"
    assert fingerprint.generator_version(scenes) == "jgrasp-synth-4"
    synth4 = fingerprint.fingerprint(config)
    assert synth4 == _hash_as_of(config, "jgrasp-synth-4", ("mesh_closing", "square_closing"))
    scenes.mesh_opening = "box"
    assert fingerprint.generator_version(scenes) == "jgrasp-synth-3"
    unhashed = ("grasp_positions", "mesh_opening", "mesh_closing", "square_closing")
    assert fingerprint.fingerprint(config) == _hash_as_of(config, "jgrasp-synth-3", unhashed)
    assert len({today, synth5, synth4, fingerprint.fingerprint(config)}) == 4


def test_a_larger_plan_keeps_every_full_shard_of_a_smaller_one():
    """What lets ``make train`` complete a smaller dataset of the same settings in place."""
    small, large = generate.plan_shards(45, 4), generate.plan_shards(180, 4)
    full = [u for u in small if len(u[2]) == 4]
    assert full and all(u in large for u in full)
    partial = [u for u in small if len(u[2]) < 4]
    assert partial and not any(u in large for u in partial)  # remade with more scenes in them


def test_plan_covers_every_scene_once():
    units = generate.plan_shards(45, 4)
    flat = sorted(i for _, _, idx in units for i in idx)
    assert flat == list(range(45))
    assert all(generate.split_of(i) == split for split, _, idx in units for i in idx)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    config = _config(root)
    manifest = generate.generate_for_config(config)
    return config, manifest


def test_manifest_counts(dataset):
    config, m = dataset
    seed = fingerprint.root_seed(config)
    expect = {s: {n: 0 for n in m["counts"]["train"]} for s in native.SPLITS}
    for i in range(NUM_SCENES):
        expect[generate.split_of(i)][generate.scene_scenario(config.scenes, seed, i)] += 1
    assert m["counts"] == expect
    assert m["num_scenes"] == {s: sum(v.values()) for s, v in expect.items()}
    assert m["label_mode"] == "geometric" and m["seed"] == seed
    assert m["config"]["scenes"]["num_scenes"] == NUM_SCENES
    for split in native.SPLITS:
        src = native.NativeSource(config.data.root, split)
        assert len(src) == m["num_scenes"][split]
    prior_file = os.path.join(config.data.root, native.GRASP_PRIOR_FILE)
    assert os.path.isfile(prior_file)  # load_grasp_prior would stand in a uniform one
    prior = features.load_grasp_prior(prior_file)
    assert prior.max() == pytest.approx(1.0) and prior.min() >= 0


def test_complete_dataset_returns_immediately(dataset):
    config, m = dataset
    before = {
        f: os.path.getmtime(os.path.join(config.data.root, f))
        for f in os.listdir(config.data.root)
        if f.endswith(".array_record")
    }
    assert generate.generate_for_config(config) == m
    after = {f: os.path.getmtime(os.path.join(config.data.root, f)) for f in before}
    assert before == after


def test_resume_regenerates_a_lost_shard_exactly(dataset):
    config, m = dataset
    root = config.data.root
    lost = native.shard_path(root, "train", 1)
    with open(lost, "rb") as f:
        original_bytes = f.read()
    original = native.NativeSource(root, "train")[2]
    os.remove(lost)
    with open(native.shard_path(root, "val", 0) + ".tmp", "wb") as f:  # a crashed writer's leftover
        f.write(b"half a shard")
    m2 = generate.generate_for_config(config)
    assert m2["timings"]["shards_generated_last_run"] == 1
    assert m2["counts"] == m["counts"]
    with open(lost, "rb") as f:
        assert f.read() == original_bytes
    again = native.NativeSource(root, "train")[2]
    for k, v in original.items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(v, again[k], err_msg=k)
        else:
            assert v == again[k], k


def test_different_config_in_same_root_is_refused(dataset):
    config, _ = dataset
    other = _config(config.data.root)
    other.scenes.image_size = 64
    with pytest.raises(ValueError, match="different generator config"):
        generate.generate_for_config(other)


def test_montage_draws_one_row_per_scenario(tmp_path):
    import cv2

    from data_pipeline.synth import montage

    config = _config(tmp_path / "data")
    config.scenes.image_size = 64
    path = montage.montage_for_config(config, out=os.fspath(tmp_path / "m.png"))
    image = cv2.imread(path)
    # Legend bar, then per scenario: RGB + grasps at 2x (128 px) beside 2x2 thumbnails of 64 px.
    assert image.shape == (26 + 4 * 128, 256, 3)
    assert image[26:].std() > 10  # something was drawn


def test_bad_scene_config_names_the_field(tmp_path):
    config = _config(tmp_path)
    config.scenes.objects_per_scene.in_box = (5, 2)
    with pytest.raises(ValueError, match=r"config.scenes.objects_per_scene.*in_box"):
        generate.generate_for_config(config)
    config = _config(tmp_path)
    config.scenes.scenario_mix.warehouse = 1.0
    with pytest.raises(ValueError, match=r"scenario_mix.*warehouse"):
        generate.generate_for_config(config)
    config = _config(tmp_path)
    config.scenes.mesh_opening = "silhouette"
    with pytest.raises(ValueError, match=r"config.scenes.mesh_opening = 'silhouette'"):
        generate.generate_for_config(config)
    config = _config(tmp_path)
    config.scenes.mesh_closing = "principal"
    with pytest.raises(ValueError, match=r"config.scenes.mesh_closing = 'principal'"):
        generate.generate_for_config(config)
    config = _config(tmp_path)
    config.scenes.square_closing = "diagonal"
    with pytest.raises(ValueError, match=r"config.scenes.square_closing = 'diagonal'"):
        generate.generate_for_config(config)
    for step in (-15.0, 90.0):
        config = _config(tmp_path)
        config.scenes.closing_step_deg = step
        with pytest.raises(ValueError, match=r"config.scenes.closing_step_deg"):
            generate.generate_for_config(config)
    assert not os.listdir(tmp_path)  # nothing written before the config was checked


@pytest.mark.parametrize("name", synth_config.PRESETS)
def test_presets_are_valid(name):
    c = synth_config.preset(name)
    synth_config.validate(c)
    assert c.preset == name
    assert {"tiny": 8, "quickstart": 1200, "paper": 18240}[name] == c.num_scenes


def test_scenarios_follow_the_mix_even_in_few_scenes():
    cfg = synth_config.preset("tiny")
    for seed in range(5):
        for start in (0, 13, 101):  # any 8 consecutive scenes of a uniform mix cover all four
            names = [generate.scene_scenario(cfg, seed, i) for i in range(start, start + 8)]
            assert len(set(names)) == 4 and max(names.count(n) for n in names) <= 3
    cfg.scenario_mix.in_box = 3.0  # 3/6 of the scenes, the others 1/6 each
    names = [generate.scene_scenario(cfg, 0, i) for i in range(600)]
    assert abs(names.count("in_box") - 300) <= 3 and abs(names.count("assembly") - 100) <= 3
