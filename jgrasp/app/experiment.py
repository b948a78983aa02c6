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
from jgrasp.runtime import checkpoint, compile_cache, config_check, distributed, run_log
from jgrasp.train import loop

log = logging.getLogger(__name__)


def ensure_dataset(config) -> None:
    """Generates the synthetic dataset of a native-format experiment if ``data.root`` lacks it.

    A dataset that is there but was made from other ``config.scenes`` (an older
    generator, or other overrides) is used as it is, with a warning naming both
    fingerprints: it may be the user's own data, so it is never deleted here. One made from
    the same settings with fewer scenes than ``config.scenes.num_scenes`` (scene ``i`` does not
    depend on the count) is completed: the generator keeps its finished shards and makes the
    rest. One with more scenes is refused with an error naming both counts, since using it
    would train on other data than the config says and shrinking it would delete scenes.
    """
    if config.data.format != "native":
        return
    manifest_path = os.path.join(config.data.root, "manifest.json")
    wanted_scenes = int(config.scenes.num_scenes)
    if os.path.exists(manifest_path):
        manifest = native.read_manifest(config.data.root)
        made_with = manifest.get("fingerprint")
        wanted = fingerprint.fingerprint(config)
        if made_with is not None and made_with != wanted:
            message = (
                f"{manifest_path}: this dataset was generated from other scene settings "
                f"(fingerprint {made_with}) than config.scenes ({wanted}); "
                "training on it as it is. "
                f"Delete {config.data.root} (or set config.data.root elsewhere) to generate the "
                f"dataset of this config."
            )
            if jax.process_index() == 0:
                log.warning(message)
                print(f"warning: {message}")
            return
        have = manifest.get("num_scenes_total")
        if made_with is None or have is None or int(have) == wanted_scenes:
            return
        if int(have) > wanted_scenes:
            raise errors.ConfigError(
                f"{manifest_path}: this dataset holds {have} scenes of these settings, "
                f"config.scenes.num_scenes = {wanted_scenes}; set config.data.root elsewhere "
                f"(or config.scenes.num_scenes = {have}) to train on what the config says"
            )
        reason = f"holds {have} of its {wanted_scenes} scenes: completing it"
    else:
        reason = (
            f"not found: generating it ({wanted_scenes} scenes, preset {config.scenes.preset!r})"
        )
    if jax.process_index() == 0:
        # The generator's pybullet import prints a build line: load it only when generating.
        from data_pipeline.synth import generate

        print(f"dataset {config.data.root} {reason}")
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
