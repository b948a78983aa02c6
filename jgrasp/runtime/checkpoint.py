"""Orbax checkpoints of a run and the files that describe it.

Layout of a run's ``workdir`` (``config.workdir``, default ``runs/<name>``)::

    config.json            the resolved config (what ``load_params`` returns)
    run_info.json          package versions, git commit, devices, command line
    dataset_manifest.json  copy of <data.root>/manifest.json (when there is one)
    ckpt/<step>/state/     orbax StandardSave of the TrainState (params and EMA as trees, the
                           optimiser state over the flat training layout, step)
    ckpt/<step>/data/      grain iterator state (grain.checkpoint.CheckpointSave), one JSON per host
    ckpt/<step>/digest/    SHA-256 of every array of state/ (orbax JsonSave, written in the same
                           atomic step), checked on every restore
    metrics.jsonl, tb/     logs (jgrasp.train.loop)

``CheckpointManager`` writes each step to a temporary folder and renames it
when complete, so a run killed at any moment leaves only whole checkpoints;
the preservation policy keeps the latest ``train.keep_last`` plus the best one
by ``train.best_metric``.

Integrity: a restore recomputes each array's digest and checks that parameters
are finite. A resume that meets a corrupt or unreadable checkpoint moves it to
``<workdir>/ckpt_corrupt/<step>`` with a warning and resumes from the previous
intact one; evaluation and export get a :class:`~jgrasp.core.errors.CorruptCheckpointError`
naming the checkpoint and the array.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from importlib import metadata
from typing import Any

import grain
import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from jax.experimental import multihost_utils
from orbax.checkpoint import checkpoint_managers

from data_pipeline import features
from data_pipeline.formats import native
from jgrasp.core import files
from jgrasp.core.errors import CheckpointError, ConfigError, CorruptCheckpointError
from jgrasp.ops import cpu
from jgrasp.runtime import huge_pages

CONFIG_FILE = "config.json"
CKPT_DIR = "ckpt"
CORRUPT_DIR = "ckpt_corrupt"  # where a resume moves checkpoints that fail their digest
DIGEST_ITEM = "digest"
_PACKAGES = (
    "jax",
    "jaxlib",
    "flax",
    "optax",
    "orbax-checkpoint",
    "grain",
    "numpy",
    "ml-collections",
    "opencv-python-headless",
    "pybullet",
)


def make_manager(workdir: str, train_cfg, *, read_only: bool = False) -> ocp.CheckpointManager:
    """The run's manager over ``<workdir>/ckpt`` with items ``state`` and ``data``."""
    reverse = {"min": True, "max": False}.get(train_cfg.best_mode)
    if reverse is None:
        raise ValueError(
            f"config.train.best_mode must be 'min' or 'max', got {train_cfg.best_mode!r}"
        )
    metric = train_cfg.best_metric
    policy = checkpoint_managers.AnyPreservationPolicy(
        [
            checkpoint_managers.LatestN(n=int(train_cfg.keep_last)),
            # BestN sorts ascending (descending with reverse=True) and keeps the last n.
            checkpoint_managers.BestN(
                get_metric_fn=lambda m: m[metric],
                reverse=reverse,
                n=1,
                keep_checkpoints_without_metrics=False,
            ),
        ]
    )
    options = ocp.CheckpointManagerOptions(
        preservation_policy=policy,
        # best_fn/best_mode make orbax write each step's metrics and answer best_step().
        best_fn=lambda m: m[metric],
        best_mode=train_cfg.best_mode,
        create=not read_only,
        read_only=read_only,
        cleanup_tmp_directories=not read_only,
        # Synchronous: a checkpoint is on disk when save() returns, which is what the
        # kill/resume guarantee needs; the state of the models here is megabytes.
        enable_async_checkpointing=False,
    )
    return ocp.CheckpointManager(
        os.path.abspath(os.path.join(workdir, CKPT_DIR)),
        options=options,
        item_names=("state", "data", DIGEST_ITEM),
    )


def save(
    manager: ocp.CheckpointManager,
    step: int,
    state,
    layout,
    data_iterator=None,
    metrics: dict[str, float] | None = None,
) -> None:
    """Saves host ``state`` (and the iterator position) as checkpoint ``step``.

    ``layout``: the state's :class:`~jgrasp.train.layout.ParamLayout`; parameters
    and EMA are written as trees, so they read back as ``model.init(...)["params"]``.
    """
    tree = layout.tree_state(state)
    items = {
        "state": ocp.args.StandardSave(tree),
        DIGEST_ITEM: ocp.args.JsonSave(state_digest(tree)),
    }
    if data_iterator is not None:
        items["data"] = grain.checkpoint.CheckpointSave(data_iterator)
    manager.save(
        step,
        args=ocp.args.Composite(**items),
        metrics={k: float(v) for k, v in (metrics or {}).items()} or None,
        force=True,
    )


