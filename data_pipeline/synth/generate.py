"""Generating a synthetic dataset: one scene -> one sample; shards of scenes in parallel, resumable.

Entry point: :func:`generate_for_config` (``python -m jgrasp.app.cli data``).

Determinism: scene ``i`` is a pure function of ``(config.scenes.seed, i)``
and ``config.scenes``: its random streams come
from ``numpy.random.SeedSequence((seed, i))`` and it is simulated in its own
fresh PyBullet client. Which split and shard a scene goes to depends only on
``i`` (:func:`split_of`) and ``config.scenes.shard_size``, so a killed run
resumes exactly: the unit of work is a shard, written atomically by
``native.write_shard``; a shard counts as done once its stats file
(``<root>/stats/<shard>.json``, written after the shard) exists for the same
generator fingerprint.

Layout written into ``config.data.root``: the native shards, ``manifest.json``,
``grasp_prior.npy`` (features.grasp_prior_from_grasps over the train split),
``generator.json`` (fingerprint of the content-defining config) and ``stats/``.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time

import ml_collections
import numpy as np
import tqdm

from data_pipeline import features
from data_pipeline import sample as sample_lib
from data_pipeline.formats import native
from data_pipeline.synth import config as synth_config
from data_pipeline.synth import labels as labels_lib
from data_pipeline.synth import render as render_lib
from data_pipeline.synth import scenes as scenes_lib
from data_pipeline.synth.bullet import pybullet
from data_pipeline.synth.fingerprint import fingerprint, generator_version, root_seed
from data_pipeline.vocabulary import SCENARIOS, class_id, scenario_id
from jgrasp.core import files

# 7 : 1.5 : 1.5 in every 20 consecutive scenes; val and test come early so that even a handful of
# scenes (the tiny preset) has all three splits.
SPLIT_PATTERN = tuple(
    "val" if k in (1, 7, 14) else "test" if k in (2, 10, 17) else "train" for k in range(20)
)
_MAX_LAYOUT_ATTEMPTS = 5


def split_of(index: int) -> str:
    """Split of scene ``index``: entry ``index % 20`` of :data:`SPLIT_PATTERN`.

    The pattern holds 14 train, 3 val and 3 test entries.
    """
    return SPLIT_PATTERN[index % len(SPLIT_PATTERN)]


def label_mode(scenes_cfg) -> str:
    """``"simulated"`` if grasps are checked with the gripper, else ``"geometric"``."""
    return "simulated" if int(scenes_cfg.sim_trials_per_object) > 0 else "geometric"


# --------------------------------------------------------------------------- one scene


def _scene_streams(seed: int, index: int):
    """The three independent random streams of a scene: layout, rendering, labels."""
    return [
        np.random.default_rng(s) for s in np.random.SeedSequence((int(seed), int(index))).spawn(3)
    ]


def scene_scenario(scenes_cfg, seed: int, index: int) -> str:
    """Scenario of scene ``index`` (cheap: nothing is simulated); see :func:`scenes.scenario_of`."""
    return scenes_lib.scenario_of(scenes_cfg, seed, index)


def scene_sample(scenes_cfg, seed: int, index: int) -> dict:
    """Simulates, renders and labels scene ``index`` of seed ``seed``: a validated sample dict.

    Besides the sample.py keys it holds ``amodal_masks [M, H, W] bool`` and
    ``scene_spec`` (JSON: the settled scene, camera, kept objects, trial
    records), enough for :func:`data_pipeline.synth.gripper.execute_grasp`.
    Objects with fewer than ``min_visible_px`` visible pixels (scaled to the
    image area) are left out of the labels and of the instance mask.
    """
    layout_rng, render_rng, label_rng = _scene_streams(seed, index)
    scenario = scenes_lib.scenario_of(scenes_cfg, seed, index)
    min_px = float(scenes_cfg.min_visible_px) * (int(scenes_cfg.image_size) / 320.0) ** 2
    for _attempt in range(
        _MAX_LAYOUT_ATTEMPTS
    ):  # redraw (deterministically) a scene showing nothing
        client = scenes_lib.connect()
        try:
            spec, static_bodies, bodies = scenes_lib.simulate_scene(
                client, scenes_cfg, layout_rng, scenario
            )
            spec["camera"] = render_lib.sample_camera(render_rng, scenes_cfg, spec["support_z"])
            spec["appearance"] = render_lib.sample_appearance(render_rng)
            rendered = render_lib.render_scene(
                client, spec, bodies, static_bodies, render_rng, scenes_cfg
            )
        finally:
            pybullet.disconnect(client)
        counts = np.array([(rendered["visible"] == i + 1).sum() for i in range(len(bodies))])
        keep = counts >= max(min_px, 1.0)
        if keep.any():
            break
    else:
        raise RuntimeError(
            f"scene {index} (seed {seed}): no visible object in {_MAX_LAYOUT_ATTEMPTS} layouts"
        )

    grasps, owners, quality = labels_lib.geometric_grasps(
        spec,
        rendered,
        keep,
        label_rng,
        int(scenes_cfg.candidates_per_object),
        float(scenes_cfg.min_quality),
        str(scenes_cfg.grasp_positions),
        str(scenes_cfg.mesh_opening),
        str(scenes_cfg.mesh_closing),
        str(scenes_cfg.square_closing),
        float(scenes_cfg.get("grasp_spacing_m", 0.0)),
        str(scenes_cfg.get("grasp_height", "box_top")),
        closing_step_deg=float(scenes_cfg.get("closing_step_deg", 0.0)),
    )
    trials = []
    if int(scenes_cfg.sim_trials_per_object) > 0:
        grasps, owners, quality, trials = labels_lib.simulated_grasps(
            spec, rendered, grasps, owners, int(scenes_cfg.sim_trials_per_object)
        )

    kept = np.flatnonzero(keep)
    new_index = np.full(len(bodies) + 1, -1, np.int64)
    new_index[kept + 1] = np.arange(len(kept))
    instance_mask = np.zeros_like(rendered["visible"])
    for j, i in enumerate(kept):
        instance_mask[rendered["visible"] == i + 1] = j + 1
    amodal = rendered["amodal"][kept]
    grasp_object = new_index[owners + 1].astype(np.int32)
    object_class = np.array([_class_id(spec["objects"][i]) for i in kept], np.int32)
    visibility = np.array(
        [features.visibility(instance_mask == j + 1, amodal[j]) for j in range(len(kept))],
        np.float32,
    )
    centres, angles = _object_centres_angles(amodal, grasps, grasp_object)
    spec["labels"] = {
        "object_index": kept.tolist(),
        "trials": trials,
        "mode": label_mode(scenes_cfg),
    }
    spec["seed"] = [int(seed), int(index)]
    sample = sample_lib.make_sample(
        image_id=f"scene-{index:06d}",
        source=f"synth(seed={seed}, scene={index})",
        rgb=rendered["rgb"],
        depth=rendered["depth"],
        grasps=grasps,
        grasp_class=object_class[grasp_object],
        grasp_quality=quality,
        grasp_object=grasp_object,
        instance_mask=instance_mask,
        object_class=object_class,
        object_visibility=visibility,
        adjacency=features.adjacency_matrix(centres, angles),
        K=rendered["K"],
        T_base_cam=rendered["T_base_cam"],
        scenario=scenario_id(scenario),
    )
    sample["amodal_masks"] = amodal
    sample["scene_spec"] = json.dumps(spec, separators=(",", ":"))
    return sample


def _class_id(obj: dict) -> int:
    return class_id(obj["part"]["class"])


def _object_centres_angles(amodal: np.ndarray, grasps: np.ndarray, grasp_object: np.ndarray):
    """Eq. 4 inputs per object: amodal-mask centroid (pixels) and its best grasp's angle.

    Objects without a grasp take the minor-axis angle of their mask (the direction a grasp would
    close).
    """
    m = len(amodal)
    centres = np.zeros((m, 2), np.float64)
    angles = np.zeros(m, np.float64)
    for j in range(m):
        ys, xs = np.nonzero(amodal[j])
        if len(xs) == 0:
            continue
        centres[j] = xs.mean() + 0.5, ys.mean() + 0.5
        own = np.flatnonzero(grasp_object == j)
        if len(own):
            angles[j] = grasps[own[0], 4]
        elif len(xs) > 2:
            evals, evecs = np.linalg.eigh(np.cov(np.stack([xs, ys])))
            minor = evecs[:, 0]
            angles[j] = np.arctan2(minor[1], minor[0])
    return centres, angles


# --------------------------------------------------------------------------- shards


def plan_shards(num_scenes: int, shard_size: int) -> list[tuple[str, int, list[int]]]:
    """Units of work: ``(split, shard index within split, scene indices)``, in a fixed order."""
    units = []
    for split in native.SPLITS:
        idx = [i for i in range(num_scenes) if split_of(i) == split]
        for k in range(0, len(idx), shard_size):
            units.append((split, k // shard_size, idx[k : k + shard_size]))
    return units


def _stats_path(root: str, split: str, shard: int) -> str:
    return os.path.join(root, "stats", f"{split}-{shard:05d}.json")


def _shard_done(root: str, split: str, shard: int, indices: list[int], fp: str) -> dict | None:
    path = _stats_path(root, split, shard)
    if not (os.path.isfile(path) and os.path.isfile(native.shard_path(root, split, shard))):
        return None
    with open(path, encoding="utf-8") as f:
        stats = json.load(f)
    return stats if stats.get("fingerprint") == fp and stats.get("indices") == indices else None


def generate_shard(job: tuple) -> dict:
    """Worker: generates one shard; returns its stats.

    ``job`` is ``(scenes_dict, seed, root, split, shard, indices, fp)``.
    """
    scenes_dict, seed, root, split, shard, indices, fp = job
    scenes_cfg = ml_collections.ConfigDict(scenes_dict)
    samples, stats = (
        [],
        {
            "fingerprint": fp,
            "split": split,
            "shard": shard,
            "indices": indices,
            "scenario": [],
            "seconds": [],
            "num_objects": [],
            "grasps": [],
            "quality": [],
            "image_hw": [int(scenes_cfg.image_size)] * 2,
            "trial_reasons": {},
        },
    )
    for i in indices:
        t0 = time.perf_counter()
        try:
            s = scene_sample(scenes_cfg, seed, i)
        except Exception as e:
            raise RuntimeError(
                f"{native.shard_path(root, split, shard)}: scene {i} (seed {seed}) failed: {e}"
            ) from e
        stats["seconds"].append(time.perf_counter() - t0)
        stats["scenario"].append(SCENARIOS[int(s["scenario"])])
        stats["num_objects"].append(len(s["object_class"]))
        stats["grasps"].append(np.round(s["grasps"].astype(np.float64), 3).tolist())
        stats["quality"].append(np.round(s["grasp_quality"].astype(np.float64), 4).tolist())
        for t in json.loads(s["scene_spec"])["labels"]["trials"]:
            stats["trial_reasons"][t["reason"]] = stats["trial_reasons"].get(t["reason"], 0) + 1
        samples.append(s)
    native.write_shard(native.shard_path(root, split, shard), samples)
    files.write_json(
        _stats_path(root, split, shard), stats, sort_keys=True
    )  # after the shard: marks it complete
    return stats


def _check_generator_file(root: str, fp: str, version: str) -> None:
    path = os.path.join(root, "generator.json")
    if os.path.isfile(path):
        with open(path, encoding="utf-8") as f:
            old = json.load(f).get("fingerprint")
        if old != fp and any(native.list_shards(root, s) for s in native.SPLITS):
            raise ValueError(
                f"{path}: {root} holds a dataset made with a different generator config "
                f"(fingerprint {old}, now {fp}); "
                f"choose another config.data.root or delete that folder"
            )
    files.write_json(path, {"fingerprint": fp, "version": version}, sort_keys=True)


def generate_for_config(config) -> dict:
    """Writes (or completes) the synthetic dataset of ``config`` in ``config.data.root``.

    Returns the manifest, immediately if a complete dataset with the same config
    is there. Uses ``config.scenes.num_workers`` spawned processes (0 = this
    process) and shows a tqdm bar over shards.
    """
    scenes_cfg = config.scenes
    synth_config.validate(scenes_cfg)
    root = os.fspath(config.data.root)
    fp = fingerprint(config)
    units = plan_shards(int(scenes_cfg.num_scenes), int(scenes_cfg.shard_size))
    try:
        manifest = native.read_manifest(root)
    except (FileNotFoundError, ValueError):
        manifest = None
    if (
        manifest
        and manifest.get("fingerprint") == fp
        and manifest.get("num_scenes_total") == int(scenes_cfg.num_scenes)
        and all(os.path.isfile(native.shard_path(root, s, k)) for s, k, _ in units)
    ):
        print(f"dataset {root} is complete ({manifest['num_scenes_total']} scenes); nothing to do")
        return manifest
    os.makedirs(root, exist_ok=True)
    _check_generator_file(root, fp, generator_version(config.scenes))
    _remove_unplanned_shards(root, units)

    seed = root_seed(config)
    stats = {}
    todo = []
    for split, shard, indices in units:
        done = _shard_done(root, split, shard, indices, fp)
        if done is not None:
            stats[(split, shard)] = done
        else:
            todo.append((scenes_cfg.to_dict(), seed, root, split, shard, indices, fp))
    t0 = time.perf_counter()
    bar = tqdm.tqdm(
        total=len(units), initial=len(units) - len(todo), desc=f"scenes -> {root}", unit="shard"
    )
    workers = int(scenes_cfg.num_workers)
    if workers > 0 and len(todo) > 1:
        with multiprocessing.get_context("spawn").Pool(min(workers, len(todo))) as pool:
            for st in pool.imap_unordered(generate_shard, todo):
                stats[(st["split"], st["shard"])] = st
                bar.update(1)
    else:
        for job in todo:
            st = generate_shard(job)
            stats[(st["split"], st["shard"])] = st
            bar.update(1)
    bar.close()
    wall = time.perf_counter() - t0

    ordered = [stats[(s, k)] for s, k, _ in units]
    prior = features.grasp_prior_from_grasps(
        (np.asarray(g, np.float32).reshape(-1, 5), np.asarray(q, np.float32), tuple(st["image_hw"]))
        for st in ordered
        if st["split"] == "train"
        for g, q in zip(st["grasps"], st["quality"], strict=True)
    )
    native.write_grasp_prior(root, prior)
    manifest = _manifest(config, fp, units, ordered, wall, len(todo))
    native.write_manifest(root, manifest)
    return manifest


def _remove_unplanned_shards(root: str, units) -> None:
    """Deletes shards this config does not plan (left by a larger ``num_scenes``).

    Readers glob the shards of a split, so a stale one would be read.
    """
    planned = {native.shard_path(root, s, k) for s, k, _ in units}
    for split in native.SPLITS:
        for path in native.list_shards(root, split):
            if path not in planned:
                os.remove(path)


def _manifest(config, fp, units, ordered, wall_s, generated_shards) -> dict:
    counts = {split: {name: 0 for name in SCENARIOS} for split in native.SPLITS}
    seconds = {name: [] for name in SCENARIOS}
    trial_reasons: dict[str, int] = {}
    n_obj = n_grasp = 0
    for st in ordered:
        for name, sec in zip(st["scenario"], st["seconds"], strict=True):
            counts[st["split"]][name] += 1
            seconds[name].append(sec)
        n_obj += sum(st["num_objects"])
        n_grasp += sum(len(g) for g in st["grasps"])
        for k, v in st["trial_reasons"].items():
            trial_reasons[k] = trial_reasons.get(k, 0) + v
    all_s = [s for v in seconds.values() for s in v]
    return {
        "generator": generator_version(config.scenes),
        "fingerprint": fp,
        "seed": root_seed(config),
        "config": json.loads(json.dumps(config.to_dict(), default=list)),
        "label_mode": label_mode(config.scenes),
        "image_size": int(config.scenes.image_size),
        "num_scenes_total": int(config.scenes.num_scenes),
        "num_scenes": {split: sum(c.values()) for split, c in counts.items()},
        "counts": counts,
        "num_objects": n_obj,
        "num_grasps": n_grasp,
        "trial_reasons": trial_reasons,
        "shards": {
            split: [
                os.path.basename(native.shard_path("", s, k)) for s, k, _ in units if s == split
            ]
            for split in native.SPLITS
        },
        "timings": {
            "seconds_per_scene": float(np.mean(all_s)) if all_s else 0.0,
            "seconds_per_scene_by_scenario": {
                k: float(np.mean(v)) if v else None for k, v in seconds.items()
            },
            "scene_cpu_s_total": float(np.sum(all_s)),
            "wall_s_last_run": float(wall_s),
            "shards_generated_last_run": int(generated_shards),
        },
    }
