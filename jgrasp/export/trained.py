"""A trained checkpoint as export and the JAX predictor need it: model, params, contract, prior."""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import ml_collections
import numpy as np
from absl import logging

from data_pipeline import config as data_config
from data_pipeline import features
from data_pipeline.formats import native
from jgrasp.core.errors import UserError
from jgrasp.export import contract as contract_lib
from jgrasp.model import detector
from jgrasp.runtime import checkpoint


@dataclasses.dataclass(frozen=True)
class TrainedRun:
    """One checkpoint of a run.

    ``params``: numpy tree as ``model.init(...)["params"]`` (EMA when the run kept one);
    ``config``: the run's resolved config; ``prior``: the ``[G, G] float32`` grasp-prior table
    the network trained with (``None`` unless ``channels == "full"``).
    """

    model: detector.GraspDetector
    params: Any
    config: ml_collections.ConfigDict
    contract: contract_lib.Contract
    prior: np.ndarray | None
    workdir: str
    step_dir: str
    step: int


def resolve_checkpoint(path: str) -> tuple[str, str, int]:
    """``(workdir, step_dir, step)`` for a run directory, its ``ckpt/`` or a step folder.

    ``step_dir`` is ``<workdir>/ckpt/<step>``. A run directory or ``ckpt/`` resolves to its best
    checkpoint by ``train.best_metric``, else its latest: the one ``make eval`` uses.
    """
    path = os.path.abspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"{path}: no such checkpoint or run directory (train it first: make train EXP=<name>)"
        )
    base, parent = os.path.basename(path.rstrip("/")), os.path.dirname(path.rstrip("/"))
    if base.isdigit() and os.path.basename(parent) == checkpoint.CKPT_DIR:
        return os.path.dirname(parent), path, int(base)
    workdir = parent if base == checkpoint.CKPT_DIR else path
    if not os.path.isdir(os.path.join(workdir, checkpoint.CKPT_DIR)):
        raise FileNotFoundError(
            f"{path}: not a run directory (no {checkpoint.CKPT_DIR}/ inside), a "
            f"{checkpoint.CKPT_DIR}/ folder or a {checkpoint.CKPT_DIR}/<step> checkpoint"
        )
    steps = checkpoint.checkpoint_steps(workdir)
    step = steps["best"] if steps["best"] is not None else steps["latest"]
    if step is None:
        raise FileNotFoundError(
            f"{os.path.join(workdir, checkpoint.CKPT_DIR)}: no complete checkpoint"
        )
    return workdir, os.path.join(workdir, checkpoint.CKPT_DIR, str(step)), int(step)


def training_prior(workdir: str, config: ml_collections.ConfigDict) -> np.ndarray | None:
    """The grasp prior a run trained with: ``<workdir>/grasp_prior.npy``, written at train time.

    Runs older than that file get the data folder's, which is only right if the data did not change.
    """
    if config.data.channels != "full":
        return None
    path = os.path.join(workdir, native.GRASP_PRIOR_FILE)
    if os.path.isfile(path):
        try:
            return features.load_grasp_prior(path)
        except UserError as e:
            raise contract_lib.ContractError(str(e)) from e
    logging.warning(
        "%s: missing (run trained before the prior was kept with it); using the prior of "
        "its data folder %s",
        path,
        config.data.root,
    )
    return features.load_grasp_prior(os.path.join(config.data.root, native.GRASP_PRIOR_FILE))


def _train_git_commit(workdir: str) -> str:
    try:
        with open(os.path.join(workdir, "run_info.json")) as f:
            return json.load(f).get("git_commit") or ""
    except (OSError, ValueError):
        return ""


def load_trained(path: str) -> TrainedRun:
    """Loads the checkpoint at ``path`` (:func:`resolve_checkpoint`) with its model and contract."""

    workdir, step_dir, step = resolve_checkpoint(path)
    params, config = checkpoint.load_params(step_dir)
    model = detector.build_model(config.model, int(config.data.num_classes))
    detector.check_params(model, params, data_config.image_shape(config.data), step_dir)
    prior = training_prior(workdir, config)
    contract = contract_lib.from_run_config(
        config,
        checkpoint=step_dir,
        step=step,
        git_commit=checkpoint.run_info()["git_commit"] or "",
        train_git_commit=_train_git_commit(workdir),
        prior_sha256=contract_lib.prior_digest(prior) if prior is not None else "",
    )
    return TrainedRun(model, params, config, contract, prior, workdir, step_dir, step)