def restore_latest(manager: ocp.CheckpointManager, state_template, layout, data_iterator=None):
    """``(state, step)`` from the latest intact checkpoint, or ``None`` when there is none.

    ``state_template``: a host state of the right structure (a fresh init, flat
    as :func:`save` was given it); ``layout`` its ParamLayout. The iterator is
    restored in place. A checkpoint that fails its digest, holds non-finite
    parameters or cannot be read is moved to ``<workdir>/ckpt_corrupt/`` with a
    warning and the previous one is tried; one written for another model raises
    :class:`~jgrasp.core.errors.CheckpointError` (that is not corruption).
    """
    template = layout.tree_state(state_template)
    for step in sorted(manager.all_steps(), reverse=True):
        try:
            restored = _restore_step(manager, step, template, data_iterator)
        except CorruptCheckpointError as e:
            moved = _quarantine(manager, step)
            message = (
                f"warning: {e}; moved it to {moved} and resuming from the checkpoint before it"
            )
            if jax.process_index() == 0:
                print(message, file=sys.stderr)
            continue
        return layout.flat_state(restored), step
    if manager.all_steps() or os.path.isdir(_corrupt_dir(manager)):
        raise CheckpointError(
            f"{_corrupt_dir(manager)}: no intact checkpoint left to resume from; delete "
            f"{os.path.dirname(os.fspath(manager.directory))} (or set another config.workdir) "
            "to train from scratch"
        )
    return None


def _restore_step(manager, step: int, template, data_iterator):
    """The verified state tree of checkpoint ``step`` (see :func:`restore_latest`)."""
    path = _step_dir(manager, step)
    digest = _read_digest(manager, step)
    if digest is not None:
        wanted = {k for k, v in _flat_arrays(template).items() if v is not None}
        if set(digest) != wanted:
            raise CheckpointError(
                f"{path}: cannot resume from this checkpoint ({_tree_difference(digest, wanted)}). "
                + _OTHER_MODEL_HINT
            )
    items = {"state": ocp.args.StandardRestore(template)}
    if data_iterator is not None:
        items["data"] = grain.checkpoint.CheckpointRestore(data_iterator)
    try:
        restored = manager.restore(step, args=ocp.args.Composite(**items))
    except Exception as e:  # noqa: BLE001 - re-raised naming the checkpoint
        if digest is not None:  # the structure matched: the files themselves are damaged
            raise CorruptCheckpointError(
                f"{path}: checkpoint cannot be read, truncated or corrupt ({_read_problem(e)})",
                path=path,
                step=step,
            ) from e
        raise CheckpointError(
            f"{path}: cannot resume from this checkpoint ({_restore_problem(e)}). "
            + _OTHER_MODEL_HINT
        ) from e
    verify_state(restored["state"], digest, path, step)
    return restored["state"]


_OTHER_MODEL_HINT = (
    "If the model, optimizer or code version changed since it was written, train into a new "
    "config.workdir (or go back to the code and config that wrote it)"
)


def _tree_difference(digest: dict, wanted: set, shown: int = 3) -> str:
    def listed(names):
        names = sorted(names)
        return ", ".join(names[:shown]) + (
            f" and {len(names) - shown} more" if len(names) > shown else ""
        )

    only_checkpoint, only_run = set(digest) - wanted, wanted - set(digest)
    parts = [
        f"only in the checkpoint: {listed(only_checkpoint)}" if only_checkpoint else "",
        f"only in this run: {listed(only_run)}" if only_run else "",
    ]
    return "; ".join(p for p in parts if p)


# --------------------------------------------------------------------------------------------
# Integrity: a digest of every saved array


def _flat_arrays(tree) -> dict[str, np.ndarray | None]:
    """``{"params.Conv_0.kernel": array}`` of a state tree, keyed as orbax names it on disk
    (so a template-free restore gives the same keys)."""
    flat = ocp.tree.to_flat_dict(ocp.tree.serialize_tree(tree, keep_empty_nodes=True))
    return {
        ".".join(map(str, k)): (
            None if v is None or isinstance(v, dict | list | tuple) else np.asarray(v)
        )
        for k, v in flat.items()
    }


