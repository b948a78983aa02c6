"""One experiment from end to end: ``make train EXP=<name>``.

The orchestration above the stages: make the synthetic dataset if the
experiment's ``data.root`` lacks it (the synth stage), train (the train stage),
then evaluate the result on the test split (the eval stage). The stages do not
import each other; this module is where they meet.
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any

import jax
from jax.experimental import multihost_utils

from data_pipeline.formats import native
from data_pipeline.synth import fingerprint
from jgrasp.core import errors
from jgrasp.eval import headline
from jgrasp.eval import run as eval_run
from jgrasp.runtime import (
    checkpoint,
    compile_cache,
    config_check,
    distributed,
    folder_lock,
    run_log,
)
from jgrasp.train import loop

log = logging.getLogger(__name__)


def ensure_dataset(config) -> None:
    """Generates the synthetic dataset of a native-format experiment if ``data.root`` lacks it.

    * Missing: generated.
    * Made from other ``config.scenes`` (an older generator, or other overrides): used as it
      is, with a warning naming both fingerprints; it may be the user's own data, so it is never
      deleted here. So is a folder whose manifest records no fingerprint or no scene count
      (data not made by the generator).
    * Made from the same settings with fewer scenes than ``config.scenes.num_scenes``: completed.
      Scene ``i`` and its split do not depend on the count, so the generator keeps the finished
      shards and makes the rest. The manifest is removed first, so a completion that is
      interrupted leaves a folder that reads as unfinished, never as the smaller dataset.
    * Same settings, more scenes: refused (:class:`ConfigError` naming both counts), since
      using it would train on other data than the config says and shrinking it would delete
      scenes.

    Every process reads the folder before host 0 writes to it (a barrier between the two), so
    all of them take the same branch and meet at the same barriers.
    """
    if config.data.format != "native":
        return
    root = config.data.root
    manifest_path = os.path.join(root, "manifest.json")
    wanted_scenes = int(config.scenes.num_scenes)
    manifest = native.read_manifest(root) if os.path.exists(manifest_path) else None
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("dataset read")
    if manifest is None:
        reason = (
            f"not found: generating it ({wanted_scenes} scenes, preset {config.scenes.preset!r})"
        )
    else:
        made_with, have = manifest.get("fingerprint"), manifest.get("num_scenes_total")
        wanted = fingerprint.fingerprint(config)
        if made_with is not None and made_with != wanted:
            message = (
                f"{manifest_path}: this dataset was generated from other scene settings "
                f"(fingerprint {made_with}) than config.scenes ({wanted}); "
                "training on it as it is. "
                f"Delete {root} (or set config.data.root elsewhere) to generate the "
                f"dataset of this config."
            )
            if jax.process_index() == 0:
                log.warning(message)
                print(f"warning: {message}")
            return
        if made_with is None or have is None or int(have) == wanted_scenes:
            return
        if int(have) > wanted_scenes:
            raise errors.ConfigError(
                f"{manifest_path}: this dataset holds {have} scenes of these settings, "
                f"config.scenes.num_scenes = {wanted_scenes}; set config.data.root elsewhere "
                f"(or config.scenes.num_scenes = {have}) to train on what the config says"
            )
        reason = f"holds {have} of its {wanted_scenes} scenes: completing it"
    if jax.process_index() == 0:
        # The generator's pybullet import prints a build line: load it only when generating.
        from data_pipeline.synth import generate

        print(f"dataset {root} {reason}")
        if manifest is not None:
            os.remove(manifest_path)
        generate.generate_for_config(config)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices("dataset ready")


def train_and_evaluate(config) -> dict[str, Any]:
    """``make train EXP=<name>``: data if missing, train (resuming), evaluate on the test split.

    Returns the :func:`jgrasp.train.loop.train` result plus ``"eval"`` (what
    :func:`jgrasp.eval.run.evaluate_for_config` returned) when
    ``config.train.evaluate_at_end``.
    """
    config_check.check_config(config)  # before the dataset is generated or anything is built
    distributed.maybe_initialize_distributed()
    checkpoint.check_workdir(config.workdir, config)
    # One `make train` per run folder, from the dataset to the evaluation's files.
    with folder_lock.hold(
        config.workdir,
        "training",
        "wait for it to end or stop it (the run resumes from its last checkpoint), "
        "or set --config.workdir to another folder",
        process_index=jax.process_index(),
    ):
        return _train_and_evaluate(config)


def _train_and_evaluate(config) -> dict[str, Any]:
    compile_cache.enable(config.train.compilation_cache_dir)
    ensure_dataset(config)
    result = loop.train(config)
    if jax.process_index() != 0:
        return result
    curves = loop.plot_curves(config.workdir)
    workdir = os.path.abspath(config.workdir)
    print(f"checkpoints: {os.path.join(workdir, checkpoint.CKPT_DIR)}")
    metrics = os.path.join(workdir, "metrics.jsonl")
    print(f"logs:        {metrics}, TensorBoard: tensorboard --logdir {workdir}/tb")
    if os.path.exists(os.path.join(workdir, run_log.LOG_FILE)):
        print(f"library log: {os.path.join(workdir, run_log.LOG_FILE)}")
    if curves:
        print(f"loss curves: {curves}")
    if result["val"]:
        print(f"final val loss: {loop.format_loss(result['val']['val/loss'])}")
    if config.train.evaluate_at_end:
        result["eval"] = eval_run.evaluate_for_config(config, ckpt=None, compare=[], out=None)
        with open(result["eval"]["metrics"]) as f:
            print(headline.summary_line(headline.eval_columns(json.load(f))))
    return result