def _array_digest(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(memoryview(a).cast("B") if a.size else b"")
    return h.hexdigest()


def state_digest(tree) -> dict[str, str]:
    """``{array name: SHA-256 hex of dtype, shape and bytes}`` of every array of a host state tree.

    Hashed on the host at save time, and again on restore (cost: README, "Bad input").
    """
    return {k: _array_digest(v) for k, v in _flat_arrays(tree).items() if v is not None}


def verify_state(tree, digest: dict[str, str] | None, path: str, step: int | None = None) -> None:
    """Raises CorruptCheckpointError naming ``path`` and the array when ``tree`` does not match
    ``digest`` (``None``: a checkpoint written before digests, only finiteness is checked) or
    its parameters are not finite."""
    arrays = {k: v for k, v in _flat_arrays(tree).items() if v is not None}
    if digest is not None:
        for name in sorted(set(digest) | set(arrays)):
            if (
                name not in arrays
                or name not in digest
                or _array_digest(arrays[name]) != digest[name]
            ):
                raise CorruptCheckpointError(
                    f"{path}: checkpoint is corrupt: array {name} does not match the "
                    "digest written with it",
                    path=path,
                    step=step,
                )
    for name, a in arrays.items():
        if (
            name.split(".")[0] in ("params", "ema_params")
            and a.dtype.kind == "f"
            and not np.isfinite(a).all()
        ):
            raise CorruptCheckpointError(
                f"{path}: checkpoint is corrupt: array {name} has "
                f"{int((~np.isfinite(a)).sum())} non-finite values",
                path=path,
                step=step,
            )


def _step_dir(manager, step: int) -> str:
    return os.path.join(os.fspath(manager.directory), str(step))


def _corrupt_dir(manager) -> str:
    return os.path.join(os.path.dirname(os.fspath(manager.directory)), CORRUPT_DIR)


def _read_digest(manager, step: int) -> dict[str, str] | None:
    """The digest item of checkpoint ``step``; ``None`` for checkpoints written before digests."""
    path = _step_dir(manager, step)
    if not os.path.isdir(os.path.join(path, DIGEST_ITEM)):
        return None
    try:
        digest = manager.restore(
            step, args=ocp.args.Composite(**{DIGEST_ITEM: ocp.args.JsonRestore()})
        )[DIGEST_ITEM]
    except Exception as e:  # noqa: BLE001 - a damaged digest is a damaged checkpoint
        raise CorruptCheckpointError(
            f"{path}: checkpoint is corrupt: its digest cannot be read ({type(e).__name__})",
            path=path,
            step=step,
        ) from e
    if not isinstance(digest, dict):
        raise CorruptCheckpointError(
            f"{path}: checkpoint is corrupt: its digest is not a mapping", path=path, step=step
        )
    return digest


def _quarantine(manager, step: int) -> str:
    """Moves checkpoint ``step`` out of the manager's folder (host 0) and re-reads the step list."""
    target = os.path.join(_corrupt_dir(manager), str(step))
    if jax.process_index() == 0:
        os.makedirs(os.path.dirname(target), exist_ok=True)
        if os.path.exists(target):
            shutil.rmtree(target)
        shutil.move(_step_dir(manager, step), target)
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(f"quarantined checkpoint {step}")
    manager.reload()
    return target


def _read_problem(error: Exception) -> str:
    """``array params.x.kernel: DATA_LOSS`` from a tensorstore read error, else its first line."""
    text = str(error)
    array = re.search(r'Error reading "([^"]+?)/\.z', text)
    code = re.match(r"\s*([A-Z_]{4,}):", text)
    if array or code:
        return ": ".join(
            p
            for p in (f"array {array.group(1)}" if array else "", code.group(1) if code else "")
            if p
        )
    return f"{type(error).__name__}: {text.splitlines()[0][:200] if text else ''}"


def _restore_problem(error: Exception, shown: int = 3) -> str:
    """A one-line summary of an orbax restore error: the tree paths only one side has, if listed.

    orbax reports a structure mismatch as blocks ``<path>:`` / ``- Source: ...`` (this
    run's state) / ``- Target: ...`` (the checkpoint), with ``MISSING`` on the side that
    lacks the path; anything else falls back to the error's first line.
    """
    lines = str(error).splitlines()
    only_checkpoint, only_run = [], []
    path = None
    for line in lines:
        if re.fullmatch(r"\S+:", line):
            path = line[:-1]
        elif path and line.strip() == "- Source: MISSING":
            only_checkpoint.append(path)
        elif path and line.strip() == "- Target: MISSING":
            only_run.append(path)

    def listed(names):
        return ", ".join(names[:shown]) + (
            f" and {len(names) - shown} more" if len(names) > shown else ""
        )

    if only_checkpoint or only_run:
        parts = [
            f"only in the checkpoint: {listed(only_checkpoint)}" if only_checkpoint else "",
            f"only in this run: {listed(only_run)}" if only_run else "",
        ]
        return "; ".join(p for p in parts if p)
    first = lines[0].strip() if lines else ""
    return f"{type(error).__name__}: {first[:300]}"


# --------------------------------------------------------------------------------------------
# Loading for eval / export


def _find_checkpoint(path: str) -> tuple[str, str, int | None]:
    """``(workdir, ckpt_dir, step or None = best/latest)`` of a workdir, its ckpt/ or a step dir."""
    path = os.path.abspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such run or checkpoint directory")
    if os.path.isdir(os.path.join(path, CKPT_DIR)):
        return path, os.path.join(path, CKPT_DIR), None
    base = os.path.basename(path.rstrip("/"))
    if base == CKPT_DIR:
        return os.path.dirname(path), path, None
    parent = os.path.dirname(path)
    if base.isdigit() and os.path.basename(parent) == CKPT_DIR:
        return os.path.dirname(parent), parent, int(base)
    raise FileNotFoundError(
        f"{path}: not a run directory (no {CKPT_DIR}/ inside), a {CKPT_DIR}/ "
        f"folder or a {CKPT_DIR}/<step> checkpoint"
    )


def read_config(workdir: str) -> ml_collections.ConfigDict:
    """The resolved config a run wrote to ``<workdir>/config.json``."""
    path = os.path.join(workdir, CONFIG_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError(
            f"{path}: missing; this run directory was not written by jgrasp.train"
        )
    with open(path) as f:
        return ml_collections.ConfigDict(json.load(f))


# ``config.data`` fields that define what the network reads: a trained network is only run on them.
TRAINED_INPUT_FIELDS = ("image_size", "channels", "depth_scale", "depth_clip", "pad_value")


def trained_input_config(
    config: ml_collections.ConfigDict, trained: ml_collections.ConfigDict | None, ckpt: str
) -> ml_collections.ConfigDict:
    """``config`` (a copy) with the network's input contract from the run's own config ``trained``.

    For evaluation, prediction and export: the input size, channel set and depth/padding
    normalisation (:data:`TRAINED_INPUT_FIELDS`) come from the checkpoint, and one line
    says so when ``config`` had others; the class count must agree (the data's class ids
    are those of ``config``), else :class:`~jgrasp.core.errors.ConfigError` naming both.
    """
    config = copy.deepcopy(config)
    if trained is None or "data" not in trained:
        return config
    if "num_classes" in trained.data and int(trained.data.num_classes) != int(
        config.data.num_classes
    ):
        raise ConfigError(
            f"{ckpt}: trained for {trained.data.num_classes} classes, "
            f"but config.data.num_classes = {config.data.num_classes}: "
            f"set --config.data.num_classes={trained.data.num_classes} "
            "(and data with those classes)"
        )
    changed = []
    for field in TRAINED_INPUT_FIELDS:
        if field in trained.data and trained.data[field] != config.data.get(field):
            changed.append(
                f"data.{field}={trained.data[field]!r} (config: {config.data.get(field)!r})"
            )
            with config.data.ignore_type():
                config.data[field] = trained.data[field]
    if changed:
        print(f"note: {ckpt} was trained with {', '.join(changed)}; using the checkpoint's values")
    return config


def check_workdir(workdir: str, config: ml_collections.ConfigDict) -> None:
    """Raises CheckpointError, naming the folder and what to do, if training cannot use ``workdir``.

    It cannot when the folder cannot be created or written, or holds the run of another
    experiment (``config.name``).
    """
    try:
        os.makedirs(workdir, exist_ok=True)
    except OSError as e:
        raise CheckpointError(
            f"{workdir}: cannot create the run folder ({e.strerror}): set --config.workdir "
            "to a folder you can write to"
        ) from e
    if not os.access(workdir, os.W_OK | os.X_OK):
        raise CheckpointError(
            f"{workdir}: the run folder is not writable: set --config.workdir to a folder you "
            "can write to"
        )
    if os.path.exists(os.path.join(workdir, CONFIG_FILE)):
        saved = read_config(workdir).get("name")
        if saved is not None and saved != config.get("name"):
            raise CheckpointError(
                f"{workdir}: holds a run of experiment {saved!r}, not {config.get('name')!r}: "
                f"set --config.workdir to another folder (or delete {workdir})"
            )


def checkpoint_steps(workdir: str) -> dict[str, int | None]:
    """``{"latest": step, "best": step}`` of a run (``None`` where there is none)."""
    train_cfg = read_config(workdir).train
    with make_manager(workdir, train_cfg, read_only=True) as manager:
        return {"latest": manager.latest_step(), "best": manager.best_step()}


def load_params(path: str, *, prefer_ema: bool = True) -> tuple[Any, ml_collections.ConfigDict]:
    """``(params, config)`` of a trained run, for evaluation and export.

    Args:
      path: a run directory (``config.workdir``; the best checkpoint by
        ``train.best_metric`` is used, else the latest), its ``ckpt/`` folder,
        or one step ``<workdir>/ckpt/<step>``.
      prefer_ema: return the EMA of the parameters when the run kept one.

    Returns numpy parameter trees, as ``model.init(...)["params"]``, and the
    run's resolved config. Raises :class:`~jgrasp.core.errors.CorruptCheckpointError`
    (naming the checkpoint, and the array where one is at fault) when the state
    does not match its digest, has non-finite parameters or cannot be read.
    """
    workdir, ckpt_dir, step = _find_checkpoint(path)
    config = read_config(workdir)
    with make_manager(workdir, config.train, read_only=True) as manager:
        if step is None:
            step = manager.best_step()
            if step is None:
                step = manager.latest_step()
        if step is None or step not in manager.all_steps():
            raise FileNotFoundError(
                f"{ckpt_dir}: no complete checkpoint"
                + ("" if step is None else f" for step {step}")
                + f" (steps found: {list(manager.all_steps())})"
            )
        path = _step_dir(manager, step)
        digest = _read_digest(manager, step)
        try:
            restored = manager.restore(
                step, args=ocp.args.Composite(state=ocp.args.StandardRestore())
            )
        except Exception as e:  # noqa: BLE001 - re-raised naming the checkpoint
            raise CorruptCheckpointError(
                f"{path}: checkpoint cannot be read, truncated or corrupt ({_read_problem(e)}); "
                f"use another step (--ckpt={ckpt_dir}/<step>, steps: {list(manager.all_steps())})",
                path=path,
                step=step,
            ) from e
    state = restored["state"]
    verify_state(state, digest, path, step)
    params = state.get("ema_params") if prefer_ema else None
    if params is None:
        params = state["params"]
    return jax.tree.map(np.asarray, params), config


# --------------------------------------------------------------------------------------------
# What a run writes next to its checkpoints


def _git_commit() -> str | None:
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=here,
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("-dirty" if dirty else "")


def run_info() -> dict[str, Any]:
    """Package versions, git commit, devices, CPU model and vector flags, command line.

    The CPU is there because this project's machines of one name differ (an AMD EPYC with
    AVX2 alone, another with AVX-512): a run's wall time means nothing without it.
    """
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {
        "packages": versions,
        "python": sys.version.split()[0],
        "git_commit": _git_commit(),
        "devices": [str(d) for d in jax.devices()],
        "cpu": cpu.describe(),
        "huge_pages": huge_pages.status(),
        "process_count": jax.process_count(),
        "argv": sys.argv,
    }


def write_run_files(workdir: str, config: ml_collections.ConfigDict, kernels=None) -> None:
    """Writes the run's files into ``workdir`` (host 0 only, atomically).

    config.json, run_info.json (with ``kernels``, the model's resolved
    :class:`jgrasp.ops.kernels.Kernels`, where given: what ``"auto"`` picked on this CPU),
    dataset_manifest.json and, for channels "full", the grasp prior ``grasp_prior.npy`` the
    pipeline reads, ``[G, G] float32``.
    """
    if jax.process_index() != 0:
        return
    os.makedirs(workdir, exist_ok=True)
    _write_json(os.path.join(workdir, CONFIG_FILE), json.loads(config.to_json_best_effort()))
    info = run_info()
    if kernels is not None:
        info["kernels"] = dataclasses.asdict(kernels)
    _write_json(os.path.join(workdir, "run_info.json"), info)
    manifest = os.path.join(config.data.root, "manifest.json")
    if os.path.exists(manifest):
        with open(manifest) as f:
            _write_json(os.path.join(workdir, "dataset_manifest.json"), json.load(f))
    if config.data.get("channels") == "full":
        # The prior is part of the input contract: keep the table this run trains with beside its
        # checkpoints, so export and predict do not depend on the data folder still being there.
        prior = features.load_grasp_prior(os.path.join(config.data.root, native.GRASP_PRIOR_FILE))
        native.write_grasp_prior(workdir, prior)


def _write_json(path: str, obj) -> None:
    files.write_json(path, obj, indent=2, sort_keys=True, default=str)
